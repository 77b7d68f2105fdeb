"""Low-pass filtering and dense (sub-frame) resampling of 2D marker tracks.

The paper's method (:func:`dft_lowpass`): each coordinate series is detrended, extended so that it is periodic
without a jump, transformed by a DFT, every harmonic above the cut-off (about 6 Hz for normal walking, or the
7th harmonic of the gait cycle after Winter) is zeroed, and the inverse transform is evaluated on a grid
``upsample + 1`` times finer than the frames (Fourier interpolation). The dense series feed the sub-frame
clock synchronisation and the resampling of one camera at another camera's frame times
(:func:`sample_tracks`).

Alternatives with the same dense output (:func:`filter_track`, config ``filter.method``): ``"butterworth"``
(zero-lag, then Fourier interpolation), ``"spline"`` (GCV smoothing spline evaluated on the dense grid) and
``"none"`` (Fourier interpolation only, the "unfiltered" variant).

Padding choice
--------------
``pad="odd"`` (the default) removes the straight line through the two end samples and continues the record by
point reflection about each end (reflect and invert, ``x(-t) = 2 x(0) - x(t)``). The extension has period
``2 (T - 1)`` frames and is continuous *with a continuous first derivative*, so its spectrum falls as
``1/k^3`` and the cut-off loses little near the ends (only the jump of curvature). ``pad="mirror"`` (even
reflection, same period) keeps the value continuous but forces a zero slope at the ends, so a record that
ends while the marker moves is bent towards a flat end (``1/k^2`` spectrum). ``tests/test_filtering.py``
measures both: the worst end error with odd padding is 3x smaller on a synthetic non-periodic band-limited
record and 40x smaller on real gait data. Its cost: the filtered end value equals the end sample exactly
(odd symmetry survives any zero-phase filter), so the noise of the first and last sample is not reduced; the
end error is about one sample's noise and decays to the interior level within about ``1 / (2 cutoff_hz)`` s.

Gaps (:func:`filter_tracks`): short gaps (``<= max_gap_frames`` missing frames) are filled by PCHIP through
the observed frames and flagged ``filled``; longer gaps split a track into segments that are filtered
independently.

Variable frame rate (phone video): when the table's ``time_s`` is not ``frame / fps`` (more than
:data:`VFR_TOL_FRAMES` frame intervals off anywhere), ``time_s`` holds the container time of each frame
(camera clock, first frame at 0, :func:`kinesync.video.container_times_s`). Each segment (split at gaps of
more than ``max_gap_frames`` missing *frame indices*, as above) is then first resampled onto the uniform grid
``k / fps`` (integer ``k`` with ``k / fps`` inside the segment's observed time span) by PCHIP on time through
the observed samples; the DFT filter and the upsampling then run on that grid, so the output has
``frame = time_s * fps`` (the grid's frames, fractional between them), ``sample = k (upsample + 1) + j``
and ``time_s = frame / fps`` as for uniform video. Every value of such a segment is interpolated;
``filled`` marks, as for uniform video, the samples inside a gap of missing frames (strictly between two
observations whose frame indices are more than one apart). ``result.attrs["resampled"]`` is True.
Timestamps that do not increase with the frame index raise ``VideoError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
import pandas as pd

if TYPE_CHECKING:
    from scipy import interpolate

from kinesync.errors import TrackError, VideoError

#: Optional boolean column of a tracks table: the row's position is the midpoint of two markers (merged
#: into one blob, or two blobs whose labels could not be told apart), standing in for the marker's own.
PAIR_MIDPOINT = "pair_midpoint"

__all__ = [
    "FILTERED_COLUMNS",
    "PAIR_MIDPOINT",
    "METHODS",
    "VFR_TOL_FRAMES",
    "adaptive_cutoff_hz",
    "gap_frames",
    "noise_variance_px2",
    "butterworth",
    "pair_gap_fill",
    "dft_lowpass",
    "filter_track",
    "filter_tracks",
    "fourier_upsample",
    "resolve_cutoff_hz",
    "sample_tracks",
    "smoothing_spline",
    "stride_frequency_hz",
]

Pad = Literal["odd", "mirror"]
Method = Literal["dft", "butterworth", "spline", "none"]
METHODS: tuple[str, ...] = ("dft", "butterworth", "spline", "none")
PADS: tuple[str, ...] = ("odd", "mirror")
#: ``time_s`` further than this many frame intervals from ``frame / fps`` marks a variable-frame-rate table.
VFR_TOL_FRAMES = 0.01
#: Fewest harmonics in the noise band for :func:`adaptive_cutoff_hz` (fewer: the fixed cut-off).
_MIN_NOISE_HARMONICS = 3
#: Fewest noise-band harmonics of a record that enters a video's shared noise level (:func:`filter_tracks`).
_MIN_SHARED_NOISE_HARMONICS = 8
#: A marker's noise is taken as at most this multiple of its video's noise level (:func:`filter_tracks`).
_SHARED_NOISE_RATIO = 2.0
#: pair_gap_fill: own frames used on each side of a gap (at most, at least), the centroids' uncertainty
#: px, the fills' uncertainty over the interpolants' spread, and the log-odds above which a stand-in is
#: taken for one marker's blob.
_PAIR_SIDE_FRAMES = 4
_PAIR_MIN_SIDE_FRAMES = 2
_PAIR_CENTROID_PX = 0.1
_PAIR_SPREAD_FACTOR = 2.0
_PAIR_SINGLE_LOG_ODDS = 3.0
#: Columns of the filtered table, in order (docs/design.md).
FILTERED_COLUMNS: tuple[str, ...] = (
    "sample",
    "frame",
    "time_s",
    "marker",
    "u_px",
    "v_px",
    "u_unfiltered_px",
    "v_unfiltered_px",
    "filled",
    "segment",
)


# ----------------------------------------------------------------------------------------------------------
# Core: arrays, first axis time
# ----------------------------------------------------------------------------------------------------------
def _as_columns(values: np.ndarray, name: str = "values") -> tuple[np.ndarray, bool]:
    """Return ``values`` as a float (T, K) array and whether the input was 1-D."""
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 1:
        return arr[:, None], True
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (T,) or (T, K), got {arr.shape}")
    return arr, False


def _check_upsample(upsample: int) -> int:
    if int(upsample) != upsample or upsample < 0:
        raise ValueError(f"upsample must be a non-negative integer, got {upsample!r}")
    return int(upsample)


def dft_lowpass(
    values: np.ndarray,
    /,
    *,
    fps: float,
    cutoff_hz: float | None,
    upsample: int = 100,
    pad: Pad = "odd",
) -> tuple[np.ndarray, np.ndarray]:
    """DFT low-pass filter with Fourier interpolation onto a dense grid (the paper's method).

    Steps: remove the straight line through the first and last sample; extend the record to period
    ``N = 2 (T - 1)`` frames by odd (reflect-and-invert) or even (mirror) reflection; ``numpy.fft.rfft``; zero
    every harmonic above ``cutoff_hz`` (harmonic ``m`` is at ``m fps / N`` Hz); evaluate the inverse on a grid
    with ``upsample`` new points between frames (zero-padded spectrum, ``irfft`` with
    ``n = N (upsample + 1)``); keep the first ``T_up`` samples (the original record) and add the line back.

    Parameters
    ----------
    values : ndarray, shape (T,) or (T, K)
        Uniformly sampled series (e.g. px), no NaN. Columns are filtered independently (vectorised).
    fps : float
        Sampling rate in Hz (frames per second).
    cutoff_hz : float or None
        Cut-off frequency in Hz; harmonics strictly above it are zeroed. ``None`` keeps every harmonic (pure
        Fourier interpolation; the sample values at integer frames are reproduced exactly).
    upsample : int, default 100
        New points between consecutive frames (100 gives 101 samples per frame interval).
    pad : {"odd", "mirror"}, default "odd"
        Extension of the detrended record, see the module docstring. With both, the "fundamental" is the
        period ``2 (T - 1)`` frames: odd padding reproduces exactly
        ``line + sum_k b_k sin(pi k t / (T - 1))``, mirror padding
        ``const + sum_k a_k cos(pi k t / (T - 1))`` when the line through the ends is horizontal.

    Returns
    -------
    times_frames : ndarray, shape (T_up,)
        Fractional frame indices ``0, 1/(upsample+1), ..., T-1`` with ``T_up = (T - 1) (upsample + 1) + 1``.
    filtered : ndarray, shape (T_up,) or (T_up, K)
        Filtered dense series, same units as ``values``.
    """
    y, squeeze = _as_columns(values)
    up = _check_upsample(upsample) + 1
    if pad not in PADS:
        raise ValueError(f"pad must be one of {PADS}, got {pad!r}")
    if cutoff_hz is not None and not cutoff_hz > 0:
        raise ValueError(f"cutoff_hz must be positive or None, got {cutoff_hz!r}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    n_t = y.shape[0]
    if n_t == 0:
        raise ValueError("values is empty")
    if not np.all(np.isfinite(y)):
        raise ValueError("values contains NaN or infinite samples; fill or split gaps first (filter_tracks)")
    if n_t == 1:
        out = y.copy()
        return np.zeros(1), out[:, 0] if squeeze else out

    ext, slope = _extended(y, pad)
    n_ext = ext.shape[0]  # 2 (T - 1), always even
    spec = np.fft.rfft(ext, axis=0)
    if cutoff_hz is not None:
        freqs_hz = np.fft.rfftfreq(n_ext, d=1.0 / fps)
        spec[freqs_hz > cutoff_hz] = 0.0
    # The Nyquist bin of an even-length real DFT stands for +N/2 and -N/2 together; on the finer grid they are
    # two distinct bins, so split it in half (irfft would otherwise double it).
    spec[n_ext // 2] *= 0.5
    n_up = n_ext * up
    dense_spec = np.zeros((n_up // 2 + 1, y.shape[1]), dtype=complex)
    dense_spec[: spec.shape[0]] = spec
    dense = np.fft.irfft(dense_spec, n=n_up, axis=0) * up
    n_dense = (n_t - 1) * up + 1
    times = np.arange(n_dense, dtype=float) / up
    out = dense[:n_dense] + y[0] + times[:, None] * slope
    return times, out[:, 0] if squeeze else out


def _extended(y: np.ndarray, pad: Pad) -> tuple[np.ndarray, np.ndarray]:
    """The record (T, K), T >= 2, minus the line through its end samples, extended by odd or even reflection
    to period 2 (T - 1) (module docstring); returns the extension (2 (T - 1), K) and the line's slope (K,)."""
    t = np.arange(y.shape[0], dtype=float)
    slope = (y[-1] - y[0]) / (y.shape[0] - 1)
    resid = y - (y[0] + t[:, None] * slope)
    inner = resid[-2:0:-1]  # samples T-2 .. 1 (reversed)
    return np.concatenate([resid, -inner if pad == "odd" else inner], axis=0), slope


def adaptive_cutoff_hz(
    values: np.ndarray,
    /,
    *,
    fps: float,
    min_hz: float,
    noise_band: float = 0.75,
    noise_factor: float = 2.0,
    noise_var_px2: float | None = None,
) -> float:
    """Cut-off of the DFT low-pass that minimises the expected error against the noise-free signal.

    The record is detrended and extended as in :func:`dft_lowpass` (odd padding). With ``P_k`` the power of
    harmonic ``k`` (summed over the columns) and ``n0`` the white-noise power per harmonic, estimated as the
    mean power of the harmonics above ``noise_band`` times the Nyquist frequency (where the movement has
    little content), keeping harmonics ``1..K`` and zeroing the rest costs, in expectation,
    ``sum_{k > K} (P_k - n0)`` (signal removed) ``+ K n0`` (noise kept). The ``K`` of least cost gives the
    cut-off (its frequency), at least ``min_hz`` and at most the Nyquist frequency (no low-pass). This is
    Winter's residual analysis (Winter, *Biomechanics and Motor Control of Human Movement*, 4th ed., 3.4.4)
    written for the ideal (DFT) filter, whose residual power is linear in the cut-off for white noise.

    Any movement content in the noise band counts as noise, so the estimate errs towards filtering more;
    ``noise_factor`` (default 2) scales ``n0`` as a margin for digitiser noise that is not white (more power
    at low frequencies than in the noise band: measured on rendered video, the 6 Hz-filtered error is
    1.03-1.17x that of white noise of the same size). Measured on rendered walks (3D RMSE against the truth):
    with the factor 1 the shoulder of a noisy 320x240 walk got worse (0.56 -> 0.62 mm); with 2 it stays at
    the fixed cut-off's 0.56 mm while the feet improve as much (1.8-2.9 -> 0.9-1.2 mm).

    Parameters
    ----------
    values : ndarray, shape (T,) or (T, K)
        Uniformly sampled series without NaN (e.g. the u, v px of one marker's segment).
    fps : float
        Sampling rate in Hz.
    min_hz : float
        Lowest cut-off returned (e.g. the paper's 6 Hz: never filter more than that).
    noise_band : float, default 0.75
        The noise power is estimated above this fraction of the Nyquist frequency. With fewer than
        :data:`_MIN_NOISE_HARMONICS` (3) harmonics there (segments under about 10 frames at the default)
        ``min_hz`` is returned (the fixed filter). Requiring 8 (segments of at least ~30 frames) was
        measured worse: the short segments of a foot that merges in one view had movement above 6 Hz (a
        recorded walk at 320x240: ankle 1.72 -> 2.03 mm), and no study gained.
    noise_factor : float, default 2.0
        Multiplies the estimated noise power (a margin, above).
    noise_var_px2 : float, optional
        An upper bound on the noise variance per sample and column (px^2) known from elsewhere, e.g.
        :func:`noise_variance_px2` of the smoothest marker of the same video (:func:`filter_tracks`). The
        noise power is then the smaller of the noise-band estimate and this bound (``noise_var_px2`` times
        the extended length times the columns, the mean power of white noise per harmonic): a record whose
        movement reaches into the noise band (a foot at 25 Hz) is no longer taken for noise.

    Returns
    -------
    float
        Cut-off in Hz, in ``[min(min_hz, fps / 2), fps / 2]``; ``fps / 2`` keeps every harmonic.
    """
    y, _ = _as_columns(values)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    if not min_hz > 0:
        raise ValueError(f"min_hz must be positive, got {min_hz!r}")
    if not 0.0 < noise_band < 1.0:
        raise ValueError(f"noise_band must be in (0, 1), got {noise_band!r}")
    if not noise_factor > 0:
        raise ValueError(f"noise_factor must be positive, got {noise_factor!r}")
    if noise_var_px2 is not None and not noise_var_px2 >= 0:
        raise ValueError(f"noise_var_px2 must be >= 0 or None, got {noise_var_px2!r}")
    if not np.all(np.isfinite(y)):
        raise ValueError("values contains NaN or infinite samples")
    nyquist = 0.5 * fps
    if y.shape[0] < 2:
        return float(min(min_hz, nyquist))
    power_k, freqs, band, n_ext = _noise_band_spectrum(y, fps, noise_band)
    power = power_k.sum(axis=1)  # harmonics 1 .. N/2, summed over the columns
    if band.sum() < _MIN_NOISE_HARMONICS:  # too few to estimate the noise (a short segment): the fixed filter
        return float(min(min_hz, nyquist))
    n0 = float(power[band].mean())
    if noise_var_px2 is not None:
        n0 = min(n0, float(noise_var_px2) * n_ext * y.shape[1])
    n0 *= noise_factor
    # cost[K] for keeping harmonics 1..K (K = 0 .. M): removed signal above K plus the noise kept below
    excess = power - n0
    above = np.concatenate([np.cumsum(excess[::-1])[::-1], [0.0]])  # above[K] = sum_{k > K} excess
    cost = above + n0 * np.arange(power.size + 1)
    k_min = int(np.count_nonzero(freqs <= min_hz))  # the harmonics a fixed cut-off of min_hz keeps
    k_best = k_min + int(np.argmin(cost[k_min:]))
    if k_best == k_min:
        return float(min(min_hz, nyquist))  # exactly the fixed filter
    if k_best >= power.size:
        return float(nyquist)
    return float(freqs[k_best - 1])


def noise_variance_px2(
    values: np.ndarray,
    /,
    *,
    fps: float,
    noise_band: float = 0.75,
    min_harmonics: int = _MIN_SHARED_NOISE_HARMONICS,
) -> float | None:
    """White-noise variance per sample of a record, estimated from its noise band (an upper bound).

    The record is detrended and extended as in :func:`adaptive_cutoff_hz`; the mean power of its harmonics
    above ``noise_band`` times the Nyquist frequency, averaged over the columns and divided by the extended
    length, is the variance of white noise with that power. Any movement in the band adds to it, so it is
    an upper bound of the noise: smallest for the smoothest record.

    Parameters
    ----------
    values : ndarray, shape (T,) or (T, K)
        Uniformly sampled series without NaN, px.
    fps : float
        Sampling rate in Hz.
    noise_band : float, default 0.75
        As in :func:`adaptive_cutoff_hz`.
    min_harmonics : int, default 8
        Fewest harmonics in the band for an estimate (records of about 25 frames or more).

    Returns
    -------
    float or None
        Variance per sample and column, px^2; None for a record too short to tell.
    """
    y, _ = _as_columns(values)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    if not 0.0 < noise_band < 1.0:
        raise ValueError(f"noise_band must be in (0, 1), got {noise_band!r}")
    if not np.all(np.isfinite(y)):
        raise ValueError("values contains NaN or infinite samples")
    if y.shape[0] < 2:
        return None
    power, _, band, n_ext = _noise_band_spectrum(y, fps, noise_band)
    if band.sum() < max(int(min_harmonics), 1):
        return None
    return float(power[band].mean()) / n_ext


def _noise_band_spectrum(
    y: np.ndarray, fps: float, noise_band: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Power (harmonics 1 .. N/2, K) of the detrended odd extension of ``y`` (T >= 2, K), the harmonics'
    frequencies (Hz), which lie in the noise band (at or above ``noise_band`` x Nyquist), and N."""
    ext, _ = _extended(y, "odd")
    power = np.abs(np.fft.rfft(ext, axis=0))[1:] ** 2
    freqs = np.fft.rfftfreq(ext.shape[0], d=1.0 / fps)[1:]
    return power, freqs, freqs >= noise_band * (0.5 * fps), int(ext.shape[0])


def fourier_upsample(
    values: np.ndarray, /, *, upsample: int = 100, pad: Pad = "odd"
) -> tuple[np.ndarray, np.ndarray]:
    """Fourier interpolation without low-pass: ``dft_lowpass(values, cutoff_hz=None)``.

    Parameters
    ----------
    values : ndarray, shape (T,) or (T, K)
        Uniformly sampled series, no NaN.
    upsample : int, default 100
        New points between consecutive frames.
    pad : {"odd", "mirror"}, default "odd"
        Extension before the DFT (see :func:`dft_lowpass`).

    Returns
    -------
    times_frames : ndarray, shape (T_up,)
        Fractional frame indices.
    dense : ndarray, shape (T_up,) or (T_up, K)
        Interpolated series; equals ``values`` at integer frames.
    """
    return dft_lowpass(values, fps=1.0, cutoff_hz=None, upsample=upsample, pad=pad)


def butterworth(
    values: np.ndarray, /, *, fps: float, cutoff_hz: float, order: int = 2, correct: bool = True
) -> np.ndarray:
    """Zero-lag low-pass Butterworth filter (forward and backward pass, ``scipy.signal.sosfiltfilt``).

    The double pass squares the magnitude response. With ``correct=True`` the design cut-off is raised so that
    the *combined* response is -3 dB (amplitude 1/sqrt(2)) at ``cutoff_hz`` (Winter's correction, applied to
    the pre-warped frequency of the bilinear transform so it is exact for the digital filter):

        tan(pi f_design / fps) = tan(pi cutoff_hz / fps) / (2**(1/2) - 1)**(1 / (2 order))

    (for ``order=2``, ``f_design`` is about ``1.247 cutoff_hz``). With ``correct=False`` the combined response
    is -6 dB at ``cutoff_hz``. The record is extended at both ends by reflect-and-invert padding
    (``padtype="odd"``) of up to ``3 fps / f_design`` samples (at most ``T - 1``) and the filter state starts
    at steady state, so the ends show no start-up transient.

    Parameters
    ----------
    values : ndarray, shape (T,) or (T, K)
        Uniformly sampled series, no NaN.
    fps : float
        Sampling rate in Hz.
    cutoff_hz : float
        Cut-off frequency in Hz of the combined (double-pass) response.
    order : int, default 2
        Order of the single-pass filter.
    correct : bool, default True
        Apply the double-pass cut-off correction.

    Returns
    -------
    ndarray, same shape as ``values``
        Filtered series.
    """
    y, squeeze = _as_columns(values)
    if not 0 < cutoff_hz < fps / 2:
        raise ValueError(f"cutoff_hz must be in (0, fps/2) = (0, {fps / 2}), got {cutoff_hz!r}")
    if not np.all(np.isfinite(y)):
        raise ValueError("values contains NaN or infinite samples")
    warped = np.tan(np.pi * cutoff_hz / fps)
    if correct:
        warped /= (2.0**0.5 - 1.0) ** (1.0 / (2 * order))
    f_design = float(np.arctan(warped) * fps / np.pi)
    if not f_design < fps / 2 * 0.999:
        raise ValueError(
            f"corrected cut-off {f_design:.3g} Hz is too close to the Nyquist frequency {fps / 2} Hz"
        )
    from scipy import signal  # here, not at module level: importing scipy.signal costs ~1-2 s per job

    sos = signal.butter(order, f_design, btype="low", fs=fps, output="sos")
    n_t = y.shape[0]
    if n_t < 2:
        return np.asarray(values, dtype=float).copy()
    padlen = int(min(n_t - 1, max(3 * (2 * sos.shape[0] + 1), np.ceil(3 * fps / f_design))))
    out = signal.sosfiltfilt(sos, y, axis=0, padtype="odd", padlen=padlen)
    return out[:, 0] if squeeze else out


def smoothing_spline(
    values: np.ndarray,
    /,
    *,
    fps: float,
    lam: float | None = None,
    times_s: np.ndarray | None = None,
) -> interpolate.BSpline | list[interpolate.BSpline] | np.ndarray:
    """Cubic smoothing spline (``scipy.interpolate.make_smoothing_spline``); ``lam`` by GCV when ``None``.

    The abscissa is the camera clock ``k / fps`` in seconds, so ``lam`` is in px^2 s^3 for px data. Each
    column gets its own GCV parameter.

    Parameters
    ----------
    values : ndarray, shape (T,) or (T, K)
        Uniformly sampled series, no NaN, ``T >= 5``.
    fps : float
        Sampling rate in Hz.
    lam : float or None
        Regularisation parameter; ``None`` chooses it per column by generalised cross-validation.
    times_s : ndarray, shape (n,), optional
        Times in s at which to evaluate the spline(s).

    Returns
    -------
    BSpline, list of BSpline, or ndarray
        Without ``times_s``: the spline (1-D input) or one spline per column. With ``times_s``: the values,
        shape (n,) or (n, K).
    """
    y, squeeze = _as_columns(values)
    if y.shape[0] < 5:
        raise ValueError(f"smoothing_spline needs at least 5 samples, got {y.shape[0]}")
    x = np.arange(y.shape[0], dtype=float) / fps
    from scipy import interpolate

    splines = [interpolate.make_smoothing_spline(x, y[:, k], lam=lam) for k in range(y.shape[1])]
    if times_s is None:
        return splines[0] if squeeze else splines
    ts = np.asarray(times_s, dtype=float)
    out = np.stack([s(ts) for s in splines], axis=-1)
    return out[..., 0] if squeeze else out


def filter_track(
    values: np.ndarray,
    /,
    *,
    fps: float,
    method: Method = "dft",
    cutoff_hz: float | None = 6.0,
    upsample: int = 100,
    order: int = 2,
    pad: Pad = "odd",
) -> tuple[np.ndarray, np.ndarray]:
    """Filter one gap-free record with any method and return it on the dense Fourier grid.

    Parameters
    ----------
    values : ndarray, shape (T,) or (T, K)
        Uniformly sampled series (px), no NaN.
    fps : float
        Sampling rate in Hz.
    method : {"dft", "butterworth", "spline", "none"}, default "dft"
        ``"dft"``: :func:`dft_lowpass`. ``"butterworth"``: :func:`butterworth` at the frame rate, then
        :func:`fourier_upsample`. ``"spline"``: GCV :func:`smoothing_spline` evaluated on the dense grid
        (``cutoff_hz`` unused). ``"none"``: :func:`fourier_upsample` only.
    cutoff_hz : float or None, default 6.0
        Cut-off in Hz (``None`` with ``"dft"`` is the same as ``"none"``).
    upsample : int, default 100
        New points between frames.
    order : int, default 2
        Butterworth order.
    pad : {"odd", "mirror"}, default "odd"
        Extension used by the DFT steps.

    Returns
    -------
    times_frames : ndarray, shape (T_up,)
        Fractional frame indices ``0 .. T-1`` in steps of ``1 / (upsample + 1)``.
    dense : ndarray, shape (T_up,) or (T_up, K)
        Filtered series on that grid.
    """
    if method == "dft":
        return dft_lowpass(values, fps=fps, cutoff_hz=cutoff_hz, upsample=upsample, pad=pad)
    if method == "none":
        return fourier_upsample(values, upsample=upsample, pad=pad)
    if method == "butterworth":
        if cutoff_hz is None:
            raise ValueError("method 'butterworth' needs a cutoff_hz")
        smooth = butterworth(values, fps=fps, cutoff_hz=cutoff_hz, order=order)
        return fourier_upsample(smooth, upsample=upsample, pad=pad)
    if method == "spline":
        n_t = np.asarray(values).shape[0]
        up = _check_upsample(upsample) + 1
        times = np.arange((n_t - 1) * up + 1, dtype=float) / up
        dense = smoothing_spline(values, fps=fps, times_s=times / fps)
        return times, np.asarray(dense)
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")


# ----------------------------------------------------------------------------------------------------------
# Gait-cycle frequency and cut-off
# ----------------------------------------------------------------------------------------------------------
def _lag_correlation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Pearson correlation of ``x[:T-l]`` with ``x[l:]``, ``l = 0 .. max_lag``; x (T, K) -> (max_lag + 1, K).

    Unlike the biased autocorrelation this has no ``1 - l/T`` taper, so a periodic record peaks at its period.
    """
    n_t = x.shape[0]
    lags = np.arange(max_lag + 1)
    n = (n_t - lags)[:, None].astype(float)
    spec = np.fft.rfft(x, n=2 * n_t, axis=0)
    cross = np.fft.irfft(spec * np.conj(spec), n=2 * n_t, axis=0)[: max_lag + 1]
    c1 = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    c2 = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])
    sum_a, sq_a = c1[n_t - lags], c2[n_t - lags]  # x[0 : T-l]
    sum_b, sq_b = c1[n_t] - c1[lags], c2[n_t] - c2[lags]  # x[l : T]
    cov = cross - sum_a * sum_b / n
    var = (sq_a - sum_a**2 / n) * (sq_b - sum_b**2 / n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(var > 0, cov / np.sqrt(np.maximum(var, 1e-300)), np.nan)


def _stride_from_series(
    series: Sequence[np.ndarray],
    *,
    fps: float,
    f_min_hz: float,
    f_max_hz: float,
    min_corr: float = 0.3,
    tie: float = 0.15,
    source: str = "<array>",
) -> float:
    """Pooled periodicity of several 1-D series (lengths may differ); see :func:`stride_frequency_hz`."""
    if not 0 < f_min_hz < f_max_hz:
        raise ValueError(f"need 0 < f_min_hz < f_max_hz, got {f_min_hz}, {f_max_hz}")
    lag_min = max(1, int(np.floor(fps / f_max_hz)))
    lag_max = int(np.ceil(fps / f_min_hz))
    curves = []
    for s in series:
        s = np.asarray(s, dtype=float)
        finite = np.flatnonzero(np.isfinite(s))
        if finite.size == 0:
            continue
        run = max(_contiguous_runs(finite), key=lambda r: r.stop - r.start)
        s = s[finite[run]]  # the longest gap-free run
        n_t = s.shape[0]
        usable = min(lag_max + 1, (2 * n_t) // 3)  # keep at least a third of the record overlapping
        if usable <= lag_min + 1:
            continue
        t = np.arange(n_t, dtype=float)
        resid = s - np.polyval(np.polyfit(t, s, 1), t)  # a linear trend would correlate at every lag
        r = np.full(lag_max + 2, np.nan)
        r[: usable + 1] = _lag_correlation(resid[:, None], usable)[:, 0]
        curves.append(r)
    if not curves:
        raise TrackError(
            f"{source}: records too short to estimate the gait-cycle frequency in "
            f"[{f_min_hz}, {f_max_hz}] Hz "
            f"(need more than {1.5 * (lag_min + 2) / fps:.2f} s)"
        )
    with np.errstate(invalid="ignore"):
        stack = np.vstack(curves)
        counts = np.sum(np.isfinite(stack), axis=0)
        r = np.where(counts > 0, np.nansum(stack, axis=0) / np.maximum(counts, 1), np.nan)
    lags = np.arange(lag_min, lag_max + 1)
    centre, left, right = r[lags], r[lags - 1], r[lags + 1]
    is_peak = np.isfinite(left) & np.isfinite(right) & (centre > left) & (centre >= right)
    if not np.any(is_peak) or np.nanmax(centre[is_peak]) < min_corr:
        raise TrackError(
            f"{source}: no periodic gait pattern between {f_min_hz} and {f_max_hz} Hz "
            f"(best lag correlation {np.nanmax(centre) if np.any(np.isfinite(centre)) else float('nan'):.2f})"
        )
    best = np.nanmax(centre[is_peak])
    # the period is the shortest lag that is (nearly) as self-similar as the best one: this rejects the
    # multiples 2P, 3P of the stride period, whose correlation is only slightly lower
    k = int(np.flatnonzero(is_peak & (centre >= best - tie))[0])
    lag, r0, r_minus, r_plus = lags[k], centre[k], left[k], right[k]
    curvature = r_minus - 2 * r0 + r_plus
    delta = 0.5 * (r_minus - r_plus) / curvature if curvature < 0 else 0.0
    return float(fps / (lag + delta))


def stride_frequency_hz(
    values: np.ndarray,
    /,
    *,
    fps: float,
    f_min_hz: float = 0.5,
    f_max_hz: float = 2.0,
    source: str = "<array>",
) -> float:
    """Gait-cycle (stride) frequency in Hz from the vertical coordinate of one or more markers.

    Each column is detrended (least-squares line) and its lag correlation ``r(l)`` (Pearson correlation of the
    record with itself shifted by ``l`` frames, no taper) is computed by FFT; the columns' curves are
    averaged. The period is the shortest lag in ``[fps / f_max_hz, fps / f_min_hz]`` whose local maximum is
    within 0.15 of the best one (so the multiples 2P, 3P are rejected), refined to a fraction of a frame by a
    parabola through the three lags around it. Lags longer than two thirds of the record are not used.

    The vertical coordinate of a *foot* marker (heel, ankle, toe) repeats once per stride, while the pelvis /
    hip / trunk bob twice per stride (once per step): given only such markers this function returns the *step*
    frequency. Pass foot markers, alone or pooled with others (a foot marker's ``r`` at half a stride is low
    or negative, which breaks the pelvis tie); :func:`resolve_cutoff_hz` picks the lowest markers in the
    image.

    Parameters
    ----------
    values : ndarray, shape (T,) or (T, K)
        Vertical coordinate(s) (px or mm) sampled at ``fps``; of a 1-D input with NaN, the longest run of
        finite samples is used.
    fps : float
        Sampling rate in Hz.
    f_min_hz, f_max_hz : float
        Search range of the stride frequency in Hz (normal walking: about 0.8 to 1.1 Hz).
    source : str
        Name of the data for error messages.

    Returns
    -------
    float
        Stride frequency in Hz.

    Raises
    ------
    TrackError
        The records are too short (less than 1.5 periods of ``f_min_hz``) or show no periodic pattern.
    """
    y, _ = _as_columns(values)
    if y.shape[1] > 1 and not np.all(np.isfinite(y)):
        raise ValueError("values (T, K) must not contain NaN; pass columns separately")
    cols = [y[:, k] for k in range(y.shape[1])]
    return _stride_from_series(cols, fps=fps, f_min_hz=f_min_hz, f_max_hz=f_max_hz, source=source)


def _contiguous_runs(frames: np.ndarray) -> list[slice]:
    """Slices of a sorted integer frame array covering runs of consecutive frames."""
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    edges = np.concatenate([[0], breaks, [len(frames)]])
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def gap_frames(max_gap_s: float, fps: float) -> int:
    """The longest gap to fill, in frames of a camera at ``fps`` Hz: ``max_gap_s`` rounded up to whole frames.

    ``filter.max_gap_s`` (default 0.1 s: 3 frames at 25 fps, 3 at 30, 5 at 50, 10 at 100). A gap's fill is an
    interpolation (PCHIP) of a moving marker, and in 3D it decides the depth where only one other camera
    sees the marker. Measured on rendered walks with 2 cameras at 25 fps whose ankle and heel merge in one
    view: with 5 frames the filled points of a recorded walk at 320x240 were 12.6 / 14.6 mm RMSE (ankle /
    heel; measured points 1.1 / 1.5), the walk's 3D RMSE 3.40 mm; with 3 frames 0.66 mm, 22 of 370 points
    fewer. Another recorded walk at 640x480: 0.54 -> 0.23 mm, 4 of 356 fewer; with 3 cameras at 320x240
    1.41 -> 1.04 mm, 9 of 360 fewer. Walks without such gaps are unchanged; the one 3-camera walk that got
    worse went 0.38 -> 0.42 mm. Two frames at 25 fps was measured too: better on some walks, worse on others
    (0.38 -> 0.46 mm, 1.05 -> 1.14 mm).

    Parameters
    ----------
    max_gap_s : float
        Longest gap in s (>= 0).
    fps : float
        Camera frame rate, Hz.

    Returns
    -------
    int
        ``ceil(max_gap_s * fps)`` (a product within 1e-9 of a whole number is that number).
    """
    if not max_gap_s >= 0:
        raise ValueError(f"max_gap_s must be >= 0, got {max_gap_s!r}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    return int(np.ceil(max_gap_s * fps - 1e-9))


def resolve_cutoff_hz(
    data: pd.DataFrame | np.ndarray | None,
    /,
    *,
    fps: float,
    mode: Literal["hz", "harmonic"] = "hz",
    value: float = 6.0,
    harmonic: float = 7,
    markers: Sequence[str] | None = None,
    n_lowest: int = 2,
    f_min_hz: float = 0.5,
    f_max_hz: float = 2.0,
    source: str = "<array>",
) -> float:
    """Cut-off frequency in Hz: a fixed value, or a harmonic of the gait cycle estimated from the data.

    Parameters
    ----------
    data : DataFrame, ndarray or None
        A 2D tracks table (``frame, marker, v_px``, ...) or vertical coordinates, shape (T,) or (T, K), of
        foot markers (see :func:`stride_frequency_hz`). Unused (may be None) in mode ``"hz"``.
    fps : float
        Frame rate in Hz.
    mode : {"hz", "harmonic"}, default "hz"
        ``"hz"``: return ``value``. ``"harmonic"``: ``harmonic`` times the stride frequency.
    value : float, default 6.0
        Cut-off in Hz for mode ``"hz"``.
    harmonic : float, default 7
        Harmonic of the stride frequency for mode ``"harmonic"`` (Winter: about the 7th).
    markers : sequence of str, optional
        Table markers to use; default: the ``n_lowest`` markers lowest in the image (largest median ``v_px``,
        v points down), i.e. the feet, whose vertical coordinate has one cycle per stride.
    n_lowest : int, default 2
        How many of the lowest markers to pool when ``markers`` is None.
    f_min_hz, f_max_hz : float
        Search range of the stride frequency in Hz.
    source : str
        Name of the data for error messages.

    Returns
    -------
    float
        Cut-off frequency in Hz.
    """
    if mode == "hz":
        if not value > 0:
            raise ValueError(f"cut-off value must be positive, got {value!r}")
        return float(value)
    if mode != "harmonic":
        raise ValueError(f"mode must be 'hz' or 'harmonic', got {mode!r}")
    if isinstance(data, pd.DataFrame):
        obs = data.dropna(subset=["v_px"])
        if markers is None:
            medians = obs.groupby("marker", sort=False)["v_px"].median().sort_values(ascending=False)
            markers = list(medians.index[: max(1, n_lowest)])
        series = []
        for m in markers:
            g = obs[obs["marker"] == m].sort_values("frame")
            frames = g["frame"].to_numpy(dtype=np.int64)
            if frames.size == 0:
                raise TrackError(f"{source}: marker {m!r} has no observations")
            run = max(_contiguous_runs(frames), key=lambda s: s.stop - s.start)
            series.append(g["v_px"].to_numpy(dtype=float)[run])
        f_stride = _stride_from_series(series, fps=fps, f_min_hz=f_min_hz, f_max_hz=f_max_hz, source=source)
    else:
        f_stride = stride_frequency_hz(data, fps=fps, f_min_hz=f_min_hz, f_max_hz=f_max_hz, source=source)
    return float(harmonic * f_stride)


# ----------------------------------------------------------------------------------------------------------
# Tables: gaps, segments, dense resampling
# ----------------------------------------------------------------------------------------------------------
def filter_tracks(
    tracks: pd.DataFrame,
    /,
    *,
    fps: float,
    method: Method = "dft",
    cutoff_hz: float | None = 6.0,
    upsample: int = 100,
    max_gap_frames: int = 5,
    min_segment_frames: int = 10,
    order: int = 2,
    pad: Pad = "odd",
    markers: Sequence[str] | None = None,
    missing_ok: bool = False,
    adaptive: bool = False,
    shared_noise: bool = True,
    pair_midpoints: bool = True,
    source: str = "<array>",
) -> pd.DataFrame:
    """Gap-fill, segment, filter and Fourier-upsample every marker of a 2D tracks table.

    Per marker, runs of missing frames (absent rows or NaN ``u_px``/``v_px``) of at most ``max_gap_frames``
    frames are filled by PCHIP through the observed frames; every dense sample strictly inside such an
    interval is flagged ``filled``. Longer gaps split the track into segments (numbered 0, 1, ... in time
    order among the kept ones) that are filtered independently, and no sample is written inside the gap.
    Segments spanning fewer than ``min_segment_frames`` frames are dropped and reported in
    ``result.attrs["warnings"]``.

    Parameters
    ----------
    tracks : DataFrame
        2D tracks table (``frame`` int, ``marker`` str, ``u_px``, ``v_px``; optional bool
        :data:`PAIR_MIDPOINT`, see ``pair_midpoints``; other columns ignored).
    fps : float
        Camera frame rate in Hz.
    method : {"dft", "butterworth", "spline", "none"}, default "dft"
        Filter (see :func:`filter_track`).
    cutoff_hz : float or None, default 6.0
        Cut-off in Hz (see :func:`resolve_cutoff_hz` for the harmonic rule).
    upsample : int, default 100
        New samples between frames; ``sample = frame (upsample + 1) + j``.
    max_gap_frames : int, default 5
        Longest gap (missing frames) that is filled.
    min_segment_frames : int, default 10
        Shortest segment (frames from first to last observation) that is kept.
    order : int, default 2
        Butterworth order.
    pad : {"odd", "mirror"}, default "odd"
        Extension used by the DFT steps.
    markers : sequence of str, optional
        Markers to process, in output order; default: order of first appearance in ``tracks``.
    adaptive : bool, default False
        Per marker segment, the cut-off is :func:`adaptive_cutoff_hz` of the gap-filled segment with
        ``min_hz=cutoff_hz``: raised where the data show movement content above ``cutoff_hz`` and little
        noise, never lowered (methods ``"dft"`` and ``"butterworth"``; a Butterworth cut-off at the Nyquist
        frequency means no low-pass). The cut-offs used are in ``attrs["cutoffs_hz"]``.
    shared_noise : bool, default True
        With ``adaptive``: the noise of a segment without filled frames is taken as at most twice
        (:data:`_SHARED_NOISE_RATIO`) the video's noise level, the smallest :func:`noise_variance_px2` of
        every marker's longest run of consecutive frames (``attrs["noise_px"]``, its square root; None when
        no run is long enough, and for variable-frame-rate tables). Each marker's own noise band also holds
        its movement: a foot filmed at 25-30 Hz moves fast up to the Nyquist frequency, and its own
        estimate took that for noise and kept the cut-off near 7 Hz where the digitiser's noise allowed
        12. The factor 2 leaves room for markers digitised with more noise than the smoothest one (at
        100 Hz, where the noise band holds no movement, a bound of 1x put one ankle at 23 Hz instead of
        9.5 and raised the walk's 3D RMSE 0.255 -> 0.271 mm; 2x: 0.260). A segment with filled frames keeps
        its own estimate: the gap's interpolation is not white noise of the video's level (letting it
        through was measured worse: 3D RMSE 0.41 -> 1.36 mm on a 3-camera walk at 640x480 whose ankle and
        heel merge in one view). Measured on 22 rendered walks (library chain, 3D RMSE of all markers
        against the truth, own estimate -> shared): the OpenSim walk 1.49-1.77 -> 1.02-1.11 mm at 25 Hz
        (toe 3.2 -> 1.5 mm) and 1.24 -> 0.75 mm at 30 Hz; the model walk at 640x480 0.19 -> 0.16, at
        960x720 0.19 -> 0.15, with 4 cameras 0.22 -> 0.18; no study worse by more than 2 % (at 100 Hz
        0.255 -> 0.260 mm).
    pair_midpoints : bool, default True
        Rows with :data:`PAIR_MIDPOINT` True (the digitiser's stand-ins: the midpoint of two foot markers
        merged in one blob, or whose labels it could not tell, :func:`kinesync.digitise.digitise_markers`) are
        used only for a marker whose own rows give no segment of ``min_segment_frames``: a camera that sees
        ankle and heel on one line of sight for most of a walk. They are then filtered with its own rows, and
        the samples at them flagged ``filled`` (they are up to half the pair's separation off: the
        reconstruction prefers other cameras' measurements, see
        :func:`kinesync.reconstruct.reconstruct_trial`), and ``attrs["warnings"]`` says so. Otherwise (and
        always with False, with ``missing_ok``, or for variable-frame-rate tables) they are ignored: with
        ``missing_ok`` the marker is left out of this camera, and the rig's other cameras reconstruct it (with
        the stand-ins, 3-camera walks got worse: 0.14 -> 0.31 mm, 8 more points where only one other camera
        measured). Measured on a rendered walk of a recorded child's gait whose right camera saw ankle and
        heel apart in 10 of 81 frames (the trial stopped with ``TrackError`` before): ankle and heel 2.1-2.2
        mm RMSE (true cameras and offset, ``fill_weight`` 0.02; 2.6-2.7 mm at 1; the other markers 0.2 mm).
        Used wherever a pair merges (not only as this last resort) they made walks worse that were tracked
        without them (a recorded walk 0.31 -> 1.36 mm: 10 more points, about 6 mm off). Also with True (not
        for variable-frame-rate tables, with or without ``missing_ok``): a stand-in pair inside a short gap
        of both markers' own rows replaces their PCHIP fills there by fills that keep the measured midpoint
        (:func:`pair_gap_fill`), flagged ``filled`` like the fills. Workflow on 31 rendered studies (the
        benchmark sweep and 16 others; 3D RMSE of the walks against the truth): a recorded gait whose right
        camera saw ankle and heel merge in the swing 1.10 -> 0.43 and 0.65 -> 0.49 mm, the sweep's fast
        walk 1.69 -> 1.32 mm, two 3-camera walks 0.33 -> 0.30 and 0.69 -> 0.66 mm; 7 walks within +-0.01
        mm; one 3-camera walk 0.39 -> 0.42 mm (one ankle point 2.9 mm off, from a frontal camera whose
        ankle and heel labels the sync swaps; not traced further); the other 48 of 61 walks and every rod
        unchanged.
    missing_ok : bool, default False
        A marker without observations or without a segment of ``min_segment_frames`` is left out of the
        result (reported in ``attrs["warnings"]``) instead of raising ``TrackError``: for a camera of a rig of
        three or more, where the other cameras can still reconstruct it. Without any usable marker it raises.
    source : str
        Name of the tracks file for error messages.

    Returns
    -------
    DataFrame
        Columns :data:`FILTERED_COLUMNS`, sorted by (marker order, sample); ``time_s = frame / fps`` is the
        camera clock. ``attrs["cutoffs_hz"]`` holds the cut-off of every kept segment per marker (None for
        methods without one). ``attrs["warnings"]`` lists dropped segments (and markers left out,
        ``missing_ok``);
        ``attrs["resampled"]`` is True when the input times were non-uniform and every segment was resampled
        onto the uniform grid (module docstring).

    Raises
    ------
    TrackError
        A required column is missing, frames are not integers, a marker has duplicate frames, or a marker
        (of ``markers``, or any marker in the table) has no segment of at least ``min_segment_frames`` frames
        (with ``missing_ok``: no marker has one).
    VideoError
        Non-uniform ``time_s`` that is not finite or does not increase with ``frame`` (names ``source``).

    Notes
    -----
    The input ``time_s`` is used only when it departs from ``frame / fps`` (variable frame rate, see the
    module docstring); otherwise times are recomputed as ``frame / fps`` and the result is exactly that of a
    table without ``time_s``. With ``method="spline"`` SciPy's GCV costs about 1.4 ms per sample and
    coordinate (about 1 s for 300 frames, both coordinates).
    """
    missing_cols = {"frame", "marker", "u_px", "v_px"} - set(tracks.columns)
    if missing_cols:
        raise TrackError(f"{source}: tracks table lacks column(s) {sorted(missing_cols)}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    up = _check_upsample(upsample) + 1
    seen = (tracks["u_px"].notna() & tracks["v_px"].notna()).to_numpy()
    obs = tracks.loc[seen, ["frame", "marker", "u_px", "v_px"]]
    if PAIR_MIDPOINT in tracks.columns:
        obs = obs.assign(**{PAIR_MIDPOINT: tracks[PAIR_MIDPOINT].to_numpy(dtype=bool)[seen]})
    else:
        obs = obs.assign(**{PAIR_MIDPOINT: np.zeros(int(seen.sum()), bool)})
    frame_values = obs["frame"].to_numpy(dtype=float)
    if np.any(frame_values != np.round(frame_values)):
        raise TrackError(f"{source}: column 'frame' holds non-integer frame indices")
    vfr = False
    if "time_s" in tracks.columns:
        obs_t = tracks["time_s"].to_numpy(dtype=float)[seen]
        with np.errstate(invalid="ignore"):  # NaN time_s alone does not make a table non-uniform
            vfr = bool(np.any(np.abs(obs_t * fps - frame_values) > VFR_TOL_FRAMES))
        if vfr:
            if not np.all(np.isfinite(obs_t)):
                raise VideoError(f"{source}: column 'time_s' holds missing or infinite times")
            obs = obs.assign(time_s=obs_t)
    if markers is None:
        markers = list(pd.unique(tracks["marker"]))
    if len(markers) == 0:
        raise TrackError(f"{source}: tracks table has no markers")
    paired = np.zeros(len(obs), dtype=bool)
    if pair_midpoints and not vfr:
        obs, paired = pair_gap_fill(obs, max_gap_frames=max_gap_frames)
    obs = obs.assign(_paired=paired)
    groups = dict(tuple(obs.groupby("marker", sort=False)))
    warnings: list[str] = []
    parts: list[dict[str, np.ndarray]] = []
    cutoffs: dict[str, list[float | None]] = {}
    noise_var = None
    if adaptive and shared_noise and not vfr and method in ("dft", "butterworth") and cutoff_hz is not None:
        noise_var = _shared_noise_var(groups, markers, fps=fps, min_frames=max(min_segment_frames, 2))

    def marker_segments(marker: str, g: pd.DataFrame) -> tuple[list, list, list[str]]:
        """The filtered segments of one marker's rows ``g``, their cut-offs and warnings."""
        m_parts: list[dict[str, np.ndarray]] = []
        m_cutoffs: list[float | None] = []
        m_warnings: list[str] = []
        g = g.sort_values("frame", kind="stable")
        frames = g["frame"].to_numpy(dtype=np.int64)
        if np.any(np.diff(frames) == 0):
            dup = frames[1:][np.diff(frames) == 0][0]
            raise TrackError(f"{source}: marker {marker!r} has more than one row for frame {dup}")
        uv = g[["u_px", "v_px"]].to_numpy(dtype=float)
        approx = g[PAIR_MIDPOINT].to_numpy(dtype=bool)
        times_s = None
        if vfr:
            times_s = g["time_s"].to_numpy(dtype=float)
            back = np.flatnonzero(np.diff(times_s) <= 0.0)
            if back.size:
                i = int(back[0]) + 1
                raise VideoError(
                    f"{source}: marker {marker!r}: time_s does not increase at frame {frames[i]} "
                    f"({times_s[i]:.6f} s after {times_s[i - 1]:.6f} s at frame {frames[i - 1]}); the "
                    "video's timestamps go backwards or repeat"
                )
        cuts = np.flatnonzero(np.diff(frames) - 1 > max_gap_frames) + 1
        edges = np.concatenate([[0], cuts, [len(frames)]])
        segment = 0
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            f_obs, uv_obs = frames[a:b], uv[a:b]
            n_full = int(f_obs[-1] - f_obs[0] + 1)
            if n_full < min_segment_frames:
                m_warnings.append(
                    f"{source}: marker {marker!r} frames {f_obs[0]}-{f_obs[-1]}: "
                    f"segment of {n_full} frame(s) "
                    f"is shorter than min_segment_frames={min_segment_frames}; dropped"
                )
                continue
            if times_s is not None:
                f_obs, uv_obs, gap_obs = _resample_uniform(f_obs, times_s[a:b], uv_obs, fps=fps)
                if f_obs.size < max(min_segment_frames, 1):
                    m_warnings.append(
                        f"{source}: marker {marker!r} frames {frames[a]}-{frames[b - 1]}: "
                        f"segment of {f_obs.size} uniform frame(s) "
                        f"is shorter than min_segment_frames={min_segment_frames}; dropped"
                    )
                    continue
            else:
                gap_obs = None
            part, used_hz = _filter_segment(
                f_obs,
                uv_obs,
                marker=marker,
                segment=segment,
                fps=fps,
                method=method,
                cutoff_hz=cutoff_hz,
                up=up,
                order=order,
                pad=pad,
                gap=gap_obs,
                adaptive=adaptive,
                noise_var_px2=noise_var,
                approx=None if times_s is not None else approx[a:b],
            )
            m_parts.append(part)
            m_cutoffs.append(used_hz)
            segment += 1
        return m_parts, m_cutoffs, m_warnings

    for marker in markers:
        g = groups.get(marker)
        own = None if g is None else g[~g[PAIR_MIDPOINT].to_numpy(dtype=bool) | g["_paired"].to_numpy()]
        m_parts: list[dict[str, np.ndarray]] = []
        m_cutoffs: list[float | None] = []
        m_warnings: list[str] = []
        if own is not None and not own.empty:
            m_parts, m_cutoffs, m_warnings = marker_segments(marker, own)
        if not m_parts and pair_midpoints and not (missing_ok or vfr) and g is not None and len(g) > len(own):
            # its own rows leave the marker without a track: the pair's midpoint stands in where it merged
            r_parts, r_cutoffs, r_warnings = marker_segments(marker, g)
            if r_parts:
                n_in = int(sum(int(np.count_nonzero(p["filled"])) for p in r_parts))
                m_parts, m_cutoffs = r_parts, r_cutoffs
                m_warnings = r_warnings + [
                    f"{source}: marker {marker!r}: its own rows give no segment of at least "
                    f"{min_segment_frames} frames; tracked through the {len(g) - len(own)} frame(s) where it "
                    "merged with (or was not told from) another foot marker by the pair's midpoint, up to "
                    f"half their separation off ({n_in} samples flagged filled)"
                ]
        warnings.extend(m_warnings)
        if own is None or (own.empty and not m_parts):
            if missing_ok:
                warnings.append(f"{source}: marker {marker!r} has no observations; left out")
                continue
            raise TrackError(f"{source}: marker {marker!r} has no observations")
        if m_parts:
            parts.extend(m_parts)
            cutoffs[marker] = m_cutoffs
        else:
            message = (
                f"{source}: marker {marker!r} has no segment of at least {min_segment_frames} frames "
                f"(gaps longer than {max_gap_frames} frames split the track)"
            )
            if not missing_ok:
                raise TrackError(message)
            warnings.append(f"{message}; left out")
    if not parts:
        raise TrackError(f"{source}: no marker has a segment of at least {min_segment_frames} frames")
    cols = {c: np.concatenate([p[c] for p in parts]) for c in FILTERED_COLUMNS}
    out = pd.DataFrame(cols, columns=list(FILTERED_COLUMNS))
    out.attrs["warnings"] = warnings
    out.attrs["cutoffs_hz"] = cutoffs
    out.attrs["noise_px"] = None if noise_var is None else float(np.sqrt(noise_var))
    if vfr:
        out.attrs["resampled"] = True
    return out


def pair_gap_fill(obs: pd.DataFrame, /, *, max_gap_frames: int) -> tuple[pd.DataFrame, np.ndarray]:
    """Gap fills of two merged (or untold) foot markers that keep the pair's measured midpoint.

    Where two markers A and B have stand-in rows (:data:`PAIR_MIDPOINT`) at the same frame f and the same
    position s (the merged blob's centroid, or the mean of two blobs whose labels could not be told:
    :func:`kinesync.digitise.digitise_markers`), and f lies inside a gap of at most ``max_gap_frames``
    missing frames of both markers' own rows, the two rows are replaced by ``s + d / 2`` and ``s - d / 2``,
    with ``d = A(f) - B(f)`` from the PCHIP gap fills of the markers' own rows. So the pair's common motion
    is measured, and only its separation is interpolated: in a swing the foot moves several px per frame
    while the separation of its markers changes slowly, and a fill that misses the motion by a fraction of
    a px moves the point by several mm (a px is ~19 mm at 320 px width from 4.5 m).

    The blob may instead be one marker's, the other hidden (the digitiser's flux test took two such single
    blobs for merged pairs in the benchmark sweep, where the correction would have put both markers 1.6 px
    off). The rows are left as they are when s fits one marker's fill much better than the midpoint:
    ``(|s - mid|^2 - min(|s - A(f)|, |s - B(f)|)^2) / (2 sigma^2) >= 3`` (odds of ~20:1 against the
    merged pair), with ``sigma`` the fills' uncertainty: twice the spread of the interpolants (the root
    mean square, over A and B, of the larger difference between PCHIP and a cubic or an Akima spline
    through up to 4 own frames on each side; the spread was 1.5-3x smaller than the fills' errors in
    rendered walks and in synthetic swings), and 0.1 px for the centroids, in quadrature. On 31 rendered
    studies (about 40 pairs in gaps) the two single blobs scored 122 and 130 with the spread taken once
    (as much with it taken twice: their fills agree to 0.01 px), every merged or untold pair at most 2.2.
    A gap with fewer than 2 own frames on either side is left as it is.

    The replaced rows stay flagged as stand-ins (their samples ``filled``); :func:`filter_tracks` uses them
    as the markers' own.

    Parameters
    ----------
    obs : DataFrame
        Found rows of a tracks table: ``frame`` int, ``marker``, ``u_px``, ``v_px`` (finite) and bool
        :data:`PAIR_MIDPOINT`.
    max_gap_frames : int
        Longest gap (missing frames) of a marker's own rows that is filled (as in :func:`filter_tracks`).

    Returns
    -------
    obs : DataFrame
        The rows, with ``u_px``, ``v_px`` of the replaced stand-ins changed (a copy when any is).
    paired : ndarray of bool, shape (len(obs),)
        True at the replaced rows.
    """
    from scipy.interpolate import Akima1DInterpolator, CubicSpline, PchipInterpolator

    paired = np.zeros(len(obs), dtype=bool)
    stand = obs[PAIR_MIDPOINT].to_numpy(dtype=bool)
    if not stand.any():
        return obs, paired
    frame = obs["frame"].to_numpy(dtype=np.int64)
    marker = obs["marker"].to_numpy(dtype=object)
    uv = obs[["u_px", "v_px"]].to_numpy(dtype=float)
    own: dict[object, tuple[np.ndarray, np.ndarray] | None] = {}

    def fill_at(m: object, f: int) -> tuple[np.ndarray, float] | None:
        """Marker m's PCHIP fill (2,) px at frame f and its interpolants' spread^2 px^2, None unless f lies
        in a fillable gap of its own rows with 2 own frames on each side."""
        if m not in own:
            sel = np.flatnonzero((marker == m) & ~stand)
            order = sel[np.argsort(frame[sel], kind="stable")]
            fr = frame[order]
            ok = fr.size >= 2 and bool(np.all(np.diff(fr) > 0))  # duplicates: filter_tracks raises later
            own[m] = (fr, uv[order]) if ok else None
        if own[m] is None:
            return None
        fr, xy = own[m]
        k = int(np.searchsorted(fr, f))
        if k < _PAIR_MIN_SIDE_FRAMES or k > fr.size - _PAIR_MIN_SIDE_FRAMES or fr[k] == f:
            return None
        if fr[k] - fr[k - 1] - 1 > max_gap_frames:
            return None
        win = slice(max(k - _PAIR_SIDE_FRAMES, 0), k + _PAIR_SIDE_FRAMES)
        x, y, t = fr[win].astype(float), xy[win], float(f)
        fill = PchipInterpolator(x, y, axis=0)(t)
        spread = max(
            float(np.sum((CubicSpline(x, y, axis=0)(t) - fill) ** 2)),
            float(np.sum((Akima1DInterpolator(x, y, axis=0)(t) - fill) ** 2)),
        )
        return fill, spread

    rows = np.flatnonzero(stand)
    key = pd.DataFrame({"frame": frame[rows], "u": uv[rows, 0], "v": uv[rows, 1]})
    out_uv = uv.copy()
    for idx in key.groupby(["frame", "u", "v"], sort=False).indices.values():
        if len(idx) != 2:
            continue
        ia, ib = rows[idx]
        if marker[ia] == marker[ib]:
            continue
        f = int(frame[ia])
        a, b = fill_at(marker[ia], f), fill_at(marker[ib], f)
        if a is None or b is None:
            continue
        (fa, spread_a), (fb, spread_b) = a, b
        sigma2 = _PAIR_SPREAD_FACTOR**2 * 0.5 * (spread_a + spread_b) + _PAIR_CENTROID_PX**2
        s = uv[ia]
        single2 = min(math.dist(s, fa), math.dist(s, fb)) ** 2
        if (math.dist(s, 0.5 * (fa + fb)) ** 2 - single2) / (2.0 * sigma2) >= _PAIR_SINGLE_LOG_ODDS:
            continue  # the blob of one marker alone (the other hidden)
        half = 0.5 * (fa - fb)
        out_uv[ia] = s + half
        out_uv[ib] = s - half
        paired[[ia, ib]] = True
    if not paired.any():
        return obs, paired
    return obs.assign(u_px=out_uv[:, 0], v_px=out_uv[:, 1]), paired


def _shared_noise_var(
    groups: dict[str, pd.DataFrame], markers: Sequence[str], *, fps: float, min_frames: int
) -> float | None:
    """A video's noise level (px^2 per sample and coordinate): the smallest :func:`noise_variance_px2` of
    every marker's longest run of consecutive frames (at least ``min_frames``); None if none tells."""
    found = []
    for marker in markers:
        g = groups.get(marker)
        if g is None or len(g) < min_frames:
            continue
        g = g[~g[PAIR_MIDPOINT].to_numpy(dtype=bool)].sort_values("frame", kind="stable")
        frames = g["frame"].to_numpy(dtype=np.int64)
        if frames.size < min_frames:
            continue
        edges = np.concatenate([[0], np.flatnonzero(np.diff(frames) != 1) + 1, [frames.size]])
        k = int(np.argmax(np.diff(edges)))
        a, b = int(edges[k]), int(edges[k + 1])
        if b - a < min_frames:
            continue
        var = noise_variance_px2(g[["u_px", "v_px"]].to_numpy(dtype=float)[a:b], fps=fps)
        if var is not None:
            found.append(var)
    return min(found) if found else None


def _resample_uniform(
    frames: np.ndarray, times_s: np.ndarray, uv: np.ndarray, *, fps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample one segment observed at irregular times onto the uniform grid ``k / fps`` (PCHIP on time).

    Parameters
    ----------
    frames : ndarray, shape (n,)
        Frame indices of the observations (increasing).
    times_s : ndarray, shape (n,)
        Their container times, s (increasing).
    uv : ndarray, shape (n, 2)
        Observed positions, px.
    fps : float
        Nominal rate of the uniform grid, Hz.

    Returns
    -------
    grid_frames : ndarray, shape (G,) int64
        Every ``k`` with ``k / fps`` in ``[times_s[0], times_s[-1]]`` (1e-9 frame slack).
    uv_grid : ndarray, shape (G, 2)
        Positions interpolated at ``k / fps``, px.
    gap : ndarray, shape (G,) bool
        Grid frame lies strictly inside an interval between two observations more than one frame apart.
    """
    pos = times_s * fps
    k0, k1 = int(np.ceil(pos[0] - 1e-9)), int(np.floor(pos[-1] + 1e-9))
    grid = np.arange(k0, k1 + 1, dtype=np.int64)
    if grid.size == 0:
        return grid, np.zeros((0, 2)), np.zeros(0, dtype=bool)
    if times_s.size == 1:
        return grid, np.repeat(uv[:1], grid.size, axis=0), np.zeros(grid.size, dtype=bool)
    tq = np.clip(grid / fps, times_s[0], times_s[-1])
    from scipy.interpolate import PchipInterpolator

    uv_grid = PchipInterpolator(times_s, uv, axis=0)(tq)
    interval = np.clip(np.searchsorted(times_s, tq, side="right") - 1, 0, times_s.size - 2)
    wide = np.diff(frames) > 1
    inside = (tq > times_s[interval]) & (tq < times_s[interval + 1])
    return grid, uv_grid, wide[interval] & inside


def _filter_segment(
    f_obs: np.ndarray,
    uv_obs: np.ndarray,
    *,
    marker: str,
    segment: int,
    fps: float,
    method: Method,
    cutoff_hz: float | None,
    up: int,
    order: int,
    pad: Pad,
    gap: np.ndarray | None = None,
    adaptive: bool = False,
    noise_var_px2: float | None = None,
    approx: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], float | None]:
    """Fill short gaps of one segment, filter it and build its rows (dict of column arrays) and its cut-off.

    ``adaptive``: the cut-off is :func:`adaptive_cutoff_hz` of the gap-filled segment, at least ``cutoff_hz``,
    with the video's noise level ``noise_var_px2`` as a bound when the segment has no filled frame.

    ``gap`` (resampled variable-frame-rate segments, every frame present): grid frames inside a gap of
    missing video frames, flagged ``filled`` like the samples around them.
    """
    f0 = int(f_obs[0])
    n_full = int(f_obs[-1]) - f0 + 1
    observed = np.zeros(n_full, dtype=bool)
    observed[f_obs - f0] = True
    if gap is not None:
        observed, raw = ~gap, uv_obs
    elif observed.all():
        raw = uv_obs
    else:
        from scipy.interpolate import PchipInterpolator

        raw = PchipInterpolator(f_obs.astype(float), uv_obs, axis=0)(np.arange(f0, f0 + n_full))
        raw[observed] = uv_obs
    stand_in = np.zeros(n_full, dtype=bool)  # frames whose value is a pair's midpoint, not a measurement
    if approx is not None and gap is None:
        stand_in[f_obs - f0] = approx
    if adaptive and method in ("dft", "butterworth") and cutoff_hz is not None:
        bound = None
        if noise_var_px2 is not None and gap is None and observed.all() and not stand_in.any():
            bound = _SHARED_NOISE_RATIO * noise_var_px2
        cutoff_hz = adaptive_cutoff_hz(raw, fps=fps, min_hz=cutoff_hz, noise_var_px2=bound)
        if method == "butterworth" and cutoff_hz >= 0.5 * fps:
            method = "none"  # no low-pass wanted (Butterworth needs a cut-off below Nyquist)
    _, smooth = filter_track(
        raw, fps=fps, method=method, cutoff_hz=cutoff_hz, upsample=up - 1, order=order, pad=pad
    )
    _, plain = fourier_upsample(raw, upsample=up - 1, pad=pad)
    j = np.arange(smooth.shape[0])
    k, rem = np.divmod(j, up)
    missing = ~observed | stand_in
    missing_next = np.append(missing[1:], False)
    filled = missing[k] | ((rem > 0) & missing_next[k])
    frame = f0 + j / up
    return {
        "sample": f0 * up + j,
        "frame": frame,
        "time_s": frame / fps,
        "marker": np.full(j.size, marker, dtype=object),
        "u_px": smooth[:, 0],
        "v_px": smooth[:, 1],
        "u_unfiltered_px": plain[:, 0],
        "v_unfiltered_px": plain[:, 1],
        "filled": filled,
        "segment": np.full(j.size, segment, dtype=np.int64),
    }, (cutoff_hz if method in ("dft", "butterworth") else None)


def sample_tracks(
    filtered: pd.DataFrame,
    times_s: np.ndarray,
    /,
    *,
    markers: Sequence[str],
    columns: Sequence[str] = ("u_px", "v_px"),
) -> np.ndarray:
    """Evaluate the dense filtered series at arbitrary camera-clock times (linear interpolation on the grid).

    With 101 samples per frame the interpolation error of a sinusoid of amplitude A and frequency f is at most
    ``A (2 pi f dt)^2 / 8`` with ``dt = 1 / (101 fps)``: 2.8e-5 A for 6 Hz at 25 fps, 7e-6 A at 50 fps.

    Parameters
    ----------
    filtered : DataFrame
        Filtered table (:func:`filter_tracks`): ``marker``, ``segment``, ``time_s`` and ``columns``.
    times_s : ndarray, shape (T,)
        Query times in s on this camera's clock (``frame / fps``), any order.
    markers : sequence of str, length M
        Markers, in output order; a marker absent from ``filtered`` gives NaN.
    columns : sequence of str, default ("u_px", "v_px")
        Columns to interpolate (e.g. the ``*_unfiltered_px`` pair).

    Returns
    -------
    ndarray, shape (T, M, len(columns))
        Values; NaN outside every segment of the marker (before, after, or inside a long gap).
    """
    t = np.asarray(times_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"times_s must be 1-D, got shape {t.shape}")
    cols = list(columns)
    out = np.full((t.size, len(markers), len(cols)), np.nan)
    groups = dict(tuple(filtered.groupby(["marker", "segment"], sort=False)))
    by_marker: dict[str, list[pd.DataFrame]] = {}
    for (m, _), g in groups.items():
        by_marker.setdefault(m, []).append(g)
    for mi, marker in enumerate(markers):
        for g in by_marker.get(marker, []):
            ts = g["time_s"].to_numpy(dtype=float)
            if ts.size > 1 and np.any(np.diff(ts) < 0):
                order = np.argsort(ts, kind="stable")
                g, ts = g.iloc[order], ts[order]
            tol = 1e-6 * (ts[1] - ts[0]) if ts.size > 1 else 1e-12
            inside = (t >= ts[0] - tol) & (t <= ts[-1] + tol)
            if not np.any(inside):
                continue
            vals = g[cols].to_numpy(dtype=float)
            for ci in range(len(cols)):
                out[inside, mi, ci] = np.interp(t[inside], ts, vals[:, ci])
    return out
