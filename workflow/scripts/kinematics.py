"""Rule kinematics: sagittal hip/knee/ankle angles, heel strikes and gait-cycle curves of one gait trial."""

from kinesync import kinematics, plots
from kinesync.io import provenance, read_parquet, write_parquet
from kinesync.workflow import run_script


def main(snakemake):
    trial = snakemake.params.trial
    points = read_parquet(snakemake.input.points)
    fps = trial["fps"][trial["reference"]]
    angles, cycles, summary, strikes = kinematics.kinematics_table(points, fps=fps)
    meta = provenance(
        config=None, inputs={"points": snakemake.input.points}, n_strides=int(cycles["stride"].nunique())
    )
    write_parquet(
        kinematics.kinematics_long(angles, cycles, summary, strikes), snakemake.output.table, metadata=meta
    )
    name = snakemake.wildcards.trial
    plots.save_figure(
        plots.plot_gait_cycles(summary, cycles, title=f"{name}: joint angles over the gait cycle"),
        snakemake.output.cycles,
    )
    plots.save_figure(
        plots.plot_joint_angles(angles, strikes["time_s"].to_numpy(), title=f"{name}: joint angles"),
        snakemake.output.angles,
    )


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
