# DLT 3D reconstruction at the reference camera's frame times: one job per trial, with the accuracy-test
# variants (synchronised or whole-frame aligned x filtered or unfiltered) in a second table.


rule reconstruct:
    input:
        unpack(trial_inputs),
        sync="results/{study}/sync/{trial}.json",
    output:
        points="results/{study}/points3d/{trial}.parquet",
        variants="results/{study}/points3d_variants/{trial}.parquet",
    params:
        trial=trial_params,
        settings=config["reconstruct"],
        code=kw.code_hash("kinesync.reconstruct", "kinesync.filtering", "kinesync.dlt"),
    log:
        "results/{study}/logs/reconstruct/{trial}.log",
    benchmark:
        "results/{study}/benchmarks/reconstruct/{trial}.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/reconstruct.py"
