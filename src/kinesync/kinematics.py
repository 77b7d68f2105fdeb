"""Sagittal-plane joint kinematics of gait: hip, knee and ankle angles, heel strikes, gait-cycle curves.

Input is a 3D table (design.md: ``frame``, ``time_s`` reference clock, ``marker``, ``x_mm``, ``y_mm``,
``z_mm``, ...) with the right-side markers ``shoulder``, ``hip``, ``knee``, ``ankle``, ``heel``, ``toe``.
Lab frame: X walking direction, Y up, Z lateral. Angles use only X and Y (the markers are projected onto the
sagittal X-Y plane).

Sign conventions (deg; the same as the simulator, :mod:`kinesync.sim.motion`). With ``signed(a, b) =
atan2(a_x b_y - a_y b_x, a . b)`` the signed angle from vector ``a`` to ``b`` in the X-Y plane, for walking
in +X:

- **hip** = ``signed(trunk, thigh)``, trunk = shoulder -> hip, thigh = hip -> knee. **Flexion positive**
  (knee forward of the prolonged trunk line), extension negative.
- **knee** = ``signed(shank, thigh)``, shank = knee -> ankle. **Flexion positive** (0 = straight leg).
- **ankle** = ``signed(shank, foot) - 90``, foot = heel -> toe. **Dorsiflexion positive** (toe up towards
  the shank), plantarflexion negative; 0 when the foot line is perpendicular to the shank.

A walker going in -X is mirrored (X -> -X) before the angles are taken, so flexion stays positive whichever
way the subject walks. The direction is the sign of the hip's mean X velocity (:func:`walking_direction`).

Heel strikes (:func:`heel_strikes`) use the heel's forward velocity, a variant of the foot-velocity methods
of O'Connor et al. (2007, Gait Posture 25:469) and Zeni et al. (2008, Gait Posture 27:710): the heel swings
forward at about three times the walking speed, and at initial contact its forward velocity collapses to ~0
within a few tens of ms. A heel strike is the first instant after each swing-phase peak of the heel's
forward velocity at which that velocity falls below ``threshold`` (default 5 %) of the typical swing peak.
The velocity is the derivative of a cubic spline through the heel's forward coordinate, evaluated on a fine
grid, so the event is sub-frame. Measured: at 25 Hz on the simulator 8-22 ms after its phase-0 events (12
walks, 1 mm noise); on real gait within 1 frame of the recorded foot-strike events (Vicon ``HC050A11`` at
100 Hz; Qualisys ``RHS`` events at 200 Hz), where 10 % would be 1-3 frames early. Unlike the heel-height
minimum it needs no floor level, and unlike the Zeni heel-minus-pelvis maximum it needs no pelvis marker.
A single bad heel sample (a 10 cm jump) neither adds nor removes a strike: swing peaks must be broad (at
least 2 frames wide at half prominence) and the heel must be in the lower 40 % of its height range.

Parquet layout of ``results/<study>/kinematics/<trial>.parquet`` (:func:`kinematics_long`): one long table
with the columns ``table`` (str), ``stride`` (int64, -1 = none), ``frame`` (int64, -1 = none), ``time_s``
(float64, reference clock), ``percent`` (float64, % gait cycle), ``hip_deg``, ``knee_deg``, ``ankle_deg``
(float64), where ``table`` is

- ``"angles"``: one row per frame (``frame``, ``time_s``, angles; ``stride``/``percent`` = the stride the
  frame falls in and its % of the cycle, or -1/NaN outside every full stride);
- ``"cycles"``: one row per stride x percent (``stride``, ``percent``, ``time_s`` of that point, angles);
- ``"mean"`` and ``"sd"``: one row per percent, the mean and SD over strides in the angle columns;
- ``"strikes"``: one row per heel strike (``stride`` = index of the stride it starts, ``time_s``; angles
  NaN).

:func:`split_kinematics` turns it back into the four tables of :func:`kinematics_table`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.signal import find_peaks

from kinesync.errors import TrackError

__all__ = [
    "JOINTS",
    "ROLES",
    "cycle_summary",
    "heel_strikes",
    "kinematics_long",
    "kinematics_table",
    "normalise_cycles",
    "sagittal_angles",
    "split_kinematics",
    "walking_direction",
]

#: Marker roles, in the order used internally.
ROLES: tuple[str, ...] = ("shoulder", "hip", "knee", "ankle", "heel", "toe")
#: Joints, in column order.
JOINTS: tuple[str, ...] = ("hip", "knee", "ankle")
_ANGLE_COLUMNS = [f"{j}_deg" for j in JOINTS]
_LONG_COLUMNS = ["table", "stride", "frame", "time_s", "percent", *_ANGLE_COLUMNS]
_MIN_HIP_SPEED_MM_S = 100.0  # slower than this (treadmill) -> direction from the foot (heel -> toe) instead


def _role_names(markers: Mapping[str, str] | None) -> dict[str, str]:
    """Role -> marker name in the table (identity by default)."""
    names = {r: r for r in ROLES}
    if markers is not None:
        unknown = set(markers) - set(ROLES)
        if unknown:
            raise ValueError(f"unknown marker roles {sorted(unknown)}; the roles are {list(ROLES)}")
        names.update(markers)
    return names


def _wide(
    points: pd.DataFrame, names: Mapping[str, str], source: str
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Frames (F,), times (F,) s and positions (F, 6, 3) mm of the roles (NaN where a marker has no row)."""
    missing_cols = {"frame", "time_s", "marker", "x_mm", "y_mm", "z_mm"} - set(points.columns)
    if missing_cols:
        raise TrackError(f"{source}: the 3D table lacks the columns {sorted(missing_cols)}")
    frame = points["frame"].to_numpy(dtype=np.int64)
    frames, row_frame = np.unique(frame, return_inverse=True)
    times = np.full(len(frames), np.nan)
    times[row_frame] = points["time_s"].to_numpy(dtype=float)
    xyz = np.full((len(frames), len(ROLES), 3), np.nan)
    marker = points["marker"].astype(str).to_numpy()
    values = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    for i, role in enumerate(ROLES):
        rows = marker == names[role]
        xyz[row_frame[rows], i] = values[rows]
    return frames, times, xyz


