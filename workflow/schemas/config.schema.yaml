$schema: "https://json-schema.org/draft/2020-12/schema"
title: kinesync workflow configuration
description: Every option, its unit and default. config/README.md explains each key.
type: object
additionalProperties: false
properties:
  studies:
    description: "studies to process, NAME: PATH (PATH relative to the working directory); results in results/NAME/"
    type: object
    default: {demo: resources/demo}
    additionalProperties: {type: string}
    propertyNames: {pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"}
  demo:
    description: the simulated demo study that the workflow generates itself when a study's path is demo.path
    type: object
    default: {}
    properties:
      path: {type: string, default: resources/demo}
      seed: {type: integer, default: 2026}
      width_px: {type: integer, minimum: 64, default: 320}
      height_px: {type: integer, minimum: 48, default: 240}
      n_cameras: {type: integer, minimum: 2, maximum: 8, default: 2}
      offset_frames:
        type: array
        items: {type: number}
        default: [7.37]
        description: start offset of each non-reference camera, in frames (whole + fraction, either sign)
      gait_trc: {type: ["string", "null"], default: null, description: "TRC file of a recorded walk (six right-side markers; path relative to the working directory) that every gait trial follows instead of the gait model"}
      gait_trc_markers: {type: array, items: {type: string}, minItems: 6, maxItems: 6, default: [RSHO, RASI, RKNE, RANK, RHEE, RTOE], description: "the TRC's marker names for shoulder, hip, knee, ankle, heel, toe"}
  digitise:
    type: object
    default: {}
    additionalProperties: false
    properties:
      threshold_sigma: {type: number, exclusiveMinimum: 0, default: 6.0, description: "blob threshold in robust noise SDs above the local background"}
      min_area_px: {type: ["number", "null"], minimum: 0, default: null, description: "smallest blob area in px^2; null: 3, scaled as 3 (w / 320)^2 (at least 1) for a video w < 320 px wide"}
      max_area_px: {type: ["number", "null"], exclusiveMinimum: 0, default: null, description: "largest blob area in px^2; null: 150 (w / 320)^2 for a video w px wide"}
      min_found_fraction: {type: number, minimum: 0, maximum: 1, default: 0.5, description: "a marker found in fewer frames than this fraction is an error (with three or more cameras a warning)"}
      max_click_distance_px: {type: ["number", "null"], exclusiveMinimum: 0, default: null, description: "largest distance in px between a click and its control point's blob; null: 10, scaled as 10 w / 320 for a video w > 320 px wide"}
      progress_every_frames: {type: integer, minimum: 1, default: 100}
      deblend: {type: boolean, default: true, description: "two merged foot markers are told apart by a two-spot fit where resolvable (kinesync.deblend); false: both reported missing wherever merged"}
      subpixel: {enum: [gaussian, centroid], default: gaussian, description: "gaussian: intensity-weighted centroids refined by a three-point Gaussian peak fit on a local background (a plane from a ring around the marker; saturated spots: weighted centroid on it; about half the error for markers 2-8 px across); centroid: weighted centroids only"}
  calibration:
    type: object
    default: {}
    additionalProperties: false
    properties:
      refine: {type: boolean, default: true, description: "after the linear DLT, minimise the reprojection error of the control points (non-linear least squares; false: the linear DLT alone, as in the paper)"}
      distortion:
        enum: [none, radial, radial_k1, auto]
        default: auto
        description: "none: 11-parameter DLT; radial: k1, k2 radial terms estimated with it; radial_k1: k1 alone; auto: per camera radial_k1 where it lowers the leave-one-out reprojection RMS of the control points by 10 %, else none"
  filter:
    type: object
    default: {}
    additionalProperties: false
    properties:
      method: {enum: [dft, butterworth, spline, none], default: dft}
      cutoff_mode: {enum: [hz, harmonic], default: hz, description: "hz: cutoff_hz; harmonic: cutoff_harmonic x stride frequency estimated from the data (gait trials; rods use cutoff_hz)"}
      cutoff_hz: {type: number, exclusiveMinimum: 0, default: 6.0}
      cutoff_harmonic: {type: number, exclusiveMinimum: 0, default: 7}
      adaptive: {type: boolean, default: true, description: "per marker segment, the cut-off is raised above the fixed (hz or harmonic) one where the data show movement content above it and little noise (kinesync.filtering.adaptive_cutoff_hz); false: the fixed cut-off everywhere (the paper)"}
      upsample: {type: integer, minimum: 0, default: 100, description: new points between two frames}
      max_gap_s: {type: number, minimum: 0, default: 0.1, description: "gaps up to this long (s, rounded up to whole frames of each camera: 3 frames at 25 fps) are filled (and flagged); longer ones split the track"}
      max_gap_frames: {type: [integer, "null"], minimum: 0, default: null, description: "when set, gaps up to this many missing frames are filled, whatever the frame rate (replaces max_gap_s)"}
      min_segment_frames: {type: integer, minimum: 3, default: 10}
      butterworth_order: {type: integer, minimum: 1, default: 2}
      pair_midpoints: {type: boolean, default: true, description: "a marker that its own rows leave without a segment of min_segment_frames (in this camera it merged with, or was not told from, another foot marker for most of the trial) is tracked by the digitiser's stand-in rows, the pair's midpoint, flagged filled"}
  sync:
    type: object
    default: {}
    additionalProperties: false
    properties:
      method: {enum: [geometric, xcorr, peak], default: geometric}
      search_s: {type: [number, "null"], exclusiveMinimum: 0, default: null, description: "offsets searched within +-search_s seconds (null: every offset at which the cameras' records overlap by 0.5 s)"}
      estimate_drift: {type: boolean, default: false, description: "also estimate a clock-rate ratio per camera (geometric method)"}
      permute_foot_labels: {type: boolean, default: true, description: "gait trials: try every permutation of the ankle, heel and toe labels in each non-reference camera and keep the one with the lowest reconstruction residual"}
      max_drift: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 0.5, default: 0.01, description: "largest |clock-rate deviation| searched (dimensionless)"}
      all_pairs: {type: boolean, default: true, description: "three or more cameras (geometric, no drift): also synchronise every pair of non-reference cameras and take each offset from all pairs by weighted least squares"}
  reconstruct:
    type: object
    default: {}
    additionalProperties: false
    properties:
      min_cameras: {type: integer, minimum: 2, default: 2}
      resolve_foot_labels: {type: boolean, default: true, description: "gait trials: make the ankle, heel and toe labels consistent between the cameras frame by frame (majority of cameras; without one the frame's foot is left out of the disagreeing camera)"}
      resolve_rod_labels: {type: boolean, default: true, description: "rod trials: the two ends' labels of each camera made consistent with the other cameras frame by frame (the ends are interchangeable; a view along the rod can exchange them where they merge)"}
      reject_outlier_cameras: {type: boolean, default: true, description: "three or more cameras: leave out of a point the one camera that does not fit it (residual > max(5x the trial median of each point's best fit with or without one camera, 0.3 px), 3x lower without it)"}
      prefer_measured: {type: boolean, default: true, description: "leave a camera's gap-filled sample out of a point that two or more other cameras measured"}
      max_residual_factor: {type: number, minimum: 0, default: 40.0, description: "a point whose reprojection residual exceeds max(this x the trial median, max_residual_min_px) is left out (0: keep every point)"}
      max_residual_min_px: {type: number, minimum: 0, default: 0.3, description: "px; the residual limit is never below this"}
      max_residual_group_factor: {type: number, minimum: 0, default: 10.0, description: "in a frame where a marker of a label group (the foot) is over the residual limit, the group's other markers are left out above this x the trial median (0: no stricter limit)"}
      drop_orphan_fills: {type: boolean, default: true, description: "a camera's gap fill next to a measured sample that the steps above relabelled or left out (or that belongs to a point over the residual limit) is left out too: the fill interpolates towards a wrong sample"}
      fill_weight: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.02, description: "weight, in the least squares of a point, of a camera's gap-filled sample where another camera measured the point (1: as a measurement)"}
