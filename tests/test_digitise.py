"""Tests of kinesync.digitise: sub-pixel centroids, distractors, tracking/labelling, calibration clicks.

Unit tests render their own frames (area-sampled discs at known sub-pixel positions, design.md pixel
convention); the acceptance tests compare with the truth of a short simulated study (generated once).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from kinesync.digitise import (
    GAIT_MARKERS,
    _small_markers,
    detect_blobs,
    digitise_calibration,
    digitise_markers,
)
from kinesync.errors import TrackError

W, H, FPS = 320, 240, 25.0
GAIT = list(GAIT_MARKERS)


# ----------------------------------------------------------------------------------------------- rendering
def render_discs(
    centres_uv: np.ndarray, *, radius_px: float, peak: float, shape: tuple[int, int] = (H, W), ss: int = 8
) -> np.ndarray:
    """Sum of area-sampled uniform discs (float image). Pixel (i, j) covers [j-.5, j+.5] x [i-.5, i+.5]."""
    img = np.zeros(shape)
    o = (np.arange(ss) + 0.5) / ss - 0.5
    r = int(np.ceil(radius_px)) + 1
    for u, v in np.asarray(centres_uv, dtype=float):
        j0, i0 = int(np.floor(u)) - r, int(np.floor(v)) - r
        jj = np.arange(max(j0, 0), min(j0 + 2 * r + 2, shape[1]))
        ii = np.arange(max(i0, 0), min(i0 + 2 * r + 2, shape[0]))
        if jj.size == 0 or ii.size == 0:
            continue
        x = jj[None, :, None, None] + o[None, None, None, :]
        y = ii[:, None, None, None] + o[None, None, :, None]
        cover = (((x - u) ** 2 + (y - v) ** 2) <= radius_px**2).mean(axis=(2, 3))
        img[ii[0] : ii[-1] + 1, jj[0] : jj[-1] + 1] += peak * cover
    return img


def background(rng: np.random.Generator) -> np.ndarray:
    """Smooth textured background, 40..100 grey levels."""
    coarse = rng.normal(0.0, 1.0, (6, 8)).astype(np.float32)
    tex = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
    return 70.0 + 12.0 * tex / max(float(tex.std()), 1e-6)


def to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def write_avi(path: Path, frames: list[np.ndarray], quality: int = 90) -> None:
    """MJPG AVI of grey frames (any size) via OpenCV's built-in writer (it honours the quality setting;
    FFmpeg's writer does not)."""
    h, w = frames[0].shape
    writer = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), FPS, (w, h))
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()


def gait_truth(n: int, direction: int) -> np.ndarray:
    """(n, 6, 2) px: a stick walker crossing the image at 3 px/frame; the foot swings at up to ~8 px/frame."""
    k = np.arange(n, dtype=float)
    x = 160.0 + direction * (3.0 * k - 60.0)
    phase = 2 * np.pi * k / 20.0
    xf = x + direction * 16.0 * np.sin(phase)  # foot: stance (slow) and swing (fast) relative to the body
    lift = 6.0 * np.clip(np.cos(phase), 0.0, None)
    d = float(direction)
    pts = np.stack(
        [
            np.stack([x, np.full(n, 40.0)], 1),  # shoulder
            np.stack([x - 2 * d, np.full(n, 90.0)], 1),  # hip
            np.stack([x + d * (4 + 6 * np.sin(phase)), np.full(n, 135.0)], 1),  # knee
            np.stack([xf, 178.0 - lift], 1),  # ankle
            np.stack([xf - 5.0 * d, 185.0 - lift], 1),  # heel (behind)
            np.stack([xf + 12.0 * d, 189.0 - lift], 1),  # toe (in front)
        ],
        axis=1,
    )
    return pts + np.array([0.37, 0.21])  # sub-pixel offsets


def make_gait_video(
    path: Path,
    *,
    n: int = 40,
    direction: int = 1,
    hide: dict[str, range] | None = None,
    seed: int = 0,
    quality: int = 90,
    truth: np.ndarray | None = None,
    reflection: bool = True,
) -> np.ndarray:
    """Write a synthetic gait video with distractors; return the true positions (NaN where hidden).

    ``truth`` (n, 6, 2) px replaces the stick walker of :func:`gait_truth`; ``reflection=False`` leaves out
    the static marker-like reflection (so that a frame with a hidden marker has no complete set)."""
    rng = np.random.default_rng(seed)
    truth = gait_truth(n, direction) if truth is None else np.array(truth, dtype=float)
    for name, frames in (hide or {}).items():
        truth[list(frames), GAIT.index(name)] = np.nan
    bg = background(rng)
    with_reflection = reflection
    reflection = np.array(
        [[250.4, 215.6]]
    )  # static marker-like reflection on the floor, away from the walker
    out = []
    for k in range(n):
        pts = truth[k][np.isfinite(truth[k]).all(axis=1)]
        img = (
            bg
            + render_discs(pts, radius_px=1.5, peak=170.0)
            + render_discs(reflection, radius_px=1.5, peak=150 if with_reflection else 0.0)
        )
        img += render_discs([[60.3, 215.2]], radius_px=6.0, peak=60.0)  # a large smudge (area > max_area_px)
        specks = rng.integers(0, [W, H], size=(8, 2))  # hot pixels (area 1)
        img[specks[:, 1], specks[:, 0]] += 90.0
        img += rng.normal(0.0, 2.0, img.shape)
        out.append(to_u8(img))
    write_avi(path, out, quality=quality)
    return truth


