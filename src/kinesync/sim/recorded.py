"""Recorded gait for the simulator: marker trajectories read from a TRC file instead of the gait model.

A :class:`RecordedMotion` holds the six right-side markers of a real walk (order
:data:`kinesync.sim.motion.GAIT_MARKERS`), already turned into the lab frame and placed in the capture
volume, on the recording's own sample times expressed in the reference clock. Positions at any other time
come from a cubic spline (not-a-knot) through the samples, so the renderer can sample exposure sub-times.

Conversion to the lab frame (design.md: X walking direction, Y up, Z lateral, right-handed, mm), detected
from the data (:func:`lab_rotation`):

- up (+Y) = the file axis along which ``shoulder - toe`` is largest (mean over the recording), signed so that
  the shoulder is above the toe;
- walking (+X) = of the two other axes, the one with the largest net hip displacement (last minus first
  sample), signed so that the subject walks towards +X;
- lateral (+Z) = X x Y (right-handed). For a right-handed file this is the walker's right, so the right-side
  markers are on the +Z (camera) side of the body. A left-handed file cannot be told from right-side markers
  alone and would come out mirrored.

The conversion is a signed axis permutation (no rotation about the vertical: a walk a few degrees off the
file's axis stays so). Placement (:func:`place_recording`): X is shifted so that the hip is at X = 0 at the
trial's centre time (as the model walk), Y is kept (the recorded floor height), Z is shifted so that the
recording's mean hip Z is :data:`HIP_Z_MM` (the model's hip offset: with right-side markers only the body
midline is unknown, so it is assumed ~160 mm medial of the hip marker, at Z = 0).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinesync.errors import ConfigError

__all__ = [
    "DEFAULT_TRC_MARKERS",
    "HIP_Z_MM",
    "RecordedMotion",
    "RecordedWalk",
    "heel_minima",
    "lab_rotation",
    "load_recorded_walk",
    "place_recording",
    "recorded_positions",
]

#: TRC marker names of the six roles (shoulder, hip, knee, ankle, heel, toe) in Plug-in Gait naming.
DEFAULT_TRC_MARKERS: tuple[str, ...] = ("RSHO", "RASI", "RKNE", "RANK", "RHEE", "RTOE")
#: Mean lateral position given to the recorded hip marker, mm (the model walker's hip offset).
HIP_Z_MM = 160.0
_SHOULDER, _HIP, _TOE = 0, 1, 5
_UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_AXES = ("X", "Y", "Z")
_TIME_TOL_S = 1e-6


@dataclass(frozen=True, eq=False)
class RecordedWalk:
    """A recording turned into the lab frame but not yet placed (times from the first sample).

    Attributes
    ----------
    times_s : ndarray, shape (T,)
        Sample times from the first sample, s (strictly increasing).
    positions_mm : ndarray, shape (T, 6, 3)
        Lab-frame axes, the file's origin (``rotation @ file_xyz``), mm.
    rotation : ndarray, shape (3, 3)
        Signed permutation: lab = rotation @ file (rows = lab X, Y, Z in file coordinates), det +1.
    source : str
        The TRC file.
    trc_markers : tuple of str
        The file's marker names used for shoulder, hip, knee, ankle, heel, toe.
    """

    times_s: NDArray[np.float64]
    positions_mm: NDArray[np.float64]
    rotation: NDArray[np.float64]
    source: str
    trc_markers: tuple[str, ...]

    def axes(self) -> dict[str, str]:
        """Which signed file axis each lab axis is, e.g. ``{"X": "+Y", "Y": "+Z", "Z": "+X"}``."""
        return _axes_of(self.rotation)


def _axes_of(rotation: NDArray[np.float64]) -> dict[str, str]:
    out = {}
    for i, row in enumerate(np.asarray(rotation)):
        j = int(np.argmax(np.abs(row)))
        out[_AXES[i]] = ("+" if row[j] > 0 else "-") + _AXES[j]
    return out


@dataclass(frozen=True, eq=False)
class RecordedMotion:
    """Recorded gait placed in the simulated study (lab frame, reference clock).

    Attributes
    ----------
    times_s : ndarray, shape (T,)
        Reference-clock times of the recorded samples, s.
    positions_mm : ndarray, shape (T, 6, 3)
        Lab-frame marker positions at ``times_s`` (order :data:`kinesync.sim.motion.GAIT_MARKERS`), mm.
    source : str
        The TRC file.
    trc_markers : tuple of str
        File marker names of shoulder, hip, knee, ankle, heel, toe.
    rotation : ndarray, shape (3, 3)
        lab = rotation @ file + shift_mm.
    shift_mm : ndarray, shape (3,)
        Translation applied after the rotation, mm (Y component 0: the recorded floor height is kept).
    time_shift_s : float
        Reference-clock time of the recording's first sample, s.
    t_centre_s : float
        The trial's centre time, at which the hip is at X = 0, s.
    """

    times_s: NDArray[np.float64]
    positions_mm: NDArray[np.float64]
    source: str
    trc_markers: tuple[str, ...]
    rotation: NDArray[np.float64]
    shift_mm: NDArray[np.float64]
    time_shift_s: float
    t_centre_s: float
    _spline: Any = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        from scipy.interpolate import CubicSpline

        p = np.asarray(self.positions_mm, dtype=float)
        spline = CubicSpline(np.asarray(self.times_s, float), p.reshape(len(p), -1), axis=0)
        object.__setattr__(self, "_spline", spline)

    @property
    def span_s(self) -> tuple[float, float]:
        """First and last recorded sample, reference clock, s."""
        return float(self.times_s[0]), float(self.times_s[-1])

    def to_json(self) -> dict[str, Any]:
        """What defines the motion (the samples themselves are the source file through the transform)."""
        rate = (len(self.times_s) - 1) / (self.times_s[-1] - self.times_s[0])
        return {
            "model": "recorded",
            "source": self.source,
            "trc_markers": list(self.trc_markers),
            "lab_axes_from_file": _axes_of(self.rotation),
            "rotation": np.asarray(self.rotation).tolist(),
            "shift_mm": np.asarray(self.shift_mm).tolist(),
            "time_shift_s": self.time_shift_s,
            "t_centre_s": self.t_centre_s,
            "recorded_span_s": list(self.span_s),
            "n_samples": len(self.times_s),
            "sample_rate_hz": float(rate),
            "interpolation": "scipy CubicSpline (not-a-knot) through the samples",
        }


def recorded_positions(motion: RecordedMotion, times_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Marker positions of a recorded walk at any times inside the recording.

    Parameters
    ----------
    motion : RecordedMotion
    times_s : ndarray, shape (T,)
        Reference-clock times, s, within ``motion.span_s`` (1 us tolerance).

    Returns
    -------
    ndarray, shape (T, 6, 3)
        mm, markers in the order of :data:`kinesync.sim.motion.GAIT_MARKERS`.

    Raises
    ------
    ValueError
        A time outside the recording (no extrapolation of real motion).
    """
    t = np.atleast_1d(np.asarray(times_s, dtype=float))
    lo, hi = motion.span_s
    if t.size and (t.min() < lo - _TIME_TOL_S or t.max() > hi + _TIME_TOL_S):
        raise ValueError(
            f"{motion.source}: times {t.min():.4f}..{t.max():.4f} s leave the recording "
            f"({lo:.4f}..{hi:.4f} s, reference clock)"
        )
    out = motion._spline(np.clip(t, lo, hi))
    return out.reshape(len(t), -1, 3)


