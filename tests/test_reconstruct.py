"""3D reconstruction from the library's own chain (digitise -> calibrate -> filter -> sync -> triangulate)
against the simulator's truth, and against the noise floor.

Noise floor: the simulator's *true* projections plus Gaussian noise of the same size as the digitiser's
measured centroid error, filtered the same way, triangulated with the *true* camera matrices at the *true*
clock offset. Whatever the pipeline adds beyond that (calibration from clicks, estimated sub-frame offset,
labelling) must stay within 30 % of it.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from kinesync import dlt
from kinesync.calibration import calibrate_from_videos
from kinesync.digitise import digitise_markers
from kinesync.errors import TrackError
from kinesync.filtering import filter_tracks
from kinesync.reconstruct import apply_swaps, reconstruct_trial, reconstruct_variants
from kinesync.simulate import (
    SimulationConfig,
    marker_positions,
    plan_study,
    simulate_study,
    truth_projections,
)
from kinesync.study import load_study
from kinesync.sync import estimate_offsets

FILTER = {"method": "dft", "cutoff_hz": 6.0, "upsample": 100}


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "study"
    cfg = SimulationConfig(seed=5, short=True, gait_trials=1, rod_orientations=("progressional",))
    simulate_study(root, cfg)
    plan = plan_study(cfg)
    study = load_study(root)
    calibs = calibrate_from_videos(study)
    out = {"plan": plan, "study": study, "calibs": calibs, "trials": {}}
    for trial in ("gait01", "rod_progressional"):
        markers = study.markers_of(trial)
        kind = study.trial(trial).kind
        tracks = {
            c: digitise_markers(study.video(trial, c), markers=markers, kind=kind, fps=study.fps[c])
            for c in study.cameras
        }
        filtered = {c: filter_tracks(tracks[c], fps=study.fps[c], markers=markers, **FILTER) for c in tracks}
        swap_pairs = [tuple(study.rod_markers)] if kind == "rod" else []
        sync = estimate_offsets(
            filtered,
            {c: calibs[c].coefficients for c in calibs},
            reference=study.reference,
            fps=study.fps,
            markers=markers,
            swap_pairs=swap_pairs,
        )
        out["trials"][trial] = {"tracks": tracks, "filtered": filtered, "sync": sync, "markers": markers}
    return out


def rmse_against_truth(points: pd.DataFrame, plan, trial: str, markers) -> float:
    frames = np.sort(points["frame"].unique())
    times = frames / 25.0
    truth = marker_positions(plan, trial, times)  # (T, M, 3)
    idx = {m: i for i, m in enumerate(markers)}
    t_index = np.searchsorted(frames, points["frame"].to_numpy())
    m_index = points["marker"].map(idx).to_numpy()
    diff = points[["x_mm", "y_mm", "z_mm"]].to_numpy() - truth[t_index, m_index]
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def centroid_noise_px(tracks: dict, plan, trial: str) -> float:
    """RMS per axis of the digitised minus true pixel positions (all cameras and markers)."""
    truth = truth_projections(plan, trial)
    errs = []
    for cam, df in tracks.items():
        t = truth[truth.camera == cam]
        j = df.merge(t, on=["frame", "marker"], suffixes=("", "_true"))
        errs.append(j[["u_px", "v_px"]].to_numpy() - j[["u_px_true", "v_px_true"]].to_numpy())
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e**2)))


def noise_floor_rmse(plan, study, trial: str, markers, sigma_px: float, seed: int = 0) -> float:
    truth = truth_projections(plan, trial)
    rng = np.random.default_rng(seed)
    filtered, calibs, offsets = {}, {}, {}
    for cam_model in plan.cameras:
        c = cam_model.name
        t = truth[truth.camera == c].copy()
        t[["u_px", "v_px"]] += rng.normal(0.0, sigma_px, size=(len(t), 2))
        tracks = t.assign(quality=1.0, area_px=4.0)[
            ["frame", "time_s", "marker", "u_px", "v_px", "quality", "area_px"]
        ]
        filtered[c] = filter_tracks(tracks, fps=cam_model.fps, markers=markers, **FILTER)
        calibs[c] = dlt.CalibrationResult(coefficients=np.asarray(cam_model.dlt, dtype=float))
        offsets[c] = cam_model.t0_s
    pts = reconstruct_trial(
        filtered, calibs, offsets, reference=study.reference, fps=study.fps, markers=markers
    )
    return rmse_against_truth(pts, plan, trial, markers)


def test_gait_3d_within_noise_floor(chain):
    plan, study, tr = chain["plan"], chain["study"], chain["trials"]["gait01"]
    pts = reconstruct_trial(
        tr["filtered"],
        chain["calibs"],
        tr["sync"].offsets_s,
        reference=study.reference,
        fps=study.fps,
        markers=tr["markers"],
    )
    rmse = rmse_against_truth(pts, plan, "gait01", tr["markers"])
    sigma = centroid_noise_px(tr["tracks"], plan, "gait01")
    floor = np.mean([noise_floor_rmse(plan, study, "gait01", tr["markers"], sigma, seed=s) for s in range(3)])
    print(
        f"\ngait 3D RMSE {rmse:.3f} mm, noise floor {floor:.3f} mm (centroid noise {sigma:.3f} px), "
        f"ratio {rmse / floor:.2f}"
    )
    assert rmse <= 1.3 * floor
    assert len(pts) >= 0.9 * len(tr["markers"]) * len(pts["frame"].unique())


def test_unsynchronised_rod_is_measurably_worse(chain):
    study, tr = chain["study"], chain["trials"]["rod_progressional"]
    sync = tr["sync"]
    v = reconstruct_variants(
        tr["filtered"],
        chain["calibs"],
        sync.offsets_s,
        reference=study.reference,
        fps=study.fps,
        markers=tr["markers"],
        swaps=sync.swapped,
    )
    err = {}
    for name, g in v.groupby("variant"):
        a = g[g.marker == "A"].set_index("frame")[["x_mm", "y_mm", "z_mm"]]
        b = g[g.marker == "B"].set_index("frame")[["x_mm", "y_mm", "z_mm"]]
        a, b = a.align(b, join="inner", axis=0)
        err[name] = float(np.mean(np.abs(np.linalg.norm(a.to_numpy() - b.to_numpy(), axis=1) - 900.0)))
    print("\nrod mean abs error (mm):", {k: round(x, 2) for k, x in err.items()})
    # a 0.37-frame slip of a rod carried at 1 m/s moves one view's markers by ~15 mm: clearly visible
    assert err["unsync_filtered"] > 2.0 * err["sync_filtered"]
    assert err["sync_filtered"] < 2.0


def test_swaps_exchange_labels():
    df = pd.DataFrame({"marker": ["A", "B", "A"], "u_px": [1.0, 2.0, 3.0]})
    out = apply_swaps(df, [("A", "B")])
    assert out["marker"].tolist() == ["B", "A", "B"]
    assert df["marker"].tolist() == ["A", "B", "A"]


def test_offsets_and_drift_set_the_sampling_times(monkeypatch):
    """Camera c is sampled at its clock time (t - t0_c) / (1 + drift_c) for reference time t (sub-frame
    variants); whole-frame variants round the offset and ignore drift; the reference is sampled at t."""
    import kinesync.reconstruct as rec

    asked: dict[str, np.ndarray] = {}

    def fake_sample(df, times_s, /, *, markers, columns):
        asked[df["camera"].iloc[0]] = np.asarray(times_s, float)
        return np.full((len(times_s), len(markers), 2), np.nan)

    monkeypatch.setattr(rec, "sample_tracks", fake_sample)
    frames = np.arange(0, 10.0, 1.0 / 101)
    filtered = {
        c: pd.DataFrame({"frame": frames, "camera": c, "marker": "A", "u_px": 0.0, "v_px": 0.0})
        for c in ("ref", "b", "c")
    }
    calibs = {c: dlt.CalibrationResult(coefficients=np.r_[np.eye(3, 4).ravel()[:11]]) for c in filtered}
    fps = {"ref": 25.0, "b": 30.0, "c": 50.0}
    offsets = {"b": 0.1234, "c": -0.0517}
    drift = {"b": 0.004}  # c: not estimated
    t = np.arange(10) / 25.0
    for subframe in (True, False):
        asked.clear()
        with pytest.raises(TrackError, match="reconstructed in no frame"):  # the fake samples are all NaN
            reconstruct_trial(
                filtered,
                calibs,
                offsets,
                reference="ref",
                fps=fps,
                markers=["A"],
                drift=drift,
                subframe=subframe,
            )
        np.testing.assert_allclose(asked["ref"], t)
        if subframe:
            np.testing.assert_allclose(asked["b"], (t - 0.1234) / 1.004)
            np.testing.assert_allclose(asked["c"], t + 0.0517)
        else:
            np.testing.assert_allclose(asked["b"], t - round(0.1234 * 30) / 30)
            np.testing.assert_allclose(asked["c"], t - round(-0.0517 * 50) / 50)


def test_points_from_a_filled_gap_are_flagged(chain):
    """Frames cut out of one camera's knee track are filled by the filter; the 3D rows that use them say
    so (``filled``), and only those (and the frames whose sampling interpolates from them)."""
    tr = chain["trials"]["gait01"]
    study, calibs, markers = chain["study"], chain["calibs"], tr["markers"]
    cam = [c for c in study.cameras if c != study.reference][0]
    tracks = tr["tracks"][cam]
    cut = tracks["marker"].eq("knee") & tracks["frame"].between(20, 22)
    gapped = filter_tracks(tracks[~cut], fps=study.fps[cam], markers=markers, max_gap_frames=5, **FILTER)
    assert gapped["filled"].any()
    filtered = {**tr["filtered"], cam: gapped}
    kw = dict(reference=study.reference, fps=study.fps, markers=markers, swaps=tr["sync"].swapped)
    base = reconstruct_trial(tr["filtered"], calibs, tr["sync"].offsets_s, **kw)
    pts = reconstruct_trial(filtered, calibs, tr["sync"].offsets_s, **kw)
    key = ["marker", "frame"]
    was = set(map(tuple, base.loc[base["filled"], key].to_numpy()))
    new = pts[pts["filled"] & ~pts[key].apply(tuple, axis=1).isin(was)]
    assert set(new["marker"]) == {"knee"} and not base.loc[base["marker"] == "knee", "filled"].any()
    # the gap is frames 20-22 of that camera; shifted by the sub-frame offset into the reference clock
    off_frames = tr["sync"].offsets_s[cam] * study.fps[cam]
    lo, hi = 20 + off_frames - 1, 22 + off_frames + 1
    assert new["frame"].between(lo, hi).all() and len(new) >= 3
    # the other rows are unchanged
    same = pts.merge(base, on=key, suffixes=("", "_base"))
    other = same[same["marker"] != "knee"]
    assert np.allclose(other["x_mm"], other["x_mm_base"]) and (other["filled"] == other["filled_base"]).all()


def test_a_filled_sample_weighs_little_where_the_other_camera_measured(chain):
    """The same 3-frame knee gap in one of two cameras: its PCHIP fill is millimetres off (2.6-4.7 mm).
    With ``fill_weight`` 0.02 (the default) the point keeps of the fill only the depth along the measured
    camera's ray (0.15-0.5 mm); the residuals, which the residual limits judge, and every point without a
    fill are those of the equal-weight fit."""
    tr, plan = chain["trials"]["gait01"], chain["plan"]
    study, calibs, markers = chain["study"], chain["calibs"], tr["markers"]
    cam = [c for c in study.cameras if c != study.reference][0]
    tracks = tr["tracks"][cam]
    cut = tracks["marker"].eq("knee") & tracks["frame"].between(20, 22)
    gapped = filter_tracks(tracks[~cut], fps=study.fps[cam], markers=markers, max_gap_frames=5, **FILTER)
    filtered = {**tr["filtered"], cam: gapped}
    kw = dict(reference=study.reference, fps=study.fps, markers=markers, swaps=tr["sync"].swapped)
    equal = reconstruct_trial(filtered, calibs, tr["sync"].offsets_s, fill_weight=1.0, **kw)
    low = reconstruct_trial(filtered, calibs, tr["sync"].offsets_s, **kw)
    assert len(low) == len(equal)
    np.testing.assert_allclose(low["residual_px"], equal["residual_px"])
    fill = (low["filled"] & low["marker"].eq("knee")).to_numpy()
    assert fill.sum() >= 3
    e_equal = rmse_against_truth(equal[fill], plan, "gait01", markers)
    e_low = rmse_against_truth(low[fill], plan, "gait01", markers)
    print(f"\nknee fill 3D RMSE: weight 1 {e_equal:.2f} mm, 0.02 {e_low:.2f} mm")
    assert e_low < 0.3 * e_equal
    xyz = ["x_mm", "y_mm", "z_mm"]
    np.testing.assert_allclose(low.loc[~fill, xyz], equal.loc[~fill, xyz])
    with pytest.raises(ValueError, match="fill_weight"):
        reconstruct_trial(filtered, calibs, tr["sync"].offsets_s, fill_weight=0.0, **kw)


@pytest.mark.parametrize("n_cameras", [2, 3])
def test_permuted_group_labels_are_resolved_per_frame(n_cameras):
    """One camera's foot labels permuted in frames 5-9: with three cameras the majority relabels them (the
    pixels come back exactly); with two there is no majority and the group is left out of those frames in
    the disagreeing camera. Frames without a permutation are untouched."""
    from kinesync.reconstruct import resolve_label_groups

    plan = plan_study(
        SimulationConfig(seed=3, short=True, n_cameras=n_cameras, offset_frames=(2.3, -1.4)[: n_cameras - 1])
    )
    L = np.stack([np.asarray(c.dlt, float) for c in plan.cameras])
    rng = np.random.default_rng(0)
    T = 20
    hip = np.array([0.0, 900.0, 150.0]) + np.linspace(-400, 400, T)[:, None] * np.array([1.0, 0.0, 0.0])
    foot = np.array([[40.0, -820.0, 10.0], [-20.0, -840.0, 0.0], [130.0, -860.0, 20.0]])  # ankle, heel, toe
    pts = np.concatenate([hip[:, None, :], hip[:, None, :] + foot[None]], axis=1)  # (T, 4, 3)
    px = np.stack([dlt.project(L[c], pts.reshape(-1, 3)).reshape(T, 4, 2) for c in range(n_cameras)])
    px += rng.normal(0, 0.05, px.shape)
    bad = px.copy()
    bad[-1, 5:10, 1:4] = px[-1, 5:10][:, [2, 3, 1]]  # last camera: ankle<-heel, heel<-toe, toe<-ankle
    fixed, counts = resolve_label_groups(L, bad, [[1, 2, 3]])
    ok = np.r_[0:5, 10:T]
    assert np.array_equal(fixed[:, ok], bad[:, ok])
    if n_cameras == 3:
        assert counts == {"relabelled": 5, "dropped": 0}
        assert np.array_equal(fixed, px)
    else:
        assert counts == {"relabelled": 0, "dropped": 5}
        assert np.isnan(fixed[1, 5:10, 1:4]).all() and np.array_equal(fixed[0], px[0])
        assert np.array_equal(fixed[1, 5:10, 0], px[1, 5:10, 0])  # the hip is not in the group


def test_a_close_pair_permuted_for_a_run_is_relabelled_as_a_run():
    """Three cameras; camera 2 has two foot markers 8 mm apart swapped in frames 8-27. Per frame the swap
    costs too little residual to be told (below ``min_gain_px``), so the frame-by-frame test alone leaves it;
    over the run it adds up, and the temporal pass relabels exactly those frames."""
    from kinesync.reconstruct import resolve_label_groups

    L, truth, _ = _three_camera_points(T=40)
    pts = truth.copy()
    pts[:, 2] = pts[:, 1] + [6.0, -4.0, 3.0]  # heel 8 mm from the ankle
    rng = np.random.default_rng(1)
    px = np.stack([dlt.project(L[c], pts.reshape(-1, 3)).reshape(40, 4, 2) for c in range(3)])
    px += rng.normal(0, 0.02, px.shape)
    bad = px.copy()
    bad[2, 8:28, 1], bad[2, 8:28, 2] = px[2, 8:28, 2], px[2, 8:28, 1]
    per_frame, counts0 = resolve_label_groups(L, bad, [[1, 2, 3]], switch_px=0.0)
    assert counts0["relabelled"] == 0 and np.array_equal(per_frame, bad)  # too small to tell frame by frame
    fixed, counts = resolve_label_groups(L, bad, [[1, 2, 3]])
    assert counts["relabelled"] == 20 and counts["dropped"] == 0
    assert np.array_equal(fixed, px)
    # a right labelling is not changed
    same, counts1 = resolve_label_groups(L, px, [[1, 2, 3]])
    assert counts1 == {"relabelled": 0, "dropped": 0} and np.array_equal(same, px)


def _three_camera_points(seed: int = 0, T: int = 30):
    """A point set walking along X seen by the three simulated cameras: (C, 11) DLT, (T, 4, 3) mm truth and
    (C, T, 4, 2) px projections + 0.05 px noise."""
    plan = plan_study(SimulationConfig(seed=3, short=True, n_cameras=3, offset_frames=(2.3, -1.4)))
    L = np.stack([np.asarray(c.dlt, float) for c in plan.cameras])
    hip = np.array([0.0, 900.0, 150.0]) + np.linspace(-400, 400, T)[:, None] * np.array([1.0, 0.0, 0.0])
    foot = np.array([[40.0, -820.0, 10.0], [-20.0, -840.0, 0.0], [130.0, -860.0, 20.0]])
    pts = np.concatenate([hip[:, None, :], hip[:, None, :] + foot[None]], axis=1)  # (T, 4, 3)
    px = np.stack([dlt.project(L[c], pts.reshape(-1, 3)).reshape(T, 4, 2) for c in range(3)])
    return L, pts, px + np.random.default_rng(seed).normal(0, 0.05, px.shape)


def _camera_tables(
    px: np.ndarray, names: list[str], fps: float = 25.0, filled: np.ndarray | None = None
) -> dict[str, pd.DataFrame]:
    """Filtered-like tables (every frame) of cameras c0, c1 ... from pixels (C, T, M, 2); ``filled`` (C, T, M)
    bool flags samples as gap-filled (default none)."""
    frames = np.arange(px.shape[1])
    filled = np.zeros(px.shape[:3], bool) if filled is None else filled
    return {
        f"c{ci}": pd.concat(
            [
                pd.DataFrame(
                    {
                        "frame": frames.astype(float),
                        "time_s": frames / fps,
                        "marker": m,
                        "u_px": px[ci, :, j, 0],
                        "v_px": px[ci, :, j, 1],
                        "u_unfiltered_px": px[ci, :, j, 0],
                        "v_unfiltered_px": px[ci, :, j, 1],
                        "filled": filled[ci, :, j],
                        "segment": 0,
                    }
                )
                for j, m in enumerate(names)
            ],
            ignore_index=True,
        )
        for ci in range(px.shape[0])
    }


def test_a_camera_that_does_not_fit_is_left_out():
    """Three cameras; in frames 10-13 one camera's toe is a wrong blob 4 px away. Those samples (and only
    those) are left out, and the points come back to the noise level; with two cameras nothing is done."""
    from kinesync.reconstruct import reject_outlier_cameras

    L, truth, px = _three_camera_points()
    bad = px.copy()
    bad[2, 10:14, 3] += [3.0, -2.6]
    fixed, n = reject_outlier_cameras(L, bad)
    assert n == 4
    assert np.isnan(fixed[2, 10:14, 3]).all()
    keep = np.isfinite(fixed).all(axis=-1)
    assert keep.sum() == keep.size - 4 and np.array_equal(fixed[keep], bad[keep])

    def err_mm(p):
        tri = dlt.triangulate_with_residuals(L, p.reshape(3, -1, 2))
        return np.linalg.norm(tri.points_mm.reshape(truth.shape) - truth, axis=-1)

    clean, before, after = err_mm(px), err_mm(bad), err_mm(fixed)
    assert before[10:14, 3].min() > 10 * clean.max()  # the wrong blob moves the point by cm
    assert after[10:14, 3].max() < 3 * clean.max()
    assert np.array_equal(reject_outlier_cameras(L[:2], bad[:2])[0], bad[:2], equal_nan=True)
    assert reject_outlier_cameras(L, px)[1] == 0  # clean data: nothing left out


def test_a_camera_off_in_most_points_is_still_left_out():
    """Three cameras; camera 2 is 3 px off in 20 of 30 frames (every marker): the median of the full
    residuals is then an outlier's, and a limit from it would keep them all; the limit comes from each
    point's best fit with or without one camera, so exactly those 80 samples are left out."""
    from kinesync.reconstruct import reject_outlier_cameras

    L, truth, px = _three_camera_points()
    bad = px.copy()
    bad[2, 5:25] += [2.4, -1.8]
    fixed, n = reject_outlier_cameras(L, bad)
    assert n == 80
    assert np.isnan(fixed[2, 5:25]).all()
    assert np.array_equal(fixed[:, :5], bad[:, :5]) and np.array_equal(fixed[:, 25:], bad[:, 25:])

    def err_mm(p):
        tri = dlt.triangulate_with_residuals(L, p.reshape(3, -1, 2))
        return np.linalg.norm(tri.points_mm.reshape(truth.shape) - truth, axis=-1)

    assert err_mm(bad)[5:25].min() > 5 * err_mm(px).max()  # kept, the shift moves every point by cm
    assert err_mm(fixed).max() < 3 * err_mm(px).max()


