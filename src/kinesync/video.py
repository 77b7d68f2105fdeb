"""Streaming video reader: frames one at a time as 8-bit grayscale.

Decoding strategy (CPU time per frame, best of 5, simulated 320x240 MJPG AVI at quality 95, OpenCV 5.1 /
FFmpeg, shared 2-core machine):

- ``read()`` BGR + ``cv2.cvtColor(BGR2GRAY)``: 0.67 ms; always correct, decodes chroma for nothing.
- ``CAP_PROP_CONVERT_RGB = 0`` (Y plane): 0.49 ms; only meaningful for planar YUV codecs.
- ``CAP_PROP_FORMAT = -1`` (raw JPEG packet) + ``imdecode(IMREAD_GRAYSCALE)``: 0.36 ms; MJPG only.

The raw-packet path is the fastest (~1.9x ``cvtColor``) and is the encoded luma itself: on gray content it
is within 2 grey levels of BGR + ``cvtColor``, and closer to the written frames (mean bias +0.1 against
-0.9 levels for FFmpeg's YUV -> BGR -> gray round trip; on saturated colours the round trip differs by much
more). It is used for MJPG streams whose first packet decodes to the advertised size; every other stream
falls back to BGR + ``cvtColor``. A raw packet that fails to decode (typically the last, cut-off packet of a
truncated file) ends the stream.

Decoding overlaps the caller's processing (``prefetch``), in a background thread or in a decoder process
(``iter_frames(..., decoder=...)``). A thread needs the GIL back after every frame, so against a caller doing
Python / numpy work the two mostly take turns; the process decodes into a shared-memory ring and never waits
for the caller's GIL, but costs a fresh interpreter importing cv2 (0.2-0.5 s). Measured on the 252-frame
benchmark videos (2 cores, load 1-2, ms per frame, median of 5): at 320x240 the digitiser ran 1.26 with the
thread, 1.03 with a prestarted process, 2.28 with a cold process; at 640x480 2.35 / 2.44 / 3.63; on a
2520-frame 320x240 video 1.55 / 0.82 / 1.03. With every core busy (load 3.4 from other jobs) the process
loses everywhere (2520 frames: thread 1.80, prestarted process 2.08, cold 2.34; 252 frames at 320x240:
2.29 / 2.67 / 4.34). Hence the default (``"auto"``): the thread, except for long videos
(:data:`PROCESS_MIN_FRAMES`) on a machine with a free core, or when a started process waits
(:func:`prestart_decoder`).

On virtual machines two more things decide whether the process pays: waking a process blocked in ``read``
from another CPU took ~0.1 ms (a pipe round trip 140-180 us across CPUs, 11 us on one), and the scheduler
kept the decoder and its caller on the same CPU most of the time. So both sides poll for the other's next
record for up to 2 ms before blocking (``_spin_wait``), and the decoder runs on every CPU but the caller's
(``_place_apart``). Measured on the 320x240 benchmark video (2 CPUs, interleaved, median of 9): polling
took the process's decode-only rate from 0.87 to 0.98 x decoding alone and the digitiser from 0.51 to
0.64 x; keeping the processes apart took the digitiser from 0.54 to 0.41 ms per frame.

A decoder process is kept after a video, waiting for the next one (one per Python process), so only the
first video pays its start-up; it ends with ``os._exit`` (no interpreter teardown). Measured on the same
252-frame 320x240 video (2 cores): stopping the process after each video cost 67-116 ms per video in
``release`` (the child's interpreter teardown), more than decoding the whole video (~70 ms); a kept process
costs nothing there. ``benchmarks/results.md`` (section 1) compares decoding alone, the thread and a kept
process on the benchmark videos.

Both cores decode when the caller would otherwise wait. MJPG packets are independent images, so when the
caller has taken every frame but one (``_HANDOFF_AT``), the process hands it the next frame as its raw
packet and decodes the one after meanwhile; the caller decodes the packet itself (the same ``imdecode``:
bit-identical frames, the same errors). Not while the caller is the slower side: after the ring was full
the process decodes every frame for two rings of frames (``_HANDOFF_QUIET_RINGS``); without that pause a
caller just slower than decoding lost 1-2 % to the packets it took. Measured with 2 CPUs, the digitiser
against decoding alone, with and without the hand-off interleaved (median of 6-20 rounds): 640x480
0.85 -> 1.12 and 0.81 -> 1.08, 1280x720 0.70 -> 0.82; 320x240 0.74 -> 0.77 and 0.66 -> 0.66 (there the
digitiser's own work is about the decode time, so there is little idle time to fill). Decoding only,
through the process: 0.93 -> 1.49 (320x240), 0.90 -> 1.66 (640x480).

Containers and frame times. Whatever OpenCV's FFmpeg backend decodes is read: MJPG/FFV1 AVI, MP4 and MOV
(mp4v, H.264/HEVC from phones when the local FFmpeg has the decoder). The frame rate a container reports is
a rounded nominal value; phones record variable frame rate (VFR), where the frame interval wanders. The
container's per-frame presentation timestamps (``CAP_PROP_POS_MSEC`` after each decoded frame, i.e. the
PTS) are therefore read by :func:`frame_times_s` and checked by :func:`check_frame_times`:

- timestamps that go backwards or repeat: ``VideoError`` naming the file and the frame (a broken mux);
- timestamps that are not uniform (a frame more than ``tol_frames``, 0.1 frame by default, off the
  least-squares uniform grid): reported (``FrameTimes.uniform`` False, largest deviation) — the downstream
  filter (DFT low-pass, Fourier upsampling) and the synchroniser assume uniform sampling, so such a video is
  refused by :func:`require_uniform` with a message that says how to re-encode it at a constant rate
  (``ffmpeg -i in.mov -fps_mode cfr -r 30 out.mp4``) — or accepted by :func:`container_times_s`, which
  returns the container time of every frame for the tracks table. No frame is invented or re-timed here:
  digitisation writes ``time_s`` = the container time of the frame (s, first frame at 0) and
  ``kinesync.filtering.filter_tracks`` resamples the observed positions onto the uniform grid of the
  nominal rate before filtering.
"""

from __future__ import annotations

import atexit
import math
import mmap
import os
import pickle
import queue
import select
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kinesync.errors import VideoError

__all__ = [
    "FrameTimes",
    "VideoInfo",
    "DECODERS",
    "FIELD_ORDERS",
    "PROCESS_MIN_FRAMES",
    "check_frame_times",
    "comb_fraction",
    "container_times_s",
    "field_row_offset_px",
    "field_times_s",
    "frame_times_s",
    "iter_frames",
    "open_video",
    "prestart_decoder",
    "require_uniform",
    "split_fields",
    "stop_decoder",
]

