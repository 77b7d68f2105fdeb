"""Rule sync: sub-frame clock offset of every non-reference camera against the reference."""

from kinesync.dlt import from_dict
from kinesync.io import provenance, read_json, read_parquet, read_parquet_metadata, write_json
from kinesync.sync import estimate_offsets
from kinesync.workflow import run_script


def main(snakemake):
    settings, trial = snakemake.params.settings, snakemake.params.trial
    cameras = trial["cameras"]
    filtered = {c: read_parquet(p) for c, p in zip(cameras, snakemake.input.filtered, strict=True)}
    calibrations = {
        c: from_dict(read_json(p), source=p)
        for c, p in zip(cameras, snakemake.input.calibrations, strict=True)
    }
    result = estimate_offsets(
        filtered,
        calibrations,
        reference=trial["reference"],
        fps=trial["fps"],
        markers=trial["markers"],
        method=settings["method"],
        search_s=settings["search_s"],
        swap_pairs=[tuple(p) for p in trial["swap_pairs"]],
        label_groups=[tuple(g) for g in trial["label_groups"]] if settings["permute_foot_labels"] else [],
        drift=settings["estimate_drift"],
        max_drift=settings["max_drift"],
        all_pairs=settings["all_pairs"],
        cutoff_hz=read_parquet_metadata(snakemake.input.filtered[0]).get("cutoff_hz") or 6.0,
        source=f"trial '{snakemake.wildcards.trial}' of study '{snakemake.wildcards.study}'",
    )
    doc = result.to_dict()
    doc["provenance"] = provenance(
        config=settings,
        inputs={
            **{f"filtered_{c}": p for c, p in zip(cameras, snakemake.input.filtered, strict=True)},
            **{f"calibration_{c}": p for c, p in zip(cameras, snakemake.input.calibrations, strict=True)},
        },
    )
    write_json(doc, snakemake.output[0])


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