@pytest.mark.parametrize("n_cameras", [2, 3])
def test_interchangeable_rod_ends_follow_the_other_cameras(n_cameras):
    """The two ends of a rod, exchanged in frames 5-9 of the last camera: interchangeable labels are put
    back in those frames also with two cameras (the reference's labels; no majority is needed, there is no
    right end), where ordinary labels are left out; frames without the exchange are untouched."""
    from kinesync.reconstruct import resolve_label_groups

    plan = plan_study(
        SimulationConfig(seed=3, short=True, n_cameras=n_cameras, offset_frames=(2.3, -1.4)[: n_cameras - 1])
    )
    L = np.stack([np.asarray(c.dlt, float) for c in plan.cameras])
    T = 20
    centre = np.array([0.0, 1000.0, 200.0]) + np.linspace(-600, 600, T)[:, None] * np.array([1.0, 0.0, 0.0])
    d = np.array([0.0, 0.0, 450.0])  # a lateral rod
    pts = np.stack([centre + d, centre - d], axis=1)  # (T, 2, 3)
    px = np.stack([dlt.project(L[c], pts.reshape(-1, 3)).reshape(T, 2, 2) for c in range(n_cameras)])
    px += np.random.default_rng(2).normal(0, 0.05, px.shape)
    bad = px.copy()
    bad[-1, 5:10] = px[-1, 5:10, ::-1]
    fixed, counts = resolve_label_groups(L, bad, [[0, 1]], interchangeable=True)
    assert counts == {"relabelled": 5, "dropped": 0}
    assert np.array_equal(fixed, px)
    plain, counts_plain = resolve_label_groups(L, bad, [[0, 1]])
    if n_cameras == 2:
        assert counts_plain == {"relabelled": 0, "dropped": 5} and np.isnan(plain[1, 5:10]).all()
    else:
        assert np.array_equal(plain, px)