#: Field orders of interlaced video: the field exposed first holds the top rows (0, 2, 4, ...) or the bottom
#: rows (1, 3, 5, ...) of a frame. PAL DV is bottom-first; most HD and analogue capture is top-first.
FIELD_ORDERS = ("top_first", "bottom_first")


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video (and what its first frame showed).

    Attributes
    ----------
    path : Path
        The video file.
    width_px, height_px : int
        Frame size in pixels (from the first decoded frame).
    n_frames : int
        Frame count as reported by the container; -1 when unknown. Not guaranteed to be the decodable count.
    fps : float
        Frame rate as reported by the container in frames per second; NaN when unknown.
    fourcc : str
        Four-character codec code, e.g. ``"MJPG"`` ("" when unknown).
    """

    path: Path
    width_px: int
    height_px: int
    n_frames: int
    fps: float
    fourcc: str = ""


def _fourcc(cap: cv2.VideoCapture) -> str:
    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    if code <= 0:
        return ""
    return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00 ")


def _decode_packet(packet: np.ndarray) -> np.ndarray | None:
    """The grey frame (H, W) uint8 of one raw MJPG packet (uint8 (n,)), or None when it does not decode."""
    return cv2.imdecode(packet, cv2.IMREAD_GRAYSCALE)


class _GrayReader:
    """One pass over a video, producing uint8 (H, W) frames; chooses the fastest correct decode path."""

    def __init__(self, path: Path) -> None:
        self.path = path
        if not path.exists():
            raise VideoError(f"video '{path}': file does not exist")
        if not path.is_file():
            raise VideoError(f"video '{path}': not a regular file")
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise VideoError(
                f"video '{path}': cannot be opened (not a video, or an unsupported container/codec)"
            )
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.n_reported = int(n) if n is not None and n > 0 else -1
        self.fps = float(fps) if fps is not None and fps > 0 else float("nan")
        self.fourcc = _fourcc(cap)
        self.raw = False
        self._cap = cap
        first: np.ndarray | None = None
        if self.fourcc.upper() in ("MJPG", "MJPEG", "AVRN", "LJPG", "JPEG"):
            first = self._try_raw()
        if first is None:
            ok, bgr = self._cap.read()
            first = self._to_gray(bgr) if ok else None
        if first is None:
            self._cap.release()
            if n is not None and n == 0:
                raise VideoError(f"video '{path}': contains no frames (empty video)")
            raise VideoError(f"video '{path}': first frame cannot be decoded")
        self.first = first
        self.height_px, self.width_px = first.shape

    def _try_raw(self) -> np.ndarray | None:
        """Switch to raw MJPG packets; return the first frame, or None (capture rewound to BGR mode)."""
        w = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if self._cap.set(cv2.CAP_PROP_FORMAT, -1):
            ok, pkt = self._cap.read()
            if ok and pkt is not None and pkt.size > 0:
                img = _decode_packet(pkt.reshape(-1))
                if img is not None and img.shape == (h, w):
                    self.raw = True
                    return img
        # Not usable: reopen in the ordinary (BGR) mode from the start.
        self._cap.release()
        self._cap = cv2.VideoCapture(str(self.path))
        return None

    @staticmethod
    def _to_gray(frame: np.ndarray | None) -> np.ndarray | None:
        if frame is None or frame.size == 0:
            return None
        if frame.ndim == 2:
            return np.ascontiguousarray(frame, dtype=np.uint8)
        if frame.ndim == 3 and frame.shape[2] == 3:
            return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if frame.ndim == 3 and frame.shape[2] == 4:
            return cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY)
        if frame.ndim == 3 and frame.shape[2] == 1:
            return np.ascontiguousarray(frame[:, :, 0], dtype=np.uint8)
        return None

    def read(self) -> np.ndarray | None:
        """Next frame, or None at the end of the decodable stream."""
        ok, frame = self._cap.read()
        if not ok or frame is None:
            return None
        if self.raw:
            return _decode_packet(frame.reshape(-1))
        return self._to_gray(frame)

    def read_packet(self) -> np.ndarray | None:
        """Next frame's raw packet, uint8 (n,), undecoded (``_decode_packet`` decodes it), or None at the end
        of the stream. Only for ``raw`` readers (MJPG packets are independent JPEG images)."""
        ok, frame = self._cap.read()
        if not ok or frame is None:
            return None
        return frame.reshape(-1)

    def release(self) -> None:
        self._cap.release()


def open_video(path: str | Path) -> VideoInfo:
    """Open a video, decode its first frame and report its properties.

    Parameters
    ----------
    path : str or Path
        Video file (any container/codec OpenCV's FFmpeg backend reads; MJPG AVI is the fast path).

    Returns
    -------
    VideoInfo
        Size from the first decoded frame; frame count and fps as the container reports them.

    Raises
    ------
    VideoError
        The file is missing, cannot be opened, or its first frame cannot be decoded (message names the file).
    """
    reader = _GrayReader(Path(path))
    try:
        return VideoInfo(
            path=Path(path),
            width_px=reader.width_px,
            height_px=reader.height_px,
            n_frames=reader.n_reported,
            fps=reader.fps,
            fourcc=reader.fourcc,
        )
    finally:
        reader.release()


#: Decoders :func:`iter_frames` can use (see its ``decoder`` keyword).
DECODERS = ("auto", "process", "thread", "inline")

#: ``decoder="auto"`` uses a cold-started decoder process for videos whose container reports at least this
#: many frames. The start-up (0.2-0.5 s, mostly importing cv2 and numpy) is repaid by the digitiser's faster
#: frames: on the 252-frame benchmark videos (benchmarks/results.md, 2026-12-20 16:5x UTC, after the thread
#: got faster) a kept process saved 0.14 ms per frame at 320x240 and 0.19 ms at 640x480 over the thread, so
#: break-even ~1000-1300 frames at a 0.18 s start-up. (Before the process was kept and ended without
#: interpreter teardown, ~0.1 s more per video, it was 1500.)
#: Shorter videos use the thread (module docstring: measurements).
PROCESS_MIN_FRAMES = 1000


def iter_frames(
    path: str | Path, *, min_decoded_fraction: float = 0.9, prefetch: int = 8, decoder: str = "auto"
) -> Iterator[tuple[int, np.ndarray]]:
    """Stream the frames of a video as 8-bit grayscale, one at a time (memory flat in video length).

    Parameters
    ----------
    path : str or Path
        Video file.
    min_decoded_fraction : float, optional
        When the container reports N frames and fewer than ``min_decoded_fraction * N`` decode (a truncated or
        corrupt file), ``VideoError`` is raised after the decodable frames have been yielded.
    prefetch : int, optional
        Frames decoded ahead of the caller (by the decoder thread or process); memory stays bounded by
        ``prefetch`` frames. 0 = decode in the calling thread (``decoder`` is then ignored).
    decoder : {"auto", "process", "thread", "inline"}, optional
        Where frames are decoded when ``prefetch > 0``:

        - ``"process"``: a separate Python process (imports only cv2, numpy and this module) decodes into a
          ring of ``prefetch`` frame slots in shared memory (an anonymous ``memfd``, so nothing can be left
          in ``/dev/shm``); frame indices go through pipes. Decoding then never waits for the caller's GIL,
          so decode and processing really run on two cores. Costs a start-up of ~0.2-0.3 s (a new
          interpreter importing cv2), paid once: after the video the process is kept, waiting for the
          next one (see :func:`prestart_decoder`); and one copy of each frame out of the ring. When the
          caller is about to wait for a frame, the process hands it the next MJPG frame undecoded and the
          caller decodes it (both cores decode; see the module notes). Each side polls for the other's
          next record for up to 2 ms before it blocks (a blocked process woken from another CPU costs
          ~0.1 ms on virtual machines), so the waiting side keeps its CPU busy meanwhile; on Linux the
          process runs on every CPU the caller may use except the caller's at the start of the video.
          POSIX only.
        - ``"thread"``: a background thread. OpenCV releases the GIL while decoding, but the thread needs
          it back after every frame, so against a caller doing pure-Python / numpy work the two mostly
          take turns (measured ~1 core busy).
        - ``"inline"``: decode in the calling thread (same as ``prefetch=0``).
        - ``"auto"`` (default): ``"process"`` when a started decoder process is waiting (from
          :func:`prestart_decoder` or kept after an earlier video), or when the container reports at
          least :data:`PROCESS_MIN_FRAMES` frames and a core is free (1-min load average < usable
          cores - 0.5), on POSIX; else ``"thread"``. The choice changes only the speed, never the frames.

        All decoders give bit-identical frames in the same order and the same errors.

    Yields
    ------
    index : int
        0-based frame index.
    gray : ndarray of uint8, shape (H, W)
        The frame's luma. A fresh array per frame (safe to keep).

    Raises
    ------
    VideoError
        Missing / unopenable file, first frame undecodable, zero frames, a frame whose size differs from the
        first frame's, or far fewer decodable frames than reported. Messages name the file and the frame;
        errors found by the decoder process are raised in the caller with the same message.
    ValueError
        Unknown ``decoder``, or ``"process"`` on a platform without it.
    """
    if decoder not in DECODERS:
        raise ValueError(f"decoder must be one of {', '.join(DECODERS)}, not {decoder!r}")
    if decoder == "process" and not _PROCESS_SUPPORTED:
        raise ValueError("decoder='process' needs a POSIX platform (fd passing); use 'thread'")
    p = Path(path)
    mode = "inline" if prefetch <= 0 else decoder
    reader: _GrayReader | None = None
    if mode == "auto":
        if _PROCESS_SUPPORTED and _warm_ready():
            mode = "process"  # the process opens the file (it reports the same errors)
        else:
            reader = _GrayReader(p)  # validates the file and decodes frame 0 (~ms); kept for the thread
            mode = "thread"
            if _PROCESS_SUPPORTED and reader.n_reported >= PROCESS_MIN_FRAMES and _spare_core():
                reader.release()
                reader, mode = None, "process"
    source: _GrayReader | _ProcessDecoder
    if mode == "process":
        source = _ProcessDecoder(p, prefetch)
        frames = source.frames()
    else:
        source = reader if reader is not None else _GrayReader(p)
        frames = _prefetched(source, prefetch) if mode == "thread" else _sequential(source)
    try:
        shape = source.first.shape
        yield 0, source.first
        index = 1
        for gray in frames:
            if gray.shape != shape:
                raise VideoError(
                    f"video '{p}': frame {index} has size {gray.shape[1]}x{gray.shape[0]} px, "
                    f"but frame 0 has {shape[1]}x{shape[0]} px (frame size changed mid-stream)"
                )
            yield index, gray
            index += 1
        n = source.n_reported
        if n > 0 and index < min_decoded_fraction * n:
            raise VideoError(
                f"video '{p}': only {index} of {n} frames could be decoded (stream ends at frame {index}; "
                "the file is truncated or corrupt)"
            )
    finally:
        frames.close()
        source.release()


def _spare_core() -> bool:
    """Whether a CPU core is free for a decoder process: 1-min load average below the usable cores - 0.5.

    The process only pays off on an otherwise idle core; on a busy machine (e.g. Snakemake running one job
    per core) it measured slower than the thread (module docstring).
    """
    try:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        return os.getloadavg()[0] < cores - 0.5
    except OSError:
        return False


def _sequential(reader: _GrayReader) -> Generator[np.ndarray, None, None]:
    while (gray := reader.read()) is not None:
        yield gray


def _prefetched(reader: _GrayReader, depth: int) -> Generator[np.ndarray, None, None]:
    """Frames 1.. decoded by a worker thread into a bounded queue; stops the worker when closed early."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work() -> None:
        try:
            while not stop.is_set():
                gray = reader.read()
                item = ("end", None) if gray is None else ("frame", gray)
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.05)
                        break
                    except queue.Full:
                        continue
                if gray is None:
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer thread
            q.put(("error", exc))

    worker = threading.Thread(target=work, name="kinesync-decode", daemon=True)
    worker.start()
    try:
        while True:
            kind, item = q.get()
            if kind == "end":
                return
            if kind == "error":
                raise item
            yield item
    finally:
        stop.set()
        while worker.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                worker.join(timeout=0.05)


