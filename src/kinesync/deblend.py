"""Two merged marker images told apart by a two-spot model fit (deblending).

Where two markers' images overlap (the heel behind the ankle on the line of sight of a side camera at low
resolution) the thresholded blob is one component and its centroid lies between the two centres. The
digitiser then reports both markers missing (:mod:`kinesync.digitise`); with two cameras such a gap has no
other view to fill it. When the two centres are still more than about one spot radius apart, the blob's
intensity profile keeps them: a least-squares fit of two round Gaussian spots of a common width over a
constant background (scipy's ``least_squares``, as in astronomical crowded-field photometry, e.g.
DAOPHOT's PSF fitting of blended stars) recovers both centres.

:func:`fit_spot_pair` fits one and two spots to a raw grey-level patch and returns the two centres only
when the data support them: the two-spot model must explain clearly more of the patch than one spot (an
F-type test on the residual sums of squares), both spots must be bright, their brightness ratio plausible
for two markers of one rig, and each centre's standard error (from the fit's Jacobian and residual
variance) small. Otherwise it returns None and the markers stay missing: a gap, never a wrong position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

__all__ = ["SpotPair", "fit_spot_pair", "fit_spot_width"]


@dataclass(frozen=True)
class SpotPair:
    """Two spot centres fitted in one patch.

    Attributes
    ----------
    uv_px : ndarray, shape (2, 2)
        The two centres (u, v) in the patch's pixel coordinates (pixel-centre convention: pixel (0, 0) is
        centred at (0, 0)).
    se_px : ndarray, shape (2,)
        Standard error of each centre, px (root of the larger eigenvalue of its 2x2 covariance).
    amplitude : ndarray, shape (2,)
        Peak grey levels of the two spots above the background.
    sigma_px : float
        Common Gaussian width of the spots, px.
    gain : float
        F statistic of the two-spot model against one spot of free width,
        ``((RSS_one - RSS_two) / 2) / (RSS_two / (n - 7))`` over the n unsaturated pixels.
    """

    uv_px: np.ndarray
    se_px: np.ndarray
    amplitude: np.ndarray
    sigma_px: float
    gain: float


def _spot(p: np.ndarray, uu: np.ndarray, vv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One round Gaussian spot: model grey levels (n,) and Jacobian (n, 5), ``p = (background, sigma, A, u,
    v)``."""
    bg, s, a, cu, cv = p
    du, dv = uu - cu, vv - cv
    d2 = du * du + dv * dv
    e = np.exp(-d2 * (0.5 / (s * s)))
    ae = a * e / (s * s)
    jac = np.empty((uu.size, 5))
    jac[:, 0] = 1.0
    jac[:, 1] = ae * d2 / s
    jac[:, 2] = e
    jac[:, 3] = ae * du
    jac[:, 4] = ae * dv
    return bg + a * e, jac


def _ellipse(params: np.ndarray, uu: np.ndarray, vv: np.ndarray) -> np.ndarray:
    """One elliptical Gaussian spot: ``params = (background, A, u, v, log s_u, log s_v, rho')`` with the
    correlation ``tanh(rho')``."""
    bg, a, cu, cv, lu, lv, r = params
    su, sv, rho = np.exp(lu), np.exp(lv), np.tanh(r)
    x, y = (uu - cu) / su, (vv - cv) / sv
    return bg + a * np.exp(-(x * x - 2.0 * rho * x * y + y * y) / (2.0 * (1.0 - rho * rho)))


