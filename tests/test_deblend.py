"""Two merged marker images told apart (kinesync.deblend) against rendered discs with known centres."""

from __future__ import annotations

import numpy as np
import pytest

from kinesync.deblend import fit_spot_pair, fit_spot_width

SIZE, BG, PEAK, NOISE = 15, 70.0, 150.0, 2.0


def coverage(centre_uv: np.ndarray, radius_px: float, ss: int = 8) -> np.ndarray:
    """(SIZE, SIZE) area coverage of a disc, pixel (i, j) covering [j-.5, j+.5] x [i-.5, i+.5]."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    jj = np.arange(SIZE)[None, :, None, None] + o[None, None, None, :]
    ii = np.arange(SIZE)[:, None, None, None] + o[None, None, :, None]
    inside = (jj - centre_uv[0]) ** 2 + (ii - centre_uv[1]) ** 2 <= radius_px**2
    return inside.mean(axis=(2, 3))


def occluding_pair(uv: np.ndarray, radius_px: float, rng: np.random.Generator) -> np.ndarray:
    """Two uniform discs, the first in front of the second (alpha composite), on a noisy background."""
    front, back = coverage(uv[0], radius_px), coverage(uv[1], radius_px)
    img = BG + PEAK * (front + back * (1.0 - front)) + rng.normal(0.0, NOISE, (SIZE, SIZE))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def draw(rng: np.random.Generator, sep_px: float) -> np.ndarray:
    """(2, 2) centres ``sep_px`` apart in a random direction around the patch centre (random phase)."""
    mid = SIZE // 2 + rng.uniform(-0.5, 0.5, 2)
    d = 0.5 * sep_px * np.array([np.cos(a := rng.uniform(0, np.pi)), np.sin(a)])
    return np.stack([mid - d, mid + d])


def width_of_one(rng: np.random.Generator, radius_px: float) -> float:
    uv = SIZE // 2 + rng.uniform(-0.5, 0.5, 2)
    img = occluding_pair(np.stack([uv, uv]), radius_px, rng)
    sig = fit_spot_width(img, uv + 0.3, sigma_px=1.0)
    assert sig is not None
    return sig


@pytest.mark.parametrize("radius_px", [1.2, 1.8])
def test_two_resolvable_discs_are_told_apart(radius_px: float) -> None:
    """Discs of radius 1.2-1.8 px (markers at 320x240) 2.2-3 radii apart, the nearer hiding part of the
    farther: both centres within 0.25 px (median 0.1), the merged centroid would be 1.3-2.7 px off."""
    rng = np.random.default_rng(1)
    sigma = width_of_one(rng, radius_px)
    assert 0.4 * radius_px < sigma < 0.8 * radius_px
    errors = []
    for _ in range(20):
        sep = rng.uniform(2.2, 3.0) * radius_px
        uv = draw(rng, sep)
        img = occluding_pair(uv, radius_px, rng)
        start = uv + rng.normal(0.0, 0.4, (2, 2))  # predictions are a few tenths off
        fit = fit_spot_pair(img, start, sigma_px=sigma, noise_sigma=NOISE)
        assert fit is not None, f"separation {sep:.2f} px not resolved"
        own = np.hypot(*(fit.uv_px - uv).T)
        swapped = np.hypot(*(fit.uv_px[::-1] - uv).T)
        errors.append(min(own.max(), swapped.max()))
        assert (fit.se_px < 0.1).all()
    errors = np.asarray(errors)
    print(f"\nradius {radius_px}: median error {np.median(errors):.3f} px, max {errors.max():.3f} px")
    assert np.median(errors) < 0.1
    assert errors.max() < 0.25


@pytest.mark.parametrize("sep_radii", [0.0, 0.4])
def test_one_disc_or_an_unresolvable_pair_is_not_split(sep_radii: float) -> None:
    """A single disc (started as two points 2 px apart) or two discs 0.4 radii apart: no pair, whatever
    the start (two spots would place the centres ~1 px apart, 0.4-0.5 px off)."""
    rng = np.random.default_rng(2)
    radius = 1.5
    sigma = width_of_one(rng, radius)
    for _ in range(20):
        uv = draw(rng, sep_radii * radius)
        img = occluding_pair(uv, radius, rng)
        mid = uv.mean(axis=0)
        start = mid + np.array([[-0.7, -0.7], [0.7, 0.7]]) @ np.array([[0, -1], [1, 0]]) ** rng.integers(0, 2)
        assert fit_spot_pair(img, start, sigma_px=sigma, noise_sigma=NOISE) is None


def test_saturated_pixels_are_left_out() -> None:
    """Two bright discs whose cores clip at 255: the fit uses the unclipped rims and still finds both."""
    rng = np.random.default_rng(3)
    radius = 1.8
    uv = draw(rng, 2.6 * radius)
    front, back = coverage(uv[0], radius), coverage(uv[1], radius)
    img = np.clip(
        np.rint(BG + 260.0 * (front + back * (1 - front)) + rng.normal(0, NOISE, front.shape)), 0, 255
    )
    assert (img >= 255).sum() >= 4
    one = np.clip(np.rint(BG + 260.0 * coverage(uv[0], radius)), 0, 255)
    sigma = fit_spot_width(one.astype(np.uint8), uv[0], sigma_px=1.0)
    assert sigma is not None
    fit = fit_spot_pair(img.astype(np.uint8), uv + 0.3, sigma_px=sigma, noise_sigma=NOISE)
    assert fit is not None
    assert np.hypot(*(fit.uv_px - uv).T).max() < 0.3
