"""Rule report: the self-contained HTML report of one study."""

from pathlib import Path

from kinesync import kinematics
from kinesync.io import config_hash, read_json, read_parquet, read_parquet_metadata, write_text
from kinesync.report import study_report
from kinesync.workflow import run_script


def file_provenance(inputs) -> dict:
    """The provenance record of every Parquet and JSON input, by path relative to results/<study>/."""
    out = {}
    for p in map(Path, inputs):
        name = "/".join(p.parts[2:]) if p.parts[0] == "results" else str(p)
        if p.suffix == ".parquet":
            out[name] = read_parquet_metadata(p)
        elif p.suffix == ".json":
            out[name] = read_json(p).get("provenance", {})
    return out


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
        file_provenance=file_provenance(snakemake.input),
        interlaced=study.get("interlaced"),
    )
    write_text(html, snakemake.output[0])


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
