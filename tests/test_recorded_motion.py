"""Simulated studies driven by real recorded gait (``SimulationConfig.gait_trc``) and the pipeline on them.

The recording is HC050A11 (biomechZoo, Vicon Nexus, 100 Hz, a child walking straight; the six right-side
markers RSHO, RASI, RKNE, RANK, RHEE, RTOE; the file's axes: Z up, walking along +Y). It is read from the
shared data folder, never copied into the repository; the tests skip without it.

Ground truth: the TRC samples themselves (converted by hand here: lab X = file Y, Y = file Z, Z = file X),
the C3D's Vicon foot-strike event, and the simulator's truth of the rendered study. Tolerances: the spline
passes through the samples (0.01 mm; a wrong axis or sign is metres off, a time slip of one sample 12 mm);
the pipeline's 3D error must stay within 1.3x the noise floor (true projections + the measured centroid
noise, true cameras, true offset, same filter), as for the model walk in test_reconstruct.py.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from realdata import REALDATA

from kinesync import dlt
from kinesync.errors import ConfigError
from kinesync.export import read_trc
from kinesync.sim.motion import GAIT_MARKERS, sagittal_angles
from kinesync.sim.recorded import lab_rotation
from kinesync.simulate import (
    SimulationConfig,
    frame_times,
    gait_truth,
    joint_angles,
    marker_positions,
    plan_study,
    simulate_study,
    truth_projections,
)

_NAME = "HC050A11_right6.trc"
TRC = REALDATA / "derived" / _NAME if (REALDATA / "derived" / _NAME).exists() else None
C3D = None if TRC is None else TRC.parents[1] / "biomechzoo" / "HC050A11.c3d"
pytestmark = pytest.mark.skipif(TRC is None, reason=f"real gait file {_NAME} not available")

FILTER = {"method": "dft", "cutoff_hz": 6.0, "upsample": 100}
OFFSET_FRAMES = 3.41
TRC_MARKERS = ("RSHO", "RASI", "RKNE", "RANK", "RHEE", "RTOE")
# In the right camera (ahead of the walker at +X, +Z, looking back) the heel marker RHEE (on average 52 mm
# behind, 28 mm below and 43 mm medial of the ankle marker RANK) lies almost on the ankle's line of sight,
# 60-80 mm farther away: their images are 0.6-3.7 px apart (median 2.3 px) in every one of the 41 frames of
# the short trial at 320x240, with markers ~2 px across, so the blobs merge (the model foot keeps them
# >= 4.7 px apart in that camera). The left camera sees them >= 4.9 px apart. The sync and 3D test uses the
# four markers both cameras see apart.
VISIBLE = ("shoulder", "hip", "knee", "toe")


def _cfg(**kw) -> SimulationConfig:
    base = {
        "seed": 11,
        "short": True,
        "gait_trials": 1,
        "rod_orientations": ("vertical",),
        "offset_frames": (OFFSET_FRAMES,),
        "gait_trc": str(TRC),
    }
    return SimulationConfig(**{**base, **kw})


def _file_samples() -> tuple[np.ndarray, np.ndarray]:
    trc = read_trc(TRC)
    return trc.time_s - trc.time_s[0], trc.xyz[:, [trc.markers.index(m) for m in TRC_MARKERS]]


# ------------------------------------------------------------------------------------------ plan and truth


def test_axes_and_placement_follow_the_recording():
    plan = plan_study(_cfg())
    motion = plan.trial("gait01").motion
    t_file, xyz = _file_samples()
    by_hand = xyz[..., [1, 2, 0]]  # lab X = file +Y (walking), Y = file +Z (up), Z = file +X (right-handed)
    pos = marker_positions(plan, "gait01", t_file + motion.time_shift_s)
    shift = (pos - by_hand).reshape(-1, 3)
    print(f"\naxes {motion.to_json()['lab_axes_from_file']}, shift {np.round(shift.mean(0), 3)} mm")
    # a pure translation of the samples (spline through the samples), the floor height kept
    assert np.abs(shift - shift.mean(0)).max() < 0.01
    assert abs(shift[:, 1]).max() < 1e-9
    assert np.linalg.det(motion.rotation) == pytest.approx(1.0)
    # Y up: shoulder highest, a foot marker lowest, at every sample; the floor as recorded (heel ~5 mm)
    assert np.all(np.argmax(pos[:, :, 1], axis=1) == 0)
    assert np.all(np.isin(np.argmin(pos[:, :, 1], axis=1), [4, 5]))
    assert pos[:, 4:6, 1].min() == pytest.approx(xyz[:, 4:6, 2].min(), abs=1e-6)
    # walking +X at ~1.2 m/s (a wrong walking axis gives < 0.1 m/s, a wrong sign -1.2 m/s)
    hip = pos[:, GAIT_MARKERS.index("hip")]
    speed = np.polyfit(t_file, hip[:, 0], 1)[0]
    print(f"hip speed {speed:.1f} mm/s, lateral drift {np.ptp(hip[:, 2]):.1f} mm")
    assert 1100.0 < speed < 1400.0
    # right-side markers on the camera side (+Z), hip centred like the model's (160 mm)
    assert pos[:, :, 2].min() > 0.0
    assert hip[:, 2].mean() == pytest.approx(160.0, abs=1e-6)
    # centred in the volume: the hip at X = 0 at the centre of the full-length window, like the model walk
    full = plan_study(dataclasses.replace(plan.config, short=False))
    first = min(0.0, min(c.t0_s for c in plan.cameras))
    t_centre = 0.5 * (first + full.trial("gait01").window_s[1])
    assert motion.t_centre_s == pytest.approx(t_centre)
    assert abs(marker_positions(plan, "gait01", [t_centre])[0, 1, 0]) < 0.01
    # the recording (3.08 s) is the full window: every camera's exposures fall inside it
    assert full.trial("gait01").window_s[1] - full.trial("gait01").window_s[0] > 2.8
    with pytest.raises(ValueError, match="leave the recording"):
        marker_positions(plan, "gait01", [motion.span_s[1] + 0.01])


@pytest.mark.parametrize(
    "file_from_vicon",
    [
        [[1, 0, 0], [0, 1, 0], [0, 0, 1]],  # as recorded
        [[-1, 0, 0], [0, -1, 0], [0, 0, 1]],  # the same walk in the other direction of the lab
        [[0, 1, 0], [0, 0, 1], [1, 0, 0]],  # Y up, walking along +Z (a rotation: still right-handed)
        [[0, 0, -1], [1, 0, 0], [0, -1, 0]],  # X up, walking along -Z
    ],
)
def test_axis_detection_is_independent_of_the_file_axes(file_from_vicon):
    _, xyz = _file_samples()
    m = np.asarray(file_from_vicon, float)
    assert np.linalg.det(m) == pytest.approx(1.0)
    expected = lab_rotation(xyz)
    other = xyz @ m.T  # the same walk written in other (right-handed) axes
    rot = lab_rotation(other)
    np.testing.assert_allclose(other @ rot.T, xyz @ expected.T, atol=1e-9)
    np.testing.assert_array_equal(expected, [[0, 1, 0], [0, 0, 1], [1, 0, 0]])


@pytest.mark.parametrize("size", [(320, 240), (640, 480)])
@pytest.mark.parametrize("short", [True, False])
def test_geometry_fits_recorded_walk(size, short):
    plan = plan_study(_cfg(width_px=size[0], height_px=size[1], short=short))  # runs _check_geometry
    df = truth_projections(plan, "gait01")
    margin = min(df.u_px.min(), df.v_px.min(), size[0] - df.u_px.max(), size[1] - df.v_px.max())
    print(f"\n{size} short={short}: walker >= {margin:.1f} px inside, f = {plan.cameras[0].K[0, 0]:.0f} px")
    assert margin >= 3.0


def test_gait_truth_and_angles_of_recorded_walk():
    plan = plan_study(_cfg(short=False))
    g = gait_truth(plan, "gait01")
    print(f"\nheel strikes {np.round(g['heel_strikes_s'], 3)} s, stride {g['stride_period_s']:.3f} s")
    assert g["model"] == "recorded" and g["source"] == str(TRC)
    strikes = np.asarray(g["heel_strikes_s"])
    assert len(strikes) == 3 and 0.9 < g["stride_period_s"] < 1.2
    if C3D is not None and C3D.exists():  # Vicon's right foot strike (C3D clock; the TRC starts at frame 199)
        ezc3d = pytest.importorskip("ezc3d")
        c = ezc3d.c3d(str(C3D))
        ev = c["parameters"]["EVENT"]
        times = np.asarray(ev["TIMES"]["value"])[1]
        right = [
            float(t)
            for t, lab, ctx in zip(times, ev["LABELS"]["value"], ev["CONTEXTS"]["value"], strict=False)
            if lab == "Foot Strike" and ctx == "Right"
        ]
        start = (c["header"]["points"]["first_frame"]) / c["header"]["points"]["frame_rate"]
        shift = plan.trial("gait01").motion.time_shift_s
        vicon = np.asarray(right) - start + shift
        nearest = np.min(np.abs(strikes[:, None] - vicon[None]), axis=0)
        print(
            f"Vicon right foot strikes {np.round(vicon, 3)} s, nearest heel minimum {np.round(nearest, 3)} s"
        )
        assert np.all(nearest <= 0.03)
    t = np.linspace(*plan.trial("gait01").window_s, 50)
    ang = joint_angles(plan, "gait01", t)
    ref = sagittal_angles(marker_positions(plan, "gait01", t))
    for j in ("hip", "knee", "ankle"):
        np.testing.assert_allclose(ang[j], ref[j], atol=1e-9)
    assert np.ptp(ang["knee"]) > 40.0  # real knee flexion in swing


def test_recorded_config_round_trip_and_errors(tmp_path):
    cfg = _cfg()
    assert SimulationConfig.from_json(cfg.to_json()) == cfg
    assert "gait_trc" not in SimulationConfig().to_json()  # model studies keep their config.json
    model = plan_study(dataclasses.replace(cfg, gait_trc=None))
    t = np.linspace(*model.trial("rod_vertical").window_s, 20)  # rods do not depend on the gait source
    np.testing.assert_array_equal(
        marker_positions(plan_study(cfg), "rod_vertical", t), marker_positions(model, "rod_vertical", t)
    )
    with pytest.raises(ConfigError, match="not found"):
        plan_study(_cfg(gait_trc=str(tmp_path / "nope.trc")))
    with pytest.raises(ConfigError, match=r"RXXX.*not in the file"):
        plan_study(_cfg(gait_trc_markers=("RSHO", "RASI", "RKNE", "RANK", "RHEE", "RXXX")))
    text = TRC.read_text().splitlines()
    cells = text[10].split("\t")
    cells[5] = ""  # RASI X missing in one sample
    (tmp_path / "gap.trc").write_text("\n".join([*text[:10], "\t".join(cells), *text[11:]]) + "\n")
    with pytest.raises(ConfigError, match=r"gap\.trc: marker RASI is missing in 1 sample"):
        plan_study(_cfg(gait_trc=str(tmp_path / "gap.trc")))


# ------------------------------------------------------------------------------------------------ pipeline


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from kinesync.calibration import calibrate_from_videos
    from kinesync.digitise import digitise_markers
    from kinesync.filtering import filter_tracks
    from kinesync.study import load_study
    from kinesync.sync import estimate_offsets

    root = tmp_path_factory.mktemp("recorded") / "study"
    cfg = _cfg()
    plan = simulate_study(root, cfg)
    study = load_study(root)
    assert (root / "truth" / "gait01" / "gait.json").exists()
    markers = study.markers_of("gait01")
    # min_found_fraction 0: the labelling is judged by the test below, not by the digitiser's own check
    tracks = {
        c: digitise_markers(
            study.video("gait01", c), markers=markers, kind="gait", fps=study.fps[c], min_found_fraction=0.0
        )
        for c in study.cameras
    }
    calibs = calibrate_from_videos(study)
    # sync and 3D on the markers both cameras see apart (see test_digitiser_labels_recorded_gait)
    visible = [m for m in markers if m in VISIBLE]
    tracks_v = {c: df[df.marker.isin(visible)] for c, df in tracks.items()}
    filtered = {c: filter_tracks(tracks_v[c], fps=study.fps[c], markers=visible, **FILTER) for c in tracks}
    sync = estimate_offsets(
        filtered,
        {c: calibs[c].coefficients for c in calibs},
        reference=study.reference,
        fps=study.fps,
        markers=visible,
        method="geometric",
    )
    return {
        "plan": plan,
        "study": study,
        "markers": markers,
        "visible": visible,
        "tracks": tracks,
        "calibs": calibs,
        "filtered": filtered,
        "sync": sync,
    }


def _labelling(tracks: dict, plan, trial: str, markers) -> dict[str, pd.DataFrame]:
    """Per camera and frame: which markers are missing or > 1 px from their own true projection (the
    markers' own rows; a merged pair's midpoint stand-ins count as missing)."""
    truth = truth_projections(plan, trial)
    out = {}
    for cam, df in tracks.items():
        df = df[~df.pair_midpoint]
        t = truth[truth.camera == cam][["frame", "marker", "u_px", "v_px"]]
        j = t.merge(
            df[["frame", "marker", "u_px", "v_px"]], on=["frame", "marker"], how="left", suffixes=("_t", "")
        )
        err = np.hypot(j.u_px - j.u_px_t, j.v_px - j.v_px_t)
        out[cam] = j.assign(ok=err.le(1.0), err_px=err)
    return out


def _report_labelling(lab: dict[str, pd.DataFrame]) -> dict[str, float]:
    fractions = {}
    for cam, j in lab.items():
        per_frame = j.groupby("frame")["ok"].all()
        fractions[cam] = float(per_frame.mean())
        parts = []
        for m, jm in j.groupby("marker", sort=False):
            bad = jm[~jm.ok]
            if len(bad):
                missing = bad.frame[bad.err_px.isna()].tolist()
                wrong = bad.frame[bad.err_px.notna()].tolist()
                parts.append(f"{m}: missing {missing}, > 1 px {wrong}")
        print(f"\n{cam}: {per_frame.mean():.1%} of {len(per_frame)} frames fully labelled within 1 px")
        print("  " + ("\n  ".join(parts) if parts else "no error"))
    return fractions


def test_digitiser_labels_recorded_gait(rendered):
    """What a digitiser can do where two markers' images merge: report them missing, never wrong.

    Every reported row lies within 1 px of its own marker's true projection (a position between the merged
    ankle and heel is 1-1.9 px off, a swapped pair 2-3.7 px). The left camera sees every marker apart
    (>= 4.9 px) and finds all of them in every frame; in the right camera the markers apart (shoulder, hip,
    knee) are found in every frame, the frames before the tracker's start (fewer than six separate blobs)
    included, since they are tracked backwards; the toe in >= 90 % (measured 95 %: two frames lost where
    the lost ankle/heel slots competed for its blob). Heel and ankle are never >= 4 px apart there (0.6-3.7
    px): frames where they are must be found (none in this camera), and they are found only where the
    split of touching markers separates them and the foot geometry tells which is which (measured 8 of 41
    frames, 19.5 %; asserted >= 10 % so that "always missing" fails too).
    """
    lab = _labelling(rendered["tracks"], rendered["plan"], "gait01", rendered["markers"])
    _report_labelling(lab)
    truth = truth_projections(rendered["plan"], "gait01")
    for cam, j in lab.items():
        found = j.err_px.notna()
        wrong = (j.err_px > 1.0).sum()
        frac = j.assign(found=found).groupby("marker")["found"].mean()
        print(f"{cam}: {found.sum()} rows reported, {wrong} > 1 px; found {frac.round(3).to_dict()}")
        assert j.ok[found].mean() >= 0.99 and j.err_px[found].max() < 2.0
        t = truth[truth.camera == cam].pivot(index="frame", columns="marker", values=["u_px", "v_px"])
        sep = np.hypot(t.u_px.ankle - t.u_px.heel, t.v_px.ankle - t.v_px.heel)
        apart = set(sep.index[sep >= 4.0])
        for m in ("ankle", "heel"):
            assert apart <= set(j.frame[found & (j.marker == m)])
        if cam == "left":
            assert sep.min() >= 4.0 and frac.min() >= 0.99
        else:
            assert sep.max() < 4.0
            assert frac[["shoulder", "hip", "knee"]].min() >= 0.99
            assert frac["toe"] >= 0.9
            assert frac[["ankle", "heel"]].min() >= 0.1


def test_digitiser_never_mislabels_the_separated_markers(rendered):
    """Shoulder, hip, knee and toe: where found, always within 1 px of their own true projection."""
    lab = _labelling(rendered["tracks"], rendered["plan"], "gait01", rendered["markers"])
    for cam, j in lab.items():
        v = j[j.marker.isin(VISIBLE)]
        found = v.err_px.notna()
        print(f"\n{cam}: {found.mean():.1%} found, {v.ok[found].mean():.1%} of those within 1 px")
        assert v.ok[found].all()
        assert found.mean() >= 0.85


def _rmse(points: pd.DataFrame, plan, trial: str, fps: float) -> float:
    frames = np.sort(points["frame"].unique())
    truth = marker_positions(plan, trial, frames / fps)  # (T, 6, 3), the trial's marker order
    t_index = np.searchsorted(frames, points["frame"].to_numpy())
    m_index = points["marker"].map({m: i for i, m in enumerate(plan.trial(trial).markers)}).to_numpy()
    diff = points[["x_mm", "y_mm", "z_mm"]].to_numpy() - truth[t_index, m_index]
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def _floor(plan, study, trial: str, markers, sigma_px: float, seed: int, seen: dict | None = None) -> float:
    """benchmarks/run.py's noise floor: true projections + N(0, sigma_px), same filter, true cameras and
    offset; with ``seen`` (camera -> tracks) only at the (frame, marker) rows the digitiser found."""
    from kinesync.filtering import filter_tracks
    from kinesync.reconstruct import reconstruct_trial

    truth = truth_projections(plan, trial)
    rng = np.random.default_rng(seed)
    filtered = {}
    for cm in plan.cameras:
        t = truth[(truth.camera == cm.name) & truth.marker.isin(markers)].copy()
        if seen is not None:
            t = t.merge(seen[cm.name][["frame", "marker"]], on=["frame", "marker"])
        t[["u_px", "v_px"]] += rng.normal(0.0, sigma_px, size=(len(t), 2))
        tracks = t.assign(quality=1.0, area_px=4.0)[
            ["frame", "time_s", "marker", "u_px", "v_px", "quality", "area_px"]
        ]
        filtered[cm.name] = filter_tracks(tracks, fps=cm.fps, markers=markers, **FILTER)
    calibs = {cm.name: dlt.CalibrationResult(coefficients=np.asarray(cm.dlt, float)) for cm in plan.cameras}
    pts = reconstruct_trial(
        filtered,
        calibs,
        {cm.name: cm.t0_s for cm in plan.cameras},
        reference=study.reference,
        fps=study.fps,
        markers=markers,
    )
    return _rmse(pts, plan, trial, study.fps[study.reference])


def test_sync_and_3d_on_recorded_gait(rendered):
    from kinesync.reconstruct import reconstruct_trial

    plan, study, markers = rendered["plan"], rendered["study"], rendered["visible"]
    other = [c for c in study.cameras if c != study.reference][0]
    fps = study.fps[other]
    err_frames = (rendered["sync"].offsets_s[other] - plan.camera(other).t0_s) * fps
    sd_frames = rendered["sync"].uncertainty_s[other] * fps
    pts = reconstruct_trial(
        rendered["filtered"],
        rendered["calibs"],
        rendered["sync"].offsets_s,
        reference=study.reference,
        fps=study.fps,
        markers=markers,
    )
    rmse = _rmse(pts, plan, "gait01", study.fps[study.reference])
    lab = _labelling(rendered["tracks"], plan, "gait01", markers)
    rows = [j[j.ok & j.marker.isin(markers)] for j in lab.values()]  # all found rows are right (test above)
    errs = np.concatenate([r[["u_px", "v_px"]].to_numpy() - r[["u_px_t", "v_px_t"]].to_numpy() for r in rows])
    sigma = float(np.sqrt(np.mean(errs**2)))
    # The floor sees the rows the digitiser found (in the right camera ankle and heel are missing where their
    # images merge), so that both cover the same frames and filter segment ends; the floor
    # over every true row is printed beside it. On this real walk the floor is mostly the 6 Hz low-pass
    # bias of the fast toe swing, not noise.
    seen = {c: df[df.marker.isin(markers)] for c, df in rendered["tracks"].items()}
    floor = float(np.mean([_floor(plan, study, "gait01", markers, sigma, s, seen) for s in range(3)]))
    floor_all = float(np.mean([_floor(plan, study, "gait01", markers, sigma, s) for s in range(3)]))
    per_marker = {m: round(_rmse(pts[pts.marker == m], plan, "gait01", 25.0), 2) for m in markers}
    print(
        f"\nsync error {err_frames:+.4f} frame (sd {sd_frames:.4f}); 3D RMSE {rmse:.3f} mm {per_marker}, "
        f"noise floor {floor:.3f} mm (every true row: {floor_all:.3f} mm; centroid noise {sigma:.3f} px), "
        f"ratio {rmse / floor:.2f}"
    )
    assert abs(err_frames) <= 0.02
    assert rmse <= 1.3 * floor
    assert len(pts) >= 0.9 * len(markers) * len(pts["frame"].unique())


def test_three_cameras_at_320_where_ankle_and_heel_merge_in_one_camera(tmp_path):
    """The recorded walk, 3 cameras at 320x240 (full trial): in the outer camera the ankle and heel images
    merge for long stretches. Before the two were told apart (kinesync.deblend) they were reported missing
    wherever merged, the heel had no stretch of 10 frames there and was left out of that camera
    (``missing_ok``); now every camera keeps every marker. Measured: ankle and heel found in cam3 in 34 and
    34 of 77 frames (before 13 and 6), median distance to the nearest true foot marker 0.03 px (95 % 0.23);
    sync errors -0.0028 and -0.0028 frame (before -0.0020 and +0.0090), 3D RMSE per marker 0.25-2.8 mm
    (before 0.36-3.3). Since the tracking windows take elongated blobs (axis ratio down to 0.25, for
    motion-blur streaks, 2026-12-21), the merged pair at heel strike (axis ratio 0.39) is no longer left to
    a full-frame search that cuts it in two: 30 and 30 of 77 frames (the limit here was 0.4 of the frames,
    31 of 77, and is now 0.35), median 0.029 px (95 % 0.28), sync errors +0.0005 and -0.0023 frame, 3D
    RMSE per marker 0.17-2.9 mm."""
    from kinesync.calibration import calibrate_from_videos
    from kinesync.digitise import digitise_markers
    from kinesync.filtering import filter_tracks
    from kinesync.reconstruct import reconstruct_trial
    from kinesync.study import load_study
    from kinesync.sync import estimate_offsets
    from kinesync.workflow import FOOT_MARKERS

    cfg = _cfg(n_cameras=3, short=False, rod_orientations=(), offset_frames=(3.71, -2.33))
    simulate_study(tmp_path / "s", cfg)
    plan, study = plan_study(cfg), load_study(tmp_path / "s")
    calibs = calibrate_from_videos(study)
    markers = study.markers_of("gait01")
    tracks = {
        c: digitise_markers(study.video("gait01", c), markers=markers, kind="gait", fps=study.fps[c])
        for c in study.cameras
    }
    truth = truth_projections(cfg, "gait01")
    foot = list(FOOT_MARKERS)
    for c in study.cameras:
        t = truth[truth.camera == c].pivot(index="frame", columns="marker", values=["u_px", "v_px"])
        rows = tracks[c][tracks[c].marker.isin(foot) & ~tracks[c].pair_midpoint]  # own rows
        tu = t["u_px"][foot].loc[rows.frame].to_numpy()  # (K, 3) true foot markers in each row's frame
        tv = t["v_px"][foot].loc[rows.frame].to_numpy()
        # distance to the nearest true foot marker (a frontal view permutes the foot labels; sync and
        # reconstruction resolve them per frame)
        near = np.hypot(tu - rows.u_px.to_numpy()[:, None], tv - rows.v_px.to_numpy()[:, None]).min(axis=1)
        found = {m: int((rows.marker == m).sum()) for m in foot}
        print(
            f"\n{c}: {len(t)} frames, foot found {found}, distance to the nearest true foot marker median "
            f"{np.median(near):.3f}, 95 % {np.quantile(near, 0.95):.3f} px"
        )
        assert min(found.values()) >= 0.35 * len(t)
        assert np.median(near) < 0.1 and np.quantile(near, 0.95) < 0.3
    filtered = {
        c: filter_tracks(tracks[c], fps=study.fps[c], markers=markers, **FILTER) for c in study.cameras
    }
    assert all(set(f.marker) == set(markers) for f in filtered.values())  # no camera leaves a marker out
    groups = [list(FOOT_MARKERS)]
    sync = estimate_offsets(
        filtered,
        {c: calibs[c].coefficients for c in calibs},
        reference=study.reference,
        fps=study.fps,
        markers=markers,
        label_groups=groups,
    )
    for c in study.cameras[1:]:
        err = (sync.offsets_s[c] - plan.camera(c).t0_s) * study.fps[c]
        print(f"{c}: sync error {err:+.4f} frame (sd {sync.uncertainty_s[c] * study.fps[c]:.4f})")
        assert abs(err) <= 0.02
    pts = reconstruct_trial(
        filtered,
        calibs,
        sync.offsets_s,
        reference=study.reference,
        fps=study.fps,
        markers=markers,
        swaps=sync.swapped,
        label_groups=groups,
    )
    assert set(pts.marker) == set(markers)
    per_marker = {m: round(_rmse(pts[pts.marker == m], plan, "gait01", 25.0), 2) for m in markers}
    print(f"3D RMSE per marker (mm): {per_marker}")
    assert max(per_marker[m] for m in ("shoulder", "hip", "knee")) < 1.0
    assert max(per_marker[m] for m in FOOT_MARKERS) < 5.0


def test_cli_takes_the_trc_marker_names(tmp_path):
    """``--gait-trc-markers`` names the six markers of a TRC that does not use Plug-in Gait names (the
    OpenSim Rajagopal walk); without it the simulator says which markers the file lacks."""
    from kinesync.sim.recorded import load_recorded_walk
    from kinesync.simulate import main

    trc = REALDATA / "opensim_models" / "Rajagopal_motion_capture_walk.trc"
    if not trc.exists():
        pytest.skip(f"{trc} not available")
    args = [str(tmp_path / "s"), "--short", "--gait-trials", "1", "--rods", "--gait-trc", str(trc)]
    assert main(args) == 2
    assert not (tmp_path / "s").exists()
    names = ["R.Shoulder", "R.ASIS", "R.Knee", "R.Ankle", "R.Heel", "R.Toe"]
    assert main([*args, "--gait-trc-markers", *names]) == 0
    doc = json.loads((tmp_path / "s" / "truth" / "config.json").read_text())
    assert doc["gait_trc_markers"] == names
    plan = plan_study(SimulationConfig.from_json(doc))
    ankle, heel = GAIT_MARKERS.index("ankle"), GAIT_MARKERS.index("heel")
    rec = load_recorded_walk(trc, markers=tuple(names)).positions_mm  # (T, 6, 3) mm
    # the simulated heel-ankle distance is the recording's (a rigid placement keeps every distance)
    pos = marker_positions(plan, "gait01", frame_times(plan, "gait01", plan.cameras[0].name))
    sim_mm = np.linalg.norm(pos[:, heel] - pos[:, ankle], axis=1)
    rec_mm = np.linalg.norm(rec[:, heel] - rec[:, ankle], axis=1)
    assert rec_mm.min() - 0.5 < sim_mm.min() and sim_mm.max() < rec_mm.max() + 0.5
