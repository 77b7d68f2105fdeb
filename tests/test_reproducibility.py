"""Reproducibility of the workflow.

Byte-identical reruns, an interrupted run that resumes to the same bytes, and reruns limited to what a change
touches (a filter parameter, the sync module's code).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from workflow_helpers import REPO, jobs_planned, snakemake, snakemake_cmd

from kinesync.simulate import SimulationConfig, simulate_study

pytest.importorskip("snakemake")


def outputs(work: Path) -> dict[str, bytes]:
    """Every result file except logs and benchmarks (which hold times)."""
    res = work / "results"
    return {
        str(p.relative_to(res)): p.read_bytes()
        for p in sorted(res.rglob("*"))
        if p.is_file() and not {"logs", "benchmarks"} & set(p.relative_to(res).parts)
    }


def new_workdir(base: Path, name: str, study: Path) -> Path:
    work = base / name
    work.mkdir()
    (work / "studies.yaml").write_text(yaml.safe_dump({"studies": {"tiny": str(study)}}))
    return work


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    base = tmp_path_factory.mktemp("repro")
    cfg = SimulationConfig(
        seed=23, short=True, gait_trials=1, rod_orientations=("vertical",), offset_frames=(2.6,)
    )
    simulate_study(base / "tiny", cfg)
    clean = new_workdir(base, "clean", base / "tiny")
    snakemake(clean, "--configfile", "studies.yaml")
    return base, clean


def test_two_clean_runs_are_byte_identical(tiny):
    base, clean = tiny
    second = new_workdir(base, "second", base / "tiny")
    snakemake(second, "--configfile", "studies.yaml")
    a, b = outputs(clean), outputs(second)
    assert sorted(a) == sorted(b)
    differ = [k for k in a if a[k] != b[k]]
    assert not differ, f"outputs differ between two clean runs: {differ}"
    assert any(k.endswith(".parquet") for k in a) and any(k.endswith(".json") for k in a)


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_and_interrupt(work: Path, sig: signal.Signals, folder: str, n_files: int, *args: str) -> None:
    """Start the workflow in `work`; once it has written `n_files` new Parquet files to results/tiny/<folder>,
    send `sig` to its whole process group (as a terminal's Ctrl-C or a crash would) and wait until it has
    exited.

    New files only: a resumed run finds the files of the interrupted one, and a signal sent while it is still
    starting up (before it runs any job) is not the interruption under test.

    SIGINT is reset to its default in the child: a test session started in the background by a
    non-interactive shell (``cmd &`` in a script) inherits SIGINT *ignored*, and so would Snakemake (Python
    installs no KeyboardInterrupt handler then): the Ctrl-C had no effect and the run finished (exit 0) in
    two CI rehearsals started that way. Snakemake's output is kept in the work folder and shown on failure."""
    watched = work / "results" / "tiny" / folder
    before = set(watched.rglob("*.parquet")) if watched.exists() else set()
    log = work / f"interrupted_{sig.name}.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            snakemake_cmd(work, *args, "--configfile", "studies.yaml"),
            cwd=work,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_default_sigint,
        )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if watched.exists() and len(set(watched.rglob("*.parquet")) - before) >= n_files:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"the run finished before it could be interrupted ({sig.name})"
    os.killpg(proc.pid, sig)
    proc.wait(timeout=120)
    tail = log.read_text()[-3000:]
    assert proc.returncode != 0, f"the run ended normally although it got {sig.name}:\n{tail}"
    assert not (work / "results" / "tiny" / "report.html").exists(), tail


def test_interrupted_runs_resume_to_the_same_outputs(tiny):
    """A crash (SIGKILL: no clean-up at all) and then a Ctrl-C (SIGINT) in the resumed run; the documented
    resume commands then finish with the same bytes as an uninterrupted run and no temporaries left.

    SIGTERM is not used: Snakemake's SIGTERM handler takes the scheduler's lock, and when the signal lands
    while the main thread holds that lock (finishing a job) it waits for itself forever (README, "Stopping
    and resuming a run").
    """
    base, clean = tiny
    work = new_workdir(base, "killed", base / "tiny")
    start_and_interrupt(work, signal.SIGKILL, "tracks2d", 3)
    # the documented commands after a crash: unlock the folder, then the same run with --rerun-incomplete
    snakemake(work, "--unlock", "--configfile", "studies.yaml")
    start_and_interrupt(work, signal.SIGINT, "filtered", 1, "--rerun-incomplete")
    snakemake(work, "--rerun-incomplete", "--configfile", "studies.yaml")
    assert not list((work / "results").rglob("*.part"))
    a, b = outputs(clean), outputs(work)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []


def test_filter_parameter_change_reruns_filter_and_downstream_only(tiny):
    _, clean = tiny
    (clean / "cutoff.yaml").write_text(yaml.safe_dump({"filter": {"cutoff_hz": 5.0}}))
    jobs = jobs_planned(snakemake(clean, "-n", "--configfile", "studies.yaml", "cutoff.yaml"))
    rules = {r for r, _ in jobs}
    assert {"filter", "sync", "reconstruct", "accuracy", "kinematics", "report"} <= rules
    assert not rules & {"digitise", "calibrate", "tracks2d_summary"}


def test_sync_code_change_reruns_sync_and_downstream_only(tiny, tmp_path):
    _, clean = tiny
    src = tmp_path / "src"
    shutil.copytree(REPO / "src" / "kinesync", src / "kinesync")
    with open(src / "kinesync" / "sync.py", "a") as fh:
        fh.write("\n# an edit of the sync module\n")
    env = {**os.environ, "PYTHONPATH": str(src)}
    proc = snakemake(clean, "-n", "--configfile", "studies.yaml", env=env)
    rules = {r for r, _ in jobs_planned(proc)}
    assert {"sync", "reconstruct", "accuracy", "kinematics", "report"} <= rules
    assert not rules & {"digitise", "filter", "calibrate"}
