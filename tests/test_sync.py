"""Tests of kinesync.sync against ground truth built here.

Truth: analytic 3D motion (a gait-like marker chain walking along X, a 900 mm rod carried along X) and real
gait kinematics, projected through pinhole cameras (320x240, f = 300 px, 4-5 m away on +Z, converging about
50 deg, different heights) at each camera's own frame times ``t0_c + k / fps_c``, plus 0.1 px centroid
noise, then filtered with kinesync.filtering. The measured errors are printed (``pytest -s``) for the
lead's notes.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pandas as pd
import pytest
from realdata import REALDATA
from scipy.interpolate import CubicSpline

from kinesync.dlt import CalibrationResult, distort_pixels
from kinesync.errors import SyncError
from kinesync.filtering import filter_tracks
from kinesync.sync import SyncResult, estimate_offsets, network_offsets

FPS = 25.0
W, H, F_PX = 320, 240, 300.0
NOISE_PX = 0.1
GAIT = ("shoulder", "hip", "knee", "ankle", "heel", "toe")
ROD = ("A", "B")


# ----------------------------------------------------------------------------------------------------------
# ground truth


def _camera(centre_mm, target_mm=(0.0, 800.0, 0.0)) -> np.ndarray:
    """DLT L1..L11 of a pinhole camera at ``centre_mm`` looking at ``target_mm`` (u right, v down)."""
    c = np.asarray(centre_mm, float)
    fwd = np.asarray(target_mm, float) - c
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    K = np.array([[F_PX, 0, (W - 1) / 2], [0, F_PX, (H - 1) / 2], [0, 0, 1]])
    P = K @ np.hstack([R, -(R @ c)[:, None]])
    return (P / P[2, 3]).ravel()[:11]


CAMERAS = {
    "left": _camera((-1900.0, 750.0, 4300.0)),
    "right": _camera((1900.0, 1550.0, 4100.0)),
    "middle": _camera((200.0, 1900.0, 4800.0)),
}


def _gait(t: np.ndarray) -> np.ndarray:
    """Gait-like right-side markers (T, 6, 3) mm: walking along +X at 1.2 m/s, stride 1.1 s."""
    w = 2 * np.pi / 1.1
    x = -1700.0 + 1200.0 * t
    hip = np.stack([x, 930 + 22 * np.sin(2 * w * t + 0.4), 120 + 12 * np.sin(w * t)], -1)
    shoulder = hip + np.stack([40 + 8 * np.sin(w * t), 480 + 5 * np.sin(2 * w * t), -10 + 0 * t], -1)
    thigh = np.deg2rad(22 * np.sin(w * t) + 4)
    knee_flex = np.deg2rad(32 * (1 - np.cos(w * t + 0.9)) + 5)
    shank = thigh - knee_flex
    knee = hip + 450 * np.stack([np.sin(thigh), -np.cos(thigh), 0 * t], -1)
    ankle = knee + 430 * np.stack([np.sin(shank), -np.cos(shank), 0 * t], -1)
    foot = shank + np.pi / 2 + np.deg2rad(10 * np.sin(w * t - 0.5))
    heel = ankle + np.stack([-50 + 0 * t, -45 + 0 * t, 5 + 0 * t], -1)
    toe = ankle + 160 * np.stack([np.sin(foot), -np.cos(foot), 0 * t], -1) + [0, -30, 10]
    return np.stack([shoulder, hip, knee, ankle, heel, toe], axis=1)


def _rod(
    t: np.ndarray, *, lateral: bool = False, bob_mm: float = 45.0, speed_mm_s: float = 1100.0
) -> np.ndarray:
    """900 mm rod ends A, B (T, 2, 3) mm carried along +X with bobbing and a slow yaw/pitch."""
    centre = np.stack(
        [-1500 + speed_mm_s * t, 1000 + bob_mm * np.sin(2 * np.pi * 1.7 * t), 300 + 40 * np.sin(t)], -1
    )
    yaw = (np.pi / 2 if lateral else 0.2) + 0.25 * np.sin(2 * np.pi * 0.4 * t)
    pitch = np.deg2rad(8) * np.sin(2 * np.pi * 0.9 * t + 1.0) * (bob_mm > 0)
    d = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(pitch), np.sin(yaw) * np.cos(pitch)], -1)
    return np.stack([centre + 450 * d, centre - 450 * d], axis=1)


def _flat(t: np.ndarray) -> np.ndarray:
    """A rod at constant height (Y = 1000 mm) swaying along X and yawing: almost no vertical image motion."""
    centre = np.stack([400 * np.sin(2 * np.pi * 0.8 * t), 1000 + 0 * t, 300 + 0 * t], -1)
    yaw = 0.3 + 0.15 * np.sin(2 * np.pi * 0.5 * t + 0.7)
    d = np.stack([np.cos(yaw), 0 * t, np.sin(yaw)], -1)
    return np.stack([centre + 450 * d, centre - 450 * d], axis=1)


def _tracks(L, motion, names, t0_s, fps, n_frames, rng, lens=None) -> pd.DataFrame:
    """Tracks table of one camera: frame k shows the scene at ``t0_s + k / fps``; off-image rows absent."""
    frames = np.arange(n_frames)
    points = motion(t0_s + frames / fps)  # (T, M, 3)
    w = points @ L[8:11] + 1
    uv = np.stack([(points @ L[0:3] + L[3]) / w, (points @ L[4:7] + L[7]) / w], -1)
    if lens:
        uv = distort_pixels(uv, lens)
    uv += rng.normal(0.0, NOISE_PX, uv.shape)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1) & (w > 0)
    f_idx, m_idx = np.nonzero(inside)
    order = np.lexsort((f_idx, m_idx))  # rows sorted by (marker in study order, frame)
    f_idx, m_idx = f_idx[order], m_idx[order]
    return pd.DataFrame(
        {
            "frame": frames[f_idx].astype(np.int64),
            "time_s": frames[f_idx] / fps,
            "marker": np.asarray(names, dtype=object)[m_idx],
            "u_px": uv[f_idx, m_idx, 0],
            "v_px": uv[f_idx, m_idx, 1],
            "quality": 1.0,
            "area_px": 12.0,
        }
    )


def _trial(motion, names, t0_s: dict, *, fps=None, duration_s=3.2, seed=0, relabel=None, lens=None):
    """Filtered tables of every camera in ``t0_s`` (first = reference), plus fps and calibrations."""
    rng = np.random.default_rng(seed)
    fps = fps or {c: FPS for c in t0_s}
    filtered = {}
    for cam, t0 in t0_s.items():
        n = int(duration_s * fps[cam])
        tracks = _tracks(CAMERAS[cam], motion, list(names), t0, fps[cam], n, rng, (lens or {}).get(cam))
        if relabel and cam in relabel:
            tracks["marker"] = tracks["marker"].replace(relabel[cam])
        filtered[cam] = filter_tracks(tracks, fps=fps[cam], cutoff_hz=6.0)
    return filtered, fps, {c: CAMERAS[c] for c in t0_s}


def _report(label: str, cam: str, result: SyncResult, truth_s: float, fps: float) -> float:
    err = result.offsets_s[cam] - truth_s
    sig = result.uncertainty_s[cam]
    print(
        f"\n[sync] {label:34s} {result.method:9s} {cam:6s} truth {truth_s * fps:+8.3f} fr  error "
        f"{err * 1e3:+8.4f} ms = {err * fps:+.4f} fr  sigma {sig * 1e3:.4f} ms = {sig * fps:.4f} fr"
    )
    return err


# ----------------------------------------------------------------------------------------------------------
# accuracy on good data

MOTIONS = {"gait": (_gait, GAIT), "rod": (lambda t: _rod(t), ROD)}


@pytest.mark.filterwarnings("ignore:.*(periodic|outside the search):UserWarning")
@pytest.mark.parametrize("offset_frames", [7.37, -3.62, 0.5])
@pytest.mark.parametrize("kind", ["gait", "rod"])
def test_offsets_all_methods(kind: str, offset_frames: float) -> None:
    motion, names = MOTIONS[kind]
    truth = offset_frames / FPS
    filtered, fps, calib = _trial(
        motion, names, {"left": 0.0, "right": truth}, seed=int(abs(offset_frames) * 100)
    )
    label = f"{kind} {offset_frames:+.2f} fr"
    res = estimate_offsets(filtered, calib, reference="left", fps=fps, markers=names, source=label)
    err = _report(label, "right", res, truth, FPS)
    # The acceptance bound: 0.02 frame. A whole-frame method (no sub-frame refinement) or a sign error fails.
    assert res.method == "geometric"
    assert abs(err) * FPS <= 0.02
    sigma = res.uncertainty_s["right"]
    # Coverage rule: |error| <= 3 sigma; and sigma is informative (< 0.1 frame), not a blanket.
    assert abs(err) <= 3 * sigma
    assert sigma * FPS < 0.1
    # noise is 0.1 px; a wrong offset leaves px-level residuals
    assert res.details["right"]["residual_px"] < 0.5
    assert res.swapped == {"right": []}

    x = estimate_offsets(
        filtered, calib, reference="left", fps=fps, markers=names, method="xcorr", source=label
    )
    err_x = _report(label, "right", x, truth, FPS)
    assert x.method == "xcorr"
    assert abs(err_x) * FPS < 1.0  # a wrong lag or sign would be off by several frames

    p = estimate_offsets(
        filtered, calib, reference="left", fps=fps, markers=names, method="peak", source=label
    )
    err_p = _report(label, "right", p, truth, FPS)  # the paper's method: printed, not bounded
    assert p.method == "peak"
    if abs(err_p) * FPS > 1.0:  # never a silent wrong number: periodic maxima / out-of-range are flagged
        assert p.details["right"]["warnings"]


def test_to_dict_is_json_ready() -> None:
    filtered, fps, calib = _trial(lambda t: _rod(t), ROD, {"left": 0.0, "right": 0.5 / FPS}, duration_s=2.4)
    res = estimate_offsets(filtered, calib, reference="left", fps=fps, markers=ROD, source="trial07")
    d = res.to_dict()
    text = json.dumps(d)
    assert json.loads(text) == d
    assert d["reference"] == "left" and d["method"] == "geometric"
    assert set(d["offsets_s"]) == {"right"} and isinstance(d["offsets_s"]["right"], float)
    assert d["offsets_frames"]["right"] == pytest.approx(d["offsets_s"]["right"] * FPS)
    assert list(d) == sorted(d)
    assert d["drift"] == {"right": 0.0}  # not estimated: written as 0.0


# ----------------------------------------------------------------------------------------------------------
# real gait kinematics (Rajagopal et al. 2016 walking trial, OpenSim models repository; 100 Hz, Y up, +X walk)

REAL_TRC = REALDATA / "opensim_models" / "Rajagopal_motion_capture_walk.trc"
REAL_MARKERS = ("R.Shoulder", "R.ASIS", "R.Knee", "R.Ankle", "R.Heel", "R.Toe")


def _real_gait_motion():
    """Cubic-spline interpolant of the six right-side markers, centred on the walkway; time from 0 s."""
    lines = REAL_TRC.read_text().splitlines()
    names = lines[3].split("\t")
    data = np.array([[float(x) for x in ln.split("\t") if x.strip()] for ln in lines[5:] if ln.strip()])
    cols = [names.index(m) for m in REAL_MARKERS]  # the name sits above its X column
    xyz = np.stack([data[:, c : c + 3] for c in cols], axis=1)  # (T, 6, 3) mm
    xyz -= [np.mean(xyz[:, 1, 0]), 0.0, np.mean(xyz[:, 1, 2]) - 120.0]  # hip mid-walk at X = 0, Z = 120
    spline = CubicSpline(data[:, 1] - data[0, 1], xyz, axis=0)
    return spline, float(data[-1, 1] - data[0, 1])


@pytest.mark.skipif(not REAL_TRC.exists(), reason="real gait data (../shared/realdata) absent")
@pytest.mark.parametrize("offset_frames", [7.37, -3.62])
def test_real_gait_kinematics(offset_frames: float) -> None:
    spline, span_s = _real_gait_motion()
    start = 0.35  # the mocap record runs 2.37 s: every camera's 1.6 s recording fits in it for these offsets
    truth = offset_frames / FPS
    motion = lambda t: spline(start + t)  # noqa: E731
    filtered, fps, calib = _trial(
        motion, REAL_MARKERS, {"left": 0.0, "right": truth}, duration_s=1.6, seed=21
    )
    assert start + max(truth, 0) + 1.6 < span_s
    label = f"real gait {offset_frames:+.2f} fr"
    errors = {}
    for method in ("geometric", "xcorr", "peak"):
        res = estimate_offsets(
            filtered, calib, reference="left", fps=fps, markers=REAL_MARKERS, method=method
        )
        errors[method] = _report(label, "right", res, truth, FPS)
        if method == "geometric":
            sigma = res.uncertainty_s["right"]
    assert abs(errors["geometric"]) * FPS <= 0.02
    assert abs(errors["geometric"]) <= 3 * sigma
    assert abs(errors["xcorr"]) * FPS < 1.0


# ----------------------------------------------------------------------------------------------------------
# real two-camera recording (vaila: real DLT calibrations, MediaPipe 2D landmarks, integer px)

VAILA = REALDATA / "vaila_rec3d_two_cam"
VAILA_MARKERS = ("p13", "p25", "p27", "p29", "p31", "p33")  # right shoulder, hip, knee, ankle, heel, foot


def _vaila_tracks(name: str, first: int, n_frames: int) -> pd.DataFrame:
    raw = pd.read_csv(VAILA / name)
    raw = raw[(raw["frame"] >= first) & (raw["frame"] < first + n_frames)]
    return pd.concat(
        [
            pd.DataFrame(
                {
                    "frame": (raw["frame"] - first).to_numpy(np.int64),
                    "marker": m,
                    "u_px": raw[f"{m}_x"].to_numpy(float),
                    "v_px": raw[f"{m}_y"].to_numpy(float),
                }
            )
            for m in VAILA_MARKERS
        ],
        ignore_index=True,
    )


@pytest.mark.skipif(not VAILA.exists(), reason="real two-camera data (../shared/realdata) absent")
def test_real_two_camera_recording_shift() -> None:
    # The true offset of this recording is unknown (and its frame rate is not recorded; 30 fps assumed), but
    # starting the second camera's record 7 frames later must move the estimate by exactly +7 frames. The
    # data are real: 2-3 px reprojection residuals from the calibration and markerless landmarks.
    fps = 30.0
    calib = {
        c: pd.read_csv(VAILA / f"{c}_dlt_calib.dlt3d").iloc[0, 1:].to_numpy(float) for c in ("cam1", "cam2")
    }
    ref = filter_tracks(_vaila_tracks("cam01_makerless.csv", 500, 300), fps=fps)
    results = []
    for shift in (0, 7):
        other = filter_tracks(_vaila_tracks("cam02_markerless.csv", 500 + shift, 300), fps=fps)
        res = estimate_offsets(
            {"cam1": ref, "cam2": other},
            calib,
            reference="cam1",
            fps={"cam1": fps, "cam2": fps},
            markers=VAILA_MARKERS,
            source="vaila",
        )
        results.append(res)
    moved = results[1].offsets_frames["cam2"] - results[0].offsets_frames["cam2"]
    sigma = math.hypot(*(r.uncertainty_s["cam2"] * fps for r in results))
    print(
        f"\n[sync] real 2-camera (vaila) offsets {results[0].offsets_frames['cam2']:+.3f} and "
        f"{results[1].offsets_frames['cam2']:+.3f} fr: moved {moved:+.4f} fr (expected +7), "
        f"sigma {sigma:.3f} fr, residual {results[0].details['cam2']['median_residual_px']:.2f} px"
    )
    assert abs(moved - 7.0) <= min(0.3, 3 * sigma)


# ----------------------------------------------------------------------------------------------------------
# the project's own simulated study design (kinesync.simulate plan, truth projections, no rendering)


@pytest.mark.parametrize(("trial", "bound_frames"), [("gait01", 0.02), ("rod_lateral", 0.2)])
def test_simulated_study_plan(trial: str, bound_frames: float) -> None:
    from kinesync.simulate import SimulationConfig, plan_study, truth_projections

    plan = plan_study(SimulationConfig(offset_frames=(7.37,)))
    rng = np.random.default_rng(8)
    truth = truth_projections(plan, trial)
    truth["u_px"] += rng.normal(0.0, NOISE_PX, len(truth))
    truth["v_px"] += rng.normal(0.0, NOISE_PX, len(truth))
    seen = truth["u_px"].between(0, W - 1) & truth["v_px"].between(0, H - 1)
    markers = list(plan.trial(trial).markers)
    filtered = {
        cam: filter_tracks(g.drop(columns="camera"), fps=plan.camera(cam).fps, markers=markers)
        for cam, g in truth[seen].groupby("camera", sort=False)
    }
    ref, other = plan.camera_names
    res = estimate_offsets(
        filtered,
        {c.name: c.dlt for c in plan.cameras},
        reference=ref,
        fps={c.name: c.fps for c in plan.cameras},
        markers=markers,
        swap_pairs=[("A", "B")] if "rod" in trial else (),
        source=trial,
    )
    err = _report(f"simulate plan {trial}", other, res, plan.camera(other).t0_s, FPS)
    # The simulator's rods bob only 10-18 mm and wobble 2-4 deg: little motion across the epipolar lines, so
    # the offset is an order of magnitude less precise than on gait; the uncertainty must say so.
    assert abs(err) * FPS <= bound_frames
    assert abs(err) <= 3 * res.uncertainty_s[other]


# ----------------------------------------------------------------------------------------------------------
# label swaps, several cameras, mixed frame rates


@pytest.mark.parametrize("method", ["geometric", "xcorr"])
def test_lateral_rod_swapped_labels(method: str) -> None:
    truth = -3.62 / FPS
    filtered, fps, calib = _trial(
        lambda t: _rod(t, lateral=True),
        ROD,
        {"left": 0.0, "right": truth},
        relabel={"right": {"A": "B", "B": "A"}},
        seed=3,
    )
    kwargs = dict(reference="left", fps=fps, markers=ROD, swap_pairs=[("A", "B")], source="lateral")
    res = estimate_offsets(filtered, calib, method=method, **kwargs)
    err = _report(f"lateral rod, A/B swapped ({method})", "right", res, truth, FPS)
    assert res.swapped["right"] == [("A", "B")]
    swap_res = res.details["right"]["swap_residual_px"]
    assert swap_res["A<->B"] < 0.5 < swap_res["identity"]  # the wrong assignment cannot be reconstructed
    if method == "geometric":
        assert abs(err) * FPS <= 0.02
        assert abs(err) <= 3 * res.uncertainty_s["right"]
    else:
        assert abs(err) * FPS < 1.0
    # Without the swap hypothesis the offset is garbage or the residual large: the swap matters.
    with pytest.warns(UserWarning, match="far above the tracking noise"):
        plain = estimate_offsets(filtered, calib, method="geometric", **{**kwargs, "swap_pairs": ()})
    assert plain.details["right"]["residual_px"] > 1.0


@pytest.mark.parametrize(("offset_s", "walk_starts_s"), [(2.73, 1.8), (-3.41, 0.0)])
def test_offsets_of_seconds_are_found_by_the_default_search(offset_s: float, walk_starts_s: float) -> None:
    """Cameras started by hand seconds apart (5 s records, the walk in both): the default search covers
    every offset at which the records overlap (0.02 frame), where a fixed +-2 s range cannot hold it."""
    filtered, fps, calib = _trial(
        lambda t: _gait(t - walk_starts_s), GAIT, {"left": 0.0, "right": offset_s}, duration_s=5.0, seed=8
    )
    kwargs = dict(reference="left", fps=fps, markers=GAIT, source="seconds")
    res = estimate_offsets(filtered, calib, **kwargs)
    err = _report(f"gait, offset {offset_s:+.2f} s", "right", res, offset_s, FPS)
    assert abs(err) * FPS <= 0.02
    assert res.details["right"]["curve"]["search_s"] >= abs(offset_s)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        try:
            fixed = estimate_offsets(filtered, calib, search_s=2.0, **kwargs)
        except SyncError as exc:  # too little overlap at every offset within +-2 s
            assert "see common markers for at most" in str(exc)
        else:
            assert abs(fixed.offsets_s["right"] - offset_s) * FPS > 10


def _rod_ends_exchanged(cam: str, switch_frame: int, merged_frames: int) -> dict:
    """Tracks of ``cam``: the rod ends exchanged before ``switch_frame`` and lost for ``merged_frames``
    around it (a labeller that loses the ends where they merge, in a view along the rod)."""

    def relabel(tracks: pd.DataFrame) -> pd.DataFrame:
        before = tracks["frame"] < switch_frame
        tracks.loc[before, "marker"] = tracks.loc[before, "marker"].map({"A": "B", "B": "A"})
        half = merged_frames // 2
        lost = (tracks["frame"] >= switch_frame - half) & (tracks["frame"] < switch_frame + half)
        return tracks[~lost].sort_values(["marker", "frame"]).reset_index(drop=True)

    return {cam: relabel}


@pytest.mark.parametrize("cameras", [("left", "right"), ("left", "right", "middle")])
def test_rod_ends_exchanged_mid_trial(cameras) -> None:
    """The last camera's labeller exchanged the rod ends for the first half of the trial (and lost them for
    8 frames at the switch): one swap for the whole trial pairs only half the samples (offset 0.20 / 0.38
    frame off with 2 / 3 cameras), the swap per sample pairs them all (the offset within 0.02 frame), and
    ``swapped`` is the swap of most samples."""
    truth = {"right": 4.41 / FPS, "middle": -2.73 / FPS}
    t0 = {"left": 0.0, **{c: truth[c] for c in cameras[1:]}}
    rng = np.random.default_rng(21)
    cam = cameras[-1]
    edit = _rod_ends_exchanged(cam, switch_frame=40, merged_frames=8)
    filtered = {}
    for c, t in t0.items():
        tracks = _tracks(CAMERAS[c], lambda t: _rod(t, lateral=True), list(ROD), t, FPS, int(3.2 * FPS), rng)
        filtered[c] = filter_tracks(edit[c](tracks) if c in edit else tracks, fps=FPS, cutoff_hz=6.0)
    fps = {c: FPS for c in t0}
    calib = {c: CAMERAS[c] for c in t0}
    kwargs = dict(reference="left", fps=fps, markers=ROD, swap_pairs=[("A", "B")], source="exchanged")
    res = estimate_offsets(filtered, calib, **kwargs)
    err = _report(f"rod ends exchanged, {len(cameras)} cameras", cam, res, truth[cam], FPS)
    assert abs(err) * FPS <= 0.02
    counts = res.details[cam]["samples_per_assignment"]
    assert min(counts.values()) > 0.6 * max(counts.values())  # both halves paired
    assert res.swapped[cam] == ([("A", "B")] if counts["A<->B"] > counts["identity"] else [])
    for c in cameras[1:-1]:  # the cameras with consistent labels are not affected
        assert abs(res.offsets_s[c] - truth[c]) * FPS <= 0.02
        assert res.details[c]["samples_per_assignment"]["A<->B"] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        whole = estimate_offsets(filtered, calib, swap_per_sample=False, **kwargs)
    whole_err = abs(whole.offsets_s[cam] - truth[cam]) * FPS
    assert whole_err > 0.1


def test_three_cameras() -> None:
    truth = {"right": 7.37 / FPS, "middle": -3.62 / FPS}
    filtered, fps, calib = _trial(_gait, GAIT, {"left": 0.0, **truth}, seed=11)
    res = estimate_offsets(filtered, calib, reference="left", fps=fps, markers=GAIT, source="three")
    assert set(res.offsets_s) == {"right", "middle"}
    for cam, t in truth.items():
        err = _report("gait, three cameras", cam, res, t, FPS)
        assert abs(err) * FPS <= 0.02
        assert abs(err) <= 3 * res.uncertainty_s[cam]


@pytest.mark.parametrize("kind", ["gait", "rod"])
def test_mixed_frame_rates(kind: str) -> None:
    motion, names = MOTIONS[kind]
    truth = 0.1234  # s: 3.085 reference frames, 3.702 frames of the 30 fps camera
    fps = {"left": 25.0, "right": 30.0}
    filtered, fps, calib = _trial(motion, names, {"left": 0.0, "right": truth}, fps=fps, seed=5)
    res = estimate_offsets(filtered, calib, reference="left", fps=fps, markers=names, source="mixed")
    err = _report(f"{kind} 25 + 30 fps", "right", res, truth, 25.0)
    assert abs(err) * 25.0 <= 0.02
    assert abs(err) <= 3 * res.uncertainty_s["right"]
    # offsets_frames are in frames of that camera
    assert res.offsets_frames["right"] == pytest.approx(res.offsets_s["right"] * 30.0)


def test_robust_to_tracking_glitches() -> None:
    # Three frames of one marker are 29 px off in the second camera (a blob mix-up); the filter smears them
    # over several frames. The capped cost ignores those pairs; a plain mean (cap off) is pulled off by
    # > 0.03 frame, so this tolerance separates the two.
    rng = np.random.default_rng(4)
    truth = -3.62 / FPS
    tracks = {
        c: _tracks(CAMERAS[c], _gait, list(GAIT), t0, FPS, 80, rng)
        for c, t0 in {"left": 0, "right": truth}.items()
    }
    bad = tracks["right"]
    rows = bad.index[(bad["marker"] == "knee") & bad["frame"].isin([20, 21, 50])]
    bad.loc[rows, "v_px"] += 25.0
    bad.loc[rows, "u_px"] -= 15.0
    filtered = {c: filter_tracks(t, fps=FPS, cutoff_hz=6.0) for c, t in tracks.items()}
    calib = {c: CAMERAS[c] for c in filtered}
    kwargs = dict(reference="left", fps={"left": FPS, "right": FPS}, markers=GAIT, source="glitch")
    res = estimate_offsets(filtered, calib, **kwargs)
    err = _report("gait with 3 glitched frames", "right", res, truth, FPS)
    assert abs(err) * FPS <= 0.02
    assert abs(err) <= 3 * res.uncertainty_s["right"]
    assert res.details["right"]["n_outlier_pairs"] > 0
    plain = estimate_offsets(filtered, calib, cap_px=1e9, **kwargs)
    assert abs(plain.offsets_s["right"] - truth) * FPS > 0.03


@pytest.mark.parametrize("seed", [0, 3])
def test_robust_to_a_run_of_wrong_blobs(seed: int) -> None:
    # For 8 frames the second camera's toe is a wrong blob 5 px away (a mix-up with a close marker). Filtered,
    # its pairs' residuals (~1-4 px) stay under the cap and pulled the capped cost 0.029-0.040 frame off
    # (z 4.6-6.3, 6 seeds); left out as outliers (> 30x the median pair residual at the fine optimum), the
    # error is <= 0.013 frame (z <= 2.1).
    rng = np.random.default_rng(seed)
    truth = 2.37 / FPS
    tracks = {
        c: _tracks(CAMERAS[c], _gait, list(GAIT), t0, FPS, 80, rng)
        for c, t0 in {"left": 0, "right": truth}.items()
    }
    bad = tracks["right"]
    rows = bad.index[(bad["marker"] == "toe") & bad["frame"].between(20, 27)]
    bad.loc[rows, "u_px"] += 4.0
    bad.loc[rows, "v_px"] -= 3.0
    filtered = {c: filter_tracks(t, fps=FPS, cutoff_hz=6.0) for c, t in tracks.items()}
    res = estimate_offsets(
        filtered,
        {c: CAMERAS[c] for c in filtered},
        reference="left",
        fps={"left": FPS, "right": FPS},
        markers=GAIT,
        source="wrong blobs",
    )
    err = _report("gait, 8 frames of a wrong toe blob", "right", res, truth, FPS)
    assert abs(err) * FPS <= 0.02
    assert abs(err) <= 3 * res.uncertainty_s["right"]


# ----------------------------------------------------------------------------------------------------------
# bad input


def test_peak_without_vertical_motion_falls_back() -> None:
    truth = 0.5 / FPS
    filtered, fps, calib = _trial(_flat, ROD, {"left": 0.0, "right": truth})
    with pytest.warns(UserWarning, match="peak -> geometric"):
        res = estimate_offsets(
            filtered, calib, reference="left", fps=fps, markers=ROD, method="peak", source="flat"
        )
    assert res.method == "geometric"
    assert res.details["right"]["fallbacks"] and "vertical" in res.details["right"]["fallbacks"][0]
    assert any("peak -> geometric" in w for w in res.details["right"]["warnings"])
    err = _report("flat rod, peak -> geometric", "right", res, truth, FPS)
    assert abs(err) <= 3 * res.uncertainty_s["right"]


def test_no_overlap_raises() -> None:
    # The reference sees the rod only in the first 0.8 s of its clock, the other camera only after 3.2 s
    # of its own: no offset within +-2 s pairs any sample.
    filtered, fps, calib = _trial(
        lambda t: _rod(t, speed_mm_s=300.0), ROD, {"left": 0.0, "right": 0.0}, duration_s=4
    )
    filtered["left"] = filtered["left"][filtered["left"]["time_s"] < 0.8]
    filtered["right"] = filtered["right"][filtered["right"]["time_s"] > 3.2]
    with pytest.raises(SyncError, match=r"trial09.*'left' and 'right'.*min_overlap_s"):
        estimate_offsets(
            filtered, calib, reference="left", fps=fps, markers=ROD, search_s=2.0, source="trial09"
        )


def test_no_common_marker_raises() -> None:
    filtered, fps, calib = _trial(
        lambda t: _rod(t), ROD, {"left": 0.0, "right": 0.1}, relabel={"right": {"A": "C", "B": "D"}}
    )
    with pytest.raises(SyncError, match=r"trial10: no marker is seen by both 'left' and 'right'"):
        estimate_offsets(filtered, calib, reference="left", fps=fps, markers=ROD, source="trial10")


def test_bad_method_and_missing_calibration() -> None:
    filtered, fps, calib = _trial(lambda t: _rod(t), ROD, {"left": 0.0, "right": 0.1}, duration_s=2.0)
    with pytest.raises(SyncError, match="unknown sync method"):
        estimate_offsets(filtered, calib, reference="left", fps=fps, markers=ROD, method="magic")
    with pytest.raises(SyncError, match="no DLT calibration for camera 'right'"):
        estimate_offsets(filtered, {"left": calib["left"]}, reference="left", fps=fps, markers=ROD)


def test_marker_missing_in_one_camera_is_dropped_with_a_warning() -> None:
    truth = 0.5 / FPS
    filtered, fps, calib = _trial(_gait, GAIT, {"left": 0.0, "right": truth}, seed=2)
    filtered["right"] = filtered["right"][filtered["right"]["marker"] != "toe"]
    with pytest.warns(UserWarning, match="not used: toe"):
        res = estimate_offsets(filtered, calib, reference="left", fps=fps, markers=GAIT, source="no-toe")
    assert abs(res.offsets_s["right"] - truth) * FPS <= 0.02
    assert any("toe" in w for w in res.details["right"]["warnings"])
    with pytest.raises(SyncError, match="no-toe: peak marker 'toe' is not seen by every camera"):
        estimate_offsets(
            filtered,
            calib,
            reference="left",
            fps=fps,
            markers=GAIT,
            method="peak",
            peak_marker="toe",
            source="no-toe",
        )


def test_lens_distortion_is_removed_when_the_calibration_has_it() -> None:
    # The right camera's lens has barrel distortion (k1 = -0.2 in normalised coordinates, ~3 px at the image
    # corners); its tracks are distorted and the calibration carries the model, as kinesync.dlt returns it.
    truth = 7.37 / FPS
    lens = {
        "model": "radial",
        "k1": -0.2,
        "k2": 0.0,
        "cx_px": (W - 1) / 2,
        "cy_px": (H - 1) / 2,
        "f_px": F_PX,
    }
    filtered, fps, calib = _trial(_gait, GAIT, {"left": 0.0, "right": truth}, seed=9, lens={"right": lens})
    calib["right"] = CalibrationResult(coefficients=CAMERAS["right"], distortion=lens)
    res = estimate_offsets(filtered, calib, reference="left", fps=fps, markers=GAIT, source="lens")
    err = _report("gait, right lens distorted", "right", res, truth, FPS)
    assert abs(err) * FPS <= 0.02
    assert res.details["right"]["median_residual_px"] < 0.2
    # Ignoring the lens model biases the offset by about a quarter frame (two views absorb most of the
    # misfit, so the residual alone would not tell): undistorting is not optional.
    plain = dict(calib, right=CAMERAS["right"])
    bad = estimate_offsets(filtered, plain, reference="left", fps=fps, markers=GAIT, source="lens")
    assert abs(bad.offsets_s["right"] - truth) * FPS > 0.1


# ----------------------------------------------------------------------------------------------------------
# clock drift: camera 'right''s frame k shows the scene at t0 + k (1 + drift) / fps


def _drifted(motion, names, t0_s: float, drift: float, *, duration_s: float = 3.2, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = int(duration_s * FPS)
    tracks = {
        "left": _tracks(CAMERAS["left"], motion, list(names), 0.0, FPS, n, rng),
        # _tracks shows motion(t0 + k / fps); warp the scene clock about t0: frame k shows t0 + k (1+d) / fps
        "right": _tracks(
            CAMERAS["right"],
            lambda t: motion(t0_s + (t - t0_s) * (1 + drift)),
            list(names),
            t0_s,
            FPS,
            n,
            rng,
        ),
    }
    filtered = {c: filter_tracks(t, fps=FPS, cutoff_hz=6.0) for c, t in tracks.items()}
    return filtered, {c: FPS for c in filtered}, {c: CAMERAS[c] for c in filtered}


@pytest.mark.parametrize("drift", [0.003, -0.002])
def test_drift_is_estimated_jointly_with_the_offset(drift: float) -> None:
    truth = 7.37 / FPS
    filtered, fps, calib = _drifted(_gait, GAIT, truth, drift, seed=13)
    kwargs = dict(reference="left", fps=fps, markers=GAIT, source="drift")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = estimate_offsets(filtered, calib, **kwargs)
    res = estimate_offsets(filtered, calib, drift=True, **kwargs)
    fit = res.details["right"]["drift_fit"]
    err = _report(f"gait, drift {drift:+.4f}", "right", res, truth, FPS)
    print(
        f"        drift {res.drift['right']:+.5f} (sd {fit['sigma_drift']:.5f}); residual "
        f"{fit['residual_without_drift_px']:.3f} -> {fit['residual_with_drift_px']:.3f} px; without drift "
        f"the offset is off by {(plain.offsets_s['right'] - truth) * FPS:+.4f} fr"
    )
    # 3.2 s of gait pin the drift to ~3e-4 (1 SD); a fit that ignores it returns 0 and a sign error -drift
    assert abs(res.drift["right"] - drift) <= 3 * fit["sigma_drift"]
    assert abs(res.drift["right"] - drift) <= 0.15 * abs(drift)
    assert abs(err) * FPS <= 0.02 and abs(err) <= 3 * res.uncertainty_s["right"]
    # two views see only the across-epipolar part of a timing error, so the residual drops only a little
    assert fit["residual_with_drift_px"] < fit["residual_without_drift_px"]
    assert res.to_dict()["drift"]["right"] == pytest.approx(res.drift["right"])
    assert plain.drift == {"right": 0.0}


def test_drift_needs_the_geometric_method() -> None:
    filtered, fps, calib = _trial(lambda t: _rod(t), ROD, {"left": 0.0, "right": 0.1}, duration_s=2.0)
    with pytest.raises(SyncError, match="drift estimation needs method='geometric'"):
        estimate_offsets(filtered, calib, reference="left", fps=fps, markers=ROD, method="xcorr", drift=True)


def test_label_group_assignments_are_every_permutation_and_match_apply_swaps() -> None:
    """The foot group gives all 6 permutations, identity first; the swaps of each, applied in order by
    apply_swaps, relabel a table exactly as the permutation says (pairs that share a label compose)."""
    from kinesync.reconstruct import apply_swaps
    from kinesync.sync import _assignments

    markers = ["shoulder", "ankle", "heel", "toe"]
    got = _assignments(markers, [], [("ankle", "heel", "toe")])
    perms = [tuple(p) for p, _ in got]
    assert len(perms) == 6 and len(set(perms)) == 6
    assert perms[0] == (0, 1, 2, 3) and got[0][1] == []
    assert all(p[0] == 0 for p in perms)  # shoulder is never moved
    table = pd.DataFrame({"marker": markers, "value": np.arange(4)})
    for perm, used in got:
        out = apply_swaps(table, used).set_index("marker")["value"]
        assert [int(out[m]) for m in markers] == list(perm), (perm, used)
    # a rod pair and an overlapping group merge into one group
    assert len(_assignments(["A", "B", "C"], [("A", "B")], [("B", "C")])) == 6


def test_permuted_foot_labels_of_one_camera_are_found() -> None:
    """A camera that sees the walker from the front can get the foot labels permuted by the image-geometry
    labeller. With the foot as a label group the sync finds the permutation (a 3-cycle, two exchanges), keeps
    the offset within 0.02 frame, and the reconstruction with the found exchanges is as good as with true
    labels; without the group the permuted camera's offset is off or its residual far above the noise."""
    from kinesync.reconstruct import apply_swaps

    truth = {"right": 7.37 / FPS, "middle": -3.62 / FPS}
    cycle = {"ankle": "heel", "heel": "toe", "toe": "ankle"}
    filtered, fps, calib = _trial(_gait, GAIT, {"left": 0.0, **truth}, seed=11, relabel={"middle": cycle})
    kwargs = dict(reference="left", fps=fps, markers=GAIT, source="permuted")
    res = estimate_offsets(filtered, calib, label_groups=[("ankle", "heel", "toe")], **kwargs)
    for cam, t in truth.items():
        err = _report("gait, middle camera's foot labels permuted", cam, res, t, FPS)
        assert abs(err) * FPS <= 0.02
    assert res.swapped["right"] == []
    fixed = apply_swaps(filtered["middle"], res.swapped["middle"])
    back = {v: k for k, v in cycle.items()}
    original = filtered["middle"].assign(marker=filtered["middle"]["marker"].replace(back))
    pd.testing.assert_frame_equal(fixed.reset_index(drop=True), original.reset_index(drop=True))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = estimate_offsets(filtered, calib, **kwargs)
    bad = abs(plain.offsets_s["middle"] - truth["middle"]) * FPS > 0.02
    assert bad or plain.details["middle"]["residual_px"] > 10 * res.details["middle"]["residual_px"]


