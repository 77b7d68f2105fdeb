"""Digitising: sub-pixel marker detection, frame-to-frame tracking and labelling, calibration clicks.

Public functions (design.md): :func:`detect_blobs` (from :mod:`kinesync.digitise_blobs`),
:func:`digitise_markers` (gait or rod trial -> tracks table) and :func:`digitise_calibration` (static
calibration trial + approximate clicks -> matched control points). Both read the video once, streaming.
"""

from __future__ import annotations

import functools
import itertools
import math
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.interpolate import PchipInterpolator, make_smoothing_spline

from kinesync.deblend import fit_spot_pair, fit_spot_width
from kinesync.digitise_blobs import SUBPIXEL_METHODS, Blobs, detect_blobs, detect_blobs_near
from kinesync.digitise_track import (
    GAIT_MARKERS,
    WITHHELD,
    SlotTracker,
    ambiguous_labels,
    label_slots,
    select_initial,
    walking_direction,
)
from kinesync.errors import TrackError, VideoError
from kinesync.manual import TRACK_COLUMNS
from kinesync.subpixel import (
    INTEGRATED_MAX_SMOOTHING_PX,
    MAX_AREA_PX,
    crowded,
    cut_patches,
    fit_patches,
    fit_spot_pairs,
    patch_half_px,
    smoothing_sigma_px,
    within_reach,
)
from kinesync.video import (
    FIELD_ORDERS,
    comb_fraction,
    field_row_offset_px,
    field_times_s,
    iter_frames,
    open_video,
    split_fields,
)

__all__ = [
    "Blobs",
    "detect_blobs",
    "digitise_markers",
    "digitise_calibration",
    "field_phase",
    "unlock_field_rows",
    "GAIT_MARKERS",
]

ProgressFn = Callable[[int, int], None]
CALIB_COLUMNS = ["point", "u_px", "v_px", "quality", "n_frames", "click_distance_px"]


# Close pairs (px at 320 px width, scaled): markers ~2-4 px across merge below ~4 px; a lone blob within
# _PAIR_PX of two slots' predictions is not reported (SlotTracker.pair_px); a close pair's labels are kept
# only when swapping them costs >= _AMBIGUOUS_GAIN_PX of foot geometry (measured on the recorded walk's
# right camera: 0.08-0.9 px in the frames where heel and ankle lie 3.1-3.4 px apart and the geometry
# prefers the wrong labels, 2.5-4.4 px where it is right).
_PAIR_PX = 6.0
_AMBIGUOUS_GAIN_PX = 1.5
#: Blobs less round than this (minor/major axis ratio) keep their weighted centroid: the Gaussian fit's
#: patch covers a round spot, and on a streak (a fast marker under a long shutter) it fits a piece of it
#: (1.0 px off on a rendered 1/50 s walk where the centroid was 0.06 px off).
REFINE_MIN_ROUNDNESS = 0.6
_MAX_BACKTRACK_FRAMES = 250  # frames before the tracker's start kept to track backwards (memory)
#: _resolve_shared: a blob that slots which found nothing share is one marker's when its flux (area, where
#: the flux is unknown) is below this times the larger of their typical ones (two equal spots overlapping
#: by less than 3/4 of one, centres more than ~0.4 radii apart, are above it).
_SHARED_FLUX_FACTOR = 1.25


def _auto(value: float | None, default: float) -> float:
    return float(default) if value is None else float(value)


def _min_area(value: float | None, scale: float) -> float:
    """Smallest blob area: given, or 3 px at 320 px width and above, 3 s^2 rounded (at least 1) in narrower
    videos, whose markers are imaged as small (160x120: 1 px, where 3 lost every far control point)."""
    return _auto(value, min(3.0, max(1.0, round(3.0 * scale * scale))))


def _ksize(value: int | None, scale: float) -> int:
    """Background kernel: given, or 7 px at 320 px width scaled with the width (odd)."""
    return int(value) if value is not None else int(round(7 * scale)) | 1


def _detect_kwargs(
    threshold_sigma: float,
    min_area_px: float,
    max_area_px: float,
    min_peak_sigma: float,
    background_ksize: int,
    subpixel: str,
) -> dict:
    if subpixel not in SUBPIXEL_METHODS:
        raise TrackError(f"digitise: subpixel must be one of {list(SUBPIXEL_METHODS)}, got {subpixel!r}")
    return {
        "threshold_sigma": threshold_sigma,
        "min_area_px": min_area_px,
        "max_area_px": max_area_px,
        "min_peak_sigma": min_peak_sigma,
        "background_ksize": background_ksize,
        "subpixel": subpixel,
    }


def _open_scaled(
    path: str | Path,
    threshold_sigma: float,
    min_area_px: float | None,
    max_area_px: float | None,
    min_peak_sigma: float,
    background_ksize: int | None,
    subpixel: str,
):
    """Open the video; detection options with the px ones scaled by image width / 320 when left as None."""
    info = open_video(path)
    s, det = _scaled(
        info.width_px, threshold_sigma, min_area_px, max_area_px, min_peak_sigma, background_ksize, subpixel
    )
    return info, s, det


def _scaled(
    width_px: int,
    threshold_sigma: float,
    min_area_px: float | None,
    max_area_px: float | None,
    min_peak_sigma: float,
    background_ksize: int | None,
    subpixel: str,
) -> tuple[float, dict]:
    """Scale s = width / 320 and the detection options, the px ones scaled by s when left as None."""
    s = width_px / 320.0
    det = _detect_kwargs(
        threshold_sigma,
        _min_area(min_area_px, s),
        _auto(max_area_px, 150 * s * s),
        min_peak_sigma,
        _ksize(background_ksize, s),
        subpixel,
    )
    return s, det


