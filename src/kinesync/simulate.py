"""Deterministic simulated gait studies with ground truth.

``simulate_study(path, cfg)`` writes a complete study folder that the pipeline reads like real data, plus a
``truth/`` folder that only tests read::

    <study>/
      study.yaml               name, cameras (first = reference clock), fps, calibration, markers, rod
      control_points.csv       point,X,Y,Z (mm, lab frame)
      calibration_clicks.csv   camera,point,u,v (px): true projection + N(0, click_sigma_px) per axis,
                               rounded to 0.1 px
      trials.tsv               trial <TAB> kind <TAB> orientation
      raw/<trial>/<camera>.avi MJPG, 8-bit grey content stored as 3 equal channels
      truth/
        config.json            the SimulationConfig (``SimulationConfig.from_json`` rebuilds the study)
        cameras.json           {"reference": name, "cameras": [per camera: name, width_px, height_px, fps,
                               t0_s, offset_frames, K, R, t, centre_mm, P, dlt (L1..L11), k1,
                               distortion ({} or the radial-model dict of kinesync.dlt)]}
        control_points.json    {"points": names, "xyz_mm": (N, 3)}
        <trial>/projections.parquet
                               camera, frame, time_s (camera clock), time_ref_s (reference clock), marker,
                               u_px, v_px (true image position at mid-exposure, including k1),
                               x_mm, y_mm, z_mm (true 3D at time_ref_s)
        <trial>/motion.json    the motion parameters (GaitParams / RodParams fields, or for recorded gait
                               the source file and its transform, ``RecordedMotion.to_json``), window_s,
                               n_frames
        <trial>/gait.json      gait only, see :func:`gait_truth` (heel strikes, stride period, speed, ...)
        <trial>/rod.json       rod only: length_mm, orientation, ends {"A": ..., "B": ...}

Conventions (design.md): lab X walking direction, Y up, Z lateral (+Z = walker's right = the camera side);
the centre of the top-left pixel is (0, 0); camera c's frame k shows the scene at ``t0_c + k / fps_c``
(reference clock, mid-exposure); the first camera is the reference (``t0 = 0``).

Scene: 28 control points on four vertical poles at the corners of a 1.0 (X) x 2.0 (Y) x 0.6 (Z) m box, at
seven staggered heights (stagger, and for 3+ cameras a turn of the frame about Y, chosen so that no two points
project closer than 8 px). Cameras stand on the +Z side, ``camera_distance_mm`` from the volume centre
(0, 1000, 0) mm, spread symmetrically in azimuth about +Z at different heights (1.2 .. 1.5 m): two cameras are
``left`` (at -X, the reference) and ``right``; three or more are ``cam1``.. from -X to +X. Each camera is
panned/tilted (no roll) so that the scene is centred in its image (looking slightly down at the walkway); the
azimuths are then corrected so that adjacent optical axes converge by ``convergence_deg``. The focal length
(common to all cameras) keeps the calibration frame, the walker over the full-length gait trials and the rods
10 px inside a 320x240 image and scales with the image size (640x480 = same field of view). ``short`` trials
are sub-windows of the same motion, so they share the cameras of the full study.

Clock: the reference camera starts at 0; camera c's frame 0 is at ``t0_c = offset_frames[c-1] / fps_c``.
Each motion trial has a window starting at ``max(0, max t0_c)``; every camera records from its frame 0 until
that window's end, so all cameras cover the whole window (cameras that start earlier see a little before it).

Recorded gait (``gait_trc``): every gait trial follows the six right-side markers of a TRC file instead of
the model (:mod:`kinesync.sim.recorded`: axes detected from the data, hip at X = 0 at the trial's centre
time, recorded floor height kept). The recording defines the full-length window: its first sample is at
``min(0, min t0_c) - exposure_s / 2`` and the window ends half an exposure before its last sample; ``short``
takes the same 1.6 s sub-window as for the model. Positions between samples come from a cubic spline.

CLI: ``python -m kinesync.simulate OUT [--seed N] [--resolution 640x480] [--cameras 3]
[--offset-frames 7.37 -3.62] [--fps 25 30] [--gait-trials N] [--rods vertical ...] [--gait-trc FILE]
[--interlaced top_first|bottom_first] [--short] [--force]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import tempfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from numpy.typing import NDArray

from kinesync.errors import ConfigError
from kinesync.sim.cameras import CameraModel, look_at, project, projection_to_dlt
from kinesync.sim.motion import (
    GAIT_MARKERS,
    ROD_MARKERS,
    GaitParams,
    RodParams,
    gait_angles,
    gait_positions,
    normative_coefficients,
    rod_positions,
    sagittal_angles,
)
from kinesync.sim.recorded import (
    DEFAULT_TRC_MARKERS,
    RecordedMotion,
    heel_minima,
    load_recorded_walk,
    place_recording,
    recorded_positions,
)
from kinesync.sim.render import background, compose_frames, interlace, render_patches, write_avi

__all__ = [
    "CameraModel",
    "GaitParams",
    "RecordedMotion",
    "RodParams",
    "SimulationConfig",
    "StudyPlan",
    "TrialPlan",
    "background_image",
    "frame_times",
    "gait_truth",
    "joint_angles",
    "main",
    "marker_positions",
    "plan_study",
    "project",
    "projection_to_dlt",
    "sagittal_angles",
    "sample_rate",
    "simulate_study",
    "truth_projections",
]

ROD_ORIENTATIONS = ("vertical", "progressional", "lateral")
INTERLACED = ("top_first", "bottom_first")
VOLUME_CENTRE_MM = np.array([0.0, 1000.0, 0.0])
_FIT_MARGIN_PX = 10.0  # at 320x240
_CHECK_MARGIN_PX = 3.0
_MIN_CP_SEPARATION_PX = 8.0  # at 320x240
_MIN_CLICKED = 16  # control points clickable in every camera, at least (of 28)
_SHORT_WINDOW_S = 1.6
_ROD_WINDOW_S = 2.4
_GAIT_PAD_S = 0.12
_MAX_SPAN_DEG = 110.0  # widest azimuth spread of the outer cameras


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that defines a simulated study; the defaults are the demo study.

    Attributes
    ----------
    seed : int
        Seeds every random choice (subject, walks, rods, textures, noise, clicks).
    name : str or None
        Study name in study.yaml (letters, digits, _ and -); None = ``"demo"``. The CLI defaults it to the
        output folder's name.
    width_px, height_px : int
        Image size, px (320x240 as the paper; 640x480 has the same field of view).
    n_cameras : int
        Number of cameras (>= 2).
    fps : float or tuple of float
        Frame rate(s), Hz: one for all cameras or one per camera.
    offset_frames : tuple of float
        Start of each non-reference camera relative to the reference, in that camera's frames (either sign).
    convergence_deg : float
        Horizontal angle between the optical axes of adjacent cameras, deg.
    camera_distance_mm : float
        Distance of each camera from the volume centre, mm.
    camera_heights_mm : tuple of float or None
        Camera heights, mm; None = evenly from 1200 to 1500 (they must differ).
    k1 : float
        Radial distortion of every camera (normalised coordinates), 0 = pinhole.
    gait_trials : int
        Number of walks (``gait01``..).
    rod_orientations : tuple of str
        Rod trials (``rod_<orientation>``), from "vertical", "progressional", "lateral".
    short : bool
        Fast variant for tests: every motion trial records only ~1.6 s (>= 40 frames at 25 Hz).
    strides : int
        Full gait cycles inside the window every camera records (full mode).
    walking_speed_mm_s : float
        Nominal walking speed, mm/s (each walk varies by ~3 %).
    stride_period_s : float
        Nominal gait-cycle duration, s (each walk varies by ~2 %).
    rod_speed_mm_s : float
        Nominal speed at which the rod is carried, mm/s.
    rod_length_mm : float
        Distance between the rod markers, mm.
    marker_diameter_mm : float
        Marker sphere diameter, mm.
    exposure_s : float
        Shutter time, s (motion blur), 0 = none.
    exposure_samples : int
        Time samples across the exposure.
    supersample : int
        Sub-pixel samples per pixel and axis (anti-aliasing).
    noise_sigma : float
        Gaussian pixel noise, grey levels.
    jpeg_quality : int
        MJPG quality, 1..100.
    click_sigma_px : float
        Standard deviation of the simulated calibration clicks, px per axis.
    calib_frames : int
        Frames of the (static) calibration trial.
    gait_trc : str or None
        TRC file of a recorded walk (right-side markers); when set, every gait trial follows it instead of
        the gait model (``walking_speed_mm_s``, ``stride_period_s`` and ``strides`` are then unused).
    gait_trc_markers : tuple of str
        The file's names of shoulder, hip, knee, ankle, heel, toe (default Plug-in Gait: RSHO, RASI, RKNE,
        RANK, RHEE, RTOE).
    interlaced : {None, "top_first", "bottom_first"}
        None: progressive frames. Otherwise every camera records interlaced video, as a camcorder does: each
        frame holds two fields exposed half a frame apart, the named one first (top: rows 0, 2, ...; bottom:
        rows 1, 3, ...; PAL DV is bottom-first). Frame k's first field is exposed at ``t0 + k / fps``, its
        second at ``t0 + (k + 0.5) / fps``; ``exposure_s`` must fit in a field (<= 1 / (2 fps)). The truth
        tables of the motion trials then hold one row per field (``frame`` = field index, ``time_s`` =
        field / (2 fps)); the static calibration trial stays per frame. study.yaml says ``interlaced``.
    """

    seed: int = 2026
    name: str | None = None
    width_px: int = 320
    height_px: int = 240
    n_cameras: int = 2
    fps: float | tuple[float, ...] = 25.0
    offset_frames: tuple[float, ...] = (7.37,)
    convergence_deg: float = 50.0
    camera_distance_mm: float = 4500.0
    camera_heights_mm: tuple[float, ...] | None = None
    k1: float = 0.0
    gait_trials: int = 2
    rod_orientations: tuple[str, ...] = ROD_ORIENTATIONS
    short: bool = False
    strides: int = 2
    walking_speed_mm_s: float = 1200.0
    stride_period_s: float = 1.08
    rod_speed_mm_s: float = 1000.0
    rod_length_mm: float = 900.0
    marker_diameter_mm: float = 25.0
    exposure_s: float = 1.0 / 250.0
    exposure_samples: int = 7
    supersample: int = 8
    noise_sigma: float = 1.8
    jpeg_quality: int = 95
    click_sigma_px: float = 1.5
    calib_frames: int = 10
    gait_trc: str | None = None
    gait_trc_markers: tuple[str, ...] = DEFAULT_TRC_MARKERS
    interlaced: str | None = None

    def to_json(self) -> dict[str, Any]:
        """The fields as JSON-serialisable values (tuples become lists).

        The recorded-gait fields appear only when ``gait_trc`` is set and ``interlaced`` only when set, so
        that the ``truth/config.json`` of a study without them is the same as before they existed.
        """
        doc = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        if self.gait_trc is None:
            del doc["gait_trc"], doc["gait_trc_markers"]
        if self.interlaced is None:
            del doc["interlaced"]
        return doc

    @property
    def fields_per_frame(self) -> int:
        """Images of the scene per video frame: 2 for interlaced video, else 1."""
        return 1 if self.interlaced is None else 2

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> SimulationConfig:
        """Inverse of :meth:`to_json`."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in doc.items()})


@dataclass(frozen=True, eq=False)
class TrialPlan:
    """One trial of the plan.

    Attributes
    ----------
    name, kind, orientation : as in trials.tsv (orientation None unless a rod).
    markers : marker names in study order (calibration: the control points).
    window_s : (start, end) of the window every camera records, reference clock, s.
    n_frames : frames recorded per camera (camera order of the plan).
    motion : GaitParams, RecordedMotion (gait from a TRC file), RodParams or None (calibration: static
        control points).
    """

    name: str
    kind: str
    orientation: str | None
    markers: tuple[str, ...]
    window_s: tuple[float, float]
    n_frames: tuple[int, ...]
    motion: GaitParams | RecordedMotion | RodParams | None


@dataclass(frozen=True, eq=False)
class StudyPlan:
    """Everything about a simulated study except the pixels.

    Attributes
    ----------
    config : SimulationConfig
    study : dict
        Content of study.yaml.
    trials : tuple of TrialPlan
        In trials.tsv order.
    cameras : tuple of CameraModel
        In study.yaml order (first = reference).
    control_points : tuple of str
        Control point names.
    control_points_mm : ndarray, shape (N, 3)
    """

    config: SimulationConfig
    study: dict[str, Any]
    trials: tuple[TrialPlan, ...]
    cameras: tuple[CameraModel, ...]
    control_points: tuple[str, ...]
    control_points_mm: NDArray[np.float64] = field(repr=False)

    @property
    def camera_names(self) -> list[str]:
        """Camera names, reference first."""
        return [c.name for c in self.cameras]

    def trial(self, name: str) -> TrialPlan:
        """The trial called ``name`` (KeyError if absent)."""
        for t in self.trials:
            if t.name == name:
                return t
        raise KeyError(f"no trial {name!r} in the simulated study (trials: {[t.name for t in self.trials]})")

    def camera(self, name: str) -> CameraModel:
        """The camera called ``name`` (KeyError if absent)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} in the simulated study (cameras: {self.camera_names})")

    def trials_tsv(self) -> str:
        """Text of trials.tsv."""
        rows = ["trial\tkind\torientation"] + [
            f"{t.name}\t{t.kind}\t{t.orientation or ''}" for t in self.trials
        ]
        return "\n".join(rows) + "\n"


