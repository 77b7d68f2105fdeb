"""Rule export_dlt: one camera's DLT coefficients as 11-row CSVs for Argus and DLTdv (3 pixel conventions)."""

import logging

from kinesync.dlt import from_dict
from kinesync.export import dlt_for_convention, write_dlt_csv
from kinesync.io import read_json
from kinesync.video import open_video
from kinesync.workflow import run_script

log = logging.getLogger("kinesync")


def main(snakemake):
    calib = from_dict(read_json(snakemake.input.calibration), source=snakemake.input.calibration)
    if calib.distortion:
        log.warning(
            "%s: radial distortion is not part of the 11 DLT coefficients exported; undistort first",
            snakemake.input.calibration,
        )
    height_px = open_video(snakemake.input.video).height_px
    L = calib.coefficients
    write_dlt_csv(L, snakemake.output.kinesync)
    write_dlt_csv(dlt_for_convention(L, "dltdv8"), snakemake.output.dltdv8)
    write_dlt_csv(dlt_for_convention(L, "argus", image_height_px=height_px), snakemake.output.argus)
    log.info(
        "camera %s: DLT CSVs written (image height %d px for the Argus flip)",
        snakemake.wildcards.camera,
        height_px,
    )


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
