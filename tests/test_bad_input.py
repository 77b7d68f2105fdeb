"""Bad input (issue 6): every bad input we can name: a clear error, a non-zero exit, nothing half-written.

One short simulated study is generated per module and copied (without ``truth/``) for each case. Inputs that
the study check refuses are tested through ``kinesync.workflow.studies_from_config`` (what ``common.smk`` runs
before planning any job), two of them also by a dry run of the workflow. Inputs that only a job can
find are built as separate studies of one workflow run (``--keep-going``, only the targets each case needs),
so the file stays fast; each case then checks its own job's log, that its target is absent and that no
``*.part`` temporary is left in its ``results/<case>/``. A few cases are library-level (no file involved).
The module prints a table (case, first line of the message, left-behind files) at its end.

Cases already covered by ``tests/test_workflow.py`` (missing camera video, schema failure, duplicate trial,
unknown click point, undecodable video) are not repeated here.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import warnings
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml
from workflow_helpers import snakemake as run_snakemake

from kinesync import dlt
from kinesync.errors import CalibrationError, KinesyncError, StudyError, TrackError, VideoError
from kinesync.filtering import filter_tracks
from kinesync.simulate import (
    SimulationConfig,
    marker_positions,
    plan_study,
    simulate_study,
    truth_projections,
)
from kinesync.sync import estimate_offsets
from kinesync.video import open_video
from kinesync.workflow import studies_from_config

pytest.importorskip("snakemake")

REPO = Path(__file__).resolve().parents[1]
CFG = SimulationConfig(seed=23, short=True, gait_trials=1, rod_orientations=("vertical",))
CAMS = ("left", "right")


# ----------------------------------------------------------------------------------------------- helpers


def snakemake(workdir: Path, *args: str) -> subprocess.CompletedProcess:
    """Run the workflow in `workdir`, whatever its exit; targets must come before ``--configfile``."""
    return run_snakemake(workdir, *args, check=False, timeout=900)


def write_studies(work: Path, studies: dict[str, Path]) -> None:
    work.mkdir(parents=True, exist_ok=True)
    (work / "studies.yaml").write_text(yaml.safe_dump({"studies": {k: str(v) for k, v in studies.items()}}))


def copy_study(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("truth"))
    return dst


def first_error_line(text: str) -> str:
    """The first line that carries a kinesync error (or Snakemake's own error) in `text`."""
    for line in text.splitlines():
        if re.search(r"(Study|Video|Track|Calibration|Sync|Config|Workflow)Error", line):
            return line.strip()
    return next((ln.strip() for ln in text.splitlines() if "rror" in ln), "")


def left_behind(results: Path, targets: list[str]) -> list[str]:
    """Targets of the failed job that exist, and every ``*.part`` temporary under `results`."""
    found = [t for t in targets if (results.parents[1] / t).exists()]
    if results.exists():
        found += [str(p.relative_to(results)) for p in results.rglob("*.part")]
    return found


def reencode(src: Path, dst: Path, edit) -> int:
    """Re-encode `src` as MJPG AVI at `dst`, passing every BGR frame through ``edit(k, frame) -> frame``."""
    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(edit(len(frames), frame))
    cap.release()
    h, w = frames[0].shape[:2]
    tmp = dst.with_name(dst.stem + ".tmp.avi")
    out = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    for frame in frames:
        out.write(frame)
    out.release()
    os.replace(tmp, dst)
    return len(frames)


def upscale2(_k: int, frame: np.ndarray) -> np.ndarray:
    # pixel centres: source u maps to 2 u + 0.5 (OpenCV's resize convention)
    return cv2.resize(frame, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)


# ----------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def rows(request):
    """(case, first line of the message, left-behind files), printed as a table when the module ends."""
    collected: list[tuple[str, str, str]] = []

    def show():
        lines = ["", "| case | message (first line) | left behind |", "|---|---|---|"]
        for case, msg, left in collected:
            msg = msg.replace("|", "\\|")
            lines.append(f"| {case} | {msg[:200]} | {left or 'nothing'} |")
        capman = request.config.pluginmanager.getplugin("capturemanager")
        with capman.global_and_fixture_disabled():
            print("\n".join(lines), flush=True)

    request.addfinalizer(show)
    return collected


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """The one simulated study of this module (with ``truth/``; copies leave it out)."""
    root = tmp_path_factory.mktemp("bad_input")
    simulate_study(root / "base", CFG)
    return root / "base"


# ------------------------------------------------------------------- refused by the study check (dry runs)


def _symlink_out(study: Path) -> None:
    outside = study.parent / "outside.csv"
    shutil.copy(study / "control_points.csv", outside)
    (study / "control_points.csv").unlink()
    (study / "control_points.csv").symlink_to(outside)


def _dotdot(study: Path) -> None:
    shutil.copy(study / "control_points.csv", study.parent / "outside.csv")
    doc = yaml.safe_load((study / "study.yaml").read_text())
    doc["calibration"]["control_points"] = "../outside.csv"
    (study / "study.yaml").write_text(yaml.safe_dump(doc))


def _absolute(study: Path) -> None:
    outside = study.parent / "outside.csv"
    shutil.copy(study / "control_points.csv", outside)
    doc = yaml.safe_load((study / "study.yaml").read_text())
    doc["calibration"]["control_points"] = str(outside)
    (study / "study.yaml").write_text(yaml.safe_dump(doc))


def _bad_yaml(study: Path) -> None:
    text = (study / "study.yaml").read_text()
    (study / "study.yaml").write_text(text.replace("cameras:\n", "cameras: [left, right\n", 1))


def _bad_tsv(study: Path) -> None:
    with open(study / "trials.tsv", "a") as fh:
        fh.write("gait02 gait\n")  # spaces instead of a tab


def _five_clicks(study: Path) -> None:
    clicks = pd.read_csv(study / "calibration_clicks.csv")
    keep = clicks.groupby("camera", sort=False).head(5)
    keep.to_csv(study / "calibration_clicks.csv", index=False)


PLANNING_CASES = {
    # case: (edit, what the message must contain)
    "path '..' in study.yaml": (_dotdot, r"control.points path '\.\./outside\.csv' must be relative"),
    "absolute path in study.yaml": (_absolute, r"must be relative to the study folder"),
    "symlink out of the study": (_symlink_out, r"leads outside the study folder"),
    "malformed YAML": (_bad_yaml, r"study\.yaml: malformed YAML"),
    "malformed TSV": (_bad_tsv, r"trials\.tsv line 5: expected 2 or 3 tab-separated cells"),
    "fewer than 6 clicks": (
        _five_clicks,
        r"calibration_clicks\.csv: camera 'left' has 5 clicked control points",
    ),
}


@pytest.mark.parametrize("case", list(PLANNING_CASES))
def test_refused_by_the_study_check(case, base, tmp_path, rows):
    # the check common.smk runs before planning any job (a dry run of each costs ~10 s; see the next test)
    edit, expected = PLANNING_CASES[case]
    study = copy_study(base, tmp_path / "study")
    edit(study)
    with pytest.raises(KinesyncError) as exc:
        studies_from_config({"studies": {"bad": str(study)}})
    msg = f"{type(exc.value).__name__}: {exc.value}"
    rows.append((case, msg.splitlines()[0].replace(str(study.parent), "<tmp>"), ""))
    assert isinstance(exc.value, StudyError)
    assert re.search(expected, msg), msg
    assert str(study) in msg  # the message names the file


@pytest.mark.parametrize("case", ["malformed YAML", "symlink out of the study"])
def test_refused_by_the_workflow_before_any_job(case, base, tmp_path):
    edit, expected = PLANNING_CASES[case]
    study = copy_study(base, tmp_path / "study")
    edit(study)
    work = tmp_path / "work"
    write_studies(work, {"bad": study})
    proc = snakemake(work, "-n", "--configfile", "studies.yaml")
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert re.search("StudyError: .*" + expected, out), out[-3000:]
    assert not (work / "results").exists()


# ------------------------------------------------- found by a job: one workflow run, one study per case


def _truncate(study: Path) -> None:
    video = study / "raw" / "rod_vertical" / "right.avi"
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 2])