# --------------------------------------------------------------------------------------------------- planning


def _camera_names(n: int) -> list[str]:
    return ["left", "right"] if n == 2 else [f"cam{i + 1}" for i in range(n)]


def _validate(cfg: SimulationConfig) -> tuple[list[float], list[float]]:
    """Check the config; return per-camera fps and offsets (reference first)."""
    n = cfg.n_cameras
    if n < 2:
        raise ConfigError(f"simulation: n_cameras must be >= 2, got {n}")
    fps = [float(cfg.fps)] * n if np.isscalar(cfg.fps) else [float(f) for f in cfg.fps]  # type: ignore[union-attr]
    if len(fps) == 1:
        fps = fps * n
    if len(fps) != n or min(fps) <= 0:
        raise ConfigError(f"simulation: fps needs 1 or {n} positive values, got {cfg.fps}")
    off = [float(o) for o in cfg.offset_frames]
    if len(off) != n - 1:
        raise ConfigError(
            f"simulation: offset_frames needs {n - 1} value(s) (one per non-reference camera), got {off}"
        )
    if cfg.width_px < 64 or cfg.height_px < 48:
        raise ConfigError(f"simulation: image {cfg.width_px}x{cfg.height_px} is too small")
    bad = [o for o in cfg.rod_orientations if o not in ROD_ORIENTATIONS]
    if bad:
        raise ConfigError(f"simulation: unknown rod orientation(s) {bad}; use {list(ROD_ORIENTATIONS)}")
    if cfg.camera_heights_mm is not None and len(cfg.camera_heights_mm) != n:
        raise ConfigError(f"simulation: camera_heights_mm needs {n} values, got {cfg.camera_heights_mm}")
    if cfg.name is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]*", cfg.name):
        raise ConfigError(f"simulation: study name {cfg.name!r} may hold only letters, digits, _ and -")
    if not 1 <= cfg.jpeg_quality <= 100:
        raise ConfigError(f"simulation: jpeg_quality must be 1..100, got {cfg.jpeg_quality}")
    if cfg.interlaced not in (None, *INTERLACED):
        raise ConfigError(
            f"simulation: interlaced must be None or one of {list(INTERLACED)}, got {cfg.interlaced!r}"
        )
    if cfg.interlaced is not None and cfg.exposure_s > 0.5 / max(fps) + 1e-12:
        raise ConfigError(
            f"simulation: interlaced video exposes each field for at most half a frame "
            f"({0.5 / max(fps):.4f} s at {max(fps):g} fps), got exposure_s {cfg.exposure_s}"
        )
    return fps, [0.0] + off


