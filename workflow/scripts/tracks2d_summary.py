"""Rule tracks2d_summary: one row per trial x camera x marker of how well it was digitised."""

from pathlib import Path

from kinesync.io import provenance, read_parquet, read_parquet_metadata, write_csv, write_parquet
from kinesync.qc import tracks2d_summary
from kinesync.workflow import run_script


def main(snakemake):
    tables, n_frames = {}, {}
    for path in map(Path, snakemake.input):
        key = (path.parent.name, path.stem)
        tables[key] = read_parquet(path)
        n_frames[key] = read_parquet_metadata(path).get("n_frames", None)
    summary = tracks2d_summary(tables, n_frames={k: v for k, v in n_frames.items() if v is not None})
    inputs = {f"{p.parent.name}/{p.stem}": p for p in map(Path, snakemake.input)}
    write_parquet(summary, snakemake.output.parquet, metadata=provenance(config=None, inputs=inputs))
    write_csv(summary, snakemake.output.csv, float_format="%.4f")


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