def test_rod_trial_with_exchanged_ends_keeps_every_frame():
    """reconstruct_trial with ``swap_groups``: a two-camera rod whose second camera has the ends exchanged
    in frames 5-9 gives the 900 mm in every frame and variant; without it those frames are lost (the
    synchronised variant: residual limit) or hundreds of mm off (unsynchronised)."""
    plan = plan_study(SimulationConfig(seed=3, short=True, n_cameras=2, offset_frames=(2.3,)))
    L = np.stack([np.asarray(c.dlt, float) for c in plan.cameras])
    T = 20
    centre = np.array([0.0, 1000.0, 200.0]) + np.linspace(-600, 600, T)[:, None] * np.array([1.0, 0.0, 0.0])
    pts = np.stack([centre + [0.0, 0.0, 450.0], centre - [0.0, 0.0, 450.0]], axis=1)
    px = np.stack([dlt.project(L[c], pts.reshape(-1, 3)).reshape(T, 2, 2) for c in range(2)])
    px += np.random.default_rng(4).normal(0, 0.05, px.shape)
    px[1, 5:10] = px[1, 5:10, ::-1]
    tables = _camera_tables(px, ["A", "B"])
    calibs = {f"c{i}": dlt.CalibrationResult(coefficients=L[i]) for i in range(2)}
    kw = dict(reference="c0", fps={"c0": 25.0, "c1": 25.0}, markers=["A", "B"])

    def lengths(points: pd.DataFrame) -> pd.Series:
        w = points.pivot(index=["variant", "frame"], columns="marker", values=["x_mm", "y_mm", "z_mm"])
        d = w.xs("A", axis=1, level=1).to_numpy() - w.xs("B", axis=1, level=1).to_numpy()
        return pd.Series(np.linalg.norm(d, axis=1), index=w.index)

    fixed = lengths(reconstruct_variants(tables, calibs, {"c1": 0.0}, swap_groups=[("A", "B")], **kw))
    assert len(fixed) == 4 * T and (fixed - 900.0).abs().max() < 5.0
    plain = lengths(reconstruct_variants(tables, calibs, {"c1": 0.0}, **kw))
    assert len(plain.loc["sync_filtered"]) == T - 5
    assert (plain.loc["unsync_filtered"].loc[5:9] - 900.0).abs().min() > 100.0


