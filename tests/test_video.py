"""Tests of kinesync.video: streaming grayscale decode, fast path correctness, clear errors on bad files,
MP4/MOV containers and their per-frame timestamps (uniform, variable frame rate, going backwards)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from mp4_helpers import media_timescale, retime_mp4

from kinesync import video
from kinesync.errors import VideoError
from kinesync.video import check_frame_times, frame_times_s, iter_frames, open_video, require_uniform

W, H, N = 64, 48, 30


def _frames() -> list[np.ndarray]:
    """Smooth gray frames whose content changes with the frame index (a moving bright square)."""
    yy, xx = np.mgrid[0:H, 0:W]
    out = []
    for k in range(N):
        img = 40.0 + 0.8 * xx + 0.5 * yy
        img[10:20, 2 + k : 12 + k] = 220.0
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def _write(path: Path, frames: list[np.ndarray], fourcc: str = "MJPG", fps: float = 25.0) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H), True)
    if not writer.isOpened():
        pytest.skip(f"OpenCV cannot write {fourcc}")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()


@pytest.fixture(scope="module")
def avi(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    _write(path, _frames())
    return path


def test_open_video_reports_properties(avi: Path) -> None:
    info = open_video(avi)
    assert (info.width_px, info.height_px, info.n_frames) == (W, H, N)
    assert info.fps == pytest.approx(25.0)
    assert info.fourcc == "MJPG"
    assert info.path == avi


def test_iter_frames_streams_gray_frames_matching_the_written_content(avi: Path) -> None:
    truth = _frames()
    got = list(iter_frames(avi))
    assert [i for i, _ in got] == list(range(N))
    for (_, g), t in zip(got, truth, strict=True):
        assert g.dtype == np.uint8 and g.shape == (H, W)
        # JPEG at quality 95 on smooth content: a few grey levels at most; a wrong frame order or a colour
        # conversion bug would differ by tens of levels (the square moves 1 px per frame).
        assert np.abs(g.astype(int) - t).mean() < 2.0


def test_fast_raw_path_agrees_with_ordinary_decode_and_is_closer_to_truth(avi: Path) -> None:
    """raw MJPG packet + imdecode(GRAY) vs ordinary BGR decode + cvtColor, both against the written frames.

    Measured: the ordinary path is biased by about -0.9 grey levels (FFmpeg's YUV->BGR conversion), the raw
    luma path by about +0.1; they differ by at most 2 levels anywhere.
    """
    cap = cv2.VideoCapture(str(avi))
    ref = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        ref.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    cap.release()
    got = np.stack([g for _, g in iter_frames(avi)]).astype(int)
    ref_a = np.stack(ref).astype(int)
    truth = np.stack(_frames()).astype(int)
    assert got.shape == ref_a.shape == (N, H, W)
    assert np.abs(got - ref_a).max() <= 2
    assert abs((got - truth).mean()) < 0.3
    assert np.abs(got - truth).mean() <= np.abs(ref_a - truth).mean()


def test_prefetch_and_sequential_agree_and_early_stop_is_clean(avi: Path) -> None:
    a = [g for _, g in iter_frames(avi, prefetch=0)]
    b = [g for _, g in iter_frames(avi, prefetch=3)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    gen = iter_frames(avi, prefetch=2)
    first = [next(gen) for _ in range(3)]
    gen.close()  # must not hang with the decode thread blocked on a full queue
    assert [i for i, _ in first] == [0, 1, 2]


def test_non_mjpg_codec_uses_the_fallback(tmp_path: Path) -> None:
    path = tmp_path / "clip_ffv1.avi"
    _write(path, _frames(), fourcc="FFV1")
    if not open_video(path).n_frames:
        pytest.skip("FFV1 not decodable here")
    got = [g for _, g in iter_frames(path)]
    assert len(got) == N
    assert np.abs(got[5].astype(int) - _frames()[5]).max() <= 2  # lossless codec


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.avi"
    with pytest.raises(VideoError, match="nope.avi"):
        open_video(path)
    with pytest.raises(VideoError, match="does not exist"):
        list(iter_frames(path))


def test_random_bytes_named_avi(tmp_path: Path) -> None:
    path = tmp_path / "random.avi"
    path.write_bytes(np.random.default_rng(0).bytes(20000))
    with pytest.raises(VideoError, match="random.avi"):
        open_video(path)
    with pytest.raises(VideoError, match="random.avi"):
        list(iter_frames(path))


def test_truncated_avi_yields_what_decodes_then_raises(avi: Path, tmp_path: Path) -> None:
    data = avi.read_bytes()
    path = tmp_path / "cut.avi"
    path.write_bytes(data[: len(data) // 2])
    got: list[int] = []
    with pytest.raises(VideoError, match=r"cut\.avi.*only \d+ of 30 frames"):
        for i, _ in iter_frames(path):
            got.append(i)
    assert 5 < len(got) < N  # the decodable first half was streamed before the error


def test_size_change_mid_stream_is_an_error(avi: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_read = video._GrayReader.read
    calls = {"n": 0}

    def read(self: video._GrayReader) -> np.ndarray | None:
        calls["n"] += 1
        g = real_read(self)
        return g[:-2] if g is not None and calls["n"] == 4 else g

    monkeypatch.setattr(video._GrayReader, "read", read)
    with pytest.raises(VideoError, match=r"clip\.avi.*frame 4 has size 64x46"):
        list(iter_frames(avi, prefetch=0))


# ----------------------------------------------------------------------------------------------------------
# MP4 / MOV and container timestamps


@pytest.fixture(scope="module")
def mp4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("mp4") / "phone.mp4"
    _write(path, _frames(), fourcc="mp4v")
    return path


@pytest.mark.parametrize("suffix", [".mp4", ".mov"])
def test_mp4_and_mov_decode_with_uniform_container_times(tmp_path: Path, suffix: str) -> None:
    # H.264 cannot be written by this OpenCV build (no encoder); MPEG-4 Part 2 ('mp4v') in both containers
    # goes through the same FFmpeg demuxers a phone's H.264/HEVC file does.
    path = tmp_path / f"clip{suffix}"
    _write(path, _frames(), fourcc="mp4v", fps=30.0)
    info = open_video(path)
    assert (info.width_px, info.height_px, info.fps) == (W, H, pytest.approx(30.0))
    got = [g for _, g in iter_frames(path)]
    assert len(got) == N
    truth = _frames()
    # mp4v at default quality: a few grey levels; a wrong order or frame would be off by tens at the square
    assert max(np.abs(g.astype(int) - t).mean() for g, t in zip(got, truth, strict=True)) < 4.0
    times = frame_times_s(path)
    assert times.times_s.shape == (N,) and times.uniform
    np.testing.assert_allclose(times.times_s, np.arange(N) / 30.0, atol=1e-6)
    assert times.fps == pytest.approx(30.0, rel=1e-6)
    assert require_uniform(times, fps=30.0, source=str(path)) == 30.0
    assert require_uniform(times) == pytest.approx(30.0)


def test_mjpg_avi_times_are_uniform(avi: Path) -> None:
    times = frame_times_s(avi)
    assert times.uniform and times.times_s.shape == (N,)
    np.testing.assert_allclose(times.times_s, np.arange(N) / 25.0, atol=1e-6)


def test_variable_frame_rate_is_detected_and_refused(mp4: Path, tmp_path: Path) -> None:
    path = tmp_path / "vfr.mp4"
    shutil.copy(mp4, path)
    scale = media_timescale(path)
    step = scale // 25  # one 25 fps frame in media units
    deltas = [step] * N
    deltas[7], deltas[8] = 2 * step, step // 2  # a dropped frame, then a short interval (phone VFR)
    retime_mp4(path, deltas)
    times = frame_times_s(path)
    expected = np.concatenate([[0.0], np.cumsum(deltas[:-1])]) / scale
    np.testing.assert_allclose(times.times_s, expected, atol=1e-6)  # the container's times, not k / fps
    assert not times.uniform
    assert 0.01 < times.max_deviation_s < 0.04  # ~half a frame off the best uniform grid
    assert len(list(iter_frames(path))) == N  # the frames themselves decode
    with pytest.raises(VideoError, match=r"vfr\.mp4.*variable frame rate — frame \d+ is .* ms off"):
        require_uniform(times, fps=25.0, source=str(path))


def test_timestamps_going_backwards_in_an_mp4_raise(mp4: Path, tmp_path: Path) -> None:
    path = tmp_path / "broken.mp4"
    shutil.copy(mp4, path)
    scale = media_timescale(path)
    ctts = [0] * N
    ctts[3] = 3 * scale // 25  # frame 3 presented 3 frames late: frame 4 then comes before it
    retime_mp4(path, [scale // 25] * N, ctts=ctts)
    with pytest.raises(VideoError, match=r"broken\.mp4.*goes backwards at frame 4"):
        frame_times_s(path)


def test_timestamp_validator() -> None:
    t = np.arange(10) / 25.0
    ok = check_frame_times(t + 3.0, source="a.mp4")
    assert ok.uniform and ok.times_s[0] == 0.0 and ok.fps == pytest.approx(25.0)
    ms = np.round(np.arange(10) / 29.97, 3)  # 29.97 fps in a 1/1000 s timescale: 33/34 ms intervals
    rounded = check_frame_times(ms)
    assert rounded.uniform and rounded.fps == pytest.approx(29.97, rel=1e-3)
    with pytest.raises(VideoError, match=r"a\.mp4.*goes backwards at frame 5 \(120\.000 ms after 160\.000"):
        check_frame_times(np.r_[t[:5], t[3:8]], source="a.mp4")
    with pytest.raises(VideoError, match=r"b\.mov.*repeats at frame 3"):
        check_frame_times(np.r_[t[:3], t[2:9]], source="b.mov")
    with pytest.raises(VideoError, match=r"c\.mp4.*frame 2 has no valid timestamp"):
        check_frame_times(np.r_[0.0, 0.04, np.nan], source="c.mp4")
    dropped = check_frame_times(np.r_[t[:5], t[5:] + 0.04])  # a frame dropped after frame 4
    assert not dropped.uniform and dropped.worst_frame in (4, 5)
    assert check_frame_times(np.r_[t[:5], t[5:] + 0.003]).uniform  # 3 ms = 0.075 frame: within tolerance
    with pytest.raises(VideoError, match="d.mp4.*25.000 fps but 30 fps is declared"):
        require_uniform(ok, fps=30.0, source="d.mp4")