def _pair(q: np.ndarray, uu: np.ndarray, vv: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Two overlapping spots, the nearer occluding the farther: model grey levels (n,) and Jacobian (n, 7).

    ``q = (background, A_1, u_1, v_1, A_2, u_2, v_2)``; unit-height Gaussians ``g_k`` of width ``sigma``
    stand for the markers' coverage, and where both cover a pixel it shows one marker, not the sum of two:
    ``I = b + A_1 g_1 + A_2 g_2 - sqrt(A_1 A_2) g_1 g_2`` (for equal amplitudes the screen blend
    ``b + A (1 - (1 - g_1)(1 - g_2))``, what an opaque sphere in front of another gives).
    """
    bg, a1, u1, v1, a2, u2, v2 = q
    k = 0.5 / (sigma * sigma)
    du1, dv1, du2, dv2 = uu - u1, vv - v1, uu - u2, vv - v2
    g1 = np.exp(-(du1 * du1 + dv1 * dv1) * k)
    g2 = np.exp(-(du2 * du2 + dv2 * dv2) * k)
    s = math.sqrt(max(a1 * a2, 1e-12))
    g12 = g1 * g2
    model = bg + a1 * g1 + a2 * g2 - s * g12
    jac = np.empty((uu.size, 7))
    jac[:, 0] = 1.0
    jac[:, 1] = g1 - 0.5 * s / max(a1, 1e-9) * g12
    jac[:, 4] = g2 - 0.5 * s / max(a2, 1e-9) * g12
    w1 = (a1 - s * g2) * g1 * (2.0 * k)
    w2 = (a2 - s * g1) * g2 * (2.0 * k)
    jac[:, 2], jac[:, 3] = w1 * du1, w1 * dv1
    jac[:, 5], jac[:, 6] = w2 * du2, w2 * dv2
    return model, jac


def _patch_samples(patch: np.ndarray, saturation: float):
    """Pixel coordinates and grey levels of the unsaturated pixels, the border median and the top."""
    z_img = np.asarray(patch, dtype=np.float64)
    h, w = z_img.shape
    vv_img, uu_img = np.mgrid[0:h, 0:w].astype(np.float64)
    keep = z_img < saturation
    bg = float(np.median(np.concatenate([z_img[0], z_img[-1], z_img[:, 0], z_img[:, -1]])))
    return uu_img[keep], vv_img[keep], z_img[keep], bg, float(z_img.max()) - bg


def fit_spot_width(
    patch: np.ndarray, start_uv_px: np.ndarray, *, sigma_px: float, saturation: float = 254.0
) -> float | None:
    """Gaussian width (px) of one isolated marker image: a one-spot fit with free width.

    Parameters
    ----------
    patch : ndarray, shape (P, Q)
        Raw grey levels around one marker.
    start_uv_px : ndarray, shape (2,)
        Starting centre (u, v) in patch pixels.
    sigma_px : float
        Starting width, px.
    saturation : float
        Pixels at or above this grey level are left out.

    Returns
    -------
    float or None
        The fitted width, None when the fit fails or the spot is not a peak above the background.
    """
    uu, vv, z, bg, top = _patch_samples(patch, saturation)
    if z.size < 12 or not top > 0.0:
        return None
    c = np.asarray(start_uv_px, dtype=np.float64).reshape(2)
    res = least_squares(
        lambda p: _spot(p, uu, vv)[0] - z,
        np.array([bg, sigma_px, top, c[0], c[1]]),
        jac=lambda p: _spot(p, uu, vv)[1],
        method="lm",
        x_scale="jac",
    )
    sig = abs(float(res.x[1]))
    if not (res.success and res.x[2] > 0.0 and 0.2 < sig < 0.5 * min(patch.shape)):
        return None
    return sig


def fit_spot_pair(
    patch: np.ndarray,
    start_uv_px: np.ndarray,
    *,
    sigma_px: float,
    noise_sigma: float,
    saturation: float = 254.0,
    min_amplitude_sigma: float = 8.0,
    max_amplitude_ratio: float = 4.0,
    min_gain: float = 20.0,
    max_se_px: float = 0.25,
    min_separation_sigma: float = 1.5,
) -> SpotPair | None:
    """Fit two round Gaussian spots of a known width over a constant background to a merged blob.

    The two-spot model (width fixed at ``sigma_px``, the width of one isolated marker image, from
    :func:`fit_spot_width`) is compared with one spot of free width: a single marker, or two too close to
    tell apart, is fitted as well by one somewhat wider spot, whereas two resolvable markers are not (a
    free width in the two-spot model would let two spots imitate the flat top of one disc-shaped image).

    Parameters
    ----------
    patch : ndarray, shape (P, Q)
        Raw grey levels (any numeric dtype) around the merged blob, with some background on every side.
    start_uv_px : ndarray, shape (2, 2)
        Starting centres (u, v) in patch pixels, e.g. the two markers' predicted positions shifted onto the
        blob.
    sigma_px : float
        Gaussian width of one marker image, px.
    noise_sigma : float
        Noise standard deviation of the grey levels (for the amplitude test).
    saturation : float
        Pixels at or above this grey level are left out of the fit (a clipped top is no Gaussian).
    min_amplitude_sigma : float
        Each spot's amplitude must exceed this many ``noise_sigma``.
    max_amplitude_ratio : float
        Largest ratio of the brighter to the fainter spot's amplitude.
    min_gain : float
        Smallest F statistic of two spots against one (``SpotPair.gain``).
    max_se_px : float
        Largest standard error of either centre, px.
    min_separation_sigma : float
        Smallest distance of the two fitted centres in units of ``sigma_px``. Closer pairs are not resolved:
        fitted to two discs rendered closer than about 1.5 sigma, the centres come out 1.1-1.4 sigma apart
        whatever the true distance (0.6-1.4 sigma), from 0.3 to 0.5 px off at 320x240.

    Returns
    -------
    SpotPair or None
        None when a fit fails or any test above does: the blob is not two resolvable markers.
    """
    uu, vv, z, bg, top = _patch_samples(patch, saturation)
    h, w = np.shape(patch)
    if z.size < 16 or not top > 0.0:
        return None
    start = np.asarray(start_uv_px, dtype=np.float64).reshape(2, 2)
    mid = start.mean(axis=0)
    lw = math.log(1.3 * sigma_px)
    one = least_squares(
        lambda q: _ellipse(q, uu, vv) - z, np.array([bg, top, mid[0], mid[1], lw, lw, 0.0]), method="lm"
    )
    x0 = np.array([bg, top, *start[0], top, *start[1]])
    two = least_squares(
        lambda q: _pair(q, uu, vv, sigma_px)[0] - z,
        x0,
        jac=lambda q: _pair(q, uu, vv, sigma_px)[1],
        method="lm",
        x_scale="jac",
    )
    if not (one.success and two.success):
        return None
    p = two.x
    n, n_par = z.size, 7
    rss1, rss2 = float(one.fun @ one.fun), float(two.fun @ two.fun)
    if not rss2 > 0.0 or n <= n_par + 4:
        return None
    gain = (rss1 - rss2) / (rss2 / (n - n_par))
    amp = p[[1, 4]]
    uv = p[[2, 3, 5, 6]].reshape(2, 2)
    if not (gain >= min_gain and amp.min() > min_amplitude_sigma * noise_sigma):
        return None
    if amp.max() > max_amplitude_ratio * amp.min():
        return None
    if not math.hypot(*(uv[0] - uv[1])) >= min_separation_sigma * sigma_px:
        return None
    if not ((uv >= -0.5) & (uv <= np.array([w - 0.5, h - 0.5]))).all():
        return None
    try:
        cov = np.linalg.inv(two.jac.T @ two.jac) * (rss2 / (n - n_par))  # free: b, A1, u1, v1, A2, u2, v2
    except np.linalg.LinAlgError:
        return None
    se = np.array(
        [np.sqrt(max(np.linalg.eigvalsh(cov[np.ix_(ix, ix)]).max(), 0.0)) for ix in ([2, 3], [5, 6])]
    )
    if not (np.isfinite(se).all() and se.max() <= max_se_px):
        return None
    return SpotPair(uv_px=uv, se_px=se, amplitude=amp, sigma_px=float(sigma_px), gain=float(gain))