def test_an_outlier_that_fits_a_good_camera_leaves_the_point_out():
    """Three cameras; in frames 5-8 camera 2 sees the toe 30 mm further along camera 0's line of sight (a
    neighbouring marker on that line, say): cameras 0 and 2 agree on that wrong point as well as cameras 0
    and 1 on the right one. Which camera is wrong cannot be told, so the point is left out (never the
    wrong pair's point); a blunder that fits no good camera is still put right (frames 15-18)."""
    from kinesync.reconstruct import reject_outlier_cameras

    L, truth, px = _three_camera_points()
    bad = px.copy()
    frames = np.arange(5, 9)
    x = truth[frames, 3]  # (4, 3) mm
    centre = dlt.decompose(L[0])["centre_mm"]
    ray = (x - centre) / np.linalg.norm(x - centre, axis=1, keepdims=True)  # camera 0's line of sight
    bad[2, frames, 3] = dlt.project(L[2], x + 30.0 * ray)
    bad[2, 15:19, 3] += [3.0, -2.6]
    fixed, n = reject_outlier_cameras(L, bad)
    assert np.isnan(fixed[:, frames, 3]).all()  # the ambiguous points: left out in every camera
    assert np.isnan(fixed[2, 15:19, 3]).all() and np.isfinite(fixed[:2, 15:19, 3]).all()
    assert n == 3 * frames.size + 4
    keep = np.isfinite(fixed).all(axis=-1)
    assert np.array_equal(fixed[keep], bad[keep])
    # without the rule the pair (0, 2) could win: its point is 30 mm off with a residual near the noise
    pair = dlt.triangulate_with_residuals(L[[0, 2]], bad[[0, 2]][:, frames, 3])
    assert np.all(np.linalg.norm(pair.points_mm - x, axis=1) > 25.0)
    assert np.all(pair.residual_px < 0.3)


