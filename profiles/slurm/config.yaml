# Snakemake profile for a SLURM cluster (snakemake-executor-plugin-slurm; `pip install -e '.[cluster]'`).
# Use:  snakemake --profile profiles/slurm --configfile mystudies.yaml
# Resources are set per rule here, not in config/config.yaml. Jobs write their outputs through temporary files in
# the output folder itself (never in a shared /tmp), so node-local temporary directories are fine.
executor: slurm
jobs: 100
latency-wait: 60
retries: 1
rerun-incomplete: true
printshellcmds: false
default-resources:
  mem_mb: 2000
  runtime: 30          # minutes
  cpus_per_task: 1
  # slurm_partition: "<your partition>"
  # slurm_account: "<your account>"
set-resources:
  simulate_demo: {mem_mb: 4000, runtime: 30}
  digitise: {mem_mb: 1500, runtime: 60}       # streams the video: memory does not grow with its length
  calibrate: {mem_mb: 1000, runtime: 10}
  filter: {mem_mb: 3000, runtime: 15}         # 101 samples per frame interval per marker
  sync: {mem_mb: 4000, runtime: 30}
  reconstruct: {mem_mb: 4000, runtime: 15}
  accuracy: {mem_mb: 2000, runtime: 10}
  kinematics: {mem_mb: 1000, runtime: 10}
  report: {mem_mb: 2000, runtime: 10}
  tracks2d_summary: {mem_mb: 1000, runtime: 5}