def lab_rotation(positions_mm: NDArray[np.float64], *, source: str = "<array>") -> NDArray[np.float64]:
    """The signed axis permutation that turns a recording into the lab frame (rules in the module docstring).

    Parameters
    ----------
    positions_mm : ndarray, shape (T, 6, 3)
        Markers shoulder, hip, knee, ankle, heel, toe in the file's axes, mm.
    source : str
        Names the data in errors.

    Returns
    -------
    ndarray, shape (3, 3)
        ``lab = R @ file``; det +1.

    Raises
    ------
    ConfigError
        The walk has no clear up or walking axis (hip net displacement < 200 mm).
    """
    p = np.asarray(positions_mm, dtype=float)
    body = np.mean(p[:, _SHOULDER] - p[:, _TOE], axis=0)
    up = int(np.argmax(np.abs(body)))
    net = p[-1, _HIP] - p[0, _HIP]
    others = [i for i in range(3) if i != up]
    walk = others[int(np.argmax(np.abs(net[others])))]
    if abs(net[walk]) < 200.0:
        raise ConfigError(
            f"{source}: the hip moves only {abs(net[walk]):.0f} mm along any horizontal axis: not a walk "
            "(a recorded gait trial must cross the capture volume)"
        )
    ex = np.zeros(3)
    ex[walk] = np.sign(net[walk])
    ey = np.zeros(3)
    ey[up] = np.sign(body[up])
    return np.stack([ex, ey, np.cross(ex, ey)])


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, markers: tuple[str, ...], _mtime_ns: int, _size: int) -> RecordedWalk:
    from kinesync.export import ExportError, read_trc

    try:
        trc = read_trc(path)
    except ExportError as exc:
        raise ConfigError(f"simulation: gait_trc: {exc}") from None
    missing = [m for m in markers if m not in trc.markers]
    if missing:
        raise ConfigError(f"{path}: marker(s) {missing} not in the file (it has {trc.markers})")
    units = str(trc.header.get("Units", "mm")).strip().lower()
    if units not in _UNITS_MM:
        raise ConfigError(f"{path}: units {units!r} not understood (mm, cm or m)")
    xyz = trc.xyz[:, [trc.markers.index(m) for m in markers]] * _UNITS_MM[units]
    t = np.asarray(trc.time_s, dtype=float)
    if len(t) < 10:
        raise ConfigError(f"{path}: only {len(t)} samples: too short for a gait trial")
    if np.any(np.diff(t) <= 0):
        raise ConfigError(f"{path}: the Time column is not strictly increasing")
    bad = ~np.isfinite(xyz).all(axis=2)
    if bad.any():
        f, m = np.argwhere(bad)[0]
        raise ConfigError(
            f"{path}: marker {markers[m]} is missing in {int(bad[:, m].sum())} sample(s) (first at "
            f"frame {int(trc.frame[f])}): a recorded gait trial needs gap-free markers (fill the gaps first)"
        )
    rot = lab_rotation(xyz, source=path)
    lab = xyz @ rot.T
    lab.setflags(write=False)
    times = t - t[0]
    times.setflags(write=False)
    return RecordedWalk(times_s=times, positions_mm=lab, rotation=rot, source=path, trc_markers=markers)