_POLES_MM = ((-500.0, 300.0), (500.0, 300.0), (500.0, -300.0), (-500.0, -300.0))


def _control_points(offsets_mm: Sequence[float] = (0.0, 75.0, 150.0, 225.0), yaw_deg: float = 0.0) -> NDArray:
    """28 points (7 per pole) on 4 vertical poles at the corners of a 1.0 x 2.0 x 0.6 m box, shape (28, 3) mm.

    Pole k holds points at heights ``25 + 290 i + offsets_mm[k]`` (i = 0..6); the offsets stagger the poles.
    ``yaw_deg`` turns the frame about the vertical axis through the volume centre (used when a camera would
    look along a face of the box, where points of the near and far poles overlap).
    """
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    return np.asarray(
        [
            (c * x + s * z, 25.0 + 290.0 * i + off, -s * x + c * z)
            for (x, z), off in zip(_POLES_MM, offsets_mm, strict=True)
            for i in range(7)
        ],
        dtype=float,
    )


def _choose_control_points(
    cfg: SimulationConfig, cameras: Sequence[CameraModel]
) -> tuple[tuple[str, ...], NDArray[np.float64]]:
    """A control-point layout whose projections are well apart in every camera.

    Candidates (deterministic from the seed): the regular stagger, then random staggers with the frame turned
    by 0, +-2.5, .. +-45 deg; the first whose closest pair is >= 12 px apart (at 320x240) in every camera
    wins, else the best one if >= 8 px. With many cameras around the volume some camera usually sees two
    poles nearly in line: then the layout that leaves the most points clickable (>= 8 px from every other
    point, see :func:`clicked_points`) in its worst camera wins, if that is at least ``_MIN_CLICKED``;
    otherwise ConfigError.
    """
    rng = np.random.default_rng([cfg.seed, 7])
    candidates: list[tuple[tuple[float, ...], float]] = [((0.0, 75.0, 150.0, 225.0), 0.0)]
    for yaw in sorted(np.arange(-45.0, 45.1, 2.5), key=abs):
        candidates += [(tuple(rng.uniform(0.0, 250.0, 4)), float(yaw)) for _ in range(6)]
    scale = min(cfg.width_px / 320.0, cfg.height_px / 240.0)
    best, best_sep = _control_points(), -1.0
    best_clicked, most = _control_points(), (-1, -1.0)
    for off, yaw in candidates:
        pts = _control_points(off, yaw)
        if not all(_inside(cam, cam.project(pts)) for cam in cameras):
            continue  # a turned or staggered frame can reach out of an image that fits the regular one
        sep = min(_min_separation_px(cam.project(pts)) for cam in cameras)
        if sep > best_sep:
            best, best_sep = pts, sep
        if sep >= 1.5 * _MIN_CP_SEPARATION_PX * scale:
            break
        n_ok = min(int(_isolated(cam.project(pts), _MIN_CP_SEPARATION_PX * scale).sum()) for cam in cameras)
        if (n_ok, sep) > most:
            best_clicked, most = pts, (n_ok, sep)
    if best_sep < _MIN_CP_SEPARATION_PX * scale:
        if most[0] < _MIN_CLICKED:
            raise ConfigError(
                f"simulation: no control-point layout keeps {_MIN_CLICKED} points "
                f"{_MIN_CP_SEPARATION_PX * scale:.0f} px apart in every camera (best {most[0]}, closest pair "
                f"{best_sep:.1f} px); change convergence_deg or camera_heights_mm"
            )
        best = best_clicked
    return tuple(f"cp{i + 1:02d}" for i in range(len(best))), best


def _inside(cam: CameraModel, uv: NDArray[np.float64]) -> bool:
    """All projections at least ``_CHECK_MARGIN_PX`` inside the image (as :func:`_check_geometry` demands)."""
    lo = -0.5 + _CHECK_MARGIN_PX
    return bool(
        (uv[:, 0] >= lo).all()
        and (uv[:, 1] >= lo).all()
        and (uv[:, 0] <= cam.width_px - 0.5 - _CHECK_MARGIN_PX).all()
        and (uv[:, 1] <= cam.height_px - 0.5 - _CHECK_MARGIN_PX).all()
    )


def _isolated(uv: NDArray[np.float64], min_px: float) -> NDArray[np.bool_]:
    """(N,) True where a projected point is at least ``min_px`` from every other one."""
    d = np.hypot(uv[:, None, 0] - uv[None, :, 0], uv[:, None, 1] - uv[None, :, 1])
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1) >= min_px


def clicked_points(plan: StudyPlan) -> dict[str, NDArray[np.bool_]]:
    """Per camera, which control points the simulated operator clicks: (N,) bool.

    Those whose image is at least 8 px (at 320x240) from every other control point's, as a person would skip
    two points seen nearly in line; all of them in the usual two- and three-camera layouts.
    """
    cfg = plan.config
    min_px = _MIN_CP_SEPARATION_PX * min(cfg.width_px / 320.0, cfg.height_px / 240.0)
    return {cam.name: _isolated(cam.project(plan.control_points_mm), min_px) for cam in plan.cameras}


