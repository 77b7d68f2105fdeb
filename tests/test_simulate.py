"""Tests of kinesync.simulate: the simulator's truth must be exactly what its files show.

Tolerances are chosen so that a wrong convention fails: a half-pixel centre shift gives centroid errors of
~0.7 px (limit 0.05-0.1 px); an angle defined on the wrong vectors differs by degrees (limit 0.01 deg); a
clock that uses k / fps without t0 is off by 0.29 s (limit 1e-12 s).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml

from kinesync.errors import ConfigError
from kinesync.simulate import (
    SimulationConfig,
    background_image,
    frame_times,
    gait_truth,
    joint_angles,
    main,
    marker_positions,
    plan_study,
    project,
    simulate_study,
    truth_projections,
)

# a small but complete study: every trial kind, short windows
SMALL = SimulationConfig(name="small", short=True, gait_trials=1, rod_orientations=("vertical", "lateral"))


@pytest.fixture(scope="module")
def small_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sim") / "small"
    simulate_study(root, SMALL)
    return root


@pytest.fixture(scope="module")
def clean_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """No pixel noise: isolates the rendering + quantisation + JPEG error."""
    root = tmp_path_factory.mktemp("sim") / "clean"
    simulate_study(root, dataclasses.replace(SMALL, noise_sigma=0.0, rod_orientations=("progressional",)))
    return root


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _read_gray_frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[..., 0].astype(float))
    cap.release()
    return frames


# ----------------------------------------------------------------------------------------------- determinism


def test_same_seed_same_bytes_other_seed_differs(small_study: Path, tmp_path: Path) -> None:
    # a second run with one trial fewer: every file it shares with the fixture study must be byte-identical
    # (a trial's files depend only on the seed and that trial), the trial list and config.json aside
    simulate_study(tmp_path / "small", dataclasses.replace(SMALL, rod_orientations=("vertical",)))
    a, ref = _digests(tmp_path / "small"), _digests(small_study)
    shared = set(a) - {"trials.tsv", "truth/config.json"}
    assert len(shared) >= 18 and shared <= set(ref)
    assert {k: a[k] for k in shared} == {k: ref[k] for k in shared}
    other = tmp_path / "other"
    simulate_study(other, dataclasses.replace(SMALL, seed=7, rod_orientations=()))
    b = _digests(other)
    for key in ("raw/gait01/left.avi", "raw/calib/right.avi", "truth/gait01/projections.parquet"):
        assert b[key] != ref[key]
    assert not list(tmp_path.glob(".*"))  # no temporary folder left behind


# -------------------------------------------------------------------------------------------------- geometry


def test_projection_matrix_matches_dlt_and_truth(small_study: Path) -> None:
    cams = json.loads((small_study / "truth" / "cameras.json").read_text())["cameras"]
    assert [c["name"] for c in cams] == ["left", "right"]
    for trial in ("calib", "gait01", "rod_lateral"):
        df = pd.read_parquet(small_study / "truth" / trial / "projections.parquet")
        for cam in cams:
            p = np.asarray(cam["P"])
            k, r, t = (np.asarray(cam[x]) for x in ("K", "R", "t"))
            np.testing.assert_allclose(p, k @ np.column_stack([r, t]), rtol=1e-12)
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(r) == pytest.approx(1.0)
            lvec = np.asarray(cam["dlt"])
            np.testing.assert_allclose(lvec, (p / p[2, 3]).ravel()[:11], rtol=1e-12)
            d = df[df["camera"] == cam["name"]]
            xyz = d[["x_mm", "y_mm", "z_mm"]].to_numpy()
            den = xyz @ lvec[8:11] + 1.0
            u = (xyz @ lvec[0:3] + lvec[3]) / den
            v = (xyz @ lvec[4:7] + lvec[7]) / den
            # the truth pixels are the DLT of the truth 3D (k1 = 0): any pixel-convention slip fails this
            np.testing.assert_allclose(d["u_px"], u, atol=1e-9)
            np.testing.assert_allclose(d["v_px"], v, atol=1e-9)
            np.testing.assert_allclose(project(p, xyz), d[["u_px", "v_px"]].to_numpy(), atol=1e-9)


def test_scene_layout_meets_the_specification() -> None:
    for cfg in (SimulationConfig(), SimulationConfig(n_cameras=3, offset_frames=(7.37, -3.62))):
        plan = plan_study(cfg)
        cp = plan.control_points_mm
        assert len(cp) >= 24
        s = np.linalg.svd(cp - cp.mean(axis=0), compute_uv=False)
        assert s[-1] / s[0] > 0.1  # genuinely 3D, not nearly planar
        ext = np.ptp(cp, axis=0)
        assert 900 <= ext[0] <= 1200 and 1800 <= ext[1] <= 2050 and 500 <= ext[2] <= 1100
        for cam in plan.cameras:
            uv = cam.project(cp)
            d = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + np.eye(len(cp)) * 1e9
            assert d.min() >= 8.0
            assert 4000 <= np.linalg.norm(cam.centre_mm - np.array([0, 1000, 0])) <= 5000
            assert cam.centre_mm[2] > 0  # on the walker's right
            assert cam.optical_axis[1] < 0  # looking slightly down
        axes = [c.optical_axis for c in plan.cameras]
        for a, b in zip(axes[:-1], axes[1:], strict=True):
            assert 40 <= np.degrees(np.arccos(a @ b)) <= 70
        heights = [c.centre_mm[1] for c in plan.cameras]
        assert len(set(np.round(heights))) == len(heights)


def test_everything_stays_inside_every_image() -> None:
    plan = plan_study(SimulationConfig())
    for trial in plan.trials:
        df = truth_projections(plan, trial.name)
        assert df["u_px"].between(2.5, 316.5).all() and df["v_px"].between(2.5, 236.5).all()


def test_640x480_has_the_same_field_of_view() -> None:
    small, big = plan_study(SimulationConfig()), plan_study(SimulationConfig(width_px=640, height_px=480))
    for a, b in zip(small.cameras, big.cameras, strict=True):
        assert b.K[0, 0] == pytest.approx(2 * a.K[0, 0])
        np.testing.assert_allclose(b.R, a.R)
        x = marker_positions(small, "gait01", np.linspace(0.5, 2.0, 7)).reshape(-1, 3)
        # same ray -> same position relative to the image centre, scaled by 2 (pixel centres at integers)
        np.testing.assert_allclose(
            b.project(x) - [319.5, 239.5], 2 * (a.project(x) - [159.5, 119.5]), atol=1e-9
        )


def test_radial_distortion_is_applied_to_the_truth() -> None:
    plan = plan_study(SimulationConfig(k1=-0.05))
    cam = plan.cameras[1]
    x = marker_positions(plan, "rod_progressional", np.linspace(0.3, 2.6, 50)).reshape(-1, 3)
    ideal = project(cam.P, x)
    c, f = cam.K[:2, 2], cam.K[0, 0]
    r2 = np.sum(((ideal - c) / f) ** 2, axis=1, keepdims=True)
    np.testing.assert_allclose(cam.project(x), c + (ideal - c) * (1 - 0.05 * r2), atol=1e-9)
    assert np.abs(cam.project(x) - ideal).max() > 0.5  # barrel distortion is visible at the image edges
    df = truth_projections(plan, "calib")
    assert df["marker"].iloc[0] == "cp01" and df["marker"].nunique() == len(plan.control_points)


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ConfigError, match="offset_frames"):
        plan_study(SimulationConfig(n_cameras=3))
    with pytest.raises(ConfigError, match="heights"):
        plan_study(SimulationConfig(camera_heights_mm=(1300.0, 1300.0)))
    with pytest.raises(ConfigError, match="orientation"):
        plan_study(SimulationConfig(rod_orientations=("diagonal",)))


# ------------------------------------------------------------------------------------------------- rendering


def _centroid_errors(root: Path, trial: str, *, min_gap_px: float = 6.0, half: int = 2) -> np.ndarray:
    """Distance between the background-subtracted intensity centroid and the truth, for isolated markers."""
    cfg = SimulationConfig.from_json(json.loads((root / "truth" / "config.json").read_text()))
    plan = plan_study(cfg)
    truth = pd.read_parquet(root / "truth" / trial / "projections.parquet")
    errors = []
    for cam in plan.camera_names:
        bg = background_image(plan, cam).astype(float)
        frames = _read_gray_frames(root / "raw" / trial / f"{cam}.avi")
        d = truth[truth["camera"] == cam]
        assert len(frames) == d["frame"].max() + 1
        for k, img in enumerate(frames):
            uv = d.loc[d["frame"] == k, ["u_px", "v_px"]].to_numpy()
            gap = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + np.eye(len(uv)) * 1e9
            for (u, v), g in zip(uv, gap.min(axis=1), strict=True):
                if g < min_gap_px:
                    continue
                c, r = int(round(u)), int(round(v))
                w = (
                    img[r - half : r + half + 1, c - half : c + half + 1]
                    - bg[r - half : r + half + 1, c - half : c + half + 1]
                )
                yy, xx = np.mgrid[r - half : r + half + 1, c - half : c + half + 1]
                errors.append(np.hypot((w * xx).sum() / w.sum() - u, (w * yy).sum() / w.sum() - v))
    return np.asarray(errors)


def test_rendered_centroids_match_truth_without_noise(clean_study: Path) -> None:
    # rendering + 8-bit + JPEG q95 only; a 0.5 px convention slip would give ~0.7 px
    for trial in ("calib", "rod_progressional", "gait01"):
        err = _centroid_errors(clean_study, trial)
        assert len(err) > 50
        assert np.median(err) < 0.05, trial
        assert np.percentile(err, 95) < 0.15, trial


def test_rendered_centroids_match_truth_with_noise(small_study: Path) -> None:
    err = np.concatenate([_centroid_errors(small_study, t) for t in ("calib", "rod_vertical", "rod_lateral")])
    assert np.median(err) < 0.1


def test_videos_have_the_planned_frames_and_rates(small_study: Path) -> None:
    plan = plan_study(SMALL)
    for trial in plan.trials:
        for i, cam in enumerate(plan.cameras):
            cap = cv2.VideoCapture(str(small_study / "raw" / trial.name / f"{cam.name}.avi"))
            assert cap.isOpened()
            assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == trial.n_frames[i]
            assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(cam.fps)
            ok, frame = cap.read()
            assert ok and frame.shape[:2] == (240, 320)
            assert np.array_equal(frame[..., 0], frame[..., 2])  # grey content
            cap.release()
        assert trial.kind == "calibration" or min(trial.n_frames) >= 40


def test_background_and_noise_levels(clean_study: Path, small_study: Path) -> None:
    plan = plan_study(
        SimulationConfig.from_json(json.loads((small_study / "truth" / "config.json").read_text()))
    )
    bg = background_image(plan, "left").astype(float)
    assert 30 < bg.mean() < 110 and bg.std() > 3  # mid-dark, textured
    noisy = _read_gray_frames(small_study / "raw" / "calib" / "left.avi")
    clean = _read_gray_frames(clean_study / "raw" / "calib" / "left.avi")
    resid = noisy[0] - clean[0]
    assert 1.2 < resid[20:-20, 20:-20].std() < 2.5  # sigma 1.8 grey levels after JPEG


# ------------------------------------------------------------------------------------------------------ gait


def _angles_from_markers(pos: np.ndarray) -> dict[str, np.ndarray]:
    """Independent implementation of the angle definitions of the task (sagittal plane X-Y)."""
    p = pos[..., :2]
    shoulder, hip, knee, ankle, heel, toe = (p[:, i] for i in range(6))

    def ang(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # unsigned angle between vectors, deg
        cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        return np.degrees(np.arccos(np.clip(cos, -1, 1)))

    trunk, thigh, shank, foot = hip - shoulder, knee - hip, ankle - knee, toe - heel
    # flexion positive: knee in front of the trunk line / ankle behind the thigh line (walking towards +X)
    hip_sign = np.sign(trunk[:, 0] * thigh[:, 1] - trunk[:, 1] * thigh[:, 0])
    knee_sign = np.sign(shank[:, 0] * thigh[:, 1] - shank[:, 1] * thigh[:, 0])
    return {
        "hip": hip_sign * ang(trunk, thigh),
        "knee": knee_sign * ang(thigh, shank),
        "ankle": ang(shank, foot) - 90,
    }


def test_gait_angles_from_markers_equal_the_model_curves() -> None:
    plan = plan_study(SimulationConfig())
    for trial in ("gait01", "gait02"):
        t = np.linspace(*plan.trial(trial).window_s, 400)
        model = joint_angles(plan, trial, t)
        measured = _angles_from_markers(marker_positions(plan, trial, t))
        for joint in ("hip", "knee", "ankle"):
            np.testing.assert_allclose(measured[joint], model[joint], atol=0.01)


def test_gait_curves_are_normative_and_events_known() -> None:
    plan = plan_study(SimulationConfig())
    g = gait_truth(plan, "gait01")
    period = g["stride_period_s"]
    assert 0.95 < period < 1.25 and 1080 < g["speed_mm_s"] < 1320
    assert g["full_strides_common"] >= 2
    hs = np.asarray(g["heel_strikes_common_s"])
    lo, hi = plan.trial("gait01").window_s
    assert hs.min() >= lo and hs.max() <= hi and np.allclose(np.diff(hs), period)
    phase = np.linspace(0, 1, 201)
    a = joint_angles(plan, "gait01", hs[0] + phase * period)
    assert a["knee"][0] == pytest.approx(5, abs=2) and 15 <= a["knee"][phase <= 0.25].max() <= 22
    assert 60 <= a["knee"].max() <= 66 and 0.65 < phase[a["knee"].argmax()] < 0.8
    assert a["hip"][0] == pytest.approx(30, abs=3) and -12 <= a["hip"].min() <= -8
    assert 0.4 < phase[a["hip"].argmin()] < 0.6
    assert -8 <= a["ankle"][phase < 0.15].min() <= -3 and 8 <= a["ankle"][phase < 0.55].max() <= 12
    assert -20 <= a["ankle"].min() <= -15 and 0.58 < phase[a["ankle"].argmin()] < 0.7
    # speed from the hip over two whole strides; pelvic bob 2-4 cm; stance foot near the floor
    t = hs[0] + np.linspace(0, 2 * period, 401)
    pos = marker_positions(plan, "gait01", t)
    speed = (pos[-1, 1, 0] - pos[0, 1, 0]) / (t[-1] - t[0])
    assert speed == pytest.approx(g["speed_mm_s"], rel=1e-9) and speed == pytest.approx(1200, rel=0.1)
    assert 20 <= np.ptp(pos[:, 1, 1]) <= 40
    stance = ((t - hs[0]) / period % 1) < 0.55
    assert 0 < pos[stance, 4:6, 1].min() and pos[stance, 4:6, 1].min(axis=1).max() < 60
    seg = np.linalg.norm(
        np.diff(pos[:, [0, 1, 2, 3]], axis=1), axis=-1
    )  # shoulder-hip, hip-knee, knee-ankle (3D)
    assert np.allclose(np.ptp(np.linalg.norm(np.diff(pos[:, :4, :2], axis=1), axis=-1), axis=0), 0, atol=1e-9)
    assert 400 <= np.median(seg[:, 1]) <= 440 and 400 <= np.median(seg[:, 2]) <= 440
    assert 180 <= np.linalg.norm(pos[0, 5, :2] - pos[0, 4, :2]) <= 220


# ------------------------------------------------------------------------------------------------------- rods


def test_rod_length_is_exact_and_motion_plausible() -> None:
    plan = plan_study(SimulationConfig())
    axes = {"vertical": (1, -1.0), "progressional": (0, 1.0), "lateral": (2, 1.0)}  # B - A nominal direction
    for orientation, (axis, sign) in axes.items():
        trial = f"rod_{orientation}"
        t = np.linspace(-1.0, 4.0, 2001)
        pos = marker_positions(plan, trial, t)
        length = np.linalg.norm(pos[:, 1] - pos[:, 0], axis=-1)
        assert np.abs(length - 900.0).max() < 1e-9
        direction = (pos[:, 1] - pos[:, 0]) / 900.0
        tilt = np.degrees(np.arccos(sign * direction[:, axis]))
        assert tilt.max() < 6 and tilt.max() > 0.5  # wobbles a few degrees
        centre = pos.mean(axis=1)
        speed = np.polyfit(t, centre[:, 0], 1)[0]
        assert 850 < speed < 1150
        assert 20 <= np.ptp(centre[:, 1]) <= 40  # bobbing 2-4 cm
        # documented image order of the ends (the digitiser labels rods by it): A has the smaller v / u
        df = truth_projections(plan, trial).pivot_table(
            index=["camera", "frame"], columns="marker", values=["u_px", "v_px"]
        )
        if orientation != "lateral":  # lateral: no image order holds in both cameras (see RodParams)
            coord = "u_px" if orientation == "progressional" else "v_px"
            assert (df[(coord, "A")] < df[(coord, "B")]).all()


# ------------------------------------------------------------------------------------------------------ clock


def test_frame_k_shows_the_scene_at_t0_plus_k_over_fps() -> None:
    plan = plan_study(SimulationConfig(fps=(25.0, 30.0), offset_frames=(-4.6,)))
    right = plan.camera("right")
    assert right.t0_s == pytest.approx(-4.6 / 30.0) and plan.camera("left").t0_s == 0.0
    df = truth_projections(plan, "gait01")
    d = df[df["camera"] == "right"]
    np.testing.assert_allclose(d["time_ref_s"], right.t0_s + d["frame"] / 30.0, atol=1e-12)
    np.testing.assert_allclose(d["time_s"], d["frame"] / 30.0, atol=1e-12)
    knee = d[d["marker"] == "knee"].sort_values("frame")
    xyz = marker_positions(plan, "gait01", knee["time_ref_s"].to_numpy())[:, 2]
    np.testing.assert_allclose(knee[["x_mm", "y_mm", "z_mm"]].to_numpy(), xyz, atol=1e-9)
    # every camera covers the common window
    lo, hi = plan.trial("gait01").window_s
    for cam in plan.camera_names:
        times = frame_times(plan, "gait01", cam)
        assert times[0] <= lo + 1e-12 and times[-1] >= hi - 1 / 25.0


def test_default_clock_offset(small_study: Path) -> None:
    cams = json.loads((small_study / "truth" / "cameras.json").read_text())["cameras"]
    assert cams[0]["t0_s"] == 0.0 and cams[1]["t0_s"] == pytest.approx(7.37 / 25.0)
    assert cams[1]["offset_frames"] == pytest.approx(7.37)


# ------------------------------------------------------------------------------------------------ study files


def test_study_files(small_study: Path) -> None:
    doc = yaml.safe_load((small_study / "study.yaml").read_text())
    assert doc["name"] == "small" and doc["cameras"] == ["left", "right"] and doc["fps"] == 25
    assert doc["calibration"] == {
        "trial": "calib",
        "control_points": "control_points.csv",
        "clicks": "calibration_clicks.csv",
    }
    assert doc["markers"] == ["shoulder", "hip", "knee", "ankle", "heel", "toe"]
    assert doc["rod"]["length_mm"] == 900
    trials = pd.read_csv(small_study / "trials.tsv", sep="\t", keep_default_na=False)
    assert list(trials.columns) == ["trial", "kind", "orientation"]
    assert trials["trial"].tolist() == ["calib", "gait01", "rod_vertical", "rod_lateral"]
    assert trials["orientation"].tolist() == ["", "", "vertical", "lateral"]
    cp = pd.read_csv(small_study / "control_points.csv")
    clicks = pd.read_csv(small_study / "calibration_clicks.csv")
    truth = pd.read_parquet(small_study / "truth" / "calib" / "projections.parquet")
    t0 = truth[truth["frame"] == 0].set_index(["camera", "marker"])
    err = (
        clicks[["u", "v"]].to_numpy()
        - t0.loc[list(zip(clicks["camera"], clicks["point"], strict=True)), ["u_px", "v_px"]].to_numpy()
    )
    assert len(clicks) == 2 * len(cp) and set(clicks["point"]) == set(cp["point"])
    assert 0.8 < err.std() < 2.2 and np.abs(err).max() < 8  # ~N(0, 1.5 px), rounded to 0.1 px
    assert np.allclose(clicks[["u", "v"]] * 10, np.round(clicks[["u", "v"]] * 10))


def test_load_study_accepts_the_folder_and_matches_the_plan(small_study: Path) -> None:
    # the workflow builds its DAG from plan_study() before the folder exists: both layouts must agree
    study = pytest.importorskip("kinesync.study")
    if not all(hasattr(study, f) for f in ("load_study", "layout_from_dicts")):
        pytest.skip("kinesync.study is not complete yet")
    loaded = study.load_study(small_study)
    planned = study.layout_from_dicts(small_study, plan_study(SMALL).study, plan_study(SMALL).trials)
    assert loaded.name == planned.name == "small"
    assert list(loaded.cameras) == list(planned.cameras) and loaded.fps == planned.fps
    assert [(t.name, t.kind, t.orientation) for t in loaded.trials] == [
        (t.name, t.kind, t.orientation) for t in planned.trials
    ]


def test_failed_simulation_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import kinesync.simulate as sim

    def boom(*args: object, **kwargs: object) -> int:
        raise RuntimeError("disk full")

    monkeypatch.setattr(sim, "write_avi", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        simulate_study(tmp_path / "study", SMALL)
    assert list(tmp_path.iterdir()) == []


def test_cli_and_existing_folder(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    args = [str(out), "--short", "--seed", "3", "--gait-trials", "0", "--rods", "vertical"]
    assert main(args) == 0
    assert (out / "raw" / "rod_vertical" / "right.avi").is_file()
    assert json.loads((out / "truth" / "config.json").read_text())["seed"] == 3
    assert main(args) == 2  # exists, no --force
    with pytest.raises(FileExistsError):
        simulate_study(out, SimulationConfig(short=True))