def test_filled_samples_give_way_to_measured_ones():
    """With three cameras, a camera's gap-filled samples are left out where the other two measured the
    point (``prefer_measured``): the points then carry the measurement, not the interpolation, and are
    not flagged ``filled``; with the option off they are."""
    L, truth, px = _three_camera_points(T=40)
    fps = 25.0
    names = ["hip", "ankle", "heel", "toe"]
    cams = ["c0", "c1", "c2"]
    filled = np.zeros(px.shape[:3], bool)
    filled[1, 15:19, 2] = True
    px = px.copy()
    px[1, 15:19, 2] += [6.0, 4.0]  # the filled samples are off (a poor interpolation)
    tables = _camera_tables(px, names, fps, filled)
    calibs = {c: dlt.CalibrationResult(coefficients=L[i]) for i, c in enumerate(cams)}
    kw = dict(reference="c0", fps=dict.fromkeys(cams, fps), markers=names)
    offsets = {"c1": 0.0, "c2": 0.0}
    on = reconstruct_trial(tables, calibs, offsets, reject_outliers=False, **kw)
    off = reconstruct_trial(
        tables,
        calibs,
        offsets,
        prefer_measured=False,
        reject_outliers=False,
        max_residual_factor=0,
        fill_weight=1.0,  # the fills as measurements
        **kw,
    )

    def heel(d: pd.DataFrame) -> pd.DataFrame:
        return d[d.marker == "heel"].set_index("frame")

    def err(d: pd.DataFrame) -> np.ndarray:
        xyz = heel(d).loc[gap, ["x_mm", "y_mm", "z_mm"]].to_numpy()
        return np.linalg.norm(xyz - truth[gap, 2], axis=1)

    gap = np.arange(15, 19)
    assert heel(off).loc[gap, "filled"].all() and not heel(on).loc[gap, "filled"].any()
    assert (heel(on).loc[gap, "n_cameras"] == 2).all() and (heel(off).loc[gap, "n_cameras"] == 3).all()
    assert err(on).max() < 3.0 and err(off).min() > 10.0
    other = on.merge(off, on=["marker", "frame"], suffixes=("", "_off"))
    other = other[~((other.marker == "heel") & other.frame.isin(gap))]
    assert np.allclose(other["x_mm"], other["x_mm_off"]) and not other["filled"].any()