# ----------------------------------------------------------------------------------------------------------
# decoder process: a ring of frame slots in shared memory, slot indices through pipes
#
# One decoder process serves one video after another (it is kept, waiting, between videos: see _WARM).
# Parent -> child (child's stdin): first the video's path (int32 length + bytes); then int32 records: the
# ring size in bytes once the parent has sized the shared memory and the two hand-off settings
# (_HANDOFF_AT, _HANDOFF_QUIET_RINGS), then one record per frame slot the parent has copied out (or decoded
# a packet from) and hands back, and finally _DONE when the parent has finished with the video (at the end
# of the stream, on an error or when it stopped early). A path of length < 0 (or the end of the pipe) ends
# the child.
# Child -> parent (the child's original stdout; its fd 1 is pointed at stderr so that nothing a library
# prints can corrupt the channel): records of 4 int32 (kind, a, b, c):
#   READY                                   waiting for a path (after start-up, and after each _DONE)
#   HEADER (height, width, n_reported)      the video opened and frame 0 decoded
#   FRAME  (slot, 0, 0)                     the next frame is in that slot
#   PACKET (slot, n_bytes, 0)               the next frame's raw MJPG packet is in that slot's first bytes
#                                           (the parent decodes it; see _HANDOFF_AT)
#   SIZE   (height, width, 0)               the next frame has another size (the parent raises)
#   END                                      no more decodable frames
#   ERROR  (n_bytes, 0, 0) + pickled exception (the parent re-raises it)
# After END, SIZE or ERROR the child only waits for _DONE; after _DONE it has unmapped the ring and says
# READY, and only then may the parent resize the shared memory for the next video.

