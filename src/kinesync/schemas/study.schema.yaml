$schema: "https://json-schema.org/draft/2020-12/schema"
title: study.yaml
description: >
  The description of one study folder (cameras, clock, calibration, marker set). Paths are relative to the
  study folder and must stay inside it.
type: object
additionalProperties: false
required: [name, cameras, fps, calibration, markers]
properties:
  name:
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"
    description: study name (letters, digits, _ and -)
  cameras:
    type: array
    minItems: 2
    uniqueItems: true
    items: {type: string, pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"}
    description: camera names; the first one is the reference clock
  fps:
    description: frame rate in Hz, one number for all cameras or a mapping camera -> Hz
    oneOf:
      - {type: number, exclusiveMinimum: 0}
      - type: object
        additionalProperties: {type: number, exclusiveMinimum: 0}
  interlaced:
    description: >
      interlaced video (camcorders): the field exposed first, top_first (rows 0, 2, ..) or bottom_first
      (rows 1, 3, ..; PAL DV), for all cameras or a mapping camera -> order; none = progressive frames.
      The fields of an interlaced camera's gait and rod videos are digitised as images at twice fps
    default: none
    oneOf:
      - {enum: [none, top_first, bottom_first]}
      - type: object
        additionalProperties: {enum: [none, top_first, bottom_first]}
  calibration:
    type: object
    additionalProperties: false
    required: [trial]
    properties:
      trial: {type: string, description: name of the calibration trial in trials.tsv}
      control_points: {type: string, default: control_points.csv, description: "point,X,Y,Z in mm"}
      clicks: {type: string, default: calibration_clicks.csv, description: "camera,point,u,v in px"}
  markers:
    type: array
    minItems: 1
    uniqueItems: true
    items: {type: string, pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"}
    description: gait marker names (right side), top to bottom
  rod:
    type: object
    additionalProperties: false
    default: {length_mm: 900.0}
    properties:
      length_mm: {type: number, exclusiveMinimum: 0, default: 900.0}
      markers:
        type: array
        items: {type: string}
        minItems: 2
        maxItems: 2
        default: [A, B]
  trials:
    type: string
    default: trials.tsv
    description: the trial table, relative to the study folder
  image_size:
    type: object
    description: >
      image size of each camera, [width, height] in px; needed only when a camera's video is absent and
      its manual tracks (digitised/<trial>/<camera>.csv) are DLTdv coordinates with a bottom-left origin
    additionalProperties:
      type: array
      items: {type: integer, exclusiveMinimum: 0}
      minItems: 2
      maxItems: 2
  dltdv_origin:
    enum: [top-left, bottom-left]
    default: top-left
    description: >
      vertical convention of DLTdv xypts files in digitised/: top-left (DLTdv8, rows counted from the top)
      or bottom-left (DLTdv 1-7, rows counted from the bottom); see kinesync.manual
