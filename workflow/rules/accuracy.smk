# The 90 cm separation test over all rod trials of a study: one job per study.


rule accuracy:
    input:
        unpack(accuracy_inputs),
    output:
        stats="results/{study}/accuracy/separation.parquet",
        csv=report(
            "results/{study}/accuracy/separation.csv",
            caption="../report/separation.rst",
            category="Accuracy",
        ),
        lengths="results/{study}/accuracy/rod_lengths.parquet",
        tables="results/{study}/accuracy/tables.md",
        means=report(
            "results/{study}/accuracy/separation_means.png",
            caption="../report/separation_means.rst",
            category="Accuracy",
        ),
        walkway=report(
            "results/{study}/accuracy/error_along_walkway.png",
            caption="../report/error_along_walkway.rst",
            category="Accuracy",
        ),
    params:
        rods=accuracy_params,
        code=kw.code_hash("kinesync.accuracy", "kinesync.plots"),
    log:
        "results/{study}/logs/accuracy.log",
    benchmark:
        "results/{study}/benchmarks/accuracy.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/accuracy.py"
