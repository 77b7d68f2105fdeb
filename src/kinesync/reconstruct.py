"""Synchronised 3D reconstruction of whole trials, and the variants of the accuracy test.

Every non-reference camera's filtered (upsampled) track is sampled at the reference camera's frame times
shifted by its clock offset (and, when a clock drift was estimated, scaled by it: camera ``c``'s clock time
of reference time ``t`` is ``tau = (t - t0_c) / (1 + drift_c)``), and all cameras that see a marker are
triangulated together (DLT least squares, vectorised over frames x markers).

The four variants of the paper's accuracy test are one computation with two switches:

================== ===================================== ==========================================
variant            2D series used                          offset applied to the other cameras
================== ===================================== ==========================================
sync_filtered      filtered (``u_px, v_px``)              estimated offset (sub-frame)
sync_unfiltered    unfiltered Fourier interpolation       estimated offset (sub-frame)
                   (``u_unfiltered_px, v_unfiltered_px``)
unsync_filtered    filtered                               offset rounded to whole frames ("by hand")
unsync_unfiltered  unfiltered                             offset rounded to whole frames
================== ===================================== ==========================================

With the offset rounded to whole frames the other camera is sampled exactly at its own frames, so the
``unsync_unfiltered`` variant is the raw (gap-filled) digitised data paired frame to frame. The unsync
variants ignore drift (hand alignment knows no clock rate). Cameras may run at different frame rates; the
output is always on the reference camera's frames. With three or more cameras each marker in each frame is
triangulated from whichever cameras see it (at least ``min_cameras``); ``n_cameras`` says how many.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from kinesync import dlt
from kinesync.digitise_track import viterbi_path
from kinesync.errors import TrackError
from kinesync.filtering import sample_tracks

__all__ = [
    "VARIANTS",
    "apply_swaps",
    "blunders",
    "orphan_fills",
    "reconstruct_trial",
    "reconstruct_variants",
    "reject_outlier_cameras",
    "resolve_label_groups",
]

#: variant name -> (filtered columns?, sub-frame offset?)
VARIANTS: dict[str, tuple[bool, bool]] = {
    "sync_filtered": (True, True),
    "sync_unfiltered": (False, True),
    "unsync_filtered": (True, False),
    "unsync_unfiltered": (False, False),
}

COLUMNS = ["frame", "time_s", "marker", "x_mm", "y_mm", "z_mm", "residual_px", "n_cameras", "filled"]


def apply_swaps(filtered: pd.DataFrame, swaps: Sequence[Sequence[str]], /) -> pd.DataFrame:
    """Exchange marker labels, e.g. ``[("A", "B")]``, as found by synchronisation.

    The exchanges are applied one after another, so pairs that share a label compose: ``[("ankle", "heel"),
    ("heel", "toe")]`` turns the rows labelled ankle, heel, toe into heel, toe, ankle.
    """
    if not swaps:
        return filtered
    current = filtered["marker"].to_numpy(dtype=object).copy()
    for a, b in swaps:
        is_a, is_b = current == a, current == b
        current[is_a], current[is_b] = b, a
    out = filtered.copy()
    out["marker"] = current
    return out


def _pair_group_residual(
    coefficients: np.ndarray, a_px: np.ndarray, b_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Two-camera residual of a marker group: sum over its markers of the reprojection RMS (px) and the
    number of markers both cameras see, per frame. ``a_px``, ``b_px`` (T, k, 2); coefficients (2, 11)."""
    tri = dlt.triangulate_with_residuals(coefficients, np.stack([a_px, b_px]))
    r = tri.residual_px  # (T, k), NaN where either camera misses the marker
    return np.nansum(r, axis=1), np.isfinite(r).sum(axis=1)


