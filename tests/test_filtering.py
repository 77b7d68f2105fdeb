"""Tests of kinesync.filtering against analytic ground truth built here (and real gait data when present)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from realdata import REALDATA
from scipy import signal

from kinesync.errors import TrackError
from kinesync.filtering import (
    FILTERED_COLUMNS,
    adaptive_cutoff_hz,
    butterworth,
    dft_lowpass,
    filter_track,
    filter_tracks,
    fourier_upsample,
    gap_frames,
    noise_variance_px2,
    resolve_cutoff_hz,
    sample_tracks,
    smoothing_spline,
    stride_frequency_hz,
)

REAL_TRC = REALDATA / "derived" / "HC050A11_right6.trc"


# ----------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------
def nonperiodic(t_s: np.ndarray) -> np.ndarray:
    """Trend plus sinusoids at 1.13, 2.71 and 4.2 Hz (< 6 Hz), which are not harmonics of the record."""
    return (
        3.0
        + 40.0 * t_s
        + 5.0 * np.sin(2 * np.pi * 1.13 * t_s + 0.3)
        + 2.0 * np.cos(2 * np.pi * 2.71 * t_s + 1.0)
        + 1.0 * np.sin(2 * np.pi * 4.2 * t_s + 2.0)
    )


def gait_like(t_s: np.ndarray, f0: float, rng: np.random.Generator, noise: float = 0.5) -> np.ndarray:
    """Heel-like vertical coordinate: 5 harmonics of the stride frequency f0, a trend and noise."""
    harmonics = [(1, 30.0, 0.2), (2, 15.0, 1.0), (3, 6.0, 2.0), (4, 3.0, 0.5), (5, 1.5, 1.3)]
    y = sum(a * np.cos(2 * np.pi * h * f0 * t_s + p) for h, a, p in harmonics)
    return y + 10.0 * t_s + rng.normal(0.0, noise, t_s.size)


def tracks_table(frames_by_marker: dict[str, np.ndarray], fps: float, fn) -> pd.DataFrame:
    """A 2D tracks table; ``fn(marker, frames) -> (u, v)``; missing frames are absent rows."""
    rows = []
    for m, frames in frames_by_marker.items():
        u, v = fn(m, frames)
        rows.append(
            pd.DataFrame(
                {
                    "frame": frames.astype(np.int64),
                    "time_s": frames / fps,
                    "marker": m,
                    "u_px": u,
                    "v_px": v,
                    "quality": 1.0,
                    "area_px": 20.0,
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def read_trc(path: Path) -> tuple[np.ndarray, list[str]]:
    """(T, M, 3) mm and marker names of a plain OpenSim TRC file."""
    names = path.read_text().splitlines()[3].split("\t")[2::3]
    data = np.loadtxt(path, skiprows=5)
    return data[:, 2:].reshape(len(data), -1, 3), [n for n in names if n]


# ----------------------------------------------------------------------------------------------------------
# DFT low-pass and Fourier interpolation
# ----------------------------------------------------------------------------------------------------------
def test_dense_grid_shape_and_times():
    y = np.random.default_rng(0).normal(size=(37, 3))
    times, dense = dft_lowpass(y, fps=30.0, cutoff_hz=6.0, upsample=100)
    assert dense.shape == (36 * 101 + 1, 3)
    np.testing.assert_allclose(times[[0, 101, -1]], [0.0, 1.0, 36.0], atol=1e-12)
    np.testing.assert_allclose(np.diff(times), 1 / 101, atol=1e-12)
    # vectorised over columns: the same as column by column
    for k in range(3):
        np.testing.assert_allclose(dft_lowpass(y[:, k], fps=30.0, cutoff_hz=6.0)[1], dense[:, k], atol=1e-12)


@pytest.mark.parametrize("pad", ["odd", "mirror"])
def test_trend_plus_harmonics_come_back_exactly(pad):
    # "Fundamental": both paddings extend the record to period N = 2 (T - 1) frames, so harmonic k is k fps /
    # (2 (T - 1)) Hz. Odd padding (reflect-and-invert about the ends after removing the line through them)
    # represents line + sines exactly; mirror padding represents const + cosines (a line through the ends that
    # is horizontal needs even k). A harmonic above the cut-off is added and must vanish completely: a filter
    # that leaks (window, wrong bin frequencies, no detrend) fails the 1e-6 tolerance by orders of magnitude.
    fps, n_t = 50.0, 150
    fundamental_hz = fps / (2 * (n_t - 1))
    below = [1, 3, 8, 17]  # 17 * 0.168 Hz = 2.85 Hz < 6 Hz
    above = 46  # 7.72 Hz > 6 Hz (even, so the mirror case keeps a horizontal end line)
    t = np.arange(n_t, dtype=float)
    tt = np.arange((n_t - 1) * 11 + 1) / 11

    def truth(x, with_above):
        basis = np.sin if pad == "odd" else np.cos
        ks = below if pad == "odd" else [2, 4, 8, 18]
        y = 2.0 + (0.3 * x if pad == "odd" else 0.0)
        y = y + sum(4.0 / (i + 1) * basis(np.pi * k * x / (n_t - 1)) for i, k in enumerate(ks))
        return y + (3.0 * basis(np.pi * above * x / (n_t - 1)) if with_above else 0.0)

    assert above * fundamental_hz > 6.0 > max(below + [18]) * fundamental_hz
    times, out = dft_lowpass(truth(t, True), fps=fps, cutoff_hz=6.0, upsample=10, pad=pad)
    expected = truth(tt, False)
    assert np.max(np.abs(out - expected)) / np.ptp(expected) < 1e-6


def test_nonperiodic_record_end_error_and_naive_dft_rings():
    # A record that is band-limited (< 6 Hz) but not periodic in its length, with a trend. Measured maximal
    # errors (amplitudes 5 + 2 + 1, trend 40 px/s over 3 s): odd padding 0.24 at the ends and 0.042 in the
    # interior, mirror padding 0.81 at the ends, naive periodic DFT (no detrend, no padding) 44. Bounds: odd <
    # 0.3 at the ends (< 4 % of the oscillation amplitude), < 0.05 inside; odd must beat mirror by 2x (the
    # reason it is the default); the naive DFT must be > 10 (the step between the last and first sample rings
    # through the whole record).
    fps, n_t = 50.0, 150
    t_s = np.arange(n_t) / fps
    y = nonperiodic(t_s)
    errors = {}
    for pad in ("odd", "mirror"):
        times, out = dft_lowpass(y, fps=fps, cutoff_hz=6.0, upsample=100, pad=pad)
        err = np.abs(out - nonperiodic(times / fps))
        interior = (times > 0.5 * fps) & (times < n_t - 1 - 0.5 * fps)
        errors[pad] = (err.max(), err[interior].max())
    spec = np.fft.rfft(y)
    spec[np.fft.rfftfreq(n_t, 1 / fps) > 6.0] = 0
    naive = np.abs(np.fft.irfft(spec, n=n_t) - y).max()
    assert errors["odd"][0] < 0.3
    assert errors["odd"][1] < 0.05
    assert errors["odd"][0] < errors["mirror"][0] / 2
    assert naive > 10.0


def test_fourier_upsample_matches_analytic_values():
    # Band-limited with respect to the padded period: line + sines for odd padding. Fourier interpolation must
    # give the analytic values between the frames (1e-9 px), and reproduce every frame exactly for arbitrary
    # data.
    n_t = 64
    t = np.arange(n_t, dtype=float)

    def f(x):
        return (
            10.0
            - 0.2 * x
            + 3.0 * np.sin(np.pi * 5 * x / (n_t - 1))
            + 0.5 * np.sin(np.pi * 40 * x / (n_t - 1))
        )

    times, dense = fourier_upsample(f(t), upsample=100)
    assert np.max(np.abs(dense - f(times))) < 1e-9
    rnd = np.random.default_rng(3).normal(size=(n_t, 2))
    _, dense = fourier_upsample(rnd, upsample=100)
    np.testing.assert_allclose(dense[::101], rnd, atol=1e-12)
    # The Nyquist component is split between +N/2 and -N/2 on the fine grid: (-1)^k interpolates to cos(pi t)
    # with mirror padding (without the split it would come out twice as large between frames). T odd: equal
    # end values.
    times, dense = fourier_upsample((-1.0) ** np.arange(65), upsample=100, pad="mirror")
    assert np.max(np.abs(dense - np.cos(np.pi * times))) < 1e-9


def test_filter_track_methods_share_the_dense_grid():
    fps, n_t = 50.0, 120
    rng = np.random.default_rng(4)
    t_s = np.arange(n_t) / fps
    y = np.c_[nonperiodic(t_s), -nonperiodic(t_s)] + rng.normal(0, 0.3, (n_t, 2))
    ref_times = None
    for method in ("dft", "butterworth", "spline", "none"):
        times, dense = filter_track(y, fps=fps, method=method, cutoff_hz=6.0, upsample=20)
        assert dense.shape == ((n_t - 1) * 21 + 1, 2)
        ref_times = times if ref_times is None else ref_times
        np.testing.assert_allclose(times, ref_times)
        err = np.abs(dense - np.c_[nonperiodic(times / fps), -nonperiodic(times / fps)])
        if method == "none":
            np.testing.assert_allclose(dense[::21], y, atol=1e-12)
        else:  # every low-pass removes most of the 0.3 px noise away from the ends
            assert np.sqrt(np.mean(err[210:-210] ** 2)) < 0.2
    with pytest.raises(ValueError, match="method"):
        filter_track(y, fps=fps, method="median")


# ----------------------------------------------------------------------------------------------------------
# Butterworth and smoothing spline
# ----------------------------------------------------------------------------------------------------------
def _fit_sinusoid(t_s, y, f_hz):
    """Amplitude and phase (rad) of the f_hz component by least squares."""
    design = np.c_[np.cos(2 * np.pi * f_hz * t_s), np.sin(2 * np.pi * f_hz * t_s), np.ones_like(t_s)]
    a, b, _ = np.linalg.lstsq(design, y, rcond=None)[0]
    return np.hypot(a, b), np.arctan2(-b, a)


def test_butterworth_cutoff_correction_and_zero_lag():
    fps, fc = 100.0, 6.0
    t_s = np.arange(2000) / fps
    middle = slice(300, -300)
    # corrected double pass: -3 dB (1/sqrt 2) at the cut-off; uncorrected: -6 dB (1/2). Measured exact to
    # 1e-15; tolerance 1e-3, which the analog form of Winter's correction (no pre-warping, 0.7 % high here)
    # fails.
    x = np.cos(2 * np.pi * fc * t_s)
    amp, _ = _fit_sinusoid(t_s[middle], butterworth(x, fps=fps, cutoff_hz=fc)[middle], fc)
    assert amp == pytest.approx(2**-0.5, rel=1e-3)
    amp, _ = _fit_sinusoid(t_s[middle], butterworth(x, fps=fps, cutoff_hz=fc, correct=False)[middle], fc)
    assert amp == pytest.approx(0.5, rel=1e-3)
    # zero lag: a 2 Hz sinusoid keeps its phase (measured 4e-15 rad, bound 1e-3), while a single pass of the
    # same filter lags by 0.48 rad, so a causal implementation fails.
    x = np.cos(2 * np.pi * 2.0 * t_s + 0.7)
    _, phase = _fit_sinusoid(t_s[middle], butterworth(x, fps=fps, cutoff_hz=fc)[middle], 2.0)
    assert abs(phase - 0.7) < 1e-3
    sos = signal.butter(2, fc, fs=fps, output="sos")
    _, phase_causal = _fit_sinusoid(t_s[middle], signal.sosfilt(sos, x)[middle], 2.0)
    assert abs(phase_causal - 0.7) > 0.1
    # no end transient: the ends of a slow sinusoid plus trend stay within 1 % of its amplitude (0.029
    # measured; 0.46 without padding)
    y = 5.0 * np.sin(2 * np.pi * 1.1 * t_s[:300] + 0.4) + 30 * t_s[:300]
    assert np.max(np.abs(butterworth(y, fps=fps, cutoff_hz=fc) - y)) < 0.05
    with pytest.raises(ValueError, match="cutoff"):
        butterworth(y, fps=fps, cutoff_hz=60.0)


def test_smoothing_spline_gcv_beats_raw_data():
    rng = np.random.default_rng(5)
    fps, n_t = 100.0, 300
    t_s = np.arange(n_t) / fps
    truth = nonperiodic(t_s)
    noisy = truth + rng.normal(0, 1.0, n_t)
    fitted = smoothing_spline(noisy, fps=fps, times_s=t_s)
    # GCV must remove most of the unit noise: RMS error 0.34 measured (raw data 1.0; the 6 Hz DFT 0.37), bound
    # 0.45. lam=0 interpolates the noise (error 1.0), so a spline that ignores GCV fails.
    assert np.sqrt(np.mean((fitted - truth) ** 2)) < 0.45
    interp = smoothing_spline(noisy, fps=fps, lam=0.0, times_s=t_s)
    np.testing.assert_allclose(interp, noisy, atol=1e-6)
    splines = smoothing_spline(np.c_[noisy, 2 * noisy], fps=fps)
    assert len(splines) == 2
    np.testing.assert_allclose(splines[1](t_s), 2 * splines[0](t_s), rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------------------------------------
# Gait-cycle frequency and cut-off
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fps", [25.0, 50.0, 100.0])
@pytest.mark.parametrize("f0", [0.85, 1.1])
def test_stride_frequency_recovers_gait_like_signal(fps, f0):
    # 3 s record (about 3 strides), heel-like waveform with 5 harmonics, trend and noise. Measured errors <
    # 0.15 %; the acceptance bound is 1 %. A spectrum peak without refinement (bin 1/3 Hz) would be off by up
    # to 15 %.
    rng = np.random.default_rng(int(fps * 10 + f0 * 100))
    t_s = np.arange(int(3 * fps)) / fps
    heel = gait_like(t_s, f0, rng)
    pelvis = (
        8.0 * np.cos(2 * np.pi * 2 * f0 * t_s + 0.4)
        + np.cos(2 * np.pi * f0 * t_s)
        + rng.normal(0, 0.5, t_s.size)
    )
    assert stride_frequency_hz(heel, fps=fps) == pytest.approx(f0, rel=0.01)
    # pooled with a pelvis marker (which bobs twice per stride) the stride frequency still wins
    assert stride_frequency_hz(np.c_[heel, pelvis], fps=fps) == pytest.approx(f0, rel=0.01)
    # documented limitation: the pelvis alone gives the step frequency when it lies in the search range
    if 2 * f0 < 2.0:
        assert stride_frequency_hz(pelvis, fps=fps) == pytest.approx(2 * f0, rel=0.02)
    assert resolve_cutoff_hz(heel, fps=fps, mode="harmonic", harmonic=7) == pytest.approx(7 * f0, rel=0.01)


def test_resolve_cutoff_from_tracks_table_uses_the_lowest_markers():
    fps, f0 = 50.0, 0.93
    rng = np.random.default_rng(7)
    frames = np.arange(150)

    def fn(m, fr):
        t_s = fr / fps
        if m == "hip":  # high in the image (small v), bobs twice per stride
            return 100 + 500 * t_s, 300 + 8 * np.cos(2 * np.pi * 2 * f0 * t_s)
        return 100 + 500 * t_s, 700 - gait_like(t_s, f0, rng)  # feet: low in the image (large v)

    table = tracks_table({"hip": frames, "heel": frames, "toe": frames[5:]}, fps, fn)
    assert resolve_cutoff_hz(table, fps=fps, mode="harmonic") == pytest.approx(7 * f0, rel=0.01)
    assert resolve_cutoff_hz(table, fps=fps, mode="harmonic", markers=["hip"]) == pytest.approx(
        14 * f0, rel=0.02
    )
    assert resolve_cutoff_hz(table, fps=fps, mode="hz", value=6.0) == 6.0
    with pytest.raises(TrackError, match="trial7"):
        resolve_cutoff_hz(table[table.frame < 20], fps=fps, mode="harmonic", source="trial7")


def test_stride_frequency_uses_the_longest_gap_free_run():
    # NaN samples must not be dropped and the rest joined (that would shift the later samples in time)
    rng = np.random.default_rng(11)
    y = gait_like(np.arange(200) / 50.0, 0.9, rng)
    y[60:75] = np.nan  # joining the pieces would give 0.51 Hz here (measured); the longest run gives 0.9
    assert stride_frequency_hz(y, fps=50.0) == pytest.approx(0.9, rel=0.01)


def test_stride_frequency_rejects_aperiodic_data():
    noise = np.random.default_rng(8).normal(size=300)
    with pytest.raises(TrackError, match="periodic"):
        stride_frequency_hz(noise, fps=100.0)


# ----------------------------------------------------------------------------------------------------------
# Tables: gaps, segments, sampling
# ----------------------------------------------------------------------------------------------------------
def _smooth_uv(m, fr, fps=50.0):
    t_s = fr / fps
    return 320 + 150 * t_s + 6 * np.sin(2 * np.pi * 1.3 * t_s), 240 + 20 * np.cos(2 * np.pi * 0.9 * t_s + 0.5)


def test_short_gap_is_filled_and_flagged():
    fps, up = 50.0, 100
    frames = np.setdiff1d(np.arange(100), [40, 41, 42])  # a 3-frame gap
    table = tracks_table({"ankle": frames}, fps, _smooth_uv)
    out = filter_tracks(table, fps=fps, cutoff_hz=6.0, upsample=up, source="cam1.parquet")
    assert list(out.columns) == list(FILTERED_COLUMNS)
    assert (
        out["sample"].dtype == np.int64 and out["segment"].dtype == np.int64 and out["filled"].dtype == bool
    )
    assert len(out) == 99 * (up + 1) + 1 and (out["segment"] == 0).all()
    np.testing.assert_array_equal(out["sample"], np.arange(len(out)))
    np.testing.assert_allclose(out["frame"], out["sample"] / (up + 1))
    np.testing.assert_allclose(out["time_s"], out["frame"] / fps)
    # flagged exactly on the open interval between the observed frames 39 and 43
    inside = (out["frame"] > 39) & (out["frame"] < 43)
    np.testing.assert_array_equal(out["filled"], inside)
    # the PCHIP fill of a smooth track is close to the truth (0.1 px) and the filter keeps it there
    u_true, v_true = _smooth_uv("ankle", out["frame"].to_numpy(), fps)
    gap = inside.to_numpy()
    assert np.max(np.abs(out["u_unfiltered_px"].to_numpy()[gap] - u_true[gap])) < 0.1
    assert np.max(np.abs(out["v_px"].to_numpy()[gap] - v_true[gap])) < 0.1


def test_long_gap_splits_segments_without_leakage():
    fps, up = 50.0, 10
    frames = np.r_[np.arange(0, 60), np.arange(90, 160)]  # frames 60..89 missing: 30-frame gap
    short = np.r_[np.arange(0, 50), np.arange(80, 85)]  # second piece only 5 frames long

    def fn(m, fr):
        # a step of 100 px between the segments: any filtering across the gap would ring into both segments
        u = np.where(fr < 75, 100.0, 200.0)
        return u, np.full(fr.shape, 50.0)

    table = tracks_table({"heel": frames, "toe": short}, fps, fn)
    out = filter_tracks(table, fps=fps, cutoff_hz=6.0, upsample=up, min_segment_frames=10)
    heel = out[out.marker == "heel"]
    assert set(heel["segment"]) == {0, 1}
    assert not ((heel["frame"] > 59) & (heel["frame"] < 90)).any()  # no invented samples in the long gap
    assert (
        heel.loc[heel.segment == 0, "frame"].max() == 59 and heel.loc[heel.segment == 1, "frame"].min() == 90
    )
    np.testing.assert_allclose(heel.loc[heel.segment == 0, "u_px"], 100.0, atol=1e-9)
    np.testing.assert_allclose(heel.loc[heel.segment == 1, "u_px"], 200.0, atol=1e-9)
    assert not heel["filled"].any()
    toe = out[out.marker == "toe"]
    assert set(toe["segment"]) == {0} and toe["frame"].max() == 49
    assert any("'toe'" in w and "dropped" in w for w in out.attrs["warnings"])
    assert list(pd.unique(out["marker"])) == ["heel", "toe"]  # study (appearance) order, then sample
    assert (np.diff(heel["sample"]) > 0).all()


def test_marker_without_a_long_enough_segment_raises():
    fps = 50.0
    table = tracks_table({"heel": np.arange(40), "knee": np.arange(40)}, fps, _smooth_uv)
    table.loc[table.marker == "knee", ["u_px", "v_px"]] = np.nan
    with pytest.raises(TrackError, match=r"cam2\.parquet.*'knee'"):
        filter_tracks(table, fps=fps, source="cam2.parquet")
    with pytest.raises(TrackError, match="'elbow'"):
        filter_tracks(table, fps=fps, markers=["heel", "elbow"])
    out = filter_tracks(table, fps=fps, markers=["heel"], upsample=4)
    assert set(out.marker) == {"heel"}
    # missing_ok (a camera of a 3+ camera rig): the marker is left out, said in the warnings, the rest kept
    table = table[(table.marker != "knee") | (table.frame < 5)].assign(
        u_px=lambda d: d.u_px.fillna(100.0), v_px=lambda d: d.v_px.fillna(100.0)
    )  # the knee seen in frames 0-4 only
    kept = filter_tracks(table, fps=fps, markers=["heel", "knee", "elbow"], upsample=4, missing_ok=True)
    pd.testing.assert_frame_equal(kept, out)
    notes = " ".join(kept.attrs["warnings"])
    assert "'knee' has no segment" in notes and "'elbow' has no observations" in notes
    with pytest.raises(TrackError, match="no marker has a segment"):
        filter_tracks(table, fps=fps, markers=["knee"], missing_ok=True)


def test_pair_midpoints_stand_in_only_for_a_marker_its_own_rows_leave_without_a_track():
    """The ankle's own rows cover frames 0-5 and 44-49 (too short for a segment: the camera saw it merged
    with the heel in frames 6-43, where the digitiser wrote the pair's midpoint, 0.4 px off, as stand-in
    rows). With ``pair_midpoints`` they make its track, whose samples at them are flagged ``filled``, and the
    warnings say so; without, the marker raises as before. The heel, tracked by its own rows, ignores its
    stand-ins: the same output as without them."""
    fps, up = 50.0, 4
    own = np.r_[np.arange(0, 6), np.arange(44, 50)]
    merged = np.arange(6, 44)
    table = tracks_table({"ankle": own, "heel": np.arange(50)}, fps, _smooth_uv).assign(pair_midpoint=False)
    stand = tracks_table({"ankle": merged, "heel": merged}, fps, _smooth_uv)
    stand = stand.assign(u_px=stand.u_px + 0.4, pair_midpoint=True)
    with_stand = pd.concat([table, stand], ignore_index=True)
    out = filter_tracks(with_stand, fps=fps, upsample=up, source="cam2.parquet")
    ankle = out[out.marker == "ankle"]
    assert ankle.frame.min() == 0 and ankle.frame.max() == 49 and set(ankle.segment) == {0}
    at_stand = (ankle.frame >= 6) & (ankle.frame < 43)  # samples at a stand-in or interpolating from one
    assert ankle.filled[at_stand].all() and not ankle.filled[(ankle.frame < 5) | (ankle.frame > 44)].any()
    u_true, _ = _smooth_uv("ankle", ankle.frame.to_numpy(), fps)
    # the stand-ins' 0.4 px, with the Fourier interpolation's ringing at the steps onto them
    assert np.abs(ankle.u_unfiltered_px.to_numpy() - u_true)[at_stand.to_numpy()].max() < 0.5
    note = " ".join(out.attrs["warnings"])
    assert "'ankle'" in note and "38 frame(s)" in note and "midpoint" in note and "'heel'" not in note
    heel_alone = filter_tracks(table[table.marker == "heel"], fps=fps, upsample=up)
    pd.testing.assert_frame_equal(out[out.marker == "heel"].reset_index(drop=True), heel_alone)
    with pytest.raises(TrackError, match=r"cam2\.parquet.*'ankle' has no segment"):
        filter_tracks(with_stand, fps=fps, upsample=up, pair_midpoints=False, source="cam2.parquet")
    # only stand-ins (never seen apart): tracked by them too
    alone = filter_tracks(stand[stand.marker == "ankle"], fps=fps, upsample=up)
    assert alone.filled.all() and len(alone) == (len(merged) - 1) * (up + 1) + 1


def _swing_uv(m, fr, fps=25.0):
    """A foot's swing at 25 Hz: the foot moves 40 px along a half-cosine in frames 16-21 and rests
    before and after; the heel 2.5-3.5 px below and behind the ankle, their separation turning slowly."""
    x = np.clip((np.asarray(fr, dtype=float) - 16.0) / 5.0, 0.0, 1.0)
    step = 20.0 * (1.0 - np.cos(np.pi * x))
    u, v = 100.0 + step, 180.0 - 0.25 * step
    if m == "heel":
        u, v = u - 1.0 + 0.02 * fr, v + 2.5 + 0.03 * fr
    return u, v


def test_a_merged_pairs_gap_fill_keeps_the_measured_midpoint():
    """Ankle and heel merge in one blob in frames 16-17, as the foot takes off into a fast swing: the
    digitiser wrote the blob's centroid (the pair's midpoint) for both. PCHIP through their own rows alone
    misses the motion by > 1.5 px (at 320 px width ~30 mm in 3D); keeping the measured midpoint and
    interpolating only the slowly turning separation is within 0.05 px. Both samples stay flagged
    ``filled``. Not used: a blob at the ankle's own place at rest (the heel hidden: the fills agree on a
    blob of one marker), a stand-in whose partner has no fill there (its gap longer than
    ``max_gap_frames``), and any with ``pair_midpoints=False``."""
    fps, up = 25.0, 4
    own = np.setdiff1d(np.arange(45), [16, 17])
    table = tracks_table({"ankle": own, "heel": own}, fps, _swing_uv).assign(pair_midpoint=False)
    merged = np.array([16, 17])
    ua, va = _swing_uv("ankle", merged)
    uh, vh = _swing_uv("heel", merged)
    stand = tracks_table({"ankle": merged, "heel": merged}, fps, lambda m, fr: ((ua + uh) / 2, (va + vh) / 2))
    with_stand = pd.concat([table, stand.assign(pair_midpoint=True)], ignore_index=True)

    def error_px(out: pd.DataFrame, marker: str) -> np.ndarray:
        at = out[(out.marker == marker) & out.frame.isin(merged.astype(float))]
        u, v = _swing_uv(marker, at.frame.to_numpy())
        return np.hypot(at.u_unfiltered_px.to_numpy() - u, at.v_unfiltered_px.to_numpy() - v)

    kw = dict(fps=fps, method="none", upsample=up)
    new = filter_tracks(with_stand, **kw)
    old = filter_tracks(with_stand, pair_midpoints=False, **kw)
    for marker in ("ankle", "heel"):
        assert error_px(new, marker).max() < 0.05
        assert error_px(old, marker).min() > 1.5
        at = new[(new.marker == marker) & new.frame.isin(merged.astype(float))]
        assert at.filled.all() and len(at) == 2
    pd.testing.assert_frame_equal(old, filter_tracks(table, **kw))
    # at rest (frames 30-31), a blob at the ankle's own place (the heel hidden, taken for a merged pair):
    # the fills agree to < 0.01 px on the blob being the ankle's alone, and the stand-ins are unused
    rest = np.array([30, 31])
    still = table[~table.frame.isin(rest)]
    ankle_blob = tracks_table({"ankle": rest, "heel": rest}, fps, lambda m, fr: _swing_uv("ankle", fr))
    single = pd.concat([still, ankle_blob.assign(pair_midpoint=True)], ignore_index=True)
    pd.testing.assert_frame_equal(filter_tracks(single, **kw), filter_tracks(still, **kw))
    # the heel lost in frames 14-25 (12 frames, a segment break): the ankle's stand-ins are not used
    heel_lost = with_stand[
        ~((with_stand.marker == "heel") & ~with_stand.pair_midpoint & with_stand.frame.between(14, 25))
    ]
    lost = filter_tracks(heel_lost, **kw)
    pd.testing.assert_frame_equal(
        lost[lost.marker == "ankle"].reset_index(drop=True),
        filter_tracks(table[table.marker == "ankle"], **kw),
    )


def test_filter_tracks_methods_and_unfiltered_columns():
    fps = 50.0
    table = tracks_table({"heel": np.arange(80)}, fps, _smooth_uv)
    dft = filter_tracks(table, fps=fps, method="dft", upsample=5)
    plain = filter_tracks(table, fps=fps, method="none", upsample=5)
    np.testing.assert_allclose(plain["u_px"], plain["u_unfiltered_px"])
    np.testing.assert_allclose(dft["u_unfiltered_px"], plain["u_unfiltered_px"])
    np.testing.assert_allclose(dft.loc[::6, "u_unfiltered_px"], table["u_px"], atol=1e-9)
    for method in ("butterworth", "spline"):
        out = filter_tracks(table, fps=fps, method=method, upsample=5)
        np.testing.assert_array_equal(out["sample"], dft["sample"])
        np.testing.assert_allclose(out["v_px"], dft["v_px"], atol=0.2)


def test_sample_tracks_accuracy_and_nan_outside_segments():
    # Linear interpolation on the 101-per-frame grid: error bound A (2 pi f dt)^2 / 8, dt = 1 / (101 fps). For
    # the 5.77 Hz, 40 px component at 25 fps: 1.03e-3 px (2.6e-5 of A; measured 1.03e-3 at the worst of 1000
    # random times). Compared with the analytic band-limited values, which dft_lowpass reproduces to 1e-9;
    # linear interpolation between frames (no upsampling) would be off by up to 10 px.
    fps, up, n_t = 25.0, 100, 100
    frames = np.r_[np.arange(0, 40), np.arange(60, n_t)]

    def truth(fr):
        x = np.asarray(fr, dtype=float)
        seg_start, seg_len = np.where(x < 50, 0, 60), np.where(x < 50, 39, n_t - 1 - 60)
        s = x - seg_start  # each segment holds harmonics of its own padded period (exact under odd padding)
        return 5.0 + 0.5 * x + 40.0 * np.sin(np.pi * 18 * s / seg_len), 100 + 10 * np.sin(
            np.pi * 3 * s / seg_len
        )

    assert 18 * fps / (2 * 39) < 6.0  # the fast component is below the cut-off
    table = tracks_table({"ankle": frames}, fps, lambda m, fr: truth(fr))
    out = filter_tracks(table, fps=fps, cutoff_hz=6.0, upsample=up)
    rng = np.random.default_rng(9)
    t_query = np.sort(np.r_[rng.uniform(0, 39, 500), rng.uniform(60, n_t - 1, 500)]) / fps
    got = sample_tracks(out, t_query, markers=["ankle", "missing"])
    assert got.shape == (1000, 2, 2)
    u_true, v_true = truth(t_query * fps)
    f_fast = 18 * fps / (2 * 39)
    bound = 1.01 * 40.0 * (2 * np.pi * f_fast / (101 * fps)) ** 2 / 8 + 1e-8
    assert np.max(np.abs(got[:, 0, 0] - u_true)) < bound
    assert np.max(np.abs(got[:, 0, 1] - v_true)) < bound
    assert np.isnan(got[:, 1]).all()
    # NaN in the long gap and outside the record; exact frame times at the segment ends are inside
    edge = sample_tracks(out, np.array([-0.01, 39, 45, 60, 99, 99.5]) / fps, markers=["ankle"])[:, 0, 0]
    np.testing.assert_array_equal(np.isnan(edge), [True, False, True, False, False, True])
    unfilt = sample_tracks(out, t_query, markers=["ankle"], columns=["u_unfiltered_px"])
    assert np.max(np.abs(unfilt[:, 0, 0] - u_true)) < bound


# ----------------------------------------------------------------------------------------------------------
# Real gait data (biomechZoo HC050A11, Vicon 100 Hz, already smooth): skipped when absent
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_right_side():
    if not REAL_TRC.exists():
        pytest.skip(f"real data not found: {REAL_TRC}")
    return read_trc(REAL_TRC)


def test_real_gait_odd_padding_beats_mirror_at_the_ends(real_right_side):
    # The data are smooth (filtered in Nexus) and non-periodic, with a large forward trend. Filtering the
    # clean forward (Y) and vertical (Z) coordinates at 10 Hz must leave them unchanged; the worst error in
    # the first and last 10 frames, over the 6 markers, was 0.26 mm with odd padding and 12 mm with mirror
    # padding (the mirror forces a flat end on a moving marker). Bounds: odd < 1 mm, and mirror at least 5x
    # worse.
    xyz, names = real_right_side
    fps = 100.0
    clean = xyz[:, :, 1:].reshape(len(xyz), -1)
    ends = np.r_[0:10, len(xyz) - 10 : len(xyz)]
    worst = {}
    for pad in ("odd", "mirror"):
        _, out = dft_lowpass(clean, fps=fps, cutoff_hz=10.0, upsample=0, pad=pad)
        worst[pad] = np.max(np.abs(out - clean)[ends])
    assert worst["odd"] < 1.0
    assert worst["mirror"] > 5 * worst["odd"]
    # with 2 mm of added noise the 10 Hz filter removes more than half of it (RMS 0.9 mm measured)
    rng = np.random.default_rng(10)
    _, out = dft_lowpass(clean + rng.normal(0, 2.0, clean.shape), fps=fps, cutoff_hz=10.0, upsample=0)
    assert np.sqrt(np.mean((out - clean) ** 2)) < 1.0


def test_real_gait_stride_frequency(real_right_side):
    # Truth from the data themselves: right heel contacts where the heel's forward speed falls below 1 m/s (3
    # contacts, 2 strides of 1.01 and 1.05 s: 0.967 Hz). The lag correlation of the heel, ankle and toe
    # vertical coordinates gave 0.968 to 0.972 Hz; bound 1.5 % because the two strides differ by 4 %. The
    # pelvis (RASI) alone gives the step frequency (1.97 Hz); pooled with the heel it does not disturb the
    # estimate.
    xyz, names = real_right_side
    fps = 100.0
    idx = {n: i for i, n in enumerate(names)}
    heel_speed = np.gradient(xyz[:, idx["RHEE"], 1]) * fps
    i = np.flatnonzero((heel_speed[:-1] >= 1000) & (heel_speed[1:] < 1000))
    contacts = i + (heel_speed[i] - 1000) / (heel_speed[i] - heel_speed[i + 1])
    assert len(contacts) == 3
    f_true = fps / np.mean(np.diff(contacts))
    for markers in (["RHEE"], ["RANK"], ["RHEE", "RANK", "RTOE"], ["RASI", "RHEE"]):
        vertical = xyz[:, [idx[m] for m in markers], 2]
        assert stride_frequency_hz(vertical, fps=fps) == pytest.approx(f_true, rel=0.015), markers
    assert stride_frequency_hz(xyz[:, idx["RASI"], 2], fps=fps) == pytest.approx(2 * f_true, rel=0.03)


def test_filter_tracks_input_errors():
    table = tracks_table({"heel": np.arange(30)}, 50.0, _smooth_uv)
    with pytest.raises(TrackError, match="lacks column"):
        filter_tracks(table.drop(columns="v_px"), fps=50.0)
    with pytest.raises(TrackError, match="more than one row for frame 3"):
        filter_tracks(pd.concat([table, table.iloc[[3]]]), fps=50.0)
    fractional = table.assign(frame=table["frame"] + 0.5)
    with pytest.raises(TrackError, match="non-integer"):
        filter_tracks(fractional, fps=50.0)


# ----------------------------------------------------------------------------------------------------------
# adaptive cut-off (expected-error minimum over the DFT harmonics)
# ----------------------------------------------------------------------------------------------------------
def _fast_movement(t_s: np.ndarray) -> np.ndarray:
    """(T, 2) px: a slow stride plus content at 5.3, 8.7 and 11.2 Hz (a foot's impacts), non-harmonic."""
    u = (
        20.0 * np.sin(2 * np.pi * 1.1 * t_s)
        + 4.0 * np.sin(2 * np.pi * 5.3 * t_s + 1.0)
        + 2.0 * np.sin(2 * np.pi * 8.7 * t_s + 0.4)
        + 1.0 * np.sin(2 * np.pi * 11.2 * t_s + 2.0)
    )
    v = (
        15.0 * np.cos(2 * np.pi * 1.1 * t_s + 0.5)
        + 3.0 * np.sin(2 * np.pi * 6.9 * t_s + 2.5)
        + 1.5 * np.cos(2 * np.pi * 10.1 * t_s + 1.1)
    )
    return np.column_stack([u + 30.0 * t_s, v])


def _rms_error(noisy: np.ndarray, truth: np.ndarray, fps: float, cutoff_hz: float | None) -> float:
    _, out = dft_lowpass(noisy, fps=fps, cutoff_hz=cutoff_hz, upsample=0)
    return float(np.sqrt(np.mean((out - truth) ** 2)))


@pytest.mark.parametrize("noise_px", [0.05, 0.3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_adaptive_cutoff_keeps_fast_movement_near_the_best_cutoff(seed, noise_px):
    fps = 50.0
    t = np.arange(150) / fps
    truth = _fast_movement(t)
    noisy = truth + np.random.default_rng(seed).normal(0.0, noise_px, truth.shape)
    fc = adaptive_cutoff_hz(noisy, fps=fps, min_hz=6.0)
    assert 11.2 <= fc < 18.75  # keeps the 11.2 Hz content, stops below the noise band
    err = _rms_error(noisy, truth, fps, fc)
    # the best cut-off in hindsight (truth known): 12-18 Hz here (leakage of the non-harmonic 11.2 Hz)
    oracle = min(_rms_error(noisy, truth, fps, f) for f in np.arange(6.0, 25.01, 0.1))
    assert err <= 1.2 * oracle
    # the paper's fixed 6 Hz removes the fast movement; no filter keeps all the noise
    assert err < 0.2 * _rms_error(noisy, truth, fps, 6.0)
    assert err < (1.0 if noise_px < 0.1 else 0.85) * _rms_error(noisy, truth, fps, None)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_adaptive_cutoff_stays_at_the_floor_when_noise_dominates(seed):
    fps = 50.0
    t = np.arange(150) / fps
    truth = np.column_stack([10.0 * np.sin(2 * np.pi * 1.3 * t), 8.0 * np.cos(2 * np.pi * 0.9 * t)])
    noisy = truth + np.random.default_rng(seed).normal(0.0, 0.5, truth.shape)
    fc = adaptive_cutoff_hz(noisy, fps=fps, min_hz=6.0)
    assert 6.0 <= fc < 7.5
    assert _rms_error(noisy, truth, fps, fc) <= 1.1 * _rms_error(noisy, truth, fps, 6.0)
    # without the floor it filters harder still (the movement is below 1.5 Hz)
    assert adaptive_cutoff_hz(noisy, fps=fps, min_hz=0.5) < 6.0


def test_adaptive_cutoff_without_noise_keeps_everything_and_checks_input():
    fps = 50.0
    t = np.arange(150) / fps
    truth = _fast_movement(t)  # content up to 11.2 Hz, none in the noise band (above 18.75 Hz), no noise
    assert adaptive_cutoff_hz(truth, fps=fps, min_hz=6.0) >= 11.2
    # movement content in the noise band counts as noise: at 25 fps (band above 9.4 Hz) it filters more
    assert adaptive_cutoff_hz(truth[::2], fps=25.0, min_hz=6.0) < 11.2
    # too short to estimate the noise (fewer than 3 harmonics above 3/4 Nyquist): the fixed cut-off
    assert adaptive_cutoff_hz(truth[:8], fps=fps, min_hz=6.0) == 6.0
    assert adaptive_cutoff_hz(truth[:40], fps=fps, min_hz=6.0) > 6.0
    with pytest.raises(ValueError, match="NaN"):
        adaptive_cutoff_hz(np.full((20, 2), np.nan), fps=fps, min_hz=6.0)
    with pytest.raises(ValueError, match="min_hz"):
        adaptive_cutoff_hz(truth, fps=fps, min_hz=0.0)


def test_filter_tracks_adaptive_per_marker_and_segment():
    fps = 50.0
    frames = np.arange(150)
    rng = np.random.default_rng(7)
    fast = _fast_movement(frames / fps)
    slow = np.column_stack([5.0 * np.sin(2 * np.pi * 0.8 * frames / fps), 40.0 + 0.0 * frames])
    noise = {"toe": rng.normal(0.0, 0.05, fast.shape), "hip": rng.normal(0.0, 0.3, fast.shape)}
    kept = {"toe": frames, "hip": np.delete(frames, np.arange(70, 80))}  # hip: a 10-frame gap, 2 segments
    truth = {"toe": fast, "hip": slow}

    def uv(m, f):
        return (truth[m][f] + noise[m][f]).T

    table = tracks_table(kept, fps, uv)
    fixed = filter_tracks(table, fps=fps, cutoff_hz=6.0, upsample=0)
    # each marker's own noise estimate (the hip is 6x noisier than the toe: no shared video noise level)
    adaptive = filter_tracks(table, fps=fps, cutoff_hz=6.0, upsample=0, adaptive=True, shared_noise=False)
    assert adaptive.attrs["noise_px"] is None
    assert fixed.attrs["cutoffs_hz"] == {"toe": [6.0], "hip": [6.0, 6.0]}
    cut = adaptive.attrs["cutoffs_hz"]
    assert cut["toe"][0] >= 11.2 and len(cut["hip"]) == 2 and all(6.0 <= c < 8.0 for c in cut["hip"])

    def rmse(df, m):
        g = df[df.marker == m]
        f = g["frame"].to_numpy().astype(int)
        return float(np.sqrt(np.mean((g[["u_px", "v_px"]].to_numpy() - truth[m][f]) ** 2)))

    assert rmse(adaptive, "toe") < 0.1 * rmse(fixed, "toe")
    assert rmse(adaptive, "hip") <= 1.1 * rmse(fixed, "hip")
    # the unfiltered columns do not depend on the cut-off
    np.testing.assert_array_equal(adaptive["u_unfiltered_px"], fixed["u_unfiltered_px"])


def test_noise_variance_is_the_noise_bands_white_noise_level():
    rng = np.random.default_rng(3)
    t = np.arange(200) / 25.0
    slow = np.column_stack([20.0 * np.sin(2 * np.pi * 0.9 * t), 5.0 * t])
    for sigma in (0.05, 0.3):
        var = noise_variance_px2(slow + rng.normal(0.0, sigma, slow.shape), fps=25.0)
        assert 0.75 * sigma**2 < var < 1.3 * sigma**2
    # movement in the band (above 9.4 Hz at 25 fps) counts: an upper bound of the noise
    fast = slow + np.column_stack([2.0 * np.sin(2 * np.pi * 10.7 * t), 0.0 * t])
    assert noise_variance_px2(fast, fps=25.0) > 10 * 0.05**2
    assert noise_variance_px2(slow[:20], fps=25.0) is None  # fewer than 8 harmonics in the band
    with pytest.raises(ValueError, match="NaN"):
        noise_variance_px2(np.full((50, 2), np.nan), fps=25.0)


def _foot_at_25hz(t_s: np.ndarray) -> np.ndarray:
    """(T, 2) px: a stride plus a foot's impacts up to 11.9 Hz, i.e. into the noise band of 25 fps video."""
    u = (
        25.0 * np.sin(2 * np.pi * 0.9 * t_s)
        + 5.0 * np.sin(2 * np.pi * 4.1 * t_s + 0.3)
        + 3.0 * np.sin(2 * np.pi * 7.3 * t_s + 1.2)
        + 2.0 * np.sin(2 * np.pi * 10.6 * t_s + 2.1)
        + 1.0 * np.sin(2 * np.pi * 11.9 * t_s + 0.7)
    )
    v = 10.0 * np.cos(2 * np.pi * 0.9 * t_s) + 2.0 * np.sin(2 * np.pi * 9.8 * t_s + 0.4)
    return np.column_stack([u + 40.0 * t_s, v])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shared_noise_level_lets_a_fast_foot_through(seed):
    fps, sigma = 25.0, 0.05
    frames = np.arange(100)
    t = frames / fps
    rng = np.random.default_rng(seed)
    truth = {
        "hip": np.column_stack([8.0 * np.sin(2 * np.pi * 0.9 * t), 30.0 * t]),
        "toe": _foot_at_25hz(t),
    }
    noisy = {m: truth[m] + rng.normal(0.0, sigma, truth[m].shape) for m in truth}
    table = tracks_table({m: frames for m in truth}, fps, lambda m, f: noisy[m][f].T)
    own = filter_tracks(table, fps=fps, cutoff_hz=6.0, upsample=0, adaptive=True, shared_noise=False)
    shared = filter_tracks(table, fps=fps, cutoff_hz=6.0, upsample=0, adaptive=True)
    # the video's noise level comes from the smoothest marker (the hip's band holds only noise)
    assert 0.7 * sigma < shared.attrs["noise_px"] < 1.3 * sigma
    assert own.attrs["noise_px"] is None

    def rmse(df, m):
        g = df[df.marker == m]
        return float(np.sqrt(np.mean((g[["u_px", "v_px"]].to_numpy() - truth[m]) ** 2)))

    # the toe's own band is mostly its movement: alone it filters the impacts away; bounded by the video's
    # noise it keeps them
    assert shared.attrs["cutoffs_hz"]["toe"][0] > own.attrs["cutoffs_hz"]["toe"][0] + 2.0
    assert rmse(shared, "toe") < 0.5 * rmse(own, "toe")
    assert shared.attrs["cutoffs_hz"]["hip"] == own.attrs["cutoffs_hz"]["hip"]
    # a segment with filled frames keeps its own estimate (the fill is not noise of the video's level)
    gappy = table.drop(table.index[(table.marker == "toe") & table.frame.isin([50, 51, 52])])
    a = filter_tracks(gappy, fps=fps, cutoff_hz=6.0, upsample=0, adaptive=True, shared_noise=False)
    b = filter_tracks(gappy, fps=fps, cutoff_hz=6.0, upsample=0, adaptive=True)
    assert b.attrs["noise_px"] is not None
    assert b.attrs["cutoffs_hz"]["toe"] == a.attrs["cutoffs_hz"]["toe"]
    # variable frame rate (resampled segments): no shared level
    vfr = table.assign(time_s=table["time_s"] * (1.0 + 0.002 * np.sin(table["frame"].to_numpy())))
    assert filter_tracks(vfr, fps=fps, cutoff_hz=6.0, upsample=0, adaptive=True).attrs["noise_px"] is None


@pytest.mark.parametrize("method", ["butterworth", "spline", "none"])
def test_filter_tracks_adaptive_with_other_methods(method):
    fps = 50.0
    frames = np.arange(150)
    truth = _fast_movement(frames / fps)
    noisy = truth + np.random.default_rng(11).normal(0.0, 0.05, truth.shape)
    table = tracks_table({"toe": frames}, fps, lambda m, f: noisy[f].T)
    fixed = filter_tracks(table, fps=fps, method=method, cutoff_hz=6.0, upsample=0)
    adaptive = filter_tracks(table, fps=fps, method=method, cutoff_hz=6.0, upsample=0, adaptive=True)

    def rmse(df):
        return float(np.sqrt(np.mean((df[["u_px", "v_px"]].to_numpy() - truth) ** 2)))

    if method == "butterworth":  # raised like the DFT's; a gentler slope, so less gain
        assert adaptive.attrs["cutoffs_hz"]["toe"][0] > 11.2
        assert rmse(adaptive) < 0.5 * rmse(fixed)
    else:  # no cut-off to adapt: unchanged
        assert adaptive.attrs["cutoffs_hz"] == fixed.attrs["cutoffs_hz"] == {"toe": [None]}
        pd.testing.assert_frame_equal(adaptive, fixed)


def test_gap_frames_rounds_the_longest_gap_up_to_whole_frames():
    rates = (25.0, 29.97, 30.0, 50.0, 60.0, 100.0, 120.0)
    assert [gap_frames(0.1, f) for f in rates] == [3, 3, 3, 5, 6, 10, 12]
    assert gap_frames(0.0, 25.0) == 0 and gap_frames(0.2, 25.0) == 5  # 0.2 x 25 = 5.000000000000001 -> 5
    with pytest.raises(ValueError, match="max_gap_s"):
        gap_frames(-0.1, 25.0)
    with pytest.raises(ValueError, match="fps"):
        gap_frames(0.1, 0.0)
