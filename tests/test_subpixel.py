"""Gaussian peak refinement of blob centres (kinesync.subpixel) against spots rendered in the test."""

from __future__ import annotations

import numpy as np
import pytest

from kinesync.digitise_blobs import detect_blobs
from kinesync.subpixel import (
    crowded,
    fit_patches,
    fit_spot_pairs,
    integrated_gaussian_fit,
    local_background,
    patch_half_px,
    refine_centres,
    smoothing_sigma_px,
)

SUPER = 8


def render(centres: np.ndarray, radius_px: float, shape: tuple[int, int], *, profile: str, rng) -> np.ndarray:
    """8-bit frame: textured background + spots at ``centres`` (K, 2) (u, v), integrated over each pixel."""
    h, w = shape
    sub = (np.arange(SUPER) + 0.5) / SUPER - 0.5
    img = 40.0 + 10.0 * np.sin(np.arange(w) / 7.0)[None, :] + 8.0 * np.cos(np.arange(h) / 5.0)[:, None]
    for u, v in centres:
        c0, r0 = int(u) - 8, int(v) - 8
        cols = (np.arange(c0, c0 + 17)[:, None] + sub[None, :]).ravel()
        rows = (np.arange(r0, r0 + 17)[:, None] + sub[None, :]).ravel()
        d = np.hypot(cols[None, :] - u, rows[:, None] - v)
        if profile == "disc":  # flat top with a soft edge
            lum = 180.0 / (1.0 + np.exp((d - radius_px) / 0.3))
        else:  # Gaussian spot of the same equivalent radius
            lum = 180.0 * np.exp(-0.5 * (d / (0.6 * radius_px)) ** 2)
        img[r0 : r0 + 17, c0 : c0 + 17] += lum.reshape(17, SUPER, 17, SUPER).mean(axis=(1, 3))
    img += rng.normal(0.0, 2.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def errors(profile: str, radius_px: float, n_frames: int = 40, seed: int = 1):
    """Centroid errors, refined errors and true centres, each (N, 2) px, over random sub-pixel positions;
    and the number refined."""
    rng = np.random.default_rng(seed)
    e_c, e_r, n_ref, pos = [], [], 0, []
    for _ in range(n_frames):
        grid = np.array([[40.0 + 60 * i, 40.0 + 60 * j] for i in range(4) for j in range(3)])
        truth = grid + rng.uniform(-0.5, 0.5, grid.shape)
        gray = render(truth, radius_px, (240, 320), profile=profile, rng=rng)  # markers < 1 % of pixels
        blobs = detect_blobs(
            gray, background_ksize=int(4 * radius_px) | 1, max_area_px=400, subpixel="centroid"
        )
        assert len(blobs) == len(truth)
        order = np.argmin(np.hypot(*(blobs.uv_px[:, None, :] - truth[None]).transpose(2, 0, 1)), axis=0)
        uv = blobs.uv_px[order]
        area = blobs.area_px[order]
        refined, ok = refine_centres(gray, uv, sigma_px=smoothing_sigma_px(area), area_px=area)
        e_c.append(uv - truth)
        e_r.append(refined - truth)
        pos.append(truth)
        n_ref += int(ok.sum())
    return np.concatenate(e_c), np.concatenate(e_r), np.concatenate(pos), n_ref


@pytest.mark.parametrize(
    ("profile", "radius_px"), [("gauss", 1.5), ("disc", 1.5), ("gauss", 2.0), ("disc", 2.0)]
)
def test_refinement_beats_the_weighted_centroid_on_small_spots(profile, radius_px):
    e_c, e_r, truth, n_ref = errors(profile, radius_px)
    med_c = float(np.median(np.hypot(*e_c.T)))
    med_r = float(np.median(np.hypot(*e_r.T)))
    print(f"{profile} r={radius_px}: centroid median {med_c:.4f} px, refined {med_r:.4f} px, {n_ref} refined")
    assert n_ref == len(e_r)
    assert med_r < 0.7 * med_c
    assert med_r < 0.04
    # No pixel locking: the mean error hardly depends on the sub-pixel phase (quarters of a pixel), while
    # the centroid's does.
    bias_c, bias_r = [], []
    for axis in (0, 1):
        quarter = np.floor(((truth[:, axis] + 0.5) % 1.0) * 4).astype(int)
        bias_c += [abs(e_c[quarter == q, axis].mean()) for q in range(4)]
        bias_r += [abs(e_r[quarter == q, axis].mean()) for q in range(4)]
    print(f"  phase bias: centroid max {max(bias_c):.4f} px, refined max {max(bias_r):.4f} px")
    assert max(bias_r) < 0.7 * max(bias_c)


def test_large_spots_close_neighbours_and_border_blobs_keep_their_centroid():
    rng = np.random.default_rng(3)
    truth = np.array([[50.3, 60.2], [120.7, 60.4], [126.0, 61.1], [3.4, 100.5]])
    gray = render(truth[:3], 2.0, (160, 200), profile="gauss", rng=rng)
    start = truth + 0.05
    area = np.array([20.0, 20.0, 20.0, 20.0])
    out, ok = refine_centres(gray, start, sigma_px=1.0, area_px=area)
    # the isolated spot is refined; the two 5.4 px apart and the one at the image border are not
    assert ok.tolist() == [True, False, False, False]
    assert np.hypot(*(out[0] - truth[0])) < 0.05
    np.testing.assert_array_equal(out[1:], start[1:])
    # a blob larger than max_area_px keeps its start
    out2, ok2 = refine_centres(gray, start[:1], sigma_px=1.0, area_px=np.array([61.0]))
    assert not ok2.any() and np.array_equal(out2, start[:1])


def test_smoothing_sigma_follows_blob_size():
    assert smoothing_sigma_px(np.array([3.0, 4.0])) == pytest.approx(0.7)
    assert smoothing_sigma_px(np.array([50.0, 50.0, 10.0])) == pytest.approx(0.5 * np.sqrt(50.0 / np.pi))
    assert smoothing_sigma_px(np.array([])) == pytest.approx(0.7)


def composite(
    truth: np.ndarray,
    radius_px: float,
    shape: tuple[int, int],
    slope: tuple[float, float],
    rng,
    radiance: float = 230.0,
):
    """8-bit frame: sloped, textured background *covered* by bright discs at ``truth`` (K, 2) (u, v):
    ``alpha L + (1 - alpha) B``, integrated over each pixel (as a marker in front of a wall); ``radiance``
    above 255 gives clipped (saturated) discs."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    # ramps centred on the grid 40 + 60 k (the markers' cells), so that the background never clips
    ramp_u, ramp_v = (u - 10.0) % 60.0 - 30.0, (v - 10.0) % 60.0 - 30.0
    bg = 90.0 + slope[0] * ramp_u + slope[1] * ramp_v + 4.0 * np.sin(u / 9.0) * np.cos(v / 11.0)
    img = bg.copy()
    sub = (np.arange(SUPER) + 0.5) / SUPER - 0.5
    for cu, cv in truth:
        c0, r0 = int(cu) - 8, int(cv) - 8
        cols = (np.arange(c0, c0 + 17)[:, None] + sub[None, :]).ravel()
        rows = (np.arange(r0, r0 + 17)[:, None] + sub[None, :]).ravel()
        d = np.hypot(cols[None, :] - cu, rows[:, None] - cv)
        alpha = (1.0 / (1.0 + np.exp((d - radius_px) / 0.3))).reshape(17, SUPER, 17, SUPER).mean(axis=(1, 3))
        patch = img[r0 : r0 + 17, c0 : c0 + 17]
        img[r0 : r0 + 17, c0 : c0 + 17] = alpha * radiance + (1.0 - alpha) * patch
    img += rng.normal(0.0, 1.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def covered_grid(rng, radius_px: float, slope: tuple[float, float], half: int):
    """A frame of 12 discs (composite) at jittered grid positions, starts 0.2 px off and their patches:
    ``(truth (12, 2), gray, start (12, 2), centre pixels (12, 2), patches (12, P, P))``."""
    offs = np.arange(-half, half + 1)
    grid = np.array([[40.0 + 60 * i, 40.0 + 60 * j] for i in range(4) for j in range(3)])
    truth = grid + rng.uniform(-0.5, 0.5, grid.shape)
    gray = composite(truth, radius_px, (240, 320), slope, rng)
    start = truth + rng.uniform(-0.2, 0.2, truth.shape)
    c = np.rint(start).astype(np.int64)
    patches = gray[(c[:, 1, None] + offs)[:, :, None], (c[:, 0, None] + offs)[:, None, :]]
    return truth, gray, start, c, patches


def test_local_background_removes_the_bias_of_a_marker_covering_a_sloped_background():
    rng = np.random.default_rng(7)
    slope = (1.5, -1.0)  # grey levels per px: a wall lit from one side
    sigma = smoothing_sigma_px(np.array([np.pi * 2.0**2]))
    half = patch_half_px(sigma)
    new_err, old_err = [], []
    for _ in range(20):
        truth, gray, start, c, patches = covered_grid(rng, 2.0, slope, half)
        area = np.full(len(truth), np.pi * 2.0**2)
        uv, ok = fit_patches(patches, c, start, sigma_px=sigma, area_px=area)
        assert ok.all()
        # the top-hat's intensity-weighted centroid, matched to the truth
        blobs = detect_blobs(gray, background_ksize=9, subpixel="centroid")
        assert len(blobs) == len(truth)
        near = np.argmin(np.hypot(*(blobs.uv_px[:, None, :] - truth[None]).transpose(2, 0, 1)), axis=0)
        new_err.append(uv - truth)
        old_err.append(blobs.uv_px[near] - truth)
    new_bias = np.abs(np.concatenate(new_err).mean(axis=0))
    old_bias = np.abs(np.concatenate(old_err).mean(axis=0))
    new_rms = np.sqrt(np.mean(np.concatenate(new_err) ** 2))
    old_rms = np.sqrt(np.mean(np.concatenate(old_err) ** 2))
    print(f"bias (u, v) px: local {new_bias}, top-hat centroid {old_bias}")
    print(f"RMS px: local {new_rms:.4f}, top-hat centroid {old_rms:.4f}")
    # the covered background pulls the top-hat's centroid towards the dark side (about slope / contrast px
    # per px^2 of spot; the top-hat's Gaussian fit, the refinement before the local model, 0.015 and 0.007
    # px here; the plane without the cover factor 0.022 and 0.014 px); the local model does not
    assert old_bias.max() > 0.01
    assert (new_bias < 0.002).all()
    assert new_rms < 0.7 * old_rms


def test_local_background_is_the_plane_around_the_blob():
    half = 8
    v, u = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    wall = 80.0 + 1.5 * u - 0.7 * v  # x to the right, y down, about the centre pixel
    disc = 150.0 / (1.0 + np.exp((np.hypot(u - 0.3, v + 0.2) - 2.0) / 0.2))
    patches = np.stack([wall, wall + disc, np.maximum(wall + disc, 200.0 * (np.hypot(u - 4, v) < 1))])
    coef = local_background(np.rint(patches).astype(np.uint8), np.full(3, 2.0))
    # the disc (and, in the third patch, a bright glint in the ring) leaves the plane where it is
    np.testing.assert_allclose(coef, [[80.0, 1.5, -0.7]] * 3, atol=0.1)


def test_local_background_ignores_a_glint_in_the_ring():
    """A small bright spot that is no blob (a glint, 0.7 px radius) in the marker's background ring: the
    ring's outliers are dropped, so the centre hardly moves (with a plain least-squares plane it moves by up
    to 0.03 px here)."""
    truth = np.array([[100.3, 80.6]])
    lone = composite(truth, 1.6, (160, 200), (0.5, 0.3), np.random.default_rng(8))
    sigma = smoothing_sigma_px(np.array([np.pi * 1.6**2]))
    half = patch_half_px(sigma)
    offs = np.arange(-half, half + 1)
    c = np.rint(truth).astype(np.int64)

    def centre(frame: np.ndarray) -> np.ndarray:
        patch = frame[(c[:, 1, None] + offs)[:, :, None], (c[:, 0, None] + offs)[:, None, :]]
        uv, ok = fit_patches(patch, c, truth, sigma_px=sigma, area_px=np.array([np.pi * 1.6**2]))
        assert ok.all()
        return uv[0]

    alone = centre(lone)
    assert np.hypot(*(alone - truth[0])) < 0.02
    for du, dv in ((3.8, 0.4), (0.3, -4.1), (-3.0, 3.0)):
        glint = composite(truth + [du, dv], 0.7, (160, 200), (0.5, 0.3), np.random.default_rng(8))
        moved = np.hypot(*(centre(np.maximum(lone, glint)) - alone))
        assert moved < 0.015, (du, dv, moved)


@pytest.mark.parametrize(("radiance", "vs_centroid"), [(400.0, 0.8), (800.0, 1.0)])
def test_saturated_spots_are_located_by_their_centroid_on_the_local_background(radiance, vs_centroid):
    """Discs brighter than the sensor's 255 have flat, clipped tops, which give the three-point fit no
    curvature (it was worse than the top-hat centroid on them: RMS 0.027 and 0.049 px here); they get the
    weighted centroid of the whole spot on the local background instead. Far beyond 255 (800) the clipped
    disc's sharp edge makes any centroid follow the sub-pixel phase: there it is only no worse."""
    rng = np.random.default_rng(3)
    new_err, old_err = [], []
    for _ in range(15):
        grid = np.array([[40.0 + 60 * i, 40.0 + 60 * j] for i in range(4) for j in range(3)])
        truth = grid + rng.uniform(-0.5, 0.5, grid.shape)
        gray = composite(truth, 2.0, (240, 320), (1.5, -1.0), rng, radiance=radiance)
        assert (gray == 255).sum() >= 2 * len(truth)
        for subpixel, out in (("gaussian", new_err), ("centroid", old_err)):
            blobs = detect_blobs(gray, background_ksize=9, subpixel=subpixel)
            assert len(blobs) == len(truth)
            near = np.argmin(np.hypot(*(blobs.uv_px[:, None, :] - truth[None]).transpose(2, 0, 1)), axis=0)
            out.append(blobs.uv_px[near] - truth)
    new_rms = np.sqrt(np.mean(np.concatenate(new_err) ** 2))
    old_rms = np.sqrt(np.mean(np.concatenate(old_err) ** 2))
    new_bias = np.abs(np.concatenate(new_err).mean(axis=0)).max()
    old_bias = np.abs(np.concatenate(old_err).mean(axis=0)).max()
    print(f"L={radiance}: RMS px refined {new_rms:.4f}, top-hat centroid {old_rms:.4f}")
    print(f"  largest bias px refined {new_bias:.4f}, top-hat centroid {old_bias:.4f}")
    assert new_rms < vs_centroid * old_rms
    assert new_bias < max(0.01, old_bias)