def resolve_label_groups(
    coefficients: np.ndarray,
    pixels_px: np.ndarray,
    groups: Sequence[Sequence[int]],
    /,
    *,
    min_gain_px: float = 0.5,
    ratio: float = 3.0,
    switch_px: float = 2.0,
    interchangeable: bool = False,
) -> tuple[np.ndarray, dict[str, int]]:
    """Make the labels of marker groups consistent between the cameras, frame by frame.

    A labeller that orders close markers by their image geometry (the foot: heel behind, toe ahead) can
    permute them in some frames of one view. For every frame and group, each camera's labels are compared
    with every other camera's under every permutation of the group (two-camera triangulation residual):
    a camera is relabelled when a permutation fits the anchor camera better than its own labels by
    ``ratio`` and by ``min_gain_px`` (summed over the group). The anchor is the camera that needs the fewest
    relabellings (the reference first on ties); with a strict majority of cameras agreeing, the others are
    relabelled; without one (always so with two cameras that disagree) the group is left out of that frame
    in the disagreeing cameras: a gap, never a point from the wrong marker.

    With three or more cameras a first pass decides each camera's permutation over time
    (:func:`_relabel_runs`): a labeller's permutation lasts for runs of frames, and in some frames of a run
    the wrong labels fit the other cameras about as well as the right ones (a close pair on nearly the same
    epipolar line), where the frame-by-frame test cannot tell. The run is decided by the frames that can.

    Parameters
    ----------
    coefficients : ndarray, shape (C, 11)
        DLT coefficients; camera 0 is the reference.
    pixels_px : ndarray, shape (C, T, M, 2)
        Undistorted pixels at common times; NaN = not seen.
    groups : sequence of sequences of int
        Marker indices (into M) of each group whose labels may be permuted (2 or 3 markers).
    min_gain_px, ratio : float
        Decision thresholds (above).
    switch_px : float
        Cost of a change of permutation between frames in the first pass (px of group residual; 0: no
        first pass).
    interchangeable : bool
        The labels mean nothing in themselves (the two ends of a rod, which a labeller can exchange
        wherever it loses them): without a strict majority the disagreeing cameras take the anchor's labels
        (the reference's, with two cameras) instead of losing the group.

    Returns
    -------
    pixels : ndarray, shape (C, T, M, 2)
        A corrected copy.
    counts : dict
        ``relabelled`` (camera-frames whose group was permuted) and ``dropped`` (camera-frames left out).
    """
    px = np.array(pixels_px, dtype=float, copy=True)
    C, T = px.shape[:2]
    counts = {"relabelled": 0, "dropped": 0}
    if C < 2:
        return px, counts
    for grp in groups:
        g = np.asarray(list(grp), dtype=np.intp)
        perms = list(itertools.permutations(range(g.size)))
        if C >= 3 and switch_px > 0:
            counts["relabelled"] += _relabel_runs(coefficients, px, g, perms, switch_px, min_gain_px)
        # inverse[k]: the permutation that undoes perms[k] (camera a against b under perms[k] pairs the same
        # markers as b against a under its inverse, so each camera pair is computed once)
        inverse = np.array([perms.index(tuple(np.argsort(p))) for p in perms], dtype=np.intp)
        # best[a, b]: (T,) index of camera b's best permutation against anchor a (0 = its own labels)
        best = np.zeros((C, C, T), dtype=np.intp)
        for a, b in itertools.combinations(range(C), 2):
            res = []
            for p in perms:
                r, n = _pair_group_residual(coefficients[[a, b]], px[a][:, g], px[b][:, g[list(p)]])
                res.append(np.where(n >= 2, r, np.nan))
            res = np.stack(res)  # (P, T)
            with np.errstate(invalid="ignore"):
                k = np.argmin(np.where(np.isfinite(res), res, np.inf), axis=0)
                r_own, r_best = res[0], res[k, np.arange(T)]
                change = (r_own > ratio * r_best) & (r_own - r_best > min_gain_px)
            best[a, b] = np.where(change, k, 0)
            best[b, a] = inverse[best[a, b]]
        n_changes = (best != 0).sum(axis=1)  # (C anchors, T)
        anchor = np.argmin(n_changes, axis=0)  # ties: the lowest index, the reference first
        for t in np.flatnonzero(n_changes.min(axis=0) > 0):
            a = anchor[t]
            changed = np.flatnonzero(best[a, :, t] != 0)
            if interchangeable or 2 * changed.size < C:  # a strict majority agrees with the anchor
                for b in changed:
                    px[b, t, g] = px[b, t, g[list(perms[best[a, b, t]])]]
                counts["relabelled"] += int(changed.size)
            else:
                for b in changed:
                    px[b, t, g] = np.nan
                counts["dropped"] += int(changed.size)
    return px, counts


