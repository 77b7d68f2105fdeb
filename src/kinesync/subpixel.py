"""Sub-pixel marker centres by a Gaussian peak fit (refines the intensity-weighted centroid).

The intensity-weighted centroid of a thresholded blob (:mod:`kinesync.digitise_blobs`) is biased by the
threshold (the blob's faint rim is cut where it dips below it, differently at every sub-pixel phase) and by
the background texture inside the grown component: for markers 2-4 px across both errors change slowly as
the marker moves, so the DFT low-pass keeps them (they are not white). The classic remedy from particle
image velocimetry is the three-point Gaussian estimator: fit a parabola to the logarithm of the intensities
at the brightest pixel and its two neighbours, once along each axis (Willert & Gharib 1991; Raffel et al.,
*Particle Image Velocimetry*, ch. 5). It is unbiased for a Gaussian spot, whatever its sub-pixel phase.

Method, for K blobs at once (all numpy on a (K, P, P) stack of patches):

1. A square patch of ``P = 2 R + 1`` px of the frame is cut out around each rounded centroid; the patches are
   stacked into one tall mosaic.
2. Background: the same grey-level top-hat (``background_ksize``) as the detector, minus the detector's
   pedestal. ``R`` is at least ``background_ksize - 1`` plus the search radius, so the patch centres are not
   affected by the seams between stacked patches.
3. The top-hat is smoothed by a Gaussian of ``sigma_px``, matched to the blob size (a spot blurred by a
   Gaussian of about its own radius is close to a Gaussian, even a flat-topped disc or a short motion streak).
4. The brightest smoothed pixel within ``search_px`` of the centroid and its four neighbours give the
   sub-pixel offsets ``d = (ln I[-1] - ln I[+1]) / (2 (ln I[-1] - 2 ln I[0] + ln I[+1]))`` per axis.

A blob whose fit is not a proper peak (a non-negative curvature, a neighbour at or below zero, ``|d| > 0.5``,
the patch leaving the image, or the fit further than ``max_shift_px`` from the centroid) keeps its centroid.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["MAX_AREA_PX", "gaussian_peak_refine", "smoothing_sigma_px"]

_FLOOR = 1e-3  # grey levels: log floor
MAX_AREA_PX = 60.0  # largest blob refined by default (see gaussian_peak_refine)


def smoothing_sigma_px(area_px: np.ndarray) -> float:
    """Gaussian smoothing for :func:`gaussian_peak_refine` from the blobs' above-threshold areas (px).

    Half the equivalent-disc radius of the median blob, at least 0.7 px: ``max(0.7, 0.5 sqrt(A / pi))``.
    """
    a = np.asarray(area_px, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return 0.7
    return float(max(0.7, 0.5 * np.sqrt(np.median(a) / np.pi)))


def gaussian_peak_refine(
    gray: np.ndarray,
    uv_px: np.ndarray,
    *,
    pedestal: float,
    background_ksize: int,
    sigma_px: float,
    area_px: np.ndarray | None = None,
    max_area_px: float = MAX_AREA_PX,
    search_px: int = 2,
    max_shift_px: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine blob centres by a three-point Gaussian fit of the smoothed top-hat.

    Parameters
    ----------
    gray : ndarray of uint8, shape (H, W)
        The frame the blobs were found in.
    uv_px : ndarray, shape (K, 2)
        Starting centres (u, v) px, e.g. the intensity-weighted centroids (design.md pixel convention).
    pedestal : float
        Top-hat pedestal of the frame in grey levels (``Blobs.pedestal``).
    background_ksize : int
        Square kernel of the top-hat background, px (as in :func:`kinesync.digitise_blobs.detect_blobs`).
    sigma_px : float
        Gaussian smoothing in px (see :func:`smoothing_sigma_px`).
    area_px : ndarray, shape (K,), optional
        Above-threshold areas of the blobs (px). When given, blobs larger than ``max_area_px`` keep their
        start, and so does blob i when another blob j of the K is closer than ``3 sigma_px + r_j + 1``
        px, ``r_j = sqrt(area_j / pi)`` (j's smoothed light would pull i's peak).
    max_area_px : float, optional
        Largest blob refined (px). Measured on simulated video: for markers of 2-8 px across (areas up to
        ~55 px) the fit halves the centroid error; flat-topped discs ~10 px across (area ~110 px) get worse
        (the weighted centroid of so many pixels is already good).
    search_px : int, optional
        The peak is searched within this many px (Chebyshev) of the rounded start.
    max_shift_px : float, optional
        A refined centre further than this from the start is rejected (the start is kept).

    Returns
    -------
    uv_px : ndarray, shape (K, 2)
        Refined centres; the start where the fit was rejected.
    refined : ndarray of bool, shape (K,)
        True where the Gaussian fit was used.
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    out = uv.copy()
    k_blobs = uv.shape[0]
    refined = np.zeros(k_blobs, bool)
    if k_blobs == 0:
        return out, refined
    h, w = gray.shape
    k = int(background_ksize) | 1
    s = int(search_px)
    r = max(k - 1 + s + 1, int(np.ceil(3.0 * sigma_px)) + s + 1)
    size = 2 * r + 1
    finite = np.isfinite(uv).all(axis=1)
    ci = np.zeros((k_blobs, 2), np.int64)
    ci[finite] = np.rint(uv[finite]).astype(np.int64)
    inside = finite & (ci[:, 0] >= r) & (ci[:, 0] < w - r) & (ci[:, 1] >= r) & (ci[:, 1] < h - r)
    if area_px is not None:
        area = np.asarray(area_px, dtype=np.float64).reshape(-1)
        inside &= area <= max_area_px
        if k_blobs > 1:
            d = np.hypot(uv[:, None, 0] - uv[None, :, 0], uv[:, None, 1] - uv[None, :, 1])
            np.fill_diagonal(d, np.inf)
            reach = 3.0 * sigma_px + np.sqrt(np.maximum(area, 0.0) / np.pi) + 1.0  # (K,) of blob j
            inside &= ~(d < reach[None, :]).any(axis=1)
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return out, refined
    c = ci[idx]
    mosaic = np.concatenate([gray[v - r : v + r + 1, u - r : u + r + 1] for u, v in c], axis=0)
    tophat = cv2.morphologyEx(
        mosaic, cv2.MORPH_TOPHAT, np.ones((k, k), np.uint8), borderType=cv2.BORDER_REPLICATE
    )
    diff = tophat.astype(np.float32) - np.float32(pedestal)
    sm = cv2.GaussianBlur(diff, (0, 0), float(sigma_px), borderType=cv2.BORDER_REPLICATE)
    sm = sm.reshape(idx.size, size, size)
    # Brightest smoothed pixel in the (2 s + 1)^2 box at the centre.
    box = sm[:, r - s : r + s + 1, r - s : r + s + 1].reshape(idx.size, -1)
    arg = np.argmax(box, axis=1)
    iy = arg // (2 * s + 1) + (r - s)
    ix = arg % (2 * s + 1) + (r - s)
    n = np.arange(idx.size)
    centre = sm[n, iy, ix]
    logs = np.log(
        np.maximum(
            np.stack(
                [sm[n, iy, ix - 1], centre, sm[n, iy, ix + 1], sm[n, iy - 1, ix], centre, sm[n, iy + 1, ix]],
                axis=1,
            ),
            _FLOOR,
        )
    )
    ok = (sm[n, iy, ix - 1] > 0) & (sm[n, iy, ix + 1] > 0) & (sm[n, iy - 1, ix] > 0) & (sm[n, iy + 1, ix] > 0)
    den_u = logs[:, 0] - 2.0 * logs[:, 1] + logs[:, 2]
    den_v = logs[:, 3] - 2.0 * logs[:, 4] + logs[:, 5]
    ok &= (den_u < 0) & (den_v < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        du = np.where(ok, 0.5 * (logs[:, 0] - logs[:, 2]) / den_u, 0.0)
        dv = np.where(ok, 0.5 * (logs[:, 3] - logs[:, 5]) / den_v, 0.0)
    ok &= (np.abs(du) <= 0.5) & (np.abs(dv) <= 0.5)
    new = np.stack([c[:, 0] - r + ix + du, c[:, 1] - r + iy + dv], axis=1)
    ok &= np.hypot(*(new - uv[idx]).T) <= max_shift_px
    out[idx[ok]] = new[ok]
    refined[idx[ok]] = True
    return out, refined