def _min_separation_px(uv: NDArray[np.float64]) -> float:
    """Smallest distance (px) between two of the image points (N, 2)."""
    d = np.linalg.norm(uv[:, None] - uv[None], axis=-1)
    d[np.diag_indices(len(uv))] = np.inf
    return float(d.min())


def _gait_params(cfg: SimulationConfig, index: int, t_centre_s: float, heel_strike0_s: float) -> GaitParams:
    subject = np.random.default_rng([cfg.seed, 1])
    seg = 1.0 + 0.02 * subject.standard_normal(4)
    # lateral marker positions: small differences, so 3D segment angles stay within ~0.5 deg of sagittal ones
    z_off = np.array([175.0, 160.0, 150.0, 140.0, 135.0, 140.0]) + 3.0 * subject.standard_normal(6)
    rng = np.random.default_rng([cfg.seed, 2, index])
    speed = cfg.walking_speed_mm_s * (1.0 + 0.03 * rng.standard_normal())
    period = cfg.stride_period_s * (1.0 + 0.02 * rng.standard_normal())
    coeffs = {j: normative_coefficients(j) for j in ("hip", "knee", "ankle")}
    base = GaitParams(
        speed_mm_s=float(speed),
        stride_period_s=float(period),
        heel_strike0_s=float(heel_strike0_s),
        x_centre_mm=0.0,
        t_centre_s=float(t_centre_s),
        hip_height_mm=0.0,
        bob_mm=float(30.0 * (1.0 + 0.1 * rng.standard_normal())),
        trunk_mm=500.0 * seg[0],
        thigh_mm=420.0 * seg[1],
        shank_mm=420.0 * seg[2],
        foot_mm=200.0 * seg[3],
        heel_back_mm=50.0,
        heel_down_mm=55.0,
        trunk_lean_deg=float(4.0 + 0.5 * rng.standard_normal()),
        sway_mm=float(12.0 * (1.0 + 0.1 * rng.standard_normal())),
        z_offsets_mm=z_off,
        coeffs=coeffs,
    )
    # stance foot on the floor: lowest foot marker ~30 mm (marker centre) during mid-stance
    t_stance = heel_strike0_s + period * np.linspace(0.05, 0.5, 46)
    xy = gait_positions(base, t_stance)
    low = np.min(xy[:, 4:6, 1], axis=1)
    base = dataclasses.replace(base, hip_height_mm=float(30.0 - np.median(low)))
    return dataclasses.replace(base, x_mod_coeffs=_stance_correction(base))


def _stance_correction(g: GaitParams, *, n_harmonics: int = 3, strength: float = 0.6) -> NDArray[np.float64]:
    """Fourier coefficients (mm) of a periodic forward shift of the whole body that keeps the heel nearly
    still in foot-flat (8-45 % of the cycle).

    Weighted least squares (small weight and a ridge elsewhere), scaled by ``strength`` so that the hip speed
    varies by about +-20 % over the cycle while the flat foot slides by ~3 cm instead of ~8 cm.
    """
    phase = (np.arange(200) + 0.5) / 200
    heel_x = gait_positions(g, g.heel_strike0_s + phase * g.stride_period_s)[:, 4, 0]
    flat = (phase > 0.08) & (phase < 0.45)
    target = np.where(flat, heel_x[flat].mean() - heel_x, 0.0)
    weight = np.where(flat, 1.0, 0.05)
    k = np.arange(1, n_harmonics + 1)
    design = np.concatenate(
        [np.cos(2 * np.pi * phase[:, None] * k), np.sin(2 * np.pi * phase[:, None] * k)], axis=1
    )
    lhs = design.T @ (weight[:, None] * design) + 1e-3 * np.eye(2 * n_harmonics)
    sol = np.linalg.solve(lhs, design.T @ (weight * target))
    coeffs = np.zeros(2 * n_harmonics + 1)
    coeffs[1::2], coeffs[2::2] = sol[:n_harmonics], sol[n_harmonics:]
    return strength * coeffs


def _rod_params(cfg: SimulationConfig, orientation: str, t_centre_s: float) -> RodParams:
    rng = np.random.default_rng([cfg.seed, 3, ROD_ORIENTATIONS.index(orientation)])
    return RodParams(
        orientation=orientation,
        length_mm=float(cfg.rod_length_mm),
        speed_mm_s=float(cfg.rod_speed_mm_s * (1.0 + 0.05 * rng.standard_normal())),
        x_centre_mm=0.0,
        t_centre_s=float(t_centre_s),
        y_centre_mm=float(1000.0 + 30.0 * rng.standard_normal()),
        z_centre_mm=float(20.0 * rng.standard_normal()),
        bob_mm=float(rng.uniform(10.0, 18.0)),
        bob_hz=float(rng.uniform(1.6, 2.2)),
        bob_phase_rad=float(rng.uniform(0, 2 * np.pi)),
        wobble_deg=(float(rng.uniform(2.0, 4.0)), float(rng.uniform(2.0, 4.0))),
        wobble_hz=(float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.3, 0.8))),
        wobble_phase_rad=(float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, 2 * np.pi))),
    )


def _positions_fn(trial: TrialPlan, plan_cp: NDArray[np.float64]) -> Callable[[NDArray[np.float64]], NDArray]:
    if isinstance(trial.motion, GaitParams):
        params_g = trial.motion
        return lambda t: gait_positions(params_g, t)
    if isinstance(trial.motion, RodParams):
        params_r = trial.motion
        return lambda t: rod_positions(params_r, t)
    if isinstance(trial.motion, RecordedMotion):
        recorded = trial.motion
        return lambda t: recorded_positions(recorded, t)
    return lambda t: np.broadcast_to(plan_cp, (len(np.atleast_1d(t)), *plan_cp.shape)).copy()


def _n_frames(
    window_end_s: float, t0: Sequence[float], fps: Sequence[float], fields: int = 1
) -> tuple[int, ...]:
    """Frames of each camera up to the window's end (interlaced, ``fields=2``: both fields inside it)."""
    lag = (fields - 1) / fields
    return tuple(int(np.floor((window_end_s - a) * f - lag + 1e-9)) + 1 for a, f in zip(t0, fps, strict=True))