def labelled_errors(df: pd.DataFrame, truth: np.ndarray, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per row: distance to the own true position, and whether the own truth is also the nearest one."""
    fr = df["frame"].to_numpy()
    j = np.array([names.index(m) for m in df["marker"]])
    d = np.hypot(*(truth[fr] - df[["u_px", "v_px"]].to_numpy()[:, None, :]).transpose(2, 0, 1))
    own = d[np.arange(len(df)), j]
    nearest = np.nanargmin(np.where(np.isfinite(d), d, np.inf), axis=1) == j
    return own, nearest


# ---------------------------------------------------------------------------------------- detect_blobs
def test_centroid_of_known_subpixel_discs_proves_the_pixel_convention() -> None:
    # Centres on a grid of fractional offsets, including exact integers: (30, 40) must come out as (30, 40).
    # A corner-origin convention would be off by 0.5 px, a plain argmax by up to 0.5 px; the tolerance 0.02 px
    # leaves room only for the 8-bit rounding of the rendered image.
    fr = np.array([0.0, 0.13, 0.25, 0.5, 0.62, 0.77, 0.91])
    us = 30 + 35 * np.arange(fr.size) + fr
    vs = 40 + 40 * np.arange(4) + np.array([0.0, 0.25, 0.5, 0.77])
    cu, cv = np.meshgrid(us, vs)
    centres = np.stack([cu.ravel(), cv.ravel()], axis=1)
    img = to_u8(30.0 + render_discs(centres, radius_px=2.5, peak=200.0))
    # the weighted centroid is exact on noise-free discs (8-bit rounding only); the Gaussian refinement (the
    # default) is exact for Gaussian spots and within 0.03 px on these flat-topped 5 px discs
    for subpixel, tol in (("centroid", 0.02), ("gaussian", 0.03)):
        blobs = detect_blobs(img, subpixel=subpixel)
        assert len(blobs) == len(centres)
        d = np.hypot(*(blobs.uv_px[:, None, :] - centres[None, :, :]).transpose(2, 0, 1))
        err = d.min(axis=0)
        print(f"\n[digitise] noise-free {subpixel}: max {err.max():.4f} px, median {np.median(err):.4f} px")
        assert err.max() < tol
        i = np.argmin(np.hypot(blobs.u_px - 30.0, blobs.v_px - 40.0))
        assert blobs.u_px[i] == pytest.approx(30.0, abs=tol) and blobs.v_px[i] == pytest.approx(40.0, abs=tol)


def test_centroid_on_textured_noisy_background() -> None:
    rng = np.random.default_rng(3)
    centres = rng.uniform([20, 20], [W - 20, H - 20], size=(25, 2))
    centres = centres[np.argsort(centres[:, 0])]
    img = background(rng) + render_discs(centres, radius_px=1.5, peak=170.0) + rng.normal(0, 2.0, (H, W))
    blobs = detect_blobs(to_u8(img))
    d = np.hypot(*(blobs.uv_px[:, None, :] - centres[None, :, :]).transpose(2, 0, 1))
    err = d.min(axis=0)
    # 3 px markers, noise sigma 2, contrast ~170: a biased background (e.g. no subtraction) gives > 0.2 px.
    assert len(blobs) == len(centres) and err.max() < 0.15 and np.median(err) < 0.06
    assert np.all((blobs.quality > 0.5) & (blobs.quality <= 1.0))


def test_distractors_are_rejected_and_roi_is_respected() -> None:
    rng = np.random.default_rng(4)
    markers = np.array([[50.3, 60.7], [150.2, 100.1], [250.8, 180.4]])
    img = 60.0 + render_discs(markers, radius_px=1.5, peak=170.0) + rng.normal(0, 2.0, (H, W))
    img[30, 200] += 120.0  # hot pixel (area 1)
    img[200, 40] += 120.0
    img += render_discs([[120.0, 200.0]], radius_px=8.0, peak=120.0)  # big bright reflection (area ~200)
    img += render_discs([[280.0, 40.0]], radius_px=1.5, peak=9.0)  # faint speck, below 10 sigma
    blobs = detect_blobs(to_u8(img))
    assert len(blobs) == 3
    assert np.hypot(*(np.sort(blobs.uv_px, axis=0) - np.sort(markers, axis=0)).T).max() < 0.1
    part = detect_blobs(to_u8(img), roi=(100, 50, 200, 150))
    assert len(part) == 1 and part.u_px[0] == pytest.approx(150.2, abs=0.1)


def test_touching_markers_are_split() -> None:
    rng = np.random.default_rng(5)
    pair = np.array([[100.2, 100.4], [103.4, 101.9]])  # 3.5 px apart, diameter 3 px: the rims touch
    others = np.array([[40.0, 40.0], [200.0, 60.0], [260.0, 200.0]])
    img = 60.0 + render_discs(np.vstack([pair, others]), radius_px=1.5, peak=170.0)
    img += rng.normal(0, 2.0, (H, W))
    blobs = detect_blobs(to_u8(img))
    assert len(blobs) == 5
    d = np.hypot(*(blobs.uv_px[:, None, :] - pair[None, :, :]).transpose(2, 0, 1)).min(axis=0)
    assert d.max() < 0.3


def test_a_merged_pair_cut_to_nothing_is_kept_whole() -> None:
    """Two small discs (radius 0.9 px) 1.4-3 px apart, the nearer hiding the farther, among single
    markers: cutting the merged blob at a fraction of its peak can leave only pieces too small to keep
    (19 of these 200 pairs lost without a trace before); the blob is then kept whole, for the tracker to
    report the pair merged or tell it apart."""
    lost = []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        singles = np.array([[40.0, 40], [120, 60], [200, 100], [260, 180]]) + rng.uniform(-0.5, 0.5, (4, 2))
        a = np.array([150.0, 150]) + rng.uniform(-0.5, 0.5, 2)
        ang = rng.uniform(0, np.pi)
        b = a + rng.uniform(1.4, 3.0) * np.array([np.cos(ang), np.sin(ang)])
        front = render_discs(a[None], radius_px=0.9, peak=1.0)
        img = 70 + render_discs(singles, radius_px=0.9, peak=150) + 150 * front
        img += 150 * render_discs(b[None], radius_px=0.9, peak=1.0) * (1 - front) + rng.normal(
            0, 2, img.shape
        )
        gray = cv2.imdecode(cv2.imencode(".jpg", to_u8(img), [cv2.IMWRITE_JPEG_QUALITY, 90])[1], 0)
        blobs = detect_blobs(gray)
        if not (np.hypot(*(blobs.uv_px - 0.5 * (a + b)).T) < 3.0).any():
            lost.append(seed)
    assert lost == []


# ----------------------------------------------------------------------------------- digitise_markers
@pytest.mark.parametrize(("direction", "quality"), [(1, 90), (-1, 90), (1, 40)])
def test_synthetic_gait_is_labelled_from_geometry_with_distractors(
    tmp_path: Path, direction: int, quality: int
) -> None:
    path = tmp_path / "walk.avi"
    truth = make_gait_video(path, direction=direction, quality=quality)  # quality 40: heavy JPEG artefacts
    df = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS)
    assert list(df.columns) == "frame time_s marker u_px v_px quality area_px pair_midpoint".split()
    assert df["pair_midpoint"].dtype == bool
    assert df["frame"].dtype == np.int64
    assert list(pd.unique(df["marker"])) == GAIT
    assert (df.groupby("marker", sort=False)["frame"].apply(lambda s: s.is_monotonic_increasing)).all()
    np.testing.assert_allclose(df["time_s"], df["frame"] / FPS)
    own, nearest = labelled_errors(df, truth, GAIT)
    assert (nearest & (own < 1.0)).all()  # every row is the right marker (no distractor, no swap)
    assert len(df) >= 0.95 * np.isfinite(truth[..., 0]).sum()
    assert np.median(own) < 0.1


def test_missing_marker_gives_missing_rows_not_invented_ones(tmp_path: Path) -> None:
    path = tmp_path / "walk_hidden.avi"
    hidden = range(15, 21)
    truth = make_gait_video(path, hide={"knee": hidden, "toe": range(30, 33)}, seed=1)
    df = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS)
    knee = df[df["marker"] == "knee"]
    assert not set(knee["frame"]) & set(hidden)
    assert not set(df[df["marker"] == "toe"]["frame"]) & {30, 31, 32}
    assert len(knee) >= 40 - len(hidden) - 2  # found again after the gap
    own, nearest = labelled_errors(df, truth, GAIT)
    assert (nearest & (own < 1.0)).all()


@pytest.mark.parametrize("sep_px", [2.4, 0.6])
def test_merged_markers_are_told_apart_or_missing(tmp_path: Path, sep_px: float) -> None:
    """The heel moves onto the ankle's line of sight (frames 5-10), stays ``sep_px`` from it (discs 3 px
    across: one blob) in frames 10-21 and moves away again (21-26). 2.4 px apart the two are told apart
    (kinesync.deblend): both found in >= 80 % of the merged frames, within 0.3 px (the merged centroid is
    1.2 px off).
    0.6 px apart they cannot be: missing (a gap) where merged, never a position between or beyond them
    (two spots fitted regardless come out ~1.2 px apart, 0.5 px off)."""
    truth = gait_truth(40, 1)
    ankle, heel = GAIT.index("ankle"), GAIT.index("heel")
    k = np.arange(40)
    w = np.clip(np.minimum((k - 5) / 5.0, (26 - k) / 5.0), 0.0, 1.0)[:, None]  # 0 apart .. 1 merged
    offset = (1 - w) * (truth[:, heel] - truth[:, ankle]) + w * np.array([-1.0, 1.0]) * sep_px / np.sqrt(2)
    truth[:, heel] = truth[:, ankle] + offset
    path = tmp_path / "walk_merged.avi"
    make_gait_video(path, truth=truth, seed=4)
    table = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, min_found_fraction=0.0)
    df, stand = table[~table.pair_midpoint], table[table.pair_midpoint]  # own rows; the pair's midpoints
    own, _ = labelled_errors(df, truth, GAIT)
    merged = np.flatnonzero(w[:, 0] == 1.0)
    mid = truth[stand.frame][:, [ankle, heel]].mean(axis=1)
    stand_err = np.hypot(*(stand[["u_px", "v_px"]].to_numpy() - mid).T)
    print(f"stand-ins: {len(stand)} rows, max {stand_err.max():.2f} px from the pair's midpoint")
    in_merged = df.frame.isin(merged).to_numpy() & df.marker.isin(["ankle", "heel"]).to_numpy()
    print(
        f"\n{sep_px} px apart: {len(df)} rows, {in_merged.sum()} of {2 * merged.size} in the merged frames, "
        f"max error {own.max():.2f} px"
    )
    apart = np.hypot(*(truth[:, heel] - truth[:, ankle]).T) >= 5.0  # >= 2 px between the rims
    for name in ("ankle", "heel"):
        frames = set(df.frame[df.marker == name])
        assert frames >= set(np.flatnonzero(apart))  # found where apart
    for name in ("shoulder", "hip", "knee", "toe"):
        assert (df.marker == name).sum() >= 38
    if sep_px > 2.0:
        assert own.max() < 0.3
        assert in_merged.sum() >= 0.8 * 2 * merged.size
        off = digitise_markers(
            path, markers=GAIT, kind="gait", fps=FPS, min_found_fraction=0.0, deblend=False
        )
        off_merged = off.frame.isin(merged) & off.marker.isin(["ankle", "heel"])
        # deblend=False: both withheld in every merged frame, where both get the pair's midpoint instead
        assert off.pair_midpoint[off_merged].all() and off_merged.sum() == 2 * merged.size
    else:
        assert own.max() < 0.35  # at most half the separation off (one marker's blob is the pair's)
        assert in_merged.sum() <= 4
        # where neither has a row, both have the merged blob's centroid as a flagged stand-in
        for name in ("ankle", "heel"):
            lost = set(merged) - set(df.frame[df.marker == name])
            assert lost <= set(stand.frame[stand.marker == name])
        assert set(stand.marker) == {"ankle", "heel"}
        assert stand_err.max() < 0.1


def test_a_blob_two_slots_share_goes_to_the_marker_whose_track_passes_through_it(tmp_path: Path) -> None:
    """The heel stays 3.5 px behind the ankle (closer than ``pair_px``, 6 px) and the ankle is hidden in
    frames 20 and 26: the heel's blob lies in both slots' gates, so the tracker cannot tell whose it is and
    withholds both. After labelling the heel's track passes through it and the ankle's ~3.5 px away: the
    heel gets its row there (within 0.2 px of the truth), the ankle stays missing. Without that step both are
    missing in those frames."""
    import kinesync.digitise as dig

    truth = gait_truth(40, 1)
    ankle, heel = GAIT.index("ankle"), GAIT.index("heel")
    truth[:, heel] = truth[:, ankle] + np.array([-2.5, 2.45])  # 3.5 px behind and below the ankle
    hidden = [20, 26]
    path = tmp_path / "walk_ankle_hidden.avi"
    truth = make_gait_video(path, truth=truth, hide={"ankle": hidden}, seed=6)
    df = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, min_found_fraction=0.0)
    own, nearest = labelled_errors(df, truth, GAIT)
    assert (nearest & (own < 0.5)).all()
    restored = ((df.marker == "heel") & df.frame.isin(hidden)).to_numpy()
    assert sorted(df.frame[restored]) == hidden
    assert own[restored].max() < 0.2  # the blob's centroid (not refined): the heel's own
    assert not set(df.frame[df.marker == "ankle"]) & set(hidden)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dig, "_resolve_shared", lambda *a, **k: 0)
        off = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, min_found_fraction=0.0)
    assert not set(off.frame[off.marker == "heel"]) & set(hidden)  # withheld as shared without it
    assert len(df) == len(off) + len(hidden)


def test_two_merged_foot_markers_get_their_midpoint_as_a_flagged_stand_in(tmp_path: Path) -> None:
    """The heel closes in on the ankle (8.6 px apart, then 0.78 px in frames 16-24): there the two spots
    form one blob holding both markers' light, which neither marker's own row can take. Both get a
    ``pair_midpoint`` row at the blob's centroid, within 0.06 px of the true midpoint; every other row is
    the marker's own (``pair_midpoint`` False) and within 0.15 px of it."""
    truth = gait_truth(40, 1)
    ankle, heel = GAIT.index("ankle"), GAIT.index("heel")
    k = np.arange(40)
    s = np.clip(np.abs(k - 20) / 4.0 - 1.0, 0.0, 1.0)[:, None]  # 1 outside frames 12-28, 0 in 16-24
    truth[:, heel] = truth[:, ankle] + np.array([-5.0, 7.0]) * s + np.array([-0.6, 0.5]) * (1 - s)
    path = tmp_path / "walk_heel_merges.avi"
    truth = make_gait_video(path, truth=truth, seed=6)
    df = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, min_found_fraction=0.0)
    stand = df[df.pair_midpoint]
    merged = list(range(16, 25))
    for name in ("ankle", "heel"):
        assert sorted(stand.frame[stand.marker == name]) == merged
    mid = truth[stand.frame][:, [ankle, heel]].mean(axis=1)
    assert np.hypot(*(stand[["u_px", "v_px"]].to_numpy() - mid).T).max() < 0.06
    own_rows = df[~df.pair_midpoint]
    own, nearest = labelled_errors(own_rows, truth, GAIT)
    assert nearest.all() and own.max() < 0.15
    assert not (own_rows.marker.isin(["ankle", "heel"]) & own_rows.frame.isin(merged)).any()


