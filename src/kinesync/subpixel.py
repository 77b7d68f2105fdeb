"""Sub-pixel marker centres by a Gaussian peak fit (refines the intensity-weighted centroid).

The intensity-weighted centroid of a thresholded blob (:mod:`kinesync.digitise_blobs`) is biased by the
threshold (the blob's faint rim is cut where it dips below it, differently at every sub-pixel phase) and by
the background texture inside the grown component: for markers 2-4 px across both errors change slowly as
the marker moves, so the DFT low-pass keeps them (they are not white). The classic remedy from particle
image velocimetry is the three-point Gaussian estimator: fit a parabola to the logarithm of the intensities
at the brightest pixel and its two neighbours, once along each axis (Willert & Gharib 1991; Raffel et al.,
*Particle Image Velocimetry*, ch. 5). It is unbiased for a Gaussian spot, whatever its sub-pixel phase.

Method (:func:`refine_centres` for the blobs of one frame, :func:`fit_patches` for many patches at once):

1. Background: a local model per blob (:func:`local_background`): a plane fitted to a ring of pixels
   around it (3-sigma clipping drops glints and halos in the ring), with the marker taken to *cover* it
   (a marker in front of a sloping background is darker on the dark side; see :func:`fit_patches`). A
   grey-level top-hat would follow the texture's minima instead; both errors change slowly as the marker
   moves, so the low-pass filter would keep them.
2. At the pixel nearest to the centroid and its four neighbours, the background-free spot smoothed by a
   Gaussian of ``sigma_px`` (matched to the blob size, :func:`smoothing_sigma_px`; a spot blurred by about
   half its radius is close to a Gaussian, even a flat-topped disc or a short motion streak) is evaluated
   by five dot products with shifted kernels.
3. Per axis ``d = (ln I[-1] - ln I[+1]) / (2 (ln I[-1] - 2 ln I[0] + ln I[+1]))``: for a Gaussian the
   logarithm is exactly quadratic, so any three neighbouring samples give its centre.
4. Spots about a pixel across (fitted sigma below 0.8 px) are moved towards a least-squares fit of a
   pixel-integrated Gaussian (:func:`integrated_gaussian_fit`): the three-point fit takes samples as point
   values, which a spot that small is not (:func:`fit_patches` has the measurements).
5. In the digitiser's tracks, a marker with exactly one other blob within the fit's reach (ankle, heel and
   toe of a side view, 3-6 px apart) is fitted together with it (:func:`fit_spot_pairs`: two integrated
   Gaussians on a plane) instead of keeping its thresholded centroid. 590 camera-trials of 44 rendered
   studies (2026-12-21): gait trials' mean 2D RMS 0.0315 -> 0.0236 px, rods unchanged, one camera-trial
   of 586 worse (+0.0003 px), the same rows found.

A blob keeps its centroid when the fit is not a proper peak (a sample at or below zero, a non-negative
curvature, the result further than ``max_shift_px`` from the centroid), when it is larger than
``max_area_px`` (flat-topped discs ~10 px across get worse, measured), when another blob is within the
smoothing's reach, or when its patch would leave the image. Clipped (saturated) spots are located by their
weighted centroid on the same local background instead of the three-point fit. Measured on simulated 320x240
video (markers 2-4 px across, JPEG, noise, motion blur) with the top-hat background: median error 0.045 ->
0.019 px; at 640x480 0.022 -> 0.013 px; the local background takes another third off (:func:`fit_patches`).

The digitiser tracks with the centroids and refines the tracks in batches of frames (``kinesync.digitise``,
:func:`fit_patches`); :func:`kinesync.digitise_blobs.detect_blobs` refines per call
(``subpixel="gaussian"``, e.g. the calibration's control points, :func:`refine_centres`).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.special import ndtr

__all__ = [
    "MAX_AREA_PX",
    "crowded",
    "cut_patches",
    "fit_patches",
    "fit_spot_pairs",
    "integrated_gaussian_fit",
    "local_background",
    "patch_half_px",
    "refine_centres",
    "smoothing_sigma_px",
    "within_reach",
]

MAX_AREA_PX = 60.0  # largest blob refined by default (see refine_centres)


def smoothing_sigma_px(area_px: np.ndarray) -> float:
    """Gaussian smoothing of the peak fit (:func:`refine_centres`, :func:`fit_patches`) from blob areas (px).

    Half the equivalent-disc radius of the median blob, at least 0.7 px: ``max(0.7, 0.5 sqrt(A / pi))``.
    """
    a = sorted(x for x in np.asarray(area_px, dtype=np.float64).reshape(-1).tolist() if math.isfinite(x))
    if not a:
        return 0.7
    n = len(a)
    med = a[n // 2] if n % 2 else 0.5 * (a[n // 2 - 1] + a[n // 2])
    return float(max(0.7, 0.5 * math.sqrt(max(med, 0.0) / math.pi)))


def refine_centres(
    gray: np.ndarray,
    uv_px: np.ndarray,
    *,
    sigma_px: float,
    area_px: np.ndarray | None = None,
    max_area_px: float = MAX_AREA_PX,
    max_shift_px: float = 1.0,
    integrated: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine the blob centres of one frame by the Gaussian peak fit on the local background
    (:func:`fit_patches`).

    Parameters
    ----------
    gray : ndarray of uint8, shape (H, W)
        The frame (or searched region) the blobs were found in, in the coordinates of ``uv_px``.
    uv_px : ndarray, shape (K, 2)
        Starting centres (u, v) px, e.g. the intensity-weighted centroids (design.md pixel convention).
    sigma_px : float
        Gaussian smoothing in px (see :func:`smoothing_sigma_px`).
    area_px : ndarray, shape (K,), optional
        Above-threshold areas of the blobs (px). When given, blobs larger than ``max_area_px`` keep their
        start, and so does blob i when another blob j of the K is closer than ``3 sigma_px + r_j + 1``
        px, ``r_j = sqrt(area_j / pi)`` (j's smoothed light would pull i's peak); it also places each
        blob's background ring.
    max_area_px : float, optional
        Largest blob refined (px). Measured on simulated video: for markers of 2-8 px across (areas up to
        ~55 px) the fit halves the centroid error; flat-topped discs ~10 px across (area ~110 px) get worse
        (the weighted centroid of so many pixels is already good).
    max_shift_px : float, optional
        A refined centre further than this from the start is rejected (the start is kept).
    integrated : bool, optional
        Move spots about a pixel across towards their integrated-Gaussian fit (see :func:`fit_patches`).

    Returns
    -------
    uv_px : ndarray, shape (K, 2)
        Refined centres; the start where the fit was rejected or the blob's patch
        (:func:`patch_half_px`) leaves ``gray``.
    refined : ndarray of bool, shape (K,)
        True where the Gaussian fit was used.
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    out = uv.copy()
    refined = np.zeros(uv.shape[0], bool)
    if uv.shape[0] == 0:
        return out, refined
    h, w = gray.shape
    half = patch_half_px(float(sigma_px), max_area_px)
    ok = np.isfinite(uv).all(axis=1)
    c = np.rint(np.where(ok[:, None], uv, 0.0)).astype(np.int64)
    ok &= (c[:, 0] >= half) & (c[:, 0] < w - half) & (c[:, 1] >= half) & (c[:, 1] < h - half)
    area = None
    if area_px is not None:
        area = np.asarray(area_px, dtype=np.float64).reshape(-1)
        with np.errstate(invalid="ignore"):
            ok &= area <= max_area_px
        ok &= ~crowded(uv, uv, area, sigma_px=sigma_px, same=np.eye(uv.shape[0], dtype=bool))
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out, refined
    patches = cut_patches(np.asarray(gray, dtype=np.uint8), c[idx], half)
    new, good = fit_patches(
        patches,
        c[idx],
        uv[idx],
        sigma_px=sigma_px,
        area_px=None if area is None else area[idx],
        max_shift_px=max_shift_px,
        integrated=integrated,
    )
    out[idx] = new
    refined[idx] = good
    return out, refined


def crowded(
    uv_px: np.ndarray,
    others_uv_px: np.ndarray,
    others_area_px: np.ndarray,
    *,
    sigma_px: float,
    same: np.ndarray | None = None,
) -> np.ndarray:
    """Whether another blob is close enough to pull each blob's smoothed peak: blob j within
    ``3 sigma_px + r_j + 1`` px, ``r_j = sqrt(area_j / pi)`` (such a blob keeps its start, see
    :func:`refine_centres`).

    Parameters
    ----------
    uv_px : ndarray, shape (..., A, 2)
        The blobs tested (u, v) px; NaN rows are never crowded.
    others_uv_px : ndarray, shape (..., B, 2)
        The blobs of the same frame(s) (u, v) px; NaN rows (padding) count for nothing.
    others_area_px : ndarray, shape (..., B)
        Their above-threshold areas, px.
    sigma_px : float
        Gaussian smoothing of the fit, px.
    same : ndarray of bool, shape (..., A, B), optional
        Pairs that are the same blob (not counted).

    Returns
    -------
    ndarray of bool, shape (..., A)
    """
    return within_reach(uv_px, others_uv_px, others_area_px, sigma_px=sigma_px, same=same)[0].any(axis=-1)


def within_reach(
    uv_px: np.ndarray,
    others_uv_px: np.ndarray,
    others_area_px: np.ndarray,
    *,
    sigma_px: float,
    same: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Which blobs are within the reach of :func:`crowded` of each blob (shapes as there), and the squared
    distances: ``(near (..., A, B) bool, d2 (..., A, B) px^2)``."""
    with np.errstate(invalid="ignore"):
        reach = 3.0 * sigma_px + np.sqrt(np.maximum(others_area_px, 0.0) / np.pi) + 1.0  # (..., B)
        d2 = ((uv_px[..., :, None, :] - others_uv_px[..., None, :, :]) ** 2).sum(axis=-1)  # (..., A, B)
        near = d2 < reach[..., None, :] ** 2
    if same is not None:
        near &= ~same
    return near, d2


