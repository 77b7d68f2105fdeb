"""Pinhole camera models of the simulator.

Pixel convention of design.md: the centre of the top-left pixel is (0, 0).

A camera maps lab points X (mm) to pixels by ``x_cam = R (X - C)``, ``u = fx x/z + cx``, ``v = fy y/z + cy``
(u right, v down), i.e. ``P = K [R | -R C]``; an optional radial distortion ``k1`` acts on the normalised
coordinates: ``(x, y) -> (x, y) (1 + k1 (x^2 + y^2))``. The DLT form is ``L = (P / P[2, 3]).ravel()[:11]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["CameraModel", "look_at", "project", "projection_to_dlt"]


def project(p: NDArray[np.float64], points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """Project lab points with a 3x4 projection matrix (no distortion).

    Parameters
    ----------
    p : ndarray, shape (3, 4)
        Projection matrix, pixel convention of design.md.
    points_mm : ndarray, shape (..., 3)
        Lab points, mm.

    Returns
    -------
    ndarray, shape (..., 2)
        u, v in px.
    """
    pts = np.asarray(points_mm, dtype=float)
    h = pts @ p[:, :3].T + p[:, 3]
    return h[..., :2] / h[..., 2:3]


def projection_to_dlt(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """The 11 DLT coefficients L1..L11 of a projection matrix, shape (11,): ``(P / P[2, 3]).ravel()[:11]``."""
    return (np.asarray(p, dtype=float) / p[2, 3]).ravel()[:11]


def look_at(centre_mm: NDArray[np.float64], target_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation (3, 3) of a camera at ``centre_mm`` looking at ``target_mm``, image v pointing down, no roll.

    Rows are the camera x (image right), y (image down) and z (optical axis) axes in lab coordinates.
    """
    forward = np.asarray(target_mm, dtype=float) - np.asarray(centre_mm, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One simulated camera.

    Attributes
    ----------
    name : camera name in study.yaml.
    width_px, height_px : image size.
    fps : frame rate, Hz.
    t0_s : reference-clock time of frame 0 (mid-exposure), s; 0 for the reference camera.
    offset_frames : ``t0_s * fps`` (the configured offset in this camera's frames).
    K : (3, 3) intrinsics (fx = fy, principal point at the image centre ``((W-1)/2, (H-1)/2)``).
    R : (3, 3) world-to-camera rotation.
    centre_mm : (3,) camera centre in the lab frame.
    k1 : radial distortion coefficient (normalised coordinates), 0 = ideal pinhole.
    """

    name: str
    width_px: int
    height_px: int
    fps: float
    t0_s: float
    offset_frames: float
    K: NDArray[np.float64]
    R: NDArray[np.float64]
    centre_mm: NDArray[np.float64]
    k1: float = 0.0

    @property
    def t(self) -> NDArray[np.float64]:
        """Translation (3,) mm: ``x_cam = R X + t``."""
        return -self.R @ self.centre_mm

    @property
    def P(self) -> NDArray[np.float64]:  # noqa: N802 - the conventional name
        """Projection matrix (3, 4), pixel convention of design.md (ignores ``k1``)."""
        return self.K @ np.column_stack([self.R, self.t])

    @property
    def dlt(self) -> NDArray[np.float64]:
        """DLT coefficients L1..L11, shape (11,)."""
        return projection_to_dlt(self.P)

    @property
    def optical_axis(self) -> NDArray[np.float64]:
        """Unit viewing direction (3,) in the lab frame."""
        return self.R[2].copy()

    def depth_mm(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distance along the optical axis, shape (...,) mm, of points (..., 3) mm."""
        return (np.asarray(points_mm, dtype=float) - self.centre_mm) @ self.R[2]

    def project(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """True image positions (..., 2) px of lab points (..., 3) mm, including the radial distortion."""
        uv = project(self.P, points_mm)
        if self.k1 == 0.0:
            return uv
        c = self.K[:2, 2]
        f = self.K[0, 0]
        n = (uv - c) / f
        r2 = np.sum(n * n, axis=-1, keepdims=True)
        return c + (uv - c) * (1.0 + self.k1 * r2)

    @property
    def distortion(self) -> dict[str, object]:
        """The lens model in the form of :mod:`kinesync.dlt` (``{}`` = none, else the radial model dict)."""
        if self.k1 == 0.0:
            return {}
        return {
            "model": "radial",
            "k1": float(self.k1),
            "k2": 0.0,
            "cx_px": float(self.K[0, 2]),
            "cy_px": float(self.K[1, 2]),
            "f_px": float(self.K[0, 0]),
        }

    def to_json(self) -> dict[str, object]:
        """A JSON-serialisable description (the format of ``truth/cameras.json``)."""
        return {
            "name": self.name,
            "width_px": int(self.width_px),
            "height_px": int(self.height_px),
            "fps": float(self.fps),
            "t0_s": float(self.t0_s),
            "offset_frames": float(self.offset_frames),
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "centre_mm": self.centre_mm.tolist(),
            "P": self.P.tolist(),
            "dlt": self.dlt.tolist(),
            "k1": float(self.k1),
            "distortion": self.distortion,
        }