def test_the_blob_area_limits_scale_with_the_video_width(tmp_path: Path) -> None:
    """Left at None, ``max_area_px`` is 150 (w / 320)^2 and ``min_area_px`` 3, in videos narrower than 320
    px 3 (w / 320)^2 rounded (at least 1). A rod's ends imaged as discs of 254 px^2 at 1280x720 (40 mm
    markers near the camera) are found in every frame within 0.05 px, where a fixed 150 px^2 (the
    workflow's default until 2026-12-21) finds none; control points imaged as 1 px spots at 160x120 are
    measured, where 3 px^2 lost them."""
    from kinesync.digitise import _scaled

    for width, lo, hi in ((160, 1.0, 37.5), (240, 2.0, 84.375), (320, 3.0, 150.0), (1280, 3.0, 2400.0)):
        det = _scaled(width, 6.0, None, None, 10.0, None, "gaussian")[1]
        assert (det["min_area_px"], det["max_area_px"]) == (lo, hi)
    rng = np.random.default_rng(3)
    n, h, w = 12, 720, 1280
    k = np.arange(n, dtype=float)[:, None]
    truth = np.stack([[400.3, 200.6] + k * [6.1, 0.4], [420.8, 520.2] + k * [6.0, -0.3]], axis=1)  # (n, 2, 2)
    yy, xx = np.mgrid[:h, :w]
    smooth = 70.0 + 10.0 * np.sin(xx / 97.0) * np.cos(yy / 61.0)
    frames = [
        to_u8(
            smooth
            + render_discs(truth[i], radius_px=9.0, peak=170.0, shape=(h, w))
            + rng.normal(0, 2, (h, w))
        )
        for i in range(n)
    ]
    path = tmp_path / "rod_1280.avi"
    write_avi(path, frames, quality=95)
    df = digitise_markers(path, markers=["A", "B"], kind="rod", fps=FPS)
    assert len(df) == 2 * n and df.area_px.min() > 150
    err = np.hypot(
        *(df[["u_px", "v_px"]].to_numpy() - truth[df.frame, (df.marker == "B").to_numpy().astype(int)]).T
    )
    assert err.max() < 0.05
    with pytest.raises(TrackError, match="never found"):
        digitise_markers(path, markers=["A", "B"], kind="rod", fps=FPS, max_area_px=150)
    pts = np.array([[20.0, 20.0], [80.0, 60.0], [140.0, 100.0]])  # pixel centres: spots of 1 px
    small = [
        to_u8(
            70.0
            + render_discs(pts, radius_px=0.45, peak=200.0, shape=(120, 160))
            + rng.normal(0, 2, (120, 160))
        )
        for _ in range(10)
    ]
    path = tmp_path / "calib_160.avi"
    write_avi(path, small, quality=95)
    clicks = pd.DataFrame({"point": ["a", "b", "c"], "u": pts[:, 0] + 1.0, "v": pts[:, 1] - 1.0})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # measured at min_area_px = 1 outright, nothing to warn about
        cp = digitise_calibration(path, clicks)
    assert np.hypot(cp["u_px"] - pts[:, 0], cp["v_px"] - pts[:, 1]).max() < 0.5
    with pytest.raises(TrackError, match="spots of only 1 px lie there, below digitise.min_area_px = 3"):
        digitise_calibration(path, clicks, min_area_px=3)