def _direction_from(times_s: NDArray[np.float64], xyz_mm: NDArray[np.float64], source: str) -> int:
    """+1 (walking in +X) or -1 from the hip's mean X velocity, else from the foot's pointing direction."""
    hip_x = xyz_mm[:, ROLES.index("hip"), 0]
    ok = np.isfinite(hip_x) & np.isfinite(times_s)
    if ok.sum() >= 2:
        t, x = times_s[ok], hip_x[ok]
        speed = np.polyfit(t - t.mean(), x, 1)[0]  # least-squares mean velocity, mm/s
        if abs(speed) >= _MIN_HIP_SPEED_MM_S:
            return 1 if speed > 0 else -1
    foot_x = xyz_mm[:, ROLES.index("toe"), 0] - xyz_mm[:, ROLES.index("heel"), 0]
    foot_x = foot_x[np.isfinite(foot_x)]
    if len(foot_x) == 0:
        raise TrackError(
            f"{source}: cannot tell the walking direction: no frame has the hip, or the heel and the toe"
        )
    return 1 if np.median(foot_x) >= 0 else -1


def walking_direction(
    points: pd.DataFrame, /, *, markers: Mapping[str, str] | None = None, source: str = "<points>"
) -> int:
    """Walking direction along lab X.

    Parameters
    ----------
    points : DataFrame
        3D table (``frame``, ``time_s``, ``marker``, ``x_mm``, ``y_mm``, ``z_mm``).
    markers : mapping, optional
        Role (``shoulder``, ``hip``, ``knee``, ``ankle``, ``heel``, ``toe``) -> marker name in the table.
    source : str
        Name of the table (its file) for error messages.

    Returns
    -------
    int
        +1 when the hip moves towards +X on average (least-squares slope of hip X against time), -1
        towards -X. If the hip moves slower than 100 mm/s (treadmill), the sign of the median heel -> toe X.
    """
    _, times, xyz = _wide(points, _role_names(markers), source)
    return _direction_from(times, xyz, source)


