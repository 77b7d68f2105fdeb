"""Variable-frame-rate (phone) video: frame times from the container's timestamps, end to end.

Digitisation writes ``time_s`` = container time of each frame; ``filter_tracks`` resamples such a table onto
the uniform grid of the nominal rate (PCHIP on time) before the DFT filter. Ground truth: an analytic motion
sampled at jittered times (a table, and an MP4 whose timing table is rewritten to the same kind of times).
A uniform table must give exactly the output of the uniform code path.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from mp4_helpers import media_timescale, retime_mp4

from kinesync.digitise import digitise_markers
from kinesync.errors import VideoError
from kinesync.filtering import FILTERED_COLUMNS, filter_tracks, sample_tracks
from kinesync.video import FrameTimes, container_times_s, frame_times_s

FPS = 30.0
AMP_PX, FREQ_HZ = 60.0, 1.5  # fastest point moves 2 pi A f = 565 px/s = 19 px per frame


def motion(t: np.ndarray, phase: float = 0.0) -> np.ndarray:
    """(n, 2) px: a smooth 2D motion, band-limited well below the 6 Hz cut-off."""
    u = 160.0 + AMP_PX * np.sin(2 * np.pi * FREQ_HZ * t + phase)
    v = 120.0 + 0.5 * AMP_PX * np.cos(2 * np.pi * 0.7 * FREQ_HZ * t + phase)
    return np.stack([u, v], axis=1)


def jittered_times(n: int, rng: np.random.Generator, jitter: float = 0.35) -> np.ndarray:
    """Phone-like VFR: frame intervals 1/fps * (1 +- jitter), first frame at 0."""
    dt = (1.0 + rng.uniform(-jitter, jitter, n - 1)) / FPS
    return np.concatenate([[0.0], np.cumsum(dt)])


def table(frames: np.ndarray, times: np.ndarray, markers: dict[str, float], noise_px: float = 0.0, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for name, phase in markers.items():
        uv = motion(times, phase) + rng.normal(0.0, noise_px, (times.size, 2))
        rows.append(
            pd.DataFrame(
                {
                    "frame": frames.astype(np.int64),
                    "time_s": times,
                    "marker": name,
                    "u_px": uv[:, 0],
                    "v_px": uv[:, 1],
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def grid_error(filtered: pd.DataFrame, markers: dict[str, float], *, trim_s: float = 0.1) -> float:
    """RMS distance (px) of the filtered series from the motion at uniform grid times, ends trimmed."""
    errs = []
    for name, phase in markers.items():
        g = filtered[filtered["marker"] == name]
        t = g["time_s"].to_numpy()
        keep = (t > t.min() + trim_s) & (t < t.max() - trim_s)
        d = g[["u_px", "v_px"]].to_numpy()[keep] - motion(t[keep], phase)
        errs.append(np.sum(d**2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(errs))))


# ------------------------------------------------------------------------------------------ tracks table
def test_container_times_beat_assumed_frame_over_fps() -> None:
    rng = np.random.default_rng(3)
    n = 90
    times = jittered_times(n, rng)
    frames = np.arange(n)
    markers = {"A": 0.0, "B": 1.3}
    vfr = table(frames, times, markers, noise_px=0.2)
    out = filter_tracks(vfr, fps=FPS, cutoff_hz=6.0, upsample=10, source="vfr.parquet")
    assumed = filter_tracks(vfr.drop(columns="time_s"), fps=FPS, cutoff_hz=6.0, upsample=10)
    err_true, err_assumed = grid_error(out, markers), grid_error(assumed, markers)
    # measured: 0.22 px (0.2 px noise added) with the container times, 8.7 px when frame k is taken to be
    # at k / fps (the jitter accumulates to 1.6 frames); ignoring time_s is exactly that second number
    assert err_true < 0.4, err_true
    assert err_assumed > 20 * err_true, (err_true, err_assumed)
    assert out.attrs["resampled"] is True and "resampled" not in assumed.attrs
    # the output is on the uniform camera clock: frame = time_s * fps, a regular grid of the nominal rate
    assert list(out.columns) == list(FILTERED_COLUMNS)
    for _, g in out.groupby("marker"):
        np.testing.assert_allclose(g["time_s"] * FPS, g["frame"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.diff(g["frame"]), 1.0 / 11, rtol=0, atol=1e-9)
        assert g["frame"].iloc[0] >= 0 and g["frame"].iloc[-1] <= times[-1] * FPS + 1e-9
        assert (g["sample"].to_numpy() == np.rint(g["frame"].to_numpy() * 11)).all()
        assert not g["filled"].any()
    # sample_tracks at arbitrary camera-clock times works as for uniform video
    tq = np.linspace(0.5, 2.0, 7)
    got = sample_tracks(out, tq, markers=["A"])[:, 0, :]
    np.testing.assert_allclose(got, motion(tq), atol=0.5)


def test_gaps_segments_and_flags_with_vfr_times() -> None:
    rng = np.random.default_rng(5)
    n = 120
    times = jittered_times(n, rng, jitter=0.3)
    frames = np.arange(n)
    vfr = table(frames, times, {"A": 0.0})
    short = (frames >= 30) & (frames < 33)  # 3 missing frames: filled
    long = (frames >= 70) & (frames < 80)  # 10 missing frames: split
    vfr = vfr[~(short | long)].reset_index(drop=True)
    out = filter_tracks(vfr, fps=FPS, cutoff_hz=6.0, upsample=4, max_gap_frames=5, source="gappy.parquet")
    assert sorted(out["segment"].unique()) == [0, 1]
    s0, s1 = out[out["segment"] == 0], out[out["segment"] == 1]
    assert s0["time_s"].max() <= times[69] + 1e-9 and s1["time_s"].min() >= times[80] - 1e-9
    # flagged samples are those inside the short gap's time span (observed frames 29 and 33), give or take
    # the dense samples up to the neighbouring grid frame
    flagged = s0.loc[s0["filled"], "time_s"]
    assert flagged.min() > times[29] - 1.0 / FPS and flagged.max() < times[33] + 1.0 / FPS
    gap_grid = np.arange(np.ceil(times[29] * FPS + 1e-9), np.floor(times[33] * FPS) + 1) / FPS
    assert np.isin(np.round(gap_grid, 9), np.round(flagged.to_numpy(), 9)).all()
    assert s0["filled"].sum() < 0.2 * len(s0) and not s1["filled"].any()
    assert grid_error(out, {"A": 0.0}) < 1.0


def test_backwards_or_missing_times_raise_naming_the_file() -> None:
    times = np.arange(40) / FPS + np.r_[0.0, 0.01 * np.ones(39)]  # non-uniform (frame 0 early)
    bad = table(np.arange(40), times, {"A": 0.0})
    bad.loc[20, "time_s"] = bad.loc[18, "time_s"]  # goes backwards
    with pytest.raises(VideoError, match=r"cam1\.parquet.*'A'.*time_s does not increase at frame 20"):
        filter_tracks(bad, fps=FPS, source="cam1.parquet")
    nan = table(np.arange(40), times, {"A": 0.0})
    nan.loc[5, "time_s"] = np.nan
    uniform_nan = table(np.arange(40), np.arange(40) / FPS, {"A": 0.0})
    uniform_nan.loc[5, "time_s"] = np.nan  # time_s otherwise frame / fps: still the uniform path
    assert "resampled" not in filter_tracks(uniform_nan, fps=FPS).attrs
    with pytest.raises(VideoError, match=r"cam2\.parquet.*time_s"):
        filter_tracks(nan, fps=FPS, source="cam2.parquet")


def test_uniform_table_is_byte_identical_to_the_frame_over_fps_path() -> None:
    n = 80
    frames = np.arange(n)
    uni = table(frames, frames / FPS, {"A": 0.0, "B": 2.0}, noise_px=0.3, seed=1)
    uni = uni.drop(index=[10, 11, 50]).reset_index(drop=True)  # a short gap and a single missing frame
    kw = {"fps": FPS, "cutoff_hz": 6.0, "upsample": 20}
    ref = filter_tracks(uni.drop(columns="time_s"), **kw)  # time_s unused: the pre-VFR code path
    for variant in (uni, uni.assign(time_s=uni["time_s"] + 1e-9)):  # float noise well inside the tolerance
        got = filter_tracks(variant, **kw)
        assert "resampled" not in got.attrs
        pd.testing.assert_frame_equal(got, ref, check_exact=True)
        for c in FILTERED_COLUMNS:
            a, b = got[c].to_numpy(), ref[c].to_numpy()
            assert a.dtype == b.dtype and (
                a.tobytes() == b.tobytes() if a.dtype != object else (a == b).all()
            )


# ----------------------------------------------------------------------------------------- VFR MP4 video
def _disc(img: np.ndarray, u: float, v: float, r: float = 2.5, peak: float = 180.0, ss: int = 6) -> None:
    o = (np.arange(ss) + 0.5) / ss - 0.5
    j0, i0 = int(u) - 4, int(v) - 4
    jj, ii = np.arange(j0, j0 + 10), np.arange(i0, i0 + 10)
    x = jj[None, :, None, None] + o[None, None, None, :]
    y = ii[:, None, None, None] + o[None, None, :, None]
    img[i0 : i0 + 10, j0 : j0 + 10] += peak * (((x - u) ** 2 + (y - v) ** 2) <= r * r).mean(axis=(2, 3))


def rod_truth(t: np.ndarray) -> np.ndarray:
    """(n, 2, 2) px: a vertical rod (A top, B bottom) swinging left-right."""
    u = 160.0 + 50.0 * np.sin(2 * np.pi * 1.0 * t)
    return np.stack(
        [np.stack([u, np.full_like(u, 80.3)], 1), np.stack([u + 2.0, np.full_like(u, 170.6)], 1)], 1
    )


def test_vfr_mp4_end_to_end(tmp_path: Path) -> None:
    n, w, h = 60, 320, 240
    path = tmp_path / "phone.mp4"
    probe = tmp_path / "probe.mp4"
    writer = cv2.VideoWriter(str(probe), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (w, h), True)
    if not writer.isOpened():
        pytest.skip("OpenCV cannot write mp4v")
    writer.write(np.zeros((h, w, 3), np.uint8))
    writer.release()
    scale = media_timescale(probe)
    step = scale / FPS
    rng = np.random.default_rng(11)
    deltas = [int(round(step * (1 + d))) for d in rng.uniform(-0.35, 0.35, n)]
    times = np.concatenate([[0.0], np.cumsum(deltas[:-1])]) / scale  # the container times of the frames
    truth = rod_truth(times)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (w, h), True)
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 100)
    for k in range(n):
        img = 50.0 + rng.normal(0.0, 2.0, (h, w))
        for u, v in truth[k]:
            _disc(img, u, v)
        writer.write(cv2.cvtColor(np.clip(np.rint(img), 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR))
    writer.release()
    uniform_copy = tmp_path / "uniform.mp4"
    shutil.copy(path, uniform_copy)
    retime_mp4(path, deltas)

    ft = frame_times_s(path)
    assert not ft.uniform
    ct = container_times_s(ft, fps=FPS, source=str(path))
    np.testing.assert_allclose(ct, times, atol=1e-6)
    assert container_times_s(frame_times_s(uniform_copy), fps=FPS, source="u.mp4") is None
    with pytest.raises(VideoError, match=r"phone\.mp4.*mean of .* fps but 25 fps"):
        container_times_s(ft, fps=25.0, source=str(path))

    df = digitise_markers(path, markers=["A", "B"], kind="rod", fps=FPS, frame_times_s=ct)
    assert len(df) == 2 * n
    np.testing.assert_array_equal(df["time_s"], ct[df["frame"]])  # the container times, exactly
    fr = df["frame"].to_numpy()
    j = (df["marker"] == "B").to_numpy().astype(int)
    centroid_err = np.hypot(*(df[["u_px", "v_px"]].to_numpy() - truth[fr, j]).T)
    assert centroid_err.max() < 0.5  # mp4v at high quality

    markers = ["A", "B"]
    out = filter_tracks(df, fps=FPS, cutoff_hz=6.0, upsample=10, source=str(path))
    assumed = filter_tracks(df.assign(time_s=df["frame"] / FPS), fps=FPS, cutoff_hz=6.0, upsample=10)

    def err(f: pd.DataFrame) -> float:
        d = []
        for mi, m in enumerate(markers):
            g = f[f["marker"] == m]
            t = g["time_s"].to_numpy()
            keep = (t > 0.1) & (t < t.max() - 0.1)
            d.append(np.hypot(*(g[["u_px", "v_px"]].to_numpy()[keep] - rod_truth(t[keep])[:, mi]).T))
        return float(np.sqrt(np.mean(np.concatenate(d) ** 2)))

    e_true, e_assumed = err(out), err(assumed)
    # measured: 0.05 px with the container times, 6.2 px assuming k / fps
    assert e_true < 0.3, e_true
    assert e_assumed > 10 * e_true, (e_true, e_assumed)


def test_uniform_frame_times_keep_the_old_contract() -> None:
    t = np.arange(30) / FPS
    ft = FrameTimes(times_s=t, uniform=True, fps=FPS, max_deviation_s=0.0, worst_frame=0)
    assert container_times_s(ft, fps=FPS) is None
    with pytest.raises(VideoError, match=r"x\.mp4.*25 fps is declared"):
        container_times_s(ft, fps=25.0, source="x.mp4")