@functools.lru_cache(maxsize=64)
def _kernels_for(sigma_key: int) -> tuple[np.ndarray, int]:
    sigma = sigma_key / 100.0
    reach = max(1, math.ceil(3.0 * sigma))
    half = reach + 1
    size = 2 * half + 1
    g = np.exp(-0.5 * (np.arange(-reach, reach + 1) / sigma) ** 2)
    g2 = np.outer(g, g)
    out = np.zeros((5, size, size))
    for n, (dy, dx) in enumerate(((0, -1), (0, 0), (0, 1), (-1, 0), (1, 0))):
        out[n, 1 + dy : 1 + dy + 2 * reach + 1, 1 + dx : 1 + dx + 2 * reach + 1] = g2
    return out.reshape(5, -1).T.copy(), half  # (P * P, 5)


def _shifted_kernels(sigma_px: float) -> tuple[np.ndarray, int]:
    """(P * P, 5) Gaussian kernels centred on a P x P patch's centre and its four neighbours; half = P // 2.

    sigma is rounded to 0.01 px (cached).
    """
    return _kernels_for(max(1, round(100.0 * sigma_px)))


# ---------------------------------------------------------------------------------------------------------
# Batched refinement (the digitiser's tracking loop): patches cut per frame, fitted per batch of frames.