def _relabel_runs(
    coefficients: np.ndarray,
    px: np.ndarray,
    g: np.ndarray,
    perms: list[tuple[int, ...]],
    switch_px: float,
    min_gain_px: float,
) -> int:
    """Per camera, the group's permutation over time that fits the other cameras best; applied in place.

    For camera b and permutation p, the cost of frame t is the smallest over the other cameras of the
    two-camera group residual (:func:`_pair_group_residual`, px) with b's group permuted by p (0 where no
    other camera sees two of its markers: no evidence); the smallest, so that a right camera is not pulled
    over by one wrong camera. A Viterbi pass over the frames with ``switch_px`` per change picks the path
    (ties: the camera's own labels). A run of frames on another permutation counts only when its mean gain
    over the run's frames with evidence is at least ``min_gain_px`` / 5 and its total at least ``switch_px``.
    Greedy: the camera with the largest total gain is relabelled first and the others are decided again
    against it, until no camera gains (taken in camera order, a right reference camera was pulled over by
    the wrong one where the third camera missed the foot: 73 mm errors, measured).

    Measured on a rendered 3-camera walk at 640x480 (a recorded walk) whose third camera had ankle and heel
    swapped in 40 of 68 frames: ankle and heel reconstructed in all 67 frames instead of 54-55 (the frames
    the frame-by-frame test could not decide were outliers or ambiguous points), worst error 1.3 and 2.2
    mm (ankle RMSE 0.37 -> 0.42 mm over the 13 more frames); the other 21 rendered walks (2-4 cameras)
    unchanged.

    Returns
    -------
    int
        Camera-frames relabelled.
    """
    C, T = px.shape[:2]
    n_changed = 0
    for _ in range(C):
        best_b, best_gain, best_runs = -1, 0.0, []
        for b in range(C):
            gain_b, runs = _camera_runs(coefficients, px, g, perms, b, switch_px, min_gain_px)
            if gain_b > best_gain:
                best_b, best_gain, best_runs = b, gain_b, runs
        if best_b < 0:
            break
        for run, k in best_runs:
            px[np.ix_([best_b], run, g)] = px[best_b][np.ix_(run, g[list(perms[k])])][None]
            n_changed += run.size
    return n_changed


def _camera_runs(
    coefficients: np.ndarray,
    px: np.ndarray,
    g: np.ndarray,
    perms: list[tuple[int, ...]],
    b: int,
    switch_px: float,
    min_gain_px: float,
) -> tuple[float, list[tuple[np.ndarray, int]]]:
    """Camera ``b``'s qualifying runs (frames, permutation index) of :func:`_relabel_runs` and their gain."""
    T = px.shape[1]
    cost = np.zeros((T, len(perms)))
    evidence = np.zeros(T, bool)
    for k, p in enumerate(perms):
        best = np.full(T, np.inf)
        for a in range(px.shape[0]):
            if a != b:
                r, m = _pair_group_residual(coefficients[[a, b]], px[a][:, g], px[b][:, g[list(p)]])
                best = np.minimum(best, np.where(m >= 2, r, np.inf))
        cost[:, k] = np.where(np.isfinite(best), best, 0.0)
        evidence |= np.isfinite(best)
    if not evidence.any():
        return 0.0, []
    path = viterbi_path(cost, switch_px)  # (T,) permutation index per frame
    edges = np.flatnonzero(np.diff(path)) + 1
    total, runs = 0.0, []
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, T], strict=True):
        k = int(path[lo])
        if k == 0:
            continue
        run = np.arange(lo, hi)
        ev = run[evidence[run]]
        gain = cost[ev, 0] - cost[ev, k]
        if ev.size == 0 or gain.sum() < switch_px or gain.mean() < 0.2 * min_gain_px:
            continue
        total += float(gain.sum())
        runs.append((run, k))
    return total, runs