def test_crowded_matches_a_loop_over_the_pairs() -> None:
    rng = np.random.default_rng(3)
    sigma = 0.8
    for _ in range(50):
        n_f, n_a, n_b = 3, 4, 6
        others = rng.uniform(0, 20, (n_f, n_b, 2))
        area = rng.uniform(2, 30, (n_f, n_b))
        others[rng.random((n_f, n_b)) < 0.2] = np.nan  # padding
        pick = rng.integers(0, n_b, (n_f, n_a))
        uv = np.take_along_axis(others, pick[..., None], axis=1) + rng.normal(0, 0.01, (n_f, n_a, 2))
        same = np.arange(n_b)[None, None, :] == pick[:, :, None]
        got = crowded(uv, others, area, sigma_px=sigma, same=same)
        want = np.zeros((n_f, n_a), bool)
        for f in range(n_f):
            for a in range(n_a):
                for b in range(n_b):
                    reach = 3 * sigma + np.sqrt(area[f, b] / np.pi) + 1
                    if b != pick[f, a] and np.hypot(*(uv[f, a] - others[f, b])) < reach:
                        want[f, a] = True
        np.testing.assert_array_equal(got, want)


def _pixel_integrated_gaussians(centres: np.ndarray, sigma: np.ndarray, amp: float, half: int) -> np.ndarray:
    """(N, P, P) unit-free spots: ``amp`` times a Gaussian of ``sigma`` (N,) about ``centres`` (N, 2)
    (u, v relative to the centre pixel), integrated over each pixel by 16 x 16 sub-samples."""
    sub = (np.arange(16) + 0.5) / 16 - 0.5
    x = (np.arange(-half, half + 1)[:, None] + sub[None, :]).ravel()  # (P * 16,)
    size = 2 * half + 1
    out = []
    for (u, v), s in zip(centres, sigma, strict=True):
        g = np.exp(-0.5 * (((x[None, :] - u) ** 2 + (x[:, None] - v) ** 2) / s**2)) / (2 * np.pi * s**2)
        out.append(amp * g.reshape(size, 16, size, 16).mean(axis=(1, 3)))
    return np.array(out)


