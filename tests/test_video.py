"""Tests of kinesync.video: streaming grayscale decode, fast path correctness, clear errors on bad files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from kinesync import video
from kinesync.errors import VideoError
from kinesync.video import iter_frames, open_video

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


def _write(path: Path, frames: list[np.ndarray], fourcc: str = "MJPG") -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25.0, (W, H), True)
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