_PROCESS_SUPPORTED = os.name == "posix"
_REC = struct.Struct("<4i")
_INT = struct.Struct("<i")
_HEADER, _FRAME, _SIZE, _END, _ERROR, _READY, _PACKET = range(7)
_DONE = -2
#: Longest wait in s for the child to finish a video after _DONE (it is at most a ring of frames ahead).
_DRAIN_TIMEOUT_S = 10.0
#: Longest time in s either side polls for the other's next record before blocking in read (_spin_wait).
_SPIN_S = 0.002
#: The child sends the next frame undecoded (PACKET) when the parent holds at most ``_HANDOFF_AT`` frames it
#: has not handed back (it is about to wait for the next one; -1: never), unless the ring was full (the
#: parent the slower side) within the last ``_HANDOFF_QUIET_RINGS`` rings of frames. Sent with each video.
_HANDOFF_AT = 1
_HANDOFF_QUIET_RINGS = 2
_CHILD_CODE = (
    "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN)\n"  # Ctrl-C: the parent cleans up
    # os._exit: no interpreter teardown (~0.1 s for cv2 and numpy), nothing is buffered (os.write only)
    "import os, sys; from kinesync.video import _decoder_child; os._exit(_decoder_child(sys.argv[1:]))"
)


def _spin_wait(fd: int, spin_s: float = _SPIN_S) -> None:
    """Return once ``fd`` is readable or ``spin_s`` has passed, polling it (``select`` with no timeout).

    The caller then reads (and blocks only if nothing came). Waking a process blocked in ``read`` on another
    CPU is slow on virtual machines: a pipe round trip between two processes took 140-180 us across the 2
    CPUs of the benchmark machine and 11 us on one CPU. Each side of the channel waits for the other about
    once per frame, so blocking added that latency to nearly every frame (the slower side's wake-up then
    limits both). Polling for up to a couple of frames' time keeps both sides awake while frames flow, and a
    longer wait (the caller busy elsewhere) still ends in a blocking read. Measured on the 320x240 benchmark
    video (decode only, median of 9): blocking 0.86-0.88 x decoding alone, polling with ``sched_yield``
    between polls 0.91, polling alone 0.93-0.94.
    """
    if select.select([fd], [], [], 0)[0]:
        return
    end = time.perf_counter() + spin_s
    while time.perf_counter() < end:
        if select.select([fd], [], [], 0)[0]:
            return


def _read_record(fd: int, n: int) -> bytes | None:
    """The other side's next record of ``n`` bytes (``_spin_wait``, then ``_read_exact``)."""
    _spin_wait(fd)
    return _read_exact(fd, n)


def _read_ints(fd: int) -> list[int] | None:
    """Every int32 record the other side has sent so far, at least one (polling, then blocking, as
    ``_read_record``), or None at end of file: one read for a backlog of freed slots instead of one each."""
    _spin_wait(fd)
    buf = os.read(fd, 64 * _INT.size)
    if not buf:
        return None
    if len(buf) % _INT.size:
        rest = _read_exact(fd, _INT.size - len(buf) % _INT.size)
        if rest is None:
            return None
        buf += rest
    return list(struct.unpack(f"<{len(buf) // _INT.size}i", buf))


def _poll_ints(fd: int) -> list[int]:
    """The int32 records the other side has sent so far, without waiting (empty when there are none, or at
    the end of the pipe: the next blocking read reports that)."""
    if not select.select([fd], [], [], 0)[0]:
        return []
    return _read_ints(fd) or []


def _read_exact(fd: int, n: int) -> bytes | None:
    """Exactly ``n`` bytes from a pipe, or None at end of file."""
    buf = b""
    while len(buf) < n:
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def _caller_cpu() -> int | None:
    """The CPU the calling thread runs on now (Linux: field 39 of /proc/thread-self/stat), or None."""
    try:
        with open("/proc/thread-self/stat", "rb") as f:
            return int(f.read().rsplit(b")", 1)[1].split()[36])
    except (OSError, ValueError, IndexError):
        return None


def _place_apart(pid: int) -> None:
    """Let the decoder process ``pid`` run on every CPU the caller may use except the one it runs on now
    (Linux, at least 2 such CPUs; else nothing changes). The caller itself is left free.

    Without this the scheduler often kept both processes on one CPU (it places a woken process next to the
    one that woke it): sampled during a 320x240 digitisation, both sat on the same CPU in 32 of 40 samples,
    and the digitiser ran 0.54 ms per frame against 0.41 with the decoder kept apart (median of 9).
    """
    if not hasattr(os, "sched_setaffinity"):
        return
    cpu = _caller_cpu()
    try:
        allowed = os.sched_getaffinity(0)
        if cpu is not None and cpu in allowed and len(allowed) >= 2:
            os.sched_setaffinity(pid, allowed - {cpu})
    except OSError:
        pass


def _shared_fd() -> int:
    """An anonymous shared-memory file (no name in /dev/shm, freed when the last process closes it)."""
    if hasattr(os, "memfd_create"):
        return os.memfd_create("kinesync-frames", os.MFD_CLOEXEC)
    tmp = tempfile.TemporaryFile()  # POSIX: already unlinked
    fd = os.dup(tmp.fileno())
    tmp.close()
    return fd


@dataclass
class _Decoder:
    """A decoder process, its shared-memory file and whether its READY record has been read."""

    proc: subprocess.Popen
    shm_fd: int
    ready: bool = False

    def poll_ready(self) -> bool:
        """Read the READY record if it has arrived (never blocks); True when the process is waiting."""
        if not self.ready and self.proc.stdout is not None:
            fd = self.proc.stdout.fileno()
            if select.select([fd], [], [], 0.0)[0]:
                rec = _read_exact(fd, _REC.size)
                self.ready = rec is not None and _REC.unpack(rec)[0] == _READY
        return self.ready

    def close(self) -> None:
        """Close the pipes (the child sees their end and exits), reap the child, close the memory file."""
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                if f is not None:
                    f.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        try:
            os.close(self.shm_fd)
        except OSError:
            pass


def _spawn() -> _Decoder:
    """Start a decoder process (it imports cv2, says READY and waits for a video path)."""
    shm_fd = _shared_fd()
    pkg_root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(x for x in (pkg_root, env.get("PYTHONPATH", "")) if x)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD_CODE, str(shm_fd)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            bufsize=0,
            pass_fds=(shm_fd,),
            env=env,
            close_fds=True,
        )
    except BaseException:
        os.close(shm_fd)
        raise
    return _Decoder(proc, shm_fd)


#: The decoder process waiting for a video, or None: started by :func:`prestart_decoder`, or kept after it
#: served a video (one process at most waits). Taken and put back under ``_WARM_LOCK`` (threads may call
#: ``iter_frames`` at once); a forked child forgets it (the process and its pipes belong to the parent).
_WARM: _Decoder | None = None
_WARM_LOCK = threading.Lock()