def test_integrated_gaussian_fit_recovers_pixel_integrated_spots_at_every_phase():
    """Noise-free Gaussians integrated over their pixels, 0.4-1.0 px sigma at random sub-pixel phases: the
    fit recovers centre and sigma; the same spots taken as point samples of a Gaussian (the three-point
    estimator's assumption) are off by more than five times as much at sigma 0.4-0.5."""
    rng = np.random.default_rng(11)
    n = 200
    truth = rng.uniform(-0.5, 0.5, (n, 2))
    sigma = rng.uniform(0.4, 1.0, n)
    spots = _pixel_integrated_gaussians(truth, sigma, 400.0, 3)
    start = truth + rng.uniform(-0.15, 0.15, truth.shape)
    fit, fit_sigma, ok = integrated_gaussian_fit(spots, start, iterations=8)
    assert ok.all()
    np.testing.assert_allclose(fit, truth, atol=2e-3)
    np.testing.assert_allclose(fit_sigma, sigma, atol=5e-3)
    # the three-point log-parabola on the raw samples, for contrast: pixel locking
    mid = 3
    lg = np.log(np.maximum(spots, 1e-12))
    d_u = (
        0.5
        * (lg[:, mid, mid - 1] - lg[:, mid, mid + 1])
        / (lg[:, mid, mid - 1] - 2 * lg[:, mid, mid] + lg[:, mid, mid + 1])
    )
    small = sigma < 0.5
    fit_err = np.abs(fit[:, 0] - truth[:, 0])[small].max()
    assert np.abs(d_u - truth[:, 0])[small].max() > 5.0 * fit_err  # measured 0.012 px against < 0.002