def reject_outlier_cameras(
    coefficients: np.ndarray,
    pixels_px: np.ndarray,
    /,
    *,
    factor: float = 5.0,
    floor_px: float = 0.3,
    gain: float = 3.0,
) -> tuple[np.ndarray, int]:
    """Leave out the one camera that does not fit a point seen by three or more cameras.

    A camera's sample can be off in a few frames where the others are right: a wrong blob taken in that
    view, labels permuted and smeared by the filter around the frames where :func:`resolve_label_groups`
    put them right, a marker half hidden. Such a point has a large triangulation residual. For every point
    seen by at least three cameras whose residual exceeds ``max(factor x median, floor_px)`` (the median
    over all points of the call of each point's best residual with or without one camera: robust to a
    camera that is off in most points), each camera is left out in turn; the camera whose removal gives the
    smallest residual is removed when that residual is at most ``1 / gain`` of the full one. At most one
    camera per point (the remaining ones must still agree: with four or more cameras a second outlier in
    the same point is kept). When leaving out either of two cameras fits so (three cameras, the wrong
    sample near the epipolar line of one of the good ones, which then agree on a wrong point: measured on a
    rendered 3-camera walk whose ankle and heel were swapped in one view, 25 mm off at 0.01 px residual),
    the whole point is left out. Its cost there: 16 of 195 foot points (8 %) became gaps, most of which the
    smallest residual had got right (foot RMSE unchanged); on 21 other rendered walks one point. With the
    temporal pass of :func:`resolve_label_groups` that walk has 8 foot points more than before both (ankle
    and heel 67 of 67 frames, the toe 65 of 67).

    Parameters
    ----------
    coefficients : ndarray, shape (C, 11)
        DLT coefficients.
    pixels_px : ndarray, shape (C, ..., 2)
        Undistorted pixels; NaN = not seen.
    factor, floor_px, gain : float
        Decision thresholds (above); ``floor_px`` in px.

    Returns
    -------
    pixels : ndarray, shape (C, ..., 2)
        A copy with the removed cameras' samples set to NaN (every camera's, for an ambiguous point).
    n_removed : int
        Number of camera samples removed.
    """
    px = np.array(pixels_px, dtype=float, copy=True)
    C = px.shape[0]
    if C < 3:
        return px, 0
    flat = px.reshape(C, -1, 2)
    tri = dlt.triangulate_with_residuals(coefficients, flat)
    r = tri.residual_px
    if not np.isfinite(r).any():
        return px, 0
    multi = np.flatnonzero(tri.n_cameras >= 3)
    if multi.size == 0:
        return px, 0
    left_out = []
    for c in range(C):
        keep = [i for i in range(C) if i != c]
        sub = dlt.triangulate_with_residuals(coefficients[keep], flat[keep][:, multi])
        left_out.append(np.where(np.isfinite(sub.residual_px), sub.residual_px, np.inf))
    res_all = np.stack(left_out)  # (C, N multi)
    # The scale: the median of each point's best fit, with or without one camera (a camera off in most
    # frames, e.g. an offset or labels wrong for most of a rod trial, would raise the median of the full
    # residuals above its own outliers).
    best = np.where(np.isfinite(r), r, np.inf)
    best[multi] = np.minimum(best[multi], res_all.min(axis=0))
    best = best[np.isfinite(best)]
    limit = max(factor * float(np.median(best)), floor_px) if best.size else floor_px
    with np.errstate(invalid="ignore"):
        is_bad = r[multi] > limit
    bad = multi[is_bad]
    if bad.size == 0:
        return px, 0
    res = res_all[:, is_bad]  # (C, B)
    fits = res * gain <= r[bad]  # (C, B): the others agree once this camera is left out
    worst = np.argmin(res, axis=0)
    one = fits.sum(axis=0) == 1
    flat[worst[one], bad[one]] = np.nan
    # Two cameras that could each be the odd one out: a wrong sample that lies on (near) the epipolar line
    # of one good camera fits it as well as the other good camera does. No camera can be told wrong; the
    # point is left out (a gap, never a point from a consistent but wrong pair).
    ambiguous = bad[fits.sum(axis=0) >= 2]
    n_ambiguous = int(np.isfinite(flat[:, ambiguous]).all(axis=-1).sum())
    flat[:, ambiguous] = np.nan
    return px, int(one.sum()) + n_ambiguous


def _changed_samples(before_px: np.ndarray, after_px: np.ndarray) -> np.ndarray:
    """(C, T, M) bool: samples seen in `before_px` that `after_px` (same shape (C, T, M, 2)) left out or
    moved (relabelled)."""
    seen = np.isfinite(before_px).all(axis=-1)
    with np.errstate(invalid="ignore"):
        kept = (after_px == before_px).all(axis=-1)
    return seen & ~kept


