# DLT calibration: one job per camera (the leave-one-out 3D error uses every camera's clicks).


rule calibrate:
    input:
        unpack(calibrate_inputs),
    output:
        "results/{study}/calibration/{camera}.json",
    params:
        settings=config["calibration"],
        code=kw.code_hash("kinesync.dlt"),
    log:
        "results/{study}/logs/calibrate/{camera}.log",
    benchmark:
        "results/{study}/benchmarks/calibrate/{camera}.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/calibrate.py"
