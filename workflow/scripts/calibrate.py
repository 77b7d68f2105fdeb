"""Rule calibrate: 11-parameter DLT of one camera from its matched control-point clicks."""

from pathlib import Path

from kinesync.calibration import calibrate_study_camera
from kinesync.io import provenance, read_parquet, write_json
from kinesync.study import read_control_points
from kinesync.workflow import run_script


def main(snakemake):
    settings = snakemake.params.settings
    points = read_control_points(snakemake.input.control_points)
    tracks = {Path(p).stem: read_parquet(p) for p in snakemake.input.tracks}
    doc = calibrate_study_camera(
        points,
        tracks,
        camera=snakemake.wildcards.camera,
        cameras=list(tracks),
        refine=settings["refine"],
        distortion=settings["distortion"],
        source=f"{snakemake.input.control_points} / camera {snakemake.wildcards.camera}",
    )
    doc["provenance"] = provenance(
        config=settings,
        inputs={
            "control_points": snakemake.input.control_points,
            **{f"tracks_{k}": p for k, p in zip(tracks, snakemake.input.tracks, strict=True)},
        },
    )
    write_json(doc, snakemake.output[0])


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
