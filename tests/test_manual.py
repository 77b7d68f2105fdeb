"""Manual digitisation (kinesync.manual): DLTdv xypts and tidy files in place of automatic digitisation.

Ground truth: DLTdv's pixel conventions are emulated the way MATLAB sees an image (1-based pixel centres;
DLTdv 1-7 flip every frame upside down, DLTdv8 does not), the simulator's true projections, and the
automatic digitiser's own tracks, which must survive the trip through a DLTdv file to the same 3D points.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from workflow_helpers import jobs_planned

from kinesync import dlt
from kinesync.digitise import digitise_markers
from kinesync.errors import StudyError, TrackError
from kinesync.filtering import filter_tracks
from kinesync.manual import (
    dltdv_to_opencv,
    opencv_to_dltdv,
    read_digitised,
    write_dltdv_xypts,
)
from kinesync.reconstruct import reconstruct_trial
from kinesync.simulate import SimulationConfig, plan_study, simulate_study, truth_projections
from kinesync.study import load_study
from kinesync.sync import estimate_offsets

REPO = Path(__file__).resolve().parents[1]
MARKERS = ["shoulder", "hip", "knee", "ankle", "heel", "toe"]
FILTER = {"method": "dft", "cutoff_hz": 6.0, "upsample": 100}
H, W = 240, 320


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# --- pixel conventions -------------------------------------------------------------------------------


def matlab_centroid(image: np.ndarray) -> tuple[float, float]:
    """Intensity-weighted centroid as MATLAB reports it: x = column, y = row, both 1-based."""
    rows, cols = np.indices(image.shape) + 1
    w = image.sum()
    return float((cols * image).sum() / w), float((rows * image).sum() / w)


@pytest.mark.parametrize("origin", ["top-left", "bottom-left"])
def test_dltdv_origin_against_a_known_point(tmp_path, origin):
    # a marker whose centre is at (u0, v0) in kinesync's convention (centre of the top-left pixel = (0, 0))
    u0, v0 = 101.3, 57.8
    r, c = np.indices((H, W))
    image = np.exp(-((c - u0) ** 2 + (r - v0) ** 2) / (2 * 2.0**2))
    # what DLTdv records: DLTdv 1-7 flip the frame (flipud) and show it with y up, DLTdv8 shows it as is
    x, y = matlab_centroid(np.flipud(image) if origin == "bottom-left" else image)
    # a half-pixel or one-pixel slip would be >= 0.5 px; the two conventions differ by ~125 px here
    expected_y = {"top-left": v0 + 1, "bottom-left": H - v0}[origin]
    assert abs(y - expected_y) < 1e-6 and abs(x - (u0 + 1)) < 1e-6
    path = write(tmp_path / "right.csv", f"hip_cam1_X,hip_cam1_Y\nNaN,NaN\n{x:.9f},{y:.9f}\n")
    tracks = read_digitised(path, markers=["hip"], fps=25.0, origin=origin, height_px=H)
    assert len(tracks) == 1 and tracks["frame"].iloc[0] == 1  # data row i = frame i
    assert tracks["u_px"].iloc[0] == pytest.approx(u0, abs=1e-6)
    assert tracks["v_px"].iloc[0] == pytest.approx(v0, abs=1e-6)


def test_corner_pixels_and_inverse():
    # DLTdv8: pixel (1, 1) is the top-left pixel; DLTdv 1-7: (1, H) is the top-left, (1, 1) the bottom-left
    assert dltdv_to_opencv(np.array(1.0), np.array(1.0)) == (0.0, 0.0)
    assert dltdv_to_opencv(np.array(1.0), np.array(float(H)), origin="bottom-left", height_px=H) == (0.0, 0.0)
    u, v = dltdv_to_opencv(np.array([1.0, W]), np.array([1.0, 1.0]), origin="bottom-left", height_px=H)
    assert list(u) == [0.0, W - 1] and list(v) == [H - 1, H - 1]
    rng = np.random.default_rng(0)
    uv = rng.uniform(-0.5, 319.5, size=(2, 50))
    for origin in ("top-left", "bottom-left"):
        x, y = opencv_to_dltdv(*uv, origin=origin, height_px=H)
        assert np.allclose(dltdv_to_opencv(x, y, origin=origin, height_px=H), uv, atol=1e-12, rtol=0)
    with pytest.raises(StudyError, match="image height"):
        dltdv_to_opencv(np.array(1.0), np.array(1.0), origin="bottom-left")


# --- layouts -----------------------------------------------------------------------------------------


def test_tidy_layout_sorted_in_study_order(tmp_path):
    path = write(
        tmp_path / "left.csv",
        "marker,frame,u,v\nknee,3,10.5,20.25\nhip,7,1,2\nhip,2,3,4\nknee,4,NaN,NaN\n",
    )
    t = read_digitised(path, markers=["hip", "knee"], fps=50.0)
    assert list(t.columns) == "frame time_s marker u_px v_px quality area_px pair_midpoint".split()
    assert not t["pair_midpoint"].any()
    assert t["frame"].dtype == np.int64
    # the NaN row is absent
    assert list(zip(t["marker"], t["frame"], strict=True)) == [("hip", 2), ("hip", 7), ("knee", 3)]
    assert list(t["time_s"]) == [0.04, 0.14, 0.06]
    assert list(t["u_px"]) == [3.0, 1.0, 10.5] and list(t["v_px"]) == [4.0, 2.0, 20.25]
    assert (t["quality"] == 1.0).all() and t["area_px"].isna().all()


def test_dltdv_layout_selects_the_camera(tmp_path):
    header = "hip_cam1_X,hip_cam1_Y,hip_cam2_X,hip_cam2_Y,knee_cam1_X,knee_cam1_Y,knee_cam2_X,knee_cam2_Y"
    path = write(tmp_path / "two.csv", f"{header}\n1,1,11,21,2,2,12,22\nNaN,NaN,13,23,,,NaN,NaN\n")
    left = read_digitised(path, markers=["hip", "knee"], fps=25.0, camera_index=1)
    right = read_digitised(path, markers=["hip", "knee"], fps=25.0, camera_index=2)
    got = list(zip(left["marker"], left["frame"], left["u_px"], strict=True))
    assert got == [("hip", 0, 0.0), ("knee", 0, 1.0)]
    assert list(zip(right["marker"], right["frame"], right["u_px"], right["v_px"], strict=True)) == [
        ("hip", 0, 10.0, 20.0),
        ("hip", 1, 12.0, 22.0),
        ("knee", 0, 11.0, 21.0),
    ]
    with pytest.raises(TrackError, match=r"two\.csv: holds cameras \[1, 2\] but this camera is number 3"):
        read_digitised(path, markers=["hip", "knee"], fps=25.0, camera_index=3)
    # a file with one camera is used for any camera index (e.g. one exported per camera)
    one = write(tmp_path / "one.csv", "hip_cam1_X,hip_cam1_Y\n5,6\n")
    assert read_digitised(one, markers=["hip"], fps=25.0, camera_index=2)["u_px"].iloc[0] == 4.0


BAD = [
    ("hip_cam1_X,hip_cam1_Y,knee_cam1_X\n1,2,3\n", TrackError, r"3 columns, expected 4"),
    ("hip_cam1_X,hip_cam1_Y,elbow_cam1_X,elbow_cam1_Y\n1,2,3,4\n", TrackError, r"unknown marker.*elbow"),
    ("hip_cam1_X,hip_cam1_Y\n1,2\n", TrackError, r"no columns for marker\(s\) \['knee'\]"),
    ("hip_cam1_X,hip_cam1_Y,knee_cam1_X,knee_cam1_Y\n1,2,3,4\n5,x7,7,8\n", TrackError, r"line 3.*'x7'"),
    ("hip_cam1_X,hip_cam1_Y,knee_cam1_X,knee_cam1_Y\n1,NaN,3,4\n", TrackError, r"line 2.*only one of X"),
    ("hip_cam1_X,hip_cam1_Y,knee_cam1_X,knee_cam1_Y\nNaN,NaN,NaN,NaN\n", TrackError, r"no digitised point"),
    ("frame,marker,u,v\n0,hip,1,2\n1,knee,3,4\n0,hip,5,6\n", TrackError, r"line 4: frame 0, .*listed twice"),
    ("frame,marker,u,v\n0,hip,1,2\n-1,knee,3,4\n", TrackError, r"line 3: frame -1 is negative"),
    ("frame,marker,u,v\n0,elbow,1,2\n", TrackError, r"unknown marker.*elbow"),
    ("frame,marker,u,v\n0,hip,one,2\n", TrackError, r"line 2: column u: 'one' is not a finite number"),
    ("frame,marker,u,v\n0.5,hip,1,2\n", TrackError, r"line 2: frame '0.5' is not a whole number"),
    ("frame,marker,x,y\n0,hip,1,2\n", TrackError, r"neither DLTdv xypts"),
    ("", TrackError, r"empty file"),
]


@pytest.mark.parametrize(("text", "error", "message"), BAD)
def test_bad_files_are_named(tmp_path, text, error, message):
    path = write(tmp_path / "bad.csv", text)
    with pytest.raises(error, match=message) as info:
        read_digitised(path, markers=["hip", "knee"], fps=25.0)
    assert str(path) in str(info.value)


def test_bottom_left_without_height_is_refused(tmp_path):
    path = write(tmp_path / "right.csv", "hip_cam1_X,hip_cam1_Y\n1,2\n")
    with pytest.raises(StudyError, match=r"right\.csv: .*image height.*image_size"):
        read_digitised(path, markers=["hip"], fps=25.0, origin="bottom-left")


# --- round trip through the whole chain --------------------------------------------------------------


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    root = tmp_path_factory.mktemp("manual") / "mini"
    cfg = SimulationConfig(seed=11, short=True, gait_trials=1, rod_orientations=("vertical",))
    simulate_study(root, cfg)
    return root, plan_study(cfg)


def chain_3d(tracks: dict, study, plan) -> tuple[pd.DataFrame, dict]:
    """filter -> sync -> reconstruct with the true DLT coefficients (the same for both routes)."""
    calibs = {c.name: dlt.CalibrationResult(coefficients=np.asarray(c.dlt, float)) for c in plan.cameras}
    filtered = {c: filter_tracks(t, fps=study.fps[c], markers=MARKERS, **FILTER) for c, t in tracks.items()}
    sync = estimate_offsets(
        filtered,
        {c: r.coefficients for c, r in calibs.items()},
        reference=study.reference,
        fps=study.fps,
        markers=MARKERS,
    )
    pts = reconstruct_trial(
        filtered, calibs, sync.offsets_s, reference=study.reference, fps=study.fps, markers=MARKERS
    )
    return pts, sync.offsets_s


def max_3d_difference_mm(a: pd.DataFrame, b: pd.DataFrame) -> float:
    j = a.merge(b, on=["frame", "marker"], suffixes=("_a", "_b"), how="outer", indicator=True)
    assert (j["_merge"] == "both").all(), "both routes give 3D points for the same frames and markers"
    d = j[["x_mm_a", "y_mm_a", "z_mm_a"]].to_numpy() - j[["x_mm_b", "y_mm_b", "z_mm_b"]].to_numpy()
    return float(np.max(np.linalg.norm(d, axis=1)))


def test_dltdv_route_gives_the_same_3d(sim, tmp_path):
    root, plan = sim
    study = load_study(root)
    auto = {
        c: digitise_markers(study.video("gait01", c), markers=MARKERS, kind="gait", fps=study.fps[c])
        for c in study.cameras
    }
    xypts = tmp_path / "gait01-xypts.csv"
    write_dltdv_xypts(auto, xypts, height_px=H, origin="bottom-left", markers=MARKERS)
    manual = {
        c: read_digitised(
            xypts, markers=MARKERS, fps=study.fps[c], camera_index=k, origin="bottom-left", height_px=H
        )
        for k, c in enumerate(study.cameras, start=1)
    }
    for c in study.cameras:
        a, m = auto[c].reset_index(drop=True), manual[c]
        assert a[["marker", "frame"]].equals(m[["marker", "frame"]])
        assert np.abs(a[["u_px", "v_px"]].to_numpy() - m[["u_px", "v_px"]].to_numpy()).max() < 1e-5
    pts_auto, off_auto = chain_3d(auto, study, plan)
    pts_manual, off_manual = chain_3d(manual, study, plan)
    diff = max_3d_difference_mm(pts_auto, pts_manual)
    print(f"\nDLTdv route vs automatic: max 3D difference {diff:.2e} mm over {len(pts_auto)} points")
    assert diff < 0.1
    assert abs(off_auto["right"] - off_manual["right"]) < 1e-6
    # the 0.1 mm tolerance is tight enough to see a one-pixel slip (reading the height as H - 1)
    slipped = {
        c: read_digitised(
            xypts, markers=MARKERS, fps=study.fps[c], camera_index=k, origin="bottom-left", height_px=H - 1
        )
        for k, c in enumerate(study.cameras, start=1)
    }
    pts_slipped, _ = chain_3d(slipped, study, plan)
    slip = max_3d_difference_mm(pts_auto, pts_slipped)
    print(f"one-pixel slip: max 3D difference {slip:.2f} mm")
    assert slip > 1.0


# --- the workflow ------------------------------------------------------------------------------------


def snakemake(work: Path, *targets: str, extra: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "-d", str(work), "--cores", "2"]
    cmd += [*targets, *extra, "--configfile", "studies.yaml"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=work, timeout=600)
    assert proc.returncode == 0, f"{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
    return proc


def test_workflow_reads_the_csv_instead_of_the_deleted_video(sim, tmp_path):
    pytest.importorskip("snakemake")
    src, plan = sim
    root = tmp_path / "mini"
    shutil.copytree(src, root, ignore=shutil.ignore_patterns("truth"))
    truth = truth_projections(plan, "gait01")
    truth = {c: truth[truth.camera == c] for c in ("left", "right")}
    # one DLTdv8 file with both cameras (cam2 = right); the left camera's columns must not be used
    (root / "digitised" / "gait01").mkdir(parents=True)
    csv = root / "digitised" / "gait01" / "right.csv"
    write_dltdv_xypts(truth, csv, markers=MARKERS)
    (root / "raw" / "gait01" / "right.avi").unlink()
    work = tmp_path / "work"
    work.mkdir()
    (work / "studies.yaml").write_text(yaml.safe_dump({"studies": {"mini": str(root)}}))
    targets = [f"results/mini/tracks2d/{t}/right.parquet" for t in ("gait01", "rod_vertical")]
    snakemake(work, *targets)
    got = pd.read_parquet(work / "results" / "mini" / "tracks2d" / "gait01" / "right.parquet")
    exp = truth["right"].assign(order=truth["right"]["marker"].map(MARKERS.index))
    exp = exp.sort_values(["order", "frame"])
    assert got[["marker", "frame"]].equals(exp[["marker", "frame"]].reset_index(drop=True))
    assert np.abs(got[["u_px", "v_px"]].to_numpy() - exp[["u_px", "v_px"]].to_numpy()).max() < 1e-5
    assert (got["quality"] == 1.0).all() and got["area_px"].isna().all()
    assert np.allclose(got["time_s"], got["frame"] / 25.0)
    log = (work / "results" / "mini" / "logs" / "digitise" / "gait01" / "right.log").read_text()
    assert "manual tracks" in log
    # a changed digitiser setting reruns the automatic job only (the manual one uses neither it nor its code)
    studies = (work / "studies.yaml").read_text()
    (work / "studies.yaml").write_text(studies + "digitise: {threshold_sigma: 5.5}\n")
    planned = {(r, w.get("trial")) for r, w in jobs_planned(snakemake(work, *targets, extra=("-n",)))}
    (work / "studies.yaml").write_text(studies)
    assert ("digitise", "rod_vertical") in planned and ("digitise", "gait01") not in planned
    # a new version of the CSV reruns that job only
    with open(csv, "a") as fh:
        fh.write(",".join(["NaN"] * 2 * 2 * len(MARKERS)) + "\n")
    dry = snakemake(work, *targets, extra=("-n",))
    out = dry.stdout + dry.stderr
    assert "digitise" in out and "trial=gait01" in out and "trial=rod_vertical" not in out


# --- study check and job wiring ----------------------------------------------------------------------


def test_study_check_and_job_inputs(sim, tmp_path):
    from kinesync.workflow import digitise_inputs, digitise_params

    src, _ = sim
    root = tmp_path / "study"
    shutil.copytree(src, root, ignore=shutil.ignore_patterns("truth", "*.avi"))
    with pytest.raises(StudyError, match=r"no video for camera .*or manual tracks digitised/"):
        load_study(root)
    # manual tracks for every motion trial x camera; the calibration keeps its video and clicks
    (root / "raw" / "calib").mkdir(parents=True, exist_ok=True)
    shutil.copy(src / "raw" / "calib" / "left.avi", root / "raw" / "calib" / "left.avi")
    shutil.copy(src / "raw" / "calib" / "right.avi", root / "raw" / "calib" / "right.avi")
    for trial in ("gait01", "rod_vertical", "calib"):
        (root / "digitised" / trial).mkdir(parents=True)
        for cam in ("left", "right"):
            write(root / "digitised" / trial / f"{cam}.csv", "frame,marker,u,v\n0,A,1,2\n")
    study = load_study(root)
    inputs = digitise_inputs(study, "gait01", "right")
    assert set(inputs) == {"digitised", "study_yaml"} and inputs["digitised"].endswith("gait01/right.csv")
    assert set(digitise_inputs(study, "calib", "right")) == {"video", "study_yaml", "clicks"}
    params = digitise_params(study, "gait01", "right")
    assert params["manual"] == {"camera_index": 2, "origin": "top-left", "height_px": None}
    assert "manual" not in digitise_params(study, "calib", "right")
    yaml.safe_dump(params)  # plain types only (safe_dump refuses numpy scalars and other objects)
    # DLTdv rows counted from the bottom need the height: no video and no image_size is refused early
    doc = yaml.safe_load((root / "study.yaml").read_text())
    (root / "study.yaml").write_text(yaml.safe_dump({**doc, "dltdv_origin": "bottom-left"}))
    with pytest.raises(StudyError, match=r"camera 'left' has manual tracks .*image_size: \{left: "):
        load_study(root)
    size = {"left": [W, H], "right": [W, H]}
    (root / "study.yaml").write_text(
        yaml.safe_dump({**doc, "dltdv_origin": "bottom-left", "image_size": size})
    )
    params = digitise_params(load_study(root), "rod_vertical", "left")
    assert params["manual"] == {"camera_index": 1, "origin": "bottom-left", "height_px": H}
    (root / "study.yaml").write_text(yaml.safe_dump({**doc, "image_size": {"middle": [W, H]}}))
    with pytest.raises(StudyError, match=r"image_size given for unknown camera\(s\) \['middle'\]"):
        load_study(root)
