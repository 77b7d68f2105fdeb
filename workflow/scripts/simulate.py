"""Rule simulate_demo: write the simulated demo study folder."""

from pathlib import Path

from kinesync.workflow import materialise_demo, run_script


def main(snakemake):
    materialise_demo(snakemake.params.settings, Path(snakemake.output.truth).parent)


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