def test_orphan_fills_are_the_runs_next_to_a_suspect_sample():
    """Only whole runs of filled samples whose neighbour (before or after) is suspect, per camera and
    marker; a suspect sample elsewhere, or in another marker or camera, leaves a run alone. A run at the
    start or the end of the times is an orphan too (``edges_suspect``): its outer neighbour lies outside
    them, where nothing checked it."""
    from kinesync.reconstruct import orphan_fills

    filled = np.zeros((2, 12, 2), bool)
    filled[0, 2:4, 0] = True  # run 2-3: its neighbour 4 is suspect
    filled[0, 7:9, 0] = True  # run 7-8: neighbours 6 and 9 are fine
    filled[0, 0:2, 1] = True  # run at the start: neighbour 2 is suspect
    filled[1, 9:12, 0] = True  # run to the end: neighbour 8 is suspect
    filled[1, 0:2, 1] = True  # run at the start: neighbour 2 is fine, the one before is outside the times
    suspect = np.zeros_like(filled)
    suspect[0, 4, 0] = suspect[0, 5, 0] = True
    suspect[0, 2, 1] = True
    suspect[1, 8, 0] = True
    suspect[1, 3, 1] = True  # next to nothing filled
    out = orphan_fills(filled, suspect)
    expected = np.zeros_like(filled)
    expected[0, 2:4, 0] = expected[0, 0:2, 1] = expected[1, 9:12, 0] = expected[1, 0:2, 1] = True
    assert np.array_equal(out, expected)
    # the edges as fine neighbours: only the runs next to a suspect sample
    expected[1, 0:2, 1] = False
    assert np.array_equal(orphan_fills(filled, suspect, edges_suspect=False), expected)
    # nothing suspect: only the runs at the start or the end
    none = np.zeros_like(filled)
    edges = np.zeros_like(filled)
    edges[0, 0:2, 1] = edges[1, 9:12, 0] = edges[1, 0:2, 1] = True
    assert np.array_equal(orphan_fills(filled, none), edges)
    assert not orphan_fills(filled, none, edges_suspect=False).any()


def test_blunders_are_over_the_limit_or_beside_one_in_their_group_over_the_group_limit():
    """Markers 1-3 form a group. Frame 0: marker 2 over the limit, so marker 1 (over the group limit) goes
    too, marker 3 (under it) stays; marker 0 is outside the group. Frame 1: nobody over the limit, so the
    group limit does not apply. Frame 2: no point for marker 2 (NaN)."""
    from kinesync.reconstruct import blunders

    res = np.array(
        [
            [0.6, 0.5, 2.0, 0.1],
            [0.1, 0.5, 0.5, 0.5],
            [0.1, 0.5, np.nan, 2.0],
        ]
    )
    out = blunders(res, 1.0, 0.3, [[1, 2, 3]])
    expected = np.array(
        [[False, True, True, False], [False, False, False, False], [False, True, False, True]]
    )
    assert np.array_equal(out, expected)
    assert np.array_equal(blunders(res, 1.0, np.inf, [[1, 2, 3]]), res > 1.0)
    assert np.array_equal(blunders(res, 1.0, 0.3, []), res > 1.0)


def test_a_foot_marker_beside_a_blunder_is_held_to_the_stricter_limit():
    """Two cameras; in frame 20 camera c1's foot labels failed: its heel and toe are 3 px off (blunders,
    over the residual limit) and its ankle lies 40 mm along c0's ray from the truth plus a little across
    c1's epipolar line, at 20x the trial's median residual (under the 40x limit). Beside the blunders, the
    ankle is held to 10x the median and left out; with ``max_residual_group_factor=0`` it is kept, tens
    of mm off; a marker outside the group (the hip) and every other frame are the same either way."""
    L3, truth, px3 = _three_camera_points(T=40)
    names = ["hip", "ankle", "heel", "toe"]
    L, px = L3[:2], px3[:2].copy()
    px[1, 20, 2:4] += [[3.0, -2.0], [-2.5, 3.0]]
    centre = dlt.decompose(L[0])["centre_mm"]
    ray = (truth[20, 1] - centre) / np.linalg.norm(truth[20, 1] - centre)
    along = dlt.project(L[1], np.stack([truth[20, 1] + 40.0 * ray, truth[20, 1] + 41.0 * ray]))
    across = np.array([-(along[1] - along[0])[1], (along[1] - along[0])[0]])
    across /= np.linalg.norm(across)  # unit vector across c1's epipolar line of c0's ankle
    calibs = {c: dlt.CalibrationResult(coefficients=L[i]) for i, c in enumerate(["c0", "c1"])}
    kw = dict(reference="c0", fps={"c0": 25.0, "c1": 25.0}, markers=names, label_groups=[names[1:]])
    offsets = {"c1": 0.0}

    def run(d_px: float, **extra) -> pd.DataFrame:
        p = px.copy()
        p[1, 20, 1] = along[0] + d_px * across
        return reconstruct_trial(_camera_tables(p, names), calibs, offsets, **kw, **extra)

    base = run(0.0, max_residual_factor=0)
    median = float(base.residual_px.median())
    r1 = float(run(1.0, max_residual_factor=0).query("frame == 20 and marker == 'ankle'").residual_px.iloc[0])
    d = 20.0 * median / r1  # the residual grows linearly with the distance across the line
    on, off = run(d), run(d, max_residual_group_factor=0)
    ankle = off.query("frame == 20 and marker == 'ankle'")
    assert len(ankle) == 1 and 15 * median < ankle.residual_px.iloc[0] < 30 * median
    assert np.linalg.norm(ankle[["x_mm", "y_mm", "z_mm"]].to_numpy()[0] - truth[20, 1]) > 30.0
    assert off.query("frame == 20 and marker in ['heel', 'toe']").empty  # the blunders, in both
    assert on.query("frame == 20 and marker in ['ankle', 'heel', 'toe']").empty
    assert len(on.query("frame == 20 and marker == 'hip'")) == 1
    same = off.merge(on, on=["marker", "frame"], suffixes=("", "_on"))
    assert len(same) == len(off) - 1 and np.allclose(same["x_mm"], same["x_mm_on"])