# ----------------------------------------------------------------------------------------------------------
# all pairs: the network adjustment


def test_network_offsets_recover_consistent_pairs_in_either_orientation() -> None:
    truth = {"b": 0.0123, "c": -0.0456, "d": 0.2}
    pairs = [
        ("a", "b", truth["b"], 1e-4),
        ("c", "a", -truth["c"], 2e-4),  # a reference pair given the other way round
        ("a", "d", truth["d"], 1e-4),
        ("b", "c", truth["c"] - truth["b"], 1e-4),
        ("d", "b", truth["b"] - truth["d"], 3e-4),
    ]
    sol = network_offsets(pairs, reference="a", gross_s=0.004)
    assert sol.used.all()
    for cam, t in truth.items():
        assert sol.offsets_s[cam] == pytest.approx(t, abs=1e-12)
    np.testing.assert_allclose(sol.residual_s, 0.0, atol=1e-12)
    assert sol.birge_ratio == pytest.approx(0.0, abs=1e-6)


def test_network_offsets_follow_the_precise_path() -> None:
    # b's pair with the reference is poor (sigma 10 ms, 5 ms off); a is pinned to 0.1 ms and a-b to 0.1 ms.
    # The weighted solution takes b from a + (a-b): within 0.3 ms. The reference pair alone is 5 ms off,
    # an unweighted solution ~1.7 ms.
    pairs = [("r", "a", 0.100, 1e-4), ("r", "b", 0.305, 1e-2), ("a", "b", 0.200, 1e-4)]
    sol = network_offsets(pairs, reference="r", gross_s=0.004)
    assert sol.used.all()
    assert abs(sol.offsets_s["b"] - 0.300) < 3e-4
    assert abs(sol.offsets_s["a"] - 0.100) < 3e-4
    # sigma of b: that of the path through a (sqrt 2 x 0.1 ms), not b's 10 ms
    assert sol.sigma_s["b"] < 2e-4