def _trial_specs(cfg: SimulationConfig, t0: list[float], fps: list[float], *, short: bool) -> list[TrialPlan]:
    """Trials with their windows and motion (cameras not needed)."""
    start = max(0.0, max(t0))
    first = min(0.0, min(t0))
    trials = [
        TrialPlan(
            "calib",
            "calibration",
            None,
            (),
            (0.0, (cfg.calib_frames - 1) / min(fps)),
            (cfg.calib_frames,) * len(fps),
            None,
        )
    ]
    recorded = _recorded_gait(cfg, cfg.gait_trc, start, first) if cfg.gait_trc is not None else None

    def n_frames(end: float) -> tuple[int, ...]:
        return _n_frames(end, t0, fps, cfg.fields_per_frame)

    for i in range(cfg.gait_trials):
        if recorded is not None:
            motion, end_full = recorded
            end = min(start + _SHORT_WINDOW_S, end_full) if short else end_full
        else:
            hs0 = start + _GAIT_PAD_S
            # the full-length window fixes the motion (centre of the walk), so short trials are sub-windows
            probe = _gait_params(cfg, i, 0.0, hs0)
            end_full = hs0 + cfg.strides * probe.stride_period_s + _GAIT_PAD_S
            motion = _gait_params(cfg, i, 0.5 * (first + end_full), hs0)
            end = start + _SHORT_WINDOW_S if short else end_full
        trials.append(
            TrialPlan(f"gait{i + 1:02d}", "gait", None, GAIT_MARKERS, (start, end), n_frames(end), motion)
        )
    for o in cfg.rod_orientations:
        end_full = start + _ROD_WINDOW_S
        params_r = _rod_params(cfg, o, 0.5 * (first + end_full))
        end = start + _SHORT_WINDOW_S if short else end_full
        trials.append(TrialPlan(f"rod_{o}", "rod", o, ROD_MARKERS, (start, end), n_frames(end), params_r))
    return trials


def _recorded_gait(
    cfg: SimulationConfig, path: str, start: float, first: float
) -> tuple[RecordedMotion, float]:
    """The recorded walk placed in the reference clock, and the end of its full-length window (s).

    The first sample is at ``first - exposure_s / 2`` (the earliest exposure of any camera); the window ends
    half an exposure before the last sample, so every exposure sub-time lies inside the recording.
    """
    walk = load_recorded_walk(path, markers=tuple(cfg.gait_trc_markers))
    shift = first - cfg.exposure_s / 2.0
    end_full = shift + float(walk.times_s[-1]) - cfg.exposure_s / 2.0
    if end_full - start < 0.4:
        raise ConfigError(
            f"simulation: gait_trc {path}: the recording ({walk.times_s[-1]:.2f} s) leaves only "
            f"{max(end_full - start, 0.0):.2f} s that every camera records (need >= 0.4 s; smaller offsets?)"
        )
    motion = place_recording(walk, time_shift_s=shift, t_centre_s=0.5 * (first + end_full))
    return motion, end_full


def _recorded_times(
    trial: TrialPlan, t0: Sequence[float], fps: Sequence[float], exposure_s: float, fields: int = 1
) -> NDArray:
    """All reference-clock times any camera exposes during the trial, shape (K,) s."""
    out = []
    for a, f, n in zip(t0, fps, trial.n_frames, strict=True):
        t = a + np.arange(n * fields) / (f * fields)
        out += [t - exposure_s / 2, t, t + exposure_s / 2]
    return np.concatenate(out)


def _extrinsics(
    cfg: SimulationConfig, heights: NDArray[np.float64], span_deg: float, pts: NDArray[np.float64]
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]], float]:
    """Camera centres and rotations, and the focal length (px at 320x240) that fits ``pts`` (K, 3) mm.

    Cameras stand at azimuths spread over ``span_deg`` about +Z, ``camera_distance_mm`` from the volume
    centre, and are panned/tilted (no roll) so that the image of ``pts`` is centred (best use of the view);
    the focal length keeps every point 10 px inside a 320x240 image.
    """
    n = len(heights)
    azimuth = np.deg2rad(np.linspace(-span_deg / 2, span_deg / 2, n))
    centres, rotations = [], []
    f_ref = np.inf
    for a, h in zip(azimuth, heights, strict=True):
        dy = h - VOLUME_CENTRE_MM[1]
        if abs(dy) >= cfg.camera_distance_mm:
            raise ConfigError("simulation: camera height differs from 1 m by more than the camera distance")
        dh = np.sqrt(cfg.camera_distance_mm**2 - dy**2)
        c = np.array([dh * np.sin(a), h, dh * np.cos(a)])
        r = look_at(c, VOLUME_CENTRE_MM)
        for _ in range(3):
            cam = (pts - c) @ r.T
            if np.any(cam[:, 2] <= 100.0):
                raise ConfigError("simulation: a scene point is behind or too close to a camera")
            xn = cam[:, :2] / cam[:, 2:3]
            mid = 0.5 * (xn.max(axis=0) + xn.min(axis=0))
            r = look_at(c, c + r.T @ np.array([mid[0], mid[1], 1.0]))
        cam = (pts - c) @ r.T
        xn = np.abs(cam[:, :2] / cam[:, 2:3]).max(axis=0)
        f_ref = min(f_ref, (159.5 - _FIT_MARGIN_PX) / xn[0], (119.5 - _FIT_MARGIN_PX) / xn[1])
        centres.append(c)
        rotations.append(r)
    return centres, rotations, float(f_ref)


def plan_study(cfg: SimulationConfig | None = None) -> StudyPlan:
    """Plan a simulated study: cameras, clocks, trials and motion, without rendering anything.

    Cheap (milliseconds); raises ``ConfigError`` when the configuration is invalid or the geometry fails its
    checks (a marker leaves an image, control points closer than 8 px at 320x240).

    Parameters
    ----------
    cfg : SimulationConfig, optional
        Defaults to the demo study.

    Returns
    -------
    StudyPlan
    """
    cfg = cfg or SimulationConfig()
    fps, off = _validate(cfg)
    n = cfg.n_cameras
    t0 = [o / f for o, f in zip(off, fps, strict=True)]
    names = _camera_names(n)
    cp = _control_points()  # the box is what matters for the field of view; the staggers are chosen below
    trials = _trial_specs(cfg, t0, fps, short=cfg.short)
    full = trials if not cfg.short else _trial_specs(cfg, t0, fps, short=False)

    heights = np.asarray(
        cfg.camera_heights_mm if cfg.camera_heights_mm is not None else np.linspace(1200, 1500, n)
    )
    if len(set(np.round(heights, 6))) < n:
        raise ConfigError(f"simulation: camera heights must differ, got {heights.tolist()}")
    content = [cp]
    for trial in full[1:]:
        pos = _positions_fn(trial, cp)(_recorded_times(trial, t0, fps, cfg.exposure_s, cfg.fields_per_frame))
        content.append(pos.reshape(-1, 3))
    pts = np.concatenate(content)
    # the centring pans the cameras a little: correct the azimuth span until the axes converge as asked
    span = min(cfg.convergence_deg * (n - 1), _MAX_SPAN_DEG)
    target = span
    for _ in range(4):
        centres, rotations, f_ref = _extrinsics(cfg, heights, span, pts)
        outer = np.degrees(np.arccos(np.clip(rotations[0][2] @ rotations[-1][2], -1.0, 1.0)))
        span += target - outer
    scale = min(cfg.width_px / 320.0, cfg.height_px / 240.0)
    f = float(f_ref * scale)
    k = np.array([[f, 0.0, (cfg.width_px - 1) / 2.0], [0.0, f, (cfg.height_px - 1) / 2.0], [0.0, 0.0, 1.0]])
    cameras = tuple(
        CameraModel(
            name=names[i],
            width_px=cfg.width_px,
            height_px=cfg.height_px,
            fps=fps[i],
            t0_s=t0[i],
            offset_frames=off[i],
            K=k,
            R=rotations[i],
            centre_mm=centres[i],
            k1=float(cfg.k1),
        )
        for i in range(n)
    )
    cp_names, cp = _choose_control_points(cfg, cameras)
    trials = [dataclasses.replace(t, markers=cp_names) if t.kind == "calibration" else t for t in trials]
    fps_doc: Any = (
        (int(fps[0]) if float(fps[0]).is_integer() else fps[0])
        if len(set(fps)) == 1
        else dict(zip(names, fps, strict=True))
    )
    study = {
        "name": cfg.name or "demo",
        "cameras": names,
        "fps": fps_doc,
        "calibration": {
            "trial": "calib",
            "control_points": "control_points.csv",
            "clicks": "calibration_clicks.csv",
        },
        "markers": list(GAIT_MARKERS),
        "rod": {"length_mm": float(cfg.rod_length_mm), "markers": list(ROD_MARKERS)},
    }
    if cfg.interlaced is not None:
        study["interlaced"] = cfg.interlaced
    plan = StudyPlan(
        config=cfg,
        study=study,
        trials=tuple(trials),
        cameras=cameras,
        control_points=cp_names,
        control_points_mm=cp,
    )
    _check_geometry(plan)
    return plan