def test_a_fill_from_before_the_reference_frames_is_left_out():
    """Camera c1 started 3 frames before the reference c0. Its ankle and heel labels are exchanged in its
    frames 0-1, before c0's first frame, where no other camera sees the foot; the filter filled its frames
    2-3 by interpolating from that wrong sample. c0's frame 0 samples the fill (c1's frame 3): with two
    cameras the residual cannot show it, so the point is left out, not tens of mm off; every other point
    is as without the rule."""
    L3, truth, px3 = _three_camera_points(T=43)
    names = ["hip", "ankle", "heel", "toe"]
    px = np.stack([px3[0, 3:], px3[1, :40]])  # c0 frame j = c1 frame j + 3 = truth index j + 3
    px[1, 0:2, [1, 2]] = px3[1, 0:2, [2, 1]]  # c1 frames 0-1: ankle and heel exchanged
    for k, f in ((2, 1 / 3), (3, 2 / 3)):  # the fill from frame 1 towards frame 4
        px[1, k, 1:3] = (1 - f) * px[1, 1, 1:3] + f * px[1, 4, 1:3]
    filled = np.zeros(px.shape[:3], bool)
    filled[1, 2:4, 1:3] = True
    tables = _camera_tables(px, names, 25.0, filled)
    tables["c0"] = tables["c0"][tables["c0"].frame < 37]  # c0's frames 0..36 = c1's 3..39
    calibs = {c: dlt.CalibrationResult(coefficients=L3[i]) for i, c in enumerate(["c0", "c1"])}
    kw = dict(reference="c0", fps={"c0": 25.0, "c1": 25.0}, markers=names, label_groups=[names[1:]])
    offsets = {"c1": -3 / 25.0}  # t0_c1 - t0_c0
    on = reconstruct_trial(tables, calibs, offsets, **kw)
    off = reconstruct_trial(tables, calibs, offsets, drop_orphan_fills=False, **kw)
    for m in ("ankle", "heel"):
        kept = off[(off.marker == m) & (off.frame == 0)]
        assert len(kept) == 1 and bool(kept.filled.iloc[0])
        i = names.index(m)
        assert np.linalg.norm(kept[["x_mm", "y_mm", "z_mm"]].to_numpy()[0] - truth[3, i]) > 10.0
        assert not ((on.marker == m) & (on.frame == 0)).any()
    same = off.merge(on, on=["marker", "frame"], suffixes=("", "_on"))
    assert len(same) == len(off) - 2 and np.allclose(same["x_mm"], same["x_mm_on"])
    err = np.linalg.norm(
        on[["x_mm", "y_mm", "z_mm"]].to_numpy() - truth[on.frame.to_numpy() + 3, on.marker.map(names.index)],
        axis=1,
    )
    assert err.max() < 5.0  # 0.05 px noise, two cameras


@pytest.mark.parametrize("n_cameras", [2, 3])
def test_a_fill_towards_a_wrong_sample_is_left_out(n_cameras):
    """Camera c0's heel is a wrong blob in frame 17 (8 px off) and the filter filled frames 15-16 by
    interpolating towards it. The wrong sample is caught (three cameras: c0 left out of that point; two: the
    point's residual), and with it the fill: its points, which one other camera alone completes (c2 lost
    the heel in frames 14-16), are left out instead of cm off; every other point is unchanged."""
    L3, truth, px = _three_camera_points(T=40)
    names = ["hip", "ankle", "heel", "toe"]
    cams = [f"c{i}" for i in range(n_cameras)]
    px = px[:n_cameras].copy()
    L = L3[:n_cameras]
    wrong = px[0, 17, 2] + np.array([8.0, -6.0])
    px[0, 17, 2] = wrong
    for k, f in ((15, 1 / 3), (16, 2 / 3)):  # the interpolation from frame 14 towards the wrong sample
        px[0, k, 2] = (1 - f) * px[0, 14, 2] + f * wrong
    filled = np.zeros(px.shape[:3], bool)
    filled[0, 15:17, 2] = True
    if n_cameras == 3:
        px[2, 14:17, 2] = np.nan
    tables = _camera_tables(px, names, 25.0, filled)
    if n_cameras == 3:
        c2 = tables["c2"].dropna(subset=["u_px"])
        tables["c2"] = c2.assign(segment=((c2.marker == "heel") & (c2.frame > 16)).astype(int))  # a gap
    calibs = {c: dlt.CalibrationResult(coefficients=L[i]) for i, c in enumerate(cams)}
    kw = dict(reference="c0", fps=dict.fromkeys(cams, 25.0), markers=names)
    offsets = dict.fromkeys(cams[1:], 0.0)
    on = reconstruct_trial(tables, calibs, offsets, **kw)
    off = reconstruct_trial(tables, calibs, offsets, drop_orphan_fills=False, **kw)
    heel_on, heel_off = on[on.marker == "heel"], off[off.marker == "heel"]
    kept = heel_off[heel_off.frame.between(15, 16)]
    assert len(kept) >= 1  # without the rule, the fill's points
    err = np.linalg.norm(kept[["x_mm", "y_mm", "z_mm"]].to_numpy() - truth[kept.frame.to_numpy(), 2], axis=1)
    assert err.min() > 5.0
    assert not heel_on.frame.between(15, 16).any()
    assert (17 in set(heel_on.frame)) == (n_cameras == 3)  # two good cameras make frame 17's point
    assert set(heel_off.frame) - set(heel_on.frame) == set(kept.frame)
    same = on.merge(off, on=["marker", "frame"], suffixes=("", "_off"))
    assert len(same) == len(on) and np.allclose(same["x_mm"], same["x_mm_off"])


