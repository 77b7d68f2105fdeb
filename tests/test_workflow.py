"""The Snakemake workflow end to end on a small simulated study, its rerun scope, lint and bad input.

The study is simulated once per session (short trials, one gait and one rod trial); the whole workflow runs on
it with two cores. Numbers are checked against the simulator's truth where the workflow's own outputs allow.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from workflow_helpers import REPO, jobs_planned, snakemake

from kinesync.simulate import SimulationConfig, simulate_study

SNAKEMAKE = [sys.executable, "-m", "snakemake"]
pytest.importorskip("snakemake")


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    """A short simulated study with one gait and one rod trial, and a finished workflow run on it."""
    base = tmp_path_factory.mktemp("wf")
    cfg = SimulationConfig(
        seed=11, short=True, gait_trials=1, rod_orientations=("vertical",), offset_frames=(-3.62,)
    )
    simulate_study(base / "mini", cfg)
    work = base / "work"
    work.mkdir()
    (work / "studies.yaml").write_text(yaml.safe_dump({"studies": {"mini": str(base / "mini")}}))
    snakemake(work, "--configfile", "studies.yaml")
    return base, work


def test_every_output_exists_and_parses(mini):
    base, work = mini
    res = work / "results" / "mini"
    cams = ["left", "right"]
    for trial in ["gait01", "rod_vertical"]:
        for cam in cams:
            tracks = pd.read_parquet(res / "tracks2d" / trial / f"{cam}.parquet")
            columns = "frame time_s marker u_px v_px quality area_px pair_midpoint".split()
            assert list(tracks.columns) == columns
            assert len(tracks) > 0
            filt = pd.read_parquet(res / "filtered" / trial / f"{cam}.parquet")
            assert {"sample", "frame", "time_s", "u_px", "v_px", "filled", "segment"} <= set(filt.columns)
        pts = pd.read_parquet(res / "points3d" / f"{trial}.parquet")
        assert list(pts.columns) == [
            "frame",
            "time_s",
            "marker",
            "x_mm",
            "y_mm",
            "z_mm",
            "residual_px",
            "n_cameras",
            "filled",
        ]
        assert pts["filled"].dtype == bool
        variants = pd.read_parquet(res / "points3d_variants" / f"{trial}.parquet")
        assert set(variants["variant"]) == {
            "sync_filtered",
            "sync_unfiltered",
            "unsync_filtered",
            "unsync_unfiltered",
        }
    for cam in cams:
        calib = json.loads((res / "calibration" / f"{cam}.json").read_text())
        assert len(calib["coefficients"]) == 11 and calib["rms_px"] < 0.3
        # calibration.distortion auto (default): the simulated lenses have none, so neither does the model
        assert calib["distortion_selected"] == "none" and calib["distortion"] == {}
        assert set(calib["distortion_loo_px"]) == {"none", "radial_k1"}
        cp = pd.read_parquet(res / "tracks2d" / "calib" / f"{cam}.parquet")
        assert list(cp.columns) == ["point", "u_px", "v_px", "quality", "n_frames", "click_distance_px"]
    kin = pd.read_parquet(res / "kinematics" / "gait01.parquet")
    assert {"angles", "cycles", "mean", "sd", "strikes"} <= set(kin["table"])
    stats = pd.read_parquet(res / "accuracy" / "separation.parquet").set_index("variant")
    # the paper's finding: sub-frame synchronisation beats whole-frame alignment
    assert stats.loc["sync_filtered", "mean_abs_error_mm"] < stats.loc["unsync_filtered", "mean_abs_error_mm"]
    html = (res / "report.html").read_text()
    assert "Vicon 370" in html and html.count("<img") == 3  # rod means, walkway error, gait cycles
    summary = pd.read_csv(res / "summary" / "tracks2d.csv")
    assert (summary["found_fraction"] > 0.95).all()
    assert not list(res.rglob("*.part")), "no temporary files left behind"


def test_sync_offset_matches_truth(mini):
    base, work = mini
    truth = json.loads((base / "mini" / "truth" / "cameras.json").read_text())
    true_s = {c["name"]: c["t0_s"] for c in truth["cameras"]}
    for trial in ["gait01", "rod_vertical"]:
        sync = json.loads((work / "results" / "mini" / "sync" / f"{trial}.json").read_text())
        err_frames = (sync["offsets_s"]["right"] - true_s["right"]) * 25
        # 0.02 frame is 0.8 ms (issue 3's bound, with the calibration from clicks): a whole-frame or
        # peak-style error would be 25x larger
        assert abs(err_frames) < 0.02, (trial, err_frames)


def test_rod_length_from_workflow(mini):
    _, work = mini
    pts = pd.read_parquet(work / "results" / "mini" / "points3d" / "rod_vertical.parquet")
    a = pts[pts.marker == "A"].set_index("frame")[["x_mm", "y_mm", "z_mm"]]
    b = pts[pts.marker == "B"].set_index("frame")[["x_mm", "y_mm", "z_mm"]]
    a, b = a.align(b, join="inner", axis=0)
    length = np.linalg.norm(a.to_numpy() - b.to_numpy(), axis=1)
    # commercial systems reach 1-12 mm mean absolute error; on simulated data we must do far better
    assert np.mean(np.abs(length - 900.0)) < 3.0


def test_gait_is_filtered_adaptively_and_rods_at_the_fixed_cutoff(mini):
    """filter.adaptive (default): the gait trial's feet get cut-offs above 6 Hz and a 3D error against the
    truth well below the fixed filter's (~2.3 mm at the toe on such walks); the rod keeps exactly 6 Hz."""
    from kinesync.io import read_parquet_metadata
    from kinesync.simulate import marker_positions, plan_study

    _, work = mini
    res = work / "results" / "mini"
    for cam in ["left", "right"]:
        gait_meta = read_parquet_metadata(res / "filtered" / "gait01" / f"{cam}.parquet")
        gait = gait_meta["cutoffs_hz"]
        rod_meta = read_parquet_metadata(res / "filtered" / "rod_vertical" / f"{cam}.parquet")
        rod = rod_meta["cutoffs_hz"]
        # the video's noise level (px) that bounds the gait markers' noise; none for the fixed rod filter
        assert 0.005 < gait_meta["noise_px"] < 0.1, gait_meta["noise_px"]
        assert rod_meta["noise_px"] is None
        assert all(c == 6.0 for cs in rod.values() for c in cs), rod
        assert all(c >= 6.0 for cs in gait.values() for c in cs), gait
        assert min(gait[m][0] for m in ("ankle", "heel", "toe")) > 6.5, gait
    cfg = SimulationConfig(
        seed=11, short=True, gait_trials=1, rod_orientations=("vertical",), offset_frames=(-3.62,)
    )  # the fixture's study
    plan = plan_study(cfg)
    pts = pd.read_parquet(res / "points3d" / "gait01.parquet")
    times = np.sort(pts["time_s"].unique())
    truth = marker_positions(plan, "gait01", times)
    names = list(plan.trial("gait01").markers)
    err = np.linalg.norm(
        pts[["x_mm", "y_mm", "z_mm"]].to_numpy()
        - truth[np.searchsorted(times, pts["time_s"].to_numpy()), pts["marker"].map(names.index).to_numpy()],
        axis=1,
    )
    rmse = pd.Series(err).groupby(pts["marker"].to_numpy()).agg(lambda e: float(np.sqrt(np.mean(e**2))))
    print("\n" + rmse.round(2).to_string())
    assert rmse[["ankle", "heel", "toe"]].max() < 1.2


