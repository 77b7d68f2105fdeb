"""Analytic motion models of the simulator: a sagittal-plane gait model and a carried rod.

Every function here is a pure function of time, so a test can evaluate the truth at any instant.
Lab frame (design.md): X walking direction, Y up, Z lateral (+Z = the walker's right = the camera side), mm.

Sagittal angle conventions (the analysis measures exactly these from markers, using only X and Y):

- ``direction(theta)`` = ``(sin theta, -cos theta)``: theta = 0 points straight down, positive tilts
  forward (+X).
- hip angle = signed angle from the trunk vector (shoulder -> hip) to the thigh vector (hip -> knee),
  flexion (knee forward) positive;
- knee angle = signed angle from the shank vector (knee -> ankle) to the thigh vector, flexion positive;
- ankle angle = signed angle from the shank vector to the foot vector (heel -> toe) minus 90 deg,
  dorsiflexion positive.

Here "signed angle from a to b" is ``atan2(a_x b_y - a_y b_x, a . b)`` in the X-Y plane.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "GAIT_MARKERS",
    "ROD_MARKERS",
    "GaitParams",
    "RodParams",
    "fourier_curve",
    "gait_angles",
    "gait_positions",
    "normative_coefficients",
    "rod_positions",
    "sagittal_angles",
]

GAIT_MARKERS: tuple[str, ...] = ("shoulder", "hip", "knee", "ankle", "heel", "toe")
ROD_MARKERS: tuple[str, ...] = ("A", "B")

#: Normative sagittal angle curves of adult walking (deg) at % of the gait cycle (heel strike = 0 %),
#: shaped after Winter (2009) / Perry (1992); interpolated periodically, then band-limited (see
#: :func:`normative_coefficients`).
_KNOTS: dict[str, tuple[tuple[float, float], ...]] = {
    "hip": (
        (0, 30),
        (10, 27),
        (25, 12),
        (40, -3),
        (52, -10),
        (60, -4),
        (70, 14),
        (85, 33),
        (93, 32),
    ),
    "knee": (
        (0, 5),
        (6, 12),
        (15, 19),
        (25, 13),
        (40, 5),
        (50, 9),
        (60, 38),
        (67, 55),
        (73, 63),
        (80, 56),
        (90, 26),
        (97, 7),
    ),
    "ankle": (
        (0, 0),
        (7, -6),
        (16, 0),
        (30, 6),
        (45, 10),
        (52, 6),
        (57, -4),
        (62, -17),
        (68, -13),
        (76, -4),
        (86, 1),
        (95, 1),
    ),
}
_N_HARMONICS = 8


def normative_coefficients(joint: str, *, n_harmonics: int = _N_HARMONICS) -> NDArray[np.float64]:
    """Fourier coefficients of a normative joint-angle curve.

    Parameters
    ----------
    joint : {"hip", "knee", "ankle"}
    n_harmonics : int
        Highest harmonic of the stride frequency kept.

    Returns
    -------
    ndarray, shape (2 * n_harmonics + 1,)
        ``[a0, a1, b1, a2, b2, ...]`` in deg:
        ``angle(phi) = a0 + sum_k a_k cos(2 pi k phi) + b_k sin(2 pi k phi)``
        with phi the gait-cycle phase (0 = heel strike, 1 = next heel strike).
    """
    knots = np.asarray(_KNOTS[joint], dtype=float)
    x = np.append(knots[:, 0], 100.0) / 100.0
    y = np.append(knots[:, 1], knots[0, 1])
    from scipy.interpolate import CubicSpline  # here: the Snakefile plans the demo without scipy

    spline = CubicSpline(x, y, bc_type="periodic")
    n = 512
    spectrum = np.fft.rfft(spline(np.arange(n) / n)) / n
    coeffs = [spectrum[0].real]
    for k in range(1, n_harmonics + 1):
        coeffs += [2.0 * spectrum[k].real, -2.0 * spectrum[k].imag]
    return np.asarray(coeffs)


def fourier_curve(coeffs: NDArray[np.float64], phase: NDArray[np.float64]) -> NDArray[np.float64]:
    """Evaluate ``a0 + sum_k a_k cos(2 pi k phase) + b_k sin(2 pi k phase)``.

    Parameters
    ----------
    coeffs : ndarray, shape (2 K + 1,)
        As returned by :func:`normative_coefficients`.
    phase : ndarray, shape (T,)
        Cycle phase (dimensionless, period 1).

    Returns
    -------
    ndarray, shape (T,)
    """
    phase = np.asarray(phase, dtype=float)
    k = np.arange(1, (len(coeffs) - 1) // 2 + 1)
    arg = 2.0 * np.pi * phase[..., None] * k
    return coeffs[0] + np.cos(arg) @ coeffs[1::2] + np.sin(arg) @ coeffs[2::2]


def _direction(theta_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit vectors ``(sin theta, -cos theta)``, shape (..., 2)."""
    return np.stack([np.sin(theta_rad), -np.cos(theta_rad)], axis=-1)