def orphan_fills(filled: np.ndarray, suspect: np.ndarray, /, *, edges_suspect: bool = True) -> np.ndarray:
    """Gap-filled samples next to a suspect measured sample of the same camera and marker.

    The filter fills a gap by interpolating between the measured samples on either side; where one of
    them is wrong (a blob of another marker, labels permuted), so is the whole fill, and with two cameras
    the residual cannot show it (the wrong point moves along the other camera's ray: on a rendered
    3-camera walk a two-frame fill after a heel blob taken for the ankle put the ankle 35 mm off at
    0.002 px residual).

    A run at the start or the end of the times interpolates from a sample outside them (a camera started
    before the reference, or stopped after it), which no step checked: with ``edges_suspect`` it counts as
    next to a suspect sample. On a rendered 3-camera walk of recorded motion, the camera started 3.9 frames
    early had ankle and heel exchanged in its first four frames (before the foot merged in its view); its
    fill across the merge put both 21-22 mm off in the reference's first frame, with two cameras there.
    Leaving such runs out cost 1-4 of ~250 points in 8 of 180 rendered trials and took those two walks
    from 2.19 and 1.66 to 0.91 and 0.90 mm RMSE (the other six within +-0.08 mm).

    Parameters
    ----------
    filled : ndarray of bool, shape (C, T, M)
        Samples (camera, time, marker) that lie in, or interpolate from, a filled gap.
    suspect : ndarray of bool, shape (C, T, M)
        Measured samples found wrong (relabelled, left out, or part of a blunder).
    edges_suspect : bool, default True
        The neighbours before the first and after the last time count as suspect (never checked).

    Returns
    -------
    ndarray of bool, shape (C, T, M)
        The filled samples of every run of consecutive filled samples whose neighbour before or after
        (in time) is suspect.
    """
    filled = np.asarray(filled, dtype=bool)
    suspect = np.asarray(suspect, dtype=bool) & ~filled
    T = filled.shape[1]
    t = np.arange(T)[None, :, None]
    # index of the last non-filled sample at or before each t (-1: none), and the next at or after (T)
    before = np.maximum.accumulate(np.where(filled, -1, t), axis=1)
    after = np.flip(np.minimum.accumulate(np.flip(np.where(filled, T, t), axis=1), axis=1), axis=1)
    edge = np.full_like(suspect[:, :1], edges_suspect)  # index -1 and T: outside the reconstructed times
    padded = np.concatenate([suspect, edge], axis=1)
    hit_before = np.take_along_axis(padded, np.where(before < 0, T, before), axis=1)
    hit_after = np.take_along_axis(padded, after, axis=1)
    return filled & (hit_before | hit_after)


def blunders(
    residual_px: np.ndarray, limit_px: float, group_limit_px: float, groups: Sequence[Sequence[int]], /
) -> np.ndarray:
    """Points over the residual limit, and in their frames the other markers of their label groups over the
    stricter group limit (see ``reconstruct_trial``'s ``max_residual_group_factor``).

    Parameters
    ----------
    residual_px : ndarray, shape (T, M)
        Reprojection residual of every point (NaN: no point).
    limit_px, group_limit_px : float
        The limits (px; ``inf``: none).
    groups : sequence of sequences of int
        Marker indices (into M) of each label group.

    Returns
    -------
    ndarray of bool, shape (T, M)
    """
    with np.errstate(invalid="ignore"):
        out = residual_px > limit_px
        strict = residual_px > group_limit_px
    for grp in groups:
        g = np.asarray(list(grp), dtype=np.intp)
        out[:, g] |= out[:, g].any(axis=1)[:, None] & strict[:, g]
    return out


def whole_frame_offset_s(offset_s: float, fps: float) -> float:
    """The offset rounded to whole frames of a camera at `fps` Hz (how cameras are aligned by hand)."""
    return float(np.round(offset_s * fps) / fps)


