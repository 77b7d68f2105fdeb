"""11-parameter Direct Linear Transformation (DLT): calibrate, project, triangulate.

Convention (docs/design.md): X, Y, Z in mm (lab frame), u, v in px (u right, v down, centre of the top-left
pixel at (0, 0)), and the 11 coefficients L1..L11 in the conventional order::

    u = (L1 X + L2 Y + L3 Z + L4) / (L9 X + L10 Y + L11 Z + 1)
    v = (L5 X + L6 Y + L7 Z + L8) / (L9 X + L10 Y + L11 Z + 1)

A 3x4 projection matrix ``P`` maps to ``L`` by ``P / P[2, 3]``, rows flattened, last element dropped.

Calibration method
------------------
The linear solution is the 12-unknown homogeneous form solved by SVD on Hartley-normalised data (points
centred and scaled to an RMS distance of sqrt(3), pixels centred and scaled to an RMS distance of sqrt(2)),
then scaled so that the 12th element is 1. It is preferred over the classic 11-unknown least squares (12th
element fixed to 1 before solving) because

* its design matrix is well conditioned (condition number ~10 instead of ~5e6 with raw mm / px);
* it does not depend on where the lab origin is: fixing ``L12 = 1`` *before* solving weights each equation
  by the point's depth relative to the origin's depth and breaks down when the origin is near the camera's
  principal plane; the homogeneous form treats all 12 elements alike.

Both give the same coefficients on exact data; on noisy data they differ by less than the noise (on the real
8-camera data of tests/test_dlt.py the projections differ by up to 4 px where the residuals are 5-12 px RMS,
and neither fit is consistently better). ``method="classic"`` gives the classic solution (as vaila, Kwon3D
and most DLT literature) for comparison with such tools. ``refine=True`` then minimises the reprojection
error in px with :func:`scipy.optimize.least_squares` (Levenberg-Marquardt).

Lens distortion
---------------
``distortion="radial"`` estimates two radial terms jointly with the 11 DLT terms (non-linear least squares
on the reprojection error; chosen over the extended 16-term DLT because it adds only 2 unknowns). The model
acts on *undistorted* pixels ``(u, v)`` predicted by the 11 coefficients::

    x = (u - cx_px) / f_px,  y = (v - cy_px) / f_px,  r2 = x**2 + y**2
    u_d = cx_px + (u - cx_px) * (1 + k1 r2 + k2 r2**2)   (same for v)

``cx_px``, ``cy_px`` and ``f_px`` are the principal point and mean focal length of the 11 coefficients
themselves (:func:`decompose`), recomputed at every step of the fit, so that the distortion is centred on the
camera's principal point as in the pinhole-plus-radial model of OpenCV and Bouguet; they are stored in the
distortion dict, which makes the model self-contained. (Until 2026-12-21 they were those of the initial
linear DLT, held fixed; distortion biases that solution, and on a rendered 640x480 study with k1 = -0.15
the centre was 11-18 px off and the calibration 0.07-0.09 px RMS off where the walk's markers are, against
0.002-0.003 px now.) ``project`` of the
11 coefficients is the undistorted model; :func:`project_distorted` adds the distortion;
:func:`undistort_pixels` removes it from measured pixels before :func:`triangulate`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from kinesync.errors import CalibrationError

__all__ = [
    "COPLANARITY_THRESHOLD",
    "DISTORTION_ESTIMATES",
    "CalibrationResult",
    "Triangulation",
    "calibrate",
    "calibrate_camera",
    "decompose",
    "distort_pixels",
    "from_dict",
    "leave_one_out_errors_mm",
    "project",
    "project_distorted",
    "to_dict",
    "triangulate",
    "triangulate_with_residuals",
    "undistort_pixels",
]

#: Smallest accepted ratio of the smallest to the largest singular value of the centred control points.
#: Below it the points are (near-)coplanar or collinear and the 11 DLT terms are not determined.
COPLANARITY_THRESHOLD = 1e-2

#: Smallest accepted ratio of the 11th to the 1st singular value of the normalised design matrix.
_DEGENERACY_THRESHOLD = 1e-10

#: Points per chunk in triangulation (bounds the memory to ~100 MB whatever N).
_CHUNK = 1 << 18

_DISTORTION_MODELS = ("radial",)  # model dicts
#: What :func:`calibrate` can estimate: ``"radial"`` (k1 and k2) or ``"radial_k1"`` (k1, with k2 = 0; the
#: same ``"radial"`` model dict).
DISTORTION_ESTIMATES = ("radial", "radial_k1")
_DICT_FORMAT = "kinesync.dlt.calibration/1"


# ----------------------------------------------------------------------------------------------------------
# results


@dataclass
class Triangulation:
    """Triangulated points with their quality.

    Attributes
    ----------
    points_mm : ndarray, shape (..., 3)
        Lab coordinates in mm; NaN where fewer than ``min_cameras`` cameras saw the point.
    residual_px : ndarray, shape (...,)
        RMS over the cameras used of the 2D reprojection error length, in px (NaN where not triangulated).
    n_cameras : ndarray of int, shape (...,)
        Number of cameras that saw the point (finite u and v), also where it was not triangulated.
    """

    points_mm: np.ndarray
    residual_px: np.ndarray
    n_cameras: np.ndarray


@dataclass
class CalibrationResult:
    """One camera's calibration.

    Attributes
    ----------
    coefficients : ndarray, shape (11,)
        L1..L11 of the undistorted model (X, Y, Z in mm -> u, v in px).
    distortion : dict
        ``{}`` or ``{"model": "radial", "k1", "k2", "cx_px", "cy_px", "f_px"}`` (see the module docstring).
    rms_px : float
        RMS over the control points of the 2D reprojection error length, in px (with distortion if any).
    residuals_px : ndarray, shape (N, 2)
        Measured minus predicted pixels of each control point, in px.
    condition_number : float
        Ratio of the largest to the 11th singular value of the normalised linear design matrix (the 12th is
        the null direction); large values (> 1e6) flag a weak control-point geometry.
    n_points : int
        Number of control points used.
    point_names : list of str
        Names of the control points (``"p1"``, ``"p2"``, ... when not given).
    """

    coefficients: np.ndarray
    distortion: dict = field(default_factory=dict)
    rms_px: float = math.nan
    residuals_px: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    condition_number: float = math.nan
    n_points: int = 0
    point_names: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------------------
# projection


def project(coefficients: np.ndarray, points_mm: np.ndarray, /) -> np.ndarray:
    """Project lab points to pixels with the (undistorted) 11-parameter DLT.

    Parameters
    ----------
    coefficients : array_like, shape (11,) or (C, 11)
        L1..L11 of one camera, or of C cameras.
    points_mm : array_like, shape (..., 3)
        Lab coordinates in mm; NaN propagates.

    Returns
    -------
    ndarray, shape (..., 2) or (C, ..., 2)
        Pixel coordinates (u, v) in px.
    """
    L = np.asarray(coefficients, dtype=float)
    X = np.asarray(points_mm, dtype=float)
    if L.shape[-1:] != (11,) or L.ndim > 2:
        raise ValueError(f"coefficients must have shape (11,) or (C, 11), got {L.shape}")
    if X.shape[-1:] != (3,):
        raise ValueError(f"points_mm must have shape (..., 3), got {X.shape}")
    if L.ndim == 2:
        return np.stack([project(row, X) for row in L])
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    w = L[8] * x + L[9] * y + L[10] * z + 1.0
    u = (L[0] * x + L[1] * y + L[2] * z + L[3]) / w
    v = (L[4] * x + L[5] * y + L[6] * z + L[7]) / w
    return np.stack([u, v], axis=-1)


def _validate_distortion(distortion: dict, /) -> None:
    if not distortion:
        return
    model = distortion.get("model")
    if model not in _DISTORTION_MODELS:
        raise ValueError(f"unknown distortion model {model!r}; known: {_DISTORTION_MODELS}")
    missing = {"k1", "k2", "cx_px", "cy_px", "f_px"} - set(distortion)
    if missing:
        raise ValueError(f"radial distortion dict lacks {sorted(missing)}")


def distort_pixels(pixels_px: np.ndarray, distortion: dict, /) -> np.ndarray:
    """Apply lens distortion to ideal (undistorted) pixels: the forward model of the module docstring.

    Parameters
    ----------
    pixels_px : array_like, shape (..., 2)
        Undistorted pixel coordinates in px (e.g. from :func:`project`); NaN propagates.
    distortion : dict
        ``{}`` (identity, returns a copy) or a radial model dict.

    Returns
    -------
    ndarray, shape (..., 2)
        Distorted pixel coordinates in px, as a camera with this lens records them.
    """
    if not distortion:
        return np.array(pixels_px, dtype=float)
    _validate_distortion(distortion)
    c = np.array([distortion["cx_px"], distortion["cy_px"]], dtype=float)
    f = float(distortion["f_px"])
    xy = (np.asarray(pixels_px, dtype=float) - c) / f
    r2 = np.sum(xy * xy, axis=-1, keepdims=True)
    factor = 1.0 + distortion["k1"] * r2 + distortion["k2"] * r2 * r2
    return c + f * xy * factor


def project_distorted(result: CalibrationResult, points_mm: np.ndarray, /) -> np.ndarray:
    """Project lab points to *measured* (distorted) pixels with a camera's full model.

    Parameters
    ----------
    result : CalibrationResult
        Calibration with ``coefficients`` (11,) and ``distortion`` (``{}`` = none).
    points_mm : array_like, shape (..., 3)
        Lab coordinates in mm.

    Returns
    -------
    ndarray, shape (..., 2)
        Pixel coordinates in px as the camera records them.
    """
    return distort_pixels(project(result.coefficients, points_mm), result.distortion)


def undistort_pixels(pixels_px: np.ndarray, distortion: dict, /, *, iterations: int = 30) -> np.ndarray:
    """Remove lens distortion from measured pixels (inverse of the model used by :func:`project_distorted`).

    The radius map ``r -> r (1 + k1 r^2 + k2 r^4)`` is inverted on its first increasing branch, from 0 to
    the radius where it folds back (``1 + 3 k1 r^2 + 5 k2 r^4 = 0``; none when it never does). A pixel
    beyond the largest radius that branch reaches has no undistorted position in the model and becomes
    NaN: strong k1, k2 pairs fitted to control points fold just outside them, and Newton's method from the
    measured radius then lands on the far branch, hundreds of px off (a held-out point of a real 8-camera
    calibration, 1371 px off, 759 mm in 3D), where NaN lets the other cameras triangulate the point.

    Parameters
    ----------
    pixels_px : array_like, shape (..., 2)
        Measured pixel coordinates in px; NaN propagates.
    distortion : dict
        ``{}`` (identity, returns a copy) or a radial model dict (see the module docstring).
    iterations : int
        Newton iterations on the radius (converges to ~1e-12 px in a few for realistic k1, k2).

    Returns
    -------
    ndarray, shape (..., 2)
        Undistorted pixel coordinates in px, to be used with the plain 11 coefficients; NaN where the model
        has no inverse (beyond its fold).
    """
    pix = np.array(pixels_px, dtype=float)
    if not distortion:
        return pix
    _validate_distortion(distortion)
    k1, k2 = float(distortion["k1"]), float(distortion["k2"])
    c = np.array([distortion["cx_px"], distortion["cy_px"]], dtype=float)
    f = float(distortion["f_px"])
    xy_d = (pix - c) / f
    rd = np.sqrt(np.sum(xy_d * xy_d, axis=-1))
    # The fold: the smallest positive root s = r^2 of 5 k2 s^2 + 3 k1 s + 1 (inf when there is none).
    roots = np.roots([5.0 * k2, 3.0 * k1, 1.0]) if (k1 or k2) else np.array([])
    real = [float(z.real) for z in np.atleast_1d(roots) if abs(z.imag) < 1e-12 and z.real > 0]
    r_fold = math.sqrt(min(real)) if real else math.inf
    rd_fold = r_fold * (1.0 + k1 * r_fold**2 + k2 * r_fold**4) if real else math.inf
    r_top = 0.999 * r_fold  # Newton stays on the first branch, below the fold (where the slope is 0)
    r = np.minimum(rd, r_top)
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(iterations):
            r2 = r * r
            g = r * (1.0 + k1 * r2 + k2 * r2 * r2) - rd
            dg = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2
            r = np.clip(r - g / dg, 0.0, r_top)
        r2 = r * r
        solved = (rd < rd_fold) & (np.abs(r * (1.0 + k1 * r2 + k2 * r2 * r2) - rd) <= 1e-9 * (1.0 + rd))
        scale = np.where(rd > 0, r / np.where(rd > 0, rd, 1.0), 1.0)
        scale = np.where(solved, scale, np.nan)
    return c + f * xy_d * scale[..., None]


# ----------------------------------------------------------------------------------------------------------
# calibration


def _check_inputs(
    points_mm: Any, pixels_px: Any, source: str, min_points: int
) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(points_mm, dtype=float)
    uv = np.asarray(pixels_px, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise CalibrationError(f"{source}: control points must have shape (N, 3) mm, got {X.shape}")
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise CalibrationError(f"{source}: control pixels must have shape (N, 2) px, got {uv.shape}")
    if X.shape[0] != uv.shape[0]:
        raise CalibrationError(
            f"{source}: {X.shape[0]} control points but {uv.shape[0]} pixel rows; they must match one to one"
        )
    bad = ~(np.isfinite(X).all(axis=1) & np.isfinite(uv).all(axis=1))
    if bad.any():
        rows = np.flatnonzero(bad)
        shown = ", ".join(str(i) for i in rows[:10]) + (" ..." if rows.size > 10 else "")
        raise CalibrationError(
            f"{source}: {rows.size} control point(s) have NaN/inf coordinates or pixels (rows {shown}); "
            "drop the points a camera does not see before calibrating"
        )
    n = X.shape[0]
    if n < min_points:
        raise CalibrationError(
            f"{source}: {n} control points are too few; the DLT needs at least {min_points} non-coplanar "
            "points (24 or more spread through the volume are recommended)"
        )
    s = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    ratio = s[-1] / s[0] if s[0] > 0 else 0.0
    if ratio < COPLANARITY_THRESHOLD:
        raise CalibrationError(
            f"{source}: the {n} control points are (nearly) coplanar or collinear (smallest/largest "
            f"singular value of the centred points = {ratio:.2e} < {COPLANARITY_THRESHOLD:g}); the "
            "11-parameter DLT needs points spread in all three dimensions"
        )
    return X, uv


def _normalisers(X: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hartley similarity transforms: S (4x4) for points, T (3x3) for pixels."""
    cX = X.mean(axis=0)
    sX = math.sqrt(3.0) / math.sqrt(np.mean(np.sum((X - cX) ** 2, axis=1)))
    cu = uv.mean(axis=0)
    du = math.sqrt(np.mean(np.sum((uv - cu) ** 2, axis=1)))
    su = math.sqrt(2.0) / du if du > 0 else 1.0
    S = np.diag([sX, sX, sX, 1.0])
    S[:3, 3] = -sX * cX
    T = np.diag([su, su, 1.0])
    T[:2, 2] = -su * cu
    return S, T