def test_network_offsets_leave_out_a_broken_pair() -> None:
    # c-d is half a frame (20 ms) off what the reference pairs say; a pair of 0.05 frame noise is kept
    truth = {"b": 0.01, "c": 0.02, "d": -0.03}
    pairs = [(("r", c, t, 1e-3)) for c, t in truth.items()]
    pairs += [("b", "c", 0.0102, 1e-3), ("c", "d", truth["d"] - truth["c"] + 0.020, 1e-3)]
    sol = network_offsets(pairs, reference="r", gross_s=0.004)
    assert sol.used.tolist() == [True, True, True, True, False]
    assert sol.residual_s[-1] == pytest.approx(0.020, abs=1e-3)
    assert abs(sol.offsets_s["d"] - truth["d"]) < 1e-9  # only its reference pair is left
    # kept: the small disagreement of b-c is spread over b and c
    assert sol.offsets_s["c"] - sol.offsets_s["b"] == pytest.approx(0.0101, abs=1e-4)


def test_network_offsets_need_every_camera_paired_with_the_reference() -> None:
    with pytest.raises(ValueError, match="no pair with the reference"):
        network_offsets([("r", "a", 0.1, 1e-3), ("a", "b", 0.1, 1e-3)], reference="r", gross_s=0.004)
    with pytest.raises(ValueError, match="finite and positive"):
        network_offsets([("r", "a", 0.1, math.nan)], reference="r", gross_s=0.004)