def digitise_markers(
    path: str | Path,
    *,
    markers: Sequence[str],
    kind: str,
    fps: float,
    threshold_sigma: float = 6.0,
    min_area_px: float | None = None,
    max_area_px: float | None = None,
    min_peak_sigma: float = 10.0,
    background_ksize: int | None = None,
    subpixel: str = "gaussian",
    gate_px: float | None = None,
    gate_growth_px: float | None = None,
    max_gate_px: float | None = None,
    search_margin_px: float | None = None,
    window_gate_px: float | None = None,
    full_search_every: int = 100,
    reacquire_every: int = 5,
    min_found_fraction: float = 0.5,
    rarely_found: str = "raise",
    deblend: bool = True,
    switch_cost_px: float | None = None,
    progress: ProgressFn | None = None,
    progress_every: int = 250,
    frame_times_s: np.ndarray | None = None,
    fields: str | None = None,
    retry_small: bool = True,
) -> pd.DataFrame:
    """Detect, track and label the markers of one video.

    Options in px left at None are scaled with the image width relative to 320 px (markers ~2-4 px across
    at 320x240): ``min_area_px`` 3 (below 320 px 3 s^2 rounded, at least 1), ``max_area_px`` 150 s^2,
    ``background_ksize`` 7 s, ``gate_px`` 8 s, ``gate_growth_px`` 3 s, ``max_gate_px`` 30 s,
    ``search_margin_px`` 5 s, ``window_gate_px`` 16 s, ``switch_cost_px`` 2 s, with s = width / 320.

    Parameters
    ----------
    path : str or Path
        Video of one camera of one trial.
    markers : sequence of str
        Marker names in study order. ``kind="gait"``: the six right-side markers in any order, named
        shoulder, hip, knee, ankle, heel, toe. ``kind="rod"``: two names, the first is end A, the second
        end B.
    kind : {"gait", "rod"}
        Gait: labels from body geometry (upper three by image height; foot group heel = back end, toe = front
        end along the walking direction detected from the data, ankle the remaining one), temporally
        consistent (Viterbi over per-frame permutations). Rod: A is the end with smaller v when the rod image
        is more vertical than horizontal, else the end with smaller u (majority over frames), then tracking.
    fps : float
        Camera frame rate in frames per second; ``time_s = frame / fps`` (the camera's own clock).
    threshold_sigma, min_area_px, max_area_px, min_peak_sigma, background_ksize, subpixel
        Blob detection options, see :func:`detect_blobs` (``subpixel="gaussian"``: centroids refined by a
        Gaussian peak fit; ``"centroid"``: intensity-weighted centroids only).
    gate_px : float
        Largest distance in px between predicted and detected position one frame after a sighting.
    gate_growth_px : float
        Gate growth in px per frame a marker has been missing (up to ``max_gate_px``).
    max_gate_px : float
        Largest gate in px.
    search_margin_px : float
        Margin in px added to the gate for the half-size of the windows searched around the predictions (room
        for the blob itself, motion blur included).
    window_gate_px : float
        Largest gate searched in windows (larger gates of markers missing for a while are only searched in
        full-frame searches).
    full_search_every : int
        The whole frame is searched (and the noise level re-estimated) every this many frames.
    reacquire_every : int
        While a marker is lost, every this many frames the whole frame is searched for a complete, plausible
        marker set, which re-identifies all markers (also done in the frame after the start).
    min_found_fraction : float
        A marker found in fewer than this fraction of the video's frames raises ``TrackError``. Frames in
        which it was seen merged with a close marker (below) count as found for this check.
    rarely_found : {"raise", "warn"}
        What a marker found in fewer than ``min_found_fraction`` of the frames does: raise ``TrackError``, or
        warn (``UserWarning``, same message) and keep the frames where it was found (a rig of three or more
        cameras, where the others reconstruct it). A marker never found raises either way.
    deblend : bool
        Tell two merged foot markers apart by a two-spot fit where resolvable (see Notes); False: both are
        reported missing wherever merged.
    switch_cost_px : float
        Penalty of a label change between consecutive frames, in px of geometric order violation.
    progress : callable(frames_done, n_frames), optional
        Called every ``progress_every`` frames and once at the end (``n_frames`` as the container reports, or
        -1).
    frame_times_s : ndarray, shape (N,), optional
        Container time of every frame in s (camera clock, first frame at 0) for a variable-frame-rate video
        (:func:`kinesync.video.container_times_s`); ``time_s`` then holds these times instead of
        ``frame / fps``. ``None`` (default): ``time_s = frame / fps``.
    fields : {None, "top_first", "bottom_first"}
        Interlaced video: each frame is split into its two fields (:func:`kinesync.video.split_fields`,
        the named one exposed first), which are tracked as images at ``2 fps``: the table's ``frame`` is
        then the field index (2k, 2k + 1 in frame k), ``time_s = field / (2 fps)`` (or the container time
        of the frame, plus half a frame for its second field), ``v_px`` in the frame's pixel coordinates.
        None (default): progressive frames. A field order the tracks contradict (reversed, or a progressive
        video) raises ``TrackError`` (:func:`field_phase`).
    retry_small : bool, default True
        With ``min_area_px`` left at None: when the markers are imaged so small that it loses them (their
        median area below twice ``min_area_px`` and some marker found in under 90 % of the frames,
        :func:`_small_markers`), the video is tracked again with ``min_area_px=1`` and that result is
        returned if it has at least as many rows of the markers' own; a ``UserWarning`` says so. False (or
        ``min_area_px`` given): only the warning, naming ``digitise.min_area_px: 1``. Measured (workflow,
        2026-12-21): a walk with 18 mm markers, noise 4 and JPEG 70 at 320x240 1.09 -> 0.66 mm (markers
        per frame 0.95 -> 1.00), a 4-stride walk filmed from 6 m 3.23 -> 2.01 mm (0.97 -> 0.99); in 38
        other studies (76 walks) it did not fire, so nothing changed there.

    Returns
    -------
    DataFrame
        Columns ``frame`` (int64), ``time_s``, ``marker``, ``u_px``, ``v_px``, ``quality`` (0..1),
        ``area_px``, ``pair_midpoint`` (bool); one row per frame (field) in which the marker was found
        (never invented), sorted by (marker in the given order, frame); and, with ``pair_midpoint`` True, a
        row per frame in which it was not found but merged with, or not told apart from, one other foot
        marker: the pair's midpoint, a stand-in that the filter uses only for a marker its own rows leave
        without a track (see Notes).

    Notes
    -----
    Merged markers: where two markers' images merge (e.g. heel behind the ankle on the line of sight) the
    blob's centroid lies between them. Two foot markers that both found nothing while one unclaimed blob
    lies within both their gates are told apart by a two-spot fit of the raw grey levels
    (:func:`kinesync.deblend.fit_spot_pair`, spot width measured on up to three isolated markers of the same
    frame) where the fit resolves them (at least 1.5 spot widths apart, clearly better than one elliptical
    spot, centres within 0.25 px standard error and within the slots' gates). Otherwise a blob that two
    close slots could claim (``SlotTracker.pair_px``, 6 px x s) gives both markers no row in that frame, as
    does a close foot pair whose labels the geometry cannot tell apart (swapping them changes the foot
    cost by < 1.5 px x s, :func:`kinesync.digitise_track.ambiguous_labels`): a gap, never a position
    between them or a swap. Touching markers split apart by :func:`detect_blobs` are kept. A blob that
    such slots share while it carries one marker's light (the other hidden: heel and ankle on one line of
    sight) goes, after labelling, to the marker whose track passes through it (:func:`_resolve_shared`).
    Where two markers' light is merged in one blob, or a close pair's labels cannot be told, both get a
    ``pair_midpoint`` row at the blob's centroid (the pair's midpoint; :func:`_pair_midpoints`): a camera that
    sees ankle and heel on one line of sight for most of a walk gives no track of either otherwise.

    Frames before the start: tracking starts at the first frame with a complete, plausible marker set;
    up to 250 frames before it are kept (memory bounded: 250 frames of pixels, whatever the video's length;
    the video is still read once) and tracked backwards from the start frame, with the forward tracker's
    velocity reversed. Older frames stay missing.

    Raises
    ------
    VideoError
        The video cannot be read (see :func:`kinesync.video.iter_frames`).
    TrackError
        A marker is never found or found in fewer than ``min_found_fraction`` of the frames (with
        ``rarely_found="raise"``); wrong marker set.
    ValueError
        Unknown ``rarely_found``.
    """
    call = dict(locals())  # the arguments, for a second pass with min_area_px=1 (retry_small)
    path = Path(path)
    if rarely_found not in ("raise", "warn"):
        raise ValueError(f"rarely_found must be 'raise' or 'warn', not {rarely_found!r}")
    names = list(markers)
    if kind == "gait":
        if sorted(names) != sorted(GAIT_MARKERS):
            unknown = [m for m in names if m not in GAIT_MARKERS]
            absent = [m for m in GAIT_MARKERS if m not in names]
            raise TrackError(
                f"video '{path}': gait needs the markers {list(GAIT_MARKERS)} (the study's `markers`), "
                f"got {names}"
                + (f"; the digitiser cannot find {unknown}" if unknown else "")
                + (f"; missing {absent}" if absent else "")
            )
        groups = [[3, 4, 5]]
        sets = [[0, 1, 2], [3, 4, 5]]
    elif kind == "rod":
        if len(names) != 2:
            raise TrackError(f"video '{path}': a rod has two markers (A, B), got {names}")
        groups = []
        sets = [[0, 1]]
    else:
        raise TrackError(f"video '{path}': unknown trial kind {kind!r} (expected 'gait' or 'rod')")
    if not fps > 0:
        raise TrackError(f"video '{path}': fps must be positive, got {fps}")
    if fields is not None and fields not in FIELD_ORDERS:
        raise ValueError(f"fields must be None or one of {FIELD_ORDERS}, not {fields!r}")
    n_slots = len(names)
    # Frame 0 is read first (its width scales the options): the decoder (thread or process) then decodes
    # ahead while the tracker is set up. The container's frame count is read only for ``progress``.
    stream = iter_frames(path)
    if fields is not None:
        stream = split_fields(stream, first=fields, source=str(path))
    head = next(stream)
    try:
        s, det = _scaled(
            head[1].shape[1],
            threshold_sigma,
            min_area_px,
            max_area_px,
            min_peak_sigma,
            background_ksize,
            subpixel,
        )
        n_reported = open_video(path).n_frames if progress is not None else -1
        if fields is not None and n_reported > 0:
            n_reported *= 2
    except BaseException:
        close = getattr(stream, "close", None)  # a generator (iter_frames): release the video now
        if close is not None:
            close()
        raise
    gate_px = _auto(gate_px, 8.0 * s)
    search_margin_px = _auto(search_margin_px, 5.0 * s)
    window_gate_px = _auto(window_gate_px, 16.0 * s)
    switch_cost_px = _auto(switch_cost_px, 2.0 * s)
    pair_px = _PAIR_PX * s
    tracker = SlotTracker(
        n_slots,
        groups=groups,
        pair_px=pair_px,
        gate_px=gate_px,
        gate_growth_px=_auto(gate_growth_px, 3.0 * s),
        max_gate_px=_auto(max_gate_px, 30.0 * s),
    )
    # line-doubled field images are not round spots: they keep the three-point fit (unlock_field_rows)
    rows = _SlotRows(n_slots, refine=det["subpixel"] == "gaussian", integrated=fields is None)
    det = {**det, "subpixel": "centroid"}  # tracking uses centroids; the tracks are refined in batches (rows)
    det_near = {k: v for k, v in det.items() if k != "subpixel"}
    noise = (float("nan"), float("nan"))
    n_frames = 0
    every = max(int(full_search_every), 1)
    report_every = max(int(progress_every), 1)
    max_blobs = 0
    started = False  # once a slot has been seen, the tracker stays initialised

    def step(trk: SlotTracker, index: int, gray: np.ndarray) -> tuple[Blobs, np.ndarray, np.ndarray | None]:
        """One tracking frame (windows around the predictions, full-frame searches to re-acquire): the
        blobs, the slots' match and the blob slots that found nothing share (:func:`_lost_pair_blob`)."""
        nonlocal noise
        pred, gate = trk.predict(index)
        if trk.steady_at == index - 1:  # every slot found in the previous frame, velocity known
            half = math.ceil(min(trk.gate_px, window_gate_px) + search_margin_px)  # the gates are gate_px
            lost = reacq = False
        else:
            half = math.ceil(min(float(gate.max()), window_gate_px) + search_margin_px)
            lost = bool((trk.last < index - 1).any())
            reacq = lost or not trk.vel_known.all()  # a slot just started or not seen in the previous frame
        if index % every == 0 or (reacq and (not lost or index % reacquire_every == 0)):
            blobs = detect_blobs(gray, **det)
            noise = (0.7 * noise[0] + 0.3 * blobs.pedestal, 0.7 * noise[1] + 0.3 * blobs.sigma)
            pick = select_initial(blobs, kind=kind, n_markers=n_slots) if reacq else None
            slot_pick = None
            if pick is not None:
                slot_pick = trk.reacquire(
                    index, blobs.uv_px[pick], blobs.area_px[pick], blobs.peak[pick], sets, blobs.flux[pick]
                )
            if slot_pick is not None:
                return blobs, pick[slot_pick], None
        else:
            blobs = detect_blobs_near(gray, pred, half_px=half, noise=noise, **det_near)
        pred, gate = trk.register_groups(index, blobs, pred, gate)  # a group with no known motion: laid on
        match = trk.update(index, blobs, pred=pred, gate=gate)
        if trk.steady_at == index:  # every slot found: nothing to tell apart or to look for
            return blobs, match, None
        if deblend:
            blobs, match = _deblend(trk, index, gray, blobs, match, pred, gate)
        if det_near["min_area_px"] > 1 and (match == -1).any():
            blobs, match = _small_spots(trk, index, gray, blobs, match, pred, gate, half, noise, det_near)
        return blobs, match, _lost_pair_blob(trk, blobs, match, pred, gate)

    # Frames before the start (fewer than a complete marker set apart) are kept, at most
    # _MAX_BACKTRACK_FRAMES of them (memory bounded whatever the video's length, the video read once), and
    # tracked backwards from the start frame once the tracker has also seen the frame after the start (its
    # velocity, reversed, starts the backward tracker); older frames stay missing.
    before: deque[np.ndarray] = deque(maxlen=_MAX_BACKTRACK_FRAMES)
    back: tuple[np.ndarray, ...] | None = None
    first: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = (
        None  # start frame and measurements
    )
    n_skipped = 0
    for index, gray in itertools.chain([head], stream):
        n_frames = index + 1
        if not started:
            blobs = detect_blobs(gray, **det)
            noise = blobs.noise
            max_blobs = max(max_blobs, len(blobs))
            pick = select_initial(blobs, kind=kind, n_markers=n_slots)
            if pick is None:
                if len(before) == before.maxlen:
                    n_skipped += 1
                before.append(gray)
                continue
            tracker.start(index, blobs.uv_px[pick], blobs.area_px[pick], blobs.peak[pick], blobs.flux[pick])
            started = tracker.initialised
            if before:
                first = (index, blobs.uv_px[pick], blobs.area_px[pick], blobs.peak[pick], blobs.flux[pick])
            match, shared = pick, None
        else:
            blobs, match, shared = step(tracker, index, gray)
        rows.add(None if match is None or len(blobs) == 0 else blobs, match, gray, shared)
        if first is not None and index > first[0]:
            back = _track_backwards(before, first, tracker, step, rows_like=rows)
            first = None
            before.clear()
        if progress is not None and n_frames % report_every == 0:
            progress(n_frames, n_reported)
    if first is not None:  # the video ended at the start frame
        back = _track_backwards(before, first, tracker, step, rows_like=rows)
    if progress is not None:
        progress(n_frames, n_reported)
    if not tracker.initialised:
        raise TrackError(
            f"video '{path}': markers {names} were never found: no frame of {n_frames} shows a complete, "
            f"plausible set of {n_slots} markers (at most {max_blobs} blobs detected in a frame)"
            + (_interlace_hint(path) if fields is None else "")
        )
    slots_uv, slots_q, slots_a = rows.arrays()  # (T, M, 2), (T, M), (T, M)
    slots_w = rows.withheld()  # (T, M)
    slots_s = rows.shared()  # (T, M, 5)
    if back is not None:  # frames before the start: skipped (missing), then tracked backwards
        gap = np.full((n_skipped, n_slots), np.nan)
        slots_uv = np.concatenate([np.full((n_skipped, n_slots, 2), np.nan), back[0], slots_uv])
        slots_q = np.concatenate([gap, back[1], slots_q])
        slots_a = np.concatenate([gap, back[2], slots_a])
        slots_w = np.concatenate([np.zeros((n_skipped, n_slots), bool), back[3], slots_w])
        slots_s = np.concatenate([np.full((n_skipped, n_slots, 5), np.nan), back[4], slots_s])
    src = label_slots(
        slots_uv, kind=kind, switch_cost_px=switch_cost_px, margin_px=0.5 * s
    )  # (T, M) label -> slot
    t_idx = np.arange(slots_uv.shape[0])[:, None]
    labelled, lab_q, lab_a = slots_uv[t_idx, src], slots_q[t_idx, src], slots_a[t_idx, src]
    lab_shared = slots_s[t_idx, src]  # (T, M, 5) per label
    # Close foot markers whose labels the geometry cannot tell apart in a frame: missing, not maybe swapped.
    amb = ambiguous_labels(
        labelled,
        kind=kind,
        direction=walking_direction(slots_uv),
        pair_px=pair_px,
        min_gain_px=_AMBIGUOUS_GAIN_PX * s,
        margin_px=0.5 * s,
    )
    stand_in = _pair_midpoints(labelled, lab_q, amb, lab_shared)  # (T, M, 4), before amb is dropped
    labelled[amb] = np.nan
    _resolve_shared(labelled, lab_q, lab_a, lab_shared, pair_px=pair_px)
    merged = slots_w[t_idx, src] | amb  # (T, M) seen, but merged with (or not told from) another marker
    order = list(GAIT_MARKERS) if kind == "gait" else names
    times = None
    if fields is not None:  # field images are line-doubled: row y shows frame row y + its field's parity
        offset = field_row_offset_px(np.arange(labelled.shape[0]), fields)[:, None]
        labelled[..., 1] += offset
        stand_in[..., 1] += offset
        _check_field_order(path, labelled, fields)
        labelled[..., 1] = unlock_field_rows(labelled[..., 1], fields)
        stand_in[..., 1] = unlock_field_rows(stand_in[..., 1], fields)
    if frame_times_s is not None:
        times = np.asarray(frame_times_s, dtype=float).ravel()
        if fields is not None:
            times = field_times_s(times, fps)
        if times.size < n_frames:
            raise VideoError(f"video '{path}': {times.size} frame times given for {n_frames} decoded frames")
    small = _small_markers(labelled, lab_a, order, det_near["min_area_px"])
    retry = small is not None and retry_small and min_area_px is None
    try:
        table = _tracks_table(
            path,
            names,
            order,
            labelled,
            lab_q,
            lab_a,
            fps=fps * (1 if fields is None else 2),
            min_found_fraction=min_found_fraction,
            rarely_found=rarely_found,
            times_s=times,
            merged=merged,
            stand_in=stand_in,
            hint=(lambda: _interlace_hint(path)) if fields is None else None,
        )
    except TrackError:
        if not retry:
            raise
        table = None  # found too rarely: perhaps not with min_area_px=1
    if small is None:
        return table
    typical, short = small
    what = (
        f"video '{path}': the markers are imaged at about {typical:g} px (less than "
        f"{_SMALL_MARKER_FACTOR:g} x digitise.min_area_px = {det_near['min_area_px']:g}) and {short} were "
        f"found in under {_SMALL_MARKER_FOUND:.0%} of the frames: markers this small drop below min_area_px "
        "from frame to frame"
    )
    if not retry:
        warnings.warn(
            f"{what}; digitise.min_area_px: 1 tracks them (README, troubleshooting)", UserWarning, 2
        )
        return table
    n_first = 0 if table is None else int((~table["pair_midpoint"]).sum())
    try:
        again = digitise_markers(**{**call, "min_area_px": 1.0, "retry_small": False})
    except TrackError:
        if table is None:
            raise
        again = None
    n_again = -1 if again is None else int((~again["pair_midpoint"]).sum())
    keep = again is not None and n_again >= n_first
    warnings.warn(
        f"{what}; tracked again with min_area_px 1: {n_first} -> {max(n_again, 0)} rows, "
        + ("kept" if keep else "the first kept"),
        UserWarning,
        2,
    )
    return again if keep else table


