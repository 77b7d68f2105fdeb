"""Rendering of retro-reflective markers into 8-bit frames and MJPG AVI writing.

Each marker is a sphere seen as a bright shaded disc: radiance
``L(d) = L_edge + (L_peak - L_edge)(1 - (d/r)^2)`` at distance d from the projected centre, radius
``r = f * R_marker / depth``, coverage ``1 / (1 + exp((d - r) / edge_px))`` (a soft edge, like a lens blur).
Pixels integrate the disc over their area (``supersample`` x ``supersample`` sub-pixel samples placed
symmetrically about each pixel centre) and over the exposure (``n_exposure`` instants placed symmetrically
about the frame time), and the disc is alpha-composited over the background. Every weight is symmetric about
the projected centre, so the background-subtracted intensity-weighted centroid equals the true projection of
the sphere centre at mid-exposure (up to the second-order motion term, far below 0.01 px).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from kinesync.errors import VideoError
from kinesync.sim.cameras import CameraModel

__all__ = ["MarkerPatches", "background", "compose_frames", "interlace", "render_patches", "write_avi"]

L_PEAK = 250.0
L_EDGE = 175.0


def background(width_px: int, height_px: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """A static, smooth, mid-dark grey textured background, shape (H, W) float32 grey levels.

    The texture is drawn on a coarse grid fixed in the field of view and resized, so that 320x240 and 640x480
    images of the same seed show the same scene; a darker blurred region plays the role of a silhouette or
    doorway.
    """
    coarse = rng.normal(0.0, 1.0, (9, 12)).astype(np.float32)
    fine = rng.normal(0.0, 1.0, (30, 40)).astype(np.float32)
    size = (width_px, height_px)
    tex = cv2.resize(coarse, size, interpolation=cv2.INTER_CUBIC) + 0.35 * cv2.resize(
        fine, size, interpolation=cv2.INTER_CUBIC
    )
    tex = (tex - tex.mean()) / max(float(tex.std()), 1e-6)
    v, u = np.mgrid[0:height_px, 0:width_px].astype(np.float32)
    u /= width_px
    v /= height_px
    # a dark, soft-edged vertical region (doorway / silhouette) at a seed-dependent place
    uc, half_w = rng.uniform(0.15, 0.85), rng.uniform(0.06, 0.12)
    door = 1.0 / (1.0 + np.exp((np.abs(u - uc) - half_w) / 0.01)) * 1.0 / (1.0 + np.exp((0.2 - v) / 0.02))
    img = 72.0 + 10.0 * tex - 12.0 * (v - 0.5) - 28.0 * door
    return np.clip(img, 15.0, 140.0).astype(np.float32)


@dataclass(frozen=True, eq=False)
class MarkerPatches:
    """Rendered marker footprints of one video.

    Attributes
    ----------
    corner : ndarray, shape (N, M, 2) int64
        (row, column) of each patch's top-left pixel.
    alpha : ndarray, shape (N, M, P, P) float32
        Exposure- and area-averaged coverage (0..1).
    radiance : ndarray, shape (N, M, P, P) float32
        Exposure- and area-averaged ``coverage * L`` (grey levels).
    depth_mm : ndarray, shape (N, M)
        Depth of each marker (compositing order: far first).
    """

    corner: NDArray[np.int64]
    alpha: NDArray[np.float32]
    radiance: NDArray[np.float32]
    depth_mm: NDArray[np.float64]


def render_patches(
    camera: CameraModel,
    positions: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    times_s: NDArray[np.float64],
    *,
    marker_radius_mm: float,
    exposure_s: float,
    n_exposure: int,
    supersample: int,
    edge_px: float = 0.25,
) -> MarkerPatches:
    """Render small anti-aliased, motion-blurred patches around every marker.

    Parameters
    ----------
    camera : CameraModel
    positions : callable
        ``positions(times_s (T,)) -> (T, M, 3)`` mm, reference clock.
    times_s : ndarray, shape (N,)
        Reference-clock mid-exposure times of the frames, s.
    marker_radius_mm : float
        Sphere radius, mm.
    exposure_s : float
        Shutter time, s (0 = no blur).
    n_exposure : int
        Number of time samples across the exposure (symmetric about the frame time).
    supersample : int
        Sub-pixel samples per pixel and axis.

    Returns
    -------
    MarkerPatches
    """
    times_s = np.asarray(times_s, dtype=float)
    n_e = max(int(n_exposure), 1) if exposure_s > 0 else 1
    tau = ((np.arange(n_e) + 0.5) / n_e - 0.5) * exposure_s
    sample_t = (times_s[:, None] + tau[None, :]).ravel()
    pts = positions(sample_t)  # (N*E, M, 3)
    n, m = len(times_s), pts.shape[1]
    pts = pts.reshape(n, n_e, m, 3)
    uv = camera.project(pts)  # (N, E, M, 2)
    depth = camera.depth_mm(pts)
    radius = camera.K[0, 0] * marker_radius_mm / depth  # (N, E, M) px
    centre = uv.mean(axis=1)  # (N, M, 2)
    spread = np.max(np.abs(uv - centre[:, None]), axis=(1, 3))  # (N, M)
    half = int(np.ceil(np.max(radius) + np.max(spread) + 1.5))
    size = 2 * half + 1
    s = int(supersample)
    sub = (np.arange(s) + 0.5) / s - 0.5
    offs = ((np.arange(size) - half)[:, None] + sub[None, :]).ravel().astype(np.float32)  # (size*s,)
    pix = np.rint(centre).astype(np.int64)  # (N, M, 2) column, row of the patch centre
    corner = pix[..., ::-1] - half
    alpha = np.empty((n, m, size, size), np.float32)
    rad = np.empty((n, m, size, size), np.float32)
    soft = np.float32(edge_px)
    chunk = max(1, int(4e6 // (n_e * (size * s) ** 2)))
    for j in range(m):
        for i0 in range(0, n, chunk):
            sl = slice(i0, min(n, i0 + chunk))
            du = (pix[sl, None, j, 0, None] - uv[sl, :, j, 0, None]).astype(
                np.float32
            ) + offs  # (n, E, size*s)
            dv = (pix[sl, None, j, 1, None] - uv[sl, :, j, 1, None]).astype(np.float32) + offs
            r = radius[sl, :, j].astype(np.float32)[..., None, None]
            d = np.sqrt(dv[..., :, None] ** 2 + du[..., None, :] ** 2)  # (n, E, rows, cols)
            a = 1.0 / (1.0 + np.exp((d - r) / soft))
            q = np.clip(d / r, 0.0, 1.0)
            lum = a * (L_EDGE + (L_PEAK - L_EDGE) * (1.0 - q * q))
            k = a.shape[0]
            alpha[sl, j] = a.reshape(k, n_e, size, s, size, s).mean(axis=(1, 3, 5))
            rad[sl, j] = lum.reshape(k, n_e, size, s, size, s).mean(axis=(1, 3, 5))
    return MarkerPatches(corner=corner, alpha=alpha, radiance=rad, depth_mm=depth.mean(axis=1))


def compose_frames(
    bg: NDArray[np.float32],
    patches: MarkerPatches,
    *,
    noise_sigma: float,
    rng: np.random.Generator,
) -> Iterable[NDArray[np.uint8]]:
    """Yield the 8-bit frames (H, W): background, markers (far first), Gaussian noise, rounding.

    Parameters
    ----------
    bg : ndarray, shape (H, W) float32
    patches : MarkerPatches
    noise_sigma : float
        Standard deviation of the per-pixel, per-frame Gaussian noise, grey levels.
    rng : numpy Generator
        Noise source (seeded by the caller).
    """
    h, w = bg.shape
    size = patches.alpha.shape[-1]
    pad = size + 1
    for i in range(patches.alpha.shape[0]):
        canvas = np.pad(bg, pad, mode="edge")
        for j in np.argsort(-patches.depth_mm[i], kind="stable"):
            r0, c0 = patches.corner[i, j] + pad
            if not (0 <= r0 <= canvas.shape[0] - size and 0 <= c0 <= canvas.shape[1] - size):
                continue  # outside the padded canvas (never inside the checked field of view)
            view = canvas[r0 : r0 + size, c0 : c0 + size]
            view *= 1.0 - patches.alpha[i, j]
            view += patches.radiance[i, j]
        img = canvas[pad : pad + h, pad : pad + w]
        if noise_sigma > 0:
            img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
        yield np.clip(np.rint(img), 0, 255).astype(np.uint8)


def interlace(fields: Iterable[NDArray[np.uint8]], *, first: str) -> Iterator[NDArray[np.uint8]]:
    """Weave images of the scene, in exposure order, into interlaced frames, two images per frame.

    Parameters
    ----------
    fields : iterable of ndarray, shape (H, W) uint8
        Whole images at the field times (2 per frame, an even number); frame k keeps the rows of its first
        field from image 2k and the other rows from image 2k + 1.
    first : {"top_first", "bottom_first"}
        The field exposed first: top = rows 0, 2, 4, ...; bottom = rows 1, 3, 5, ...

    Yields
    ------
    ndarray, shape (H, W) uint8
    """
    if first not in ("top_first", "bottom_first"):
        raise ValueError(f"first must be 'top_first' or 'bottom_first', not {first!r}")
    p = 0 if first == "top_first" else 1
    it = iter(fields)
    for a in it:
        b = next(it, None)
        if b is None:
            raise ValueError("interlace: an odd number of field images (two per frame)")
        frame = b.copy()
        frame[p::2] = a[p::2]
        yield frame


def write_avi(path: Path, frames: Iterable[NDArray[np.uint8]], *, fps: float, quality: int) -> int:
    """Write grey frames to an MJPG AVI with OpenCV's built-in (deterministic) MJPEG writer.

    Frames are written as 3 equal channels (FFmpeg cannot decode the built-in writer's 1-channel output).

    Parameters
    ----------
    path : Path
        Output ``.avi``.
    frames : iterable of ndarray, shape (H, W) uint8
    fps : float
        Frame rate stored in the header, Hz.
    quality : int
        JPEG quality 1..100.

    Returns
    -------
    int
        Number of frames written.
    """
    writer: cv2.VideoWriter | None = None
    n = 0
    try:
        for frame in frames:
            if writer is None:
                h, w = frame.shape
                writer = cv2.VideoWriter(
                    str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), float(fps), (w, h)
                )
                if not writer.isOpened():
                    raise VideoError(f"{path}: OpenCV cannot open an MJPG writer")
                writer.set(cv2.VIDEOWRITER_PROP_QUALITY, float(quality))
            writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
            n += 1
    finally:
        if writer is not None:
            writer.release()
    return n
