"""Running the repository's Snakemake workflow from tests (each run in its own work folder)."""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def snakemake_cmd(workdir: Path, *args: str) -> list[str]:
    """The command line that runs the workflow in `workdir`; targets must come before ``--configfile``."""
    return [
        sys.executable,
        "-m",
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "-d",
        str(workdir),
        "--cores",
        "2",
        *args,
    ]


def snakemake(
    workdir: Path, *args: str, check: bool = True, env: Mapping[str, str] | None = None, timeout: float = 1200
) -> subprocess.CompletedProcess:
    """Run the workflow in `workdir` (own results/ and .snakemake/); with `check`, fail on non-zero exit."""
    proc = subprocess.run(
        snakemake_cmd(workdir, *args), capture_output=True, text=True, cwd=workdir, timeout=timeout, env=env
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"snakemake failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
        )
    return proc


def jobs_planned(proc: subprocess.CompletedProcess) -> list[tuple[str, dict[str, str]]]:
    """(rule, wildcards) of every job a dry run lists."""
    jobs: list[tuple[str, dict[str, str]]] = []
    for line in (proc.stdout + proc.stderr).splitlines():
        m = re.match(r"^(?:local)?rule (\w+):", line.strip())
        if m:
            jobs.append((m.group(1), {}))
            continue
        m = re.match(r"^wildcards: (.*)$", line.strip())
        if m and jobs:
            jobs[-1][1].update(dict(kv.split("=", 1) for kv in m.group(1).split(", ")))
    return jobs