#: _small_markers: markers whose median area is below this times min_area_px count as small, and a
#: marker found in fewer than _SMALL_MARKER_FOUND of the frames as often lost.
_SMALL_MARKER_FACTOR = 2.0
_SMALL_MARKER_FOUND = 0.9


def _small_markers(
    uv_px: np.ndarray, area_px: np.ndarray, names: list[str], min_area_px: float
) -> tuple[float, list[str]] | None:
    """(median area px, markers often lost) when the markers are imaged so small that ``min_area_px``
    loses them: the median area of the found rows of ``uv_px`` (T, M, 2) / ``area_px`` (T, M) is below
    ``_SMALL_MARKER_FACTOR`` x ``min_area_px`` and some marker (``names``, the columns' order) is found in
    fewer than ``_SMALL_MARKER_FOUND`` of the frames; else None (and always with ``min_area_px`` <= 1).

    Over 305 tracks of the benchmark's sweep and 16 new rendered studies (2026-12-21) it held on two
    studies only, where ``min_area_px: 1`` helped: 18 mm markers with noise 4 and JPEG 70 (walks 1.3-1.7 ->
    0.67-0.68 mm) and a 3-stride walk whose far end shows the feet at 1-4 px (2.5-2.8 -> 1.5 mm, markers
    per frame 0.84-0.88 -> 0.96-0.99). Studies with 15 mm markers that were tracked completely at median
    area 4 px do not meet it. :func:`digitise_markers` then tracks the video again with ``min_area_px=1``
    (``retry_small``).
    """
    found = np.isfinite(uv_px).all(axis=2)
    if min_area_px <= 1 or not found.any():
        return None
    typical = float(np.median(area_px[found]))
    frac = found.mean(axis=0)
    short = [n for n, f in zip(names, frac.tolist(), strict=True) if f < _SMALL_MARKER_FOUND]
    if typical < _SMALL_MARKER_FACTOR * min_area_px and short:
        return typical, short
    return None


#: Frame displacements of at least this many px (``|x[2k + 2] - x[2k]|``) time the second field
#: (:func:`field_phase`); at least _FIELD_PHASE_MIN_SAMPLES of them are needed to judge the field order.
_FIELD_PHASE_MIN_PX = 1.0
_FIELD_PHASE_MIN_SAMPLES = 20


def _lost_pair_blob(
    trk: SlotTracker, blobs: Blobs, match: np.ndarray, pred: np.ndarray, gate: np.ndarray
) -> np.ndarray | None:
    """(M, 5) u, v px, area px, flux ratio and quality of the unclaimed blob that two or more slots which
    found nothing in this frame share, NaN for the other slots; None when there is none.

    Each slot that found nothing (``match`` < 0: missing or ``WITHHELD``) with a prediction takes the
    nearest unclaimed blob within its gate; a blob so taken by two or more slots whose predictions lie
    within ``trk.pair_px`` of each other is recorded for them, with its flux over the larger of their
    typical fluxes (areas where a flux is unknown; NaN where neither is known): the blob of one of them
    (the other hidden) or of both merged, told apart after labelling (:func:`_resolve_shared`).
    """
    lost = np.flatnonzero((match < 0) & np.isfinite(pred).all(axis=1))
    if lost.size < 2 or len(blobs) == 0:
        return None
    claimed = np.zeros(len(blobs), bool)
    claimed[match[match >= 0]] = True
    d = np.hypot(*(blobs.uv_px[None, :, :] - pred[lost][:, None, :]).transpose(2, 0, 1))  # (L, B)
    d[(d > gate[lost][:, None]) | claimed[None, :]] = np.inf
    k = np.argmin(d, axis=1)
    ok = np.isfinite(d[np.arange(lost.size), k])
    out: np.ndarray | None = None
    for b in np.unique(k[ok]).tolist():
        s = lost[ok & (k == b)]
        if s.size < 2:
            continue
        p = pred[s]
        if not (np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1)) < trk.pair_px).all():
            continue
        flux = np.nan if blobs.flux is None else float(blobs.flux[b])
        if math.isfinite(flux) and np.isfinite(trk.flux[s]).all():
            ratio = flux / float(trk.flux[s].max())
        elif np.isfinite(trk.area[s]).all():
            ratio = float(blobs.area_px[b]) / float(trk.area[s].max())
        else:
            ratio = np.nan
        if out is None:
            out = np.full((trk.n_slots, 5), np.nan)
        out[s] = (blobs.u_px[b], blobs.v_px[b], blobs.area_px[b], ratio, blobs.quality[b])
    return out


#: _resolve_shared: found frames on each side of a frame used to interpolate a marker's track there, and
#: the farthest (frames) they may lie.
_RESOLVE_SIDE_FRAMES = 2
_RESOLVE_REACH_FRAMES = 4


def _track_at(uv_px: np.ndarray, found: np.ndarray, t: int, m: int) -> np.ndarray | None:
    """Marker ``m``'s track (``uv_px`` (T, M, 2) px where ``found`` (T, M)) interpolated at frame ``t``:
    PCHIP through up to ``_RESOLVE_SIDE_FRAMES`` found frames on each side within ``_RESOLVE_REACH_FRAMES``;
    None without one on each side."""
    first = max(t - _RESOLVE_REACH_FRAMES, 0)
    lo = np.flatnonzero(found[first:t, m])
    hi = np.flatnonzero(found[t + 1 : t + 1 + _RESOLVE_REACH_FRAMES, m])
    if lo.size == 0 or hi.size == 0:
        return None
    f = np.concatenate([lo[-_RESOLVE_SIDE_FRAMES:] + first, hi[:_RESOLVE_SIDE_FRAMES] + t + 1])
    return PchipInterpolator(f.astype(float), uv_px[f, m], axis=0)(float(t))