def test_points_whose_cameras_disagree_are_left_out():
    """Two cameras; in frames 10-12 one camera's toe is a wrong blob 5 px away (across the epipolar lines).
    No third camera can outvote it: those points are left out (a gap, not a point cm off), every other point
    is kept as it was; with the gate off (factor 0) they come back, cm off."""
    L3, truth, px = _three_camera_points()
    L, px = L3[:2], px[:2].copy()
    px[1, 10:13, 3] += [4.0, -3.0]
    names = ["hip", "ankle", "heel", "toe"]
    tables = _camera_tables(px, names)
    calibs = {f"c{i}": dlt.CalibrationResult(coefficients=L[i]) for i in range(2)}
    kw = dict(reference="c0", fps={"c0": 25.0, "c1": 25.0}, markers=names)
    on = reconstruct_trial(tables, calibs, {"c1": 0.0}, **kw)
    off = reconstruct_trial(tables, calibs, {"c1": 0.0}, max_residual_factor=0.0, **kw)
    toe_on, toe_off = on[on.marker == "toe"], off[off.marker == "toe"]
    assert set(toe_off.frame) - set(toe_on.frame) == {10, 11, 12}
    assert len(on) == len(off) - 3
    bad = toe_off[toe_off.frame.between(10, 12)]
    err = np.linalg.norm(bad[["x_mm", "y_mm", "z_mm"]].to_numpy() - truth[10:13, 3], axis=1)
    assert err.min() > 10.0  # what the gate keeps out
    same = on.merge(off, on=["marker", "frame"], suffixes=("", "_off"))
    assert np.allclose(same["x_mm"], same["x_mm_off"])


def test_a_marker_no_two_cameras_see_raises():
    L3, truth, px = _three_camera_points()
    names = ["hip", "ankle", "heel", "toe"]
    tables = _camera_tables(px, names)
    tables["c1"] = tables["c1"][tables["c1"].marker != "heel"]
    tables["c2"] = tables["c2"][tables["c2"].marker != "heel"]
    calibs = {f"c{i}": dlt.CalibrationResult(coefficients=L3[i]) for i in range(3)}
    kw = dict(reference="c0", fps=dict.fromkeys(calibs, 25.0), markers=names, source="trial 'gait01'")
    with pytest.raises(
        TrackError, match=r"trial 'gait01'.*\['heel'\] reconstructed in no frame.*heel: \['c0'\]"
    ):
        reconstruct_trial(tables, calibs, {"c1": 0.0, "c2": 0.0}, **kw)
    tables["c1"] = _camera_tables(px, names)["c1"]  # two cameras see it: reconstructed
    pts = reconstruct_trial(tables, calibs, {"c1": 0.0, "c2": 0.0}, **kw)
    assert (pts[pts.marker == "heel"].n_cameras == 2).all()


def test_adaptive_cutoff_lowers_the_gait_3d_error(chain):
    """The workflow's default filter for gait (adaptive cut-off, at least 6 Hz) against the fixed 6 Hz: the
    feet's heel strikes have content above 6 Hz, so the 3D error against the truth falls, and the trunk's
    does not rise."""
    plan, study, tr = chain["plan"], chain["study"], chain["trials"]["gait01"]
    markers = tr["markers"]
    adaptive = {
        c: filter_tracks(tr["tracks"][c], fps=study.fps[c], markers=markers, adaptive=True, **FILTER)
        for c in tr["tracks"]
    }
    cut = [
        hz for c in adaptive for m in ("ankle", "heel", "toe") for hz in adaptive[c].attrs["cutoffs_hz"][m]
    ]
    assert min(cut) > 6.5  # raised for the feet
    sync = estimate_offsets(
        adaptive,
        {c: chain["calibs"][c].coefficients for c in chain["calibs"]},
        reference=study.reference,
        fps=study.fps,
        markers=markers,
    )
    other = next(c for c in study.cameras if c != study.reference)
    true_s = plan.camera(other).t0_s - plan.camera(study.reference).t0_s
    assert abs(sync.offsets_s[other] - true_s) * study.fps[other] < 0.01

    def per_marker(filtered, offsets):
        pts = reconstruct_trial(
            filtered, chain["calibs"], offsets, reference=study.reference, fps=study.fps, markers=markers
        )
        return {m: rmse_against_truth(pts[pts.marker == m], plan, "gait01", markers) for m in markers}

    fixed = per_marker(tr["filtered"], tr["sync"].offsets_s)
    new = per_marker(adaptive, sync.offsets_s)
    print("\n" + " ".join(f"{m} {fixed[m]:.2f}->{new[m]:.2f}" for m in markers))
    for m in ("ankle", "heel", "toe"):
        assert new[m] < 0.6 * fixed[m]
    for m in ("shoulder", "hip"):
        assert new[m] < 1.1 * fixed[m]