def _empty(study: Path) -> None:
    video = study / "raw" / "rod_vertical" / "right.avi"
    video.unlink()
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (320, 240))
    out.release()


def _click_far(study: Path) -> None:
    clicks = pd.read_csv(study / "calibration_clicks.csv")
    i = clicks.index[clicks["camera"] == "right"][2]
    clicks.loc[i, ["u", "v"]] = [4.0, 4.0]  # the top-left corner: no blob within max_click_distance_px = 10
    clicks.to_csv(study / "calibration_clicks.csv", index=False)


def _coplanar(study: Path) -> None:
    cp = pd.read_csv(study / "control_points.csv")
    plane = set(cp.loc[cp["Z"] == 300.0, "point"])
    clicks = pd.read_csv(study / "calibration_clicks.csv")
    clicks[clicks["point"].isin(plane)].to_csv(study / "calibration_clicks.csv", index=False)


def _unknown_marker(study: Path) -> None:
    doc = yaml.safe_load((study / "study.yaml").read_text())
    doc["markers"] = ["shoulder", "hip", "knee", "ankle", "heel", "elbow"]
    (study / "study.yaml").write_text(yaml.safe_dump(doc))


LOST_FRAMES = range(14, 26)  # 12 missing frames > filter.max_gap_frames = 5


