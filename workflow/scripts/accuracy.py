"""Rule accuracy: the 90 cm separation test over the study's rod trials, its tables and figures."""

import pandas as pd

from kinesync import accuracy, plots
from kinesync.io import provenance, read_parquet, write_csv, write_parquet, write_text
from kinesync.workflow import run_script


def main(snakemake):
    rods = snakemake.params.rods
    lengths = pd.concat(
        [
            accuracy.rod_lengths(read_parquet(p), markers=rods["markers"], orientation=o, trial=t, source=p)
            for p, o, t in zip(snakemake.input.variants, rods["orientations"], rods["trials"], strict=True)
        ],
        ignore_index=True,
    )
    stats = accuracy.separation_stats(lengths, true_length_mm=rods["length_mm"])
    meta = provenance(config=rods, inputs=dict(zip(rods["trials"], snakemake.input.variants, strict=True)))
    write_parquet(stats, snakemake.output.stats, metadata=meta)
    write_parquet(lengths, snakemake.output.lengths, metadata=meta)
    write_csv(stats, snakemake.output.csv, float_format="%.3f")
    write_text(accuracy.report_markdown(stats), snakemake.output.tables)
    plots.save_figure(
        plots.plot_separation_means(stats, true_length_mm=rods["length_mm"]), snakemake.output.means
    )
    plots.save_figure(
        plots.plot_error_along_walkway(lengths, true_length_mm=rods["length_mm"]), snakemake.output.walkway
    )


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
