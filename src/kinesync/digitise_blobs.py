"""Sub-pixel detection of bright round blobs (retro-reflective markers) in 8-bit grayscale frames.

Method (all per frame, or per region of interest):

1. Background: a grey-level morphological opening (square of ``background_ksize`` px, larger than a blob)
   removes bright features smaller than the kernel, so textured backgrounds are followed while markers are
   not (the "top-hat" ``frame - opening`` keeps the blobs). ``cv2.morphologyEx`` is ~60x faster than a
   median filter of the same size (measured 62 us vs 4.2 ms at 320x240 for 7/9 px kernels).
2. Noise: on noise the top-hat has a positive pedestal (the opening follows the noise minima). Pedestal and
   sigma come from the lowest 90 % of the top-hat values (markers are a tiny fraction of the pixels): the
   pedestal is their mean and ``sigma = std / 0.84`` (the factor makes sigma the pixel noise for Gaussian
   noise, measured for sigma 2..8 grey levels), or ``(q99 - q50) / 2.33`` if larger (heavily compressed
   JPEG; q99 over the values below a first cut, so that markers covering > 1 % of the pixels do not
   count). Unlike the median/MAD of integer images these are hardly quantised, so the threshold does not
   jump between frames. Floored at ``min_sigma``.
3. Threshold ``top-hat - pedestal > max(threshold_sigma * sigma, min_contrast)``; 8-connected components via
   ``cv2.connectedComponentsWithStats``; components outside ``[min_area_px, max_area_px]`` are dropped.
4. Centroid: intensity-weighted mean of the background- and pedestal-subtracted intensities over each
   component grown by one pixel (to include the faint anti-aliased rim below the threshold); computed for all
   components at once with ``np.bincount``. Pixel (row i, column j) has centre (u = j, v = i) (design.md).
5. Quality in 0..1: ``(1 - exp(-snr / 10)) * (0.5 + 0.5 * roundness)`` with ``snr = peak / sigma`` and
   ``roundness`` the ratio of the minor to the major axis of the weighted second moments.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import cv2
import numpy as np

from kinesync.subpixel import refine_centres, smoothing_sigma_px

__all__ = ["SUBPIXEL_METHODS", "Blobs", "detect_blobs", "detect_blobs_near"]

_KERNEL3 = np.ones((3, 3), np.uint8)
_EXACT_HEIGHT = 23170  # y^2 < 2^29 below this mosaic height (see _moment_basis)


@dataclass(frozen=True)
class Blobs:
    """Blobs found in one frame; every array has shape (N,).

    Attributes
    ----------
    u_px, v_px : ndarray of float64
        Sub-pixel centroid (pixel-centre convention of design.md).
    area_px : ndarray of float64
        Number of pixels above the threshold.
    peak : ndarray of float64
        Largest background-subtracted intensity (grey levels).
    quality : ndarray of float64
        0..1, from contrast-to-noise and roundness.
    roundness : ndarray of float64
        Minor / major axis ratio of the intensity-weighted second moments (1 = round).
    pedestal, sigma : float
        Robust top-hat pedestal and noise estimate of the searched region (grey levels).
    flux : ndarray of float64 or None
        Summed background-subtracted intensity of the blob and its one-pixel rim (grey levels x px): what
        motion blur leaves unchanged while it lowers the peak and enlarges the area, and what doubles when
        two markers merge. None when not measured (blobs made by hand).
    """

    u_px: np.ndarray
    v_px: np.ndarray
    area_px: np.ndarray
    peak: np.ndarray
    quality: np.ndarray
    roundness: np.ndarray
    pedestal: float = float("nan")
    sigma: float = float("nan")
    flux: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.u_px.shape[0])

    @cached_property
    def uv_px(self) -> np.ndarray:
        """Centroids as an (N, 2) array of (u, v) px."""
        return np.stack([self.u_px, self.v_px], axis=1)

    def take(self, index: np.ndarray) -> Blobs:
        """Subset of the blobs (boolean mask or integer index)."""
        return Blobs(
            self.u_px[index],
            self.v_px[index],
            self.area_px[index],
            self.peak[index],
            self.quality[index],
            self.roundness[index],
            self.pedestal,
            self.sigma,
            None if self.flux is None else self.flux[index],
        )

    @property
    def noise(self) -> tuple[float, float]:
        """(pedestal, sigma) in grey levels, to pass as ``detect_blobs(..., noise=...)``."""
        return (self.pedestal, self.sigma)

    @staticmethod
    def empty(pedestal: float = float("nan"), sigma: float = float("nan")) -> Blobs:
        z = np.zeros(0)
        return Blobs(z, z, z, z, z, z, pedestal, sigma, z)


def _threshold_and_measure(
    tophat: np.ndarray,
    ped: float,
    sigma: float,
    *,
    threshold_sigma: float,
    min_contrast: float,
    **measure: Any,
) -> tuple[np.ndarray, tuple | None]:
    """Subtract the top-hat pedestal, threshold at max(threshold_sigma * sigma, min_contrast), measure."""
    diff = tophat.astype(np.float32) - np.float32(ped)
    thr = max(threshold_sigma * sigma, float(min_contrast))
    return diff, _measure(diff, thr, sigma, **measure)


def detect_blobs(
    gray: np.ndarray,
    *,
    threshold_sigma: float = 6.0,
    min_contrast: float = 12.0,
    min_area_px: float = 3,
    max_area_px: float = 150,
    min_peak_sigma: float = 10.0,
    background_ksize: int = 7,
    split_fraction: float = 0.5,
    min_roundness: float = 0.25,
    min_isolation: float = 0.5,
    min_sigma: float = 1.0,
    noise: tuple[float, float] | None = None,
    roi: tuple[int, int, int, int] | None = None,
    subpixel: str = "gaussian",
) -> Blobs:
    """Find bright blobs and their sub-pixel centres (intensity-weighted centroids, Gaussian-refined).

    Parameters
    ----------
    gray : ndarray of uint8, shape (H, W)
        One grayscale frame.
    threshold_sigma : float, optional
        Pixels brighter than background + ``threshold_sigma`` * noise sigma belong to blobs.
    min_contrast : float, optional
        The threshold above background is at least this many grey levels (guards flat, noise-free images).
    min_area_px, max_area_px : int, optional
        Accepted range of the number of above-threshold pixels of a blob.
    min_peak_sigma : float, optional
        A blob's peak must exceed ``min_peak_sigma`` * sigma (rejects faint noise specks).
    background_ksize : int, optional
        Size in px of the square opening used as the local background; must exceed the blob diameter
        (including motion blur).
    split_fraction : float, optional
        Components larger than 1.5x the median component are cut at this fraction of their own peak and
        labelled again (pieces still that large once more at ``split_fraction + 0.2``), which separates two
        touching markers (0 = never).
    min_roundness : float, optional
        Blobs whose minor/major axis ratio is below this are rejected. Simulated markers have >= 0.7 in
        99.5 % of cases, a 3 px marker blurred over 5 px ~0.46, but a swinging foot's marker under a 1/50 s
        shutter (blurred over about three diameters) 0.28..0.45. With 0.4 here (before 2026-12-20) a tracker
        that lost such markers found them again only once the foot slowed, and took other markers' blobs in
        between. Measured on rendered 1/50 s walks at 320x240 (2 seeds x 2 walks x 2 cameras): rows found
        1913 -> 1974 of 2148, rows more than 1 px from their marker 27 -> 13; of 24 other camera-trials
        (320x240 to 640x480, model and recorded walks, 1/100 and 1/250 s) 23 identical, one at 1/100 s
        median error 0.0170 -> 0.0171 px. The tracking windows (:func:`detect_blobs_near`) use the same
        0.25 since 2026-12-21, see there. Slivers left by the top-hat at the rims of large bright reflections
        (0.25..0.33) are rejected by `min_isolation`.
    min_isolation : float, optional
        Over a 5x5 px box at the blob, the top-hat must sum to at least this fraction of a top-hat with a
        kernel twice as large: rejects the rim fragments the top-hat leaves of bright reflections a little
        larger than the kernel (0 = no check). Measured: fragments 0.26..0.33; markers 0.68..1 (lowest next
        to a sharp background edge, which the larger top-hat partly keeps).
    min_sigma : float, optional
        Floor of the noise estimate in grey levels.
    noise : (pedestal, sigma), optional
        Use this top-hat pedestal and noise sigma (grey levels, e.g. ``Blobs.noise`` of an earlier full-frame
        call) instead of estimating them; for speed and stability when searching small regions.
    roi : (u0, v0, u1, v1), optional
        Search only columns ``u0 <= j < u1`` and rows ``v0 <= i < v1`` (clipped to the image); positions are
        still returned in full-image pixels.
    subpixel : {"gaussian", "centroid"}, optional
        ``"gaussian"`` (default): the centroids of small isolated blobs are refined by a three-point Gaussian
        peak fit on a local background model (:func:`kinesync.subpixel.refine_centres`; about half the
        centroid's error for markers 2-8 px across, measured on simulated video; spots about a pixel across
        are moved towards a pixel-integrated Gaussian fit, see :func:`kinesync.subpixel.fit_patches`).
        ``"centroid"``: the intensity-weighted centroid only.

    Returns
    -------
    Blobs
        Arrays of shape (N,), in no particular order. Blobs touching the border of the searched region are
        left out (their centroids would be biased).
    """
    h, w = gray.shape
    u0, v0, u1, v1 = (0, 0, w, h) if roi is None else roi
    u0, v0 = max(int(u0), 0), max(int(v0), 0)
    u1, v1 = min(int(u1), w), min(int(v1), h)
    k = int(background_ksize) | 1
    if u1 - u0 < k or v1 - v0 < k:
        return Blobs.empty()
    crop = gray[v0:v1, u0:u1]
    if crop.dtype != np.uint8:
        crop = np.clip(crop, 0, 255).astype(np.uint8)
    kernel = np.ones((k, k), np.uint8)
    tophat = cv2.morphologyEx(crop, cv2.MORPH_TOPHAT, kernel, borderType=cv2.BORDER_REPLICATE)
    if noise is None:
        ped, sig = _noise_level(tophat, float(min_sigma))
    else:
        ped, sig = float(noise[0]), max(float(noise[1]), float(min_sigma))
    diff, m = _threshold_and_measure(
        tophat,
        ped,
        sig,
        threshold_sigma=threshold_sigma,
        min_contrast=min_contrast,
        min_area_px=min_area_px,
        max_area_px=max_area_px,
        min_peak_sigma=min_peak_sigma,
        split_fraction=split_fraction,
        min_roundness=min_roundness,
    )
    if m is None:
        return Blobs.empty(ped, sig)
    cu, cv, area, pk, roundness, quality, bbox, flux = m
    # A blob cut by the border of the searched region has a biased centroid: drop it.
    hh, ww = diff.shape
    inner = (
        (bbox[:, 0] > 0) & (bbox[:, 1] > 0) & (bbox[:, 0] + bbox[:, 2] < ww) & (bbox[:, 1] + bbox[:, 3] < hh)
    )
    if min_isolation > 0 and inner.any():
        # Fragments that the top-hat leaves at the rim of a bright structure somewhat larger than the kernel
        # are much brighter in a top-hat of twice the size; a marker is the same in both.
        k2 = 2 * k + 1
        wide = cv2.morphologyEx(
            crop, cv2.MORPH_TOPHAT, np.ones((k2, k2), np.uint8), borderType=cv2.BORDER_REPLICATE
        )
        # Compare the two top-hats summed over a 5x5 box at each blob (cut at the image border): exact
        # integer sums of the few boxes (whole-image integral images cost ~0.75 ms each at 640x480).
        r0 = np.clip(np.rint(cv).astype(np.intp) - 2, 0, hh)
        c0 = np.clip(np.rint(cu).astype(np.intp) - 2, 0, ww)
        rows, cols = r0[:, None] + np.arange(5), c0[:, None] + np.arange(5)  # (N, 5) each
        box = (rows < hh)[:, :, None] & (cols < ww)[:, None, :]  # (N, 5, 5)
        at = (np.minimum(rows, hh - 1)[:, :, None], np.minimum(cols, ww - 1)[:, None, :])
        small = np.where(box, tophat[at], 0).sum(axis=(1, 2), dtype=np.int64)
        big_sum = np.where(box, wide[at], 0).sum(axis=(1, 2), dtype=np.int64)
        inner &= small >= min_isolation * np.maximum(big_sum, 1.0)
    if subpixel not in SUBPIXEL_METHODS:
        raise ValueError(f"subpixel must be one of {SUBPIXEL_METHODS}, got {subpixel!r}")
    cu, cv, area, flux = cu[inner], cv[inner], area[inner], flux[inner]
    if subpixel == "gaussian" and cu.size:
        uv, _ = refine_centres(
            crop, np.stack([cu, cv], axis=1), sigma_px=smoothing_sigma_px(area), area_px=area
        )
        cu, cv = uv[:, 0], uv[:, 1]
    return Blobs(
        u_px=cu + u0,
        v_px=cv + v0,
        area_px=area,
        peak=pk[inner],
        quality=quality[inner],
        roundness=roundness[inner],
        pedestal=ped,
        sigma=sig,
        flux=flux,
    )


SUBPIXEL_METHODS = ("gaussian", "centroid")


def _noise_level(tophat: np.ndarray, min_sigma: float) -> tuple[float, float]:
    """(pedestal, sigma) of a top-hat image (subsampled to ~12000 values).

    Pedestal: mean of the lowest 90 %. Sigma: the larger of (std of the lowest 90 %) / 0.84 and
    (99th percentile - median) / 2.33; the second guards strongly compressed JPEG, whose smoothed noise is
    mostly exact zeros in the top-hat but leaves block artefacts in the tail. The 99th percentile is taken
    over the values below median + ``_GUARD_CUT_SIGMA`` x the low-quantile sigma (the larger of the lowest
    90 %'s std / 0.84 and (q90 - q50) / 1.28): where markers cover more than ~1 % of the pixels (a crowded
    or zoomed-in frame) the plain 99th percentile is a marker pixel and inflated sigma ~20x (measured: 20
    discs of radius 2.5 px, peak 150, in 200x160 px with noise sigma 2 gave 48, so nothing was detected;
    now 2.15). JPEG block artefacts stay below the cut (the estimates of tests/test_digitise.py's quality
    40..90 videos and of simulated JPEG video are unchanged).
    """
    flat = tophat.reshape(-1)
    v = (flat if flat.size <= 12000 else flat[:: flat.size // 12000 + 1]).astype(np.float32)
    n = v.size - 1
    k50, k90, k99 = n // 2, int(0.9 * n), int(0.99 * n)
    part = np.partition(v, (k50, k90, k99))
    low = v[v <= part[k90]]
    s_std = float(low.std()) / 0.84
    guard = float(part[k99] - part[k50]) / 2.33
    s_low = max(s_std, float(part[k90] - part[k50]) / 1.28, min_sigma)
    cut = float(part[k50]) + _GUARD_CUT_SIGMA * s_low
    if guard > s_low and float(part[-1]) > cut:  # bright pixels (markers) may hold the 99th percentile
        rest = v[v <= cut]
        m = rest.size - 1
        q99 = float(np.partition(rest, int(0.99 * m))[int(0.99 * m)])
        guard = min(guard, (q99 - float(part[k50])) / 2.33)
    return float(low.mean()), max(s_std, guard, min_sigma)


_GUARD_CUT_SIGMA = 15.0  # values above median + this x low-quantile sigma are not noise (see _noise_level)


def _components(
    diff: np.ndarray, thr: float, *, min_area_px: float, split_fraction: float
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Connected components of ``diff > thr``, touching ones split (see ``split_fraction`` of detect_blobs).

    Returns ``(n, labels, stats, area, min_area)``: the number of labels including the background 0, the
    label image (uint16), the ``cv2.connectedComponentsWithStats`` statistics (n, 5), the component areas
    (n - 1,) px and the smallest accepted area of each component (n - 1,) px; or None when there is none.
    """
    mask = (diff > thr).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_16U)
    if n <= 1:
        return None
    area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
    min_area = np.full(n - 1, float(min_area_px))
    big = _big_components(area, min_area_px)
    labels0, cut0 = labels, big.copy()  # before cutting: a cut component that leaves no piece is restored
    for fraction in (split_fraction, split_fraction + 0.2) if split_fraction > 0 else ():
        if not big.any():
            break
        # Two markers touching each other form one component, much larger than the typical one; cutting such
        # components at a fraction of their own peak separates them at the saddle (the one-pixel growth below
        # gives the cut rim pixels back to the centroid); still-large pieces are cut once more, higher. The
        # pieces of a cut component need only 2 pixels.
        core = np.flatnonzero(labels)
        lab_c = labels.reshape(-1)[core].astype(np.intp)
        peak0 = np.zeros(n, np.float32)
        np.maximum.at(peak0, lab_c, diff.reshape(-1)[core])
        level = np.concatenate(
            [[np.float32(thr)], np.where(big, np.float32(fraction) * peak0[1:], np.float32(thr))]
        )
        level = np.maximum(level, np.float32(thr))
        mask = ((labels > 0) & (diff > level[labels])).astype(np.uint8)
        old = np.where(np.concatenate([[False], big | (min_area < min_area_px)])[labels], labels, 0)
        was_cut = np.concatenate([[False], big])[labels]
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_16U)
        if n <= 1:
            return None
        area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
        from_big = np.bincount(labels[old > 0].astype(np.intp), minlength=n)[1:] > 0
        min_area = np.where(from_big, min(2.0, float(min_area_px)), float(min_area_px))
        # A cut component that is still in one piece is cut again (higher).
        sel = was_cut & (labels > 0)
        pairs = np.unique(np.stack([old[sel], labels[sel]]).astype(np.int64), axis=1)
        pieces = np.bincount(pairs[0], minlength=int(old.max()) + 1)
        single = pairs[1][pieces[pairs[0]] == 1]
        big = np.zeros(n - 1, bool)
        big[single - 1] = True
    if cut0.any():
        # A component cut into pieces all too small (two merged markers whose brighter cores touch only
        # diagonally, cut once more to a single pixel) is kept whole: one merged blob, not none.
        sel = labels > 0
        lab, orig = labels[sel].astype(np.intp), labels0[sel].astype(np.intp)
        has = np.zeros(cut0.size + 1, bool)
        has[orig[area[lab - 1] >= min_area[lab - 1]]] = True
        lost = np.flatnonzero(cut0 & ~has[1:]) + 1
        if lost.size:
            back = np.isin(labels0, lost)
            mask = ((labels > 0) | back).astype(np.uint8)
            n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_16U)
            area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
            whole = np.bincount(labels[back].astype(np.intp), minlength=n)[1:] > 0
            in_cut = np.concatenate([[False], cut0])[labels0] & (labels > 0)
            from_cut = np.bincount(labels[in_cut].astype(np.intp), minlength=n)[1:] > 0
            min_area = np.where(from_cut & ~whole, min(2.0, float(min_area_px)), float(min_area_px))
    return n, labels, stats, area, min_area


