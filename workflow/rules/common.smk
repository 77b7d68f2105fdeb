# Reads and validates the configuration and the study folders; offers the functions that build rule
# inputs and targets. Every check lives in kinesync.study / kinesync.workflow.
from snakemake.exceptions import WorkflowError
from snakemake.utils import validate

from kinesync import workflow as kw
from kinesync.errors import KinesyncError


validate(config, "../schemas/config.schema.yaml")
# jobs in their own environment (--sdm conda) import the same kinesync as this process
kw.expose_library_to_jobs()

try:
    STUDIES = kw.studies_from_config(config)
    DEMO = kw.demo_layout(config)
except KinesyncError as exc:
    raise WorkflowError(f"{type(exc).__name__}: {exc}") from None


wildcard_constraints:
    study=kw.NAME_PATTERN,
    trial=kw.NAME_PATTERN,
    camera=kw.NAME_PATTERN,


def study_of(wildcards):
    return STUDIES[wildcards.study]


def video(wildcards):
    return kw.rel(study_of(wildcards).video(wildcards.trial, wildcards.camera))


def digitise_inputs(wildcards):
    return kw.digitise_inputs(study_of(wildcards), wildcards.trial, wildcards.camera)


def digitise_params(wildcards):
    return kw.digitise_params(study_of(wildcards), wildcards.trial, wildcards.camera)


# Jobs that read manual tracks depend on neither the digitiser's settings nor its code.
DIGITISE_CODE = {
    "auto": kw.code_hash("kinesync.digitise", "kinesync.video", "kinesync.manual"),
    "manual": kw.code_hash("kinesync.manual", "kinesync.video"),
}


def _is_manual(wildcards):
    return kw.manual_tracks(study_of(wildcards), wildcards.trial, wildcards.camera) is not None


def digitise_settings(wildcards):
    return {} if _is_manual(wildcards) else config["digitise"]


def digitise_code(wildcards):
    return DIGITISE_CODE["manual" if _is_manual(wildcards) else "auto"]


def study_tracks2d(wildcards):
    return kw.tracks2d_paths(wildcards.study, study_of(wildcards), kinds=("gait", "rod"))


def all_targets():
    return kw.all_targets(STUDIES)


def calibrate_inputs(wildcards):
    return kw.calibrate_inputs(wildcards.study, study_of(wildcards))


def filter_params(wildcards):
    return kw.filter_params(study_of(wildcards), wildcards.trial, wildcards.camera)


def trial_inputs(wildcards):
    return kw.trial_inputs(wildcards.study, study_of(wildcards), wildcards.trial)


def trial_params(wildcards):
    return kw.trial_params(study_of(wildcards), wildcards.trial)


def reference_tracks(wildcards):
    return f"results/{wildcards.study}/tracks2d/{wildcards.trial}/{study_of(wildcards).reference}.parquet"


def accuracy_inputs(wildcards):
    return kw.accuracy_inputs(wildcards.study, study_of(wildcards))


def accuracy_params(wildcards):
    return kw.accuracy_params(study_of(wildcards))


def report_inputs(wildcards):
    return kw.report_inputs(wildcards.study, study_of(wildcards))


def report_params(wildcards):
    return kw.report_params(study_of(wildcards))


def calibration_video(wildcards):
    study = study_of(wildcards)
    return kw.rel(study.video(study.calibration_trial, wildcards.camera))