def test_the_clicks_reach_scales_with_the_video_width(tmp_path: Path) -> None:
    """Left at None, ``max_click_distance_px`` is 10 px up to 320 px wide and 10 w / 320 above: clicks
    20-28 px off control points at 1280x720 (5-7 px at 320x240) find them, within 0.1 px of the truth,
    where a fixed 10 px finds none of them."""
    rng = np.random.default_rng(5)
    h, w = 720, 1280
    pts = np.array([[200.3, 150.6], [640.7, 300.2], [1100.4, 600.8]])
    frames = [
        to_u8(70.0 + render_discs(pts, radius_px=5.0, peak=170.0, shape=(h, w)) + rng.normal(0, 2, (h, w)))
        for _ in range(10)
    ]
    path = tmp_path / "calib_1280.avi"
    write_avi(path, frames, quality=95)
    off = np.array([[20.0, 0.0], [-14.0, 14.0], [0.0, -28.0]])
    clicks = pd.DataFrame({"point": ["a", "b", "c"], "u": pts[:, 0] + off[:, 0], "v": pts[:, 1] + off[:, 1]})
    cp = digitise_calibration(path, clicks)
    assert cp["point"].tolist() == ["a", "b", "c"]
    assert np.hypot(cp["u_px"] - pts[:, 0], cp["v_px"] - pts[:, 1]).max() < 0.1
    with pytest.raises(
        TrackError, match=r"no blob within 10 px of the click of point\(s\) \['a', 'b', 'c'\]"
    ):
        digitise_calibration(path, clicks, max_click_distance_px=10.0)


def test_frames_before_the_start_are_tracked_backwards(tmp_path: Path) -> None:
    """The knee is hidden in frames 0-7, so tracking starts at frame 8 (the first complete set); the
    frames before are tracked backwards: the other five markers are found there, at their true places."""
    path = tmp_path / "walk_late.avi"
    early = range(0, 8)
    truth = make_gait_video(path, hide={"knee": early}, seed=3, reflection=False)
    df = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS)
    first = df[df.frame.isin(early)]
    assert "knee" not in set(first.marker)
    assert set(first.marker) == set(GAIT) - {"knee"}
    assert len(first) >= 0.95 * 5 * len(early)
    own, nearest = labelled_errors(df, truth, GAIT)
    assert (nearest & (own < 1.0)).all()
    assert np.median(own[df.frame.isin(early).to_numpy()]) < 0.1


def test_noise_level_ignores_crowded_markers() -> None:
    """20 discs of radius 2.5 px in 200x160 px (~1.5 % of the pixels): the JPEG guard's 99th percentile
    would be a marker pixel (sigma ~48 for true noise 2, nothing detected); the estimate stays ~2."""
    rng = np.random.default_rng(8)
    shape = (160, 200)
    centres = np.stack([np.linspace(12, 188, 20), np.tile([30.0, 70.0, 110.0, 140.0], 5)], axis=1)
    img = 70.0 + render_discs(centres, radius_px=2.5, peak=150.0, shape=shape) + rng.normal(0, 2.0, shape)
    blobs = detect_blobs(to_u8(img))
    assert 1.5 < blobs.sigma < 3.0
    assert len(blobs) == 20
    d = np.hypot(*(blobs.uv_px[:, None, :] - centres[None, :, :]).transpose(2, 0, 1)).min(axis=0)
    assert d.max() < 0.2


def test_marker_found_too_rarely_raises_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "walk_noknee.avi"
    make_gait_video(path, hide={"knee": range(6, 40)}, seed=2)
    with pytest.raises(TrackError, match=r"walk_noknee\.avi.*'knee'"):
        digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, min_found_fraction=0.5)
    df = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, min_found_fraction=0.1)
    assert set(df[df["marker"] == "knee"]["frame"]) <= set(range(6))
    # three or more cameras: a warning with the same message, and the frames where it was found
    with pytest.warns(UserWarning, match=r"walk_noknee\.avi.*'knee' found in only.*kept"):
        kept = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, rarely_found="warn")
    pd.testing.assert_frame_equal(kept, df)
    with pytest.raises(ValueError, match="rarely_found"):
        digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, rarely_found="ignore")


def test_no_markers_at_all_raises_naming_the_markers(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    bg = background(rng)
    path = tmp_path / "empty.avi"
    write_avi(path, [to_u8(bg + rng.normal(0, 2, (H, W))) for _ in range(5)])
    with pytest.raises(TrackError, match=r"empty\.avi.*\['A', 'B'\] were never found"):
        digitise_markers(path, markers=["A", "B"], kind="rod", fps=FPS)


def test_bad_arguments(tmp_path: Path) -> None:
    path = tmp_path / "walk.avi"
    make_gait_video(path, n=6)
    with pytest.raises(TrackError, match="gait needs the markers"):
        digitise_markers(path, markers=["a", "b"], kind="gait", fps=FPS)
    with pytest.raises(TrackError, match="unknown trial kind"):
        digitise_markers(path, markers=GAIT, kind="dance", fps=FPS)
    fds = Path("/proc/self/fd")
    if fds.is_dir():
        before = len(list(fds.iterdir()))
        # Found after frame 0 has been read. The error is kept: its traceback holds the function's frame, so
        # only an explicit close releases the video the frame stream has open.
        with pytest.raises(TrackError, match="subpixel must be one of") as kept:
            digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, subpixel="spline")
        assert len(list(fds.iterdir())) == before, kept  # nothing left open