def _marker_lost(study: Path) -> None:
    tp = truth_projections(plan_study(CFG), "gait01")
    knee = tp[(tp.camera == "left") & (tp.marker == "knee")].set_index("frame")

    def paint(k, frame):
        if k in LOST_FRAMES:
            mask = np.zeros(frame.shape[:2], np.uint8)
            cv2.circle(mask, (round(knee.u_px[k]), round(knee.v_px[k])), 9, 255, -1)
            frame = cv2.inpaint(frame, mask, 3, cv2.INPAINT_TELEA)
        return frame

    reencode(study / "raw" / "gait01" / "left.avi", study / "raw" / "gait01" / "left.avi", paint)


def _resolution(study: Path) -> None:
    for trial in ("calib", "gait01", "rod_vertical"):  # every video of the camera: one resolution
        video = study / "raw" / trial / "right.avi"
        reencode(video, video, upscale2)
    clicks = pd.read_csv(study / "calibration_clicks.csv")
    right = clicks["camera"] == "right"
    clicks.loc[right, ["u", "v"]] = 2 * clicks.loc[right, ["u", "v"]] + 0.5
    clicks.to_csv(study / "calibration_clicks.csv", index=False)


JOB_CASES = {
    # case: (edit, targets, rule/log of the job that must fail or None when the input is handled, message)
    "truncated AVI": (
        _truncate,
        ["tracks2d/rod_vertical/right.parquet"],
        "digitise/rod_vertical/right.log",
        r"VideoError: video '[^']*right\.avi'",
    ),
    "0-frame AVI": (
        _empty,
        ["tracks2d/rod_vertical/right.parquet"],
        "digitise/rod_vertical/right.log",
        r"VideoError: video '[^']*right\.avi'",
    ),
    "click far from any blob": (
        _click_far,
        ["tracks2d/calib/right.parquet"],
        "digitise/calib/right.log",
        r"TrackError: video '[^']*right\.avi'.*no blob within 10",
    ),
    "coplanar control points": (
        _coplanar,
        ["calibration/left.json"],
        "calibrate/left.log",
        r"CalibrationError: .*control_points\.csv.*coplanar",
    ),
    "marker the digitiser cannot find": (
        _unknown_marker,
        # refused by the digitise job: the study check does not know the digitiser's marker set
        ["tracks2d/gait01/left.parquet"],
        "digitise/gait01/left.log",
        r"TrackError: video '[^']*left\.avi'.*study's `markers`.*cannot find \['elbow'\]; missing \['toe'\]",
    ),
    "marker lost > max_gap_frames": (_marker_lost, ["filtered/gait01/left.parquet"], None, None),
    "cameras of different resolution": (_resolution, ["sync/rod_vertical.json"], None, None),
}