def _signed_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Signed angle from a to b in the X-Y plane, deg; a, b shape (F, 2)."""
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return np.rad2deg(np.arctan2(cross, np.sum(a * b, axis=1)))


def sagittal_angles(
    points: pd.DataFrame,
    /,
    *,
    markers: Mapping[str, str] | None = None,
    direction: int | None = None,
    source: str = "<points>",
) -> pd.DataFrame:
    """Hip, knee and ankle angles in the sagittal (X-Y) plane, per frame.

    Parameters
    ----------
    points : DataFrame
        3D table (``frame``, ``time_s``, ``marker``, ``x_mm``, ``y_mm``, ``z_mm``; other columns ignored).
    markers : mapping, optional
        Role -> marker name, for tables whose markers are not called ``shoulder``, ``hip``, ``knee``,
        ``ankle``, ``heel``, ``toe``.
    direction : {+1, -1}, optional
        Walking direction along X; default: detected by :func:`walking_direction`.
    source : str
        Name of the table (its file) for error messages.

    Returns
    -------
    DataFrame
        One row per frame of the table, sorted: ``frame`` int64, ``time_s``, ``hip_deg``, ``knee_deg``,
        ``ankle_deg`` (conventions in the module docstring; NaN where a marker the angle needs is missing).
    """
    frames, times, xyz = _wide(points, _role_names(markers), source)
    sign = _direction_from(times, xyz, source) if direction is None else int(np.sign(direction))
    if sign not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction!r}")
    p = xyz[..., :2] * np.array([sign, 1.0])  # mirror X for walking in -X
    shoulder, hip, knee, ankle, heel, toe = (p[:, i] for i in range(len(ROLES)))
    trunk, thigh, shank, foot = hip - shoulder, knee - hip, ankle - knee, toe - heel
    return pd.DataFrame(
        {
            "frame": frames,
            "time_s": times,
            "hip_deg": _signed_deg(trunk, thigh),
            "knee_deg": _signed_deg(shank, thigh),
            "ankle_deg": _signed_deg(shank, foot) - 90.0,
        }
    )


def _segments(t: NDArray[np.float64], max_step_s: float, min_len: int) -> list[slice]:
    """Contiguous runs of sorted times t without a step longer than max_step_s, at least min_len long."""
    breaks = np.flatnonzero(np.diff(t) > max_step_s) + 1
    edges = np.concatenate([[0], breaks, [len(t)]])
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b - a >= min_len]


def _spaced(
    peaks: NDArray[np.int64], heights: NDArray[np.float64], distance: int
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Keep the highest of any peaks closer than ``distance`` samples (applied after the width test)."""
    keep: list[int] = []
    for j in np.argsort(-heights, kind="stable"):
        if all(abs(int(peaks[j]) - int(peaks[k])) >= distance for k in keep):
            keep.append(int(j))
    order = np.sort(np.asarray(keep, dtype=np.int64))
    return peaks[order], heights[order]