def _check_geometry(plan: StudyPlan) -> None:
    """ConfigError unless all true projections are >= 3 px inside every image and control points apart."""
    cfg = plan.config
    scale = min(cfg.width_px / 320.0, cfg.height_px / 240.0)
    for cam_name, ok in clicked_points(plan).items():
        if ok.sum() < _MIN_CLICKED:
            raise ConfigError(
                f"simulation: only {int(ok.sum())} control points are {_MIN_CP_SEPARATION_PX * scale:.0f} px "
                f"apart from all others in camera {cam_name} (need {_MIN_CLICKED})"
            )
    for trial in plan.trials:
        df = truth_projections(plan, trial.name)
        lo = -0.5 + _CHECK_MARGIN_PX
        bad = (
            (df["u_px"] < lo)
            | (df["v_px"] < lo)
            | (df["u_px"] > cfg.width_px - 0.5 - _CHECK_MARGIN_PX)
            | (df["v_px"] > cfg.height_px - 0.5 - _CHECK_MARGIN_PX)
        )
        if bad.any():
            row = df[bad].iloc[0]
            raise ConfigError(
                f"simulation: trial {trial.name}: marker {row['marker']} leaves camera {row['camera']} "
                f"at frame {row['frame']} (u={row['u_px']:.1f}, v={row['v_px']:.1f} px)"
            )


# ------------------------------------------------------------------------------------------- truth functions


def _as_plan(plan_or_cfg: StudyPlan | SimulationConfig) -> StudyPlan:
    return plan_or_cfg if isinstance(plan_or_cfg, StudyPlan) else plan_study(plan_or_cfg)


def marker_positions(
    plan_or_cfg: StudyPlan | SimulationConfig, trial: str, times_s: NDArray[np.float64]
) -> NDArray[np.float64]:
    """True 3D marker positions of a trial at any times.

    Parameters
    ----------
    plan_or_cfg : StudyPlan or SimulationConfig
    trial : str
        Trial name.
    times_s : ndarray, shape (T,)
        Reference-clock times, s.

    Returns
    -------
    ndarray, shape (T, M, 3)
        mm, markers in the trial's order (``plan.trial(trial).markers``; calibration: control points).
    """
    plan = _as_plan(plan_or_cfg)
    return _positions_fn(plan.trial(trial), plan.control_points_mm)(np.atleast_1d(np.asarray(times_s, float)))


def joint_angles(
    plan_or_cfg: StudyPlan | SimulationConfig, trial: str, times_s: NDArray[np.float64]
) -> dict[str, NDArray[np.float64]]:
    """True hip, knee and ankle angles of a gait trial (deg, keys ``hip``, ``knee``, ``ankle``, each (T,)).

    The definitions are those of :func:`kinesync.sim.motion.sagittal_angles` (which recovers them exactly from
    :func:`marker_positions`). Model gait: the model's curves; recorded gait (``gait_trc``): the same
    definitions applied to the true (interpolated) marker positions, so only times inside the recording.
    """
    plan = _as_plan(plan_or_cfg)
    motion = plan.trial(trial).motion
    t = np.atleast_1d(np.asarray(times_s, float))
    if isinstance(motion, RecordedMotion):
        return sagittal_angles(recorded_positions(motion, t))
    if not isinstance(motion, GaitParams):
        raise ValueError(f"trial {trial!r} is not a gait trial")
    return gait_angles(motion, t)


def _images_per_frame(plan: StudyPlan, trial: str) -> int:
    """2 in an interlaced motion trial (fields), else 1 (the static calibration trial stays per frame)."""
    return plan.config.fields_per_frame if plan.trial(trial).kind != "calibration" else 1


def sample_rate(plan: StudyPlan, trial: str, camera: str) -> float:
    """Images per second of ``camera`` in ``trial``: its fps, or twice it (fields) in an interlaced motion
    trial."""
    return plan.camera(camera).fps * _images_per_frame(plan, trial)


def frame_times(plan: StudyPlan, trial: str, camera: str) -> NDArray[np.float64]:
    """Reference-clock mid-exposure times (N,) s of every image camera ``camera`` records in ``trial``:
    its frames, or its fields (2 per frame, in exposure order) in an interlaced motion trial."""
    cam_index = plan.camera_names.index(camera)
    per = _images_per_frame(plan, trial)
    n = plan.trial(trial).n_frames[cam_index] * per
    return plan.cameras[cam_index].t0_s + np.arange(n) / sample_rate(plan, trial, camera)