def _resolve_shared(
    uv_px: np.ndarray, quality: np.ndarray, area_px: np.ndarray, shared: np.ndarray, *, pair_px: float
) -> int:
    """Give a blob that two or more labelled markers missing in a frame share to the one whose track
    passes through it, in place; returns the number of rows so restored.

    ``shared`` (T, M, 5) per label (:func:`_lost_pair_blob`): in a frame where several markers lie within
    ``pair_px`` of one blob, the tracker cannot tell whose it is and reports them all missing
    (``WITHHELD``); often the blob is one marker's and the other is hidden (heel and ankle on one line of
    sight at heel strike). After labelling, the blob becomes the row of the marker whose track
    (:func:`_track_at`) passes within ``pair_px / 3`` of its centroid when every other sharing marker's
    passes at least twice as far and ``pair_px / 3`` away, and the blob's flux is below
    ``_SHARED_FLUX_FACTOR`` times the markers' typical one (else it holds two merged markers, whose
    positions it does not give). ``uv_px`` (T, M, 2), ``quality`` and ``area_px`` (T, M) are the labelled
    tracks (NaN: missing).

    Measured (2026-12-21) on 590 camera-trials of 44 rendered studies: 65 rows restored in 42 gait
    camera-trials, all within 0.24 px of the truth (rods: none); a walk filmed from 0.5 and 2.2 m high whose
    right camera lost ankle and heel in three frames at heel strike (the heel's blob, the ankle hidden):
    3D RMSE (true cameras and offset) 1.03 -> 0.71 mm. Labelling close pairs found apart whose labels the
    geometry cannot tell (``ambiguous_labels``) by their tracks in the same way was tried and dropped: it
    restored a few rows on recorded walks, some of them swapped (1.7-3.4 px off), because the tracks
    beside them were.
    """
    n_t = uv_px.shape[0]
    if n_t == 0:
        return 0
    found = np.isfinite(uv_px).all(axis=2)  # (T, M), before any restoring
    with np.errstate(invalid="ignore"):
        single = shared[..., 3] < _SHARED_FLUX_FACTOR
    cand = single & ~found & np.isfinite(shared[..., 0])
    tol = pair_px / 3.0
    restored: list[tuple[int, int, np.ndarray]] = []
    for t in np.flatnonzero(cand.sum(axis=1) >= 2).tolist():
        row = shared[t]
        for key in {tuple(r) for r in row[cand[t], :2].tolist()}:
            j = np.flatnonzero(cand[t] & (row[:, 0] == key[0]) & (row[:, 1] == key[1]))
            if j.size < 2:
                continue
            at = [_track_at(uv_px, found, t, m) for m in j.tolist()]
            if any(a is None for a in at):
                continue  # a track not interpolable there: leave them all missing
            dist = [math.dist(a, key) for a in at]
            order = np.argsort(dist)
            best, second = dist[order[0]], dist[order[1]]
            if best <= tol and second >= max(2.0 * best, tol):
                restored.append((t, int(j[order[0]]), row[j[order[0]]]))
    for t, m, blob in restored:
        uv_px[t, m] = blob[:2]
        area_px[t, m] = blob[2]
        quality[t, m] = blob[4]
    return len(restored)


def _pair_midpoints(
    labelled_uv: np.ndarray, quality: np.ndarray, ambiguous: np.ndarray, shared: np.ndarray
) -> np.ndarray:
    """Stand-in positions of markers that two merged or untold foot markers give no position of their own.

    In a frame where exactly two labelled markers are a close pair whose labels the geometry cannot tell
    (``ambiguous`` (T, M), positions ``labelled_uv`` (T, M, 2) px, blob qualities ``quality`` (T, M)), both
    get the pair's midpoint; where exactly two markers that found nothing share one blob carrying at least
    ``_SHARED_FLUX_FACTOR`` times a marker's light (``shared`` (T, M, 5), :func:`_lost_pair_blob`: both merged
    in it), both get the blob's centroid. Either is label-free, and off each marker's own position by half
    their separation (up to ~1.5 px at 320 px width); the filter uses them only for a marker that its own rows
    leave without a usable track (:func:`kinesync.filtering.filter_tracks`, ``pair_midpoints``).

    Returns
    -------
    ndarray, shape (T, M, 4)
        u, v px, quality and area px of the stand-in (the merged blob's; for an untold pair the mean
        quality of its two blobs and NaN area), NaN where a marker has none.
    """
    n_t, n_m = labelled_uv.shape[:2]
    out = np.full((n_t, n_m, 4), np.nan)
    if n_t == 0:
        return out
    two = ambiguous.sum(axis=1) == 2
    for t in np.flatnonzero(two).tolist():
        pair = np.flatnonzero(ambiguous[t])
        if np.isfinite(labelled_uv[t, pair]).all():
            out[t, pair, :2] = labelled_uv[t, pair].mean(axis=0)
            out[t, pair, 2] = quality[t, pair].mean()
    with np.errstate(invalid="ignore"):
        both = np.isfinite(shared[..., 0]) & (shared[..., 3] >= _SHARED_FLUX_FACTOR)
    for t in np.flatnonzero(both.sum(axis=1) == 2).tolist():
        pair = np.flatnonzero(both[t])
        a, b = shared[t, pair[0]], shared[t, pair[1]]
        if a[0] == b[0] and a[1] == b[1] and not np.isfinite(out[t, pair, 0]).any():
            out[t, pair] = (a[0], a[1], a[4], a[2])
    return out


def field_phase(uv_px: np.ndarray, /, *, min_px: float = _FIELD_PHASE_MIN_PX) -> tuple[float, int]:
    """When the second field of a frame was exposed, as a fraction of the frame interval, from the tracks.

    Per marker and frame k with fields 2k, 2k + 1 and the next frame's first field 2k + 2 all found, and
    ``D = x[2k + 2] - x[2k]`` at least ``min_px`` long: ``tau = (x[2k + 1] - x[2k]) . D / |D|^2``, the
    second field's place between the two first fields. Interlaced video with the right field order gives
    tau = 0.5; the wrong order -0.5 (the second field is the earlier one); a progressive video split into
    fields 0 (both show the same instant). The median is robust to mislabelled samples; noise on a still
    marker pulls a mean towards 0.5, hence ``min_px``. Measured on rendered 640x480 and 720x480 walks and
    rods: +0.499 to +0.503 (right order), -0.497 to -0.503 (reversed), -0.001 to 0.000 (progressive).

    Parameters
    ----------
    uv_px : ndarray, shape (T, M, 2)
        Tracks per field image (T fields, M markers), frame pixels, NaN where missing.
    min_px : float
        Smallest frame displacement used.

    Returns
    -------
    tau : float
        Median over the samples used (NaN without any).
    n : int
        Samples used.
    """
    x = np.asarray(uv_px, dtype=np.float64)
    k = np.arange(0, x.shape[0] - 2, 2)
    d1, d = x[k + 1] - x[k], x[k + 2] - x[k]  # (K, M, 2)
    dd = (d * d).sum(axis=2)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d1).all(axis=2) & (dd >= min_px * min_px)
    if not ok.any():
        return float("nan"), 0
    tau = (d1 * d).sum(axis=2)[ok] / dd[ok]
    return float(np.median(tau)), int(tau.size)


_UNLOCK_MIN_SAMPLES = 30


def unlock_field_rows(v_px: np.ndarray, fields: str, /, *, iterations: int = 3) -> np.ndarray:
    """Remove the lock of field-digitised vertical centres to their field's rows, per marker.

    A field samples every other row, so a marker 2-4 px tall is undersampled vertically: its fitted centre
    is pulled towards or pushed away from the field's rows, by a periodic function ``b(phi)`` of its phase
    ``phi = ((v - parity) / 2) mod 1`` between them (up to +-0.1-0.2 px at 640-720 px; its sign depends on
    the spot's size and profile, so no fixed model fits). Consecutive fields sample rows of the other
    parity, so the lock alternates from field to field, which a smooth track does not: per marker, a
    smoothing spline (scipy ``make_smoothing_spline``, GCV) is fitted to ``v - b(phi)`` and ``b`` (two
    harmonics of ``phi``) to the residual, three times; the returned ``v - b(phi)``.

    Measured on five rendered interlaced studies (640x480, 720x576, 720x480 at 29.97 fps with 3 cameras,
    a recorded walk, an interlaced camera beside a progressive one) through the workflow: walks 0.13-0.32
    -> 0.11-0.28 mm (720x576: 0.32 / 0.25 -> 0.17 / 0.14), rods 0.04-0.14 -> 0.03-0.11 (none worse by
    more than 0.001 mm), largest offset error 0.004-0.014 -> 0.004-0.008 frame. One lock shared by all of
    a video's markers fitted one walk better (v 0.033 -> 0.017 px) but a lateral rod, whose ends differ in
    size, worse (0.114 -> 0.150 mm), and the offsets of three studies too: kept per marker.

    Parameters
    ----------
    v_px : ndarray, shape (T, M)
        Vertical centres per field image (frame pixels, NaN where missing).
    fields : {"top_first", "bottom_first"}
        The field order (the parity of field ``i``'s rows).
    iterations : int
        Spline / lock fits.

    Returns
    -------
    ndarray, shape (T, M)
        The corrected centres (a marker with fewer than 30 samples unchanged).
    """
    v_px = np.asarray(v_px, dtype=np.float64)
    out = v_px.copy()
    parity = np.asarray(field_row_offset_px(np.arange(v_px.shape[0]), fields))
    for j in range(v_px.shape[1]):
        ok = np.isfinite(v_px[:, j])
        if ok.sum() < _UNLOCK_MIN_SAMPLES:
            continue
        t = np.flatnonzero(ok).astype(np.float64)
        v = v_px[ok, j]
        phi = 2.0 * np.pi * (((v - parity[ok]) / 2.0) % 1.0)
        basis = np.stack([np.sin(phi), np.cos(phi), np.sin(2 * phi), np.cos(2 * phi)], axis=1)
        coef = np.zeros(4)
        for _ in range(max(int(iterations), 1)):
            smooth = make_smoothing_spline(t, v - basis @ coef)
            coef = np.linalg.lstsq(basis, v - smooth(t), rcond=None)[0]
        out[ok, j] = v - basis @ coef
    return out


def _check_field_order(path: Path, uv_px: np.ndarray, fields: str) -> None:
    """TrackError when the tracks of an interlaced video say its field order is reversed or that it is
    progressive (:func:`field_phase`; nothing when too few markers moved to tell)."""
    tau, n = field_phase(uv_px)
    if n < _FIELD_PHASE_MIN_SAMPLES or tau >= 0.25:
        return
    other = "bottom_first" if fields == "top_first" else "top_first"
    what = (
        f"the field order looks reversed (each frame's second field shows the scene before its first): set "
        f"interlaced: {other} for the camera in study.yaml"
        if tau < -0.25
        else "it looks progressive (both fields of a frame show the same instant): set interlaced: none for "
        "the camera in study.yaml"
    )
    raise TrackError(
        f"video '{path}': digitised as interlaced ({fields}), {what} (median time of the second field "
        f"{tau:+.2f} of a frame after the first over {n} moving marker samples; +0.5 when the order is "
        "right)"
    )