def heel_strikes(
    points: pd.DataFrame,
    /,
    *,
    fps: float,
    marker: str = "heel",
    markers: Mapping[str, str] | None = None,
    direction: int | None = None,
    threshold: float = 0.05,
    min_stride_s: float = 0.5,
    upsample: int = 20,
    source: str = "<points>",
) -> NDArray[np.float64]:
    """Heel-strike times from the heel's forward velocity (method in the module docstring).

    Parameters
    ----------
    points : DataFrame
        3D table (``frame``, ``time_s``, ``marker``, ``x_mm``, ``y_mm``, ``z_mm``).
    fps : float
        Frame rate of the table, Hz: gaps longer than 1.5 frames split the heel track into segments, and the
        spline is evaluated ``upsample`` times per frame.
    marker : str
        Name of the heel marker in the table.
    markers : mapping, optional
        Role -> marker name, used to find the hip (walking direction) when ``direction`` is None.
    direction : {+1, -1}, optional
        Walking direction along X; default: :func:`walking_direction`.
    threshold : float
        Fraction of the typical swing-phase peak of the heel's forward velocity below which the heel has
        struck.
    min_stride_s : float
        Shortest time between two swing peaks, s (double peaks closer than this count once).
    upsample : int
        Fine-grid samples per frame.
    source : str
        Name of the table (its file) for error messages.

    Returns
    -------
    ndarray, shape (S,)
        Heel-strike times, s, reference clock (the table's ``time_s``), increasing. A strike is reported only
        if the heel track covers the deceleration that precedes it (the track may start after the swing peak).
    """
    if fps <= 0 or not 0 < threshold < 1:
        raise ValueError(f"need fps > 0 and 0 < threshold < 1, got fps={fps}, threshold={threshold}")
    if direction is None:
        direction = walking_direction(points, markers=markers, source=source)
    heel = points[points["marker"].astype(str) == marker].sort_values("time_s")
    t_all = heel["time_s"].to_numpy(dtype=float)
    x_all = direction * heel["x_mm"].to_numpy(dtype=float)
    y_all = heel["y_mm"].to_numpy(dtype=float)
    ok = np.isfinite(t_all) & np.isfinite(x_all) & np.isfinite(y_all)
    t_all, x_all, y_all = t_all[ok], x_all[ok], y_all[ok]
    dt_fine = 1.0 / (fps * upsample)
    grids = []  # per contiguous segment: fine times, forward velocity (mm/s), height (mm)
    for seg in _segments(t_all, 1.5 / fps, 4):
        t = t_all[seg]
        tf = np.arange(t[0], t[-1], dt_fine)
        grids.append((tf, CubicSpline(t, x_all[seg])(tf, 1), CubicSpline(t, y_all[seg])(tf)))
    if not grids:
        return np.empty(0)
    # the heel strikes near the floor: a crossing with the heel in the upper 60 % of its height range (e.g. a
    # velocity glitch from a bad sample in mid-swing) is not a strike
    y_lo, y_hi = np.percentile(np.concatenate([y for _, _, y in grids]), [5, 95])
    y_max_strike = y_lo + 0.4 * (y_hi - y_lo)
    # reference swing speed: the 95th percentile (the heel is near its swing peak ~15 % of the time), robust
    # to a spike from a single bad sample, which the maximum is not
    v_ref = float(np.percentile(np.concatenate([v for _, v, _ in grids]), 95))
    if v_ref <= 0:
        return np.empty(0)
    distance = max(1, int(round(min_stride_s / dt_fine)))
    candidates = []
    heights = []
    for tf, v, y in grids:
        # a swing peak is broad (~0.3 s above half height); a bad sample makes a spike about one frame wide
        peaks, props = find_peaks(v, height=0.5 * v_ref, width=2 * upsample)
        peaks, peak_heights = _spaced(peaks, props["peak_heights"], distance)
        heights.extend(peak_heights.tolist())
        # a track that starts while the heel is still decelerating: its first sample stands in for the peak
        if len(v) > 1 and v[0] >= 0.5 * v_ref and v[1] < v[0] and (len(peaks) == 0 or peaks[0] > distance):
            peaks = np.concatenate([[0], peaks])
        candidates.append((tf, v, y, peaks))
    v_peak = float(np.median(heights)) if heights else v_ref
    level = threshold * v_peak
    strikes = []
    for tf, v, y, peaks in candidates:
        if len(peaks) == 0:  # a piece of track without a swing (e.g. in stance): no strike to time
            continue
        below = np.flatnonzero((v[:-1] >= level) & (v[1:] < level))  # downward crossings between i and i + 1
        below = below[y[below] <= y_max_strike]
        for pk, next_pk in zip(peaks, [*peaks[1:], len(v)], strict=True):
            after = below[(below >= pk) & (below < next_pk)]
            if len(after) == 0:
                continue
            i = after[0]
            frac = (v[i] - level) / (v[i] - v[i + 1])
            strikes.append(tf[i] + frac * (tf[i + 1] - tf[i]))
    return np.unique(np.asarray(strikes, dtype=float))


def _angle_splines(
    angles: pd.DataFrame, max_step_s: float
) -> dict[str, list[tuple[float, float, CubicSpline]]]:
    """Per joint: list of (t_start, t_end, CubicSpline) over contiguous finite samples."""
    angles = angles.sort_values("time_s")
    t_all = angles["time_s"].to_numpy(dtype=float)
    out = {}
    for col in _ANGLE_COLUMNS:
        y_all = angles[col].to_numpy(dtype=float)
        ok = np.isfinite(y_all) & np.isfinite(t_all)
        t, y = t_all[ok], y_all[ok]
        out[col] = [(t[s][0], t[s][-1], CubicSpline(t[s], y[s])) for s in _segments(t, max_step_s, 4)]
    return out