def _design(Xh: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Homogeneous DLT design matrix (2N, 12) from homogeneous points (N, 4) and pixels (N, 2)."""
    n = Xh.shape[0]
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -uv[:, :1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -uv[:, 1:] * Xh
    return A


def _P_to_L(P: np.ndarray, centroid_mm: np.ndarray, source: str) -> np.ndarray:
    # P[2, 3] is the (scaled) depth of the lab origin; compare it with the depth of the control points
    if not abs(P[2, 3]) > 1e-6 * abs(P[2, :3] @ centroid_mm + P[2, 3]):
        raise CalibrationError(
            f"{source}: the lab origin lies on the camera's principal plane (P[2, 3] ~ 0), which the "
            "11-parameter form (L12 = 1) cannot represent; move the lab origin in front of the camera"
        )
    return (P / P[2, 3]).ravel()[:11].copy()


def _L_to_P(L: np.ndarray) -> np.ndarray:
    return np.append(np.asarray(L, dtype=float), 1.0).reshape(3, 4)


def _linear(
    X: np.ndarray, uv: np.ndarray, method: str, source: str
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Linear DLT; returns L (11,), condition number, S, T."""
    S, T = _normalisers(X, uv)
    Xh = np.hstack([X, np.ones((X.shape[0], 1))]) @ S.T
    uvn = uv * T[0, 0] + T[:2, 2]
    A = _design(Xh, uvn)
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    cond = float(s[0] / s[10]) if s[10] > 0 else math.inf
    if not s[10] > _DEGENERACY_THRESHOLD * s[0]:
        raise CalibrationError(
            f"{source}: the control points and pixels do not determine the 11 DLT terms (condition number "
            f"{cond:.3g}); check for duplicated points or a degenerate point layout"
        )
    if method == "normalised":
        Pn = Vt[-1].reshape(3, 4)
    elif method == "classic":
        # 11 unknowns with L12 = 1 fixed before solving, raw mm / px; columns equilibrated for the solver
        # (which does not change the least-squares solution).
        Xh1 = np.hstack([X, np.ones((X.shape[0], 1))])
        B = _design(Xh1, uv)
        scale = np.linalg.norm(B[:, :11], axis=0)
        sol, *_ = np.linalg.lstsq(B[:, :11] / scale, -B[:, 11], rcond=None)
        return sol / scale, cond, S, T
    else:
        raise ValueError(f"unknown calibration method {method!r}; use 'normalised' or 'classic'")
    P = np.linalg.solve(T, Pn) @ S
    return _P_to_L(P, X.mean(axis=0), source), cond, S, T


def _refine(
    L0: np.ndarray,
    X: np.ndarray,
    uv: np.ndarray,
    S: np.ndarray,
    T: np.ndarray,
    distortion: str | None,
    source: str,
) -> tuple[np.ndarray, dict]:
    """Non-linear least squares of the reprojection error (px), optionally with radial distortion."""
    # Parameters: the normalised matrix Pn = T P S^-1 scaled so Pn[2, 3] = 1 (all entries O(1)), + k1, k2.
    Pn0 = T @ _L_to_P(L0) @ np.linalg.inv(S)
    Pn0 = Pn0 / Pn0[2, 3]
    Tinv = np.linalg.inv(T)
    n_dist = {"radial_k1": 1, "radial": 2}.get(distortion or "", 0)

    def unpack(p: np.ndarray) -> tuple[np.ndarray, dict]:
        Pn = np.append(p[:11], 1.0).reshape(3, 4)
        P = Tinv @ Pn @ S
        L = (P / P[2, 3]).ravel()[:11]
        if not n_dist:
            return L, {}
        dec = decompose(L)  # the distortion is centred on the current camera's principal point
        d = dict(
            model="radial",
            k1=float(p[11]),
            k2=float(p[12]) if n_dist == 2 else 0.0,
            cx_px=float(dec["principal_point_px"][0]),
            cy_px=float(dec["principal_point_px"][1]),
            f_px=float(np.mean(dec["focal_px"])),
        )
        return L, d

    def residuals(p: np.ndarray) -> np.ndarray:
        L, d = unpack(p)
        return (distort_pixels(project(L, X), d) - uv).ravel()

    p0 = np.concatenate([Pn0.ravel()[:11], np.zeros(n_dist)])
    import scipy.optimize  # here: the module is imported by every 3D job, refinement is rare

    sol = scipy.optimize.least_squares(residuals, p0, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12)
    if not np.all(np.isfinite(sol.x)):
        raise CalibrationError(f"{source}: non-linear DLT refinement diverged")
    L, d = unpack(sol.x)
    # keep the refined solution only if it is not worse than the start (LM never is, but be safe)
    if np.sum(sol.fun**2) > np.sum(residuals(p0) ** 2):
        return unpack(p0)
    return L, d


def _fit(
    points_mm: Any,
    pixels_px: Any,
    refine: bool,
    distortion: str | None,
    method: str,
    source: str,
) -> tuple[np.ndarray, dict, float, np.ndarray, np.ndarray]:
    if distortion not in (None, *DISTORTION_ESTIMATES):
        raise ValueError(f"unknown distortion {distortion!r}; use None or one of {DISTORTION_ESTIMATES}")
    if method not in ("normalised", "classic"):
        raise ValueError(f"unknown calibration method {method!r}; use 'normalised' or 'classic'")
    min_points = 7 if distortion else 6
    X, uv = _check_inputs(points_mm, pixels_px, source, min_points)
    L, cond, S, T = _linear(X, uv, method, source)
    d: dict = {}
    if refine or distortion:
        L, d = _refine(L, X, uv, S, T, distortion, source)
    return L, d, cond, X, uv


def calibrate(
    points_mm: np.ndarray,
    pixels_px: np.ndarray,
    /,
    *,
    refine: bool = False,
    distortion: Literal["radial", "radial_k1"] | None = None,
    method: Literal["normalised", "classic"] = "normalised",
    source: str = "<array>",
) -> np.ndarray:
    """Estimate a camera's 11 DLT coefficients from control points.

    Parameters
    ----------
    points_mm : array_like, shape (N, 3)
        Known lab coordinates of the control points in mm; N >= 6 (>= 7 with distortion), not coplanar.
    pixels_px : array_like, shape (N, 2)
        Their measured pixel coordinates (u, v) in px. No NaN: drop points the camera does not see.
    refine : bool
        Minimise the reprojection error in px by non-linear least squares after the linear solution.
    distortion : {None, "radial", "radial_k1"}
        Also estimate radial lens distortion (implies refinement): k1 and k2, or k1 alone (k2 = 0). The
        returned coefficients are those of the undistorted model; use :func:`calibrate_camera` to get the
        distortion terms too. k1 alone extrapolates better beyond the control points: on rendered walks
        (the walkway longer than the calibration frame) k1 and k2 doubled the 3D error of a distortion-free
        camera at 640x480 (0.16 -> 0.32 mm) and gave 1.11 mm where k1 alone gave 0.83 (true k1 -0.08;
        measured before the distortion centre followed the fit, 2026-12-21).
    method : {"normalised", "classic"}
        Linear solution: homogeneous SVD on Hartley-normalised data (default, see the module docstring), or
        the classic 11-unknown least squares with L12 = 1 (reproduces vaila / Kwon3D coefficients; it does
        not detect a lab origin on the camera's principal plane, where its solution is meaningless).
    source : str
        Name of the data (file, camera) used in error messages.

    Returns
    -------
    ndarray, shape (11,)
        L1..L11 (X, Y, Z in mm -> u, v in px).

    Raises
    ------
    CalibrationError
        Mismatched shapes, NaN rows, too few or (near-)coplanar points (smallest / largest singular value of
        the centred points below :data:`COPLANARITY_THRESHOLD`), or a degenerate system.
    """
    L, *_ = _fit(points_mm, pixels_px, refine, distortion, method, source)
    return L


def calibrate_camera(
    points_mm: np.ndarray,
    pixels_px: np.ndarray,
    /,
    *,
    point_names: Sequence[str] | None = None,
    refine: bool = False,
    distortion: Literal["radial", "radial_k1"] | None = None,
    method: Literal["normalised", "classic"] = "normalised",
    source: str = "<array>",
) -> CalibrationResult:
    """Calibrate one camera and report the fit quality (see :func:`calibrate` for the parameters).

    Parameters
    ----------
    points_mm : array_like, shape (N, 3)
        Control points in mm.
    pixels_px : array_like, shape (N, 2)
        Their pixels in px.
    point_names : sequence of str, optional
        N names of the control points (default ``p1``..``pN``).
    refine, distortion, method, source
        As in :func:`calibrate`.

    Returns
    -------
    CalibrationResult
        Coefficients, distortion dict, RMS and per-point residuals in px, condition number, names.
    """
    L, d, cond, X, uv = _fit(points_mm, pixels_px, refine, distortion, method, source)
    names = [f"p{i + 1}" for i in range(X.shape[0])] if point_names is None else [str(s) for s in point_names]
    if len(names) != X.shape[0]:
        raise CalibrationError(f"{source}: {len(names)} point names for {X.shape[0]} control points")
    res = uv - distort_pixels(project(L, X), d)
    return CalibrationResult(
        coefficients=L,
        distortion=d,
        rms_px=float(np.sqrt(np.mean(np.sum(res**2, axis=1)))),
        residuals_px=res,
        condition_number=cond,
        n_points=int(X.shape[0]),
        point_names=names,
    )


# ----------------------------------------------------------------------------------------------------------
# triangulation


def _normal_equations(
    L: np.ndarray, uv: np.ndarray, seen: np.ndarray, X: np.ndarray | None, weights: np.ndarray | None = None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Accumulate the normal equations of the DLT rows over cameras, for n points at once.

    Returns the 6 distinct entries (m00, m01, m02, m11, m12, m22) of the symmetric M and the 3 entries of r,
    each (n,). Each camera that sees a point adds rows ``a_u = L[0:3] - u L[8:11]``, ``b_u = u - L[3]`` and
    the same for v; with X given, the rows are divided by ``w = L[8:11] @ X + 1`` (weight 1 / w**2);
    ``weights`` (C, n), if given, multiplies each camera's weight per point.
    """
    n = uv.shape[1]
    m = [np.zeros(n) for _ in range(6)]
    r = [np.zeros(n) for _ in range(3)]
    pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    for c in range(L.shape[0]):
        Lc = L[c]
        u = np.where(seen[c], uv[c, :, 0], 0.0)
        v = np.where(seen[c], uv[c, :, 1], 0.0)
        q = seen[c].astype(float)
        if weights is not None:
            q = q * weights[c]
        if X is not None:
            w2 = (X @ Lc[8:11] + 1.0) ** 2
            q = np.where(np.isfinite(w2) & (w2 > 1e-18), q / w2, q)
        a_u = [Lc[k] - u * Lc[8 + k] for k in range(3)]
        a_v = [Lc[4 + k] - v * Lc[8 + k] for k in range(3)]
        b_u = q * (u - Lc[3])
        b_v = q * (v - Lc[7])
        qa_u = [q * a for a in a_u]
        qa_v = [q * a for a in a_v]
        for e, (i, j) in enumerate(pairs):
            m[e] += qa_u[i] * a_u[j] + qa_v[i] * a_v[j]
        for i in range(3):
            r[i] += a_u[i] * b_u + a_v[i] * b_v
    return m, r


def _solve3(m: list[np.ndarray], r: list[np.ndarray], ok: np.ndarray) -> np.ndarray:
    """Solve the batched symmetric 3x3 systems by the adjugate; NaN where not ok or (nearly) singular."""
    a, b, c, d, e, f = m
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    det = a * c00 + b * c01 + c * c02
    scale = ((a + d + f) / 3.0) ** 3
    good = ok & (np.abs(det) > 1e-12 * np.abs(scale))
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(good, 1.0 / np.where(good, det, 1.0), np.nan)
        x = (c00 * r[0] + c01 * r[1] + c02 * r[2]) * inv
        y = (c01 * r[0] + c11 * r[1] + c12 * r[2]) * inv
        z = (c02 * r[0] + c12 * r[1] + c22 * r[2]) * inv
    return np.stack([x, y, z], axis=-1)


def triangulate_with_residuals(
    coefficients: np.ndarray,
    pixels_px: np.ndarray,
    /,
    *,
    min_cameras: int = 2,
    reweight: bool = True,
    weights: np.ndarray | None = None,
) -> Triangulation:
    """Reconstruct lab points from the pixels of several calibrated cameras (DLT least squares).

    Each camera that sees a point contributes two rows ``(L1 - u L9) X + (L2 - u L10) Y + (L3 - u L11) Z =
    u - L4`` (same for v with L5..L8); the batched 3x3 normal equations are solved for all points at once.
    With ``reweight`` the rows are then divided by ``L9 X + L10 Y + L11 Z + 1`` at the first solution and the
    system solved again, so that the solution minimises (to first order) the reprojection error in px rather
    than the algebraic error.

    Parameters
    ----------
    coefficients : array_like, shape (C, 11)
        L1..L11 of each camera.
    pixels_px : array_like, shape (C, ..., 2)
        Undistorted pixels (see :func:`undistort_pixels`) of each point in each camera, in px; NaN = not seen.
    min_cameras : int
        Points seen by fewer cameras (>= 2) are NaN.
    reweight : bool
        Do the one re-weighting iteration described above.
    weights : array_like, shape (C, ...), optional
        Weight of each camera's two rows per point (the shape of ``pixels_px`` without its last axis; 1 =
        a measurement; default all 1). ``residual_px`` stays the unweighted RMS over the cameras used.

    Returns
    -------
    Triangulation
        ``points_mm`` (..., 3), ``residual_px`` (...,) and ``n_cameras`` (...,).
    """
    L = np.asarray(coefficients, dtype=float)
    uv = np.asarray(pixels_px, dtype=float)
    if L.ndim != 2 or L.shape[1] != 11:
        raise ValueError(f"coefficients must have shape (C, 11), got {L.shape}")
    if uv.ndim < 2 or uv.shape[0] != L.shape[0] or uv.shape[-1] != 2:
        raise ValueError(f"pixels_px must have shape (C={L.shape[0]}, ..., 2), got {uv.shape}")
    if min_cameras < 2:
        raise ValueError(f"min_cameras must be >= 2, got {min_cameras}")
    batch = uv.shape[1:-1]
    uv = uv.reshape(L.shape[0], -1, 2)
    n = uv.shape[1]
    wts = None if weights is None else np.asarray(weights, dtype=float).reshape(L.shape[0], n)
    seen_all = np.isfinite(uv).all(axis=-1)  # (C, n)
    n_cam = seen_all.sum(axis=0)
    points = np.full((n, 3), np.nan)
    resid = np.full(n, np.nan)
    for start in range(0, n, _CHUNK):
        sl = slice(start, min(start + _CHUNK, n))
        uvc, seen = uv[:, sl], seen_all[:, sl]
        ok = n_cam[sl] >= min_cameras
        wc = None if wts is None else wts[:, sl]
        X = _solve3(*_normal_equations(L, uvc, seen, None, wc), ok)
        if reweight:
            X = _solve3(
                *_normal_equations(L, uvc, seen, np.nan_to_num(X), wc), ok & np.isfinite(X).all(axis=1)
            )
        err2 = np.sum((project(L, X) - uvc) ** 2, axis=-1)  # (C, n)
        with np.errstate(invalid="ignore", divide="ignore"):
            resid[sl] = np.sqrt(np.where(seen, err2, 0.0).sum(axis=0) / seen.sum(axis=0))
        resid[sl][~np.isfinite(X).all(axis=1)] = np.nan
        points[sl] = X
    return Triangulation(
        points_mm=points.reshape(*batch, 3),
        residual_px=resid.reshape(batch),
        n_cameras=n_cam.astype(np.int64).reshape(batch),
    )


def triangulate(
    coefficients: np.ndarray, pixels_px: np.ndarray, /, *, min_cameras: int = 2, reweight: bool = True
) -> np.ndarray:
    """Reconstruct lab points from several cameras; see :func:`triangulate_with_residuals`.

    Parameters
    ----------
    coefficients : array_like, shape (C, 11)
        L1..L11 of each camera.
    pixels_px : array_like, shape (C, N, 2) or (C, ..., 2)
        Undistorted pixels in px; NaN = not seen.
    min_cameras : int
        Points seen by fewer cameras are NaN.
    reweight : bool
        One re-weighting iteration towards the px reprojection error.

    Returns
    -------
    ndarray, shape (N, 3) or (..., 3)
        Lab coordinates in mm.
    """
    return triangulate_with_residuals(
        coefficients, pixels_px, min_cameras=min_cameras, reweight=reweight
    ).points_mm


# ----------------------------------------------------------------------------------------------------------
# validation and camera geometry


def leave_one_out_errors_mm(
    points_mm: np.ndarray, pixels_by_camera: np.ndarray, /, **calibrate_kwargs: Any
) -> np.ndarray:
    """3D error of each control point when it is left out of every camera's calibration.

    Parameters
    ----------
    points_mm : array_like, shape (N, 3)
        Control points in mm.
    pixels_by_camera : array_like, shape (C, N, 2)
        Their pixels in each camera in px; NaN = not seen (such rows are dropped from that camera's fit).
    **calibrate_kwargs
        Passed to :func:`calibrate` (``refine``, ``method``, ``source``); with ``distortion`` the left-out
        pixels are undistorted before triangulation. ``distortions`` (sequence of C): each camera's own
        ``distortion`` instead of one for all.

    Returns
    -------
    ndarray, shape (N,)
        Distance in mm between the triangulated left-out point and its known position (NaN if fewer than 2
        cameras see it).
    """
    X = np.asarray(points_mm, dtype=float)
    uv = np.asarray(pixels_by_camera, dtype=float)
    source = calibrate_kwargs.pop("source", "<array>")
    per_camera = calibrate_kwargs.pop("distortions", None)
    if uv.ndim != 3 or uv.shape[1:] != (X.shape[0], 2) or X.ndim != 2 or X.shape[1] != 3:
        raise CalibrationError(
            f"{source}: points must be (N, 3) and pixels (C, N, 2) with the same N; got {X.shape}, {uv.shape}"
        )
    n, n_cam = X.shape[0], uv.shape[0]
    errors = np.full(n, np.nan)
    for i in range(n):  # loop over control points (tens), not over data
        keep = np.arange(n) != i
        Ls = np.empty((n_cam, 11))
        uv_i = np.empty((n_cam, 1, 2))
        for c in range(n_cam):
            seen = keep & np.isfinite(uv[c]).all(axis=1)
            kwargs = dict(calibrate_kwargs)
            if per_camera is not None:
                kwargs["distortion"] = per_camera[c]
            res = calibrate_camera(
                X[seen], uv[c, seen], source=f"{source} camera {c} without point {i}", **kwargs
            )
            Ls[c] = res.coefficients
            uv_i[c, 0] = undistort_pixels(uv[c, i], res.distortion)
        errors[i] = np.linalg.norm(triangulate(Ls, uv_i)[0] - X[i])
    return errors


def decompose(coefficients: np.ndarray, /) -> dict:
    """Split a camera's DLT into intrinsic and extrinsic parameters (RQ decomposition of P).

    Parameters
    ----------
    coefficients : array_like, shape (11,)
        L1..L11.

    Returns
    -------
    dict
        ``K`` (3, 3) intrinsic matrix in px with ``K[2, 2] = 1`` and positive diagonal; ``R`` (3, 3) rotation
        lab -> camera (rows: camera x right, y down, z viewing direction, in lab coordinates); ``centre_mm``
        (3,) camera centre in the lab frame; ``principal_point_px`` (2,); ``focal_px`` (2,) (fx, fy);
        ``skew`` (K[0, 1], px). ``P = s K [R | -R centre]`` for some scale s.
    """
    P = _L_to_P(coefficients)
    M = P[:, :3]
    sign = np.sign(np.linalg.det(M))
    if sign == 0:
        raise CalibrationError("DLT coefficients are degenerate (det of the left 3x3 of P is 0)")
    import scipy.linalg

    K, R = scipy.linalg.rq(sign * M)
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    centre = -np.linalg.solve(M, P[:, 3])
    K = K / K[2, 2]
    return {
        "K": K,
        "R": R,
        "centre_mm": centre,
        "principal_point_px": np.array([K[0, 2], K[1, 2]]),
        "focal_px": np.array([K[0, 0], K[1, 1]]),
        "skew": float(K[0, 1]),
    }


# ----------------------------------------------------------------------------------------------------------
# serialisation


def to_dict(result: CalibrationResult, /) -> dict:
    """JSON-serialisable form of a calibration (plain lists, floats, ints, str; no numpy types).

    Parameters
    ----------
    result : CalibrationResult
        The calibration to serialise.

    Returns
    -------
    dict
        Keys ``format``, ``coefficients`` (11 floats L1..L11), ``distortion``, ``rms_px``, ``residuals_px``
        (N x 2), ``condition_number``, ``n_points``, ``point_names``.
    """
    dist = {k: (v if isinstance(v, str) else float(v)) for k, v in result.distortion.items()}
    return {
        "format": _DICT_FORMAT,
        "coefficients": [float(x) for x in np.asarray(result.coefficients, dtype=float)],
        "distortion": dist,
        "rms_px": float(result.rms_px),
        "residuals_px": [[float(a), float(b)] for a, b in np.asarray(result.residuals_px, dtype=float)],
        "condition_number": float(result.condition_number),
        "n_points": int(result.n_points),
        "point_names": [str(s) for s in result.point_names],
    }


def _float_or_nan(value: Any) -> float:
    """JSON null (how kinesync.io writes NaN) or a missing key -> NaN."""
    return math.nan if value is None else float(value)


def from_dict(d: dict, /, *, source: str = "<dict>") -> CalibrationResult:
    """Inverse of :func:`to_dict`.

    Parameters
    ----------
    d : dict
        As written by :func:`to_dict` (``coefficients`` is required, the rest optional).
    source : str
        Name of the file in error messages.

    Returns
    -------
    CalibrationResult
        Unknown keys (added by the workflow, e.g. ``camera``) are ignored.
    """
    try:
        L = np.asarray(d["coefficients"], dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{source}: no valid 'coefficients' list in calibration ({exc})") from exc
    if L.shape != (11,) or not np.all(np.isfinite(L)):
        raise CalibrationError(
            f"{source}: 'coefficients' must be 11 finite numbers L1..L11, got shape {L.shape}"
        )
    dist = dict(d.get("distortion") or {})
    try:
        _validate_distortion(dist)
    except ValueError as exc:
        raise CalibrationError(f"{source}: {exc}") from exc
    res = np.asarray(d.get("residuals_px", []), dtype=float).reshape(-1, 2)
    return CalibrationResult(
        coefficients=L,
        distortion=dist,
        rms_px=_float_or_nan(d.get("rms_px")),
        residuals_px=res,
        condition_number=_float_or_nan(d.get("condition_number")),
        n_points=int(d.get("n_points", res.shape[0])),
        point_names=[str(s) for s in d.get("point_names", [])],
    )