def _forget_warm() -> None:
    global _WARM, _WARM_LOCK
    _WARM, _WARM_LOCK = None, threading.Lock()


def _warm_ready() -> bool:
    """Whether a decoder process waits and has started (never blocks)."""
    with _WARM_LOCK:
        return _WARM is not None and _WARM.poll_ready()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_warm)


def _take_warm() -> _Decoder | None:
    """The waiting decoder process (now no longer waiting), or None when there is none alive."""
    global _WARM
    with _WARM_LOCK:
        warm, _WARM = _WARM, None
    if warm is not None and warm.proc.poll() is not None:  # died while waiting
        warm.close()
        return None
    return warm


def _park(dec: _Decoder) -> None:
    """Keep a decoder process that is ready for the next video (or close it when another one waits)."""
    global _WARM
    with _WARM_LOCK:
        keep = _WARM is None and dec.proc.poll() is None
        if keep:
            _WARM = dec
    if not keep:
        dec.close()


def prestart_decoder(*, wait: bool = False, timeout_s: float = 30.0) -> bool:
    """Start the decoder process of the next ``iter_frames`` call now (its start-up then overlaps other work).

    A decoder process costs ~0.2 s (quiet 2-core machine; ~0.4 s under load) to start, mostly importing cv2
    and numpy — more than decoding a whole 250-frame 320x240 video. Call this early in a job that digitises
    several videos: :func:`iter_frames` with ``decoder="auto"`` uses the waiting process once it has
    started (``"process"`` uses it at once, waiting for its start-up if need be), and the process stays,
    waiting, for the next video after each one it served, so only the first pays the start-up. One process
    at most waits; it exits by itself when this process exits (its pipes close) and is stopped by
    :func:`stop_decoder`.

    Parameters
    ----------
    wait : bool, optional
        Return only once the process has started (imported cv2) and waits for a video, or after
        ``timeout_s``; False (default): return at once.
    timeout_s : float, optional
        Longest wait in s with ``wait=True``.

    Returns
    -------
    bool
        True when a decoder process is (now) waiting (with ``wait=True``: started and ready); False on
        platforms without the process decoder, or when it was not ready within ``timeout_s``.
    """
    if not _PROCESS_SUPPORTED:
        return False
    warm = _take_warm() or _spawn()
    _park(warm)
    if not wait:
        return True
    deadline = time.monotonic() + timeout_s
    while not warm.poll_ready():
        if warm.proc.poll() is not None or time.monotonic() > deadline:
            return False
        select.select([warm.proc.stdout], [], [], min(0.05, max(deadline - time.monotonic(), 0.0)))
    return True


def stop_decoder() -> None:
    """Stop the waiting decoder process, if any (idempotent)."""
    warm = _take_warm()
    if warm is not None:
        warm.close()


atexit.register(stop_decoder)


class _ProcessDecoder:
    """Frames of a video decoded by a child process into a shared-memory ring (see ``iter_frames``)."""

    def __init__(self, path: Path, depth: int) -> None:
        self.path = path
        self.depth = depth
        self._dec: _Decoder | None = None
        self._mm: mmap.mmap | None = None
        self._ring: np.ndarray | None = None
        self._healthy = True  # the protocol is in step (the process can serve the next video)
        self._in_video = False  # the path has been sent: the child serves this video until _DONE
        if not path.exists():  # the child would say the same; no process for a missing file
            raise VideoError(f"video '{path}': file does not exist")
        dec = _take_warm()
        self._dec = dec if dec is not None else _spawn()
        self._proc = self._dec.proc
        try:
            assert self._proc.stdin is not None and self._proc.stdout is not None
            self._win = self._proc.stdin.fileno()
            self._rout = self._proc.stdout.fileno()
            if not self._dec.ready:
                kind = self._message()[0]
                if kind != _READY:
                    raise self._unexpected(kind, 0)
                self._dec.ready = True
            _place_apart(self._proc.pid)
            name = os.fsencode(path)
            os.write(self._win, _INT.pack(len(name)) + name)
            self._dec.ready = False  # busy with this video until it says READY again
            self._in_video = True
            kind, h, w, n = self._message()
            if kind != _HEADER:
                raise self._unexpected(kind, 0)
            self.n_reported = n
            size = depth * h * w
            os.ftruncate(self._dec.shm_fd, size)
            self._mm = mmap.mmap(self._dec.shm_fd, size)
            self._ring = np.frombuffer(self._mm, dtype=np.uint8).reshape(depth, h, w)
            os.write(
                self._win,
                struct.pack("<3i", size, _HANDOFF_AT, _HANDOFF_QUIET_RINGS)
                + b"".join(_INT.pack(s) for s in range(depth)),
            )
            first = self._next_frame(0)
            if first is None:  # cannot happen: the child decoded frame 0 before the header
                raise VideoError(f"video '{path}': first frame cannot be decoded")
            self.first = first
        except BaseException:
            self.release()
            raise

    def _message(self) -> tuple[int, int, int, int]:
        rec = _read_record(self._rout, _REC.size)
        if rec is None:
            return (-1, 0, 0, 0)
        kind, a, b, c = _REC.unpack(rec)
        if kind == _ERROR:
            payload = _read_exact(self._rout, a)
            if payload is None:
                self._healthy = False
            try:
                exc = pickle.loads(payload) if payload is not None else None
            except Exception:  # noqa: BLE001 - an unpicklable error still has to reach the caller
                exc = None
            if not isinstance(exc, BaseException):
                exc = VideoError(f"video '{self.path}': the decoder process failed (unreadable error report)")
            raise exc
        return kind, a, b, c

    def _unexpected(self, kind: int, index: int) -> VideoError:
        self._healthy = False
        code = self._proc.poll()
        if kind == -1:
            try:
                code = self._proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                pass
            return VideoError(
                f"video '{self.path}': the decoder process ended unexpectedly before frame {index} "
                f"(exit code {code})"
            )
        return VideoError(f"video '{self.path}': decoder protocol error (message {kind}) at frame {index}")

    def _hand_back(self, slot: int) -> None:
        """Tell the child that ring ``slot`` is free again."""
        try:
            os.write(self._win, _INT.pack(slot))
        except OSError:
            pass  # the child has gone: the next message is an end of file, reported then

    def _next_frame(self, index: int) -> np.ndarray | None:
        kind, a, b, _ = self._message()
        if kind == _FRAME:
            assert self._ring is not None
            gray = self._ring[a].copy()
            self._hand_back(a)
            return gray
        if kind == _PACKET:
            assert self._ring is not None
            gray = _decode_packet(self._ring.reshape(self.depth, -1)[a, :b])
            self._hand_back(a)
            return gray  # None (undecodable): the stream ends here, as when the child fails to decode
        if kind == _END:
            return None
        if kind == _SIZE:
            # Only the shape matters: the caller raises its frame-size error on it.
            return np.broadcast_to(np.uint8(0), (a, b))
        raise self._unexpected(kind, index)

    def frames(self) -> Generator[np.ndarray, None, None]:
        """Frames 1.. in order (frame 0 is ``self.first``)."""
        index = 1
        while (gray := self._next_frame(index)) is not None:
            yield gray
            index += 1

    def _finish(self) -> bool:
        """Tell the child this video is done and read its messages up to READY; True when it is ready."""
        os.write(self._win, _INT.pack(_DONE))
        deadline = time.monotonic() + _DRAIN_TIMEOUT_S
        while True:
            if not select.select([self._rout], [], [], max(deadline - time.monotonic(), 0.0))[0]:
                return False
            rec = _read_exact(self._rout, _REC.size)
            if rec is None:
                return False
            kind, a, _, _ = _REC.unpack(rec)
            if kind == _READY:
                return True
            if kind == _ERROR and _read_exact(self._rout, a) is None:
                return False

    def release(self) -> None:
        """Unmap the ring; keep the process for the next video when it finished this one in step, else stop
        and reap it. Safe to call more than once."""
        dec, self._dec = self._dec, None
        self._ring = None
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # a view is still alive somewhere; the GC frees the mapping later
                pass
            self._mm = None
        if dec is None:
            return
        if not self._in_video:  # failed before the path was sent: the child still waits for one
            if self._healthy and dec.ready:
                _park(dec)
            else:
                dec.close()
            return
        ready = False
        try:
            ready = self._healthy and dec.proc.poll() is None and self._finish()
            if ready:
                os.ftruncate(dec.shm_fd, 0)  # the child has unmapped the ring: free its memory
        except Exception:  # noqa: BLE001 - a broken channel: the process is stopped below
            ready = False
        except BaseException:  # e.g. Ctrl-C while waiting for the child: stop it, then go on unwinding
            dec.close()
            raise
        if ready:
            dec.ready = True
            _park(dec)
        else:
            dec.close()