def _frame_step_s(times_s: NDArray[np.float64]) -> float:
    steps = np.diff(np.sort(times_s[np.isfinite(times_s)]))
    steps = steps[steps > 0]
    return float(np.median(steps)) if len(steps) else np.inf


def normalise_cycles(
    angles: pd.DataFrame,
    strikes_s: NDArray[np.float64],
    /,
    *,
    n_points: int = 101,
    max_gap_frames: float = 1.5,
) -> pd.DataFrame:
    """Resample each full stride onto 0..100 % of the gait cycle.

    Stride ``i`` runs from ``strikes_s[i]`` (0 %) to ``strikes_s[i + 1]`` (100 %). Each joint is interpolated
    by a cubic spline through its finite samples (at 25 Hz on the simulated walk: within 0.05 deg of the
    model curves, where linear interpolation is off by up to 1 deg at the knee and ankle); points inside a gap
    in the data (a step longer than ``max_gap_frames`` frames) or outside the data are NaN.

    Parameters
    ----------
    angles : DataFrame
        Output of :func:`sagittal_angles` (``time_s``, ``hip_deg``, ``knee_deg``, ``ankle_deg``).
    strikes_s : ndarray, shape (S,)
        Heel-strike times, s (same clock as ``angles.time_s``), increasing.
    n_points : int
        Points per cycle, evenly spaced from 0 to 100 % inclusive (101 = every 1 %).
    max_gap_frames : float
        Longest step between samples, in frames (median sample spacing), that is still interpolated.

    Returns
    -------
    DataFrame
        ``stride`` int64 (0..S-2), ``percent`` (0..100), ``time_s`` (the resampled instant), ``hip_deg``,
        ``knee_deg``, ``ankle_deg``; (S - 1) * n_points rows, sorted by stride and percent.
    """
    strikes = np.asarray(strikes_s, dtype=float)
    if n_points < 2:
        raise ValueError(f"n_points must be >= 2, got {n_points}")
    if np.any(np.diff(strikes) <= 0):
        raise ValueError("strikes_s must be strictly increasing")
    n_strides = max(len(strikes) - 1, 0)
    percent = np.linspace(0.0, 100.0, n_points)
    # (n_strides, n_points) reference-clock instants of every stride's percent points
    t_query = strikes[:n_strides, None] + (percent / 100.0) * np.diff(strikes)[:, None]
    out = {
        "stride": np.repeat(np.arange(n_strides, dtype=np.int64), n_points),
        "percent": np.tile(percent, n_strides),
        "time_s": t_query.ravel(),
    }
    step = _frame_step_s(angles["time_s"].to_numpy(dtype=float))
    tq = t_query.ravel()
    for col, pieces in _angle_splines(angles, max_gap_frames * step).items():
        values = np.full(tq.shape, np.nan)
        for t0, t1, spline in pieces:
            inside = (tq >= t0 - 1e-9) & (tq <= t1 + 1e-9)
            values[inside] = spline(tq[inside])
        out[col] = values
    return pd.DataFrame(out)


def cycle_summary(cycles: pd.DataFrame) -> pd.DataFrame:
    """Mean and SD over strides at each % of the gait cycle.

    Parameters
    ----------
    cycles : DataFrame
        Output of :func:`normalise_cycles`.

    Returns
    -------
    DataFrame
        ``percent``, ``n_strides`` (strides with a value for every joint there), and per joint
        ``<joint>_mean_deg`` and ``<joint>_sd_deg`` (sample SD, ddof = 1; NaN with fewer than two
        strides), sorted by percent.
    """
    grouped = cycles.groupby("percent", sort=True)
    out = pd.DataFrame({"percent": np.asarray(list(grouped.groups), dtype=float)})
    complete = cycles[_ANGLE_COLUMNS].notna().all(axis=1).groupby(cycles["percent"]).sum()
    out["n_strides"] = complete.to_numpy(dtype=np.int64)
    for joint, col in zip(JOINTS, _ANGLE_COLUMNS, strict=True):
        out[f"{joint}_mean_deg"] = grouped[col].mean().to_numpy()
        out[f"{joint}_sd_deg"] = grouped[col].std(ddof=1).to_numpy()
    return out


