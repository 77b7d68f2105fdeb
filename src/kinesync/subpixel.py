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

__all__ = [
    "MAX_AREA_PX",
    "crowded",
    "cut_patches",
    "fit_patches",
    "local_background",
    "patch_half_px",
    "refine_centres",
    "smoothing_sigma_px",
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
    with np.errstate(invalid="ignore"):
        reach = 3.0 * sigma_px + np.sqrt(np.maximum(others_area_px, 0.0) / np.pi) + 1.0  # (..., B)
        d2 = ((uv_px[..., :, None, :] - others_uv_px[..., None, :, :]) ** 2).sum(axis=-1)  # (..., A, B)
        near = d2 < reach[..., None, :] ** 2
    if same is not None:
        near &= ~same
    return near.any(axis=-1)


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
