"""Calibration of one camera of a study from its matched control-point clicks (the calibration rule)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from kinesync import dlt
from kinesync.errors import CalibrationError

__all__ = ["calibrate_study_camera", "pixels_by_camera"]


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
    refine, distortion
        See :func:`kinesync.dlt.calibrate_camera`.

    Returns
    -------
    dict
        ``camera``, the fields of :func:`kinesync.dlt.to_dict`, ``points`` (per point: name, residual u, v
        and length in px, leave-one-out 3D error in mm), ``loo_rms_mm``, ``loo_max_mm`` and the camera
        geometry from :func:`kinesync.dlt.decompose` (centre in mm, focal length and principal point in px).
    """
    if distortion in (None, "none"):
        distortion = None
    uv = pixels_by_camera(points, tracks, cameras)
    X = points[["X", "Y", "Z"]].to_numpy(dtype=float)
    ci = list(cameras).index(camera)
    seen = np.isfinite(uv[ci]).all(axis=1)
    names = points["point"].to_numpy()[seen].tolist()
    result = dlt.calibrate_camera(
        X[seen], uv[ci, seen], point_names=names, refine=refine, distortion=distortion, source=source
    )
    loo = dlt.leave_one_out_errors_mm(X, uv, refine=refine, distortion=distortion, source=source)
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
