"""Calibration of one camera of a study from its matched control-point clicks (the calibration rule)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from kinesync import dlt
from kinesync.errors import CalibrationError

__all__ = [
    "DISTORTION_CHOICES",
    "calibrate_study_camera",
    "loo_reprojection_px",
    "pixels_by_camera",
    "select_distortion",
]

#: ``calibration.distortion``: none, an estimated model (:data:`kinesync.dlt.DISTORTION_ESTIMATES`) or auto.
DISTORTION_CHOICES = ("none", *dlt.DISTORTION_ESTIMATES, "auto")
#: ``auto`` takes k1 when it lowers the camera's leave-one-out reprojection RMS by at least this fraction.
AUTO_MIN_GAIN = 0.1


def pixels_by_camera(
    points: pd.DataFrame, tracks: Mapping[str, pd.DataFrame], cameras: Sequence[str], /
) -> np.ndarray:
    """Stack every camera's matched control-point pixels in the order of `points`.

    Parameters
    ----------
    points : DataFrame
        Control points, columns ``point, X, Y, Z`` (mm).
    tracks : mapping of camera to DataFrame
        Calibration-trial tables, columns ``point, u_px, v_px`` (a point not found is absent).
    cameras : sequence of str
        Camera order of the output.

    Returns
    -------
    ndarray, shape (C, N, 2)
        Pixels in px, NaN where a camera has no pixel for a point.
    """
    names = points["point"].tolist()
    out = np.full((len(cameras), len(names), 2), np.nan)
    for ci, cam in enumerate(cameras):
        df = tracks[cam].set_index("point")
        idx = [n for n in names if n in df.index]
        rows = [names.index(n) for n in idx]
        out[ci, rows] = df.loc[idx, ["u_px", "v_px"]].to_numpy(dtype=float)
    return out


def loo_reprojection_px(
    points_mm: np.ndarray, pixels_px: np.ndarray, /, *, refine: bool, distortion: str | None, source: str
) -> float:
    """RMS over the control points of the reprojection error of each point left out of the calibration, px.

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        Control points the camera sees, mm.
    pixels_px : ndarray, shape (N, 2)
        Their pixels, px (no NaN).
    refine, distortion, source
        As in :func:`kinesync.dlt.calibrate_camera`.

    Returns
    -------
    float
        Leave-one-out RMS of the 2D error, px (NaN when too few points remain to calibrate without one).
    """
    X, uv = np.asarray(points_mm, float), np.asarray(pixels_px, float)
    err = np.full(X.shape[0], np.nan)
    for i in range(X.shape[0]):  # tens of control points
        keep = np.arange(X.shape[0]) != i
        try:
            res = dlt.calibrate_camera(X[keep], uv[keep], refine=refine, distortion=distortion, source=source)
        except CalibrationError:
            return float("nan")
        pred = dlt.distort_pixels(dlt.project(res.coefficients, X[i : i + 1]), res.distortion)[0]
        err[i] = np.hypot(*(pred - uv[i]))
    return float(np.sqrt(np.mean(err**2)))


def select_distortion(
    points_mm: np.ndarray, pixels_px: np.ndarray, /, *, refine: bool = False, source: str = "<calibration>"
) -> tuple[str | None, dict[str, float]]:
    """``calibration.distortion: auto``: the radial k1 term where the control points show it, else none.

    The two models (11-parameter DLT; the same with k1, :func:`kinesync.dlt.calibrate` ``"radial_k1"``) are
    compared by their leave-one-out reprojection RMS (:func:`loo_reprojection_px`): k1 is taken when it lowers
    it by at least :data:`AUTO_MIN_GAIN` (10 %), so that a camera without distortion keeps the simpler model
    (an estimated k1 of a distortion-free lens is noise that extrapolates beyond the calibration frame).

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        Control points the camera sees, mm.
    pixels_px : ndarray, shape (N, 2)
        Their pixels, px.
    refine : bool
        Refinement of the model without distortion (as ``calibration.refine``).
    source : str
        Name for error messages.

    Returns
    -------
    distortion : {None, "radial_k1"}
        The model chosen.
    loo_px : dict
        ``{"none": RMS px, "radial_k1": RMS px}``.
    """
    plain = loo_reprojection_px(points_mm, pixels_px, refine=refine, distortion=None, source=source)
    k1 = loo_reprojection_px(points_mm, pixels_px, refine=True, distortion="radial_k1", source=source)
    chosen = "radial_k1" if np.isfinite(k1) and k1 < (1.0 - AUTO_MIN_GAIN) * plain else None
    return chosen, {"none": plain, "radial_k1": k1}


def calibrate_study_camera(
    points: pd.DataFrame,
    tracks: Mapping[str, pd.DataFrame],
    /,
    *,
    camera: str,
    cameras: Sequence[str],
    refine: bool = False,
    distortion: str | None = None,
    source: str = "<calibration>",
) -> dict:
    """Calibrate `camera` and describe the result (the content of ``calibration/<camera>.json``).

    Parameters
    ----------
    points : DataFrame
        Control points ``point, X, Y, Z`` in mm.
    tracks : mapping of camera to DataFrame
        Matched clicks of every camera (``point, u_px, v_px``), used for the leave-one-out 3D error.
    camera : str
        The camera to calibrate.
    cameras : sequence of str
        All cameras of the study.
    refine : bool
        See :func:`kinesync.dlt.calibrate_camera`.
    distortion : {None, "none", "radial", "radial_k1", "auto"}
        See :func:`kinesync.dlt.calibrate_camera`; ``"auto"``: per camera, :func:`select_distortion`.

    Returns
    -------
    dict
        ``camera``, the fields of :func:`kinesync.dlt.to_dict`, ``points`` (per point: name, residual u, v
        and length in px, leave-one-out 3D error in mm), ``loo_rms_mm``, ``loo_max_mm`` and the camera
        geometry from :func:`kinesync.dlt.decompose` (centre in mm, focal length and principal point in px);
        with ``"auto"`` also ``distortion_selected`` and ``distortion_loo_px`` (both models' leave-one-out
        reprojection RMS).
    """
    if distortion in (None, "none"):
        distortion = None
    if distortion not in (None, *DISTORTION_CHOICES):
        raise CalibrationError(
            f"{source}: unknown distortion {distortion!r}; use one of {list(DISTORTION_CHOICES)}"
        )
    uv = pixels_by_camera(points, tracks, cameras)
    X = points[["X", "Y", "Z"]].to_numpy(dtype=float)
    ci = list(cameras).index(camera)
    seen = np.isfinite(uv[ci]).all(axis=1)
    names = points["point"].to_numpy()[seen].tolist()
    auto: dict = {}
    if distortion == "auto":  # every camera's choice: the leave-one-out 3D error below uses all cameras
        per_camera, loo_px = [], []
        for c in range(len(cameras)):
            ok = np.isfinite(uv[c]).all(axis=1)
            chosen, px = select_distortion(X[ok], uv[c, ok], refine=refine, source=f"{source} ({cameras[c]})")
            per_camera.append(chosen)
            loo_px.append(px)
        distortion = per_camera[ci]
        auto = {"distortion_selected": distortion or "none", "distortion_loo_px": loo_px[ci]}
        loo_kwargs: dict = {"distortions": per_camera}
    else:
        loo_kwargs = {"distortion": distortion}
    result = dlt.calibrate_camera(
        X[seen], uv[ci, seen], point_names=names, refine=refine, distortion=distortion, source=source
    )
    loo = dlt.leave_one_out_errors_mm(X, uv, refine=refine, source=source, **loo_kwargs)
    geometry = dlt.decompose(result.coefficients)
    doc = dlt.to_dict(result)
    loo_seen = loo[seen]
    doc.update(
        {
            "camera": camera,
            "points": [
                {
                    "point": n,
                    "residual_u_px": float(r[0]),
                    "residual_v_px": float(r[1]),
                    "residual_px": float(np.hypot(*r)),
                    "loo_error_mm": float(e),
                }
                for n, r, e in zip(names, result.residuals_px, loo_seen, strict=True)
            ],
            "loo_rms_mm": float(np.sqrt(np.nanmean(loo**2))),
            "loo_max_mm": float(np.nanmax(loo)),
            "centre_mm": geometry["centre_mm"].tolist(),
            "focal_px": geometry["focal_px"].tolist(),
            "principal_point_px": geometry["principal_point_px"].tolist(),
            **auto,
        }
    )
    if not np.isfinite(doc["loo_rms_mm"]):
        raise CalibrationError(f"{source}: no control point is seen by two cameras")
    return doc


def calibrate_from_videos(study, /, **kwargs) -> dict[str, dlt.CalibrationResult]:
    """Calibrate every camera of a study straight from its calibration videos and clicks (no workflow).

    Reads the control points and clicks, matches the clicks to blobs of each camera's calibration video
    (:func:`kinesync.digitise.digitise_calibration`) and runs :func:`calibrate_study_camera` per camera.

    Parameters
    ----------
    study : kinesync.study.Study
        A checked study (:func:`kinesync.study.load_study`).
    **kwargs
        ``refine`` and ``distortion``, passed to :func:`calibrate_study_camera`.

    Returns
    -------
    dict of str to CalibrationResult
        One calibration per camera, in study order.
    """
    from kinesync.digitise import digitise_calibration
    from kinesync.study import read_clicks, read_control_points

    points = read_control_points(study.control_points_path)
    clicks = read_clicks(study.clicks_path, cameras=study.cameras, points=list(points["point"]))
    matched = {
        c: digitise_calibration(
            study.video(study.calibration_trial, c), clicks[clicks.camera == c][["point", "u", "v"]]
        )
        for c in study.cameras
    }
    return {
        c: dlt.from_dict(calibrate_study_camera(points, matched, camera=c, cameras=study.cameras, **kwargs))
        for c in study.cameras
    }
