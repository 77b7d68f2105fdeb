# Sub-frame synchronisation: one job per trial (every non-reference camera against the reference).


rule sync:
    input:
        unpack(trial_inputs),
    output:
        "results/{study}/sync/{trial}.json",
    params:
        trial=trial_params,
        settings=config["sync"],
        code=kw.code_hash("kinesync.sync", "kinesync.filtering", "kinesync.dlt"),
    log:
        "results/{study}/logs/sync/{trial}.log",
    benchmark:
        "results/{study}/benchmarks/sync/{trial}.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/sync.py"
