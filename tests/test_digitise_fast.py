"""The digitiser's fast paths give the answer of the general paths, bit for bit (benchmark issue 7).

- ``detect_blobs_near`` (lean tracking-mode measurement, transposed top-hat, per-grey-level tables)
  against the implementation it replaced (strided window view, tall mosaic, float difference image,
  ``_measure``, numpy window selection), on random scenes that include touching markers (the split
  fallback), windows clipped at the image border, missing predictions, distractors and JPEG artefacts;
- ``SlotTracker.update``'s unique-nearest fast path against the general path (Hungarian assignment, group
  retry, merge check) on constructed cases, including ones where the fast path must not be taken;
- the batched Viterbi of ``label_slots`` and the batched per-frame storage of ``digitise_markers``;
- end to end: ``digitise_markers`` on simulated 320x240 and 640x480 videos with the fast paths disabled gives
  the same table.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

import kinesync.digitise as digitise
import kinesync.digitise_blobs as blobs_mod
import kinesync.digitise_track as track_mod
from kinesync.digitise_blobs import Blobs, detect_blobs_near
from kinesync.digitise_track import SlotTracker

FIELDS = ("u_px", "v_px", "area_px", "peak", "quality", "roundness", "flux")


# ------------------------------------------------------------------------------------- detect_blobs_near
def near_reference(gray: np.ndarray, centres: np.ndarray, *, half_px: int, noise: tuple, **det) -> Blobs:
    """detect_blobs_near as it was before the lean path (the general measurement, numpy selection)."""
    opts = {
        "threshold_sigma": 6.0,
        "min_contrast": 12.0,
        "min_area_px": 3,
        "max_area_px": 150,
        "min_peak_sigma": 10.0,
        "background_ksize": 7,
        "split_fraction": 0.5,
        "min_roundness": inspect.signature(detect_blobs_near).parameters["min_roundness"].default,
    } | det
    h, w = gray.shape
    ped, sigma = float(noise[0]), float(noise[1])
    c = np.asarray(centres, dtype=np.float64)
    c = c[np.isfinite(c).all(axis=1)]
    size = 2 * int(half_px) + 1
    if c.shape[0] == 0 or size > min(h, w):
        return Blobs.empty(ped, sigma)
    ci = np.rint(c).astype(np.int64)
    c0 = np.clip(ci[:, 0] - half_px, 0, w - size)
    r0 = np.clip(ci[:, 1] - half_px, 0, h - size)
    win = np.lib.stride_tricks.sliding_window_view(gray, (size, size))[r0, c0]
    mosaic = win.reshape(win.shape[0] * size, size)
    k = int(opts["background_ksize"]) | 1
    tophat = cv2.morphologyEx(
        mosaic, cv2.MORPH_TOPHAT, np.ones((k, k), np.uint8), borderType=cv2.BORDER_REPLICATE
    )
    diff = tophat.astype(np.float32) - np.float32(ped)
    thr = max(opts["threshold_sigma"] * sigma, float(opts["min_contrast"]))
    m = blobs_mod._measure(
        diff,
        thr,
        sigma,
        min_area_px=opts["min_area_px"],
        max_area_px=opts["max_area_px"],
        min_peak_sigma=opts["min_peak_sigma"],
        split_fraction=opts["split_fraction"],
        min_roundness=opts["min_roundness"],
    )
    if m is None:
        return Blobs.empty(ped, sigma)
    cu, cv, area, pk, roundness, quality, bbox, flux = m
    kw = bbox[:, 1] // size
    top = bbox[:, 1] - kw * size
    u = cu + c0[kw]
    v = cv - kw * size + r0[kw]
    dc = (u[:, None] - (c0 + half_px)[None, :]) ** 2 + (v[:, None] - (r0 + half_px)[None, :]) ** 2
    inner = (bbox[:, 0] > 0) & (top > 0) & (bbox[:, 0] + bbox[:, 2] < size) & (top + bbox[:, 3] < size)
    order = np.flatnonzero(inner & (np.argmin(dc, axis=1) == kw))
    return Blobs(
        u[order], v[order], area[order], pk[order], quality[order], roundness[order], ped, sigma, flux[order]
    )


def render(
    shape: tuple[int, int], centres: np.ndarray, radius: float, peak: float, ss: int = 4
) -> np.ndarray:
    """Area-sampled discs (float image; pixel (i, j) covers [j - .5, j + .5] x [i - .5, i + .5])."""
    h, w = shape
    img = np.zeros(shape)
    o = (np.arange(ss) + 0.5) / ss - 0.5
    r = int(np.ceil(radius)) + 1
    for u, v in centres:
        jj = np.arange(max(int(u) - r, 0), min(int(u) + r + 2, w))
        ii = np.arange(max(int(v) - r, 0), min(int(v) + r + 2, h))
        if jj.size == 0 or ii.size == 0:
            continue
        x = jj[None, :, None, None] + o[None, None, None, :]
        y = ii[:, None, None, None] + o[None, None, :, None]
        img[np.ix_(ii, jj)] += peak * (((x - u) ** 2 + (y - v) ** 2) <= radius**2).mean(axis=(2, 3))
    return img


def scene(rng: np.random.Generator, scale: int) -> tuple[np.ndarray, np.ndarray, int, dict]:
    """A random tracking-mode frame: image, window centres, half size and detection options."""
    h, w = 240 * scale, 320 * scale
    n = 6
    body = rng.uniform([10, 10], [w - 10, h - 10], size=(n, 2))
    if rng.random() < 0.5:  # a foot group: three markers close together (overlapping windows)
        body[3:] = body[3] + rng.uniform(-9, 9, size=(3, 2)) * scale
    if rng.random() < 0.15:  # two markers touching (the split fallback)
        body[1] = body[0] + rng.uniform(2.8, 3.6) * scale * np.array(
            [np.cos(a := rng.uniform(0, 6.3)), np.sin(a)]
        )
    if rng.random() < 0.3:  # a marker at the image border (clipped window)
        body[2] = [rng.uniform(0, 4 * scale), rng.uniform(0, h)]
    img = 50.0 + 10.0 * cv2.resize(
        rng.normal(0, 1, (6, 8)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC
    )
    img += render((h, w), body, radius=1.5 * scale, peak=rng.uniform(60, 180))
    extra = rng.uniform([0, 0], [w, h], size=(rng.integers(0, 4), 2))  # distractors of all sizes
    for p in extra:  # specks and marker-like reflections, now and then a large one
        radius = rng.uniform(4, 8) if rng.random() < 0.1 else rng.uniform(0.6, 2.0)
        img += render((h, w), [p], radius=radius * scale, peak=rng.uniform(20, 150))
    img += rng.normal(0, rng.uniform(0.5, 4), img.shape)
    gray = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if rng.random() < 0.3:  # JPEG artefacts
        gray = cv2.imdecode(
            cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, 40])[1], cv2.IMREAD_GRAYSCALE
        )
    centres = body + rng.normal(0, 2.0 * scale, body.shape)  # predictions
    if rng.random() < 0.2:
        centres[rng.integers(0, n)] = np.nan  # a slot never seen
    if rng.random() < 0.1:
        centres = centres[:1]
    det = {"max_area_px": 150.0 * scale * scale, "background_ksize": int(round(7 * scale)) | 1}
    if rng.random() < 0.15:
        det["split_fraction"] = 0.0
    return gray, centres, int(rng.choice([13, 21]) if scale == 1 else rng.choice([26, 40])), det


def assert_same_blobs(a: Blobs, b: Blobs) -> None:
    assert len(a) == len(b)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert (a.pedestal, a.sigma) == (b.pedestal, b.sigma)


@pytest.mark.parametrize("scale", [1, 2])
def test_lean_window_search_equals_the_general_measurement(
    monkeypatch: pytest.MonkeyPatch, scale: int
) -> None:
    taken = {"lean": 0, "fallback": 0}
    lean = blobs_mod._tracking_blobs

    def spy(*args, **kwargs):
        out = lean(*args, **kwargs)
        taken["fallback" if out is None else "lean"] += 1
        return out

    monkeypatch.setattr(blobs_mod, "_tracking_blobs", spy)
    rng = np.random.default_rng(100 + scale)
    n_found = 0
    n_scenes = 250 if scale == 1 else 100
    for _ in range(n_scenes):
        gray, centres, half, det = scene(rng, scale)
        noise = (float(rng.uniform(0.5, 3)), float(rng.uniform(1, 4)))
        got = detect_blobs_near(gray, centres, half_px=half, noise=noise, **det)
        assert_same_blobs(got, near_reference(gray, centres, half_px=half, noise=noise, **det))
        n_found += len(got)
    print(f"\n[digitise fast] scale {scale}: {taken} calls, {n_found} blobs, identical to the general path")
    # Both paths were exercised (the fallback by touching markers and large reflections), with blobs found.
    assert (
        taken["lean"] >= 0.4 * n_scenes and taken["fallback"] >= 0.05 * n_scenes and n_found >= 3 * n_scenes
    )


def test_lean_window_search_with_degenerate_noise_estimates() -> None:
    rng = np.random.default_rng(8)
    with np.errstate(divide="ignore", invalid="ignore"):
        for noise in [(0.0, 0.0), (2.0, 1e-9), (float("nan"), float("nan")), (-3.0, 1.0)]:
            for _ in range(15):
                gray, centres, half, det = scene(rng, 1)
                got = detect_blobs_near(gray, centres, half_px=half, noise=noise, **det)
                assert_same_blobs(got, near_reference(gray, centres, half_px=half, noise=noise, **det))


def test_grey_tables_reproduce_the_float_threshold() -> None:
    rng = np.random.default_rng(7)
    levels = np.arange(256, dtype=np.uint8)
    for _ in range(500):
        ped, thr = float(rng.uniform(-5, 20)), float(rng.choice([rng.uniform(0, 60), 12.0, 12.5]))
        first, weight = blobs_mod._grey_tables(ped, thr)
        diff = levels.astype(np.float32) - np.float32(ped)
        np.testing.assert_array_equal(levels >= first, diff > thr)
        np.testing.assert_array_equal(weight, np.maximum(diff, 0.0).astype(np.float64))


# ---------------------------------------------------------------------------------------- SlotTracker
def make_blobs(
    uv: np.ndarray, *, area: float = 8.0, peak: float = 150.0, roundness: float = 0.9, flux: float = 700.0
) -> Blobs:
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    n = len(uv)
    full = np.full(n, 1.0)
    return Blobs(
        uv[:, 0].copy(),
        uv[:, 1].copy(),
        area * full,
        peak * full,
        0.8 * full,
        roundness * full,
        flux=flux * full,
    )


def running_tracker(rng: np.random.Generator) -> tuple[SlotTracker, np.ndarray]:
    """A tracker with six slots seen in frames 0 and 1 (velocities known); returns it and the positions."""
    tr = SlotTracker(6, groups=[[3, 4, 5]], gate_px=8.0, gate_growth_px=3.0, max_gate_px=30.0)
    pos = np.array([[100, 40], [98, 90], [104, 135], [110, 178], [105, 185], [122, 189]], float)
    pos += rng.uniform(-3, 3, pos.shape)
    tr.start(0, pos, np.full(6, 8.0), np.full(6, 150.0))
    step = rng.uniform(-3, 3, 2)
    tr.update(1, make_blobs(pos + step), pred=tr.predict(1)[0], gate=tr.predict(1)[1])
    return tr, pos + 2 * step


def general_update(
    tr: SlotTracker, frame: int, blobs: Blobs, pred: np.ndarray, gate: np.ndarray
) -> np.ndarray:
    """The general path of SlotTracker.update (Hungarian, group retry, merge check, state update)."""
    if len(blobs) == 0:
        return np.full(tr.n_slots, -1, dtype=np.int64)
    match = tr._match_general(blobs, pred, gate)
    tr._commit(frame, blobs, match)
    return match


def state(tr: SlotTracker) -> list[np.ndarray]:
    return [tr.pos, tr.vel, tr.last, tr.area, tr.peak, tr.flux, tr.vel_known, tr.rel]


def check_update(tr: SlotTracker, frame: int, blobs: Blobs) -> bool:
    """update() of a copy equals the general path of another copy; returns whether the fast path applied."""
    pred, gate = tr.predict(frame)
    probe = copy.deepcopy(tr)
    fast = probe._update_unique(frame, blobs, pred, gate) is not None
    if not fast:  # a refusal changes nothing
        for x, y in zip(state(probe), state(tr), strict=True):
            np.testing.assert_array_equal(x, y)
    a, b = copy.deepcopy(tr), copy.deepcopy(tr)
    m_a = a.update(frame, blobs, pred=pred, gate=gate)
    m_b = general_update(b, frame, blobs, pred, gate)
    np.testing.assert_array_equal(m_a, m_b)
    for x, y in zip(state(a), state(b), strict=True):
        np.testing.assert_array_equal(x, y)
    return fast


def test_tracker_fast_path_equals_the_general_path_and_is_refused_when_it_must_be() -> None:
    rng = np.random.default_rng(3)
    tr, true = running_tracker(rng)
    pred, gate = tr.predict(2)
    jitter = rng.normal(0, 0.7, (6, 2))
    obs = true + jitter
    assert check_update(tr, 2, make_blobs(obs[rng.permutation(6)]))  # one blob per gate, in any order
    # A distractor in a gate but farther than the marker: the nearest blob is still unique -> fast path.
    assert check_update(tr, 2, make_blobs(np.vstack([obs, pred[0] + [gate[0] - 0.5, 0.0]])))
    # A large elongated blob (two merged markers) is dropped on the fast path too.
    b = make_blobs(obs)
    merged = Blobs(b.u_px, b.v_px, np.r_[30.0, b.area_px[1:]], b.peak, b.quality, np.r_[0.3, b.roundness[1:]])
    assert check_update(tr, 2, merged)
    # The fast path must NOT be taken (and the general path decides):
    assert not check_update(tr, 2, make_blobs(np.delete(obs, 4, axis=0)))  # a marker hidden
    far = obs.copy()
    far[1] += 40.0  # a marker outside its gate, the blob count unchanged
    assert not check_update(tr, 2, make_blobs(far))
    faint = Blobs(b.u_px, b.v_px, b.area_px, np.r_[150.0, 40.0, b.peak[2:]], b.quality, b.roundness)
    assert not check_update(tr, 2, faint)  # slot 1's blob is below half its typical peak
    assert not check_update(tr, 2, make_blobs(np.zeros((0, 2))))  # nothing found
    # Two slots whose nearest blob is the same one; an exact tie between two blobs.
    pair = SlotTracker(3, gate_px=8.0)
    pair.start(0, np.array([[50.0, 50.0], [54.0, 50.0], [150.0, 50.0]]), np.full(3, 8.0), np.full(3, 99.0))
    pair.update(1, make_blobs([[50.0, 50.0], [54.0, 50.0], [150.0, 50.0]]))
    assert check_update(pair, 2, make_blobs([[50.5, 50.0], [53.0, 50.0], [150.0, 50.0]]))
    assert not check_update(pair, 2, make_blobs([[52.25, 50.0], [150.0, 50.0], [200.0, 20.0]]))
    assert not check_update(pair, 2, make_blobs([[148.5, 50.0], [151.5, 50.0], [50.0, 50.0], [54.0, 50.0]]))
    # A slot never seen (NaN prediction).
    fresh = SlotTracker(3, gate_px=8.0)
    fresh.start(
        0, np.array([[10.0, 10.0], [np.nan, np.nan], [50.0, 50.0]]), np.full(3, 8.0), np.full(3, 99.0)
    )
    assert not check_update(fresh, 1, make_blobs([[10.5, 10.0], [30.0, 30.0], [50.0, 50.5]]))


def test_a_motion_blur_streak_stays_its_marker_and_a_merged_pair_does_not() -> None:
    """A 1/50 s shutter smears a swinging foot's marker over about three diameters: its peak falls to about
    a third, its area nearly doubles, its roundness drops to ~0.4, and its flux stays. Until 2026-12-21 such
    a blob was too faint for its slot (peak below half the typical one) and, had it not been, too big (area
    over 1.6x the typical one and elongated: a merged pair), so the foot was lost for most of its swing. Now
    motion blur may have lowered the peak by what the slot's speed and the blob's elongation allow, and a
    large elongated blob with one marker's flux is that marker. Refused as before: two merged markers (twice
    the flux), a blob whose flux is not measured, a faint round speck in the same place, a streak at a slot
    that does not move (no blur possible). Fast path and general assignment alike (``check_update``)."""

    def tracker(speed_px: float) -> SlotTracker:
        tr = SlotTracker(1, gate_px=12.0)  # a 3 px marker: typical area 8 px, peak 150, flux 1000
        tr.start(0, np.array([[50.0, 50.0]]), np.array([8.0]), np.array([150.0]), np.array([1000.0]))
        tr.update(1, make_blobs([[50.0 + speed_px, 50.0]], flux=1000.0))
        return tr

    def match(tr: SlotTracker, blobs: Blobs) -> int:
        check_update(tr, 2, blobs)
        return int(tr.update(2, blobs)[0])

    streak = {"area": 15.0, "peak": 50.0, "roundness": 0.4}
    at = [[70.5, 50.0]]  # the moving slot's prediction is (70, 50)
    assert match(tracker(10.0), make_blobs(at, flux=950.0, **streak)) == 0
    assert check_update(tracker(10.0), 2, make_blobs(at, flux=950.0, **streak))  # on the fast path
    assert match(tracker(10.0), make_blobs(at, flux=2000.0, **streak)) == -1  # two markers' light
    unmeasured = dataclasses.replace(make_blobs(at, **streak), flux=None)
    assert match(tracker(10.0), unmeasured) == -1
    assert match(tracker(10.0), make_blobs(at, area=8.0, peak=50.0, roundness=0.95, flux=330.0)) == -1
    assert match(tracker(0.0), make_blobs([[50.5, 50.0]], flux=950.0, **streak)) == -1  # at rest
    # The general assignment: two streaks as near as each other (the fast path is refused), one is taken.
    tr = tracker(10.0)
    tie = make_blobs([[70.5, 50.0], [69.5, 50.0]], flux=950.0, **streak)
    assert not check_update(tr, 2, tie)
    assert int(tr.update(2, tie)[0]) in (0, 1)


def test_tracker_sequences_equal_the_general_path() -> None:
    """Random walks with occlusions, distractors and near collisions: fast vs general, frame by frame."""
    rng = np.random.default_rng(11)
    n_fast = n_frames = 0
    for walk in range(12):
        tr, true = running_tracker(rng)
        ref = copy.deepcopy(tr)
        vel = rng.uniform(-3, 3, (6, 2))
        for frame in range(2, 60):
            true = true + vel + rng.normal(0, 0.8, true.shape)
            obs = true + rng.normal(0, 0.3, true.shape)
            keep = rng.random(6) > 0.05  # occlusions
            pts = [obs[keep]]
            if rng.random() < 0.3:
                pts.append(obs[rng.integers(0, 6)] + rng.normal(0, 4, (1, 2)))  # distractor near a marker
            if rng.random() < 0.1:
                pts.append(obs[3:4] + rng.normal(0, 0.5, (1, 2)))  # the ankle seen twice
            b = make_blobs(np.vstack(pts)[rng.permutation(sum(len(p) for p in pts))])
            pred, gate = tr.predict(frame)
            probe = copy.deepcopy(tr)
            n_fast += probe._update_unique(frame, b, pred, gate) is not None
            m_fast = tr.update(frame, b, pred=pred, gate=gate)
            pr, gt = ref.predict(frame)
            m_ref = general_update(ref, frame, b, pr, gt)
            np.testing.assert_array_equal(m_fast, m_ref, err_msg=f"walk {walk} frame {frame}")
            for x, y in zip(state(tr), state(ref), strict=True):
                np.testing.assert_array_equal(x, y)
            n_frames += 1
    print(f"\n[digitise fast] tracker: fast path in {n_fast} of {n_frames} frames, identical results")
    assert 0.3 * n_frames < n_fast < n_frames  # both paths exercised


# ------------------------------------------------------------------------------ labelling and storage
def viterbi_reference(cost: np.ndarray, switch_cost: float | np.ndarray) -> np.ndarray:
    """One chain; ``switch_cost`` uniform or (T, S, S) per frame change."""
    n_t, n_s = cost.shape
    back = np.zeros((n_t, n_s), dtype=np.intp)
    acc = cost[0].copy()
    for t in range(1, n_t):
        trans = switch_cost[t] if np.ndim(switch_cost) else switch_cost * (1.0 - np.eye(n_s))
        tot = acc[:, None] + trans
        back[t] = np.argmin(tot, axis=0)
        acc = tot[back[t], np.arange(n_s)] + cost[t]
    path = np.empty(n_t, dtype=np.intp)
    path[-1] = int(np.argmin(acc))
    for t in range(n_t - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return path


def test_batched_viterbi_equals_one_chain_at_a_time() -> None:
    rng = np.random.default_rng(5)
    for k in range(100):
        n_t = int(rng.integers(1, 80))
        cost = rng.random((2, n_t, 6)) * 3.0
        if k % 3 == 0:
            cost = np.round(cost)  # many ties
        sw = float(rng.choice([0.0, 0.7, 2.0]))
        paths = track_mod._viterbi_many(cost, sw)
        for g in range(2):
            np.testing.assert_array_equal(paths[g], viterbi_reference(cost[g], sw))
            np.testing.assert_array_equal(track_mod.label_group(cost[g], switch_cost_px=sw), paths[g])
        trans = sw * (1.0 + rng.integers(0, 3, (2, n_t, 6, 6))) * (1.0 - np.eye(6))  # per frame change
        paths = track_mod._viterbi_many(cost, trans)
        for g in range(2):
            np.testing.assert_array_equal(paths[g], viterbi_reference(cost[g], trans[g]))


def test_slot_rows_in_batches_equal_per_frame_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(digitise._SlotRows, "batch", 4)
    rng = np.random.default_rng(9)
    rows = digitise._SlotRows(3)
    expect = np.full((11, 3, 4), np.nan)
    for t in range(11):
        if t in (2, 7):
            rows.add(None, None)  # no blobs / not initialised
            continue
        n = int(rng.integers(3, 6))
        b = Blobs(*(rng.random((6, n)) * 100), 1.0, 2.0)
        match = rng.permutation(n)[:3]
        match[rng.random(3) < 0.3] = -1
        rows.add(b, match)
        for j, i in enumerate(match):
            if i >= 0:
                expect[t, j] = [b.u_px[i], b.v_px[i], b.quality[i], b.area_px[i]]
    uv, q, a = rows.arrays()
    np.testing.assert_array_equal(uv, expect[:, :, :2])
    np.testing.assert_array_equal(q, expect[:, :, 2])
    np.testing.assert_array_equal(a, expect[:, :, 3])


# -------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def sim_videos(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[Path, list[str], str]]:
    simulate = pytest.importorskip("kinesync.simulate")
    from kinesync.study import load_study

    out = []
    for width, height in ((320, 240), (640, 480)):
        root = tmp_path_factory.mktemp(f"fast{width}") / "study"
        rods = ("vertical",) if width == 320 else ()
        cfg = simulate.SimulationConfig(
            seed=23, short=True, gait_trials=1, rod_orientations=rods, width_px=width, height_px=height
        )
        simulate.simulate_study(root, cfg)
        study = load_study(root)
        for trial in ["gait01", *(f"rod_{r}" for r in rods)]:
            kind = "gait" if trial.startswith("gait") else "rod"
            for cam in study.cameras:
                out.append((study.video(trial, cam), list(study.markers_of(trial)), kind))
    return out


def test_digitise_markers_with_and_without_the_fast_paths(
    monkeypatch: pytest.MonkeyPatch, sim_videos: list[tuple[Path, list[str], str]]
) -> None:
    fast = [digitise.digitise_markers(p, markers=m, kind=k, fps=25.0) for p, m, k in sim_videos]
    monkeypatch.setattr(blobs_mod, "_tracking_blobs", lambda *a, **k: None)  # always the general measurement
    monkeypatch.setattr(SlotTracker, "_update_unique", lambda self, *a: None)  # always Hungarian & co
    for (p, m, k), df in zip(sim_videos, fast, strict=True):
        slow = digitise.digitise_markers(p, markers=m, kind=k, fps=25.0)
        assert len(df) > 0.9 * 40 * len(m)
        pd.testing.assert_frame_equal(df, slow, check_exact=True)


def test_lone_neighbours_pick_the_one_blob_within_reach():
    """A matched blob is fitted with its neighbour only when exactly one other blob of the frame is within
    the refinement's reach, that blob is not too large, and it lies inside the patch."""
    sigma, half = 0.7, 8
    # frame 0: slot 0 at (50, 50) with one blob 4 px away; slot 1 alone far away
    # frame 1: slot 0 with two blobs within reach; slot 1 alone
    pad = np.array(
        [
            [[50.0, 50.0, 5.0], [54.0, 50.0, 5.0], [120.0, 80.0, 5.0], [np.nan, np.nan, np.nan]],
            [[50.0, 50.0, 5.0], [54.0, 50.0, 5.0], [50.0, 54.0, 5.0], [120.0, 80.0, 5.0]],
        ]
    )
    muv = np.array([[[50.0, 50.0], [120.0, 80.0]], [[50.0, 50.0], [120.0, 80.0]]])
    match = np.array([[0, 2], [0, 3]])
    same = np.arange(4)[None, None, :] == match[:, :, None]
    ok, nb = digitise._lone_neighbours(muv, pad, same, sigma, half)
    assert ok.tolist() == [[True, False], [False, False]]
    np.testing.assert_array_equal(nb[0, 0], [54.0, 50.0])
    assert np.isnan(nb[0, 1]).all() and np.isnan(nb[1]).all()
    # a neighbour larger than MAX_AREA_PX, or beyond the patch (half - 2 px), is not fitted with
    pad2 = pad.copy()
    pad2[0, 1, 2] = digitise.MAX_AREA_PX + 1.0
    assert not digitise._lone_neighbours(muv, pad2, same, sigma, half)[0][0, 0]
    assert not digitise._lone_neighbours(muv, pad, same, sigma, 5)[0][0, 0]