#: A video whose first frames show at least this fraction of combed spots (kinesync.video.comb_fraction)
#: is said to look interlaced when its markers cannot be tracked (297 progressive rendered videos, 160x120
#: to 640x480: at most 0.022; interlaced walks at 640x480: 0.18-0.28).
_COMB_HINT_FRACTION = 0.1
_COMB_HINT_FRAMES = 25


def _interlace_hint(path: Path) -> str:
    """A hint for a tracking error on a video that looks interlaced ("" if it does not, or cannot be read
    again)."""
    try:
        frac, n = comb_fraction(
            gray for _, gray in itertools.islice(iter_frames(path, prefetch=0), _COMB_HINT_FRAMES)
        )
    except VideoError:
        return ""
    if frac < _COMB_HINT_FRACTION:
        return ""
    return (
        f"; the video looks interlaced ({frac:.0%} of {n} marker images in its first frames lie on one "
        "field's rows only, as a marker that moved between a frame's two fields does): if it comes from a "
        "camcorder, set interlaced: top_first or bottom_first for the camera in study.yaml"
    )


def _appended(
    blobs: Blobs,
    uv_px: np.ndarray,
    *,
    area_px: np.ndarray,
    peak: np.ndarray,
    quality: np.ndarray,
    roundness: np.ndarray,
    flux: np.ndarray | None,
) -> Blobs:
    """``blobs`` with K more blobs at ``uv_px`` (K, 2) px and these (K,) measurements, after the others (their
    indices are ``len(blobs) + 0 .. K - 1``); the flux only where ``blobs`` has one."""
    return Blobs(
        np.concatenate([blobs.u_px, uv_px[:, 0]]),
        np.concatenate([blobs.v_px, uv_px[:, 1]]),
        np.concatenate([blobs.area_px, area_px]),
        np.concatenate([blobs.peak, peak]),
        np.concatenate([blobs.quality, quality]),
        np.concatenate([blobs.roundness, roundness]),
        blobs.pedestal,
        blobs.sigma,
        None if blobs.flux is None or flux is None else np.concatenate([blobs.flux, flux]),
    )


#: _small_spots: the smallest spot taken, px. A one-pixel spot is a hot pixel or a speck more often than a
#: marker (a synthetic walk's hot pixels were taken for a hidden knee at 1 px).
_SMALL_SPOT_MIN_AREA_PX = 2


