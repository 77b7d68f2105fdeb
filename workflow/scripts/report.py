"""Rule report: the self-contained HTML report of one study."""

from pathlib import Path

from kinesync import kinematics
from kinesync.io import config_hash, read_json, read_parquet, write_text
from kinesync.report import study_report
from kinesync.workflow import run_script


def main(snakemake):
    study, inp = snakemake.params.study, snakemake.input
    motion, gait = study["motion_trials"], study["gait_trials"]
    html = study_report(
        study["name"],
        calibrations={c: read_json(p) for c, p in zip(study["cameras"], inp.calibrations, strict=True)},
        syncs={t: read_json(p) for t, p in zip(motion, inp.syncs, strict=True)},
        fps=study["fps"],
        points={t: read_parquet(p) for t, p in zip(motion, inp.points, strict=True)},
        tracks_summary=read_parquet(inp.tracks_summary[0]),
        accuracy_stats=read_parquet(inp.accuracy[0]) if inp.accuracy else None,
        accuracy_figures=[
            (Path(p).stem.replace("_", " "), Path(p).read_bytes()) for p in inp.accuracy_figures
        ],
        kinematics_summaries={
            t: kinematics.split_kinematics(read_parquet(p))[2]
            for t, p in zip(gait, inp.kinematics, strict=True)
        },
        kinematics_figures=[
            (f"{t}: gait cycle", Path(p).read_bytes())
            for t, p in zip(gait, inp.kinematics_figures, strict=True)
        ],
        provenance={"config sha256": config_hash(dict(snakemake.config))},
    )
    write_text(html, snakemake.output[0])


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