def reconstruct_trial(
    filtered: Mapping[str, pd.DataFrame],
    calibrations: Mapping[str, dlt.CalibrationResult],
    offsets_s: Mapping[str, float],
    /,
    *,
    reference: str,
    fps: Mapping[str, float],
    markers: Sequence[str],
    swaps: Mapping[str, Sequence[Sequence[str]]] | None = None,
    drift: Mapping[str, float] | None = None,
    filtered_columns: bool = True,
    subframe: bool = True,
    min_cameras: int = 2,
    label_groups: Sequence[Sequence[str]] = (),
    swap_groups: Sequence[Sequence[str]] = (),
    reject_outliers: bool = True,
    prefer_measured: bool = True,
    max_residual_factor: float = 40.0,
    max_residual_min_px: float = 0.3,
    max_residual_group_factor: float = 10.0,
    drop_orphan_fills: bool = True,
    fill_weight: float = 0.02,
    source: str = "<trial>",
) -> pd.DataFrame:
    """Triangulate every marker at the reference camera's frame times.

    Parameters
    ----------
    filtered : mapping of camera to DataFrame
        Filtered tables (``docs/design.md``), each in its camera's own clock.
    calibrations : mapping of camera to CalibrationResult
        DLT calibration of every camera (distortion, if any, is removed from the pixels first).
    offsets_s : mapping of camera to float
        Clock offset ``t0_cam - t0_ref`` in s of every non-reference camera.
    reference : str
        The reference camera; its frames define the output times.
    fps : mapping of camera to float
        Frame rate of every camera in Hz.
    markers : sequence of str
        Markers to reconstruct, in output order.
    swaps : mapping of camera to list of label pairs, optional
        Label exchanges found by synchronisation (rod ends), applied before sampling.
    drift : mapping of camera to float, optional
        Clock-rate difference of each camera (``SyncResult.drift``; dimensionless, missing = 0): the camera
        is sampled at ``(t - offset) / (1 + drift)`` of its own clock. Applied only with ``subframe``.
    filtered_columns : bool
        Use the filtered series (``u_px, v_px``) or the unfiltered interpolation.
    subframe : bool
        Apply the offsets as estimated, or rounded to whole frames of each camera.
    min_cameras : int
        Markers seen by fewer cameras in a frame are left out.
    label_groups : sequence of sequences of str
        Groups of markers whose labels a camera may have permuted in some frames (gait: ankle, heel,
        toe); made consistent between the cameras frame by frame (:func:`resolve_label_groups`). Only
        with ``subframe`` (a whole-frame alignment leaves residuals that could pass for a permutation).
    swap_groups : sequence of sequences of str
        Groups of markers whose labels are interchangeable (the two ends of a rod): a camera's labeller may
        have exchanged them after losing them (the ends merge in a view along the rod), so each camera
        takes, frame by frame, the labels that fit the others (:func:`resolve_label_groups` with
        ``interchangeable``), after ``swaps``. In every variant (an exchanged pair is far off whatever the
        timing).
    reject_outliers : bool
        With three or more cameras, leave out the one camera that does not fit a point
        (:func:`reject_outlier_cameras`). Only with ``subframe``, as ``label_groups``.
    prefer_measured : bool
        A camera's gap-filled sample (``filled``) is left out of a point that at least ``max(2,
        min_cameras)`` other cameras measured (with three or more cameras: the interpolation across a gap
        can be far off for a fast foot).
    max_residual_factor, max_residual_min_px : float
        A point whose reprojection residual exceeds ``max(max_residual_factor x median, max_residual_min_px)``
        (median over the trial's points) is left out: the cameras' samples do not belong to one point (a
        wrong blob or label that no other camera can outvote, e.g. with two cameras). Clean rendered trials
        reach ~30x the median (the low-pass treats a fast foot differently at each camera's sample times);
        blunders 50-1000x. ``max_residual_factor=0`` keeps every point. Only with ``subframe`` (a
        whole-frame alignment leaves large residuals by design).
    max_residual_group_factor : float
        In a frame where a marker of a ``label_groups`` group is over that limit, the group's other markers
        are held to ``max_residual_group_factor x median`` (0: no stricter limit): a camera whose labels
        failed for one close marker often failed for the others, and with two cameras such a point moves
        along the other camera's ray at a small residual. 10x is about the 98th percentile of the foot
        points' residuals (two cameras) on 74 rendered walks. Measured on a rendered 1/50 s walk where the
        blur lost one view's foot for four frames and the labels came back wrong: an ankle 71 mm off at 29x
        the median, next to a heel and a toe over the limit, left out (walk RMSE 4.97 -> 1.04 mm); the
        other 72 walks of 36 studies unchanged but one, the same case at an older version (6.90 -> 4.85).
    drop_orphan_fills : bool
        A gap fill is an interpolation between the measured samples on either side of the gap: where a
        step above relabelled or left out such a sample of a camera (or the point there is a blunder of
        the residual test, whose cameras cannot be told apart), the camera's fill next to it follows a
        wrong endpoint and is left out too (:func:`orphan_fills`); so is a fill at the first or last
        reference frame, whose endpoint lies outside the reference's times, where nothing checked it.
    fill_weight : float
        Weight, in the least squares of a point, of a camera's gap-filled sample (``filled``: a gap's
        interpolation, or a merged pair's midpoint) where another camera measured the point (1: as a
        measurement). A small weight keeps of the fill only what the measuring cameras leave open, e.g.
        with two cameras the depth along the measured ray (the fill's component along the epipolar
        line), and drops its error across it; the residual limits still judge the equal-weight fit.
        Measured (2026-12-21, true cameras and offset, 32 rendered walks of 16 studies, 2-4 cameras):
        0.02 against 1 made no walk worse by more than 0.001 mm; better: 3-camera walks 0.370 -> 0.365,
        0.386 -> 0.383 and 0.416 -> 0.409 mm, a 4-stride walk 2.61 -> 2.47 mm, and a walk whose ankle and
        heel one of two cameras saw only merged, tracked there by their midpoint
        (``filter.pair_midpoints``), 1.11 -> 0.91 mm (ankle and heel 2.6-2.7 -> 2.1-2.2 mm). A PCHIP fill of
        a 3-frame knee gap (tests): 3.5 -> 0.4 mm.

    Returns
    -------
    DataFrame
        Columns ``frame, time_s, marker, x_mm, y_mm, z_mm, residual_px, n_cameras, filled``; ``time_s`` in
        the reference clock; one row per reconstructed frame x marker, sorted by marker then frame.
        ``filled`` (bool): a camera's sample used for the point lies in (or interpolates from) a gap that
        the filter filled (``filter.max_gap_s``), or is a merged pair's midpoint (``filter.pair_midpoints``):
        where no other camera measured the point it follows the interpolation, not a measurement, and can
        be far off for a fast foot (tens of mm on real walks at 25 fps). ``residual_px``: the RMS
        reprojection residual of the equal-weight fit of the cameras used (``fill_weight`` moves the point,
        not the residual). ``n_cameras``: the cameras used for the point (after the cameras left out above).

    Raises
    ------
    TrackError
        A camera without calibration, an empty reference track, or a marker reconstructed in no frame (a
        camera's filter may leave a marker out, ``filter_tracks(missing_ok=True)``, when three or more
        cameras film the trial).
    """
    if not 0.0 < fill_weight <= 1.0:
        raise ValueError(f"fill_weight must be in (0, 1], got {fill_weight!r}")
    cameras = [reference, *[c for c in filtered if c != reference]]
    missing = [c for c in cameras if c not in calibrations]
    if missing:
        raise TrackError(f"{source}: no calibration for camera(s) {missing}")
    cols = ("u_px", "v_px") if filtered_columns else ("u_unfiltered_px", "v_unfiltered_px")
    ref = filtered[reference]
    if ref.empty:
        raise TrackError(f"{source}: the reference camera '{reference}' has no filtered samples")
    whole = np.round(ref["frame"].to_numpy()) == ref["frame"].to_numpy()
    frames = np.unique(ref["frame"].to_numpy()[whole]).astype(np.int64)
    times = frames / float(fps[reference])
    T, M, C = len(frames), len(markers), len(cameras)
    pixels = np.full((C, T, M, 2), np.nan)
    filled = np.zeros((C, T, M), bool)  # the camera's sample lies in (or interpolates from) a filled gap
    for ci, cam in enumerate(cameras):
        df = filtered[cam] if cam == reference else apply_swaps(filtered[cam], (swaps or {}).get(cam, ()))
        shift, rate = 0.0, 1.0
        if cam != reference:
            off = float(offsets_s[cam])
            shift = off if subframe else whole_frame_offset_s(off, float(fps[cam]))
            rate = 1.0 + float((drift or {}).get(cam, 0.0)) if subframe else 1.0
        has_flag = "filled" in df.columns
        sampled = sample_tracks(
            df, (times - shift) / rate, markers=list(markers), columns=(*cols, "filled") if has_flag else cols
        )
        uv = sampled[..., :2]
        if has_flag:  # > 0: the sample lies in a filled gap or interpolates from one
            filled[ci] = np.isfinite(uv).all(axis=-1) & (np.nan_to_num(sampled[..., 2]) > 0)
        calib = calibrations[cam]
        if calib.distortion:
            uv = dlt.undistort_pixels(uv.reshape(-1, 2), calib.distortion).reshape(uv.shape)
        pixels[ci] = uv
    coefficients = np.stack([calibrations[c].coefficients for c in cameras])
    # before the consistency steps: which measured samples they change, and the filter's own fills
    sampled_px, filled_at_start = pixels.copy(), filled.copy()
    index = {m: i for i, m in enumerate(markers)}
    swap_idx = [g for g in ([index[m] for m in grp if m in index] for grp in swap_groups) if len(g) >= 2]
    if swap_idx:
        pixels, _ = resolve_label_groups(coefficients, pixels, swap_idx, interchangeable=True)
    groups = [[index[m] for m in grp if m in index] for grp in label_groups]
    groups = [g for g in groups if len(g) >= 2]
    if groups and subframe:
        pixels, _ = resolve_label_groups(coefficients, pixels, groups)
    if prefer_measured:
        measured = (np.isfinite(pixels).all(axis=-1) & ~filled).sum(axis=0)  # (T, M)
        pixels[filled & (measured >= max(2, min_cameras))[None]] = np.nan
    if reject_outliers and subframe:
        pixels, _ = reject_outlier_cameras(coefficients, pixels)
    filled &= np.isfinite(pixels).all(axis=-1)  # the samples still used
    changed = _changed_samples(sampled_px, pixels) & ~filled_at_start
    tri = _triangulate(coefficients, pixels, filled, min_cameras=min_cameras, fill_weight=fill_weight)
    limit = group_limit = np.inf
    blunder = np.zeros((T, M), bool)  # points left out by the residual limits
    if max_residual_factor > 0 and subframe and np.isfinite(tri.residual_px).any():
        median = float(np.nanmedian(tri.residual_px))
        limit = max(max_residual_factor * median, max_residual_min_px)
        if max_residual_group_factor > 0:
            group_limit = min(max_residual_group_factor * median, limit)
        blunder = blunders(tri.residual_px.reshape(T, M), limit, group_limit, groups)
        # a blunder's cameras cannot be told apart: each camera's sample there is suspect
        changed |= blunder[None] & np.isfinite(pixels).all(axis=-1) & ~filled
    if drop_orphan_fills:
        orphans = orphan_fills(filled_at_start, changed) & filled  # runs of the filter's own fills
        if orphans.any():
            pixels[orphans] = np.nan
            filled &= ~orphans
            tri = _triangulate(coefficients, pixels, filled, min_cameras=min_cameras, fill_weight=fill_weight)
            blunder = blunders(tri.residual_px.reshape(T, M), limit, group_limit, groups)  # the final points
    tri.points_mm[blunder.reshape(-1)] = np.nan
    out = pd.DataFrame(
        {
            "frame": np.repeat(frames, M),
            "time_s": np.repeat(times, M),
            "marker": np.tile(np.asarray(markers, dtype=object), T),
            "x_mm": tri.points_mm[:, 0],
            "y_mm": tri.points_mm[:, 1],
            "z_mm": tri.points_mm[:, 2],
            "residual_px": tri.residual_px,
            "n_cameras": tri.n_cameras.astype(np.int64),
            "filled": filled.any(axis=0).reshape(-1),
        }
    )
    out = out[np.isfinite(out["x_mm"].to_numpy())]
    lost = [m for m in markers if not (out["marker"] == m).any()]
    if lost:
        having = {m: [c for c in cameras if (filtered[c]["marker"] == m).any()] for m in lost}
        raise TrackError(
            f"{source}: marker(s) {lost} reconstructed in no frame (seen by fewer than {max(2, min_cameras)} "
            f"cameras at every reference frame; cameras with a filtered track: "
            + "; ".join(f"{m}: {having[m] or 'none'}" for m in lost)
            + ")"
        )
    order = {m: i for i, m in enumerate(markers)}
    out = out.assign(_m=out["marker"].map(order)).sort_values(["_m", "frame"], kind="stable")
    return out.drop(columns="_m").reset_index(drop=True)[COLUMNS]


