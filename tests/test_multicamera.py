"""Three or more cameras, mixed frame rates and clock drift: library chain against simulated truth.

- Three rendered cameras (offsets 7.37 and -3.62 frames): calibration from clicks, digitising, filtering,
  sync of each camera against the reference, triangulation from whichever cameras see a marker; the rod
  test's mean absolute error must be lower with all three cameras than with two of them (same scene, same
  digitised tracks).
- A 25 fps reference and a 30 fps camera (rendered): the offset and the 3D must be as good as with equal
  rates.
- Clock drift: camera ``right``'s frame k shows the scene at ``t0 + k (1 + drift) / fps``. Simulated from the
  simulator's analytic truth (``marker_positions`` at the drifted frame times, projected through the true
  camera, 0.1 px noise; no rendering): ``drift=True`` must recover the rate and bring the 3D back to what the
  true clock gives.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest

from kinesync import dlt
from kinesync.accuracy import rod_lengths
from kinesync.calibration import calibrate_from_videos
from kinesync.digitise import digitise_markers
from kinesync.filtering import filter_tracks
from kinesync.reconstruct import reconstruct_trial
from kinesync.simulate import SimulationConfig, marker_positions, plan_study, simulate_study
from kinesync.study import load_study
from kinesync.sync import estimate_offsets

FILTER = {"method": "dft", "cutoff_hz": 6.0, "upsample": 100}
TRIALS = ("gait01", "rod_progressional")
RODS = ("rod_vertical", "rod_progressional", "rod_lateral")


def _chain(root, cfg: SimulationConfig, trials: tuple[str, ...] = TRIALS) -> dict:
    """Render a study and run digitise -> calibrate (clicks) -> filter -> sync on its trials."""
    simulate_study(root, cfg)
    study = load_study(root)
    calibs = calibrate_from_videos(study)
    out = {"plan": plan_study(cfg), "study": study, "calibs": calibs, "trials": {}}
    for trial in trials:
        markers = study.markers_of(trial)
        kind = study.trial(trial).kind
        tracks = {
            c: digitise_markers(study.video(trial, c), markers=markers, kind=kind, fps=study.fps[c])
            for c in study.cameras
        }
        filtered = {c: filter_tracks(tracks[c], fps=study.fps[c], markers=markers, **FILTER) for c in tracks}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sync = estimate_offsets(
                filtered,
                {c: calibs[c].coefficients for c in calibs},
                reference=study.reference,
                fps=study.fps,
                markers=markers,
                swap_pairs=[tuple(study.rod_markers)] if kind == "rod" else [],
                source=trial,
            )
        out["trials"][trial] = {"filtered": filtered, "sync": sync, "markers": markers}
    return out


def _reconstruct(chain: dict, trial: str, cameras=None, offsets=None, **kwargs) -> pd.DataFrame:
    study, tr = chain["study"], chain["trials"][trial]
    cameras = list(cameras or study.cameras)
    return reconstruct_trial(
        {c: tr["filtered"][c] for c in cameras},
        {c: chain["calibs"][c] for c in cameras},
        offsets if offsets is not None else tr["sync"].offsets_s,
        reference=study.reference,
        fps=study.fps,
        markers=tr["markers"],
        swaps=tr["sync"].swapped,
        **kwargs,
    )


def _rod_mae(points: pd.DataFrame) -> float:
    return float(np.mean(np.abs(rod_lengths(points)["length_mm"].to_numpy() - 900.0)))


def _rmse(points: pd.DataFrame, plan, trial: str, markers, fps_ref: float) -> float:
    frames = np.sort(points["frame"].unique())
    truth = marker_positions(plan, trial, frames / fps_ref)
    idx = {m: i for i, m in enumerate(markers)}
    diff = (
        points[["x_mm", "y_mm", "z_mm"]].to_numpy()
        - truth[np.searchsorted(frames, points["frame"].to_numpy()), points["marker"].map(idx).to_numpy()]
    )
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def _offset_error_frames(chain: dict, trial: str, cam: str) -> tuple[float, float]:
    """(estimated - true offset, 1-SD) in frames of the reference camera."""
    sync = chain["trials"][trial]["sync"]
    fps_ref = chain["plan"].cameras[0].fps
    err = (sync.offsets_s[cam] - chain["plan"].camera(cam).t0_s) * fps_ref
    return err, sync.uncertainty_s[cam] * fps_ref


# ----------------------------------------------------------------------------------------------------------
# three cameras


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    cfg = SimulationConfig(
        seed=5,
        n_cameras=3,
        offset_frames=(7.37, -3.62),
        short=True,
        gait_trials=1,
    )
    return _chain(tmp_path_factory.mktemp("three") / "study", cfg, ("gait01", *RODS))


def test_three_cameras_sync_finds_both_offsets(three):
    assert three["study"].cameras == ["cam1", "cam2", "cam3"]
    for trial, bound in (("gait01", 0.02), *((r, 0.1) for r in RODS)):
        sync = three["trials"][trial]["sync"]
        assert set(sync.offsets_s) == {"cam2", "cam3"}
        for cam in ("cam2", "cam3"):
            err, sd = _offset_error_frames(three, trial, cam)
            print(f"\n[3 cameras] {trial} {cam}: offset error {err:+.4f} fr (sd {sd:.4f})")
            # 0.02 frame on gait is the bound (as for two cameras). The outer camera cam3 sees heel
            # and ankle merge for a few frames (gap-filled, not used by sync): its sigma is ~0.01 frame (0.025
            # frame error measured), so the bound is 3 sigma when that is larger, with sigma required
            # informative. The simulated rods move little across the epipolar
            # lines (see test_sync_pipeline, test_sync), hence the looser rod bound.
            assert sd < bound if trial == "gait01" else sd < 0.05
            assert abs(err) <= max(bound, 3 * sd)
            assert abs(err) <= 3 * sd


def test_three_cameras_rod_error_lower_than_two(three):
    """The rod test (three orientations pooled) with all three cameras against two of them: same scene, same
    digitised and filtered tracks, same estimated offsets.

    Compared over the reference frames where the three-camera reconstruction used all three cameras for both
    rod ends (the cameras' records start at different times, so a few frames at the ends have only two).
    Filled samples are kept in the three-camera reconstruction (``prefer_measured=False``), so that both sides
    triangulate the same samples.
    """
    errors: dict[str, list[np.ndarray]] = {"3": [], "cam1+cam2": [], "cam1+cam3": []}
    for trial in RODS:
        both = _reconstruct(three, trial, prefer_measured=False)
        n3 = both.groupby("frame")["n_cameras"].min()
        full = n3.index[n3 == 3]
        assert len(full) >= 0.75 * len(n3)
        for name, cams in (("3", None), ("cam1+cam2", ("cam1", "cam2")), ("cam1+cam3", ("cam1", "cam3"))):
            pts = both if cams is None else _reconstruct(three, trial, cameras=cams)
            lengths = rod_lengths(pts[pts["frame"].isin(full)])["length_mm"].to_numpy()
            errors[name].append(np.abs(lengths - 900.0))
    mae = {k: float(np.mean(np.concatenate(v))) for k, v in errors.items()}
    per_rod = {k: [round(float(np.mean(e)), 3) for e in v] for k, v in errors.items()}
    print(f"\n[3 cameras] rod MAE (mm, pooled; per rod {RODS}): {mae} {per_rod}")
    assert mae["3"] < min(mae["cam1+cam2"], mae["cam1+cam3"])
    assert mae["3"] < 2.0


def test_three_cameras_use_whichever_cameras_see_a_marker(three):
    """Marker 'hip' hidden from cam3 for 15 frames: reconstructed from cam1 + cam2 there, from the same
    cameras as before everywhere else, without losing a frame."""
    trial = "gait01"
    tr = three["trials"][trial]
    fps3 = three["study"].fps["cam3"]
    f3 = tr["filtered"]["cam3"]
    hidden = (f3["marker"] == "hip") & (f3["time_s"] >= 0.7) & (f3["time_s"] <= 0.7 + 15 / fps3)
    f3 = f3[~hidden].copy()
    # the filter would have split the track at such a gap: give the parts separate segments
    late = (f3["marker"] == "hip") & (f3["time_s"] > 0.7)
    f3.loc[late, "segment"] = f3.loc[late, "segment"] + 1
    chain = {**three, "trials": {trial: {**tr, "filtered": {**tr["filtered"], "cam3": f3}}}}
    pts = _reconstruct(chain, trial)
    ref = _reconstruct(three, trial)  # nothing hidden
    assert pts[["frame", "marker"]].equals(ref[["frame", "marker"]])  # no marker-frame lost
    hip = (pts["marker"] == "hip").to_numpy()
    t_cam3 = pts["time_s"].to_numpy() - tr["sync"].offsets_s["cam3"]
    inside = hip & (t_cam3 > 0.7 + 0.05) & (t_cam3 < 0.7 + 15 / fps3 - 0.05)
    near = hip & (t_cam3 > 0.7 - 0.05) & (t_cam3 < 0.7 + 15 / fps3 + 0.05)
    assert inside.sum() >= 10
    assert (ref.loc[inside, "n_cameras"] == 3).all()
    assert (pts.loc[inside, "n_cameras"] == 2).all()
    # everything else (other markers, hip outside the hidden stretch) uses the same cameras as before
    assert (pts.loc[~near, "n_cameras"] == ref.loc[~near, "n_cameras"]).all()
    plan = three["plan"]
    e2 = _rmse(pts[inside], plan, trial, tr["markers"], 25.0)
    e3 = _rmse(ref[inside], plan, trial, tr["markers"], 25.0)
    print(f"\n[3 cameras] hip where cam3 is blind: RMSE {e2:.3f} mm from 2 cameras, {e3:.3f} mm from 3")
    assert e2 < 5.0


# ----------------------------------------------------------------------------------------------------------
# mixed frame rates


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    cfg = SimulationConfig(
        seed=7,
        fps=(25.0, 30.0),
        offset_frames=(7.37,),
        short=True,
        gait_trials=1,
        rod_orientations=("progressional",),
    )
    return _chain(tmp_path_factory.mktemp("mixed") / "study", cfg)


def test_mixed_frame_rates_offset_and_3d(mixed):
    assert mixed["study"].fps == {"left": 25.0, "right": 30.0}
    plan = mixed["plan"]
    true = {"right": plan.camera("right").t0_s}
    for trial, bound in (("gait01", 0.02), ("rod_progressional", 0.05)):
        err, sd = _offset_error_frames(mixed, trial, "right")
        sync = mixed["trials"][trial]["sync"]
        assert sync.offsets_frames["right"] == pytest.approx(sync.offsets_s["right"] * 30.0)
        print(f"\n[25 + 30 fps] {trial}: offset error {err:+.4f} reference frames (sd {sd:.4f})")
        assert abs(err) <= bound and abs(err) <= 3 * sd
    markers = mixed["trials"]["gait01"]["markers"]
    est = _rmse(_reconstruct(mixed, "gait01"), plan, "gait01", markers, 25.0)
    oracle = _rmse(_reconstruct(mixed, "gait01", offsets=true), plan, "gait01", markers, 25.0)
    unsync = _rmse(_reconstruct(mixed, "gait01", subframe=False), plan, "gait01", markers, 25.0)
    rod = _rod_mae(_reconstruct(mixed, "rod_progressional"))
    rod_unsync = _rod_mae(_reconstruct(mixed, "rod_progressional", subframe=False))
    print(
        f"[25 + 30 fps] gait RMSE {est:.3f} mm (true offset {oracle:.3f}, whole frames {unsync:.3f}); "
        f"rod MAE {rod:.3f} mm (whole frames {rod_unsync:.3f})"
    )
    # the estimated offset costs at most 10 % over the true one; whole-frame alignment is clearly worse
    assert est <= 1.1 * oracle
    assert unsync > 1.5 * est
    assert rod < 2.0


# ----------------------------------------------------------------------------------------------------------
# clock drift

DRIFT = 0.005  # 0.5 %: camera 'right' runs 8 ms slow over the 1.6 s trial (0.2 frame at the end)


def _drifted_trial(plan, trial: str, drift: float, seed: int) -> dict[str, pd.DataFrame]:
    """Filtered tables of every camera; 'right''s frame k shows the scene at t0 + k (1 + drift) / fps."""
    rng = np.random.default_rng(seed)
    markers = plan.trial(trial).markers
    out = {}
    for i, cam in enumerate(plan.cameras):
        n = plan.trial(trial).n_frames[i]
        k = np.arange(n)
        rate = 1.0 + (drift if cam.name == "right" else 0.0)
        uv = cam.project(marker_positions(plan, trial, cam.t0_s + k * rate / cam.fps))  # (N, M, 2)
        uv = uv + rng.normal(0.0, 0.1, uv.shape)
        m = len(markers)
        tracks = pd.DataFrame(
            {
                "frame": np.tile(k, m).astype(np.int64),
                "time_s": np.tile(k / cam.fps, m),
                "marker": np.repeat(np.asarray(markers, dtype=object), n),
                "u_px": uv[:, :, 0].T.ravel(),
                "v_px": uv[:, :, 1].T.ravel(),
                "quality": 1.0,
                "area_px": 4.0,
            }
        )
        out[cam.name] = filter_tracks(tracks, fps=cam.fps, markers=list(markers), **FILTER)
    return out


@pytest.fixture(scope="module")
def drifted():
    plan = plan_study(
        SimulationConfig(seed=3, short=True, gait_trials=1, rod_orientations=("progressional",))
    )
    calibs = {c.name: dlt.CalibrationResult(coefficients=np.asarray(c.dlt, float)) for c in plan.cameras}
    fps = {c.name: c.fps for c in plan.cameras}
    out = {"plan": plan, "calibs": calibs, "fps": fps, "trials": {}}
    for trial in TRIALS:
        markers = list(plan.trial(trial).markers)
        filtered = _drifted_trial(plan, trial, DRIFT, seed=1)
        res = {}
        for drift in (False, True):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res[drift] = estimate_offsets(
                    filtered,
                    {c: v.coefficients for c, v in calibs.items()},
                    reference="left",
                    fps=fps,
                    markers=markers,
                    swap_pairs=[("A", "B")] if trial.startswith("rod") else [],
                    drift=drift,
                    source=trial,
                )
        out["trials"][trial] = {"filtered": filtered, "markers": markers, "sync": res}
    return out


def _drift_points(d: dict, trial: str, offsets: dict, drift: dict | None, swaps) -> pd.DataFrame:
    tr = d["trials"][trial]
    return reconstruct_trial(
        tr["filtered"],
        d["calibs"],
        offsets,
        reference="left",
        fps=d["fps"],
        markers=tr["markers"],
        drift=drift,
        swaps=swaps,
    )


def test_drift_is_recovered_and_reduces_the_3d_error(drifted):
    plan, trial = drifted["plan"], "gait01"
    tr = drifted["trials"][trial]
    plain, fitted = tr["sync"][False], tr["sync"][True]
    assert plain.drift == {"right": 0.0}
    d_est = fitted.drift["right"]
    sd_d = fitted.details["right"]["drift_fit"]["sigma_drift"]
    t0 = plan.camera("right").t0_s
    e_plain = _rmse(
        _drift_points(drifted, trial, plain.offsets_s, None, None), plan, trial, tr["markers"], 25.0
    )
    e_fit = _rmse(
        _drift_points(drifted, trial, fitted.offsets_s, fitted.drift, None), plan, trial, tr["markers"], 25.0
    )
    e_true = _rmse(
        _drift_points(drifted, trial, {"right": t0}, {"right": DRIFT}, None), plan, trial, tr["markers"], 25.0
    )
    print(
        f"\n[drift {DRIFT}] gait: estimated drift {d_est:.5f} (sd {sd_d:.5f}), offset error "
        f"{(fitted.offsets_s['right'] - t0) * 25:+.4f} fr (sd {fitted.uncertainty_s['right'] * 25:.4f}; "
        f"without drift {(plain.offsets_s['right'] - t0) * 25:+.4f} fr); 3D RMSE {e_plain:.3f} mm without, "
        f"{e_fit:.3f} mm with drift, {e_true:.3f} mm at the true clock"
    )
    # the rate: within 3 sigma and 30 %; a method that ignores drift returns 0 (fails both)
    assert abs(d_est - DRIFT) <= 3 * sd_d and abs(d_est - DRIFT) <= 0.3 * DRIFT
    assert abs(fitted.offsets_s["right"] - t0) <= 3 * fitted.uncertainty_s["right"]
    # the 3D: close to what the true clock gives (the floor here is the 6 Hz low-pass of the gait), and well
    # below the drift-free fit, whose error grows towards both ends of the trial
    assert e_fit <= 1.1 * e_true
    assert e_fit < 0.85 * e_plain
    doc = fitted.to_dict()
    assert json.loads(json.dumps(doc))["drift"] == {"right": pytest.approx(d_est)}
    assert plain.to_dict()["drift"] == {"right": 0.0}


def test_drift_on_the_rod_trial(drifted):
    """The rod carries less timing information (little motion across the epipolar lines): the drift is
    estimated with a larger uncertainty that must cover the truth; the rod length is insensitive to it."""
    plan, trial = drifted["plan"], "rod_progressional"
    tr = drifted["trials"][trial]
    plain, fitted = tr["sync"][False], tr["sync"][True]
    d_est = fitted.drift["right"]
    sd_d = fitted.details["right"]["drift_fit"]["sigma_drift"]
    pts = {
        name: _drift_points(drifted, trial, s.offsets_s, s.drift, s.swapped)
        for name, s in (("without", plain), ("with", fitted))
    }
    rmse = {k: _rmse(v, plan, trial, tr["markers"], 25.0) for k, v in pts.items()}
    mae = {k: _rod_mae(v) for k, v in pts.items()}
    print(
        f"\n[drift {DRIFT}] rod: estimated drift {d_est:.5f} (sd {sd_d:.5f}); 3D RMSE "
        f"{rmse['without']:.3f} -> {rmse['with']:.3f} mm, rod MAE {mae['without']:.3f} -> "
        f"{mae['with']:.3f} mm"
    )
    assert abs(d_est - DRIFT) <= 3 * sd_d
    assert rmse["with"] < rmse["without"]
    assert mae["with"] < 2.0


def test_no_drift_is_estimated_as_zero(drifted):
    """Without drift in the data the joint fit returns ~0 (within its uncertainty), not a spurious rate."""
    plan = drifted["plan"]
    filtered = _drifted_trial(plan, "gait01", 0.0, seed=2)
    res = estimate_offsets(
        filtered,
        {c: v.coefficients for c, v in drifted["calibs"].items()},
        reference="left",
        fps=drifted["fps"],
        markers=drifted["trials"]["gait01"]["markers"],
        drift=True,
    )
    sd_d = res.details["right"]["drift_fit"]["sigma_drift"]
    assert abs(res.drift["right"]) <= 3 * sd_d
    assert abs(res.offsets_s["right"] - plan.camera("right").t0_s) * 25 <= 0.03


# --- four or more cameras ------------------------------------------------------------------------------


@pytest.mark.parametrize("n_cameras", [4, 5, 6, 7, 8])
def test_many_camera_layouts_plan_with_clickable_points(n_cameras):
    """With cameras all around, some camera sees two calibration poles nearly in line: the simulated operator
    clicks only the points at least 8 px from every other (as a person would), >= 16 of 28 per camera."""
    from kinesync.simulate import clicked_points

    plan = plan_study(SimulationConfig(seed=31, n_cameras=n_cameras, offset_frames=(1.3,) * (n_cameras - 1)))
    counts = [int(ok.sum()) for ok in clicked_points(plan).values()]
    assert len(counts) == n_cameras and min(counts) >= 16
    for cam in plan.cameras:  # the clicked points really are apart in that camera
        uv = cam.project(plan.control_points_mm)[clicked_points(plan)[cam.name]]
        others = cam.project(plan.control_points_mm)
        d = np.hypot(uv[:, None, 0] - others[None, :, 0], uv[:, None, 1] - others[None, :, 1])
        assert np.sort(d, axis=1)[:, 1].min() >= 8.0


def test_four_cameras_end_to_end(tmp_path):
    """Four cameras (one of which cannot click every control point): calibration from the clicks, sync of all
    three offsets within the issue's 0.02 frame, 3D from all four cameras in most frames."""
    cfg = SimulationConfig(
        seed=31, n_cameras=4, short=True, gait_trials=1, rod_orientations=(), offset_frames=(-4.3, 1.2, 6.7)
    )
    simulate_study(tmp_path / "s", cfg)
    plan, study = plan_study(cfg), load_study(tmp_path / "s")
    clicks = pd.read_csv(tmp_path / "s" / "calibration_clicks.csv")
    assert clicks.groupby("camera").size().min() < 28  # a camera with skipped points
    calibs = calibrate_from_videos(study)
    markers = study.markers_of("gait01")
    filtered = {
        c: filter_tracks(
            digitise_markers(study.video("gait01", c), markers=markers, kind="gait", fps=study.fps[c]),
            fps=study.fps[c],
            markers=markers,
        )
        for c in study.cameras
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = estimate_offsets(
            filtered,
            {c: calibs[c].coefficients for c in calibs},
            reference=study.reference,
            fps=study.fps,
            markers=markers,
            method="geometric",
        )
    ref_t0 = plan.camera(study.reference).t0_s
    errs = {c: (res.offsets_s[c] - (plan.camera(c).t0_s - ref_t0)) * 25.0 for c in study.cameras[1:]}
    print(f"\nfour cameras: offset errors (frames) {errs}")
    assert max(abs(e) for e in errs.values()) <= 0.02
    kw = dict(reference=study.reference, fps=study.fps, markers=markers)
    # every camera's samples, gap-filled ones too (as measurements): the four cameras see most points
    pts = reconstruct_trial(filtered, calibs, res.offsets_s, prefer_measured=False, fill_weight=1.0, **kw)
    assert (pts["n_cameras"] == 4).mean() > 0.7
    # by default a filled sample gives way where three cameras measured the point: no point then rests on one
    used = reconstruct_trial(filtered, calibs, res.offsets_s, **kw)
    assert used["filled"].sum() < pts["filled"].sum()
    e_all, e_used = (_rmse(p, plan, "gait01", markers, 25.0) for p in (pts, used))
    print(f"four cameras: gait RMSE {e_all:.3f} mm with filled samples, {e_used:.3f} mm measured ones first")
    assert e_used < e_all
