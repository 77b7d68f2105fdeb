"""Sub-pixel marker centres by a Gaussian peak fit (refines the intensity-weighted centroid).

The intensity-weighted centroid of a thresholded blob (:mod:`kinesync.digitise_blobs`) is biased by the
threshold (the blob's faint rim is cut where it dips below it, differently at every sub-pixel phase) and by
the background texture inside the grown component: for markers 2-4 px across both errors change slowly as
the marker moves, so the DFT low-pass keeps them (they are not white). The classic remedy from particle
image velocimetry is the three-point Gaussian estimator: fit a parabola to the logarithm of the intensities
at the brightest pixel and its two neighbours, once along each axis (Willert & Gharib 1991; Raffel et al.,
*Particle Image Velocimetry*, ch. 5). It is unbiased for a Gaussian spot, whatever its sub-pixel phase.

Method (:func:`peak_fit`; :func:`fit_patches` for many frames at once):

1. Background: the detector's grey-level top-hat (``background_ksize``) minus its pedestal.
2. At the pixel nearest to the centroid and its four neighbours, the top-hat smoothed by a Gaussian of
   ``sigma_px`` (matched to the blob size, :func:`smoothing_sigma_px`; a spot blurred by about half its radius
   is close to a Gaussian, even a flat-topped disc or a short motion streak) is evaluated by five dot products
   with shifted kernels.
3. Per axis ``d = (ln I[-1] - ln I[+1]) / (2 (ln I[-1] - 2 ln I[0] + ln I[+1]))``: for a Gaussian the
   logarithm is exactly quadratic, so any three neighbouring samples give its centre.

A blob keeps its centroid when the fit is not a proper peak (a sample at or below zero, a non-negative
curvature, the result further than ``max_shift_px`` from the centroid), when it is larger than
``max_area_px`` (flat-topped discs ~10 px across get worse, measured), when another blob is within the
smoothing's reach, or when its samples would leave the image. Measured on simulated 320x240 video (markers
2-4 px across, JPEG, noise, motion blur): median error 0.045 -> 0.019 px; at 640x480 0.022 -> 0.013 px.

The digitiser tracks with the centroids and refines the tracks in batches of frames (``kinesync.digitise``)
with :func:`fit_patches`, which replaces step 1 by a local background model: a plane fitted to a ring of
pixels around each marker, with the marker taken to cover it (the top-hat's opening follows the texture's
minima, and a marker in front of a sloping background is darker on the dark side, both of which pull the fit
and change slowly as the marker moves, so the low-pass filter keeps them; see :func:`fit_patches` for the
measured effect). :func:`kinesync.digitise_blobs.detect_blobs` refines per call (``subpixel="gaussian"``,
the calibration's control points) on the top-hat.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

__all__ = [
    "MAX_AREA_PX",
    "fit_patches",
    "gaussian_peak_refine",
    "local_background",
    "patch_half_px",
    "peak_fit",
    "smoothing_sigma_px",
]

MAX_AREA_PX = 60.0  # largest blob refined by default (see gaussian_peak_refine)


def smoothing_sigma_px(area_px: np.ndarray) -> float:
    """Gaussian smoothing for :func:`gaussian_peak_refine` from the blobs' above-threshold areas (px).

    Half the equivalent-disc radius of the median blob, at least 0.7 px: ``max(0.7, 0.5 sqrt(A / pi))``.
    """
    a = sorted(x for x in np.asarray(area_px, dtype=np.float64).reshape(-1).tolist() if math.isfinite(x))
    if not a:
        return 0.7
    n = len(a)
    med = a[n // 2] if n % 2 else 0.5 * (a[n // 2 - 1] + a[n // 2])
    return float(max(0.7, 0.5 * math.sqrt(max(med, 0.0) / math.pi)))


def gaussian_peak_refine(
    gray: np.ndarray,
    uv_px: np.ndarray,
    *,
    pedestal: float,
    background_ksize: int,
    sigma_px: float,
    area_px: np.ndarray | None = None,
    max_area_px: float = MAX_AREA_PX,
    max_shift_px: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine blob centres by a three-point Gaussian fit of the smoothed top-hat of a frame.

    Computes the frame's top-hat and calls :func:`peak_fit` (the digitiser calls :func:`peak_fit` on the
    top-hat it already has).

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
    sigma_px, area_px, max_area_px, max_shift_px
        See :func:`peak_fit`.

    Returns
    -------
    uv_px : ndarray, shape (K, 2)
        Refined centres; the start where the fit was rejected.
    refined : ndarray of bool, shape (K,)
        True where the Gaussian fit was used.
    """
    k = int(background_ksize) | 1
    tophat = cv2.morphologyEx(
        np.ascontiguousarray(gray, dtype=np.uint8),
        cv2.MORPH_TOPHAT,
        np.ones((k, k), np.uint8),
        borderType=cv2.BORDER_REPLICATE,
    )
    return peak_fit(
        tophat,
        uv_px,
        pedestal=pedestal,
        sigma_px=sigma_px,
        area_px=area_px,
        max_area_px=max_area_px,
        max_shift_px=max_shift_px,
    )


