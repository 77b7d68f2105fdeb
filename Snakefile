# kinesync: 3D gait kinematics from unsynchronised cameras.
# This file only wires: configuration, rule files, and the final targets. Logic lives in the library
# (src/kinesync); rule scripts in workflow/scripts are thin adapters.
from snakemake.utils import min_version

min_version("8.20")


configfile: "config/config.yaml"


include: "workflow/rules/common.smk"
include: "workflow/rules/simulate.smk"
include: "workflow/rules/digitise.smk"
include: "workflow/rules/calibrate.smk"
include: "workflow/rules/filter.smk"
include: "workflow/rules/sync.smk"
include: "workflow/rules/reconstruct.smk"
include: "workflow/rules/accuracy.smk"
include: "workflow/rules/kinematics.smk"
include: "workflow/rules/report.smk"
include: "workflow/rules/export.smk"


rule all:
    input:
        all_targets(),
    default_target: True