def _triangulate(
    coefficients: np.ndarray, pixels: np.ndarray, filled: np.ndarray, *, min_cameras: int, fill_weight: float
) -> dlt.Triangulation:
    """Points of ``pixels`` (C, T, M, 2) px, flattened to T M: a camera's filled sample (``filled`` (C, T,
    M)) of a point that another camera measured weighs ``fill_weight``; the residuals are those of the
    equal-weight fit (how far the cameras' samples are from one point, which the residual limits judge:
    with the fill weighted down its error across the epipolar line would all show in its own residual)."""
    C, T, M = filled.shape
    flat = pixels.reshape(C, T * M, 2)
    tri = dlt.triangulate_with_residuals(coefficients, flat, min_cameras=min_cameras)
    if fill_weight == 1.0:
        return tri
    measured = (np.isfinite(pixels).all(axis=-1) & ~filled).any(axis=0)  # (T, M)
    low = filled & measured[None]
    if not low.any():
        return tri
    weights = np.where(low, fill_weight, 1.0).reshape(C, T * M)
    points = tri.points_mm.copy()
    k = low.any(axis=0).reshape(-1)  # only the points with a weighted sample change
    points[k] = dlt.triangulate_with_residuals(
        coefficients, flat[:, k], min_cameras=min_cameras, weights=weights[:, k]
    ).points_mm
    return dlt.Triangulation(points_mm=points, residual_px=tri.residual_px, n_cameras=tri.n_cameras)


def reconstruct_variants(
    filtered: Mapping[str, pd.DataFrame],
    calibrations: Mapping[str, dlt.CalibrationResult],
    offsets_s: Mapping[str, float],
    /,
    **kwargs,
) -> pd.DataFrame:
    """All four variants of :data:`VARIANTS` in one table with a ``variant`` column.

    Takes the arguments of :func:`reconstruct_trial` except `filtered_columns` and `subframe`.
    """
    parts = []
    for name, (filt, sub) in VARIANTS.items():
        part = reconstruct_trial(
            filtered, calibrations, offsets_s, filtered_columns=filt, subframe=sub, **kwargs
        )
        parts.append(part.assign(variant=name))
    return pd.concat(parts, ignore_index=True)
