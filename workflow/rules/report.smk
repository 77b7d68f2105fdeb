# The self-contained HTML report of a study: one job per study.


rule report:
    input:
        unpack(report_inputs),
    output:
        report(
            "results/{study}/report.html",
            caption="../report/report.rst",
            category="Report",
        ),
    params:
        study=report_params,
        code=kw.code_hash("kinesync.report", "kinesync.accuracy", "kinesync.plots"),
    log:
        "results/{study}/logs/report.log",
    benchmark:
        "results/{study}/benchmarks/report.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/report.py"
