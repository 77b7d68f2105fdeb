# The demo study is simulated by the workflow itself (no large binaries in git).


rule simulate_demo:
    input:
        # a recorded walk that the gait trials follow (demo.gait_trc), or nothing
        recorded_walk=[config["demo"]["gait_trc"]] if config["demo"].get("gait_trc") else [],
    output:
        kw.demo_outputs(DEMO),
        truth=directory(kw.rel(DEMO.root / "truth")),
    params:
        settings=config["demo"],
        code=kw.code_hash("kinesync.simulate", "kinesync.sim"),
    log:
        "results/logs/simulate_demo.log",
    benchmark:
        "results/benchmarks/simulate_demo.tsv"
    conda:
        "../../envs/kinesync.yaml"
    script:
        "../scripts/simulate.py"