@dataclass(frozen=True, eq=False)
class GaitParams:
    """Parameters of one simulated walk (all lengths mm, times s in the reference clock, angles deg).

    Attributes
    ----------
    speed_mm_s : mean walking speed.
    stride_period_s : duration of one gait cycle (right heel strike to right heel strike).
    heel_strike0_s : time of a right heel strike (cycle phase 0); the others are at
        ``heel_strike0_s + n * stride_period_s``.
    x_centre_mm, t_centre_s : the hip is at ``x_centre_mm`` (plus the periodic modulation) at ``t_centre_s``.
    hip_height_mm : mean hip height; ``bob_mm``: peak-to-peak pelvic vertical excursion (twice per stride).
    trunk_mm, thigh_mm, shank_mm, foot_mm : shoulder-hip, hip-knee, knee-ankle, heel-toe lengths.
    heel_back_mm, heel_down_mm : heel marker position relative to the ankle, along minus the foot axis and
        minus the foot normal (so the heel -> toe line is the foot axis exactly).
    trunk_lean_deg : mean forward lean of the trunk.
    z_offsets_mm : lateral position of each marker (order :data:`GAIT_MARKERS`), shape (6,).
    sway_mm : amplitude of the mediolateral sway (at the stride frequency).
    coeffs : Fourier coefficients of the hip, knee and ankle curves (deg).
    x_mod_coeffs : Fourier coefficients (mm) of the periodic forward shift of the whole body that keeps the
        stance foot roughly still (same form as ``coeffs``).
    """

    speed_mm_s: float
    stride_period_s: float
    heel_strike0_s: float
    x_centre_mm: float
    t_centre_s: float
    hip_height_mm: float
    bob_mm: float
    trunk_mm: float
    thigh_mm: float
    shank_mm: float
    foot_mm: float
    heel_back_mm: float
    heel_down_mm: float
    trunk_lean_deg: float
    sway_mm: float
    z_offsets_mm: NDArray[np.float64]
    coeffs: dict[str, NDArray[np.float64]]
    x_mod_coeffs: NDArray[np.float64] = field(default_factory=lambda: np.zeros(1))

    def phase(self, times_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Gait-cycle phase (0 at every right heel strike, unwrapped) at ``times_s`` (T,) s."""
        return (np.asarray(times_s, dtype=float) - self.heel_strike0_s) / self.stride_period_s

    def heel_strikes(self, t_start_s: float, t_end_s: float) -> NDArray[np.float64]:
        """Right heel-strike times (s, reference clock) within ``[t_start_s, t_end_s]``."""
        n0 = int(np.ceil((t_start_s - self.heel_strike0_s) / self.stride_period_s))
        n1 = int(np.floor((t_end_s - self.heel_strike0_s) / self.stride_period_s))
        return self.heel_strike0_s + self.stride_period_s * np.arange(n0, n1 + 1)


def gait_angles(params: GaitParams, times_s: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    """Model hip, knee and ankle angles (deg) at ``times_s`` (T,) s, keys ``hip``, ``knee``, ``ankle``."""
    phase = params.phase(times_s)
    return {joint: fourier_curve(params.coeffs[joint], phase) for joint in ("hip", "knee", "ankle")}


def _sagittal_chain(
    params: GaitParams, times_s: NDArray[np.float64], *, with_x_mod: bool = True
) -> NDArray[np.float64]:
    """X-Y positions of the six markers, shape (T, 6, 2) mm."""
    t = np.asarray(times_s, dtype=float)
    phase = params.phase(t)
    ang = {k: np.deg2rad(v) for k, v in gait_angles(params, t).items()}
    lean = np.deg2rad(params.trunk_lean_deg + 1.0 * np.sin(4.0 * np.pi * phase))
    x = params.x_centre_mm + params.speed_mm_s * (t - params.t_centre_s)
    if with_x_mod:
        x = x + fourier_curve(params.x_mod_coeffs, phase)
    y = params.hip_height_mm - 0.5 * params.bob_mm * np.cos(4.0 * np.pi * (phase - 0.05))
    hip = np.stack([x, y], axis=-1)
    theta_trunk = -lean  # shoulder -> hip direction
    shoulder = hip - params.trunk_mm * _direction(theta_trunk)
    theta_thigh = theta_trunk + ang["hip"]
    knee = hip + params.thigh_mm * _direction(theta_thigh)
    theta_shank = theta_thigh - ang["knee"]
    ankle = knee + params.shank_mm * _direction(theta_shank)
    theta_foot = theta_shank + np.pi / 2 + ang["ankle"]
    axis = _direction(theta_foot)
    normal = _direction(theta_foot + np.pi / 2)
    heel = ankle - params.heel_back_mm * axis - params.heel_down_mm * normal
    toe = heel + params.foot_mm * axis
    return np.stack([shoulder, hip, knee, ankle, heel, toe], axis=1)


def gait_positions(params: GaitParams, times_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Marker positions of the walker.

    Parameters
    ----------
    params : GaitParams
    times_s : ndarray, shape (T,)
        Reference-clock times, s.

    Returns
    -------
    ndarray, shape (T, 6, 3)
        mm, markers in the order of :data:`GAIT_MARKERS`.
    """
    t = np.asarray(times_s, dtype=float)
    xy = _sagittal_chain(params, t)
    sway = params.sway_mm * np.sin(2.0 * np.pi * params.phase(t))
    z = params.z_offsets_mm[None, :] + sway[:, None]
    return np.concatenate([xy, z[..., None]], axis=-1)


def sagittal_angles(positions_mm: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    """Hip, knee and ankle angles measured from marker positions with the module's definitions.

    Parameters
    ----------
    positions_mm : ndarray, shape (T, 6, 3) or (T, 6, 2)
        Markers in the order of :data:`GAIT_MARKERS`; only X and Y are used.

    Returns
    -------
    dict of ndarray, shape (T,)
        ``hip``, ``knee``, ``ankle`` in deg.
    """
    p = np.asarray(positions_mm, dtype=float)[..., :2]
    shoulder, hip, knee, ankle, heel, toe = (p[:, i] for i in range(6))

    def signed(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        return np.rad2deg(np.arctan2(cross, np.sum(a * b, axis=1)))

    trunk, thigh, shank, foot = hip - shoulder, knee - hip, ankle - knee, toe - heel
    return {"hip": signed(trunk, thigh), "knee": signed(shank, thigh), "ankle": signed(shank, foot) - 90.0}


@dataclass(frozen=True, eq=False)
class RodParams:
    """A rod of two markers carried along X (lengths mm, times s in the reference clock, angles deg).

    End ``A`` is at ``centre - length/2 * direction`` and ``B`` at ``centre + length/2 * direction``, where
    the nominal direction is -Y (vertical: A top, B bottom), +X (progressional: A rear, B front) or +Z
    (lateral: A on the far/left side, B on the camera/right side), wobbling by a few degrees. With the
    simulator's cameras (image u ~ +X) A is the end with the smaller v (vertical) or the smaller u
    (progressional) in every camera; a lateral rod has no such image order (its u order flips between the
    left and right cameras and its v order changes with the wobble).

    Attributes
    ----------
    orientation : "vertical", "progressional" or "lateral".
    length_mm : distance between A and B (exact at every time).
    speed_mm_s, x_centre_mm, t_centre_s : the centre moves along X at ``speed_mm_s`` and is at ``x_centre_mm``
        at ``t_centre_s``.
    y_centre_mm, z_centre_mm : mean height and lateral position of the centre.
    bob_mm, bob_hz, bob_phase_rad : vertical bobbing amplitude (half peak-to-peak), frequency and phase.
    wobble_deg, wobble_hz, wobble_phase_rad : amplitudes (2,), frequencies (2,) and phases (2,) of the
        direction wobble about the two axes perpendicular to the nominal direction.
    """

    orientation: str
    length_mm: float
    speed_mm_s: float
    x_centre_mm: float
    t_centre_s: float
    y_centre_mm: float
    z_centre_mm: float
    bob_mm: float
    bob_hz: float
    bob_phase_rad: float
    wobble_deg: tuple[float, float]
    wobble_hz: tuple[float, float]
    wobble_phase_rad: tuple[float, float]


_ROD_AXES = {
    "vertical": ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "progressional": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "lateral": ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
}


def rod_positions(params: RodParams, times_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Positions of the rod ends.

    Parameters
    ----------
    params : RodParams
    times_s : ndarray, shape (T,)
        Reference-clock times, s.

    Returns
    -------
    ndarray, shape (T, 2, 3)
        mm, markers ``A`` then ``B``; ``|B - A| = length_mm`` to rounding.
    """
    t = np.asarray(times_s, dtype=float)
    tc = t - params.t_centre_s
    centre = np.stack(
        [
            params.x_centre_mm + params.speed_mm_s * tc,
            params.y_centre_mm
            + params.bob_mm * np.sin(2 * np.pi * params.bob_hz * tc + params.bob_phase_rad),
            np.full_like(t, params.z_centre_mm),
        ],
        axis=-1,
    )
    e, p, q = (np.asarray(v) for v in _ROD_AXES[params.orientation])
    a = [
        np.tan(
            np.deg2rad(params.wobble_deg[i])
            * np.sin(2 * np.pi * params.wobble_hz[i] * tc + params.wobble_phase_rad[i])
        )
        for i in range(2)
    ]
    d = e[None, :] + a[0][:, None] * p[None, :] + a[1][:, None] * q[None, :]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    half = 0.5 * params.length_mm * d
    return np.stack([centre - half, centre + half], axis=1)