def cut_patches(gray: np.ndarray, centres_px: np.ndarray, half: int) -> np.ndarray:
    """The (2 half + 1)^2 px patches of ``gray`` centred on the pixels ``centres_px``.

    Parameters
    ----------
    gray : ndarray of uint8, shape (H, W)
    centres_px : array_like of int, shape (N, 2)
        Centre pixels (u, v), each at least ``half`` px inside the image.
    half : int

    Returns
    -------
    ndarray of uint8, shape (N, 2 half + 1, 2 half + 1)
        Copies (the frame may be freed). Slices, not a fancy index: a few patches per call.
    """
    size = 2 * half + 1
    uv = np.asarray(centres_px).tolist()
    tiles = [gray[v - half : v + half + 1, u - half : u + half + 1] for u, v in uv]
    return np.array(tiles, dtype=np.uint8) if tiles else np.empty((0, size, size), np.uint8)


RING_GAP_PX = 1.0  # between a marker's equivalent-disc radius and the inner edge of its background ring
RING_WIDTH_PX = 2.0  # width of the background ring
SATURATED = 255  # grey level of a clipped pixel (8-bit video)


def patch_half_px(sigma_px: float, max_area_px: float = MAX_AREA_PX) -> int:
    """Half-size of the raw patches :func:`fit_patches` needs: the fit's samples and, for the largest blob
    refined (``max_area_px``), its background ring (half a pixel off the patch centre)."""
    ring = math.sqrt(max(float(max_area_px), 0.0) / math.pi) + RING_GAP_PX + RING_WIDTH_PX + 0.5
    return max(_shifted_kernels(sigma_px)[1], math.ceil(ring))


