"""Tests of kinesync.dlt against pinhole cameras built here (known K, R, t) and real 8-camera data."""

from __future__ import annotations

import json
import time
from itertools import combinations

import numpy as np
import pandas as pd
import pytest
from realdata import REALDATA

from kinesync import dlt
from kinesync.errors import CalibrationError

REAL = REALDATA / "vaila_dlt3d_calib"

BOX_MM = np.array([1000.0, 2000.0, 600.0])  # calibration volume: X 1.0 m, Y (up) 2.0 m, Z 0.6 m
TARGET_MM = BOX_MM / 2


# ----------------------------------------------------------------------------------------------------------
# ground truth built by the tests


def pinhole(
    centre_mm, *, target_mm=TARGET_MM, f_px=1400.0, aspect=1.0, skew=0.0, pp_px=(960.0, 540.0), roll=0.0
):
    """K, R, t and P (3x4) of a camera at centre_mm looking at target_mm (image x right, y down)."""
    centre = np.asarray(centre_mm, dtype=float)
    z = np.asarray(target_mm, dtype=float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])  # lab Y is up, image y is down
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.vstack([x, y, z])
    K = np.array([[f_px, skew, pp_px[0]], [0.0, f_px * aspect, pp_px[1]], [0.0, 0.0, 1.0]])
    t = -R @ centre
    return K, R, t, K @ np.hstack([R, t[:, None]])


def ring_cameras(angles_deg, *, distance_mm=4500.0, height_mm=1200.0, **kwargs):
    """Cameras on a circle around the volume centre (angle 0 = on the +Z side, looking along -Z)."""
    out = []
    for i, a in enumerate(np.deg2rad(angles_deg)):
        centre = [TARGET_MM[0] + distance_mm * np.sin(a), height_mm, TARGET_MM[2] + distance_mm * np.cos(a)]
        out.append(pinhole(centre, roll=0.02 * (i - 1), **kwargs))
    return out


def box_points():
    """26 control points on the box: 8 corners, 12 edge midpoints, 6 face centres (not coplanar)."""
    g = np.array(np.meshgrid([0, 0.5, 1], [0, 0.5, 1], [0, 0.5, 1], indexing="ij")).reshape(3, -1).T
    on_surface = (g == 0.5).sum(axis=1) < 3  # drop the box centre
    return g[on_surface] * BOX_MM


def L_of(P):
    return (P / P[2, 3]).ravel()[:11]


def projection_jacobians(L, X):
    """d(u, v)/dX (N, 2, 3) and d(u, v)/dL (N, 2, 11) of one camera, written out from the DLT formula."""
    uv = dlt.project(L, X)
    w = X @ L[8:11] + 1.0
    dX = np.stack([L[0:3] - uv[:, :1] * L[8:11], L[4:7] - uv[:, 1:] * L[8:11]], axis=1) / w[:, None, None]
    Xh = np.hstack([X, np.ones((len(X), 1))])
    dL = np.zeros((len(X), 2, 11))
    dL[:, 0, 0:4] = Xh
    dL[:, 1, 4:8] = Xh
    dL[:, 0, 8:11] = -uv[:, :1] * X
    dL[:, 1, 8:11] = -uv[:, 1:] * X
    return dX, dL / w[:, None, None]