def load_recorded_walk(path: str | os.PathLike[str], *, markers: tuple[str, ...]) -> RecordedWalk:
    """Read a TRC walk and turn it into the lab frame (cached on path, modification time and size).

    Parameters
    ----------
    path : path-like
        TRC file (``kinesync.export.read_trc``), units mm, cm or m.
    markers : tuple of str, length 6
        File marker names of shoulder, hip, knee, ankle, heel, toe.

    Returns
    -------
    RecordedWalk

    Raises
    ------
    ConfigError
        Missing or unreadable file, absent markers, gaps, too few samples, no walk.
    """
    markers = tuple(markers)
    if len(markers) != 6:
        raise ConfigError(
            f"simulation: gait_trc_markers needs 6 names (shoulder .. toe), got {list(markers)}"
        )
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        raise ConfigError(f"simulation: gait_trc {str(p)!r}: file not found") from None
    return _load_cached(str(p), markers, st.st_mtime_ns, st.st_size)


def place_recording(
    walk: RecordedWalk, *, time_shift_s: float, t_centre_s: float, hip_z_mm: float = HIP_Z_MM
) -> RecordedMotion:
    """Put a lab-frame recording into the capture volume and the reference clock.

    Parameters
    ----------
    walk : RecordedWalk
    time_shift_s : float
        Reference-clock time of the first sample, s.
    t_centre_s : float
        Time at which the hip is at X = 0, s (inside the recording).
    hip_z_mm : float
        Mean lateral position of the hip marker, mm.

    Returns
    -------
    RecordedMotion
        Positions ``walk.positions_mm + shift`` with shift = (-hip X at ``t_centre_s``, 0,
        ``hip_z_mm`` - mean hip Z).
    """
    from scipy.interpolate import CubicSpline

    times = walk.times_s + float(time_shift_s)
    hip = walk.positions_mm[:, _HIP]
    hip_x = float(CubicSpline(times, hip[:, 0])(t_centre_s))
    shift = np.array([-hip_x, 0.0, hip_z_mm - float(hip[:, 2].mean())])
    return RecordedMotion(
        times_s=times,
        positions_mm=walk.positions_mm + shift,
        source=walk.source,
        trc_markers=walk.trc_markers,
        rotation=walk.rotation,
        shift_mm=shift,
        time_shift_s=float(time_shift_s),
        t_centre_s=float(t_centre_s),
    )


def heel_minima(
    times_s: NDArray[np.float64], heel_y_mm: NDArray[np.float64], *, min_prominence_mm: float = 5.0
) -> NDArray[np.float64]:
    """Times of the heel marker's vertical minima in stance (a foot-contact estimate), s.

    A minimum counts if it is a local minimum of the samples with at least ``min_prominence_mm`` of
    prominence, lies in the lower 20 % of the heel's height range and is >= 0.4 s from the previous one; its
    time is refined by a parabola through the three samples. The heel marker is lowest at or shortly after
    initial contact (on HC050A11 the minimum is within 10 ms of Vicon's right foot strike), so this is the
    contact time only to a few tens of ms.

    Parameters
    ----------
    times_s : ndarray, shape (T,)
        Sample times, s.
    heel_y_mm : ndarray, shape (T,)
        Heel marker height, mm.
    min_prominence_mm : float
        Smallest prominence of a minimum, mm.

    Returns
    -------
    ndarray, shape (K,)
        s, increasing.
    """
    from scipy.signal import find_peaks

    t = np.asarray(times_s, dtype=float)
    y = np.asarray(heel_y_mm, dtype=float)
    dt = float(np.median(np.diff(t)))
    idx, _ = find_peaks(-y, prominence=min_prominence_mm, distance=max(1, int(round(0.4 / dt))))
    idx = idx[y[idx] <= y.min() + 0.2 * (y.max() - y.min())]
    out = []
    for i in idx:
        a, b, c = y[i - 1], y[i], y[i + 1]
        den = a - 2 * b + c
        frac = 0.5 * (a - c) / den if den > 0 else 0.0
        out.append(t[i] + float(np.clip(frac, -0.5, 0.5)) * (t[i + 1] - t[i - 1]) / 2)
    return np.asarray(out, dtype=float)