def truth_projections(plan_or_cfg: StudyPlan | SimulationConfig, trial: str) -> pd.DataFrame:
    """The truth table of a trial (the content of ``truth/<trial>/projections.parquet``).

    Returns
    -------
    DataFrame
        camera, frame (int64), time_s (camera clock), time_ref_s (reference clock), marker, u_px, v_px, x_mm,
        y_mm, z_mm; sorted by camera (study order), marker (trial order), frame. In an interlaced motion
        trial a row per field: ``frame`` is the field index (2k, 2k + 1 in frame k, exposure order).
    """
    plan = _as_plan(plan_or_cfg)
    tp = plan.trial(trial)
    markers = tp.markers
    frames = []
    for cam in plan.cameras:
        t_ref = frame_times(plan, trial, cam.name)
        rate = sample_rate(plan, trial, cam.name)
        pos = marker_positions(plan, trial, t_ref)  # (N, M, 3)
        uv = cam.project(pos)
        n, m = pos.shape[:2]
        k = np.arange(n)
        frames.append(
            pd.DataFrame(
                {
                    "camera": cam.name,
                    "frame": np.tile(k, m).astype(np.int64),
                    "time_s": np.tile(k / rate, m),
                    "time_ref_s": np.tile(t_ref, m),
                    "marker": np.repeat(np.asarray(markers, dtype=object), n),
                    "u_px": uv[:, :, 0].T.ravel(),
                    "v_px": uv[:, :, 1].T.ravel(),
                    "x_mm": pos[:, :, 0].T.ravel(),
                    "y_mm": pos[:, :, 1].T.ravel(),
                    "z_mm": pos[:, :, 2].T.ravel(),
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


# ---------------------------------------------------------------------------------------------------- writing


def background_image(plan: StudyPlan, camera: str) -> NDArray[np.float32]:
    """The static background (H, W) float32 grey levels of a camera (before markers, noise and JPEG)."""
    i = plan.camera_names.index(camera)
    cfg = plan.config
    return background(cfg.width_px, cfg.height_px, np.random.default_rng([cfg.seed, 5, i]))


def _json_dump(obj: Any, path: Path) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


def _motion_json(trial: TrialPlan) -> dict[str, Any]:
    doc: dict[str, Any] = {"window_s": list(trial.window_s), "n_frames": list(trial.n_frames)}
    if isinstance(trial.motion, RecordedMotion):
        doc.update(trial.motion.to_json())
    elif trial.motion is not None:
        for f in dataclasses.fields(trial.motion):
            v = getattr(trial.motion, f.name)
            if isinstance(v, dict):
                v = {k: np.asarray(x).tolist() for k, x in v.items()}
            elif isinstance(v, np.ndarray | tuple):
                v = np.asarray(v).tolist()
            doc[f.name] = v
    return doc


def gait_truth(plan: StudyPlan, trial: str) -> dict[str, Any]:
    """Gait events and parameters of a gait trial (the content of ``truth/<trial>/gait.json``).

    Returns
    -------
    dict
        heel_strikes_s (reference clock, within the union of the cameras' recordings), heel_strikes_common_s
        (within the window every camera records), full_strides_common, stride_period_s, speed_mm_s,
        stride_length_mm, cadence_steps_min, window_s, segments_mm.

        Recorded gait (``gait_trc``) has no model events: heel strikes are the heel marker's vertical
        minima in the recording (:func:`kinesync.sim.recorded.heel_minima`, a contact estimate good to a few
        tens of ms), stride_period_s their mean spacing (None with fewer than two), speed_mm_s the hip's mean
        forward speed over the recording, segments_mm median marker distances; plus ``model``
        ("recorded"), ``source`` and ``heel_strikes_method``.
    """
    tp = plan.trial(trial)
    g = tp.motion
    first = min(c.t0_s for c in plan.cameras)
    end = max(c.t0_s + (n - 1) / c.fps for c, n in zip(plan.cameras, tp.n_frames, strict=True))
    if isinstance(g, RecordedMotion):
        return _recorded_gait_truth(g, tp, first, end)
    if not isinstance(g, GaitParams):
        raise ValueError(f"trial {trial!r} is not a gait trial")
    common = g.heel_strikes(*tp.window_s)
    return {
        "heel_strikes_s": g.heel_strikes(first, end).tolist(),
        "heel_strikes_common_s": common.tolist(),
        "full_strides_common": max(len(common) - 1, 0),
        "stride_period_s": g.stride_period_s,
        "speed_mm_s": g.speed_mm_s,
        "stride_length_mm": g.speed_mm_s * g.stride_period_s,
        "cadence_steps_min": 120.0 / g.stride_period_s,
        "window_s": list(tp.window_s),
        "segments_mm": {"trunk": g.trunk_mm, "thigh": g.thigh_mm, "shank": g.shank_mm, "foot": g.foot_mm},
    }


def _recorded_gait_truth(g: RecordedMotion, tp: TrialPlan, first: float, end: float) -> dict[str, Any]:
    """:func:`gait_truth` of a recorded walk (what the recording tells, no model events)."""
    p = g.positions_mm
    strikes = heel_minima(g.times_s, p[:, GAIT_MARKERS.index("heel"), 1])
    period = float(np.mean(np.diff(strikes))) if len(strikes) >= 2 else None
    hip_x = p[:, GAIT_MARKERS.index("hip"), 0]
    speed = float((hip_x[-1] - hip_x[0]) / (g.times_s[-1] - g.times_s[0]))
    common = strikes[(strikes >= tp.window_s[0]) & (strikes <= tp.window_s[1])]

    def seg(a: str, b: str) -> float:
        d = p[:, GAIT_MARKERS.index(a)] - p[:, GAIT_MARKERS.index(b)]
        return float(np.median(np.linalg.norm(d, axis=1)))

    return {
        "model": "recorded",
        "source": g.source,
        "heel_strikes_method": "heel marker vertical minima (prominence >= 5 mm, lower 20 % of its range)",
        "heel_strikes_s": strikes[(strikes >= first) & (strikes <= end)].tolist(),
        "heel_strikes_common_s": common.tolist(),
        "full_strides_common": max(len(common) - 1, 0),
        "stride_period_s": period,
        "speed_mm_s": speed,
        "stride_length_mm": None if period is None else speed * period,
        "cadence_steps_min": None if period is None else 120.0 / period,
        "window_s": list(tp.window_s),
        "segments_mm": {
            "trunk": seg("shoulder", "hip"),
            "thigh": seg("hip", "knee"),
            "shank": seg("knee", "ankle"),
            "foot": seg("heel", "toe"),
        },
    }


def _write_study(root: Path, plan: StudyPlan) -> None:
    cfg = plan.config
    (root / "study.yaml").write_text(yaml.safe_dump(plan.study, sort_keys=False))
    (root / "trials.tsv").write_text(plan.trials_tsv())
    pd.DataFrame(
        {
            "point": plan.control_points,
            "X": plan.control_points_mm[:, 0],
            "Y": plan.control_points_mm[:, 1],
            "Z": plan.control_points_mm[:, 2],
        }
    ).to_csv(root / "control_points.csv", index=False)
    clicks = []
    clickable = clicked_points(plan)
    for i, cam in enumerate(plan.cameras):
        rng = np.random.default_rng([cfg.seed, 4, i])
        uv = cam.project(plan.control_points_mm) + rng.normal(
            0.0, cfg.click_sigma_px, plan.control_points_mm[:, :2].shape
        )
        ok = clickable[cam.name]
        clicks.append(
            pd.DataFrame(
                {
                    "camera": cam.name,
                    "point": np.asarray(plan.control_points, dtype=object)[ok],
                    "u": uv[ok, 0].round(1),
                    "v": uv[ok, 1].round(1),
                }
            )
        )
    pd.concat(clicks).to_csv(root / "calibration_clicks.csv", index=False, float_format="%.1f")

    truth = root / "truth"
    truth.mkdir()
    _json_dump(cfg.to_json(), truth / "config.json")
    _json_dump(
        {"reference": plan.cameras[0].name, "cameras": [c.to_json() for c in plan.cameras]},
        truth / "cameras.json",
    )
    _json_dump(
        {"points": list(plan.control_points), "xyz_mm": plan.control_points_mm.tolist()},
        truth / "control_points.json",
    )
    backgrounds = [background_image(plan, name) for name in plan.camera_names]
    radius = cfg.marker_diameter_mm / 2.0
    for trial in plan.trials:
        tdir = truth / trial.name
        tdir.mkdir()
        truth_projections(plan, trial.name).to_parquet(tdir / "projections.parquet", index=False)
        _json_dump(_motion_json(trial), tdir / "motion.json")
        if trial.kind == "gait":
            _json_dump(gait_truth(plan, trial.name), tdir / "gait.json")
        elif trial.kind == "rod":
            _json_dump(
                {
                    "length_mm": cfg.rod_length_mm,
                    "orientation": trial.orientation,
                    "ends": {
                        "vertical": {"A": "top", "B": "bottom"},
                        "progressional": {"A": "rear (-X)", "B": "front (+X)"},
                        "lateral": {"A": "left (-Z, far from the cameras)", "B": "right (+Z, camera side)"},
                    }[trial.orientation],
                },
                tdir / "rod.json",
            )
        vdir = root / "raw" / trial.name
        vdir.mkdir(parents=True)
        positions = _positions_fn(trial, plan.control_points_mm)
        for ci, cam in enumerate(plan.cameras):
            times = frame_times(plan, trial.name, cam.name)
            if trial.kind == "calibration":  # static: render once, reuse for every frame
                once = render_patches(
                    cam,
                    positions,
                    times[:1],
                    marker_radius_mm=radius,
                    exposure_s=0.0,
                    n_exposure=1,
                    supersample=cfg.supersample,
                )
                patches = dataclasses.replace(
                    once,
                    corner=np.repeat(once.corner, len(times), axis=0),
                    alpha=np.repeat(once.alpha, len(times), axis=0),
                    radiance=np.repeat(once.radiance, len(times), axis=0),
                    depth_mm=np.repeat(once.depth_mm, len(times), axis=0),
                )
            else:
                patches = render_patches(
                    cam,
                    positions,
                    times,
                    marker_radius_mm=radius,
                    exposure_s=cfg.exposure_s,
                    n_exposure=cfg.exposure_samples,
                    supersample=cfg.supersample,
                )
            # noise seeded by trial name and camera: a trial's files do not depend on the other trials
            rng = np.random.default_rng([cfg.seed, 6, zlib.crc32(trial.name.encode()), ci])
            frames = compose_frames(backgrounds[ci], patches, noise_sigma=cfg.noise_sigma, rng=rng)
            if trial.kind != "calibration" and cfg.interlaced is not None:
                frames = interlace(frames, first=cfg.interlaced)
            write_avi(vdir / f"{cam.name}.avi", frames, fps=cam.fps, quality=cfg.jpeg_quality)


def simulate_study(
    path: str | os.PathLike[str], cfg: SimulationConfig | None = None, *, overwrite: bool = False
) -> StudyPlan:
    """Write a complete simulated study folder (videos, CSVs, study.yaml, trials.tsv and ``truth/``).

    Everything is written into a temporary folder next to ``path`` and renamed at the end, so an error never
    leaves a half-written study. The same config gives byte-identical files.

    Parameters
    ----------
    path : path-like
        The study folder to create.
    cfg : SimulationConfig, optional
        Defaults to the demo study.
    overwrite : bool
        Replace an existing folder at ``path`` (otherwise ``FileExistsError``).

    Returns
    -------
    StudyPlan
        The plan (``plan_study(cfg)``) of what was written.
    """
    cfg = cfg or SimulationConfig()
    path = Path(path)
    plan = plan_study(cfg)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass overwrite=True / --force to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        _write_study(tmp, plan)
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return plan


# -------------------------------------------------------------------------------------------------------- CLI


def _parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 320x240, got {text!r}") from None
    return w, h


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m kinesync.simulate OUT [options]``; returns the exit status."""
    d = SimulationConfig()
    ap = argparse.ArgumentParser(
        prog="kinesync-simulate", description="Write a simulated gait study with truth."
    )
    ap.add_argument("out", type=Path, help="study folder to create")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--name", default=None, help="study name (default: the folder name if valid, else demo)")
    ap.add_argument("--resolution", type=_parse_resolution, default=(d.width_px, d.height_px), help="WxH px")
    ap.add_argument("--cameras", type=int, default=d.n_cameras, help="number of cameras")
    ap.add_argument("--offset-frames", type=float, nargs="+", default=None, help="start offsets, frames")
    ap.add_argument("--fps", type=float, nargs="+", default=None, help="frame rate(s), Hz")
    ap.add_argument("--gait-trials", type=int, default=d.gait_trials)
    ap.add_argument("--rods", nargs="*", default=list(d.rod_orientations), help="rod orientations")
    ap.add_argument("--k1", type=float, default=d.k1, help="radial distortion")
    ap.add_argument("--noise", type=float, default=d.noise_sigma, help="pixel noise sigma, grey levels")
    ap.add_argument("--jpeg-quality", type=int, default=d.jpeg_quality)
    ap.add_argument("--gait-trc", default=None, help="TRC file of a recorded walk for the gait trials")
    ap.add_argument(
        "--gait-trc-markers",
        nargs=6,
        default=list(d.gait_trc_markers),
        metavar="NAME",
        help="the TRC's shoulder, hip, knee, ankle, heel and toe markers (default: %(default)s)",
    )
    ap.add_argument(
        "--interlaced", choices=INTERLACED, default=None, help="interlaced video, this field first"
    )
    ap.add_argument("--short", action="store_true", help="short trials (fast)")
    ap.add_argument("--force", action="store_true", help="replace an existing folder")
    args = ap.parse_args(argv)
    n = args.cameras
    if args.offset_frames is not None:
        offsets = tuple(args.offset_frames)
    elif n == 2:
        offsets = d.offset_frames
    else:
        base = (7.37, -3.62)
        offsets = tuple(base[i % 2] * (1 + i // 2) for i in range(n - 1))
    fps: float | tuple[float, ...] = (
        d.fps if args.fps is None else (args.fps[0] if len(args.fps) == 1 else tuple(args.fps))
    )
    name = args.name
    if name is None:
        name = args.out.name if re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]*", args.out.name) else None
    cfg = SimulationConfig(
        seed=args.seed,
        name=name,
        width_px=args.resolution[0],
        height_px=args.resolution[1],
        n_cameras=n,
        fps=fps,
        offset_frames=offsets,
        gait_trials=args.gait_trials,
        rod_orientations=tuple(args.rods),
        k1=args.k1,
        noise_sigma=args.noise,
        jpeg_quality=args.jpeg_quality,
        short=args.short,
        gait_trc=args.gait_trc,
        gait_trc_markers=tuple(args.gait_trc_markers),
        interlaced=args.interlaced,
    )
    try:
        plan = simulate_study(args.out, cfg, overwrite=args.force)
    except (ConfigError, FileExistsError) as exc:
        print(f"kinesync-simulate: error: {exc}")
        return 2
    print(f"wrote {args.out} ({len(plan.trials)} trials, cameras {plan.camera_names})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