def rmse(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


# ----------------------------------------------------------------------------------------------------------
# convention and exact recovery


def test_coefficient_order_matches_hand_written_formula():
    # L1..L11 of docs/design.md written out by hand for one point: pins order and signs (a swapped pair or a
    # sign flip of the denominator would change u, v by tens of px).
    L1, L2, L3, L4, L5, L6, L7, L8, L9, L10, L11 = (
        1.1,
        -0.2,
        0.3,
        500.0,
        0.05,
        -1.2,
        0.1,
        400.0,
        1e-4,
        2e-4,
        -3e-4,
    )
    X, Y, Z = 300.0, 1500.0, -200.0
    den = L9 * X + L10 * Y + L11 * Z + 1
    u = (L1 * X + L2 * Y + L3 * Z + L4) / den
    v = (L5 * X + L6 * Y + L7 * Z + L8) / den
    L = np.array([L1, L2, L3, L4, L5, L6, L7, L8, L9, L10, L11])
    np.testing.assert_allclose(dlt.project(L, [X, Y, Z]), [u, v], rtol=1e-14)
    # and the 3x4 matrix of the same camera maps to L by P / P[2, 3], rows flattened (design.md)
    P = 7.0 * np.append(L, 1.0).reshape(3, 4)
    np.testing.assert_allclose(dlt.project(L_of(P), [[X, Y, Z]]), [[u, v]], rtol=1e-14)


@pytest.mark.parametrize("method", ["normalised", "classic"])
def test_noiseless_pinhole_recovers_P_exactly(method):
    X = box_points()
    assert len(X) >= 24
    for K, R, t, P in ring_cameras([-45, 0, 50], f_px=1500.0, aspect=1.02, skew=0.5):
        xh = X @ P[:, :3].T + P[:, 3]  # homogeneous pixels, independent of dlt.project
        uv = xh[:, :2] / xh[:, 2:]
        res = dlt.calibrate_camera(X, uv, method=method)
        assert res.rms_px <= 0.05  # acceptance bound; measured ~1e-10 px
        assert res.rms_px < 1e-6
        np.testing.assert_allclose(res.coefficients, L_of(P), rtol=1e-7, atol=1e-12)
        assert res.n_points == len(X) and res.point_names[0] == "p1"
        # the camera comes back apart: intrinsics, rotation, centre
        dec = dlt.decompose(res.coefficients)
        np.testing.assert_allclose(dec["K"], K, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(dec["R"], R, atol=1e-8)
        np.testing.assert_allclose(dec["centre_mm"], -R.T @ t, atol=1e-5)
        np.testing.assert_allclose(dec["focal_px"], [1500.0, 1530.0], rtol=1e-7)
        assert dec["skew"] == pytest.approx(0.5, abs=1e-5)
    print(f"\nnoiseless {method}: rms {res.rms_px:.2e} px, condition number {res.condition_number:.3g}")


def test_project_shapes():
    L = L_of(ring_cameras([0])[0][3])
    X = np.random.default_rng(0).uniform(0, 1000, (4, 5, 3))
    uv = dlt.project(L, X)
    assert uv.shape == (4, 5, 2)
    np.testing.assert_allclose(uv[2, 3], dlt.project(L, X[2, 3]))
    Ls = np.stack([L, L * 1.01])
    assert dlt.project(Ls, X).shape == (2, 4, 5, 2)
    assert np.isnan(dlt.project(L, [np.nan, 0, 0])).all()


# ----------------------------------------------------------------------------------------------------------
# noise: linear error propagation


def test_noisy_calibration_and_triangulation_match_linear_error_propagation():
    """0.3 px noise on control and measured pixels, 3 cameras; 3D RMSE against first-order propagation.

    Prediction per point: Cov(X) = G (sigma^2 I + sum_c B_c Cov(L_c) B_c^T) G^T with G = (J^T J)^-1 J^T, J the
    stacked d(u, v)/dX, B_c = d(u_c, v_c)/dL_c and Cov(L_c) = sigma^2 (A_c^T A_c)^-1 from the control points.
    The measured RMSE over 8 calibration draws x 400 points must be within 20 % of it: triangulating with a
    wrong estimator (e.g. one camera's rows dropped: +45 %) or a biased calibration fails that.
    """
    rng = np.random.default_rng(7)
    sigma = 0.3
    cams = ring_cameras([-50, 0, 45])
    Ltrue = np.array([L_of(c[3]) for c in cams])
    Xc = box_points()
    Xt = rng.uniform(0, 1, (400, 3)) * BOX_MM
    # prediction
    JX, JL = zip(*(projection_jacobians(L, Xt) for L in Ltrue), strict=True)
    J = np.concatenate(JX, axis=1)  # (N, 2C, 3)
    G = np.linalg.solve(np.swapaxes(J, 1, 2) @ J, np.swapaxes(J, 1, 2))  # (N, 3, 2C)
    cov_pix = np.zeros((len(Xt), 6, 6))
    for c, L in enumerate(Ltrue):
        A = projection_jacobians(L, Xc)[1].reshape(-1, 11)
        cov_L = sigma**2 * np.linalg.inv(A.T @ A)
        cov_pix[:, 2 * c : 2 * c + 2, 2 * c : 2 * c + 2] = JL[c] @ cov_L @ np.swapaxes(JL[c], 1, 2)
    cov_tri = sigma**2 * np.einsum("nij,nkj->nik", G, G)
    cov_cal = G @ cov_pix @ np.swapaxes(G, 1, 2)
    pred_tri = np.sqrt(np.mean(np.trace(cov_tri, axis1=1, axis2=2)))
    pred_all = np.sqrt(np.mean(np.trace(cov_tri + cov_cal, axis1=1, axis2=2)))

    uv_true_c = dlt.project(Ltrue, Xc)
    uv_true_t = dlt.project(Ltrue, Xt)
    err = {"true": [], "linear": [], "refined": []}
    rms_cal = {"linear": [], "refined": []}
    for _ in range(8):
        uv_c = uv_true_c + rng.normal(0, sigma, uv_true_c.shape)
        uv_t = uv_true_t + rng.normal(0, sigma, uv_true_t.shape)
        err["true"].append(np.sum((dlt.triangulate(Ltrue, uv_t) - Xt) ** 2, axis=1))
        for name, refine in (("linear", False), ("refined", True)):
            res = [dlt.calibrate_camera(Xc, uv_c[c], refine=refine) for c in range(3)]
            L = np.array([r.coefficients for r in res])
            rms_cal[name].append(np.mean([r.rms_px for r in res]))
            err[name].append(np.sum((dlt.triangulate(L, uv_t) - Xt) ** 2, axis=1))
    meas = {k: float(np.sqrt(np.mean(v))) for k, v in err.items()}
    print(
        f"\n3D RMSE mm: true cameras {meas['true']:.3f} (predicted {pred_tri:.3f}); calibrated linear "
        f"{meas['linear']:.3f}, refined {meas['refined']:.3f} (predicted {pred_all:.3f});"
        f" control-point RMS px linear {np.mean(rms_cal['linear']):.4f},"
        f" refined {np.mean(rms_cal['refined']):.4f}"
    )
    assert meas["true"] == pytest.approx(pred_tri, rel=0.1)  # 3200 points: sampling error ~2 %
    assert meas["linear"] == pytest.approx(pred_all, rel=0.2)  # 8 calibration draws: sampling error ~10 %
    assert meas["refined"] == pytest.approx(pred_all, rel=0.2)
    assert meas["refined"] <= meas["linear"] * 1.02  # refine is not worse
    assert np.mean(rms_cal["refined"]) <= np.mean(rms_cal["linear"])  # it minimises exactly that


# ----------------------------------------------------------------------------------------------------------
# triangulation


def test_triangulation_with_missing_cameras():
    rng = np.random.default_rng(3)
    cams = ring_cameras([-50, 0, 45])
    L = np.array([L_of(c[3]) for c in cams])
    X = rng.uniform(0, 1, (600, 3)) * BOX_MM
    uv_exact = dlt.project(L, X)
    # seen by: 0-199 all three, 200-399 cameras 0 and 1, 400-499 camera 2 only, 500-599 none
    mask = np.ones((3, 600), bool)
    mask[2, 200:400] = False
    mask[:2, 400:] = False
    mask[2, 500:] = False
    uv = np.where(mask[..., None], uv_exact, np.nan)
    tri = dlt.triangulate_with_residuals(L, uv)
    np.testing.assert_array_equal(
        tri.n_cameras, np.r_[np.full(200, 3), np.full(200, 2), np.full(100, 1), np.zeros(100)]
    )
    assert tri.n_cameras.dtype.kind == "i"
    np.testing.assert_allclose(tri.points_mm[:400], X[:400], atol=1e-6)  # noiseless: exact
    assert np.isnan(tri.points_mm[400:]).all() and np.isnan(tri.residual_px[400:]).all()
    assert np.nanmax(tri.residual_px) < 1e-6
    # only u missing counts as not seen
    uv_half = uv.copy()
    uv_half[0, :10, 0] = np.nan
    assert (dlt.triangulate_with_residuals(L, uv_half).n_cameras[:10] == 2).all()
    # min_cameras=3 keeps only the first block
    strict = dlt.triangulate(L, uv, min_cameras=3)
    assert np.isfinite(strict[:200]).all() and np.isnan(strict[200:]).all()

    # noisy: residual_px is the RMS over the cameras used of the reprojection error length
    sigma = 0.3
    uvn = uv + rng.normal(0, sigma, uv.shape)
    tri = dlt.triangulate_with_residuals(L, uvn)
    d2 = np.sum((dlt.project(L, tri.points_mm) - uvn) ** 2, axis=-1)  # (C, N), NaN where not seen
    expected = np.sqrt(np.nanmean(d2[:, :400], axis=0))
    np.testing.assert_allclose(tri.residual_px[:400], expected, rtol=1e-12)
    # least squares with 2C equations and 3 unknowns: E(sum of squared residuals) = sigma^2 (2C - 3), and
    # residual_px^2 = that sum / C -> RMS sigma / sqrt(2) = 0.212 px for 2 cameras, sigma for 3 (5 % sampling)
    assert np.sqrt(np.mean(tri.residual_px[200:400] ** 2)) == pytest.approx(sigma / np.sqrt(2), rel=0.15)
    assert np.sqrt(np.mean(tri.residual_px[:200] ** 2)) == pytest.approx(sigma, rel=0.15)

    # 3 cameras beat 2 on the same noisy points (same pixels of cameras 0 and 1)
    uv2 = uv_exact[:, :400] + rng.normal(0, sigma, (3, 400, 2))
    X3 = dlt.triangulate(L, uv2)
    X2 = dlt.triangulate(L[:2], uv2[:2])
    e3, e2 = rmse(X3, X[:400]), rmse(X2, X[:400])
    print(f"\n3D RMSE with 0.3 px noise: 3 cameras {e3:.3f} mm, 2 cameras {e2:.3f} mm")
    assert e3 < 0.9 * e2

    # batch shapes (C, T, M, 2) -> (T, M, 3)
    tb = dlt.triangulate_with_residuals(L, uv_exact[:, :400].reshape(3, 20, 20, 2))
    assert (
        tb.points_mm.shape == (20, 20, 3)
        and tb.residual_px.shape == (20, 20)
        and tb.n_cameras.shape == (20, 20)
    )
    np.testing.assert_allclose(tb.points_mm.reshape(-1, 3), X[:400], atol=1e-6)


def test_a_camera_weighted_down_keeps_only_what_the_other_leaves_open():
    """Two cameras, camera 1's pixels 2 px off across the epipolar line: with equal weights the point moves
    with half that error in both views; with camera 1 at weight 1e-4 it stays on camera 0's ray (camera 0
    reprojects within 1e-3 px) at the true depth: camera 1's error across the epipolar line is dropped.
    An error along the line is a depth error that no weight can undo. Weights of 1 are the unweighted fit."""
    rng = np.random.default_rng(4)
    cams = ring_cameras([-30, 25])
    L = np.array([L_of(c[3]) for c in cams])
    X = rng.uniform(0, 1, (200, 3)) * BOX_MM
    uv = dlt.project(L, X)
    # camera 1's epipolar line of each point: the image of camera 0's ray, through the point's projection
    centre0 = -cams[0][1].T @ cams[0][2]
    ray_far = X + 300.0 * (X - centre0) / np.linalg.norm(X - centre0, axis=1, keepdims=True)
    along = dlt.project(L[1:], ray_far)[0] - uv[1]
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    across = np.stack([-along[:, 1], along[:, 0]], axis=1)
    bad = uv.copy()
    bad[1] += 2.0 * across
    equal = dlt.triangulate_with_residuals(L, bad)
    np.testing.assert_allclose(
        dlt.triangulate_with_residuals(L, bad, weights=np.ones((2, 200))).points_mm, equal.points_mm
    )
    low = dlt.triangulate_with_residuals(L, bad, weights=np.r_[np.ones((1, 200)), np.full((1, 200), 1e-4)])
    off0 = np.hypot(*(dlt.project(L[:1], low.points_mm)[0] - uv[0]).T)
    assert off0.max() < 1e-3
    assert rmse(low.points_mm, X) < 0.05 * rmse(equal.points_mm, X)
    assert np.hypot(*(dlt.project(L[:1], equal.points_mm)[0] - uv[0]).T).min() > 0.5
    # the residual is the unweighted RMS of the cameras' reprojection errors at the weighted point
    d = np.hypot(*(dlt.project(L, low.points_mm) - bad).transpose(2, 0, 1))
    np.testing.assert_allclose(low.residual_px, np.sqrt(np.mean(d**2, axis=0)), rtol=1e-9)


def test_reweighting_helps_or_is_neutral():
    # A near (2 m) and a far (7 m) camera and a deep volume: w = L9 X + L10 Y + L11 Z + 1 varies a lot between
    # cameras, so the algebraic rows of the far camera are over-weighted without 1/w. The re-weighted solution
    # must have smaller reprojection residuals (what it minimises) and a 3D error that is not worse.
    rng = np.random.default_rng(11)
    cams = [
        pinhole([TARGET_MM[0] + 2000.0, 1200.0, TARGET_MM[2] + 1200.0], f_px=800.0),
        pinhole([TARGET_MM[0] - 6000.0, 1300.0, TARGET_MM[2] + 4000.0], f_px=2500.0),
    ]
    L = np.array([L_of(c[3]) for c in cams])
    X = rng.uniform(0, 1, (20000, 3)) * BOX_MM
    uv = dlt.project(L, X) + rng.normal(0, 0.5, (2, len(X), 2))
    plain = dlt.triangulate_with_residuals(L, uv, reweight=False)
    rew = dlt.triangulate_with_residuals(L, uv, reweight=True)
    e_plain, e_rew = rmse(plain.points_mm, X), rmse(rew.points_mm, X)
    r_plain, r_rew = np.sqrt(np.mean(plain.residual_px**2)), np.sqrt(np.mean(rew.residual_px**2))
    print(
        f"\nreweighting: 3D RMSE {e_plain:.3f} -> {e_rew:.3f} mm,"
        f" residual RMS {r_plain:.4f} -> {r_rew:.4f} px"
    )
    assert r_rew < r_plain
    assert e_rew <= e_plain * 1.01


def test_triangulation_speed_million_points():
    rng = np.random.default_rng(5)
    L = np.array([L_of(c[3]) for c in ring_cameras([-50, 0, 45])])
    X = rng.uniform(0, 1, (1_000_000, 3)) * BOX_MM
    uv = dlt.project(L, X) + rng.normal(0, 0.3, (3, len(X), 2))
    uv[0, ::7] = np.nan
    t0 = time.perf_counter()
    tri = dlt.triangulate_with_residuals(L, uv)
    dt = time.perf_counter() - t0
    rate = len(X) / dt
    print(f"\ntriangulation: {rate:,.0f} points/s (1e6 points, 3 cameras, re-weighted, with residuals)")
    assert np.isfinite(tri.points_mm).all()
    assert rmse(tri.points_mm, X) < 2.0
    assert rate > 1e5  # measured ~8e5 points/s on 2 cores; a Python loop over points with lstsq manages ~3e4


# ----------------------------------------------------------------------------------------------------------
# radial distortion


def test_radial_k1_alone_extrapolates_and_auto_takes_it_only_for_a_distorted_lens():
    """A camera 4.5 m from a 1 x 2 x 0.6 m calibration frame, 0.2 px click noise; the volume filmed is 3x
    longer than the frame (a walkway). With barrel distortion (k1 = -0.08, ~5 px at the frame's corners)
    k1 alone predicts the walkway's pixels best (k1 and k2 together let k2 bend the field beyond the frame);
    `calibration.distortion: auto` (leave-one-out reprojection RMS) takes k1 there and no distortion for a
    distortion-free lens."""
    from kinesync.calibration import select_distortion

    K, R, t, P = ring_cameras([30], f_px=1100.0)[0]
    L = L_of(P)
    Xc = box_points()
    errs = {"plain": [], "radial": [], "radial_k1": []}
    for seed in range(4):
        rng = np.random.default_rng(seed)
        walkway = rng.uniform(0, 1, (500, 3)) * BOX_MM * [3.0, 1.0, 1.0] - [BOX_MM[0], 0.0, 0.0]
        for k1_true in (-0.08, 0.0):
            truth = {"model": "radial", "k1": k1_true, "k2": 0.0, "cx_px": K[0, 2], "cy_px": K[1, 2],
                     "f_px": K[0, 0]}  # fmt: skip
            uv = dlt.distort_pixels(dlt.project(L, Xc), truth) + rng.normal(0, 0.2, (len(Xc), 2))
            chosen, loo_px = select_distortion(Xc, uv)
            assert chosen == ("radial_k1" if k1_true else None), (seed, k1_true, loo_px)
            if not k1_true:
                continue
            k1 = dlt.calibrate_camera(Xc, uv, distortion="radial_k1")
            assert k1.distortion["k2"] == 0.0 and k1.distortion["k1"] == pytest.approx(k1_true, rel=0.25)
            want = dlt.distort_pixels(dlt.project(L, walkway), truth)
            for name, d in (("plain", None), ("radial", "radial"), ("radial_k1", "radial_k1")):
                errs[name].append(
                    rmse(dlt.project_distorted(dlt.calibrate_camera(Xc, uv, distortion=d), walkway), want)
                )
    print("\nwalkway prediction error px (4 seeds):", {k: np.round(v, 3).tolist() for k, v in errs.items()})
    assert max(errs["radial_k1"]) < 0.5 * min(errs["plain"])
    assert np.mean(errs["radial_k1"]) < 0.6 * np.mean(errs["radial"])


def test_auto_distortion_per_camera_in_the_calibration_rule():
    """calibrate_study_camera(distortion="auto"): the distorted camera gets k1, the other none; the
    leave-one-out 3D error of the control points (both cameras) falls against the plain DLT."""
    from kinesync.calibration import calibrate_study_camera

    rng = np.random.default_rng(5)
    cams = ring_cameras([-25, 25], f_px=1100.0)
    Xc = box_points()
    points = pd.DataFrame(
        {"point": [f"p{i}" for i in range(len(Xc))], "X": Xc[:, 0], "Y": Xc[:, 1], "Z": Xc[:, 2]}
    )
    tracks = {}
    for name, (K, _, _, P), k1 in zip(("barrel", "ideal"), cams, (-0.08, 0.0), strict=True):
        truth = {"model": "radial", "k1": k1, "k2": 0.0, "cx_px": K[0, 2], "cy_px": K[1, 2], "f_px": K[0, 0]}
        uv = dlt.distort_pixels(dlt.project(L_of(P), Xc), truth) + rng.normal(0, 0.2, (len(Xc), 2))
        tracks[name] = pd.DataFrame({"point": points["point"], "u_px": uv[:, 0], "v_px": uv[:, 1]})
    docs = {
        d: {
            c: calibrate_study_camera(points, tracks, camera=c, cameras=list(tracks), distortion=d)
            for c in tracks
        }
        for d in ("auto", "none")
    }
    assert docs["auto"]["barrel"]["distortion_selected"] == "radial_k1"
    assert docs["auto"]["barrel"]["distortion"]["k2"] == 0.0
    assert (
        docs["auto"]["ideal"]["distortion_selected"] == "none" and docs["auto"]["ideal"]["distortion"] == {}
    )
    assert "distortion_selected" not in docs["none"]["barrel"]
    assert docs["auto"]["barrel"]["loo_rms_mm"] < 0.8 * docs["none"]["barrel"]["loo_rms_mm"]  # 2.09 -> 1.51
    assert dlt.from_dict(docs["auto"]["barrel"]).distortion["k1"] == pytest.approx(-0.08, rel=0.25)
    with pytest.raises(CalibrationError, match="unknown distortion"):
        calibrate_study_camera(points, tracks, camera="ideal", cameras=list(tracks), distortion="fisheye")


def test_radial_distortion_recovered():
    rng = np.random.default_rng(2)
    sigma = 0.3
    # 3 m away with f = 1100 px the volume fills most of the image height: barrel distortion of ~15 px
    K, R, t, P = ring_cameras([20], f_px=1100.0, distance_mm=3000.0)[0]
    L = L_of(P)
    Xc = np.vstack([box_points(), rng.uniform(0, 1, (34, 3)) * BOX_MM])  # 60 control points
    k1_true, k2_true = -0.2, 0.02
    truth = {
        "model": "radial",
        "k1": k1_true,
        "k2": k2_true,
        "cx_px": K[0, 2],
        "cy_px": K[1, 2],
        "f_px": K[0, 0],
    }
    uv_und = dlt.project(L, Xc)
    uv = dlt.distort_pixels(uv_und, truth) + rng.normal(0, sigma, uv_und.shape)
    assert np.max(np.abs(dlt.distort_pixels(uv_und, truth) - uv_und)) > 10
    plain = dlt.calibrate_camera(Xc, uv)
    rad = dlt.calibrate_camera(Xc, uv, distortion="radial")
    noise_rms = sigma * np.sqrt(2 * (1 - 13 / (2 * len(Xc))))  # expected RMS of a correct 13-parameter fit
    print(
        f"\nradial: plain DLT rms {plain.rms_px:.3f} px, radial {rad.rms_px:.3f} px"
        f" (noise level {noise_rms:.3f}); k1 {rad.distortion['k1']:.4f} (true {k1_true}),"
        f" k2 {rad.distortion['k2']:.4f} (true {k2_true})"
    )
    assert plain.rms_px > 4 * noise_rms
    assert rad.rms_px == pytest.approx(noise_rms, rel=0.25)
    # k1 is relative to the fitted focal length and principal point, k2 is weakly determined; what must be
    # right is the distortion field: pixels of new points in the volume
    assert rad.distortion["k1"] == pytest.approx(k1_true, rel=0.3)
    Xt = rng.uniform(0, 1, (500, 3)) * BOX_MM
    truth_px = dlt.distort_pixels(dlt.project(L, Xt), truth)
    err_rad = rmse(dlt.project_distorted(rad, Xt), truth_px)
    err_plain = rmse(dlt.project(plain.coefficients, Xt), truth_px)
    print(f"radial: prediction error on 500 new points {err_rad:.3f} px vs plain DLT {err_plain:.3f} px")
    assert err_rad < 0.25 and err_plain > 4 * err_rad
    # model consistency: residuals are measured - project_distorted; undistort inverts distort
    np.testing.assert_allclose(uv - dlt.project_distorted(rad, Xc), rad.residuals_px, atol=1e-9)
    np.testing.assert_allclose(
        dlt.undistort_pixels(dlt.distort_pixels(uv_und, truth), truth), uv_und, atol=1e-8
    )
    np.testing.assert_array_equal(dlt.undistort_pixels(uv, {}), uv)
    # a 2-camera rig with the same lens: undistorted pixels triangulate better than the plain DLT
    K2, R2, t2, P2 = ring_cameras([-40], f_px=1100.0, distance_mm=3000.0)[0]
    truth2 = dict(truth, cx_px=K2[0, 2], cy_px=K2[1, 2])
    uv2 = dlt.distort_pixels(dlt.project(L_of(P2), Xc), truth2) + rng.normal(0, sigma, uv_und.shape)
    rad2 = dlt.calibrate_camera(Xc, uv2, distortion="radial")
    plain2 = dlt.calibrate_camera(Xc, uv2)
    uvt = np.stack([truth_px, dlt.distort_pixels(dlt.project(L_of(P2), Xt), truth2)]) + rng.normal(
        0, sigma, (2, 500, 2)
    )
    und = np.stack(
        [dlt.undistort_pixels(uvt[0], rad.distortion), dlt.undistort_pixels(uvt[1], rad2.distortion)]
    )
    e_rad = rmse(dlt.triangulate(np.stack([rad.coefficients, rad2.coefficients]), und), Xt)
    e_plain = rmse(dlt.triangulate(np.stack([plain.coefficients, plain2.coefficients]), uvt), Xt)
    print(f"radial: 2-camera 3D RMSE {e_rad:.3f} mm vs plain DLT {e_plain:.3f} mm")
    assert e_rad < 0.5 * e_plain


def test_distortion_is_centred_on_the_fitted_principal_point():
    """Barrel distortion (k1 = -0.15) with the calibration frame off the image centre (the camera aims 0.7 m
    past it, as at a walkway; ~13 px of distortion at the frame's far corners), 0.05 px click noise: the
    distortion centre follows the refined camera's principal point, so the fit reaches the noise level,
    the centre lands on the true principal point and the walkway beyond the frame is predicted to a
    fraction of a pixel. Held at the initial linear DLT's principal point (as before 2026-12-21; distortion
    biases that solution), the centre was 69 px off, the fit 0.33 px RMS and the walkway 0.79 px."""
    K, R, t, P = ring_cameras([35], f_px=1100.0, distance_mm=3500.0, target_mm=TARGET_MM + [700.0, 0.0, 0.0])[
        0
    ]
    L = L_of(P)
    rng = np.random.default_rng(21)
    Xc = box_points()
    truth = {"model": "radial", "k1": -0.15, "k2": 0.0, "cx_px": K[0, 2], "cy_px": K[1, 2], "f_px": K[0, 0]}
    uv = dlt.distort_pixels(dlt.project(L, Xc), truth) + rng.normal(0, 0.05, (len(Xc), 2))
    assert np.abs(uv - dlt.project(L, Xc)).max() > 10
    cal = dlt.calibrate_camera(Xc, uv, distortion="radial_k1")
    d = cal.distortion
    walkway = rng.uniform(0, 1, (500, 3)) * BOX_MM * [3.0, 1.0, 1.0] - [BOX_MM[0], 0.0, 0.0]
    err = rmse(dlt.project_distorted(cal, walkway), dlt.distort_pixels(dlt.project(L, walkway), truth))
    dec = dlt.decompose(cal.coefficients)
    print(
        f"\ncentred distortion: rms {cal.rms_px:.3f} px, centre ({d['cx_px']:.1f}, {d['cy_px']:.1f}) vs"
        f" ({K[0, 2]:.1f}, {K[1, 2]:.1f}), k1 {d['k1']:.4f}, walkway prediction {err:.3f} px"
    )
    assert cal.rms_px < 1.3 * 0.05 * np.sqrt(2)
    assert np.hypot(d["cx_px"] - K[0, 2], d["cy_px"] - K[1, 2]) < 3.0
    np.testing.assert_allclose([d["cx_px"], d["cy_px"]], dec["principal_point_px"], atol=1e-6)
    assert d["f_px"] == pytest.approx(np.mean(dec["focal_px"]), rel=1e-9)
    assert d["k1"] == pytest.approx(-0.15, rel=0.03)
    assert err < 0.1


def test_undistort_stays_on_the_lens_models_first_branch():
    """A k1, k2 pair that folds back (slope 1 + 3 k1 r^2 + 5 k2 r^4 = 0 at r ~ 0.53, as a real camera's fit
    to 24 control points gave): pixels inside the fold are inverted exactly, pixels beyond the largest
    radius the model reaches become NaN instead of the far branch's solution."""
    d = {"model": "radial", "k1": 1.62, "k2": -6.1, "cx_px": 960.0, "cy_px": 540.0, "f_px": 1000.0}
    s = np.roots([5 * d["k2"], 3 * d["k1"], 1.0])
    r_fold = np.sqrt(min(z.real for z in s if z.real > 0))
    rd_fold = r_fold * (1 + d["k1"] * r_fold**2 + d["k2"] * r_fold**4)
    r = np.linspace(0.0, 0.99 * r_fold, 200)
    ideal = np.stack([960.0 + 1000.0 * r * 0.6, 540.0 + 1000.0 * r * 0.8], axis=1)
    np.testing.assert_allclose(dlt.undistort_pixels(dlt.distort_pixels(ideal, d), d), ideal, atol=1e-6)
    beyond = np.array([[960.0 + 1000.0 * 1.01 * rd_fold, 540.0], [960.0, 540.0 - 1000.0 * 1.2 * rd_fold]])
    assert np.isnan(dlt.undistort_pixels(beyond, d)).all()
    one = dlt.undistort_pixels(dlt.distort_pixels(ideal[50], d), d)  # a single pixel, shape (2,)
    np.testing.assert_allclose(one, ideal[50], atol=1e-6)


# ----------------------------------------------------------------------------------------------------------
# bad input


def test_bad_input_raises_calibration_error_with_clear_message():
    X = box_points()
    P = ring_cameras([0])[0][3]
    uv = dlt.project(L_of(P), X)
    with pytest.raises(CalibrationError, match=r"cam3\.csv: 5 control points are too few.*at least 6"):
        dlt.calibrate(X[:5], uv[:5], source="cam3.csv")
    flat = X[X[:, 1] == 0]  # the 9 points of the floor face
    with pytest.raises(CalibrationError, match=r"cam3\.csv: the 9 control points are \(nearly\) coplanar"):
        dlt.calibrate(flat, dlt.project(L_of(P), flat), source="cam3.csv")
    nearly = flat + np.array([0.0, 1.0, 0.0]) * np.random.default_rng(0).normal(0, 2.0, (9, 1))  # +-2 mm
    with pytest.raises(CalibrationError, match="coplanar"):
        dlt.calibrate(nearly, dlt.project(L_of(P), nearly))
    bad = uv.copy()
    bad[[3, 7], 1] = np.nan
    with pytest.raises(CalibrationError, match=r"cam3\.csv: 2 control point\(s\) have NaN.*rows 3, 7"):
        dlt.calibrate(X, bad, source="cam3.csv")
    with pytest.raises(CalibrationError, match=r"26 control points but 25 pixel rows"):
        dlt.calibrate(X, uv[:25], source="cam3.csv")
    with pytest.raises(CalibrationError, match=r"shape \(N, 2\)"):
        dlt.calibrate(X, np.hstack([uv, uv[:, :1]]))
    with pytest.raises(CalibrationError, match=r"shape \(N, 3\)"):
        dlt.calibrate(X[:, :2], uv)
    with pytest.raises(CalibrationError, match="at least 7"):
        dlt.calibrate(X[:6] + [[0, 0, 0]] * 6, uv[:6], distortion="radial")
    # lab origin on the camera's principal plane: L12 = 1 cannot represent the camera
    Xs = X + [2000.0, 0.0, 0.0]
    P_side = pinhole([0.0, 1000.0, 300.0], target_mm=[2500.0, 1000.0, 300.0])[3]
    xh = Xs @ P_side[:, :3].T + P_side[:, 3]
    with pytest.raises(
        CalibrationError, match=r"cam3\.csv: the lab origin lies on the camera's principal plane"
    ):
        dlt.calibrate(Xs, xh[:, :2] / xh[:, 2:], source="cam3.csv")
    with pytest.raises(ValueError, match="unknown distortion"):
        dlt.calibrate(X, uv, distortion="fisheye")
    with pytest.raises(ValueError, match="min_cameras"):
        dlt.triangulate(np.stack([L_of(P)] * 2), np.stack([uv, uv]), min_cameras=1)
    with pytest.raises(ValueError, match="pixels_px must have shape"):
        dlt.triangulate(np.stack([L_of(P)] * 2), uv[None])


# ----------------------------------------------------------------------------------------------------------
# serialisation and leave-one-out


def test_to_dict_from_dict_round_trip():
    rng = np.random.default_rng(4)
    X = np.vstack([box_points(), rng.uniform(0, 1, (10, 3)) * BOX_MM])
    K, R, t, P = ring_cameras([10])[0]
    truth = {"model": "radial", "k1": -0.1, "k2": 0.0, "cx_px": K[0, 2], "cy_px": K[1, 2], "f_px": K[0, 0]}
    uv = dlt.distort_pixels(dlt.project(L_of(P), X), truth) + rng.normal(0, 0.2, (len(X), 2))
    names = [f"cp{i}" for i in range(len(X))]
    res = dlt.calibrate_camera(X, uv, point_names=names, distortion="radial")
    d = dlt.to_dict(res)
    text = json.dumps(d)  # plain types only
    back = dlt.from_dict(json.loads(text))
    np.testing.assert_array_equal(back.coefficients, res.coefficients)
    np.testing.assert_array_equal(back.residuals_px, res.residuals_px)
    assert back.distortion == res.distortion and back.point_names == names
    assert (
        back.rms_px == res.rms_px
        and back.n_points == len(X)
        and back.condition_number == res.condition_number
    )
    assert all(type(x) is float for x in d["coefficients"]) and type(d["distortion"]["k1"]) is float
    with pytest.raises(CalibrationError, match=r"cam1\.json: 'coefficients' must be 11"):
        dlt.from_dict({"coefficients": [1.0] * 10}, source="cam1.json")
    assert dlt.to_dict(dlt.calibrate_camera(X, dlt.project(L_of(P), X)))["distortion"] == {}


def test_leave_one_out_errors():
    rng = np.random.default_rng(8)
    X = box_points()
    L = np.array([L_of(c[3]) for c in ring_cameras([-50, 0, 45])])
    uv = dlt.project(L, X)
    assert np.max(dlt.leave_one_out_errors_mm(X, uv)) < 1e-6  # noiseless: exact
    noisy = uv + rng.normal(0, 0.3, uv.shape)
    noisy[2, 5] = np.nan  # camera 2 does not see point 5: dropped from its fit, point 5 from 2 cameras
    err = dlt.leave_one_out_errors_mm(X, noisy)
    print(
        f"\nleave-one-out 3D error with 0.3 px noise: RMS {np.sqrt(np.mean(err**2)):.3f} mm,"
        f" max {err.max():.3f} mm"
    )
    assert err.shape == (len(X),) and np.isfinite(err).all()
    # ~1.4 mm expected: the noisy-triangulation test predicts 1.36 mm for random points in this rig
    assert 0.5 < np.sqrt(np.mean(err**2)) < 3.0


# ----------------------------------------------------------------------------------------------------------
# real data: vaila 8-camera calibration (SOURCES.md section 4)

SOURCES_RMS_PX = [5.0, 6.5, 10.6, 8.2, 6.2, 7.4, 12.1, 7.8]


@pytest.fixture(scope="module")
def vaila():
    if not REAL.is_dir():
        pytest.skip(f"real data {REAL} absent")
    X_m = np.loadtxt(REAL / "ref3d_realworld.csv", delimiter=",")
    uv, shipped = [], []
    for c in range(1, 9):
        row = np.loadtxt(REAL / "pixelcoords" / f"c0{c}_markers_1_line.csv", delimiter=",", skiprows=1)[0]
        uv.append(row[1:].reshape(-1, 2))
        shipped.append(
            np.loadtxt(REAL / "dlt3d" / f"c0{c}_markers_1_line.dlt3d", delimiter=",", skiprows=1)[1:]
        )
    return X_m, np.array(uv), np.array(shipped)


def test_real_calibration_reproduces_shipped_coefficients(vaila):
    X_m, uv, shipped = vaila
    X_mm = X_m * 1000.0  # shipped coefficients are for metres; ours for mm: compare projected pixels
    assert X_mm.shape == (25, 3) and uv.shape == (8, 25, 2)
    lines = []
    for c in range(8):
        ship_px = dlt.project(shipped[c], X_m)
        classic = dlt.calibrate_camera(X_mm, uv[c], method="classic")
        normal = dlt.calibrate_camera(X_mm, uv[c])
        refined = dlt.calibrate_camera(X_mm, uv[c], refine=True)
        d_classic = np.abs(dlt.project(classic.coefficients, X_mm) - ship_px).max()
        d_normal = np.abs(dlt.project(normal.coefficients, X_mm) - ship_px).max()
        lines.append(
            f"cam {c + 1}: rms px classic {classic.rms_px:.3f} normalised {normal.rms_px:.3f} refined "
            f"{refined.rms_px:.3f} (SOURCES {SOURCES_RMS_PX[c]}); max |proj - shipped|"
            f" classic {d_classic:.4f} px, normalised {d_normal:.2f} px; cond {normal.condition_number:.1f}"
        )
        # classic 11-unknown least squares = the tool that wrote the files (6 printed decimals -> < 0.02 px)
        assert d_classic < 0.02
        assert classic.rms_px == pytest.approx(SOURCES_RMS_PX[c], abs=0.051)
        # default (normalised) fit: a different but equally valid linear estimate, well within the residuals
        assert d_normal < 0.6 * normal.rms_px
        assert normal.rms_px == pytest.approx(SOURCES_RMS_PX[c], abs=0.15)
        assert refined.rms_px <= min(normal.rms_px, classic.rms_px) + 1e-9
        # coordinates in m or mm: same projections (the coefficients scale, the pixels do not)
        in_m = dlt.calibrate(X_m, uv[c], method="classic")
        np.testing.assert_allclose(dlt.project(in_m, X_m), dlt.project(classic.coefficients, X_mm), atol=1e-6)
    print("\n" + "\n".join(lines))


def test_real_reconstruction_errors(vaila):
    X_m, uv, _ = vaila
    X_mm = X_m * 1000.0
    out = {}
    for method in ("classic", "normalised"):
        L = np.array([dlt.calibrate(X_mm, uv[c], method=method) for c in range(8)])
        for reweight in (False, True):
            pairs = {
                p: rmse(dlt.triangulate(L[list(p)], uv[list(p)], reweight=reweight), X_mm)
                for p in combinations(range(8), 2)
            }
            all8 = rmse(dlt.triangulate(L, uv, reweight=reweight), X_mm)
            out[method, reweight] = (min(pairs.values()), max(pairs.values()), pairs[0, 1], all8)
    for k, (lo, hi, c12, all8) in out.items():
        print(
            f"\n{k}: 2-camera 3D RMSE {lo:.1f}-{hi:.1f} mm (cams 1+2 {c12:.1f}), 8 cameras {all8:.1f} mm",
            end="",
        )
    lo, hi, c12, all8 = out["classic", False]
    # SOURCES.md: 2 cameras 3.3-5.4 cm (cams 1+2: 3.8 cm), 8 cameras 4.1 cm (plain algebraic triangulation)
    assert lo == pytest.approx(33.0, abs=1.0)
    assert c12 == pytest.approx(38.0, abs=1.0)
    assert all8 == pytest.approx(41.0, abs=1.0)
    # measured maximum over all 28 pairs is 62 mm (cams 6+7), above SOURCES' 5.4 cm: bound it loosely
    assert hi < 65.0
    for lo, hi, _, all8 in out.values():  # every variant in the same range
        assert 30.0 < lo and hi < 70.0 and 35.0 < all8 < 45.0
    loo = dlt.leave_one_out_errors_mm(X_mm, uv)
    print(f"\nleave-one-out 8 cameras: RMS {np.sqrt(np.mean(loo**2)):.1f} mm, max {loo.max():.1f} mm")
    assert 35.0 < np.sqrt(np.mean(loo**2)) < 70.0  # held-out points are worse than the fitted 41 mm
    # radial distortion on these uncorrected wide-angle cameras: better on held-out points too
    loo_rad = dlt.leave_one_out_errors_mm(X_mm, uv, distortion="radial")
    print(f"leave-one-out 8 cameras, radial distortion: RMS {np.sqrt(np.mean(loo_rad**2)):.1f} mm")
    assert np.sqrt(np.mean(loo_rad**2)) < 0.9 * np.sqrt(np.mean(loo**2))


def test_from_dict_reads_null_as_nan():
    d = dlt.to_dict(dlt.CalibrationResult(coefficients=np.arange(1.0, 12.0)))
    d["rms_px"] = None  # kinesync.io writes NaN as null
    d["condition_number"] = None
    res = dlt.from_dict(d)
    assert np.isnan(res.rms_px) and np.isnan(res.condition_number)
    np.testing.assert_array_equal(res.coefficients, np.arange(1.0, 12.0))
