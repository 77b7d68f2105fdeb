"""Tests of the decoder process of kinesync.video (``iter_frames(decoder="process")``): the same frames and
the same errors as the thread decoder, and no process, shared-memory segment or file descriptor left behind
however the caller stops."""

from __future__ import annotations

import fcntl
import os
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_video import H, N, W, _frames  # the same small test videos

from kinesync import video
from kinesync.errors import VideoError
from kinesync.simulate import SimulationConfig, simulate_study
from kinesync.video import iter_frames, prestart_decoder, stop_decoder


def _write(path: Path, fourcc: str = "MJPG", fps: float = 25.0, frames: list | None = None) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H), True)
    if not writer.isOpened():
        pytest.skip(f"OpenCV cannot write {fourcc}")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
    for f in _frames() if frames is None else frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def _children() -> set[int]:
    """PIDs of this process's children, zombies included (they stay listed until reaped)."""
    out: set[int] = set()
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        try:
            out |= {int(x) for x in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def _state() -> tuple[set[int], set[str], int]:
    shm = set(os.listdir("/dev/shm")) if Path("/dev/shm").is_dir() else set()
    return _children(), shm, len(os.listdir(f"/proc/{os.getpid()}/fd"))


@pytest.fixture()
def clean() -> object:
    """Asserts that a test leaves no child process, /dev/shm entry or open file descriptor behind."""
    if not Path(f"/proc/{os.getpid()}/task").is_dir():
        pytest.skip("needs /proc")
    stop_decoder()
    before = _state()
    yield
    stop_decoder()
    after = _state()
    assert after[0] <= before[0], f"child processes left: {after[0] - before[0]}"
    assert after[1] <= before[1], f"/dev/shm entries left: {after[1] - before[1]}"
    assert after[2] <= before[2], "file descriptors left open"


@pytest.fixture(scope="module")
def avi(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write(tmp_path_factory.mktemp("vp") / "clip.avi")


def _all(path: Path, decoder: str, **kw: object) -> list[np.ndarray]:
    got = list(iter_frames(path, decoder=decoder, **kw))
    assert [i for i, _ in got] == list(range(len(got)))
    return [g for _, g in got]


def _same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(
        x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(a, b, strict=True)
    )


def test_process_matches_thread_bit_for_bit_on_simulated_videos(tmp_path: Path, clean: object) -> None:
    root = tmp_path / "study"
    simulate_study(root, SimulationConfig(seed=5, short=True, gait_trials=1, rod_orientations=("vertical",)))
    videos = sorted((root / "raw").rglob("*.avi"))
    assert len(videos) >= 4
    for v in videos:
        ref = _all(v, "thread")
        assert len(ref) == video.open_video(v).n_frames >= 10  # calibration clips: 10 frames; gait: > 40
        got = _all(v, "process")
        assert _same(ref, got), v  # bit-identical, same order, same count
        assert _same(ref, _all(v, "process", prefetch=1))  # a one-slot ring
        # fresh arrays: keeping them does not let the ring overwrite them
        assert all(g.flags.owndata or g.base is None or g.base.base is None for g in got[:3])
        assert not np.shares_memory(got[0], got[1])


@pytest.mark.parametrize("fourcc, suffix", [("mp4v", ".mp4"), ("FFV1", ".avi")])
def test_process_matches_thread_on_non_mjpg_codecs(
    tmp_path: Path, fourcc: str, suffix: str, clean: object
) -> None:
    path = _write(tmp_path / f"clip{suffix}", fourcc=fourcc, fps=30.0)
    ref = _all(path, "thread")
    if len(ref) != N:
        pytest.skip(f"{fourcc} not decodable here")
    got = _all(path, "process", prefetch=3)
    assert _same(ref, got)
    # and the content is the written one (the square moves 1 px per frame: a wrong frame is off by tens)
    assert max(np.abs(g.astype(int) - t).mean() for g, t in zip(got, _frames(), strict=True)) < 4.0


def _error(path: Path, decoder: str) -> tuple[list[int], str]:
    got: list[int] = []
    with pytest.raises(VideoError) as info:
        for i, _ in iter_frames(path, decoder=decoder):
            got.append(i)
    return got, str(info.value)


def _size_changed(avi: Path, path: Path, frame: int = 4) -> Path:
    """The AVI with frame ``frame``'s JPEG replaced by a 64x46 one, padded to the same packet length."""
    data = bytearray(avi.read_bytes())
    pos, k = data.find(b"00dc", data.find(b"movi")), 0
    while k < frame:
        size = int.from_bytes(data[pos + 4 : pos + 8], "little")
        pos = data.find(b"00dc", pos + 8 + size)
        k += 1
    size = int.from_bytes(data[pos + 4 : pos + 8], "little")
    flat = np.full((H - 2, W), 120, np.uint8)  # small enough to fit in the packet with its JPEG tables
    ok, jpg = cv2.imencode(".jpg", flat, [cv2.IMWRITE_JPEG_QUALITY, 20])
    assert ok and jpg.size <= size
    data[pos + 8 : pos + 8 + size] = jpg.tobytes() + bytes(size - jpg.size)
    path.write_bytes(bytes(data))
    return path


def test_errors_are_the_same_as_the_thread_decoders(avi: Path, tmp_path: Path, clean: object) -> None:
    (tmp_path / "random.avi").write_bytes(np.random.default_rng(0).bytes(20000))
    data = avi.read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    writer = cv2.VideoWriter(str(tmp_path / "empty.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H))
    writer.release()
    _size_changed(avi, tmp_path / "resized.avi")
    expected = {
        "nope.avi": "does not exist",
        "random.avi": "cannot be opened",
        "cut.avi": r"only \d+ of 30 frames could be decoded",
        "empty.avi": r"cannot be opened|no frames|cannot be decoded",
        "resized.avi": r"frame 4 has size 64x46 px, but frame 0 has 64x48 px",
    }
    for name, pattern in expected.items():
        path = tmp_path / name
        ref = _error(path, "thread")
        got = _error(path, "process")
        assert got == ref, name  # same frames streamed before the error, same message
        assert str(path) in got[1] and pytest.importorskip("re").search(pattern, got[1]), got[1]
    assert 5 < len(_error(tmp_path / "cut.avi", "process")[0]) < N  # the decodable half was streamed
    assert _error(tmp_path / "resized.avi", "process")[0] == [0, 1, 2, 3]


def _corrupt_packet(avi: Path, path: Path, frame: int) -> Path:
    """The AVI with frame ``frame``'s JPEG data zeroed (same packet length): that frame does not decode."""
    data = bytearray(avi.read_bytes())
    pos = data.find(b"00dc", data.find(b"movi"))
    for _ in range(frame):
        pos = data.find(b"00dc", pos + 8 + int.from_bytes(data[pos + 4 : pos + 8], "little"))
    size = int.from_bytes(data[pos + 4 : pos + 8], "little")
    data[pos + 8 : pos + 8 + size] = bytes(size)
    path.write_bytes(bytes(data))
    return path


def _decoded_here(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the frames this process decodes from packets handed over by the decoder process."""
    calls: list[int] = []
    decode = video._decode_packet

    def counting(packet: np.ndarray) -> np.ndarray | None:
        calls.append(packet.size)
        return decode(packet)

    monkeypatch.setattr(video, "_decode_packet", counting)
    return calls


def test_frames_handed_over_undecoded_are_the_same_frames_and_errors(
    avi: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, clean: object
) -> None:
    """When the caller has taken every frame but one, the child sends the next MJPG packet undecoded and
    the caller decodes it (both cores decode): bit-identical frames, the same errors, and a caller slower
    than decoding gets none. Forced here for every frame, and off."""
    ref = _all(avi, "thread")
    calls = _decoded_here(monkeypatch)
    monkeypatch.setattr(video, "_HANDOFF_AT", 8)  # every frame but the first (decoded for the header)
    monkeypatch.setattr(video, "_HANDOFF_QUIET_RINGS", 0)
    assert _same(_all(avi, "process"), ref) and len(calls) == N - 1
    assert _same(_all(avi, "process", prefetch=1), ref)  # a one-slot ring
    corrupt = _corrupt_packet(avi, tmp_path / "corrupt.avi", 10)
    resized = _size_changed(avi, tmp_path / "resized.avi")
    for bad, k in ((corrupt, 10), (resized, 4)):  # frames 1..k decoded here, the bad frame k included
        expected = _error(bad, "thread")  # (the thread decoder calls _decode_packet here too)
        del calls[:]
        assert _error(bad, "process") == expected and len(calls) == k
    assert _error(corrupt, "thread")[0] == list(range(10))  # the stream ends at the corrupt frame
    mp4 = _write(tmp_path / "clip.mp4", fourcc="mp4v")
    del calls[:]
    assert _same(_all(mp4, "process"), _all(mp4, "thread")) and not calls  # not MJPG: the child decodes
    tiny = tmp_path / "tiny.avi"  # 8x8 px: every JPEG (its headers alone) is larger than a 64-byte slot
    writer = cv2.VideoWriter(str(tiny), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (8, 8), True)
    for f in _frames():
        writer.write(cv2.cvtColor(np.ascontiguousarray(f[:8, :8]), cv2.COLOR_GRAY2BGR))
    writer.release()
    tiny_ref = _all(tiny, "thread")  # (the thread decoder calls _decode_packet here too)
    del calls[:]
    assert _same(_all(tiny, "process"), tiny_ref) and not calls  # decoded in the child
    monkeypatch.setattr(video, "_HANDOFF_AT", -1)
    assert _same(_all(avi, "process"), ref) and not calls  # off
    monkeypatch.setattr(video, "_HANDOFF_AT", 1)  # only a caller about to wait gets packets
    slow = []
    for _, gray in iter_frames(avi, decoder="process", prefetch=2):
        slow.append(gray)
        time.sleep(0.005)  # 5 ms per frame, ~100x the decoding of these small frames
    assert _same(slow, ref) and len(calls) <= 2  # a few at the start, before the ring fills
    monkeypatch.undo()
    calls = _decoded_here(monkeypatch)
    slow = []
    for _, gray in iter_frames(avi, decoder="process", prefetch=2):
        slow.append(gray)
        time.sleep(0.005)
    assert _same(slow, ref) and not calls  # the defaults: none while the ring has been full lately


def test_one_process_serves_video_after_video_in_step(avi: Path, tmp_path: Path, clean: object) -> None:
    """The process kept after a video serves the next one, whatever ended the previous one (its end, an
    error, an early stop, another frame size or ring size), with the same frames as the thread; between
    videos its shared memory is freed."""
    small = [f[::2, ::2].copy() for f in _frames()]
    other = tmp_path / "small.avi"
    writer = cv2.VideoWriter(str(other), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W // 2, H // 2), True)
    for f in small:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    data = avi.read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    (tmp_path / "random.avi").write_bytes(np.random.default_rng(1).bytes(20000))
    resized = _size_changed(avi, tmp_path / "resized.avi")
    ref, ref_small = _all(avi, "thread"), _all(other, "thread")
    assert _same(_all(avi, "process"), ref)
    warm = video._WARM
    assert warm is not None and os.fstat(warm.shm_fd).st_size == 0
    gen = iter_frames(avi, decoder="process", prefetch=2)
    assert [next(gen)[0] for _ in range(3)] == [0, 1, 2]
    gen.close()  # stopped early, the child a full ring ahead
    assert _same(_all(other, "process", prefetch=3), ref_small)  # another frame size and ring size
    for bad in ("cut.avi", "random.avi", resized.name):
        _error(tmp_path / bad, "process")
        assert _same(_all(avi, "process", prefetch=1), ref)
    assert video._WARM is warm and warm.proc.poll() is None  # one process served all ten videos
    assert os.fstat(warm.shm_fd).st_size == 0


def test_early_stop_leaves_nothing_behind(avi: Path, clean: object) -> None:
    gen = iter_frames(avi, decoder="process", prefetch=2)
    assert [next(gen)[0] for _ in range(3)] == [0, 1, 2]
    gen.close()  # child blocked on a full ring: must be stopped and reaped
    with pytest.raises(ZeroDivisionError):
        for i, _ in iter_frames(avi, decoder="process"):
            if i == 5:
                raise ZeroDivisionError  # an exception in the consumer's loop
    with pytest.raises(KeyboardInterrupt):
        for i, _ in iter_frames(avi, decoder="process"):
            if i == 2:
                raise KeyboardInterrupt
    gen = iter_frames(avi, decoder="process")
    next(gen)
    del gen  # dropped without close(): garbage collection closes it


def test_real_sigint_reaches_the_caller_and_the_child_is_reaped(avi: Path, clean: object) -> None:
    """Ctrl-C goes to the whole foreground process group: the child ignores it, the parent cleans up."""
    old = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    before = _children()
    try:
        with pytest.raises(KeyboardInterrupt):
            for i, _ in iter_frames(avi, decoder="process", prefetch=2):
                if i == 3:
                    for pid in _children() - before:  # what the terminal does, without hitting pytest's group
                        os.kill(pid, signal.SIGINT)
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.5)
    finally:
        signal.signal(signal.SIGINT, old)


def test_child_dying_mid_stream_is_a_video_error(avi: Path, clean: object) -> None:
    before = _children()
    gen = iter_frames(avi, decoder="process", prefetch=2)
    next(gen)
    (child,) = _children() - before
    os.kill(child, signal.SIGKILL)
    with pytest.raises(VideoError, match=r"clip\.avi.*decoder process ended unexpectedly before frame \d+"):
        for _ in gen:
            pass


def test_prestarted_decoder_is_used_and_auto_picks_it(avi: Path, clean: object) -> None:
    assert prestart_decoder()
    assert prestart_decoder()  # at most one waits
    time.sleep(1.0)  # its start-up (importing cv2) happens now, not in iter_frames
    warm = video._WARM
    assert warm is not None
    t = time.perf_counter()
    gen = iter_frames(avi)  # "auto" with a waiting process: the process decoder
    next(gen)
    first_ms = (time.perf_counter() - t) * 1e3
    assert video._WARM is None and warm.proc.poll() is None  # taken, and running
    assert _same([g for _, g in gen], _all(avi, "thread")[1:])
    assert first_ms < 150.0, first_ms  # a cold start takes ~200-400 ms here; a warm one ~5 ms
    assert video._WARM is warm and warm.ready  # kept, waiting for the next video
    before = _children()
    assert _same(_all(avi, "auto"), _all(avi, "inline"))  # the same process serves the next video
    assert video._WARM is warm and _children() == before
    stop_decoder()
    assert warm.proc.poll() is not None  # stopped and reaped
    gen = iter_frames(avi)
    next(gen)
    assert _children() == before - {warm.proc.pid}  # short video, nothing waiting: the thread
    gen.close()


def test_prestart_can_wait_until_ready_and_a_forked_child_forgets_it(avi: Path, clean: object) -> None:
    assert prestart_decoder(wait=True)
    warm = video._WARM
    assert warm is not None and warm.ready and warm.proc.poll() is None
    assert prestart_decoder(wait=True) and video._WARM is warm  # still the one process
    pid = os.fork()
    if pid == 0:  # the child must not talk to its parent's decoder process
        os._exit(0 if video._WARM is None else 1)
    assert os.waitpid(pid, 0)[1] == 0
    assert video._WARM is warm and _same(_all(avi, "auto"), _all(avi, "inline"))
    assert video._WARM is warm


def test_works_from_a_script_without_main_guard(avi: Path, tmp_path: Path) -> None:
    """As a Snakemake ``script:`` runs: top-level code, no ``if __name__ == '__main__'`` (a spawn-based
    multiprocessing child would re-run it)."""
    script = tmp_path / "job.py"
    script.write_text(
        "import sys\nfrom kinesync.video import iter_frames\nprint('job started', flush=True)\n"
        f"n = sum(1 for _ in iter_frames({str(avi)!r}, decoder='process'))\nprint('frames', n)\n"
    )
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split("\n")[:2] == ["job started", f"frames {N}"]


def test_bad_decoder_option(avi: Path) -> None:
    with pytest.raises(ValueError, match="decoder must be one of"):
        list(iter_frames(avi, decoder="fork"))


def test_ring_holds_prefetch_frames_whatever_the_video_length(avi: Path, clean: object) -> None:
    """Memory flat in video length: the shared ring is ``prefetch`` frame slots, and the child decodes into
    a slot only after the caller has copied the previous frame out of it."""
    dec = video._ProcessDecoder(avi, 3)
    try:
        assert dec._mm is not None and len(dec._mm) == 3 * H * W
        time.sleep(0.5)  # let the child run ahead as far as it can: it must stop when the ring is full
        pending = bytearray(4)
        fcntl.ioctl(dec._rout, termios.FIONREAD, pending)
        assert int.from_bytes(pending, sys.byteorder) == 3 * video._REC.size  # 3 frames ready, not 29
        got = [dec.first, *dec.frames()]
    finally:
        dec.release()
    assert _same(got, _all(avi, "thread"))


def test_auto_uses_the_process_for_long_videos_only(
    avi: Path, monkeypatch: pytest.MonkeyPatch, clean: object
) -> None:
    before = _children()
    gen = iter_frames(avi)
    next(gen)
    assert _children() == before  # 30 frames < PROCESS_MIN_FRAMES: the thread
    gen.close()
    monkeypatch.setattr(video, "PROCESS_MIN_FRAMES", N)
    monkeypatch.setattr(os, "getloadavg", lambda: (99.0, 99.0, 99.0))
    gen = iter_frames(avi)
    next(gen)
    assert _children() == before  # long, but every core busy: the thread
    gen.close()
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    gen = iter_frames(avi)
    first = next(gen)
    assert len(_children() - before) == 1  # the decoder process
    assert _same([first[1], *(g for _, g in gen)], _all(avi, "thread"))


def test_auto_with_a_waiting_process_opens_the_video_only_there_and_keeps_it_off_the_callers_cpu(
    avi: Path, monkeypatch: pytest.MonkeyPatch, clean: object
) -> None:
    assert prestart_decoder(wait=True)
    warm = video._WARM
    assert warm is not None

    def no_reader(path: Path) -> None:
        raise AssertionError(f"the caller opened {path} itself")

    monkeypatch.setattr(video, "_GrayReader", no_reader)  # the caller only: the child imports its own
    assert _same(_all(avi, "auto"), _all(avi, "process"))
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    if len(allowed) >= 2 and video._caller_cpu() is not None:
        child = os.sched_getaffinity(warm.proc.pid)
        assert len(child) == len(allowed) - 1 and child < allowed  # every CPU but the caller's at the start
    with pytest.raises(VideoError, match="does not exist"):
        next(iter_frames(avi.with_name("missing.avi")))


def test_spin_wait_returns_when_readable_and_gives_up_after_its_time() -> None:
    r, w = os.pipe()
    try:
        t = time.perf_counter()
        video._spin_wait(r, 0.05)
        waited = time.perf_counter() - t
        assert 0.05 <= waited < 1.0  # nothing came: polled for its time, then returned (no blocking read)
        os.write(w, b"x")
        t = time.perf_counter()
        video._spin_wait(r, 5.0)
        assert time.perf_counter() - t < 0.5  # readable: returns at once
        assert video._read_record(r, 1) == b"x"
    finally:
        os.close(r)
        os.close(w)


def test_read_ints_returns_every_record_sent_so_far_and_completes_a_split_one() -> None:
    r, w = os.pipe()
    try:
        os.write(w, struct.pack("<3i", 5, 1, -2))
        assert video._read_ints(r) == [5, 1, -2]  # the whole backlog in one read
        whole = struct.pack("<2i", 7, 3)
        os.write(w, whole[:6])  # a record split across writes (never done by the parent, but safe)

        def rest() -> None:
            time.sleep(0.05)
            os.write(w, whole[6:])

        t = threading.Thread(target=rest)
        t.start()
        assert video._read_ints(r) == [7, 3]
        t.join()
        os.close(w)
        w = -1
        assert video._read_ints(r) is None  # end of file
    finally:
        os.close(r)
        if w >= 0:
            os.close(w)