def test_all_pairs_of_three_cameras() -> None:
    truth = {"right": 7.37 / FPS, "middle": -3.62 / FPS}
    filtered, fps, calib = _trial(_gait, GAIT, {"left": 0.0, **truth}, seed=11)
    kw = {"reference": "left", "fps": fps, "markers": GAIT, "source": "three"}
    res = estimate_offsets(filtered, calib, **kw)
    alone = estimate_offsets(filtered, calib, all_pairs=False, **kw)
    assert alone.network == {}
    net = res.network
    expected = [["left", "right"], ["left", "middle"], ["right", "middle"]]
    assert [p["cameras"] for p in net["pairs"]] == expected
    assert all(p["used"] for p in net["pairs"])
    # the reference pairs are the estimates without the network; the third pair is the pair's own estimate
    assert net["reference_pairs_offsets_s"] == pytest.approx(alone.offsets_s, abs=0)
    pair = estimate_offsets(
        {c: filtered[c] for c in ("right", "middle")}, calib, reference="right", fps=fps, markers=GAIT
    )
    assert net["pairs"][2]["offset_s"] == pytest.approx(pair.offsets_s["middle"], abs=0)
    # the offsets are the network solution of those pairs, and the uncertainties the reference pairs'
    sol = network_offsets(
        [(*p["cameras"], p["offset_s"], p["sigma_s"]) for p in net["pairs"]], reference="left", gross_s=0.004
    )
    assert res.offsets_s == pytest.approx(sol.offsets_s, abs=1e-12)
    assert res.uncertainty_s == alone.uncertainty_s
    assert res.offsets_frames["middle"] == pytest.approx(res.offsets_s["middle"] * FPS)
    for cam, t in truth.items():
        err = _report("gait, three cameras, all pairs", cam, res, t, FPS)
        assert abs(err) * FPS <= 0.02
    json.dumps(res.to_dict())


def test_no_bootstrap_keeps_the_gauss_newton_sigma() -> None:
    # n_bootstrap below 10 used to fail inside the bootstrap (an empty reshape)
    truth = {"right": 7.37 / FPS}
    filtered, fps, calib = _trial(_rod, ROD, {"left": 0.0, **truth}, seed=4)
    kw = {"reference": "left", "fps": fps, "markers": ROD, "swap_pairs": [("A", "B")]}
    full = estimate_offsets(filtered, calib, **kw)
    none = estimate_offsets(filtered, calib, n_bootstrap=0, **kw)
    assert none.offsets_s == full.offsets_s
    assert none.details["right"]["n_bootstrap"] == 0
    assert none.uncertainty_s["right"] == pytest.approx(full.details["right"]["sigma_gauss_newton_s"])