@pytest.fixture(scope="module")
def job_run(base, tmp_path_factory):
    """One workflow run over one study per job-level case; returns (process, work folder)."""
    root = tmp_path_factory.mktemp("jobs")
    studies, targets = {}, []
    for i, (edit, case_targets, _, _) in enumerate(JOB_CASES.values()):
        name = f"case{i}"
        study = copy_study(base, root / name)
        edit(study)
        studies[name] = study
        targets += [f"results/{name}/{t}" for t in case_targets]
    work = root / "work"
    write_studies(work, studies)
    proc = snakemake(work, "--keep-going", *targets, "--configfile", "studies.yaml")
    return proc, work


def case_dir(work: Path, case: str) -> Path:
    return work / "results" / f"case{list(JOB_CASES).index(case)}"


@pytest.mark.parametrize("case", [c for c, v in JOB_CASES.items() if v[2] is not None])
def test_job_fails_with_a_clear_message_and_leaves_nothing(case, job_run, rows):
    proc, work = job_run
    _, targets, log_name, expected = JOB_CASES[case]
    res = case_dir(work, case)
    log = (res / "logs" / log_name).read_text()
    left = left_behind(res, [f"results/{res.name}/{t}" for t in targets])
    rows.append((case, first_error_line(log).replace(str(work.parent), "<tmp>"), ", ".join(left)))
    assert proc.returncode != 0
    out = proc.stdout + proc.stderr
    # Snakemake names this case's failed job and its log (one run holds all cases: the exit is shared)
    assert f"Error in rule {log_name.split('/')[0]}" in out and f"{res.name}/logs/{log_name}" in out
    assert re.search(expected, log), log[-3000:]
    assert not left


def test_truncated_avi_says_how_many_frames(job_run):
    # the first half of the file decodes: the message must say the file is cut short, not just "bad"
    _, work = job_run
    log = (case_dir(work, "truncated AVI") / "logs" / "digitise" / "rod_vertical" / "right.log").read_text()
    assert re.search(r"only \d+ of \d+ frames", log), log[-2000:]


def test_marker_lost_longer_than_gap_limit_splits_the_track(job_run, rows):
    _, work = job_run
    res = case_dir(work, "marker lost > max_gap_frames")
    tracks = pd.read_parquet(res / "tracks2d" / "gait01" / "left.parquet")
    knee = tracks[tracks.marker == "knee"]
    # the painted frames have no knee row (never invented), the other markers are all there
    assert not set(knee.frame) & set(LOST_FRAMES)
    assert len(knee) >= 48 - len(LOST_FRAMES) - 2
    filt = pd.read_parquet(res / "filtered" / "gait01" / "left.parquet")
    fk = filt[filt.marker == "knee"]
    assert sorted(fk.segment.unique()) == [0, 1]
    # no sample inside the gap, nothing filled across it
    inside = fk[(fk.frame > LOST_FRAMES.start - 1) & (fk.frame < LOST_FRAMES.stop)]
    assert inside.empty and not fk.filled.any()
    # the filtered knee still follows the truth (a wrong label would be tens of px off)
    tp = truth_projections(plan_study(CFG), "gait01")
    truth = tp[(tp.camera == "left") & (tp.marker == "knee")].set_index("frame")
    whole = fk[np.isclose(fk.frame % 1, 0)].set_index(
        fk.frame[np.isclose(fk.frame % 1, 0)].round().astype(int)
    )
    err = np.hypot(whole.u_px - truth.u_px.reindex(whole.index), whole.v_px - truth.v_px.reindex(whole.index))
    rows.append(("marker lost > max_gap_frames", f"handled: 2 segments, max error {err.max():.2f} px", ""))
    assert err.max() < 1.0


