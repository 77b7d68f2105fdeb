# Filtering and upsampling of every 2D track: one job per trial x camera.


rule filter:
    input:
        tracks="results/{study}/tracks2d/{trial}/{camera}.parquet",
        # the gait-cycle cut-off (cutoff_mode: harmonic) is estimated once per trial, from the reference
        reference=reference_tracks,
    output:
        "results/{study}/filtered/{trial}/{camera}.parquet",
    params:
        trial=filter_params,
        settings=config["filter"],
        code=kw.code_hash("kinesync.filtering"),
    log:
        "results/{study}/logs/filter/{trial}/{camera}.log",
    benchmark:
        "results/{study}/benchmarks/filter/{trial}/{camera}.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/filter.py"