def _decoder_child(argv: list[str]) -> int:
    """Entry point of the decoder process: argument ``shm_fd``; then videos, one after another, as their
    paths arrive on stdin (protocol above)."""
    out = os.dup(1)
    os.dup2(2, 1)  # stray prints from native libraries go to stderr, not into the channel
    shm_fd, inp = int(argv[0]), 0

    def send(kind: int, a: int = 0, b: int = 0, c: int = 0, payload: bytes = b"") -> None:
        os.write(out, _REC.pack(kind, a, b, c) + payload)

    try:
        while True:
            send(_READY)
            rec = _read_record(inp, _INT.size)
            if rec is None or _INT.unpack(rec)[0] < 0:
                return 0  # the parent has gone or stops this process
            name = _read_exact(inp, _INT.unpack(rec)[0])
            if name is None or not _serve(Path(os.fsdecode(name)), shm_fd, inp, send):
                return 0
    except (BrokenPipeError, OSError):
        return 0  # the parent has gone: nothing to report to


def _await_done(inp: int) -> bool:
    """Skip the parent's records up to _DONE: True, or False when its pipe ended."""
    while (rec := _read_exact(inp, _INT.size)) is not None:
        if _INT.unpack(rec)[0] == _DONE:
            return True
    return False


def _serve(path: Path, shm_fd: int, inp: int, send: Callable[..., None]) -> bool:
    """Decode one video into the ring as the parent frees slots; return after its _DONE (True), or when its
    pipe ended (False). The ring is unmapped before returning."""
    try:
        reader = _GrayReader(path)
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        _send_error(send, exc)
        return _await_done(inp)
    try:
        h, w = reader.first.shape
        send(_HEADER, h, w, reader.n_reported)
        rec = _read_record(inp, _INT.size)
        if rec is None:
            return False
        (size,) = _INT.unpack(rec)
        if size == _DONE:
            return True
        if size <= 0:
            return _await_done(inp)
        rec = _read_record(inp, 2 * _INT.size)
        if rec is None:
            return False
        handoff, quiet_rings = struct.unpack("<2i", rec)
        if not reader.raw:
            handoff = -1  # only independent (MJPG) packets can be decoded by the parent
        mm = mmap.mmap(shm_fd, size)
        ring = np.frombuffer(mm, dtype=np.uint8).reshape(-1, h, w)
        flat = ring.reshape(ring.shape[0], -1)  # (depth, h w): a slot as bytes, for packets
        quiet = quiet_rings * len(flat)  # frames
        gray: np.ndarray | None = reader.first
        packet: np.ndarray | None = None  # the next frame undecoded, for the parent to decode
        free: deque[int] = deque()  # slots the parent has handed back
        sent = full_at = 0  # frames sent; frames sent when the ring was last full (the parent behind)
        try:
            while True:
                if packet is None and gray is not None and gray.shape != (h, w):
                    send(_SIZE, gray.shape[0], gray.shape[1])
                    break
                if not free:
                    recs = _poll_ints(inp)
                    if not recs:  # the ring is full: the parent holds every slot
                        full_at = sent
                        recs = _read_ints(inp)
                    if recs is None:
                        return False
                    if _DONE in recs:
                        return True  # the parent stopped early
                    free.extend(recs)
                slot = free.popleft()
                if packet is None:
                    ring[slot] = gray
                    send(_FRAME, slot)
                else:
                    flat[slot, : packet.size] = packet
                    send(_PACKET, slot, packet.size)
                sent += 1
                packet = None
                if handoff >= 0 and sent - full_at > quiet:
                    # The parent holds at most `handoff` frames: it is about to wait. It gets the next frame
                    # as a packet and decodes it itself while this process decodes the one after. Not while
                    # the parent is the slower side: the ring was full within the last `quiet` frames (or
                    # the video has just started).
                    recs = _poll_ints(inp)
                    if _DONE in recs:
                        return True
                    free.extend(recs)
                    if len(flat) - len(free) <= handoff:
                        packet = reader.read_packet()
                        if packet is None:
                            send(_END)
                            break
                        if packet.size > flat.shape[1]:  # larger than a slot: decoded here
                            gray, packet = _decode_packet(packet), None
                            if gray is None:
                                send(_END)
                                break
                        continue
                gray = reader.read()
                if gray is None:
                    send(_END)
                    break
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            _send_error(send, exc)
        finally:
            del ring, flat
            mm.close()
        return _await_done(inp)
    finally:
        reader.release()


def _send_error(send: Callable[..., None], exc: BaseException) -> None:
    try:
        payload = pickle.dumps(exc)
    except Exception:  # noqa: BLE001 - fall back to a VideoError carrying the text
        payload = pickle.dumps(VideoError(f"{type(exc).__name__}: {exc}"))
    send(_ERROR, len(payload), payload=payload)


# ----------------------------------------------------------------------------------------------------------
# frame times from the container