def small_disc_errors(radius_px: float, integrated: bool, seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Errors (N, 2) px of fit_patches on discs of ``radius_px`` covering a sloped, textured background
    (composite), started 0.2 px off the truth; and the true centres (N, 2)."""
    rng = np.random.default_rng(seed)
    area = np.pi * max(radius_px, 0.9) ** 2
    sigma = smoothing_sigma_px(np.array([area]))
    half = patch_half_px(sigma)
    err, pos = [], []
    for _ in range(25):
        truth, _, start, c, patches = covered_grid(rng, radius_px, (0.8, -0.5), half)
        uv, ok = fit_patches(
            patches, c, start, sigma_px=sigma, area_px=np.full(len(truth), area), integrated=integrated
        )
        assert ok.all()
        err.append(uv - truth)
        pos.append(truth)
    return np.concatenate(err), np.concatenate(pos)


@pytest.mark.parametrize(("radius_px", "rms_ratio"), [(0.6, 0.8), (0.75, 0.9)])
def test_spots_about_a_pixel_across_are_not_locked_to_the_pixel_grid(radius_px, rms_ratio):
    """Discs 1.2-1.5 px across (a 25 mm marker 4.5 m away at 320x240 with a wide field of view): the
    three-point fit alone is pulled towards the pixel grid; with the integrated-Gaussian fit the RMS error
    and the error's dependence on the sub-pixel phase both shrink (measured: RMS 0.0161 -> 0.0113 px and
    0.0103 -> 0.0087 px, largest phase bias 0.0159 -> 0.0085 and 0.0081 -> 0.0045 px)."""
    e_new, truth = small_disc_errors(radius_px, integrated=True)
    e_old, _ = small_disc_errors(radius_px, integrated=False)
    rms_new, rms_old = np.sqrt(np.mean(e_new**2)), np.sqrt(np.mean(e_old**2))
    bias_new, bias_old = [], []
    for axis in (0, 1):
        quarter = np.floor(((truth[:, axis] + 0.5) % 1.0) * 4).astype(int)
        bias_new += [abs(e_new[quarter == q, axis].mean()) for q in range(4)]
        bias_old += [abs(e_old[quarter == q, axis].mean()) for q in range(4)]
    print(
        f"r={radius_px}: RMS px {rms_old:.4f} -> {rms_new:.4f}; "
        f"phase bias {max(bias_old):.4f} -> {max(bias_new):.4f}"
    )
    assert rms_new < rms_ratio * rms_old
    assert max(bias_new) < 0.7 * max(bias_old)


def test_larger_spots_keep_the_three_point_fit():
    """Discs 4 px across fit sigmas above INTEGRATED_NONE_SIGMA_PX: their centres are exactly those of the
    three-point fit."""
    e_new, _ = small_disc_errors(2.0, integrated=True)
    e_old, _ = small_disc_errors(2.0, integrated=False)
    np.testing.assert_array_equal(e_new, e_old)


def test_two_spots_a_few_px_apart_are_fitted_together():
    """Two pixel-integrated spots 3-5.5 px apart on a sloped background, started at 0.1 px off: the joint fit
    (fit_spot_pairs) puts the first within 0.015 px RMS of the truth, while a one-spot integrated fit of
    the same patch is pulled by the neighbour (measured: 0.0095 against 0.0220 px)."""
    rng = np.random.default_rng(4)
    n, half = 150, 8
    t1 = rng.uniform(-0.5, 0.5, (n, 2))
    angle, sep = rng.uniform(0, 2 * np.pi, n), rng.uniform(3.0, 5.5, n)
    t2 = t1 + np.stack([np.cos(angle), np.sin(angle)], axis=1) * sep[:, None]
    sigma = rng.uniform(0.45, 0.8, n)
    x = np.arange(-half, half + 1, dtype=float)
    img = 60.0 + 0.8 * x[None, None, :] - 0.5 * x[None, :, None] + np.zeros((n, 2 * half + 1, 2 * half + 1))
    img += _pixel_integrated_gaussians(t1, sigma, 400.0, half) + _pixel_integrated_gaussians(
        t2, sigma, 300.0, half
    )
    img += rng.normal(0.0, 1.5, img.shape)
    patches = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    start = np.stack([t1, t2], axis=1) + rng.normal(0.0, 0.1, (n, 2, 2))
    centres, ok = fit_spot_pairs(patches, start)
    assert ok.mean() > 0.95
    rms_pair = np.sqrt(np.mean((centres[ok, 0] - t1[ok]) ** 2))
    # one spot alone, on the plane from the patch's edge: the neighbour's light pulls it
    edge = np.median(np.concatenate([img[:, 0], img[:, -1], img[:, :, 0], img[:, :, -1]], axis=1), axis=1)
    core = (img - edge[:, None, None])[:, half - 3 : half + 4, half - 3 : half + 4]
    alone, _, _ = integrated_gaussian_fit(core, start[:, 0], iterations=8)
    rms_alone = np.sqrt(np.mean((alone - t1) ** 2))
    print(f"pair fit RMS {rms_pair:.4f} px, one spot {rms_alone:.4f} px")
    assert rms_pair < 0.015
    assert rms_pair < 0.5 * rms_alone
    # a start far from any spot is not accepted
    far = start.copy()
    far[:, 1] += 3.0
    _, ok_far = fit_spot_pairs(patches, far)
    assert ok_far.mean() < ok.mean()