def test_cameras_of_different_resolution_are_handled(job_run, base, rows):
    # the right camera records 640x480 (calibration and trial), the left 320x240: everything is per camera
    _, work = job_run
    res = case_dir(work, "cameras of different resolution")
    calib = json.loads((res / "calibration" / "right.json").read_text())
    assert calib["rms_px"] < 0.6  # twice the 0.3 px of the 320x240 runs
    tracks = pd.read_parquet(res / "tracks2d" / "rod_vertical" / "right.parquet")
    truth = truth_projections(plan_study(CFG), "rod_vertical")
    truth = truth[truth.camera == "right"].set_index(["marker", "frame"])
    got = tracks.set_index(["marker", "frame"])
    du = got.u_px - (2 * truth.u_px + 0.5).reindex(got.index)
    dv = got.v_px - (2 * truth.v_px + 0.5).reindex(got.index)
    assert abs(du.mean()) < 0.25 and abs(dv.mean()) < 0.25  # a lost half pixel would show as 0.5
    sync = json.loads((res / "sync" / "rod_vertical.json").read_text())
    true_t0 = {
        c["name"]: c["t0_s"] for c in json.loads((base / "truth" / "cameras.json").read_text())["cameras"]
    }
    err_frames = (sync["offsets_s"]["right"] - true_t0["right"]) * 25
    rows.append(("cameras of different resolution", f"handled: offset error {err_frames:+.4f} frames", ""))
    # the unmodified 320x240 study gives -0.062 frames on this short rod trial (1 SD 0.018); a whole-frame
    # alignment or a resolution mix-up in the reprojection would be >= 10x larger
    assert abs(err_frames) < 0.1


def test_camera_whose_resolution_changes_between_trials_is_refused(base, tmp_path):
    study = copy_study(base, tmp_path / "study")
    video = study / "raw" / "rod_vertical" / "right.avi"
    reencode(video, video, upscale2)  # the calibration trial of 'right' stays 320x240
    with pytest.raises(StudyError, match=r"right\.avi.*640x480.*320x240"):
        studies_from_config({"studies": {"bad": str(study)}})


# ------------------------------------------------------------------------------------- library level


def test_empty_video_says_it_has_no_frames(tmp_path):
    path = tmp_path / "empty.avi"
    cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (320, 240)).release()
    with pytest.raises(VideoError, match=r"empty\.avi.*(no frames|0 frames)"):
        open_video(path)


def test_fewer_than_6_control_points_refused_by_dlt(base, rows):
    cp = pd.read_csv(base / "control_points.csv")
    truth = json.loads((base / "truth" / "cameras.json").read_text())["cameras"][0]
    xyz = cp[["X", "Y", "Z"]].to_numpy()[:5]
    uv = dlt.project(np.asarray(truth["dlt"]), xyz)
    with pytest.raises(CalibrationError) as exc:
        dlt.calibrate(xyz, uv, source="control_points.csv")
    rows.append(("fewer than 6 control points (dlt)", str(exc.value).splitlines()[0], ""))
    assert "control_points.csv" in str(exc.value) and "5" in str(exc.value)


def _tracks(n_frames: int, markers: list[str]) -> pd.DataFrame:
    t = np.arange(n_frames)
    out = []
    for j, m in enumerate(markers):
        out.append(
            pd.DataFrame(
                {
                    "frame": t,
                    "time_s": t / 25.0,
                    "marker": m,
                    "u_px": 100.0 + 20 * np.sin(t / 7 + j),
                    "v_px": 120.0 + 10 * np.cos(t / 5 + j),
                    "quality": 1.0,
                    "area_px": 20.0,
                }
            )
        )
    return pd.concat(out, ignore_index=True)