@dataclass(frozen=True)
class FrameTimes:
    """Container timestamps of a video and whether they are uniform.

    Attributes
    ----------
    times_s : ndarray, shape (N,)
        Presentation time of every frame in s, relative to the first frame (so ``times_s[0] == 0``).
    uniform : bool
        True when every frame lies within ``tol_frames`` frame intervals of the least-squares uniform grid
        ``a + k / fps`` (millisecond rounding of a container's times passes; a dropped or duplicated frame,
        or a variable rate, does not).
    fps : float
        Rate of that grid (``1 / slope``), Hz; NaN for fewer than two frames.
    max_deviation_s : float
        Largest ``|times_s[k] - (a + k / fps)|``, s.
    worst_frame : int
        Index ``k`` of that largest deviation (-1 for fewer than two frames).
    """

    times_s: np.ndarray
    uniform: bool
    fps: float
    max_deviation_s: float
    worst_frame: int = -1


def check_frame_times(
    times_s: np.ndarray, /, *, tol_frames: float = 0.1, source: str = "<array>"
) -> FrameTimes:
    """Validate per-frame timestamps and classify them as uniform or not.

    Parameters
    ----------
    times_s : array_like, shape (N,)
        Presentation time of each frame in decode order, s (any origin).
    tol_frames : float
        Largest deviation from the fitted uniform grid, in frame intervals, that still counts as uniform
        (0.1 frame: 3.3 ms at 30 fps, well above the 1 ms rounding of a 1/1000 s container timescale).
    source : str
        Name of the video, for messages.

    Returns
    -------
    FrameTimes
        Times shifted so that the first frame is at 0 s.

    Raises
    ------
    VideoError
        A timestamp is not finite, or does not increase (goes backwards or repeats); the message names
        the video, the frame and both times.
    """
    t = np.asarray(times_s, dtype=float).ravel()
    if t.size and not np.isfinite(t).all():
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        raise VideoError(f"video '{source}': frame {k} has no valid timestamp ({t[k]})")
    if t.size < 2:
        return FrameTimes(t - t[0] if t.size else t, True, float("nan"), 0.0)
    t = t - t[0]
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0.0)
    if bad.size:
        k = int(bad[0]) + 1
        what = "goes backwards" if dt[k - 1] < 0 else "repeats"
        raise VideoError(
            f"video '{source}': timestamp {what} at frame {k} ({t[k] * 1e3:.3f} ms after "
            f"{t[k - 1] * 1e3:.3f} ms for frame {k - 1}); the container's timing is broken — re-mux or "
            "re-encode the video"
        )
    k = np.arange(t.size, dtype=float)
    slope, intercept = np.polyfit(k, t, 1)
    resid = t - (intercept + slope * k)
    worst = int(np.argmax(np.abs(resid)))
    return FrameTimes(
        times_s=t,
        uniform=bool(abs(resid[worst]) <= tol_frames * slope),
        fps=float(1.0 / slope),
        max_deviation_s=float(abs(resid[worst])),
        worst_frame=worst,
    )


def frame_times_s(path: str | Path, *, tol_frames: float = 0.1) -> FrameTimes:
    """Read the container timestamp of every decodable frame (no rounded fps involved).

    One decoding pass (``CAP_PROP_POS_MSEC`` after each frame: the presentation timestamp FFmpeg attaches
    to the decoded frame). Use :func:`require_uniform` before treating the frames as uniformly sampled.

    Parameters
    ----------
    path : str or Path
        Video file.
    tol_frames : float
        Tolerance of the uniformity check in frame intervals (see :func:`check_frame_times`).

    Returns
    -------
    FrameTimes
        ``times_s`` (N,) s from the first frame, whether they are uniform, the measured rate.

    Raises
    ------
    VideoError
        The video cannot be opened, has no decodable frame, or its timestamps go backwards or repeat.
    """
    p = Path(path)
    reader = _GrayReader(p)  # validates the file and decodes frame 0
    try:
        cap = reader._cap
        times = [cap.get(cv2.CAP_PROP_POS_MSEC)]
        while cap.grab():
            times.append(cap.get(cv2.CAP_PROP_POS_MSEC))
    finally:
        reader.release()
    return check_frame_times(np.asarray(times, float) / 1e3, tol_frames=tol_frames, source=str(p))


def require_uniform(times: FrameTimes, /, *, fps: float | None = None, source: str = "<array>") -> float:
    """Refuse non-uniform frame times; return the frame rate to use for ``time_s = frame / fps``.

    Parameters
    ----------
    times : FrameTimes
        From :func:`frame_times_s` or :func:`check_frame_times`.
    fps : float, optional
        The study's nominal rate for this camera (Hz). When given it must agree with the measured rate within
        0.5 %, else a ``VideoError`` (a 30 fps camera declared 25 in study.yaml, say). A mismatch below that
        (29.97 recorded as 30) is a clock-rate difference that ``kinesync.sync`` can estimate as drift.
    source : str
        Name of the video, for messages.

    Returns
    -------
    float
        ``fps`` when given, else the measured rate (Hz).

    Raises
    ------
    VideoError
        Variable frame rate (with the largest deviation and how to re-encode) or a declared rate that does
        not match the timestamps.
    """
    if not times.uniform:
        k = times.worst_frame
        raise VideoError(
            f"video '{source}': variable frame rate — frame {k} is {times.max_deviation_s * 1e3:.1f} ms "
            f"off the uniform {times.fps:.3f} fps grid that best fits the container's timestamps (more than "
            "a tenth of a frame); the filter and synchronisation need a constant frame rate: re-encode, "
            "e.g. 'ffmpeg -i in.mov -fps_mode cfr -r 30 out.mp4'"
        )
    if fps is not None and math.isfinite(times.fps) and abs(times.fps / fps - 1.0) > 0.005:
        raise VideoError(
            f"video '{source}': timestamps give {times.fps:.3f} fps but {fps:g} fps is declared for this "
            "camera (check fps in study.yaml)"
        )
    return float(fps) if fps is not None else float(times.fps)


#: Largest relative difference between the mean rate of a variable-frame-rate video and the declared rate.
VFR_RATE_TOLERANCE = 0.05