def test_noop_rerun_and_one_video_changed(mini):
    base, work = mini
    dry = snakemake(work, "--configfile", "studies.yaml", "-n")
    assert "Nothing to be done" in dry.stdout + dry.stderr
    video = base / "mini" / "raw" / "gait01" / "right.avi"
    backup = video.read_bytes()
    try:
        with open(video, "ab") as fh:  # new content (Snakemake compares checksums, not only times)
            fh.write(b"re-recorded")
        jobs = jobs_planned(snakemake(work, "--configfile", "studies.yaml", "-n"))
        rules = {r for r, _ in jobs}
        assert {"digitise", "filter", "sync", "reconstruct"} <= rules
        for rule, wc in jobs:
            if rule in ("all", "tracks2d_summary", "report"):
                continue  # the aggregates
            assert wc.get("trial") == "gait01", (rule, wc)
            if rule == "digitise":
                assert wc.get("camera") == "right"
        assert "calibrate" not in rules and "accuracy" not in rules  # no rod trial depends on gait01
    finally:
        video.write_bytes(backup)
        snakemake(work, "--configfile", "studies.yaml", "--touch")


def test_lint_is_clean():
    proc = subprocess.run([*SNAKEMAKE, "--lint"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Lints for" not in proc.stdout + proc.stderr


def test_slurm_profile_dry_run(mini):
    pytest.importorskip("snakemake_executor_plugin_slurm")
    _, work = mini
    shutil.copytree(REPO / "profiles", work / "profiles", dirs_exist_ok=True)
    proc = snakemake(work, "--profile", "profiles/slurm", "-n", "--forceall", "--configfile", "studies.yaml")
    out = proc.stdout + proc.stderr
    assert "This was a dry-run" in out and "rule digitise:" in out


def copy_study(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("truth"))
    return dst


@pytest.fixture()
def bad_study(mini, tmp_path):
    base, _ = mini
    study = copy_study(base / "mini", tmp_path / "bad")
    work = tmp_path / "work"
    work.mkdir()
    (work / "studies.yaml").write_text(yaml.safe_dump({"studies": {"bad": str(study)}}))
    return study, work


def test_missing_camera_video_is_refused_before_any_job(bad_study):
    study, work = bad_study
    (study / "raw" / "rod_vertical" / "left.avi").unlink()
    proc = snakemake(work, "--configfile", "studies.yaml", check=False)
    assert proc.returncode != 0
    assert "trial 'rod_vertical' has no video for camera 'left'" in proc.stdout + proc.stderr
    assert not (work / "results").exists()


def test_schema_failure_and_duplicate_trial_are_named(bad_study):
    study, work = bad_study
    doc = yaml.safe_load((study / "study.yaml").read_text())
    (study / "study.yaml").write_text(yaml.safe_dump({**doc, "cameras": "left"}))
    proc = snakemake(work, "--configfile", "studies.yaml", "-n", check=False)
    assert (
        proc.returncode != 0
        and "study.yaml: at cameras: 'left' is not of type 'array'" in proc.stdout + proc.stderr
    )
    (study / "study.yaml").write_text(yaml.safe_dump(doc))
    with open(study / "trials.tsv", "a") as fh:
        fh.write("gait01\tgait\t\n")
    proc = snakemake(work, "--configfile", "studies.yaml", "-n", check=False)
    assert proc.returncode != 0 and "trial 'gait01' is listed twice" in proc.stdout + proc.stderr


def test_click_of_unknown_point_is_named(bad_study):
    study, work = bad_study
    with open(study / "calibration_clicks.csv", "a") as fh:
        fh.write("left,cp999,10,10\n")
    proc = snakemake(work, "--configfile", "studies.yaml", "-n", check=False)
    assert (
        proc.returncode != 0
        and "point 'cp999' is not in the control points file" in proc.stdout + proc.stderr
    )


def test_undecodable_video_fails_its_job_and_leaves_no_parquet(bad_study):
    study, work = bad_study
    (study / "raw" / "rod_vertical" / "right.avi").write_bytes(os.urandom(20000))
    target = "results/bad/tracks2d/rod_vertical/right.parquet"
    proc = snakemake(
        work, target, "--configfile", "studies.yaml", check=False
    )  # --configfile takes 1+ values
    assert proc.returncode != 0
    log = (work / "results" / "bad" / "logs" / "digitise" / "rod_vertical" / "right.log").read_text()
    assert "VideoError" in log and "right.avi" in log
    assert not (work / target).exists()
    assert not list((work / "results").rglob("*.part"))


def test_bad_config_is_refused(tmp_path):
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({"sync": {"method": "psychic"}}))
    proc = snakemake(tmp_path, "--configfile", "c.yaml", "-n", check=False)
    assert proc.returncode != 0 and "psychic" in proc.stdout + proc.stderr