@pytest.mark.parametrize("how", ["no rows", "all NaN"])
def test_track_without_observations_is_named(how, rows):
    tracks = _tracks(60, ["A", "B"])
    if how == "all NaN":
        tracks.loc[tracks.marker == "B", ["u_px", "v_px"]] = np.nan
    else:
        tracks = tracks[tracks.marker == "A"]
    with pytest.raises(TrackError) as exc:
        filter_tracks(tracks, fps=25.0, markers=["A", "B"], source="tracks2d/rod/right.parquet")
    rows.append((f"track {how} (filter_tracks)", str(exc.value).splitlines()[0], ""))
    assert "tracks2d/rod/right.parquet" in str(exc.value) and "'B'" in str(exc.value)


def test_empty_tracks_table_is_named(rows):
    with pytest.raises(TrackError) as exc:
        filter_tracks(_tracks(0, ["A"]), fps=25.0, source="tracks2d/rod/left.parquet")
    rows.append(("empty tracks table (filter_tracks)", str(exc.value).splitlines()[0], ""))
    assert "tracks2d/rod/left.parquet" in str(exc.value)


def test_peak_sync_without_vertical_motion_falls_back_with_a_warning(base, rows):
    # a rod carried level at constant height (no vertical motion), projected by the true cameras
    plan = plan_study(CFG)
    cams = json.loads((base / "truth" / "cameras.json").read_text())["cameras"]
    filtered, calibs, fps, true_t0 = {}, {}, {}, {}
    for cam in cams:
        n = 60
        t_ref = cam["t0_s"] + np.arange(n) / cam["fps"]
        xyz = marker_positions(plan, "rod_vertical", t_ref)  # (T, 2, 3)
        xyz[..., 1] = 1300.0  # flat: both ends at the same constant height, near the cameras' height
        uv = np.stack([dlt.project(np.asarray(cam["dlt"]), xyz[:, m]) for m in range(2)], axis=1)
        tracks = pd.concat(
            [
                pd.DataFrame(
                    {
                        "frame": np.arange(n),
                        "time_s": np.arange(n) / cam["fps"],
                        "marker": m,
                        "u_px": uv[:, j, 0],
                        "v_px": uv[:, j, 1],
                        "quality": 1.0,
                        "area_px": 20.0,
                    }
                )
                for j, m in enumerate(["A", "B"])
            ],
            ignore_index=True,
        )
        filtered[cam["name"]] = filter_tracks(tracks, fps=cam["fps"], markers=["A", "B"])
        calibs[cam["name"]] = np.asarray(cam["dlt"])
        fps[cam["name"]] = cam["fps"]
        true_t0[cam["name"]] = cam["t0_s"]
    # perspective alone moves a level rod carried along the walkway by a few px vertically
    vrange = max(float(np.ptp(f[f.marker == m].v_px)) for f in filtered.values() for m in "AB")
    assert vrange < 5.0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = estimate_offsets(
            filtered,
            calibs,
            reference="left",
            fps=fps,
            markers=["A", "B"],
            method="peak",
            min_vertical_range_px=5.0,
            source="trial 'flat'",
        )
    doc = result.to_dict()
    notes = [str(w.message) for w in caught if "peak -> geometric" in str(w.message)]
    rows.append(("peak sync, no vertical motion", notes[0] if notes else "(no warning)", ""))
    assert notes and "trial 'flat'" in notes[0]
    assert doc["method"] == "geometric"
    # recorded in the result the sync rule writes as JSON, not only warned
    assert any(w.startswith("peak -> geometric") for w in doc["details"]["right"]["warnings"])
    err_frames = (doc["offsets_s"]["right"] - true_t0["right"]) * 25
    assert abs(err_frames) < 0.05