def _big_components(area: np.ndarray, min_area_px: float) -> np.ndarray:
    """Components larger than 1.5x the median one and at least 2 ``min_area_px``: candidates to split."""
    n_comp = area.shape[0]
    typical = np.sort(area)[n_comp // 2] if n_comp > 1 else np.inf
    return (area > 1.5 * typical) & (area >= 2 * min_area_px)


def _measure(
    diff: np.ndarray,
    thr: float,
    sig: float,
    *,
    min_area_px: float,
    max_area_px: float,
    min_peak_sigma: float,
    split_fraction: float,
    min_roundness: float,
) -> tuple[np.ndarray, ...] | None:
    """Components of ``diff > thr`` and their weighted moments (local pixel coordinates of ``diff``).

    Returns ``(u, v, area, peak, roundness, quality, bbox, flux)`` for the accepted components (``bbox``
    is (K, 4) left, top, width, height), or None when there are none.
    """
    comp = _components(diff, thr, min_area_px=min_area_px, split_fraction=split_fraction)
    if comp is None:
        return None
    n, labels, stats, area, min_area = comp
    keep = (area >= min_area) & (area <= max_area_px)
    if not keep.any():
        return None
    return _weighted(
        diff, labels, n, stats, area, keep, sig, min_peak_sigma=min_peak_sigma, min_roundness=min_roundness
    )


def _weighted(
    diff: np.ndarray,
    labels: np.ndarray,
    n: int,
    stats: np.ndarray,
    area: np.ndarray,
    keep: np.ndarray,
    sig: float,
    *,
    min_peak_sigma: float,
    min_roundness: float,
) -> tuple[np.ndarray, ...] | None:
    """Intensity-weighted moments of the labelled components; the accepted ones as returned by ``_measure``.

    ``diff`` (H, W) float32 C-contiguous, ``labels`` (H, W) uint16 with ``n`` labels including 0; ``stats``
    (n, 5), ``area`` and ``keep`` (n - 1,) as from ``_components`` (``keep``: area within range).
    """
    # Grow every component by one pixel into background pixels, so the faint anti-aliased rim below the
    # threshold is weighted too. (Two components are never 8-adjacent, so the dilation leaves component pixels
    # unchanged; a background pixel next to two components goes to the larger label.)
    grown_2d = cv2.dilate(labels, _KERNEL3)
    found = cv2.findNonZero(grown_2d)  # (K, 1, 2) x, y in row-major order (np.nonzero's, ~3x faster)
    if found is None:
        return None
    cols, rows = found.reshape(-1, 2).astype(np.intp).T
    flat = rows * labels.shape[1] + cols
    lab_i = grown_2d.reshape(-1)[flat].astype(np.intp)
    wgt = np.maximum(diff.reshape(-1)[flat], 0.0).astype(np.float64)
    x = cols.astype(np.float64)
    y = rows.astype(np.float64)
    wx = wgt * x
    wy = wgt * y
    # All six weighted sums in one bincount (label k of moment m goes to bin m * n + k).
    mom = np.bincount(
        (lab_i[None, :] + (n * np.arange(6))[:, None]).ravel(),
        np.concatenate([wgt, wx, wy, wx * x, wy * y, wx * y]),
        minlength=6 * n,
    ).reshape(6, n)[:, 1:]
    peak = np.zeros(n)
    np.maximum.at(peak, lab_i, wgt)
    peak = peak[1:]
    keep = keep & (mom[0] > 0) & (peak > min_peak_sigma * sig)
    if not keep.any():
        return None
    sel = mom[:, keep]
    cu, cv, sxx, syy, sxy = sel[1:] / sel[0]
    mxx = np.maximum(sxx - cu * cu, 0.0)
    myy = np.maximum(syy - cv * cv, 0.0)
    mxy = sxy - cu * cv
    tr = mxx + myy
    det_term = np.sqrt((mxx - myy) ** 2 + 4.0 * mxy * mxy)
    lmax = 0.5 * (tr + det_term)
    lmin = np.maximum(0.5 * (tr - det_term), 0.0)
    roundness = np.sqrt(lmin / np.maximum(lmax, 1e-12))
    pk = peak[keep]
    quality = (1.0 - np.exp(-pk / sig / 10.0)) * (0.5 + 0.5 * roundness)  # in [0, 1] by construction
    ok = roundness >= min_roundness
    return (
        cu[ok],
        cv[ok],
        area[keep][ok],
        pk[ok],
        roundness[ok],
        quality[ok],
        stats[1:][keep][ok, :4],
        sel[0][ok],
    )


def detect_blobs_near(
    gray: np.ndarray,
    centres_uv_px: np.ndarray,
    *,
    half_px: int,
    noise: tuple[float, float],
    threshold_sigma: float = 6.0,
    min_contrast: float = 12.0,
    min_area_px: float = 3,
    max_area_px: float = 150,
    min_peak_sigma: float = 10.0,
    background_ksize: int = 7,
    split_fraction: float = 0.5,
    min_roundness: float = 0.25,
) -> Blobs:
    """Fast blob search in small square windows around expected positions (tracking mode).

    All windows are cut out and stacked into one tall mosaic image, which gets the same top-hat background as
    :func:`detect_blobs` and a single ``connectedComponentsWithStats`` call, so the cost hardly depends on the
    number of windows. Blobs touching a window border are dropped (a blob near the centre of another window
    is measured there, and a blob further than ``half_px`` from every centre is outside every gate anyway);
    duplicates from overlapping windows are merged. Called once per frame with a handful of ~30 px windows,
    so the cost is per-call overhead rather than pixels: the common case takes a lean path
    (``_tracking_blobs``) that gives the general measurement's result bit for bit.

    Parameters
    ----------
    gray : ndarray of uint8, shape (H, W)
    centres_uv_px : ndarray, shape (M, 2)
        Window centres (u, v) px; non-finite rows are ignored.
    half_px : int
        Windows are ``2 * half_px + 1`` px square (shifted inwards at the image border).
    noise : (pedestal, sigma)
        Top-hat pedestal and noise sigma in grey levels (``Blobs.noise`` of a recent full-frame
        :func:`detect_blobs`).
    threshold_sigma, min_contrast, min_area_px, max_area_px, min_peak_sigma, background_ksize, split_fraction
        As in :func:`detect_blobs`. Centres are the intensity-weighted centroids (the digitiser refines the
        tracks in batches, see :mod:`kinesync.subpixel`).
    min_roundness
        As in :func:`detect_blobs`. It was 0.4 here until 2026-12-21, because an elongated blob next to a
        foot is as often two merged markers, and the tracker could not tell them from a motion-blur streak;
        it now tells them by their flux (``SlotTracker.merge_flux_factor``). With 0.25 and the tracker's
        blur allowances, on 590 camera-trials of 44 rendered studies: on 1/50 s walks at 320x240 (22
        camera-trials) 3532 -> 3731 of 3756 rows found, 6 -> 0 more than 1 px off; on 548 others (1/100 s
        and shorter, 320x240 to 1280x960) 102759 -> 102859 rows, 249 -> 249 off, one camera-trial with
        fewer rows (a frontal camera's ankle and heel in stance, 1.5 px apart: 357 -> 346, a merged blob of
        axis ratio 0.25-0.4 that the two-spot fit had told apart); at 160x120, where a foot's markers lie
        2-3 px apart and labels already mix, 14 -> 26 off.

    Returns
    -------
    Blobs
    """
    h, w = gray.shape
    ped, sigma = float(noise[0]), float(noise[1])
    half = int(half_px)
    size = 2 * half + 1
    if size > min(h, w):
        return Blobs.empty(ped, sigma)
    # Window corners in plain Python (a handful of windows: numpy's per-call overhead would dominate).
    c0: list[int] = []
    r0: list[int] = []
    for u, v in np.asarray(centres_uv_px, dtype=np.float64).reshape(-1, 2).tolist():
        if math.isfinite(u) and math.isfinite(v):
            c0.append(min(max(round(u) - half, 0), w - size))  # round(): half to even, as np.rint
            r0.append(min(max(round(v) - half, 0), h - size))
    m_win = len(c0)
    if m_win == 0:
        return Blobs.empty(ped, sigma)
    # The windows stacked top to bottom form the mosaic (M S, S). Its top-hat is computed on the transposed
    # mosaic (S, M S), windows side by side, because OpenCV's filters cost per image row (the tall mosaic
    # takes ~4x as long); a square-kernel top-hat with replicated borders commutes with transposition, so
    # the result is exactly that of the tall mosaic. Components are labelled in the tall layout.
    mosaic_t = np.concatenate(
        [gray[r : r + size, c : c + size].T for r, c in zip(r0, c0, strict=True)], axis=1
    )
    tophat = cv2.transpose(
        cv2.morphologyEx(
            mosaic_t,
            cv2.MORPH_TOPHAT,
            _square_kernel(int(background_ksize) | 1),
            borderType=cv2.BORDER_REPLICATE,
        )
    )  # (M S, S) uint8
    thr = max(threshold_sigma * sigma, float(min_contrast))
    measure = {
        "min_area_px": min_area_px,
        "max_area_px": max_area_px,
        "min_peak_sigma": min_peak_sigma,
        "split_fraction": split_fraction,
        "min_roundness": min_roundness,
    }
    blobs = _tracking_blobs(tophat, ped, thr, sigma, c0, r0, size, **measure)
    if blobs is None:  # a component may need splitting: the general measurement
        m = _measure(tophat.astype(np.float32) - np.float32(ped), thr, sigma, **measure)
        if m is None:
            return Blobs.empty(ped, sigma)
        blobs = _window_blobs(m, c0, r0, size, ped, sigma)
    return blobs


def _nearest_window(u: float, v: float, kw: int, cx: list[int], cy: list[int]) -> bool:
    """True when window ``kw``'s centre (cx, cy) px is the nearest to (u, v) px, ties going to the first
    window: ``argmin`` over the squared distances, with the same arithmetic."""
    du, dv = u - cx[kw], v - cy[kw]
    d_own = du * du + dv * dv
    for j in range(len(cx)):
        du, dv = u - cx[j], v - cy[j]
        d = du * du + dv * dv
        if d < d_own or (d == d_own and j < kw):
            return False
    return True


def _window_blobs(
    m: tuple[np.ndarray, ...], c0: list[int], r0: list[int], size: int, ped: float, sigma: float
) -> Blobs:
    """Blobs of the window mosaic in image px, each kept only from its nearest window, away from its border.

    ``m`` as returned by ``_measure`` for the mosaic of the windows with top-left corners ``c0``, ``r0`` px
    and side ``size`` px. (Overlapping windows see the same blob; the nearest window has it most central.)
    """
    cu, cv, area, pk, roundness, quality, bbox, flux = m
    half = size // 2
    cx = [c + half for c in c0]
    cy = [r + half for r in r0]
    pick: list[int] = []
    u_out: list[float] = []
    v_out: list[float] = []
    for i, (u_loc, v_loc, (left, top_m, width, height)) in enumerate(
        zip(cu.tolist(), cv.tolist(), bbox.tolist(), strict=True)
    ):
        kw, top = divmod(top_m, size)
        if not (left > 0 and top > 0 and left + width < size and top + height < size):
            continue
        u = u_loc + c0[kw]
        v = v_loc - kw * size + r0[kw]
        if _nearest_window(u, v, kw, cx, cy):
            pick.append(i)
            u_out.append(u)
            v_out.append(v)
    order = np.asarray(pick, dtype=np.intp)
    return Blobs(
        np.asarray(u_out, dtype=np.float64),
        np.asarray(v_out, dtype=np.float64),
        area[order],
        pk[order],
        quality[order],
        roundness[order],
        ped,
        sigma,
        flux[order],
    )


def _tracking_blobs(
    tophat: np.ndarray,
    ped: float,
    thr: float,
    sig: float,
    c0: list[int],
    r0: list[int],
    size: int,
    **measure: Any,
) -> Blobs | None:
    """Lean tracking-mode path: ``_window_blobs(_measure(tophat - ped, ...))`` with far fewer numpy calls.

    ``tophat`` (M S, S) uint8 is the top-hat of the window mosaic (windows ``size`` = S px square, top-left
    corners ``c0``, ``r0`` px). Returns None, without a result, when a component is large enough to be
    split (~1 % of the frames): the caller then runs the general measurement. Otherwise the same blobs,
    bit for bit (tests/test_digitise_fast.py): the threshold and the weights come from per-grey-level
    tables computed in float32 like the difference image (a top-hat has only 256 values), components
    touching a window border are dropped before their moments are taken, the moments are one bincount as in
    ``_weighted``, and the few remaining blobs are finished in plain Python (the same IEEE double arithmetic;
    numpy's exp for the quality).
    """
    if tophat.shape[0] >= _EXACT_HEIGHT:  # the exact products of _moment_basis need a shorter mosaic
        return None
    min_area_px = measure["min_area_px"]
    first, weight = _grey_tables(ped, thr)
    if first > 255:
        return Blobs.empty(ped, sig)
    mask = cv2.threshold(tophat, first - 1, 1, cv2.THRESH_BINARY)[1]  # tophat >= first  <=>  diff > thr
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_16U)
    if n <= 1:
        return Blobs.empty(ped, sig)
    st = stats.tolist()
    max_area = measure["max_area_px"]
    area_l = []
    cand, cand_kw = [], []
    for k in range(1, n):
        left, top_m, width, height, a = st[k]
        area_l.append(a)
        kw, top = divmod(top_m, size)
        if (
            min_area_px <= a <= max_area
            and left > 0
            and top > 0
            and left + width < size
            and top + height < size
        ):
            cand.append(k)
            cand_kw.append(kw)
    if measure["split_fraction"] > 0 and n > 2:
        # As _big_components (any component big <=> the largest one is: both tests grow with the area).
        # The median over the mosaic counts a blob once per window that holds it. Counted once per blob
        # (tried 2026-12-21), touching foot markers are cut more often, but the pieces' centroids are
        # 0.4-0.65 px off (a frontal camera's ankle and heel in stance): a recorded 3-camera walk went from
        # 0.54 to 0.64 mm, and a 1/50 s walk gained 0.03 mm. Kept as it is.
        typical = sorted(area_l)[(n - 1) // 2]
        largest = max(area_l)
        if largest > 1.5 * typical and largest >= 2 * min_area_px:
            return None
    if not cand:
        return Blobs.empty(ped, sig)
    # Grow every component by one pixel into background pixels, as in _weighted (the dilation commutes with
    # transposition and costs less on the wide layout).
    grown_2d = cv2.transpose(cv2.dilate(cv2.transpose(labels), _KERNEL3))
    grown = grown_2d.reshape(-1)
    xy = cv2.findNonZero(grown_2d).reshape(-1, 2)  # row-major as in _weighted; never empty (candidates)
    flat = xy[:, 1] * labels.shape[1] + xy[:, 0]
    lab = grown.take(flat)
    wgt = weight.take(tophat.reshape(-1).take(flat))
    # The six weighted sums of _weighted (wgt, wx, wy, wx x, wy y, wx y) in one bincount, in the same pixel
    # order. Every product is exact (see _moment_basis), so wgt * (x x) equals _weighted's (wgt x) x.
    terms = wgt * _moment_basis(*labels.shape).take(flat, axis=1)
    mom = np.bincount(
        (lab + np.arange(0, 6 * n, n)[:, None]).reshape(-1), terms.reshape(-1), minlength=6 * n
    ).reshape(6, n)
    peak = np.zeros(n)
    np.maximum.at(peak, lab, wgt)
    min_peak = measure["min_peak_sigma"] * sig
    min_round = measure["min_roundness"]
    half = size // 2
    cx = [c + half for c in c0]
    cy = [r + half for r in r0]
    out = []
    windows = range(len(cx))
    # The few candidates in plain Python, the same IEEE double arithmetic as _weighted and _window_blobs.
    mom_l = mom.T.tolist()
    peak_l = peak.tolist()
    for k, kw in zip(cand, cand_kw, strict=True):
        s0, sx, sy, sxx, syy, sxy = mom_l[k]
        pk = peak_l[k]
        if not (s0 > 0 and pk > min_peak):
            continue
        cu = sx / s0
        cv = sy / s0
        u = cu + c0[kw]
        v = cv - kw * size + r0[kw]
        # Kept only from the nearest window (_nearest_window, inlined: this runs for every candidate).
        du, dv = u - cx[kw], v - cy[kw]
        d_own = du * du + dv * dv
        nearer = False
        for j in windows:
            du, dv = u - cx[j], v - cy[j]
            d = du * du + dv * dv
            if d < d_own or (d == d_own and j < kw):
                nearer = True
                break
        if nearer:
            continue
        mxx = max(sxx / s0 - cu * cu, 0.0)
        myy = max(syy / s0 - cv * cv, 0.0)
        mxy = sxy / s0 - cu * cv
        tr = mxx + myy
        dm = mxx - myy
        det_term = math.sqrt(dm * dm + 4.0 * mxy * mxy)
        lmax = 0.5 * (tr + det_term)
        lmin = max(0.5 * (tr - det_term), 0.0)
        roundness = math.sqrt(lmin / max(lmax, 1e-12))
        if roundness >= min_round:
            out.append((u, v, float(st[k][4]), pk, roundness, s0))
    if not out:
        return Blobs.empty(ped, sig)
    u_o, v_o, area_o, pk_o, round_o, flux_o = np.array(out).T
    quality = (1.0 - np.exp(-pk_o / sig / 10.0)) * (0.5 + 0.5 * round_o)  # numpy, as in _weighted
    return Blobs(u_o, v_o, area_o, pk_o, quality, round_o, ped, sig, flux_o)


@functools.lru_cache(maxsize=64)
def _grey_tables(ped: float, thr: float) -> tuple[int, np.ndarray]:
    """For top-hat grey levels 0..255: the smallest level with ``level - ped > thr`` (256: none) and the
    weights ``max(level - ped, 0)`` (256,) float64, both computed in float32 exactly as for a whole top-hat
    image (``tophat.astype(float32) - float32(ped)``); cached per noise estimate (read-only)."""
    diff = np.arange(256, dtype=np.float32) - np.float32(ped)
    above = diff > thr
    first = int(np.argmax(above)) if above.any() else 256
    weight = np.maximum(diff, 0.0).astype(np.float64)
    weight.flags.writeable = False
    return first, weight


@functools.lru_cache(maxsize=4)
def _moment_basis(height: int, width: int) -> np.ndarray:
    """(6, height * width) int32: 1, x, y, x x, y y, x y of every pixel (x column, y row), row-major.

    Integers, so that a float32 weight (24 significant bits) times any of them is an exact float64 product
    while they stay below 2^29 (mosaics under ``_EXACT_HEIGHT`` px; windows of ~30 to ~90 px). Cached
    for the few mosaic shapes of a video (read-only; ~1 MB for the largest windows at 640x480).
    """
    y, x = np.divmod(np.arange(height * width, dtype=np.int64), width)
    basis = np.stack([np.ones_like(x), x, y, x * x, y * y, x * y]).astype(np.int32)
    basis.flags.writeable = False
    return basis


@functools.lru_cache(maxsize=8)
def _square_kernel(k: int) -> np.ndarray:
    """k x k structuring element of ones (cached, read-only; OpenCV does not modify it)."""
    kernel = np.ones((k, k), np.uint8)
    kernel.flags.writeable = False
    return kernel