def peak_fit(
    tophat: np.ndarray,
    uv_px: np.ndarray,
    *,
    pedestal: float,
    sigma_px: float,
    area_px: np.ndarray | None = None,
    bounds: np.ndarray | None = None,
    max_area_px: float = MAX_AREA_PX,
    max_shift_px: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Three-point Gaussian fit of the smoothed top-hat at each blob (the core of the refinement).

    At the pixel nearest to the start, the top-hat minus ``pedestal`` smoothed by a Gaussian of ``sigma_px``
    (truncated at 3 sigma) is evaluated at that pixel and its four neighbours (five dot products with shifted
    kernels, for all blobs at once), and ``d = (ln I[-1] - ln I[+1]) / (2 (ln I[-1] - 2 ln I[0] + ln I[+1]))``
    per axis gives the offset; for a Gaussian spot the logarithm is exactly quadratic, so any three
    neighbouring samples give its centre.

    Parameters
    ----------
    tophat : ndarray, shape (H, W)
        Top-hat (background-free) image, uint8 or float, in the coordinates of ``uv_px``.
    uv_px : ndarray, shape (K, 2)
        Starting centres (u, v) px in ``tophat``'s pixels.
    pedestal : float
        Top-hat pedestal in grey levels (subtracted).
    sigma_px : float
        Gaussian smoothing in px (see :func:`smoothing_sigma_px`).
    area_px : ndarray, shape (K,), optional
        Above-threshold areas of the blobs (px). When given, blobs larger than ``max_area_px`` keep their
        start, and so does blob i when another blob j of the K is closer than ``3 sigma_px + r_j + 1``
        px, ``r_j = sqrt(area_j / pi)`` (j's smoothed light would pull i's peak).
    bounds : ndarray, shape (K, 4), optional
        Per blob the region ``(u0, v0, u1, v1)`` (columns ``u0 <= j < u1``, rows ``v0 <= i < v1``) of
        ``tophat`` its samples must come from (e.g. its window in a mosaic); default the whole image.
    max_area_px : float, optional
        Largest blob refined (px). Measured on simulated video: for markers of 2-8 px across (areas up to
        ~55 px) the fit halves the centroid error; flat-topped discs ~10 px across (area ~110 px) get worse
        (the weighted centroid of so many pixels is already good).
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
    refined = np.zeros(uv.shape[0], bool)
    # Called once per frame for a handful of blobs: the selection and the fit run in plain Python, the
    # sampling is a few whole-array numpy calls (numpy's per-call overhead is the cost on such tiny arrays).
    pts = uv.tolist()
    h, w = tophat.shape
    kernels, half = _shifted_kernels(float(sigma_px))
    areas = None if area_px is None else np.asarray(area_px, dtype=np.float64).reshape(-1).tolist()
    box = None if bounds is None else np.asarray(bounds, dtype=np.int64).reshape(-1, 4).tolist()
    reach2 = (
        None
        if areas is None
        else [(3.0 * sigma_px + math.sqrt(max(a, 0.0) / math.pi) + 1.0) ** 2 for a in areas]
    )
    chosen: list[int] = []
    cols: list[int] = []
    rows: list[int] = []
    for i, (u, v) in enumerate(pts):
        if not (math.isfinite(u) and math.isfinite(v)):
            continue
        cu, cv = round(u), round(v)
        u0, v0, u1, v1 = (0, 0, w, h) if box is None else box[i]
        if not (max(u0, 0) + half <= cu < min(u1, w) - half and max(v0, 0) + half <= cv < min(v1, h) - half):
            continue
        if areas is not None:
            if not areas[i] <= max_area_px:
                continue
            crowded = False
            for j, (pu, pv) in enumerate(pts):
                if j != i and (u - pu) ** 2 + (v - pv) ** 2 < reach2[j]:
                    crowded = True
                    break
            if crowded:
                continue
        chosen.append(i)
        cols.append(cu)
        rows.append(cv)
    if not chosen:
        return out, refined
    offs = np.arange(-half, half + 1)
    ry = np.asarray(rows)[:, None] + offs  # (n, P)
    rx = np.asarray(cols)[:, None] + offs
    patches = tophat[ry[:, :, None], rx[:, None, :]].reshape(len(chosen), -1).astype(np.float64)
    patches -= float(pedestal)
    vals = (patches @ kernels).tolist()  # (n, 5): left, centre, right, up, down
    for i, cu, cv, (left, mid, right, up, down) in zip(chosen, cols, rows, vals, strict=True):
        if min(left, mid, right, up, down) <= 0.0:
            continue
        lm = math.log(mid)
        ll, lr, lu, ld = math.log(left), math.log(right), math.log(up), math.log(down)
        den_u, den_v = ll - 2.0 * lm + lr, lu - 2.0 * lm + ld
        if not (den_u < 0.0 and den_v < 0.0):
            continue
        nu = cu + 0.5 * (ll - lr) / den_u
        nv = cv + 0.5 * (lu - ld) / den_v
        if (nu - pts[i][0]) ** 2 + (nv - pts[i][1]) ** 2 > max_shift_px**2:
            continue
        out[i, 0], out[i, 1] = nu, nv
        refined[i] = True
    return out, refined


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


RING_GAP_PX = 1.0  # between a marker's equivalent-disc radius and the inner edge of its background ring
RING_WIDTH_PX = 2.0  # width of the background ring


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
        med = np.median(resid, axis=1, keepdims=True)
        mad = 1.4826 * np.median(np.abs(resid - med), axis=1, keepdims=True)
        w = (np.abs(resid - med) <= 3.0 * np.maximum(mad, 1.0)).astype(np.float64)
        normal = np.einsum("rk,mr,rl->mkl", design, w, design) + 1e-9 * np.eye(3)
        rhs = np.einsum("rk,mr->mk", design, w * v)
        coef[sel] = np.linalg.solve(normal, rhs[..., None])[..., 0]
    return coef


@functools.lru_cache(maxsize=16)
def _core_design(half: int) -> np.ndarray:
    """Plane design matrix (K, 3) of the (2 half + 1)^2 core pixels about a patch's centre pixel."""
    y, x = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    return np.stack([np.ones(x.size), x.ravel(), y.ravel()], axis=1)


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

    As :func:`peak_fit`, but the background is not the top-hat's opening: per blob a plane is fitted to a
    ring of pixels around it (:func:`local_background`), and the marker is taken to *cover* that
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
    background = coef @ _core_design(half).T  # (N, K)
    peak = core_raw.max(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        cover = (peak - coef[:, :1]) / (peak - background)
    cover = np.where(np.isfinite(cover), np.clip(cover, 0.5, 2.0), 1.0)
    core = (core_raw - background) * cover
    vals = core @ kernels
    good = (vals > 0.0).all(axis=1)
    lg = np.log(np.where(good[:, None], vals, 1.0))
    trip = lg[:, [[0, 1, 2], [3, 1, 4]]]  # (N, 2, 3): u then v
    den = trip[:, :, 0] - 2.0 * trip[:, :, 1] + trip[:, :, 2]
    good &= (den < 0.0).all(axis=1)
    d = 0.5 * (trip[:, :, 0] - trip[:, :, 2]) / np.where(den < 0.0, den, -1.0)
    new = centres.astype(np.float64) + d
    good &= ((new - start) ** 2).sum(axis=1) <= max_shift_px**2
    return np.where(good[:, None], new, start), good
