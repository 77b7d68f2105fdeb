"""Rule export: one trial's 3D table as C3D (Visual3D, Vicon, Mokka) and OpenSim TRC, lab frame unchanged."""

import logging

import numpy as np

from kinesync.export import write_c3d, write_trc
from kinesync.io import read_parquet
from kinesync.workflow import run_script

log = logging.getLogger("kinesync")


def main(snakemake):
    trial = snakemake.params.trial
    rate_hz = float(trial["fps"][trial["reference"]])
    points = read_parquet(snakemake.input.points)
    name = f"trial '{snakemake.wildcards.trial}' of study '{snakemake.wildcards.study}'"
    kwargs = {"rate_hz": rate_hz, "markers": trial["markers"], "source": f"{snakemake.input.points} ({name})"}
    arr = write_c3d(points, snakemake.output.c3d, description=name, **kwargs)
    write_trc(points, snakemake.output.trc, **kwargs)
    log.info(
        "%s: %d frames (reference frames %d-%d) x %d markers at %g Hz, %d missing marker-frames",
        name,
        arr.frames.size,
        arr.frames[0],
        arr.frames[-1],
        len(arr.markers),
        rate_hz,
        int(np.isnan(arr.residual_px).sum()),
    )


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
