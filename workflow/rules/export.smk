# Exports for other tools (kinesync.export): C3D + OpenSim TRC per motion trial, DLT coefficient CSVs per
# camera in the kinesync, DLTdv8 and Argus pixel conventions. Lab frame unchanged (X walking, Y up, Z lateral).
# Needs calibration_video(wildcards) from common.smk (the calibration trial's video of the camera).


rule export:
    input:
        points="results/{study}/points3d/{trial}.parquet",
    output:
        c3d="results/{study}/export/{trial}.c3d",
        trc="results/{study}/export/{trial}.trc",
    params:
        trial=trial_params,
        code=kw.code_hash("kinesync.export"),
    log:
        "results/{study}/logs/export/{trial}.log",
    benchmark:
        "results/{study}/benchmarks/export/{trial}.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/export.py"


rule export_dlt:
    input:
        calibration="results/{study}/calibration/{camera}.json",
        video=calibration_video,  # common.smk; the image height is needed for the Argus flip
    output:
        kinesync="results/{study}/export/dlt/{camera}.csv",
        dltdv8="results/{study}/export/dlt/dltdv8/{camera}.csv",
        argus="results/{study}/export/dlt/argus/{camera}.csv",
    params:
        code=kw.code_hash("kinesync.export", "kinesync.dlt", "kinesync.video"),
    log:
        "results/{study}/logs/export_dlt/{camera}.log",
    benchmark:
        "results/{study}/benchmarks/export_dlt/{camera}.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/export_dlt.py"