@pytest.mark.parametrize("vertical", [True, False])
def test_rod_end_a_follows_the_rule(tmp_path: Path, vertical: bool) -> None:
    n = 30
    k = np.arange(n)
    centre = np.stack([60.0 + 6.0 * k, 120.0 + 5 * np.sin(k / 4)], axis=1)
    half = np.array([3.0, 40.0]) if vertical else np.array([40.0, -4.0])
    truth = np.stack([centre - half, centre + half], axis=1) + 0.3  # slot 0 = smaller v / smaller u end
    rng = np.random.default_rng(6)
    bg = background(rng)
    frames = [
        to_u8(bg + render_discs(truth[i], radius_px=1.5, peak=170) + rng.normal(0, 2, (H, W))) for i in k
    ]
    path = tmp_path / "rod.avi"
    write_avi(path, frames)
    progress: list[tuple[int, int]] = []
    df = digitise_markers(
        path,
        markers=["A", "B"],
        kind="rod",
        fps=FPS,
        progress=lambda a, b: progress.append((a, b)),
        progress_every=10,
    )
    own, nearest = labelled_errors(df, truth, ["A", "B"])
    assert len(df) == 2 * n and (nearest & (own < 0.3)).all()
    assert progress == [(10, n), (20, n), (30, n), (30, n)]


def test_a_marker_shrinking_below_min_area_is_kept_and_two_pieces_are_not_taken(tmp_path: Path) -> None:
    """Rod end A is imaged as a 1 px-radius disc (area 2-4 px at the threshold, about min_area_px = 3) in
    frames 12-17: the tracker keeps it where its spot is the only one in the gate (at least 5 of the 6
    frames, within 0.15 px; without the small-spot search 2 of 6). In frames 21-23 it is two 1 px pieces
    2.6 px apart (a merged pair cut in two): A stays missing there, not at either piece."""
    n = 30
    k = np.arange(n)
    centre = np.stack([60.0 + 6.0 * k, 120.0 + 5 * np.sin(k / 4)], axis=1)
    truth = np.stack([centre - [3.0, 40.0], centre + [3.0, 40.0]], axis=1) + 0.3
    rng = np.random.default_rng(7)
    bg = background(rng)
    small, pieces = range(12, 18), range(21, 24)
    frames = []
    for i in k:
        img = bg + render_discs(truth[i, 1:], radius_px=1.5, peak=170)
        if i in small:
            img += render_discs(truth[i, :1], radius_px=0.5, peak=230)
        elif i in pieces:
            img += render_discs(truth[i, :1] + [[-1.3, 0.0], [1.3, 0.0]], radius_px=0.45, peak=170)
        else:
            img += render_discs(truth[i, :1], radius_px=1.5, peak=170)
        frames.append(to_u8(img + rng.normal(0, 2, (H, W))))
    path = tmp_path / "rod_small.avi"
    write_avi(path, frames)
    df = digitise_markers(path, markers=["A", "B"], kind="rod", fps=FPS)
    a = df[df["marker"] == "A"].set_index("frame")
    kept = a.index.intersection(list(small))
    assert len(kept) >= 5
    err = np.hypot(a.loc[kept, "u_px"] - truth[kept, 0, 0], a.loc[kept, "v_px"] - truth[kept, 0, 1])
    assert err.max() < 0.15
    assert not set(a.index) & set(pieces)
    assert len(df[df["marker"] == "B"]) == n


def test_markers_too_small_for_min_area_are_told_from_their_median_area_and_lost_frames() -> None:
    """Median area below 2 x min_area_px with a marker found in under 90 % of the frames: the markers are
    too small for min_area_px; larger markers, complete tracks or min_area_px = 1 are not."""
    rng = np.random.default_rng(9)
    uv = rng.uniform(20, 200, (50, 6, 2))
    uv[rng.random(50) < 0.2, 4] = np.nan  # the heel lost in ~20 % of the frames
    small = np.full((50, 6), 3.0)
    assert _small_markers(uv, small, GAIT, 3) == (3.0, ["heel"])
    assert _small_markers(uv, np.full((50, 6), 8.0), GAIT, 3) is None  # 8 px: not small
    assert _small_markers(uv, small, GAIT, 1) is None  # already at 1 px
    full = np.where(np.isnan(uv), 50.0, uv)
    assert _small_markers(full, small, GAIT, 3) is None  # every marker found


def test_markers_too_small_are_tracked_again_with_min_area_1_unless_it_was_given(tmp_path: Path) -> None:
    """When the markers are too small for ``min_area_px`` (forced here), a video digitised with it left at
    None is tracked again with ``min_area_px=1``: the result is that pass's, and the warning says so; with
    ``min_area_px`` given (or ``retry_small=False``) the first pass is kept and the warning names the
    setting."""
    import kinesync.digitise as dig

    path = tmp_path / "walk.avi"
    make_gait_video(path, seed=4)
    at_1 = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, min_area_px=1.0)
    at_3 = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, min_area_px=3.0)
    assert not at_1.equals(at_3)  # the two passes differ on this video (by up to 0.01 px)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dig, "_small_markers", lambda uv, a, n, m: (3.0, ["heel"]) if m > 1 else None)
        with pytest.warns(
            UserWarning, match=r"walk\.avi.*about 3 px.*\['heel'\].*tracked again with min_area_px 1"
        ):
            again = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS)
        pd.testing.assert_frame_equal(again, at_1)
        for kw in ({"min_area_px": 3.0}, {"retry_small": False}):
            with pytest.warns(UserWarning, match=r"min_area_px: 1 tracks them") as got:
                first = digitise_markers(path, markers=GAIT, kind="gait", fps=FPS, **kw)
            assert not any("tracked again" in str(w.message) for w in got)
            pd.testing.assert_frame_equal(first, at_3)