def container_times_s(times: FrameTimes, /, *, fps: float, source: str = "<array>") -> np.ndarray | None:
    """Per-frame times to use for the tracks table: ``None`` for a uniform video, else the container times.

    A uniform video goes through :func:`require_uniform` (same checks, ``time_s = frame / fps`` downstream,
    results unchanged). A variable-frame-rate video (phone) is accepted: its container timestamps, shifted so
    that the first frame is at 0 s, are the frame times on the camera clock. Its mean rate
    ``(N - 1) / times_s[-1]`` must agree with the declared ``fps`` within :data:`VFR_RATE_TOLERANCE` (5 %;
    the filter resamples onto the uniform ``fps`` grid, so the declared rate is the nominal one).

    Parameters
    ----------
    times : FrameTimes
        From :func:`frame_times_s` (timestamps already checked to increase).
    fps : float
        The study's nominal rate for this camera, Hz.
    source : str
        Name of the video, for messages.

    Returns
    -------
    ndarray, shape (N,), or None
        Container time of each frame in s (``[0] == 0``), or ``None`` when the times are uniform.

    Raises
    ------
    VideoError
        A uniform video whose rate does not match ``fps`` (see :func:`require_uniform`), or a variable-rate
        video whose mean rate is more than 5 % off ``fps``.
    """
    if times.uniform:
        require_uniform(times, fps=fps, source=source)
        return None
    t = np.asarray(times.times_s, dtype=float)
    mean_fps = (t.size - 1) / t[-1]
    if abs(mean_fps / fps - 1.0) > VFR_RATE_TOLERANCE:
        raise VideoError(
            f"video '{source}': variable frame rate with a mean of {mean_fps:.3f} fps but {fps:g} fps is "
            "declared for this camera (check fps in study.yaml)"
        )
    return t.copy()


# ------------------------------------------------------------------------------------------ interlaced video


def field_row_offset_px(index: int | np.ndarray, first: str) -> int | np.ndarray:
    """Frame row of row 0 of a field image from :func:`split_fields`, i.e. the row parity of field
    ``index`` (2k + j, j = 0 exposed first): 0 for the top field (rows 0, 2, ..), 1 for the bottom. Add it
    to a ``v_px`` measured in the field's image to get the frame's pixel coordinate."""
    if first not in FIELD_ORDERS:
        raise ValueError(f"field order must be one of {FIELD_ORDERS}, not {first!r}")
    return (np.asarray(index) % 2) ^ (1 if first == "bottom_first" else 0)


def split_fields(
    frames: Iterator[tuple[int, np.ndarray]], *, first: str, source: str = "<frames>"
) -> Iterator[tuple[int, np.ndarray]]:
    """Split interlaced frames into their two fields, in exposure order, each line-doubled to frame height.

    An interlaced camera exposes the even and the odd rows of a frame half a frame apart, so a moving marker
    shows twice, as two half-height combs. Each field is taken apart and its missing rows filled by the
    mean of the rows above and below (linear "bob"; the intensity-weighted centroid of a spot is unchanged
    by it): field image row y shows frame row ``y + field_row_offset_px(index, first)``; the field images
    are samples at twice the frame rate.

    Parameters
    ----------
    frames : iterator of (index, ndarray (H, W) uint8)
        Frames as :func:`iter_frames` yields them (H even). Closed when this generator is closed.
    first : {"top_first", "bottom_first"}
        The field exposed first (:data:`FIELD_ORDERS`).
    source : str
        The video, for messages.

    Yields
    ------
    index : int
        Field index ``2 k + j`` of frame k, j = 0 for the field exposed first.
    image : ndarray of uint8, shape (H, W)
        The field, line-doubled.

    Raises
    ------
    VideoError
        An odd frame height (no interlaced format has one).
    ValueError
        Unknown ``first``.
    """
    field_row_offset_px(0, first)  # checks ``first`` before the first frame is read
    try:
        for k, frame in frames:
            if frame.shape[0] % 2:
                raise VideoError(
                    f"video '{source}' frame {k}: an interlaced frame needs an even height, got "
                    f"{frame.shape[0]} rows"
                )
            for j in (0, 1):
                index = 2 * k + j
                field = frame[int(field_row_offset_px(index, first)) :: 2]
                yield index, _line_double(field)
    finally:
        close = getattr(frames, "close", None)
        if close is not None:
            close()


def _line_double(field: np.ndarray) -> np.ndarray:
    """(2h, W) uint8 from a field (h, W): its rows at the even rows, the mean of two neighbours between
    (the last row repeats the field's last)."""
    image = np.empty((2 * field.shape[0], field.shape[1]), np.uint8)
    image[0::2] = field
    image[1:-1:2] = cv2.addWeighted(field[:-1], 0.5, field[1:], 0.5, 0.0)
    image[-1] = field[-1]
    return image


def field_times_s(frame_times: np.ndarray, fps: float) -> np.ndarray:
    """Times (2N,) s of the fields of frames at ``frame_times`` (N,) s: each frame's second field half a
    nominal frame interval (``0.5 / fps``) after its first."""
    t = np.asarray(frame_times, dtype=float).ravel()
    return (t[:, None] + np.array([0.0, 0.5 / float(fps)])[None, :]).ravel()


def comb_fraction(frames: Iterable[np.ndarray], *, min_imbalance: float = 0.6) -> tuple[float, int]:
    """How interlaced frames look: the fraction of bright spots whose light lies in one field's rows only.

    A marker that moved between an interlaced frame's two fields shows as two combs, each on every other
    row; a spot of a progressive frame, however small, spreads over neighbouring rows of both parities.
    Per frame: a white top-hat (disc of 4 px x width / 320 radius) leaves the bright spots, the pixels
    above ``max(median + 8 MAD, 12)`` grey levels are grown by a row up and down, and each connected
    region's top-hat light is summed over its even and over its odd rows: imbalance
    ``|even - odd| / (even + odd)``. Measured on rendered videos, first 25 frames: 18-28 % of the
    spots above 0.6 in interlaced walks at 640x480, at most 2.2 % in 297 progressive walks and rods
    (160x120 to 640x480; blur, noise, JPEG 60); slow interlaced rods give 0 too, their two combs overlapping
    into one region.

    Parameters
    ----------
    frames : iterable of ndarray, shape (H, W) uint8
    min_imbalance : float
        A spot at or above this imbalance counts as combed.

    Returns
    -------
    fraction : float
        Combed spots / spots (0 without spots).
    n_spots : int
    """
    combed = total = 0
    kernel: np.ndarray | None = None
    for gray in frames:
        if kernel is None:
            k = 2 * round(4 * gray.shape[1] / 320.0) + 1
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        light = cv2.morphologyEx(gray, cv2.MORPH_TOPHAT, kernel)
        med = float(np.median(light))
        mad = 1.4826 * float(np.median(np.abs(light.astype(np.float32) - med)))
        region = cv2.dilate((light > max(med + 8.0 * mad, 12.0)).astype(np.uint8), np.ones((3, 1), np.uint8))
        n, labels = cv2.connectedComponents(region, connectivity=8)
        if n <= 1:
            continue
        w = np.where(region > 0, light, 0).astype(np.float64)
        even = np.bincount(labels[0::2].ravel(), weights=w[0::2].ravel(), minlength=n)[1:]
        odd = np.bincount(labels[1::2].ravel(), weights=w[1::2].ravel(), minlength=n)[1:]
        imbalance = np.abs(even - odd) / np.maximum(even + odd, 1e-9)
        combed += int(np.count_nonzero(imbalance >= min_imbalance))
        total += n - 1
    return (combed / total if total else 0.0), total
