# Digitisation: one job per trial x camera (the calibration trial gives one row per control point); manual
# tracks digitised/<trial>/<camera>.csv of the study replace the video of a gait or rod trial (kinesync.manual).


rule digitise:
    input:
        unpack(digitise_inputs),
    output:
        "results/{study}/tracks2d/{trial}/{camera}.parquet",
    params:
        study=digitise_params,
        settings=digitise_settings,
        code=digitise_code,
    log:
        "results/{study}/logs/digitise/{trial}/{camera}.log",
    benchmark:
        "results/{study}/benchmarks/digitise/{trial}/{camera}.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/digitise.py"


rule tracks2d_summary:
    input:
        study_tracks2d,
    output:
        parquet="results/{study}/summary/tracks2d.parquet",
        csv="results/{study}/summary/tracks2d.csv",
    params:
        code=kw.code_hash("kinesync.qc"),
    log:
        "results/{study}/logs/tracks2d_summary.log",
    benchmark:
        "results/{study}/benchmarks/tracks2d_summary.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/tracks2d_summary.py"