# ----------------------------------------------------------------------------------- calibration clicks
@pytest.fixture(scope="module", params=[90, 40], ids=["q90", "q40"])
def calib_video(
    tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> tuple[Path, np.ndarray]:
    rng = np.random.default_rng(7)
    pts = np.array(
        [[40.2, 40.7], [120.6, 45.1], [200.3, 50.9], [60.8, 150.2], [160.1, 160.6], [280.4, 200.3]]
    )
    bg = background(rng)
    frames = [
        to_u8(bg + render_discs(pts, radius_px=1.5, peak=170) + rng.normal(0, 2, (H, W))) for _ in range(10)
    ]
    path = tmp_path_factory.mktemp("calib") / "calib.avi"
    write_avi(path, frames, quality=request.param)
    return path, pts


def test_calibration_clicks_are_refined(calib_video: tuple[Path, np.ndarray]) -> None:
    path, pts = calib_video
    rng = np.random.default_rng(8)
    clicks = pd.DataFrame({"point": [f"cp{i}" for i in range(6)], "u": pts[:, 0], "v": pts[:, 1]})
    clicks[["u", "v"]] += rng.normal(0, 2.0, (6, 2))
    df = digitise_calibration(path, clicks)
    assert list(df.columns) == ["point", "u_px", "v_px", "quality", "n_frames", "click_distance_px"]
    assert list(df["point"]) == list(clicks["point"]) and (df["n_frames"] == 10).all()
    err = np.hypot(df["u_px"] - pts[:, 0], df["v_px"] - pts[:, 1])
    assert err.max() < 0.1  # averaged over 10 frames: far better than the ~2 px clicks
    np.testing.assert_allclose(
        df["click_distance_px"], np.hypot(df["u_px"] - clicks["u"], df["v_px"] - clicks["v"]), atol=1e-9
    )


def test_click_far_from_any_blob_names_the_point(calib_video: tuple[Path, np.ndarray]) -> None:
    path, pts = calib_video
    clicks = pd.DataFrame({"point": ["cp0", "cp_lost"], "u": [pts[0, 0], 300.0], "v": [pts[0, 1], 20.0]})
    with pytest.raises(TrackError, match=r"calib\.avi.*'cp_lost'"):
        digitise_calibration(path, clicks)


def test_click_on_a_spot_too_small_is_measured_on_it_and_says_so(tmp_path: Path) -> None:
    """Control points imaged ~2 px across (far cameras, small markers) are below min_area_px = 3: each is
    measured on its own spot as detected at min_area_px = 2 (the centres of a run at min_area_px = 1), with
    a warning that names the points, their size and min_area_px; a click where there is nothing at all is
    still an error, without that hint."""
    rng = np.random.default_rng(11)
    pts = np.array([[40.3, 40.6], [150.7, 90.2], [260.4, 180.8]])
    bg = background(rng)
    frames = [
        to_u8(bg + render_discs(pts, radius_px=0.5, peak=100) + rng.normal(0, 2, (H, W))) for _ in range(10)
    ]
    path = tmp_path / "calib_small.avi"
    write_avi(path, frames, quality=95)
    clicks = pd.DataFrame({"point": ["a", "b", "c"], "u": pts[:, 0] + 1.5, "v": pts[:, 1] - 1.0})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        at_one = digitise_calibration(path, clicks, min_area_px=1)
    hint = r"calib_small\.avi.*point\(s\) \[.*'c'\] have spots of only [12](-2)? px, below .*min_area_px = 3"
    with pytest.warns(UserWarning, match=hint):
        df = digitise_calibration(path, clicks)
    assert df["point"].tolist() == ["a", "b", "c"]
    assert np.hypot(df["u_px"] - pts[:, 0], df["v_px"] - pts[:, 1]).max() < 0.3
    small = at_one["point"].isin(["b", "c"]).to_numpy()
    np.testing.assert_allclose(
        df.loc[small, ["u_px", "v_px"]], at_one.loc[small, ["u_px", "v_px"]], atol=1e-12
    )
    nothing = pd.DataFrame({"point": ["a", "z"], "u": [pts[0, 0], 300.0], "v": [pts[0, 1], 20.0]})
    with pytest.raises(TrackError, match=r"'z'") as e:
        digitise_calibration(path, nothing)
    assert "calib_small.avi" in str(e.value) and "min_area_px" not in str(e.value)


def test_clicks_sharing_a_blob_because_their_own_spots_are_too_small_are_measured_on_them(
    tmp_path: Path,
) -> None:
    """Two tiny control points (2 px at the threshold) flank a larger one: at min_area_px = 3 both clicks
    reach only the large one and share it; on their own spots (min_area_px = 2) they share nothing, so they
    are measured there, with a warning naming them. (A 160 x 120 study failed this way with only 'clicks
    too close together'; later such points were left out.) Clicks on one blob that stays shared are still
    left out."""
    rng = np.random.default_rng(12)
    tiny = np.array([[100.7, 80.2], [112.7, 80.2]])
    big = np.array([[106.5, 86.3]])
    other = np.array([[250.4, 150.6]])
    bg = background(rng)
    spots = render_discs(tiny, radius_px=0.5, peak=160) + render_discs(
        np.vstack([big, other]), radius_px=1.2, peak=70
    )
    frames = [to_u8(bg + spots + rng.normal(0, 2, (H, W))) for _ in range(10)]
    path = tmp_path / "calib_tiny.avi"
    write_avi(path, frames, quality=95)
    clicks = pd.DataFrame(
        {
            "point": ["a", "b", "d"],
            "u": [*(tiny[:, 0] + 0.8), other[0, 0]],
            "v": [*(tiny[:, 1] + 0.5), other[0, 1]],
        }
    )
    hint = r"\['a', 'b'\] have spots of only [1-4](-[2-4])? px, below .*_px = 3"
    with pytest.warns(UserWarning, match=hint):
        df = digitise_calibration(path, clicks)
    assert df["point"].tolist() == ["a", "b", "d"]
    truth = np.vstack([tiny, other])
    assert np.hypot(df["u_px"] - truth[:, 0], df["v_px"] - truth[:, 1]).max() < 0.3
    all3 = pd.concat([clicks.iloc[:2], pd.DataFrame({"point": ["c"], "u": big[:, 0], "v": big[:, 1]})])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        df = digitise_calibration(path, all3, min_area_px=1)
    truth = np.vstack([tiny, big])
    assert np.hypot(df["u_px"] - truth[:, 0], df["v_px"] - truth[:, 1]).max() < 0.3
    twice = pd.DataFrame(
        {
            "point": ["c", "c2", "d"],
            "u": [big[0, 0], big[0, 0] + 1.0, other[0, 0]],
            "v": [big[0, 1], big[0, 1] + 1.0, other[0, 1]],
        }
    )
    with pytest.warns(UserWarning, match=r"\['c', 'c2'\] pick the same blob"):
        df = digitise_calibration(path, twice)
    assert df["point"].tolist() == ["d"]


def test_two_clicks_on_one_blob_are_left_out_by_name(calib_video: tuple[Path, np.ndarray]) -> None:
    """Two clicks on one marker (or two control points that overlap in a view): neither centre is measurable,
    so both are left out of that camera's calibration with a warning naming them; the others are kept. When
    every click shares its blob, nothing is left to calibrate with: an error."""
    path, pts = calib_video
    clicks = pd.DataFrame(
        {
            "point": ["p0", "p1", "p2"],
            "u": [pts[0, 0], pts[1, 0] - 2, pts[1, 0] + 2],
            "v": [pts[0, 1], *[pts[1, 1]] * 2],
        }
    )
    with pytest.warns(UserWarning, match=r"calib\.avi.*'p1', 'p2'.*same blob.*p1 10, p2 10.*left out"):
        df = digitise_calibration(path, clicks)
    assert df["point"].tolist() == ["p0"] and df["n_frames"].tolist() == [10]
    with pytest.raises(TrackError, match=r"calib\.avi.*every click picks the same blob"):
        digitise_calibration(path, clicks.iloc[1:])


# ------------------------------------------------------------------- acceptance: simulated study truth
@pytest.fixture(scope="session")
def sim_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    simulate = pytest.importorskip("kinesync.simulate")
    root = tmp_path_factory.mktemp("sim") / "study"
    simulate.simulate_study(root, simulate.SimulationConfig(seed=11, short=True, gait_trials=1))
    return root


@pytest.fixture(scope="session")
def sim_results(sim_study: Path) -> dict[str, object]:
    """Digitise every motion video of the simulated study; per-row errors against the true projections."""
    import yaml

    study = yaml.safe_load((sim_study / "study.yaml").read_text())
    trials = pd.read_csv(sim_study / "trials.tsv", sep="\t", keep_default_na=False)
    rows = []
    for trial, kind in zip(trials["trial"], trials["kind"], strict=True):
        if kind not in ("gait", "rod"):
            continue
        truth = pd.read_parquet(sim_study / "truth" / trial / "projections.parquet")
        names = list(study["markers"]) if kind == "gait" else list(study["rod"]["markers"])
        for cam in study["cameras"]:
            t = truth[truth["camera"] == cam]
            tu = t.pivot(index="frame", columns="marker", values="u_px")[names]
            tv = t.pivot(index="frame", columns="marker", values="v_px")[names]
            true_uv = np.stack([tu.to_numpy(), tv.to_numpy()], axis=2)  # (T, M, 2), frames 0..T-1
            df = digitise_markers(sim_study / "raw" / trial / f"{cam}.avi", markers=names, kind=kind, fps=FPS)
            if kind == "rod":
                # A/B follow the image rule; which end the simulator calls A is a cross-camera matter
                # (resolved later by geometry), so score the rod against the better of the two mappings.
                own, nearest = labelled_errors(df, true_uv, names)
                own_sw, nearest_sw = labelled_errors(df, true_uv[:, ::-1], names)
                if (nearest_sw & (own_sw < 1.5)).mean() > (nearest & (own < 1.5)).mean():
                    own, nearest = own_sw, nearest_sw
            else:
                own, nearest = labelled_errors(df, true_uv, names)
            inside = (
                (true_uv[..., 0] > 2)
                & (true_uv[..., 0] < W - 3)
                & (true_uv[..., 1] > 2)
                & (true_uv[..., 1] < H - 3)
            )
            rows.append(
                {
                    "trial": trial,
                    "kind": kind,
                    "camera": cam,
                    "own": own,
                    "correct": nearest & (own < 1.5),
                    "n_inside": int(inside.sum()),
                    "df": df,
                }
            )
    return {"rows": rows, "study": study}


def test_acceptance_centroid_accuracy_against_truth(sim_results: dict) -> None:
    rows = sim_results["rows"]
    err = np.concatenate([r["own"][r["correct"]] for r in rows])
    found = sum(len(r["df"]) for r in rows)
    inside = sum(r["n_inside"] for r in rows)
    med, p95 = float(np.median(err)), float(np.percentile(err, 95))
    print(
        f"\n[digitise] simulated 320x240 gait+rod: {len(err)} rows, centroid error median {med:.3f} px, "
        f"p95 {p95:.3f} px, max {err.max():.3f} px; rows found {found} of {inside} true projections inside"
    )
    for r in rows:
        e = r["own"][r["correct"]]
        print(
            f"  {r['trial']:18s} {r['camera']:6s} rows {len(r['df']):4d}/{r['n_inside']:4d} "
            f"median {np.median(e):.3f}"
        )
    assert med <= 0.15 and p95 <= 0.5  # acceptance criteria of the issue
    assert found >= 0.9 * inside


def test_a_label_change_falls_where_the_tracker_lost_the_slots() -> None:
    """The foot's slots come back from a loss (frames 13-14) holding other markers than before. Before it,
    the toe is missing for three frames (10-12), where the two foot markers left fit either labelling.
    The change of labels is placed at the loss, not at the start of those frames: the ankle and heel
    followed by the tracker from frame 9 keep their labels (a uniform switch cost put the change at
    frame 10: the heel's position labelled ankle and the ankle's toe, for three frames, as under a 1/50 s
    shutter)."""
    from kinesync.digitise_track import label_slots

    n_t = 21
    u = 100.0 + 4.0 * np.arange(n_t)  # walking towards +u
    tracks = np.full((n_t, 6, 2), np.nan)
    for j, v in enumerate((50.0, 100.0, 140.0)):  # shoulder, hip, knee
        tracks[:, j] = np.stack([u, np.full(n_t, v)], axis=1)
    heel = np.stack([u - 5.0, np.full(n_t, 180.0)], axis=1)
    ankle = np.stack([u, np.full(n_t, 172.0)], axis=1)
    toe = np.stack([u + 6.0, np.full(n_t, 181.0)], axis=1)
    tracks[:13, 3], tracks[:13, 4], tracks[:13, 5] = ankle[:13], toe[:13], heel[:13]
    tracks[10:13, 4] = np.nan  # the toe lost (motion blur)
    tracks[13:15, 3:] = np.nan  # the whole foot lost
    tracks[15:, 3], tracks[15:, 4], tracks[15:, 5] = (
        toe[15:],
        heel[15:],
        ankle[15:],
    )  # found again, other slots
    src = label_slots(tracks, kind="gait", switch_cost_px=2.0, margin_px=0.5)
    lab = tracks[np.arange(n_t)[:, None], src]  # (T, 6, 2) in GAIT_MARKERS order
    for name, true in (("ankle", ankle), ("heel", heel), ("toe", toe)):
        got = lab[:, GAIT_MARKERS.index(name)]
        seen = np.isfinite(got).all(axis=1)
        np.testing.assert_allclose(got[seen], true[seen], err_msg=name)
    assert np.isfinite(lab[10:13, GAIT_MARKERS.index("ankle")]).all()


def test_acceptance_gait_labels_against_truth(sim_results: dict) -> None:
    gait = [r for r in sim_results["rows"] if r["kind"] == "gait"]
    correct = np.concatenate([r["correct"] for r in gait])
    print(
        f"\n[digitise] gait labels correct (own truth nearest and < 1.5 px): {correct.mean():.2%} "
        f"of {correct.size}"
    )
    per_marker = (
        pd.concat([r["df"].assign(ok=r["correct"]) for r in gait]).groupby("marker", sort=False)["ok"].mean()
    )
    print("  per marker: " + ", ".join(f"{m} {v:.1%}" for m, v in per_marker.items()))
    assert (per_marker >= 0.99).all()


def test_acceptance_rod_end_a_rule(sim_results: dict) -> None:
    for r in [r for r in sim_results["rows"] if r["kind"] == "rod"]:
        p = r["df"].pivot(index="frame", columns="marker", values=["u_px", "v_px"]).dropna()
        du = (p[("u_px", "B")] - p[("u_px", "A")]).to_numpy()
        dv = (p[("v_px", "B")] - p[("v_px", "A")]).to_numpy()
        vertical = np.abs(dv) > np.abs(du)
        a_first = np.where(vertical, dv > 0, du > 0)
        assert a_first.mean() >= 0.9, r["trial"]  # identity kept by tracking; rule decides at the start


def test_acceptance_calibration_points_against_truth(sim_study: Path) -> None:
    import yaml

    study = yaml.safe_load((sim_study / "study.yaml").read_text())
    calib = study["calibration"]["trial"]
    clicks = pd.read_csv(sim_study / study["calibration"]["clicks"])
    truth = pd.read_parquet(sim_study / "truth" / calib / "projections.parquet")
    errs = []
    for cam in study["cameras"]:
        c = clicks[clicks["camera"] == cam][["point", "u", "v"]]
        df = digitise_calibration(sim_study / "raw" / calib / f"{cam}.avi", c)
        t = truth[(truth["camera"] == cam) & (truth["frame"] == 0)].set_index("marker").loc[df["point"]]
        assert len(df) == len(c) and (df["n_frames"] >= 1).all()
        errs.append(
            np.hypot(
                df["u_px"].to_numpy() - t["u_px"].to_numpy(), df["v_px"].to_numpy() - t["v_px"].to_numpy()
            )
        )
        click_err = np.hypot(
            c["u"].to_numpy() - t["u_px"].to_numpy(), c["v"].to_numpy() - t["v_px"].to_numpy()
        )
        print(
            f"\n[digitise] calibration {cam}: {len(df)} points, "
            f"click error median {np.median(click_err):.2f} px"
        )
    e = np.concatenate(errs)
    print(f"[digitise] calibration points: median error {np.median(e):.3f} px, max {e.max():.3f} px")
    assert np.median(e) <= 0.3


def test_foot_lost_in_motion_blur_is_reidentified_as_a_set(tmp_path: Path) -> None:
    """A long exposure (1/50 s) blurs the swinging foot away for ~7 frames (seed 7, right camera). The
    coasting predictions are then ~25 px behind; the tracker used to let one slot take another marker's blob
    with its grown gate (11 rows labelled 'toe' on the heel, 15 px from the toe) because the full-set
    re-identification refused slots lost longer than the coasting limit. Now the set is re-identified and
    no reported row is more than 1 px from its own marker's true position. The full-frame search that finds
    lost markers again takes blurred ones (axis ratio 0.28-0.45; ``min_roundness`` 0.25, with 0.4 the left
    toe was found in half the frames, then 0.62), and blobs that elongated keep their weighted centroids
    (``REFINE_MIN_ROUNDNESS``; the Gaussian fit put one 1.02 px off). Since 2026-12-21 the tracker keeps
    the streaks (a peak lowered and an area enlarged by blur, one marker's flux), and its windows take them
    too: every marker in at least 0.93 of the frames (ankle, heel 0.7 and toe 0.6 before)."""
    from kinesync import simulate

    root = tmp_path / "blur"
    cfg = simulate.SimulationConfig(seed=7, short=True, gait_trials=1, rod_orientations=(), exposure_s=1 / 50)
    simulate.simulate_study(root, cfg)
    truth = pd.read_parquet(root / "truth" / "gait01" / "projections.parquet")
    names = list(GAIT_MARKERS)
    for cam in ("left", "right"):
        df = digitise_markers(root / "raw" / "gait01" / f"{cam}.avi", markers=names, kind="gait", fps=FPS)
        df = df[~df.pair_midpoint]  # the markers' own rows (not the stand-ins of a merged pair)
        j = df.merge(truth[truth["camera"] == cam], on=["frame", "marker"], suffixes=("", "_true"))
        err = np.hypot(j["u_px"] - j["u_px_true"], j["v_px"] - j["v_px_true"])
        found = df.groupby("marker").size() / truth.loc[truth["camera"] == cam, "frame"].nunique()
        print(
            f"\n[blur] {cam}: {len(df)} rows, max error {err.max():.2f} px, found {found.round(2).to_dict()}"
        )
        assert err.max() <= 1.0, j.loc[
            err > 1.0, ["frame", "marker", "u_px", "v_px", "u_px_true", "v_px_true"]
        ]
        assert (found >= 0.9).all(), found  # before 2026-12-21: ankle and heel 0.7, toe 0.6


def test_a_larger_blob_taken_from_a_small_marker_goes_to_the_lone_slot_it_fits() -> None:
    """Heel strike on a real walk (HC031, 640x480, right camera, frame 11): the foot stops, the coasting
    predictions overshoot, ankle and heel merge into one blob, and the heel's prediction lies nearer the toe's
    blob than the toe's own. The assignment gives the toe blob (area 19) to the heel (typical area 4); that is
    dropped as too big for the heel, and now goes to the lone toe slot, whose typical area it fits. Before,
    the toe stayed missing for 24 frames while its blob was in plain view."""
    from kinesync.digitise_blobs import Blobs
    from kinesync.digitise_track import SlotTracker

    tr = SlotTracker(6, groups=[[3, 4, 5]], gate_px=16.0, gate_growth_px=6.0, max_gate_px=60.0, pair_px=12.0)
    upper = np.array([[150.0, 100.0], [150.0, 200.0], [150.0, 300.0]])
    foot_9 = np.array([[153.4, 352.8], [153.9, 356.9], [167.6, 353.2]])  # ankle, heel, toe at frame 9
    foot_10 = np.array([[163.2, 353.7], [164.4, 357.5], [177.2, 353.7]])
    areas = np.array([19.0, 19.0, 19.0, 6.0, 4.0, 18.0])
    peaks = np.full(6, 170.0)
    tr.start(9, np.vstack([upper, foot_9]), areas, peaks)

    def blobs(uv, area):
        n = len(uv)
        return Blobs(uv[:, 0], uv[:, 1], np.asarray(area, float), np.full(n, 170.0), np.ones(n), np.ones(n))

    tr.update(10, blobs(np.vstack([upper, foot_10]), areas))
    frame_11 = np.vstack([upper, [[167.3, 355.5], [179.8, 357.2]]])  # ankle+heel merged, toe
    match = tr.update(11, blobs(frame_11, [19.0, 19.0, 19.0, 12.0, 19.0]))
    assert match[5] == 4, match  # the toe slot has the toe's blob
    assert match[4] != 4 and match[3] != 4


def test_a_foot_with_no_known_motion_is_laid_onto_its_blobs_before_matching() -> None:
    """The frame after the start on a rendered 320x240 walk (camera 3 m away, right camera, frames 0-2): the
    foot swings 8 px per frame, ankle and heel are 3 px apart and merge in frame 1. Predicted where it was
    (no velocity yet), the toe slot is nearest the merged blob and the toe's own blob is outside its gate;
    the ankle took the toe's place for 15 frames, 10 px off, before. The group's best displacement lays the
    foot onto its blobs: the toe keeps its blob in frames 1 and 2, and every foot marker has its own in
    frame 2."""
    from kinesync.digitise_blobs import Blobs
    from kinesync.digitise_track import SlotTracker

    tr = SlotTracker(6, groups=[[3, 4, 5]], gate_px=8.0, gate_growth_px=3.0, max_gate_px=30.0, pair_px=6.0)
    upper = np.array([[20.0, 40.0], [25.0, 90.0], [33.0, 125.1]])
    foot = {
        0: [[30.9, 151.5], [28.5, 153.2], [38.0, 159.3]],  # ankle, heel, toe (truth)
        1: [[38.4, 154.4], [36.5, 157.1], [46.4, 160.5]],
        2: [[45.2, 156.5], [43.9, 160.0], [53.7, 160.8]],
    }
    tr.start(0, np.vstack([upper, foot[0]]), np.array([9.0, 9.0, 9.0, 3.0, 3.0, 7.0]), np.full(6, 150.0))

    def blobs(uv, area):
        n = len(uv)
        return Blobs(uv[:, 0], uv[:, 1], np.asarray(area, float), np.full(n, 150.0), np.ones(n), np.ones(n))

    shift = np.array([2.8, 0.6])  # the knee's, one frame
    frame_1 = np.vstack([upper + shift, [[37.5, 155.8], [46.4, 160.5]]])  # ankle + heel merged, toe
    match = tr.update(1, blobs(frame_1, [9.0, 9.0, 9.0, 12.0, 7.0]))
    assert match[5] == 4, match  # the toe slot has the toe's blob
    assert 4 not in match[[3, 4]]
    frame_2 = np.vstack([upper + 2 * shift, [[45.3, 156.4], [44.1, 159.9], [53.8, 160.8]]])
    match = tr.update(2, blobs(frame_2, [9.0, 9.0, 9.0, 6.0, 9.0, 7.0]))
    np.testing.assert_array_equal(match, np.arange(6))
    # A foot that has moved with a known velocity is predicted by it, not laid anew.
    pred, gate = tr.predict(3)
    np.testing.assert_array_equal(tr.register_groups(3, blobs(frame_2, [9.0] * 6), pred, gate)[0], pred)