@functools.lru_cache(maxsize=64)
def _ring(size: int, r_in_key: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat indices (R,) of the ring ``r_in <= r < r_in + RING_WIDTH_PX`` about a (size, size) patch's
    centre pixel (``r_in = r_in_key / 2``), its plane design matrix (R, 3) and the design's pseudo-inverse
    (3, R)."""
    mid = size // 2
    y, x = np.mgrid[-mid : mid + 1, -mid : mid + 1].astype(np.float64)
    r = np.hypot(x, y).ravel()
    r_in = r_in_key / 2.0
    idx = np.flatnonzero((r >= r_in) & (r < r_in + RING_WIDTH_PX))
    design = np.stack([np.ones(idx.size), x.ravel()[idx], y.ravel()[idx]], axis=1)
    return idx, design, np.linalg.pinv(design)


def local_background(patches: np.ndarray, radius_px: np.ndarray) -> np.ndarray:
    """Planar background of each patch from a ring around its centre pixel, robust to bright pixels in it.

    The ring holds the pixels ``radius_px + RING_GAP_PX + 0.5`` to ``RING_WIDTH_PX`` further from the
    patch's centre pixel (the 0.5 px: the blob centre lies up to half a pixel off it), in steps of 0.5 px. A
    least-squares plane is fitted to it; pixels more than 3 robust sigmas (1.4826 MAD, at least one grey
    level) from that plane (a glint, a neighbour's halo) are dropped and the plane fitted again.

    Parameters
    ----------
    patches : ndarray, shape (N, P, P)
        Raw grey levels, each centred on its blob's nearest pixel.
    radius_px : ndarray, shape (N,)
        Blob radius, px.

    Returns
    -------
    coef : ndarray, shape (N, 3)
        Per patch the plane ``B(x, y) = c0 + c1 x + c2 y`` (grey levels; x to the right, y down, px from the
        centre pixel): ``c0`` is the background at the centre pixel.
    """
    n, size = patches.shape[0], patches.shape[1]
    vals = patches.reshape(n, -1)
    keys = np.rint(2.0 * (np.asarray(radius_px, np.float64).reshape(-1) + RING_GAP_PX + 0.5)).astype(int)
    coef = np.empty((n, 3))
    for key in np.unique(keys).tolist():
        sel = np.flatnonzero(keys == key)
        idx, design, pinv = _ring(size, key)
        v = vals[sel][:, idx].astype(np.float64)  # (m, R)
        c = v @ pinv.T
        resid = v - c @ design.T
        med = _row_median(resid)
        dev = np.abs(resid - med)
        mad = 1.4826 * _row_median(dev)
        w = (dev <= 3.0 * np.maximum(mad, 1.0)).astype(np.float64)
        # Normal equations of the weighted plane from the six weighted sums (1, x, y, x x, x y, y y): with
        # 0/1 weights, integer pixel offsets and grey levels every sum is exact, as np.einsum's was.
        normal = (w @ _ring_moments(size, key))[:, _NORMAL_INDEX] + 1e-9 * np.eye(3)
        rhs = (w * v) @ design
        coef[sel] = np.linalg.solve(normal, rhs[..., None])[..., 0]
    return coef


_NORMAL_INDEX = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])  # (3, 3) into the six sums of _ring_moments


@functools.lru_cache(maxsize=64)
def _ring_moments(size: int, r_in_key: int) -> np.ndarray:
    """(R, 6) columns 1, x, y, x x, x y, y y of the ring pixels of :func:`_ring`."""
    x, y = _ring(size, r_in_key)[1][:, 1:].T
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)


def _row_median(a: np.ndarray) -> np.ndarray:
    """``np.median(a, axis=1, keepdims=True)`` of a finite (m, n) array, bit for bit, by one sort (np.median
    partitions and averages through ``np.mean``: ~4x slower on the (m, ~40) rings)."""
    s = np.sort(a, axis=1)
    k = a.shape[1] // 2
    return s[:, k : k + 1] if a.shape[1] % 2 else (s[:, k - 1 : k] + s[:, k : k + 1]) / 2.0


@functools.lru_cache(maxsize=16)
def _core_design(half: int) -> np.ndarray:
    """Plane design matrix (K, 3) of the (2 half + 1)^2 core pixels about a patch's centre pixel."""
    y, x = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    return np.stack([np.ones(x.size), x.ravel(), y.ravel()], axis=1)


def _covered_spot(raw: np.ndarray, coef: np.ndarray, design: np.ndarray) -> np.ndarray:
    """The background-free spot ``(I - B) (L - B_0) / (L - B)`` (see :func:`fit_patches`) of raw grey levels
    ``raw`` (N, K) at the pixels of ``design`` (K, 3), the planes ``coef`` (N, 3) of :func:`local_background`;
    ``L`` the brightest of each row's pixels, the factor kept within 0.5-2."""
    background = coef @ design.T  # (N, K)
    peak = raw.max(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        cover = (peak - coef[:, :1]) / (peak - background)
    return (raw - background) * np.where(np.isfinite(cover), np.clip(cover, 0.5, 2.0), 1.0)


def fit_patches(
    patches: np.ndarray,
    centres_px: np.ndarray,
    start_uv_px: np.ndarray,
    *,
    sigma_px: float,
    area_px: np.ndarray | None = None,
    max_shift_px: float = 1.0,
    integrated: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian peak fit of many blobs at once from their raw patches, on a local background model.

    The background is not a top-hat's opening (which follows the texture's minima): per blob a plane is
    fitted to a ring of pixels around it (:func:`local_background`), and the marker is taken to *cover* that
    background: a pixel a fraction ``alpha`` covered by a marker of radiance ``L`` reads
    ``alpha L + (1 - alpha) B``, so ``I - B = alpha (L - B)``; where the background slopes, ``L - B``
    tilts the spot towards the dark side. The background-free spot is therefore rescaled to
    ``(I - B) (L - B_0) / (L - B)`` (``L`` the patch's brightest pixel, ``B_0`` the plane at the centre;
    factor kept within 0.5-2). Measured on simulated 320x240 and 640x480 video (textured background,
    pixel noise 1.8, JPEG 95, markers 2-4 px across; the 20 trials of the sync benchmark), against the
    top-hat: centroid error RMS 0.0130 -> 0.0091 px (rods), 0.0133 -> 0.0095 px (gait); the part a 7-frame
    moving average keeps 0.0049 -> 0.0035 px (both); correlation with the next frame's error +0.05 ->
    -0.05 (rods), -0.01 (gait). Without the cover factor the plane alone is worse than the top-hat on a
    sloping background. Per frame (320x240, 6 markers) the digitiser's own work went from 0.36 to 0.25 ms
    (smaller patches, no morphology).

    Spots about a pixel across (a far or wide-angle camera at 320x240: a 25 mm marker 4.5 m away is
    1.2-2 px wide) are sampled too coarsely for the three-point fit, which takes the smoothed samples as
    point values and is pulled towards the pixel grid. Such spots are moved towards the fit of a
    pixel-integrated Gaussian to the same background-free, cover-corrected 7 x 7 px core
    (:func:`integrated_gaussian_fit`, started at the three-point centre): fully where its fitted sigma is at
    most ``INTEGRATED_FULL_SIGMA_PX`` (0.6 px), not at all from ``INTEGRATED_NONE_SIGMA_PX`` (0.8 px) on,
    linearly in between (``integrated=False``: the three-point fit alone). Measured on the isolated markers
    (no other marker within 6 px) of rendered gait trials (10 studies, gait01, one camera each,
    2026-12-21), RMS error per axis against the true projection, three-point against integrated fit, binned
    by the fitted sigma: below 0.55 px 0.024-0.033 against 0.018-0.024 px; 0.55-0.62 px 0.016-0.030
    against 0.014-0.024; 0.62-0.7 px 0.013-0.025 against 0.012-0.023; 0.7-0.9 px mixed (0.0109 / 0.0106 /
    0.0247 / 0.0209 / 0.0196 against 0.0126 / 0.0115 / 0.0229 / 0.0214 / 0.0169); above 0.9 px (640x480)
    0.0080 against 0.0080.

    Spots with two or more clipped pixels (255) have a flat top that gives the three-point fit no
    curvature; they get the weighted centroid of the same background-free spot instead
    (:func:`_saturated_centres`; on discs clipped from 400 grey levels RMS 0.032 -> 0.012 px, against 0.019
    px for the top-hat centroid).

    Parameters
    ----------
    patches : ndarray of uint8, shape (N, P, P)
        Raw frame patches centred on ``centres_px``, ``P = 2 patch_half_px(sigma_px) + 1`` or larger.
    centres_px : ndarray of int, shape (N, 2)
        The patches' centre pixels (u, v) in the frame.
    start_uv_px : ndarray, shape (N, 2)
        The starting centres (u, v) px.
    sigma_px : float
        Gaussian smoothing in px (see :func:`smoothing_sigma_px`).
    area_px : ndarray, shape (N,), optional
        Above-threshold blob areas (px): the background ring starts outside the larger of
        ``sqrt(area / pi)`` and ``2 sigma_px``; default ``2 sigma_px`` for all.
    max_shift_px : float, optional
        A refined centre further than this from the start is rejected (the start is kept).
    integrated : bool, optional
        Move spots about a pixel across towards their integrated-Gaussian fit (above), unless
        ``sigma_px`` exceeds ``INTEGRATED_MAX_SMOOTHING_PX`` (large spots). False for line-doubled field
        images (interlaced video), which are not round spots.

    Returns
    -------
    uv_px : ndarray, shape (N, 2)
        Refined centres (the start where the fit was rejected).
    refined : ndarray of bool, shape (N,)
    """
    start = np.asarray(start_uv_px, dtype=np.float64).reshape(-1, 2)
    n = start.shape[0]
    if n == 0:
        return start.copy(), np.zeros(0, bool)
    kernels, half = _shifted_kernels(float(sigma_px))
    size = patches.shape[1]
    radius = np.full(n, 2.0 * float(sigma_px))
    if area_px is not None:
        a = np.asarray(area_px, dtype=np.float64).reshape(-1)
        radius = np.fmax(radius, np.sqrt(np.maximum(a, 0.0) / np.pi))
    centres = np.asarray(centres_px)
    coef = local_background(patches, radius)
    mid = size // 2
    core_raw = patches[:, mid - half : mid + half + 1, mid - half : mid + half + 1].reshape(n, -1)
    core_raw = core_raw.astype(np.float64)
    core = _covered_spot(core_raw, coef, _core_design(half))
    vals = core @ kernels
    good = (vals > 0.0).all(axis=1)
    lg = np.log(np.where(good[:, None], vals, 1.0))
    trip = lg[:, [[0, 1, 2], [3, 1, 4]]]  # (N, 2, 3): u then v
    den = trip[:, :, 0] - 2.0 * trip[:, :, 1] + trip[:, :, 2]
    good &= (den < 0.0).all(axis=1)
    d = 0.5 * (trip[:, :, 0] - trip[:, :, 2]) / np.where(den < 0.0, den, -1.0)
    new = centres.astype(np.float64) + d
    saturated = (core_raw >= SATURATED).sum(axis=1) >= 2
    if integrated and sigma_px <= INTEGRATED_MAX_SMOOTHING_PX and (good & ~saturated).any():
        k = np.flatnonzero(good & ~saturated)
        new[k] = _blend_integrated(patches[k], centres[k], new[k], coef[k])
    if saturated.any():
        k = np.flatnonzero(saturated)
        new[k], good[k] = _saturated_centres(patches[k], centres[k], start[k], coef[k], radius[k])
    good &= ((new - start) ** 2).sum(axis=1) <= max_shift_px**2
    return np.where(good[:, None], new, start), good


def _saturated_centres(
    patches: np.ndarray,
    centres_px: np.ndarray,
    start_uv_px: np.ndarray,
    coef: np.ndarray,
    radius_px: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Centres of clipped (saturated) spots: the weighted centroid of the background-free, cover-corrected
    spot within ``radius_px + RING_GAP_PX`` of the start (twice, the second time about the first result).

    A clipped spot has a flat top, where the three-point Gaussian fit has no curvature to work with (on
    simulated discs clipped at 255 it was worse than the top-hat centroid); the centroid of the whole spot
    on the local background is unbiased whatever its profile. Shapes as in :func:`fit_patches`; returns the
    (K, 2) centres and (K,) whether each had positive weight.
    """
    n, size = patches.shape[0], patches.shape[1]
    mid = size // 2
    design = _core_design(mid)  # (P P, 3): 1, x, y
    spot = np.maximum(_covered_spot(patches.reshape(n, -1).astype(np.float64), coef, design), 0.0)
    x, y = design[:, 1], design[:, 2]
    off = np.asarray(start_uv_px, np.float64) - np.asarray(centres_px, np.float64)  # (K, 2) about the centre
    reach = (np.asarray(radius_px, np.float64) + RING_GAP_PX)[:, None]
    ok = np.ones(n, bool)
    for _ in range(2):
        inside = (x[None, :] - off[:, :1]) ** 2 + (y[None, :] - off[:, 1:]) ** 2 <= reach**2
        w = np.where(inside, spot, 0.0)
        total = w.sum(axis=1)
        ok = total > 0.0
        safe = np.where(ok, total, 1.0)
        off = np.where(ok[:, None], np.stack([w @ x / safe, w @ y / safe], axis=1), off)
    return np.asarray(centres_px, np.float64) + off, ok


# ---------------------------------------------------------------------------------------------------------
# Integrated-Gaussian fit of spots about a pixel across (see fit_patches).

#: A spot whose fitted sigma (:func:`integrated_gaussian_fit`) is at most ``INTEGRATED_FULL_SIGMA_PX``
#: takes the integrated-Gaussian centre; from ``INTEGRATED_NONE_SIGMA_PX`` on it keeps the three-point
#: centre; in between the two are blended linearly (measurements: :func:`fit_patches`).
INTEGRATED_FULL_SIGMA_PX = 0.6
INTEGRATED_NONE_SIGMA_PX = 0.8
INTEGRATED_HALF_PX = 3  # the fit's core: (2 * 3 + 1)^2 px about the patch's centre pixel
INTEGRATED_ITERATIONS = 2  # started at the three-point centre: 2 and 3 steps agree within 0.001 px RMS
#: fit_patches skips the integrated fit where the smoothing sigma (from the median blob area) exceeds this:
#: spots of median area above 4 pi px^2 (12.6 px^2) hardly ever fit a sigma below INTEGRATED_NONE_SIGMA_PX
#: (640x480 walks: median area 21-23 px^2, all of 318 isolated markers above 0.9 px).
INTEGRATED_MAX_SMOOTHING_PX = 1.0
INTEGRATED_MAX_MOVE_PX = 0.5  # a fit further than this from the three-point centre is not used
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _pixel_gaussian(edges: np.ndarray, centre: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """A unit Gaussian of ``sigma`` about ``centre`` integrated over the pixels between ``edges``, and its
    derivatives.

    ``edges`` (P + 1,) pixel edges; ``centre``, ``sigma`` (N, 1). Returns (N, 3, P): the pixel integrals and
    their derivatives by the centre and by sigma.
    """
    t = (edges - centre) / sigma  # (N, P + 1)
    cdf = ndtr(t)
    pdf = _INV_SQRT_2PI * np.exp(-0.5 * t * t)
    tpdf = t * pdf
    out = np.empty((t.shape[0], 3, t.shape[1] - 1))
    np.subtract(cdf[:, 1:], cdf[:, :-1], out=out[:, 0])
    np.subtract(pdf[:, :-1], pdf[:, 1:], out=out[:, 1])
    np.subtract(tpdf[:, :-1], tpdf[:, 1:], out=out[:, 2])
    out[:, 1:] /= sigma[:, :, None]
    return out


def integrated_gaussian_fit(
    spots: np.ndarray,
    start_px: np.ndarray,
    *,
    sigma0_px: float = 0.6,
    iterations: int = INTEGRATED_ITERATIONS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares fit of a pixel-integrated circular Gaussian to many background-free spots at once.

    The model of pixel (x, y) is ``A ey(y) ex(x)``, where ``ex(x)`` is the integral of a unit Gaussian of
    ``sigma`` about u over the pixel ``[x - 1/2, x + 1/2]`` (``ey`` the same about v): the light a pixel
    collects, not the spot's value at the pixel centre. A spot about a pixel across is sampled too coarsely
    for estimators that take the samples as point values (the centroid, the three-point fit): they are
    pulled towards the pixel grid by a periodic function of the sub-pixel phase ("pixel locking"), and
    fitting the integrated model removes most of that (as in single-molecule localisation, e.g. Smith et
    al. 2010, *Nat. Methods* 7:373). Gauss-Newton on (u, v, sigma, A) from a start close to the answer
    (the three-point centre); the model separates into x and y, so the normal equations are products of
    1-D sums (no per-pixel Jacobian). The caller checks the result (:func:`_blend_integrated` drops fits
    that moved far from the start).

    Parameters
    ----------
    spots : ndarray, shape (N, P, P)
        Background-free grey levels, rows y, columns x, at pixel offsets ``-(P // 2) .. P // 2`` about each
        patch's centre pixel.
    start_px : ndarray, shape (N, 2)
        Starting centres (u, v) px, relative to the centre pixel.
    sigma0_px : float, optional
        Starting sigma, px.
    iterations : int, optional
        Gauss-Newton steps.

    Returns
    -------
    centre_px : ndarray, shape (N, 2)
        Fitted (u, v) relative to the centre pixel.
    sigma_px : ndarray, shape (N,)
        Fitted sigma, px (kept within 0.2-3).
    ok : ndarray of bool, shape (N,)
        Finite result with a positive amplitude.
    """
    y = np.asarray(spots, dtype=np.float64)
    n, size = y.shape[0], y.shape[1]
    edges = np.arange(size + 1, dtype=np.float64) - size // 2 - 0.5
    theta = np.empty((n, 4))  # u, v, sigma, A
    theta[:, :2] = np.asarray(start_px, dtype=np.float64).reshape(n, 2)
    theta[:, 2] = sigma0_px
    theta[:, 3] = np.maximum(y.sum(axis=(1, 2)), 1.0)
    eye = 1e-9 * np.eye(4)
    for _ in range(int(iterations)):
        # ex, dex/du, dex/dsigma (rows 0..N-1) and ey, dey/dv, dey/dsigma (rows N..2N-1), (2N, 3, P)
        both = _pixel_gaussian(edges, theta[:, :2].T.reshape(-1, 1), np.tile(theta[:, 2:3], (2, 1)))
        gram = both @ both.transpose(0, 2, 1)  # (2N, 3, 3) Gram matrices along x, then along y
        xv, yv = both[:n], both[n:]
        gx, gy = gram[:n], gram[n:]
        b = yv @ (y @ xv.transpose(0, 2, 1))  # (N, 3, 3): b[a, c] = Y_a^T spot X_c
        x00, x01, x02, x11, x12, x22 = (gx[:, i, j] for i, j in _UPPER)
        y00, y01, y02, y11, y12, y22 = (gy[:, i, j] for i, j in _UPPER)
        # <Y_a X_b^T, Y_c X_d^T> = gy[a, c] gx[b, d]; the Jacobian's columns (each times A but the last) are
        # u: Y0 X1, v: Y1 X0, sigma: Y2 X0 + Y0 X2, A: Y0 X0
        amp = theta[:, 3]
        uu, vv, aa = y00 * x11, y11 * x00, y00 * x00
        ss = y22 * x00 + 2.0 * y02 * x02 + y00 * x22
        uv, us, ua = y01 * x01, y02 * x01 + y00 * x12, y00 * x01
        vs, va, sa = y12 * x00 + y01 * x02, y01 * x00, y02 * x00 + y00 * x02
        rows = [uu, uv, us, ua, uv, vv, vs, va, us, vs, ss, sa, ua, va, sa, aa]
        jtj = np.stack(rows, axis=1).reshape(n, 4, 4)
        jty = np.stack([b[:, 0, 1], b[:, 1, 0], b[:, 2, 0] + b[:, 0, 2], b[:, 0, 0]], axis=1)
        scale = np.ones((n, 4))
        scale[:, :3] = amp[:, None]
        # J^T r = J^T y - J^T m, and J^T m = A J^T J[:, A] (the model is A times the amplitude column)
        jtr = scale * (jty - amp[:, None] * jtj[:, :, 3])
        h = scale[:, :, None] * jtj * scale[:, None, :] + eye
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            step = np.linalg.solve(h, jtr[..., None])[..., 0]
        new = theta + step
        new[:, 2] = np.clip(new[:, 2], 0.2, 3.0)
        theta = np.where(np.isfinite(new), new, theta)
    ok = np.isfinite(theta).all(axis=1) & (theta[:, 3] > 0.0)
    return theta[:, :2], theta[:, 2], ok


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # the Gram matrices' distinct entries


def _blend_integrated(
    patches: np.ndarray, centres_px: np.ndarray, three_point_px: np.ndarray, coef: np.ndarray
) -> np.ndarray:
    """The three-point centres ``three_point_px`` (K, 2) moved towards the integrated-Gaussian fit of the
    same background-free, cover-corrected spots (:func:`integrated_gaussian_fit` on the
    ``2 INTEGRATED_HALF_PX + 1`` px core, started at the three-point centre), by the weight its fitted
    sigma gives (1 up to ``INTEGRATED_FULL_SIGMA_PX``, 0 from ``INTEGRATED_NONE_SIGMA_PX``); a fit that
    failed or moved more than ``INTEGRATED_MAX_MOVE_PX`` has weight 0. Other shapes as in
    :func:`fit_patches`."""
    n, size = patches.shape[0], patches.shape[1]
    mid, r = size // 2, min(INTEGRATED_HALF_PX, size // 2)
    raw = patches[:, mid - r : mid + r + 1, mid - r : mid + r + 1].reshape(n, -1).astype(np.float64)
    spot = _covered_spot(raw, coef, _core_design(r)).reshape(n, 2 * r + 1, 2 * r + 1)
    start = three_point_px - centres_px
    fit, sigma, ok = integrated_gaussian_fit(spot, start)
    ok &= ((fit - start) ** 2).sum(axis=1) <= INTEGRATED_MAX_MOVE_PX**2
    span = INTEGRATED_NONE_SIGMA_PX - INTEGRATED_FULL_SIGMA_PX
    w = np.where(ok, np.clip((INTEGRATED_NONE_SIGMA_PX - sigma) / span, 0.0, 1.0), 0.0)
    return three_point_px + w[:, None] * (fit - start)


#: fit_spot_pairs: pixels within this distance (px) of either start centre are fitted.
PAIR_FIT_RADIUS_PX = 3.0
PAIR_ITERATIONS = 4
PAIR_MAX_MOVE_PX = 0.7  # a pair fit further than this from either start is not used


def fit_spot_pairs(
    patches: np.ndarray,
    start_px: np.ndarray,
    *,
    sigma0_px: float = 0.6,
    radius_px: float = PAIR_FIT_RADIUS_PX,
    iterations: int = PAIR_ITERATIONS,
) -> tuple[np.ndarray, np.ndarray]:
    """Centres of two nearby spots fitted together: two pixel-integrated circular Gaussians (each as in
    :func:`integrated_gaussian_fit`, its own sigma and amplitude) on a plane, by Gauss-Newton.

    Two markers a few px apart (ankle, heel and toe in a side view at 320x240) are separate blobs, but each
    one's light reaches into the other's patch: alone, neither the centroid nor a one-spot fit is free of the
    neighbour's pull (measured on rendered walks: thresholded centroids of markers 3-6 px from another 0.03-
    0.07 px RMS against 0.017-0.035 for isolated ones). Fitting both at once removes the pull: in the
    tracks of three rendered walks (3 cameras, cameras 90 deg apart, a wide view; 2026-12-21), markers 3-5
    px from another went from 0.049-0.085 to 0.021-0.037 px RMS, about the error of isolated ones.

    Parameters
    ----------
    patches : ndarray, shape (N, P, P)
        Raw grey levels (rows y, columns x), pixel offsets ``-(P // 2) .. P // 2`` about each patch's centre
        pixel.
    start_px : ndarray, shape (N, 2, 2)
        Per patch the two starting centres (u, v), relative to the centre pixel (e.g. both blobs'
        centroids).
    sigma0_px : float, optional
        Starting sigma of both spots, px.
    radius_px : float, optional
        Only pixels within this distance of either start centre are fitted.
    iterations : int, optional
        Gauss-Newton steps.

    Returns
    -------
    centres_px : ndarray, shape (N, 2, 2)
        The fitted centres, relative to the centre pixel, in the order of ``start_px``.
    ok : ndarray of bool, shape (N,)
        A finite fit with two positive amplitudes, sigmas within 0.3-1.5 px and both centres within
        ``PAIR_MAX_MOVE_PX`` of their starts.
    """
    y = np.asarray(patches, dtype=np.float64)
    n, size = y.shape[0], y.shape[1]
    start = np.asarray(start_px, dtype=np.float64).reshape(n, 2, 2)
    half = size // 2
    grid = np.arange(size, dtype=np.float64) - half
    edges = np.append(grid - 0.5, half + 0.5)
    gx, gy = np.meshgrid(grid, grid)  # (P, P): x, y of each pixel
    d2 = (gx[None, None] - start[:, :, 0, None, None]) ** 2 + (
        gy[None, None] - start[:, :, 1, None, None]
    ) ** 2
    mask = (d2 <= radius_px**2).any(axis=1).reshape(n, -1).astype(np.float64)  # (N, P P)
    vals = y.reshape(n, -1)
    border = np.concatenate([y[:, 0], y[:, -1], y[:, 1:-1, 0], y[:, 1:-1, -1]], axis=1)
    b0 = _row_median(border)[:, 0]  # the plane's start: the patch's edge
    peak = (vals * mask).max(axis=1)
    theta = np.zeros((n, 11))  # b0, bx, by, then u, v, sigma, A of each spot
    theta[:, 0] = b0
    for k in range(2):
        theta[:, 3 + 4 * k : 5 + 4 * k] = start[:, k]
        theta[:, 5 + 4 * k] = sigma0_px
        theta[:, 6 + 4 * k] = np.maximum(peak - b0, 1.0) * 2.0 * np.pi * sigma0_px**2
    # the fitted pixels of each patch, padded to the most any patch has (weight 0)
    order = np.argsort(-mask, axis=1, kind="stable")
    m_max = int(mask.sum(axis=1).max())
    pix = order[:, :m_max]  # (N, M) flat pixel indices
    w = np.take_along_axis(mask, pix, axis=1)  # (N, M) 1 or 0 (padding)
    obs = np.take_along_axis(vals, pix, axis=1)
    xi, yi = pix % size, pix // size  # (N, M) column and row of each fitted pixel
    xs, ys = grid[xi], grid[yi]
    for _ in range(int(iterations)):
        model = theta[:, 0:1] + theta[:, 1:2] * xs + theta[:, 2:3] * ys
        cols = [np.ones_like(model), xs, ys]
        for k in range(2):
            u, v, s, a = (theta[:, 3 + 4 * k + i : 4 + 4 * k + i] for i in range(4))
            ex = np.take_along_axis(_pixel_gaussian(edges, u, s), xi[:, None, :], axis=2)  # (N, 3, M)
            ey = np.take_along_axis(_pixel_gaussian(edges, v, s), yi[:, None, :], axis=2)
            val = ey[:, 0] * ex[:, 0]
            model = model + a * val
            cols += [
                a * ey[:, 0] * ex[:, 1],
                a * ey[:, 1] * ex[:, 0],
                a * (ey[:, 2] * ex[:, 0] + ey[:, 0] * ex[:, 2]),
                val,
            ]
        jac = np.stack(cols, axis=2) * w[:, :, None]  # (N, M, 11)
        resid = (obs - model) * w
        jtj = jac.transpose(0, 2, 1) @ jac + 1e-9 * np.eye(11)
        jtr = (jac.transpose(0, 2, 1) @ resid[:, :, None])[..., 0]
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            step = np.linalg.solve(jtj, jtr[..., None])[..., 0]
        new = theta + step
        new[:, [5, 9]] = np.clip(new[:, [5, 9]], 0.2, 3.0)
        theta = np.where(np.isfinite(new), new, theta)
    centres = theta[:, [3, 4, 7, 8]].reshape(n, 2, 2)
    moved = np.sqrt(((centres - start) ** 2).sum(axis=2)).max(axis=1)
    ok = (
        np.isfinite(theta).all(axis=1)
        & (theta[:, 6] > 0.0)
        & (theta[:, 10] > 0.0)
        & (theta[:, [5, 9]] >= 0.3).all(axis=1)
        & (theta[:, [5, 9]] <= 1.5).all(axis=1)
        & (moved <= PAIR_MAX_MOVE_PX)
    )
    return centres, ok
