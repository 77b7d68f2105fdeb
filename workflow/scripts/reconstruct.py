"""Rule reconstruct: DLT triangulation at the reference frame times, and the accuracy-test variants."""

from kinesync.dlt import from_dict
from kinesync.io import provenance, read_json, read_parquet, write_parquet
from kinesync.reconstruct import reconstruct_trial, reconstruct_variants
from kinesync.workflow import run_script


def main(snakemake):
    settings, trial = snakemake.params.settings, snakemake.params.trial
    cameras = trial["cameras"]
    filtered = {c: read_parquet(p) for c, p in zip(cameras, snakemake.input.filtered, strict=True)}
    calibrations = {
        c: from_dict(read_json(p), source=p)
        for c, p in zip(cameras, snakemake.input.calibrations, strict=True)
    }
    sync = read_json(snakemake.input.sync)
    kwargs = {
        "reference": trial["reference"],
        "fps": trial["fps"],
        "markers": trial["markers"],
        "swaps": sync.get("swapped", {}),
        "drift": sync.get("drift") or None,
        "min_cameras": settings["min_cameras"],
        "label_groups": [tuple(g) for g in trial["label_groups"]] if settings["resolve_foot_labels"] else [],
        "swap_groups": [tuple(p) for p in trial["swap_pairs"]] if settings["resolve_rod_labels"] else [],
        "reject_outliers": settings["reject_outlier_cameras"],
        "prefer_measured": settings["prefer_measured"],
        "max_residual_factor": settings["max_residual_factor"],
        "max_residual_min_px": settings["max_residual_min_px"],
        "max_residual_group_factor": settings["max_residual_group_factor"],
        "drop_orphan_fills": settings["drop_orphan_fills"],
        "fill_weight": settings["fill_weight"],
        "source": f"trial '{snakemake.wildcards.trial}' of study '{snakemake.wildcards.study}'",
    }
    points = reconstruct_trial(filtered, calibrations, sync["offsets_s"], **kwargs)
    variants = reconstruct_variants(filtered, calibrations, sync["offsets_s"], **kwargs)
    meta = provenance(
        config=settings,
        inputs={
            "sync": snakemake.input.sync,
            **{f"filtered_{c}": p for c, p in zip(cameras, snakemake.input.filtered, strict=True)},
            **{f"calibration_{c}": p for c, p in zip(cameras, snakemake.input.calibrations, strict=True)},
        },
        offsets_s=sync["offsets_s"],
    )
    write_parquet(points, snakemake.output.points, metadata=meta)
    write_parquet(variants, snakemake.output.variants, metadata=meta)


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