def _small_spots(
    trk: SlotTracker,
    frame: int,
    gray: np.ndarray,
    blobs: Blobs,
    match: np.ndarray,
    pred: np.ndarray,
    gate: np.ndarray,
    half: int,
    noise: tuple[float, float],
    det_near: dict,
) -> tuple[Blobs, np.ndarray]:
    """A slot that found nothing in ``frame`` (``match`` -1, not ``WITHHELD``) takes a spot smaller than
    ``min_area_px`` in its gate where nothing else can be meant: the spot is the only one in its gate and in
    no other missing slot's gate, and no other blob of either detection lies within ``trk.pair_px`` of it.

    A marker imaged 3-4 px across drops below ``min_area_px`` = 3 in some frames (noise, JPEG, its phase on
    the pixel grid) and was lost there; two merged markers cut into 1-2 px pieces lie close together and
    are not taken. The spots come from :func:`detect_blobs_near` at ``min_area_px`` =
    ``_SMALL_SPOT_MIN_AREA_PX`` (2: not a hot pixel) in windows of
    ``half`` px around the missing slots' predictions ``pred`` (the same peak test), and must pass the
    tracker's brightness test (``min_peak_ratio`` of the slot's typical peak). Those taken are appended to
    ``blobs`` and recorded in the tracker. Returns the blobs and the match (unchanged when none is taken).

    Measured (2026-12-21): a rendered study of 18 mm markers, noise 4 grey levels and JPEG 70 at 320x240
    (markers 3-4 px) kept 46-100 % of each marker's frames, and two rods synchronised 2.5 and 23.5 frames off
    (18-240 mm mean abs error); with this, the rods and upper-body markers were found in all but at most 2 of
    41-56 frames, the rods synchronised within 0.02 frame and were 0.20-0.61 mm off, the walks 1.3-1.7 mm
    (2.3-2.7 before; the feet, often withheld as merged, stay incomplete). On 590 camera-trials of 44 other
    rendered studies the tracks of 320x240 and larger are unchanged (6 rows more, the same RMS within 0.0005
    px), the 160x120 ones gain 670 rows (27 instead of 26 more than 1 px off). Taking, as well, a small spot
    beside the lone blob of two slots withheld as merged completed more foot frames but gave some wrong ones
    (a 3-camera recorded walk's far camera 0.025 -> 0.050 px RMS): not done.
    """
    miss = np.flatnonzero((match == -1) & np.isfinite(pred).all(axis=1))
    if miss.size == 0:
        return blobs, match
    small = detect_blobs_near(
        gray, pred[miss], half_px=half, noise=noise, **{**det_near, "min_area_px": _SMALL_SPOT_MIN_AREA_PX}
    )
    if len(small) == 0:
        return blobs, match
    suv = small.uv_px
    d_ss = np.hypot(*(suv[:, None, :] - suv[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d_ss, np.inf)
    alone = d_ss.min(axis=1, initial=np.inf) > trk.pair_px
    if len(blobs):
        d_sb = np.hypot(*(suv[:, None, :] - blobs.uv_px[None, :, :]).transpose(2, 0, 1))
        alone &= ~((d_sb <= trk.pair_px) & (d_sb > 1e-9)).any(axis=1)  # a blob of both: not its own
    cand = (small.area_px < det_near["min_area_px"]) & alone  # larger ones the tracker had already
    d_pred = np.hypot(*(suv[None, :, :] - pred[miss][:, None, :]).transpose(2, 0, 1))  # (S, N)
    with np.errstate(invalid="ignore"):
        bright = ~(small.peak[None, :] < trk.min_peak_ratio * trk.peak[miss][:, None])  # NaN peak: any
    ok = (d_pred <= gate[miss][:, None]) & cand[None, :] & bright  # (S, N)
    j = np.argmax(ok, axis=1)
    take = (ok.sum(axis=1) == 1) & (ok[:, j].sum(axis=0) == 1)
    if not take.any():
        return blobs, match
    sel, slots = j[take], miss[take]
    n = len(blobs)
    merged = _appended(
        blobs,
        small.uv_px[sel],
        area_px=small.area_px[sel],
        peak=small.peak[sel],
        quality=small.quality[sel],
        roundness=small.roundness[sel],
        flux=small.flux[sel] if small.flux is not None else np.full(sel.size, np.nan),
    )
    found = np.full(trk.n_slots, -1, dtype=np.int64)
    found[slots] = n + np.arange(sel.size)
    trk.record(frame, merged, found)
    out = match.copy()
    out[slots] = found[slots]
    return merged, out


def _deblend(
    trk: SlotTracker,
    frame: int,
    gray: np.ndarray,
    blobs: Blobs,
    match: np.ndarray,
    pred: np.ndarray,
    gate: np.ndarray,
) -> tuple[Blobs, np.ndarray]:
    """Tell apart two markers of a rigid group merged into one blob (:func:`kinesync.deblend.fit_spot_pair`).

    For each pair of slots of one of ``trk.groups`` that both found nothing in ``frame`` (``match`` < 0:
    missing or ``WITHHELD``) while one unclaimed blob lies within both their gates and no third slot of the
    group that found nothing has it within its gate, two spots are fitted to the raw grey levels around it,
    started at the slots' predictions shifted onto the blob. When the fit is accepted and each centre lies
    within its slot's gate (the nearer assignment of the two), the centres are appended to ``blobs`` (area:
    half the merged blob's; peak and quality: the merged blob's; roundness 1) and the two slots matched to
    them and recorded in the tracker. Returns the blobs and the match (unchanged when nothing was told
    apart).
    """
    if not trk.groups or len(blobs) == 0 or (match < 0).sum() < 2:
        return blobs, match
    width: float | None = None  # of one marker image in this frame (measured once, when needed)
    claimed = np.zeros(len(blobs), bool)
    claimed[match[match >= 0]] = True
    added: list[tuple[int, int, int, np.ndarray]] = []
    for grp in trk.groups:
        g = [i for i in grp if match[i] < 0 and np.isfinite(pred[i]).all()]
        for a_i, i in enumerate(g):
            for j in g[a_i + 1 :]:
                if any(i in a[:2] or j in a[:2] for a in added):
                    continue  # one of the two was told apart from another slot already
                d_i = np.hypot(*(blobs.uv_px - pred[i]).T)
                d_j = np.hypot(*(blobs.uv_px - pred[j]).T)
                near = (d_i <= gate[i]) & (d_j <= gate[j]) & ~claimed
                if not near.any():
                    continue
                k = int(np.flatnonzero(near)[np.argmin((d_i + d_j)[near])])
                third = [m for m in g if m not in (i, j)]
                if any(math.dist(blobs.uv_px[k], pred[m]) <= gate[m] for m in third):
                    continue  # a third lost marker may be in the blob too: two spots would not fit it
                pair = pred[[i, j]]
                sep = float(np.hypot(*(pair[0] - pair[1])))
                known = [a for a in trk.area[[i, j]].tolist() if math.isfinite(a)]  # typical areas
                typical = sum(known) / len(known) if known else 0.5 * float(blobs.area_px[k])
                r_eq = math.sqrt(max(typical, 1.0) / math.pi)
                half = math.ceil(0.5 * sep + 2.5 * r_eq + 1.0)
                cut = _patch(gray, blobs.uv_px[k], half)
                if cut is None:
                    continue
                patch, origin = cut
                if width is None:
                    width = _marker_width(
                        gray, blobs, match, blobs.uv_px[k], half_px=math.ceil(2.5 * r_eq + 1.0)
                    )
                if width is None:
                    return blobs, match
                start = pair - pair.mean(axis=0) + blobs.uv_px[k] - origin
                fit = fit_spot_pair(
                    patch,
                    start,
                    sigma_px=width,
                    noise_sigma=blobs.sigma if np.isfinite(blobs.sigma) and blobs.sigma > 0 else 2.0,
                )
                if fit is None:
                    continue
                uv = fit.uv_px + origin  # (2, 2)
                keep = ((uv - pair) ** 2).sum() <= ((uv[::-1] - pair) ** 2).sum()
                uv = uv if keep else uv[::-1]
                if (np.hypot(*(uv - pair).T) > gate[[i, j]]).any():
                    continue
                claimed[k] = True
                added.append((i, j, k, uv))
    if not added:
        return blobs, match
    n = len(blobs)
    uv_new = np.concatenate([a[3] for a in added])  # (2 P, 2)
    src = np.repeat([a[2] for a in added], 2)
    merged = _appended(
        blobs,
        uv_new,
        area_px=0.5 * blobs.area_px[src],
        peak=blobs.peak[src],
        quality=blobs.quality[src],
        roundness=np.ones(src.size),
        flux=None if blobs.flux is None else 0.5 * blobs.flux[src],
    )
    found = np.full(trk.n_slots, -1, dtype=np.int64)
    for p, (i, j, _, _) in enumerate(added):
        found[i], found[j] = n + 2 * p, n + 2 * p + 1
    trk.record(frame, merged, found)
    out = match.copy()
    out[found >= 0] = found[found >= 0]
    return merged, out


def _patch(gray: np.ndarray, uv_px: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The (2 half + 1)^2 patch of ``gray`` at the pixel nearest to ``uv_px`` and its origin (u, v) px,
    None where it would leave the image."""
    h, w = gray.shape
    cu, cv = (int(round(float(x))) for x in uv_px)
    if cu - half < 0 or cv - half < 0 or cu + half >= w or cv + half >= h:
        return None
    return gray[cv - half : cv + half + 1, cu - half : cu + half + 1], np.array([cu - half, cv - half], float)


def _marker_width(
    gray: np.ndarray, blobs: Blobs, match: np.ndarray, near_uv_px: np.ndarray, *, half_px: int, n_max: int = 3
) -> float | None:
    """Median Gaussian width (px) of up to ``n_max`` isolated matched markers nearest to ``near_uv_px`` in
    this frame (:func:`kinesync.deblend.fit_spot_width`), None when none can be measured."""
    taken = np.unique(match[match >= 0])
    if taken.size == 0:
        return None
    uv = blobs.uv_px
    gap = np.hypot(*(uv[taken][:, None, :] - uv[None, :, :]).transpose(2, 0, 1))  # (K, N)
    gap[gap < 1e-9] = np.inf
    alone = taken[gap.min(axis=1) > 2.0 * half_px]
    order = alone[np.argsort(np.hypot(*(uv[alone] - near_uv_px).T))][:n_max]
    widths = []
    for b in order.tolist():
        cut = _patch(gray, uv[b], half_px)
        if cut is not None:
            sig = fit_spot_width(
                cut[0], uv[b] - cut[1], sigma_px=0.5 * math.sqrt(blobs.area_px[b] / math.pi) + 0.3
            )
            if sig is not None:
                widths.append(sig)
    return float(np.median(widths)) if widths else None


def _track_backwards(
    frames: deque[np.ndarray],
    first: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    tracker: SlotTracker,
    step: Callable[[SlotTracker, int, np.ndarray], tuple[Blobs, np.ndarray, np.ndarray | None]],
    *,
    rows_like: _SlotRows,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Track the frames before the start frame backwards in time.

    ``frames`` holds the frames ``start - len(frames) .. start - 1`` (oldest first); ``first`` is
    ``(start, uv (M, 2) px, area (M,) px, peak (M,), flux (M,))`` of the start frame. A tracker with
    ``tracker``'s parameters starts there and runs on the frames with time reversed (frame ``start - k`` is
    fed as ``start + k``, so prediction, gates and coasting work unchanged); the forward ``tracker``'s
    velocity of the slots it saw in the frame after the start, reversed, is its initial velocity. Returns
    the slot arrays (uv (K, M, 2) px, quality (K, M), area (K, M) px, withheld (K, M) bool, shared blob
    (K, M, 5)) of those frames in time order, refined like the forward tracks.
    """
    start, uv, area, peak, flux = first
    n_slots = tracker.n_slots
    trk = SlotTracker(
        n_slots,
        groups=tracker.groups,
        gate_px=tracker.gate_px,
        gate_growth_px=tracker.gate_growth_px,
        max_gate_px=tracker.max_gate_px,
        max_coast_frames=tracker.max_coast_frames,
        merge_area_factor=tracker.merge_area_factor,
        merge_flux_factor=tracker.merge_flux_factor,
        min_peak_ratio=tracker.min_peak_ratio,
        pair_px=tracker.pair_px,
    )
    trk.start(start, uv, area, peak, flux)
    # the same slots as the forward tracker (both start from the same pick); velocities seen one frame on
    known = tracker.vel_known & (tracker.last == start + 1) & np.isfinite(trk.pos).all(axis=1)
    trk.vel = np.where(known[:, None], -tracker.vel, 0.0)
    trk.vel_known = known.copy()
    rows = _SlotRows(n_slots, refine=rows_like.refine, integrated=rows_like.integrated)
    for k, gray in enumerate(reversed(frames), start=1):
        found, match, shared = step(trk, start + k, gray)
        rows.add(None if len(found) == 0 else found, match, gray, shared)
    uv_b, q_b, a_b = rows.arrays()  # reversed time
    return tuple(x[::-1].copy() for x in (uv_b, q_b, a_b, rows.withheld(), rows.shared()))


class _SlotRows:
    """Per-frame slot measurements (u, v px, quality, area px) of the tracking loop.

    Frames are kept as (blobs, match) and converted in batches of ``batch`` frames with a few numpy calls
    (instead of a few per frame); memory stays bounded by one batch plus the tracks themselves (32 bytes per
    slot and frame), never the frames' pixels.
    """

    batch = 512
    refine_batch = 64  # frames kept for the refinement (memory: 64 frames of pixels)

    def __init__(self, n_slots: int, *, refine: bool = False, integrated: bool = True) -> None:
        self.n_slots = n_slots
        self.done: list[np.ndarray] = []  # (frames, M, 4) blocks
        self.done_withheld: list[np.ndarray] = []  # (frames, M) bool: seen merged (WITHHELD)
        self.done_shared: list[np.ndarray] = []  # (frames, M, 5): a shared blob (_lost_pair_blob), NaN
        self.pending: list[tuple[Blobs | None, np.ndarray | None]] = []
        self.pending_shared: list[tuple[int, np.ndarray]] = []  # (index in pending, (M, 5))
        # Gaussian refinement of the matched centroids (kinesync.subpixel): the frames of a batch are kept
        # and all its matched blobs are fitted at once in _flush (per-frame numpy calls would cost more than
        # the fit itself). The smoothing is fixed by the first batch (stable along a video).
        self.refine = refine
        self.integrated = integrated  # kinesync.subpixel.fit_patches(integrated=...)
        self.sigma_px: float | None = None
        # Per frame of the batch: the frame itself (until the smoothing, hence the patch size, is known:
        # the first batch), then only the patches the fit needs, cut as the frame arrives, so that the
        # decoder's frame is freed at once. Holding 64 frames and freeing them together made the allocator
        # hand their memory back and fault it in again for the next 64: 640x480 frames copied fresh per
        # frame took 0.3 ms/frame more than the same frames reused (measured, benchmarks section 1).
        self.frames: list[np.ndarray | tuple[np.ndarray, np.ndarray] | None] = []
        self._half = 0  # patch half-size once sigma_px is known
        self._shape: tuple[int, int] | None = None

    def add(
        self,
        blobs: Blobs | None,
        match: np.ndarray | None,
        gray: np.ndarray | None = None,
        shared: np.ndarray | None = None,
    ) -> None:
        """Store the next frame: slot j gets blob ``match[j]`` of ``blobs`` (-1 or None: missing); ``gray``
        is the frame (kept, or the patches around its matched blobs cut, until the batch is refined);
        ``shared`` (M, 5) the blob that slots which found nothing share (:func:`_lost_pair_blob`), or None."""
        if shared is not None:
            self.pending_shared.append((len(self.pending), shared))
        self.pending.append((blobs, match))
        if self.refine:
            if gray is not None and self._shape is None:
                self._shape = gray.shape
            if self.sigma_px is None or gray is None or blobs is None or match is None:
                self.frames.append(gray)
            else:
                self.frames.append(self._cut(blobs, match, gray))
        if len(self.pending) >= (self.refine_batch if self.refine else self.batch):
            self._flush()

    def _cut(self, blobs: Blobs, match: np.ndarray, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(slots (K,), patches (K, P, P) uint8) around the matched blobs' nearest pixels, for the slots whose
        patch lies inside the frame (the same centres and test as in ``_refine``; plain Python on the few
        slots: ``round`` rounds half to even, as ``np.rint``)."""
        h, w = gray.shape
        half = self._half
        us, vs = blobs.u_px.tolist(), blobs.v_px.tolist()
        slots: list[int] = []
        centres: list[tuple[int, int]] = []
        for j, b in enumerate(match.tolist()):
            if b < 0 or not (math.isfinite(us[b]) and math.isfinite(vs[b])):
                continue
            cu, cv = round(us[b]), round(vs[b])
            if half <= cu < w - half and half <= cv < h - half:
                slots.append(j)
                centres.append((cu, cv))
        return np.asarray(slots, dtype=np.intp), cut_patches(gray, centres, half)

    def _flush(self) -> None:
        if not self.pending:
            return
        n_t = len(self.pending)
        block = np.full((n_t, self.n_slots, 4), np.nan)
        withheld = np.zeros((n_t, self.n_slots), bool)
        shared = np.full((n_t, self.n_slots, 5), np.nan)
        for t, sh in self.pending_shared:
            shared[t] = sh
        frames = [t for t, (b, m) in enumerate(self.pending) if b is not None and m is not None]
        if frames:
            sets = [self.pending[t] for t in frames]
            sizes = np.array([len(b) for b, _ in sets])
            start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
            fields = np.stack(
                [
                    np.concatenate([getattr(b, name) for b, _ in sets])
                    for name in ("u_px", "v_px", "quality", "area_px", "roundness")
                ],
                axis=1,
            )  # (all blobs of the batch, 5)
            match = np.stack([m for _, m in sets])  # (F, M)
            ok = match >= 0
            withheld[frames] = match == WITHHELD
            rows = np.asarray(frames)[:, None].repeat(self.n_slots, axis=1)
            slot = np.broadcast_to(np.arange(self.n_slots), match.shape)
            block[rows[ok], slot[ok]] = fields[(start[:, None] + match)[ok], :4]
            if self.refine:
                self._refine(block, frames, match, sizes, start, fields)
        self.done.append(block)
        self.done_withheld.append(withheld)
        self.done_shared.append(shared)
        self.pending = []
        self.pending_shared = []
        self.frames = []

    def _refine(self, block, frames, match, sizes, start, fields) -> None:
        """Replace the matched centroids of ``block`` by Gaussian fits (kinesync.subpixel), in place: isolated
        blobs by :func:`kinesync.subpixel.fit_patches`; with ``integrated`` (and spots small enough for it,
        ``INTEGRATED_MAX_SMOOTHING_PX``) a blob with exactly one other blob within reach by
        :func:`kinesync.subpixel.fit_spot_pairs` together with it; others keep their centroid."""
        f_idx = np.asarray(frames)
        muv = block[f_idx, :, :2]  # (F, M, 2)
        marea = block[f_idx, :, 3]
        mround = np.where(match >= 0, fields[start[:, None] + np.maximum(match, 0), 4], np.nan)  # (F, M)
        if self.sigma_px is None:
            if not np.isfinite(marea).any():
                return
            self.sigma_px = smoothing_sigma_px(marea)
            self._half = patch_half_px(self.sigma_px)  # later frames: patches of this size cut on arrival
        sigma = float(self.sigma_px)
        # all blobs of each frame, padded: a matched blob with another blob of its frame within reach keeps
        # its centroid (see kinesync.subpixel.refine_centres)
        n_max = int(sizes.max())
        col = np.arange(n_max)
        valid = col[None, :] < sizes[:, None]
        pad = np.full((len(frames), n_max, 3), np.nan)
        pad[valid] = fields[(start[:, None] + col)[valid]][:, [0, 1, 3]]
        # a slot's own blob (match, (F, M)) is not its neighbour
        near = crowded(
            muv, pad[:, :, :2], pad[:, :, 2], sigma_px=sigma, same=col[None, None, :] == match[:, :, None]
        )
        with np.errstate(invalid="ignore"):
            base = np.isfinite(muv).all(axis=2) & (marea <= MAX_AREA_PX) & (mround >= REFINE_MIN_ROUNDNESS)
        iso = base & ~near
        half = self._half
        # a blob with exactly one neighbour within reach is fitted together with it (fit_spot_pairs)
        pairs, neighbour = np.zeros_like(iso), np.full(muv.shape, np.nan)
        if self.integrated and sigma <= INTEGRATED_MAX_SMOOTHING_PX:
            pairs, neighbour = _lone_neighbours(
                muv, pad, col[None, None, :] == match[:, :, None], sigma, half
            )
            pairs &= base & near
        fi, sl = np.nonzero(iso | pairs)
        if fi.size == 0 or self._shape is None:
            return
        c = np.rint(muv[fi, sl]).astype(np.int64)  # (K, 2) centre pixels
        h, w = self._shape
        inside = (c[:, 0] >= half) & (c[:, 0] < w - half) & (c[:, 1] >= half) & (c[:, 1] < h - half)
        fi, sl, c = fi[inside], sl[inside], c[inside]
        if fi.size == 0:
            return
        patches = np.empty((fi.size, 2 * half + 1, 2 * half + 1), np.uint8)
        kept = [self.frames[t] for t in frames]
        # Patches cut on arrival (the same centres and size) are looked up by (frame, slot) all at once.
        cut_f = [f for f, x in enumerate(kept) if isinstance(x, tuple)]
        if cut_f:
            m = self.n_slots
            keys = np.concatenate([f * m + kept[f][0] for f in cut_f])
            where = np.full(len(frames) * m, -1, dtype=np.intp)
            where[keys] = np.arange(keys.size)
            pos = where[fi * m + sl]
            got = pos >= 0
            patches[got] = np.concatenate([kept[f][1] for f in cut_f])[pos[got]]
        else:
            got = np.zeros(fi.size, bool)
        for f in np.unique(fi[~got]).tolist():  # whole frames (the first batch): one fancy index per frame
            k = np.flatnonzero(fi == f)
            patches[k] = cut_patches(kept[f], c[k], half)
        is_pair = pairs[fi, sl]
        uv = muv[fi, sl].copy()
        k = np.flatnonzero(~is_pair)
        if k.size:
            uv[k], _ = fit_patches(
                patches[k],
                c[k],
                uv[k],
                sigma_px=sigma,
                area_px=marea[fi[k], sl[k]],
                integrated=self.integrated,
            )
        k = np.flatnonzero(is_pair)
        if k.size:
            start = np.stack([uv[k] - c[k], neighbour[fi[k], sl[k]] - c[k]], axis=1)  # (K, 2, 2)
            centres, ok = fit_spot_pairs(patches[k], start)
            uv[k[ok]] = c[k[ok]] + centres[ok, 0]
        block[f_idx[fi], sl, :2] = uv

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(uv (T, M, 2) px, quality (T, M), area (T, M) px) of all frames added, NaN = missing."""
        self._flush()
        data = np.concatenate(self.done) if self.done else np.full((0, self.n_slots, 4), np.nan)
        return data[:, :, :2].copy(), data[:, :, 2].copy(), data[:, :, 3].copy()

    def withheld(self) -> np.ndarray:
        """(T, M) bool: slot seen merged with another marker's (reported missing), see ``WITHHELD``."""
        self._flush()
        return np.concatenate(self.done_withheld) if self.done_withheld else np.zeros((0, self.n_slots), bool)

    def shared(self) -> np.ndarray:
        """(T, M, 5): the blob a slot that found nothing shares with another such slot
        (:func:`_lost_pair_blob`), NaN elsewhere."""
        self._flush()
        return np.concatenate(self.done_shared) if self.done_shared else np.full((0, self.n_slots, 5), np.nan)


def _lone_neighbours(
    muv: np.ndarray, pad: np.ndarray, same: np.ndarray, sigma_px: float, half: int
) -> tuple[np.ndarray, np.ndarray]:
    """Which matched blobs have exactly one other blob of their frame within the refinement's reach
    (:func:`kinesync.subpixel.within_reach`, as :func:`kinesync.subpixel.crowded`), no larger than
    ``MAX_AREA_PX`` and within ``half - 2`` px (inside the blob's patch), and that blob's centroid.

    ``muv`` (F, M, 2) matched centroids, ``pad`` (F, B, 3) every blob's u, v, area (NaN padding), ``same``
    (F, M, B) the slot's own blob. Returns (F, M) bool and (F, M, 2) px (NaN where False).
    """
    near, d2 = within_reach(muv, pad[:, :, :2], pad[:, :, 2], sigma_px=sigma_px, same=same)  # (F, M, B)
    with np.errstate(invalid="ignore"):
        one = near.sum(axis=-1) == 1
        j = np.argmax(near, axis=-1)  # (F, M)
        nb = np.take_along_axis(pad, j[..., None].repeat(3, axis=-1), axis=1)  # (F, M, 3)
        dist = np.sqrt(np.take_along_axis(d2, j[..., None], axis=-1)[..., 0])
        ok = one & (nb[..., 2] <= MAX_AREA_PX) & (dist <= half - 2.0)
    return ok, np.where(ok[..., None], nb[..., :2], np.nan)


def _tracks_table(
    path: Path,
    names: list[str],
    label_order: list[str],
    uv: np.ndarray,
    quality: np.ndarray,
    area: np.ndarray,
    *,
    fps: float,
    min_found_fraction: float,
    rarely_found: str = "raise",
    times_s: np.ndarray | None = None,
    merged: np.ndarray | None = None,
    stand_in: np.ndarray | None = None,
    hint: Callable[[], str] | None = None,
) -> pd.DataFrame:
    """Tidy tracks table from labelled (T, M, 2) arrays; checks the found fraction of every marker.

    ``time_s`` is ``frame / fps``, or ``times_s[frame]`` (container times, s) when ``times_s`` is given.
    ``merged`` (T, M) bool marks frames where a marker was seen merged with another one and left out: they
    count as found for ``min_found_fraction`` (the check is for markers the digitiser cannot find).
    ``hint()``, called once if a marker is found too rarely, is appended to the error or warning.
    ``stand_in`` (T, M, 4) (:func:`_pair_midpoints`): rows ``pair_midpoint=True`` in frames where the marker
    was not found; all other rows have ``pair_midpoint=False``.
    """
    once = functools.cache(hint) if hint is not None else None

    def hinted(message: str) -> str:
        return message + (once() if once is not None else "")

    n_t = uv.shape[0]
    found = np.isfinite(uv).all(axis=2)  # (T, M)
    seen = found if merged is None else found | merged
    frac = seen.mean(axis=0) if n_t else np.zeros(len(names))
    for name in names:
        j = label_order.index(name)
        if not found[:, j].any():
            raise TrackError(hinted(f"video '{path}': marker '{name}' was never found"))
        if frac[j] < min_found_fraction:
            message = (
                f"video '{path}': marker '{name}' found in only {found[:, j].sum()} of {n_t} frames "
                + (
                    f"(and seen merged with another marker in {(seen & ~found)[:, j].sum()}) "
                    if merged is not None
                    else ""
                )
                + f"({frac[j]:.0%} < min_found_fraction {min_found_fraction:.0%})"
            )
            if rarely_found != "warn":
                raise TrackError(hinted(message))
            warnings.warn(
                hinted(message) + "; kept: the other cameras reconstruct it", UserWarning, stacklevel=3
            )
    cols = [label_order.index(name) for name in names]
    values = np.concatenate([uv, quality[..., None], area[..., None]], axis=2)  # (T, M, 4)
    is_stand_in = np.zeros(found.shape, bool)
    if stand_in is not None:
        is_stand_in = ~found & np.isfinite(stand_in[..., :2]).all(axis=2)
        values = np.where(is_stand_in[..., None], stand_in, values)
    rows = found | is_stand_in
    mk, fr = np.nonzero(rows[:, cols].T)  # marker-major, frames ascending: the table's sort order
    j = np.asarray(cols, dtype=np.intp)[mk]
    df = pd.DataFrame(
        {
            "frame": fr.astype(np.int64),
            "time_s": fr / float(fps) if times_s is None else times_s[fr],
            "marker": pd.array(np.asarray(names, dtype=object)[mk], dtype="str"),
            "u_px": values[fr, j, 0],
            "v_px": values[fr, j, 1],
            "quality": values[fr, j, 2],
            "area_px": values[fr, j, 3],
            "pair_midpoint": is_stand_in[fr, j],
        },
        columns=TRACK_COLUMNS,
    )
    return df


def digitise_calibration(
    path: str | Path,
    clicks: pd.DataFrame,
    *,
    max_click_distance_px: float | None = None,
    threshold_sigma: float = 6.0,
    min_area_px: float | None = None,
    max_area_px: float | None = None,
    min_peak_sigma: float = 10.0,
    background_ksize: int | None = None,
    subpixel: str = "gaussian",
    progress: ProgressFn | None = None,
    progress_every: int = 250,
) -> pd.DataFrame:
    """Match approximate clicks of control points to blobs of a static calibration video.

    Parameters
    ----------
    path : str or Path
        Video of the (static, ~10 frames) calibration trial of one camera.
    clicks : DataFrame
        Columns ``point`` (str), ``u``, ``v`` (px): one approximate click per control point.
    max_click_distance_px : float, optional
        The nearest blob must be within this distance (px) of the click; None: 10 px at 320 px width and
        below, 10 s above (a click as far off relative to the image: at 1920x1080, clicks 6 px off lost 6
        and 10 of 28 control points with 10 px, none with 60). Among the blobs within reach only those at
        least half as bright (peak) as the brightest compete, so a faint artefact next to the control point
        is not taken for it.
    threshold_sigma, min_area_px, max_area_px, min_peak_sigma, background_ksize, subpixel
        Blob detection options, see :func:`detect_blobs`; ``min_area_px``, ``max_area_px`` and
        ``background_ksize`` left at None scale with the image width as in :func:`digitise_markers`.
    progress : callable(frames_done, n_frames), optional
        Called every ``progress_every`` frames and at the end.

    Returns
    -------
    DataFrame
        Columns ``point``, ``u_px``, ``v_px`` (mean over frames of the nearest blob's centroid), ``quality``
        (mean), ``n_frames`` (int64, frames in which a blob was within reach), ``click_distance_px`` (click to
        mean centroid); rows in click order. A point whose blob another click picks too, in any frame, has
        no row (warned): two control points that overlap in this view, or two clicks on one marker.

        A click that finds no blob of its own at ``min_area_px`` (none within reach, or only one another click
        picks too) is measured on its own spot as detected at ``min_area_px`` = 2 (not a hot pixel), where it
        has one in some frame and shares it in none (warned, with the spots' sizes): control points imaged
        smaller than the markers the tracker needs (the frame's far corner, small markers, a far camera) no
        longer stop the calibration; the peak test (``min_peak_sigma``) still keeps noise out. (A rendered
        study with 18 mm markers, noise 4 grey levels and JPEG 70 stopped at one 2 px point before.)

    Raises
    ------
    TrackError
        No blob within ``max_click_distance_px`` of a click in any frame (not even at ``min_area_px`` = 2),
        every click sharing its blob with another, or a malformed clicks table. Messages name the file and
        the point(s).

    Warns
    -----
    UserWarning
        Points measured on spots below ``min_area_px`` (named, with their sizes); points left out because
        their blob is shared (named, with the number of frames, and why when their own spots are below
        ``min_area_px``).
    """
    path = Path(path)
    missing = {"point", "u", "v"} - set(clicks.columns)
    if missing:
        raise TrackError(f"video '{path}': clicks table lacks column(s) {sorted(missing)}")
    points = clicks["point"].astype(str).to_numpy()
    dup = pd.Series(points)[pd.Series(points).duplicated()].unique()
    if len(dup):
        raise TrackError(f"video '{path}': point(s) {list(dup)} clicked more than once")
    click_uv = clicks[["u", "v"]].to_numpy(dtype=np.float64)
    info, s, det = _open_scaled(
        path, threshold_sigma, min_area_px, max_area_px, min_peak_sigma, background_ksize, subpixel
    )
    max_click_distance_px = _auto(max_click_distance_px, 10.0 * max(s, 1.0))
    n_reported = info.n_frames
    sums = _ClickSums(len(points))
    hint = ""
    n_frames = 0
    last: np.ndarray | None = None
    for index, gray in iter_frames(path):
        n_frames = index + 1
        last = gray
        first_shared = not sums.shared.any()
        shared = sums.add(detect_blobs(gray, **det), click_uv, max_click_distance_px)
        if shared.any() and first_shared:
            hint = _small_spot_hint(gray, click_uv[shared], det, max_click_distance_px)
        if progress is not None and n_frames % max(int(progress_every), 1) == 0:
            progress(n_frames, n_reported)
    if progress is not None:
        progress(n_frames, n_reported)
    sum_uv, sum_q, count, shared_frames = sums.sum_uv, sums.sum_q, sums.count, sums.shared
    left_out = shared_frames > 0
    lost = (count == 0) & ~left_out
    small_txt = ""
    retry = lost | left_out
    if retry.any() and det["min_area_px"] > 1:
        # Control points imaged below min_area_px (far corners of the frame, small markers): the click says
        # where the marker is, so their own spots are measured at min_area_px = 2 (the peak test still
        # applies); shared blobs stay left out and a click with no spot at all stays an error. One more
        # pass over the (short, static) video.
        small = _ClickSums(len(points))
        for _, gray in iter_frames(path):
            small.add(
                detect_blobs(gray, **{**det, "min_area_px": _SMALL_SPOT_MIN_AREA_PX}),
                click_uv,
                max_click_distance_px,
            )
        got = retry & (small.count > 0) & (small.shared == 0)
        if got.any():
            sum_uv[got], sum_q[got], count[got] = small.sum_uv[got], small.sum_q[got], small.count[got]
            shared_frames[got] = 0
            area = small.median_area()[got]
            sizes = f"{area.min():.0f}" if area.min() == area.max() else f"{area.min():.0f}-{area.max():.0f}"
            small_txt = (
                f"video '{path}': point(s) {list(points[got])} have spots of only {sizes} px, below "
                f"digitise.min_area_px = {det['min_area_px']:g}: measured on those spots (as at min_area_px "
                f"= {_SMALL_SPOT_MIN_AREA_PX}; markers this small are located less precisely)"
            )
        left_out = shared_frames > 0
        lost = (count == 0) & ~left_out
    if small_txt:
        warnings.warn(small_txt, UserWarning, stacklevel=2)
    if lost.any():
        raise TrackError(
            f"video '{path}': no blob within {max_click_distance_px:g} px of the click of point(s) "
            f"{list(points[lost])} in any of {n_frames} frames"
            + _small_spot_hint(last, click_uv[lost], det, max_click_distance_px)
        )
    if left_out.all():
        raise TrackError(
            f"video '{path}': every click picks the same blob as another click (clicks too close together, "
            "or control points that overlap in this view)" + hint
        )
    if left_out.any():
        frames_txt = ", ".join(
            f"{p} {k}" for p, k in zip(points[left_out], shared_frames[left_out], strict=True)
        )
        warnings.warn(
            f"video '{path}': points {list(points[left_out])} pick the same blob as another click "
            f"(frames out of {n_frames}: {frames_txt}; control points that overlap in this view, or clicks "
            "too close together): their centres are not measurable here, so they are left out of this "
            "camera's calibration" + hint,
            UserWarning,
            stacklevel=2,
        )
    keep = ~left_out
    mean_uv = sum_uv[keep] / count[keep, None]
    return pd.DataFrame(
        {
            "point": points[keep],
            "u_px": mean_uv[:, 0],
            "v_px": mean_uv[:, 1],
            "quality": sum_q[keep] / count[keep],
            "n_frames": count[keep].astype(np.int64),
            "click_distance_px": np.hypot(*(mean_uv - click_uv[keep]).T),
        }
    )[CALIB_COLUMNS]


class _ClickSums:
    """Per click (P) over the frames of a calibration video: the summed centres (P, 2) px and qualities of
    the blob it picks (``_click_blobs``) where no other click picks it too, the frames with such a blob
    (``count``) and the frames whose blob another click picks too (``shared``)."""

    def __init__(self, n_points: int) -> None:
        self.sum_uv = np.zeros((n_points, 2))
        self.sum_q = np.zeros(n_points)
        self.count = np.zeros(n_points, dtype=np.int64)
        self.shared = np.zeros(n_points, dtype=np.int64)
        self._areas: list[np.ndarray] = []

    def add(self, blobs: Blobs, click_uv: np.ndarray, reach_px: float) -> np.ndarray:
        """Add one frame's ``blobs`` for the clicks ``click_uv`` (P, 2) px; returns which clicks' blob is
        shared in it (P,) bool."""
        if not len(blobs):
            return np.zeros(len(self.count), bool)
        near, ok = _click_blobs(click_uv, blobs, reach_px)
        shared = _shared_blob(near, ok)
        self.shared += shared
        ok &= ~shared
        self.sum_uv[ok] += blobs.uv_px[near[ok]]
        self.sum_q[ok] += blobs.quality[near[ok]]
        self.count[ok] += 1
        self._areas.append(np.where(ok, blobs.area_px[near], np.nan))
        return shared

    def median_area(self) -> np.ndarray:
        """(P,) median area px of each click's own blob over the frames (NaN without one)."""
        if not self._areas:
            return np.full(len(self.count), np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN: a click without a blob of its own
            return np.nanmedian(np.stack(self._areas), axis=0)


def _click_blobs(uv_px: np.ndarray, blobs: Blobs, reach_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The blob each click (P, 2) px picks: the nearest within ``reach_px`` among those at least half as
    bright (peak) as the brightest within reach, so that a faint artefact next to a bright control point is
    not taken for it. Returns the blob indices (P,) and whether one was within reach (P,) bool."""
    d = np.hypot(*(uv_px[:, None, :] - blobs.uv_px[None, :, :]).transpose(2, 0, 1))  # (P, N)
    reach = d <= reach_px
    top = np.where(reach, blobs.peak[None, :], 0.0).max(axis=1, keepdims=True)
    d = np.where(reach & (blobs.peak[None, :] >= 0.5 * top), d, np.inf)
    near = np.argmin(d, axis=1)
    return near, d[np.arange(len(uv_px)), near] <= reach_px


def _small_spot_hint(gray: np.ndarray | None, uv_px: np.ndarray, det: dict, reach_px: float) -> str:
    """Why clicks found no blob of their own, when the reason is marker size: with ``min_area_px`` = 1 some
    of them pick a spot of their own in ``gray`` (``_click_blobs``) that is smaller than ``min_area_px``
    (the sizes of those spots are named); "" when none does.

    Parameters
    ----------
    gray : ndarray of uint8, shape (H, W), or None
        A frame of the calibration video.
    uv_px : ndarray, shape (P, 2)
        The clicks that found no blob or shared one, px.
    det : dict
        The detection options used (``detect_blobs`` keywords).
    reach_px : float
        ``max_click_distance_px``.
    """
    if gray is None or det["min_area_px"] <= 1:
        return ""
    small = detect_blobs(gray, **{**det, "min_area_px": 1})
    if not len(small):
        return ""
    nearest, ok = _click_blobs(uv_px, small, reach_px)
    _, inv, cnt = np.unique(nearest, return_inverse=True, return_counts=True)
    own = ok & (cnt[inv] == 1)  # a spot no other of these clicks picks
    area = small.area_px[nearest][own & (small.area_px[nearest] < det["min_area_px"])]
    if not area.size:
        return ""
    sizes = f"{area.min():.0f}" if area.min() == area.max() else f"{area.min():.0f}-{area.max():.0f}"
    return (
        f"; spots of only {sizes} px lie there, below digitise.min_area_px = "
        f"{det['min_area_px']:g}: markers this small in the image need a lower min_area_px (or a higher "
        "resolution / closer cameras)"
    )


def _shared_blob(near: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(P,) bool: the clicks whose blob ``near`` (P,) (where ``ok``) another click picks too."""
    _, inv, cnt = np.unique(near[ok], return_inverse=True, return_counts=True)
    shared = np.zeros(near.shape[0], dtype=bool)
    shared[np.flatnonzero(ok)[cnt[inv] > 1]] = True
    return shared