def kinematics_table(
    points: pd.DataFrame,
    /,
    *,
    fps: float,
    markers: Mapping[str, str] | None = None,
    n_points: int = 101,
    source: str = "<points>",
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Angles, heel strikes, normalised cycles and their summary of one gait trial.

    Parameters
    ----------
    points : DataFrame
        3D table of the trial.
    fps : float
        Frame rate of the table, Hz.
    markers : mapping, optional
        Role -> marker name (default: the role names).
    n_points : int
        Points per normalised cycle.
    source : str
        Name of the table (its file) for error messages.

    Returns
    -------
    angles : DataFrame
        :func:`sagittal_angles`.
    cycles : DataFrame
        :func:`normalise_cycles` over consecutive detected heel strikes.
    summary : DataFrame
        :func:`cycle_summary`.
    strikes : DataFrame
        ``stride`` int64 (the stride the strike starts; the last strike starts none but keeps its index),
        ``time_s``.

    :func:`kinematics_long` packs the four into the single table written to
    ``results/<study>/kinematics/<trial>.parquet``.
    """
    names = _role_names(markers)
    direction = walking_direction(points, markers=markers, source=source)
    angles = sagittal_angles(points, markers=markers, direction=direction, source=source)
    strikes_s = heel_strikes(
        points, fps=fps, marker=names["heel"], markers=markers, direction=direction, source=source
    )
    cycles = normalise_cycles(angles, strikes_s, n_points=n_points)
    summary = cycle_summary(cycles)
    strikes = pd.DataFrame({"stride": np.arange(len(strikes_s), dtype=np.int64), "time_s": strikes_s})
    return angles, cycles, summary, strikes


def kinematics_long(
    angles: pd.DataFrame, cycles: pd.DataFrame, summary: pd.DataFrame, strikes: pd.DataFrame
) -> pd.DataFrame:
    """Pack the four tables of :func:`kinematics_table` into the single long Parquet layout (module doc)."""
    t_strike = strikes["time_s"].to_numpy(dtype=float)
    t = angles["time_s"].to_numpy(dtype=float)
    stride = np.searchsorted(t_strike, t, side="right") - 1
    valid = (stride >= 0) & (stride < len(t_strike) - 1)
    stride = np.where(valid, stride, -1)
    pct = np.full(len(t), np.nan)
    if valid.any():
        s = stride[valid]
        pct[valid] = 100.0 * (t[valid] - t_strike[s]) / (t_strike[s + 1] - t_strike[s])
    parts = [
        angles.assign(table="angles", stride=stride, percent=pct),
        cycles.assign(table="cycles", frame=-1),
        *(
            summary.rename(columns={f"{j}_{stat}_deg": f"{j}_deg" for j in JOINTS}).assign(
                table=stat, stride=-1, frame=-1, time_s=np.nan
            )
            for stat in ("mean", "sd")
        ),
        strikes.assign(table="strikes", frame=-1, percent=np.nan, **{c: np.nan for c in _ANGLE_COLUMNS}),
    ]
    long = pd.concat([p.reindex(columns=_LONG_COLUMNS) for p in parts], ignore_index=True)
    return long.astype(
        {
            "table": str,
            "stride": np.int64,
            "frame": np.int64,
            **{c: np.float64 for c in ["time_s", "percent", *_ANGLE_COLUMNS]},
        }
    )


def split_kinematics(long: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Inverse of :func:`kinematics_long`: ``(angles, cycles, summary, strikes)``."""

    def part(name: str, columns: list[str]) -> pd.DataFrame:
        return long.loc[long["table"] == name, columns].reset_index(drop=True)

    angles = part("angles", ["frame", "time_s", *_ANGLE_COLUMNS])
    cycles = part("cycles", ["stride", "percent", "time_s", *_ANGLE_COLUMNS])
    mean, sd = part("mean", ["percent", *_ANGLE_COLUMNS]), part("sd", _ANGLE_COLUMNS)
    summary = pd.DataFrame({"percent": mean["percent"]})
    summary["n_strides"] = (
        cycles.dropna().groupby("percent").size().reindex(mean["percent"], fill_value=0).to_numpy()
    )
    for j in JOINTS:
        summary[f"{j}_mean_deg"] = mean[f"{j}_deg"]
        summary[f"{j}_sd_deg"] = sd[f"{j}_deg"]
    strikes = part("strikes", ["stride", "time_s"])
    return angles, cycles, summary, strikes
