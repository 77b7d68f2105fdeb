# Sagittal joint angles, heel strikes and gait-cycle curves: one job per gait trial.


rule kinematics:
    input:
        points="results/{study}/points3d/{trial}.parquet",
    output:
        table="results/{study}/kinematics/{trial}.parquet",
        cycles=report(
            "results/{study}/kinematics/{trial}_cycles.png",
            caption="../report/gait_cycles.rst",
            category="Kinematics",
            subcategory="{trial}",
        ),
        angles=report(
            "results/{study}/kinematics/{trial}_angles.png",
            caption="../report/joint_angles.rst",
            category="Kinematics",
            subcategory="{trial}",
        ),
    params:
        trial=trial_params,
        code=kw.code_hash("kinesync.kinematics", "kinesync.plots"),
    log:
        "results/{study}/logs/kinematics/{trial}.log",
    benchmark:
        "results/{study}/benchmarks/kinematics/{trial}.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/kinematics.py"
