"""Support for the Snakemake workflow: study discovery, code hashes, logging of rule scripts.

Nothing here computes results; it connects the configuration and the rule scripts to the library.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import logging
import sys
import traceback
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from kinesync.errors import ConfigError, KinesyncError
from kinesync.manual import find_digitised
from kinesync.study import Study, Trial, check_files, layout_from_dicts, load_layout

__all__ = [
    "NAME_PATTERN",
    "accuracy_inputs",
    "accuracy_params",
    "all_targets",
    "report_inputs",
    "report_params",
    "calibrate_inputs",
    "filter_params",
    "trial_inputs",
    "trial_params",
    "code_hash",
    "module_closure",
    "demo_layout",
    "demo_outputs",
    "demo_plan",
    "expose_library_to_jobs",
    "digitise_inputs",
    "digitise_params",
    "manual_tracks",
    "rel",
    "run_script",
    "studies_from_config",
    "tracks2d_paths",
]

#: Wildcard pattern of study, trial and camera names (no dots, no slashes).
NAME_PATTERN = "[A-Za-z0-9][A-Za-z0-9_-]*"

log = logging.getLogger("kinesync")

KINDS_ALL = ("calibration", "gait", "rod")


def _module_path(name: str) -> Path | None:
    """The source of kinesync module ``name`` (``x.py`` or ``x/__init__.py``), or None; imports nothing."""
    parts = name.split(".")
    if parts[0] != "kinesync":
        return None
    base = Path(__file__).resolve().parent.joinpath(*parts[1:])
    for cand in (base / "__init__.py", base.with_suffix(".py")):
        if cand.is_file():
            return cand
    return None


def _module_files(name: str) -> list[Path]:
    """Source files of a kinesync module (a package: all its .py files)."""
    src = _module_path(name)
    if src is None:
        raise ConfigError(f"code_hash: no kinesync module {name!r}")
    if src.name == "__init__.py" and name != "kinesync":
        return sorted(src.parent.rglob("*.py"))
    return [src]


def _kinesync_imports(path: Path) -> frozenset[str]:
    """Names of the kinesync modules a source file imports (``import kinesync.x``, ``from kinesync[.x]
    import y``; a ``y`` that is a module counts too)."""
    st = path.stat()
    return _parse_imports(path, st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=512)
def _parse_imports(path: Path, _mtime_ns: int, _size: int) -> frozenset[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_bytes(), filename=str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "kinesync"}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != "kinesync":
                continue
            found.add(node.module)
            subs = (f"{node.module}.{a.name}" for a in node.names)
            found |= {m for m in subs if _module_path(m) is not None}
    # importing kinesync.a.b runs kinesync/a/__init__.py too
    found |= {".".join(m.split(".")[:i]) for m in found for i in range(2, m.count(".") + 1)}
    return frozenset(found)


def module_closure(*modules: str) -> list[str]:
    """The named kinesync modules and every kinesync module they import, directly or not (sorted).

    Read from the sources with :mod:`ast`; nothing is imported (so the Snakefile stays fast to parse).
    """
    todo = list({"kinesync", *modules})
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        for f in _module_files(name):
            todo += [m for m in _kinesync_imports(f) if m not in seen]
    return sorted(seen)


def code_hash(*modules: str) -> str:
    """SHA-256 (first 16 hex digits) of the source of the named kinesync modules and all they import.

    A rule passes this as a param, so that editing a library module it uses, directly or through an
    import, reruns the rule (Snakemake itself tracks only the script file). Always includes
    ``kinesync.io`` (the writers) and the package ``__init__`` (its version). The modules are not imported
    (see :func:`module_closure`).
    """
    h = hashlib.sha256()
    files = sorted({f for name in module_closure("kinesync.io", *modules) for f in _module_files(name)})
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def demo_plan(demo: Mapping[str, Any]):
    """The simulation config and plan of the demo study described by the ``demo`` config section."""
    from kinesync import simulate

    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in demo.items() if k != "path"}
    try:
        cfg = simulate.SimulationConfig(**fields)
    except TypeError as exc:
        raise ConfigError(f"config: demo: {exc}") from None
    return cfg, simulate.plan_study(cfg)


def studies_from_config(config: Mapping[str, Any], *, workdir: str | Path = ".") -> dict[str, Study]:
    """The studies the workflow runs on, as validated layouts.

    A study whose path is the ``demo.path`` of the config is simulated by the workflow: its layout comes
    from the simulation plan (cheap, nothing is rendered) until the folder exists. Every other study is
    read from disk and its files are checked now, so that a bad study fails before any job runs.
    """
    workdir = Path(workdir)
    studies: dict[str, Study] = {}
    demo = config.get("demo") or {}
    demo_path = (workdir / demo["path"]).resolve() if demo.get("path") else None
    for name, path in (config.get("studies") or {}).items():
        root = (workdir / str(path)).resolve()
        if demo_path is not None and root == demo_path:
            study = demo_layout(config, workdir=workdir)
        else:
            if not root.is_dir():
                raise ConfigError(f"config: studies.{name}: study folder '{path}' not found")
            study = load_layout(root)
            check_files(study)
        studies[str(name)] = study
    if not studies:
        raise ConfigError("config: 'studies' is empty; give at least one NAME: PATH")
    return studies


def run_script(snakemake: Any, body: Callable[[Any], None]) -> None:
    """Run a rule script's `body` with logging to the rule's log file and readable errors.

    Known errors (:class:`~kinesync.errors.KinesyncError`) are logged and printed as one line and the job
    exits with status 1; anything else is logged with its traceback and re-raised.
    """
    log_path = Path(snakemake.log[0]) if len(snakemake.log) else None
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(log_path, mode="w", encoding="utf-8"))
    logging.basicConfig(
        level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", handlers=handlers, force=True
    )
    logging.captureWarnings(True)
    try:
        body(snakemake)
    except KinesyncError as exc:
        log.error("%s: %s", type(exc).__name__, exc)
        raise SystemExit(1) from None
    except Exception:
        log.error("unexpected error:\n%s", traceback.format_exc())
        raise


def rel(path: str | Path, *, start: str | Path = ".") -> str:
    """`path` relative to `start` when it lies inside it (Snakemake prefers relative paths), else absolute."""
    p = Path(path).absolute()
    base = Path(start).absolute()
    return str(p.relative_to(base)) if p.is_relative_to(base) else str(p)


def demo_layout(config: Mapping[str, Any], *, workdir: str | Path = ".") -> Study:
    """Layout of the demo study that rule ``simulate_demo`` writes (from the plan, nothing rendered)."""
    demo = config["demo"]
    _, plan = demo_plan(demo)
    trials = [Trial(t.name, t.kind, t.orientation) for t in plan.trials]
    return layout_from_dicts((Path(workdir) / demo["path"]).absolute(), plan.study, trials)


def demo_outputs(study: Study) -> list[str]:
    """Every file of the demo study folder except ``truth/`` (declared as a directory)."""
    files = [
        study.root / "study.yaml",
        study.root / "trials.tsv",
        study.control_points_path,
        study.clicks_path,
    ]
    files += [study.root / "raw" / t.name / f"{c}.avi" for t in study.trials for c in study.cameras]
    return [rel(f) for f in files]


def manual_tracks(study: Study, trial: str, camera: str) -> Path | None:
    """The manual tracks file (``digitised/<trial>/<camera>.csv``) that replaces automatic digitisation of a
    gait or rod trial x camera, or None (always None for the calibration trial, which uses its clicks)."""
    if study.trial(trial).kind == "calibration":
        return None
    return find_digitised(study.root, trial, camera)


def digitise_inputs(study: Study, trial: str, camera: str) -> dict[str, str]:
    """Inputs of one digitisation job: the video, plus clicks and control points for the calibration.

    With manual tracks the job reads those instead (key ``digitised``); the video is then an input only
    when the DLTdv coordinates count rows from the bottom and the video exists (its height is needed).
    """
    study_yaml = rel(study.root / "study.yaml")
    manual = manual_tracks(study, trial, camera)
    if manual is not None:
        inputs = {"digitised": rel(manual), "study_yaml": study_yaml}
        video = study.video(trial, camera)
        if study.raw.get("dltdv_origin") == "bottom-left" and video.exists():
            inputs["video"] = rel(video)
        return inputs
    inputs = {"video": rel(study.video(trial, camera)), "study_yaml": study_yaml}
    if study.trial(trial).kind == "calibration":
        inputs["clicks"] = rel(study.clicks_path)
    return inputs


def digitise_params(study: Study, trial: str, camera: str) -> dict[str, Any]:
    """What a digitisation job needs to know of its study (plain types, so Snakemake can hash it).

    An interlaced camera's gait and rod jobs get ``interlaced`` (its field order). A job with manual tracks
    also gets ``manual``: the camera's 1-based number in ``cameras`` (its column
    set in a multi-camera DLTdv file), the DLTdv origin and the image height from ``image_size`` (or None).
    """
    t = study.trial(trial)
    params: dict[str, Any] = {
        "name": study.name,
        "kind": t.kind,
        "markers": study.markers_of(trial),
        "fps": study.fps[camera],
        "camera": camera,
        "trial": trial,
        "n_cameras": len(study.cameras),
    }
    fields = study.interlaced.get(camera) if t.kind != "calibration" else None
    if fields is not None:  # only when set: the params (and so the jobs) of progressive studies unchanged
        params["interlaced"] = fields
    if manual_tracks(study, trial, camera) is not None:
        size = (study.raw.get("image_size") or {}).get(camera)
        params["manual"] = {
            "camera_index": study.cameras.index(camera) + 1,
            "origin": str(study.raw.get("dltdv_origin", "top-left")),
            "height_px": int(size[1]) if size else None,
        }
    return params


def tracks2d_paths(name: str, study: Study, *, kinds: tuple[str, ...] = KINDS_ALL) -> list[str]:
    """Paths of the 2D track tables of every trial of the given kinds and every camera."""
    return [
        f"results/{name}/tracks2d/{t.name}/{c}.parquet"
        for t in study.trials_of(*kinds)
        for c in study.cameras
    ]


def calibrate_inputs(name: str, study: Study) -> dict[str, Any]:
    """Inputs of a calibration job: every camera's matched clicks (for leave-one-out) and control points."""
    calib = study.calibration_trial
    return {
        "tracks": [f"results/{name}/tracks2d/{calib}/{c}.parquet" for c in study.cameras],
        "control_points": rel(study.control_points_path),
    }


def filter_params(study: Study, trial: str, camera: str) -> dict[str, Any]:
    """What a filter job needs to know of its study."""
    t = study.trial(trial)
    return {
        "kind": t.kind,
        "markers": study.markers_of(trial),
        "fps": study.rates[camera],
        "reference_fps": study.rates[study.reference],
        "n_cameras": len(study.cameras),
    }


def trial_inputs(name: str, study: Study, trial: str) -> dict[str, Any]:
    """Inputs of the per-trial jobs (sync, 3D): every camera's filtered track and calibration."""
    return {
        "filtered": [f"results/{name}/filtered/{trial}/{c}.parquet" for c in study.cameras],
        "calibrations": [f"results/{name}/calibration/{c}.json" for c in study.cameras],
    }


#: The gait markers whose labels the digitiser takes from their image geometry (heel behind, toe ahead
#: along the walking direction, ankle the remaining one), which a view from the front or behind can
#: permute: sync and reconstruction try their permutations (``sync.permute_foot_labels``,
#: ``reconstruct.resolve_foot_labels``).
FOOT_MARKERS = ("ankle", "heel", "toe")


def trial_params(study: Study, trial: str) -> dict[str, Any]:
    """What a per-trial job needs to know of its study (cameras in the order of the inputs)."""
    t = study.trial(trial)
    return {
        "kind": t.kind,
        "orientation": t.orientation,
        "markers": study.markers_of(trial),
        "cameras": list(study.cameras),
        "reference": study.reference,
        "fps": dict(study.rates),
        "rod_length_mm": study.rod_length_mm,
        "swap_pairs": [list(study.rod_markers)] if t.kind == "rod" else [],
        "label_groups": [list(FOOT_MARKERS)] if t.kind == "gait" else [],
    }


def accuracy_inputs(name: str, study: Study) -> dict[str, list[str]]:
    """Inputs of the separation test: the 3D variants of every rod trial."""
    return {
        "variants": [f"results/{name}/points3d_variants/{t.name}.parquet" for t in study.trials_of("rod")]
    }


def accuracy_params(study: Study) -> dict[str, Any]:
    """Rod trials (in input order) with their orientation, and the true rod length."""
    rods = study.trials_of("rod")
    return {
        "trials": [t.name for t in rods],
        "orientations": [t.orientation for t in rods],
        "length_mm": study.rod_length_mm,
        "markers": list(study.rod_markers),
    }


def report_inputs(name: str, study: Study) -> dict[str, list[str]]:
    """Everything the study report shows."""
    motion = [t.name for t in study.motion_trials]
    gait = [t.name for t in study.trials_of("gait")]
    inputs = {
        "calibrations": [f"results/{name}/calibration/{c}.json" for c in study.cameras],
        "syncs": [f"results/{name}/sync/{t}.json" for t in motion],
        "points": [f"results/{name}/points3d/{t}.parquet" for t in motion],
        "tracks_summary": [f"results/{name}/summary/tracks2d.parquet"],
        "kinematics": [f"results/{name}/kinematics/{t}.parquet" for t in gait],
        "kinematics_figures": [f"results/{name}/kinematics/{t}_cycles.png" for t in gait],
        "accuracy": [],
        "accuracy_figures": [],
    }
    if study.trials_of("rod"):
        inputs["accuracy"] = [f"results/{name}/accuracy/separation.parquet"]
        inputs["accuracy_figures"] = [
            f"results/{name}/accuracy/separation_means.png",
            f"results/{name}/accuracy/error_along_walkway.png",
        ]
    return inputs


def report_params(study: Study) -> dict[str, Any]:
    """What the report needs to know of the study (trial names in input order, cameras, image rates, the
    interlaced cameras' field orders)."""
    params: dict[str, Any] = {
        "name": study.name,
        "cameras": list(study.cameras),
        "fps": dict(study.rates),
        "motion_trials": [t.name for t in study.motion_trials],
        "gait_trials": [t.name for t in study.trials_of("gait")],
        "rod_length_mm": study.rod_length_mm,
    }
    interlaced = {c: v for c, v in study.interlaced.items() if v}
    if interlaced:  # only when set: the report jobs of progressive studies unchanged
        params["interlaced"] = interlaced
    return params


def all_targets(studies: Mapping[str, Study]) -> list[str]:
    """The final outputs of the workflow for every study."""
    targets: list[str] = []
    for name, study in studies.items():
        targets += tracks2d_paths(name, study)
        targets.append(f"results/{name}/summary/tracks2d.parquet")
        targets += [f"results/{name}/calibration/{c}.json" for c in study.cameras]
        for t in study.motion_trials:
            targets += [f"results/{name}/points3d/{t.name}.parquet", f"results/{name}/sync/{t.name}.json"]
        if study.trials_of("rod"):
            targets.append(f"results/{name}/accuracy/separation.parquet")
        targets += [f"results/{name}/kinematics/{t.name}.parquet" for t in study.trials_of("gait")]
        for t in study.motion_trials:
            targets += [f"results/{name}/export/{t.name}.c3d", f"results/{name}/export/{t.name}.trc"]
        for c in study.cameras:
            targets += [f"results/{name}/export/dlt/{sub}{c}.csv" for sub in ("", "dltdv8/", "argus/")]
        targets.append(f"results/{name}/report.html")
    return targets


def materialise_demo(demo: Mapping[str, Any], root: str | Path) -> None:
    """Simulate the demo study into a sibling build folder, then move its files into `root`.

    Snakemake creates the output folders before the job starts, so the study cannot be renamed into place
    as a whole; each file is moved with an atomic rename instead (the truth folder as one rename).
    """
    import shutil

    from kinesync import simulate

    cfg, _ = demo_plan(demo)
    root = Path(root)
    build = root.parent / f".{root.name}.build"
    if build.exists():
        shutil.rmtree(build)
    simulate.simulate_study(build, cfg)
    try:
        for src in sorted(build.rglob("*")):
            rel_path = src.relative_to(build)
            if rel_path.parts[0] == "truth" or src.is_dir():
                continue
            dst = root / rel_path
            dst.parent.mkdir(parents=True, exist_ok=True)
            src.replace(dst)
        truth = root / "truth"
        if truth.exists():
            shutil.rmtree(truth)
        (build / "truth").replace(truth)
    finally:
        shutil.rmtree(build, ignore_errors=True)


def expose_library_to_jobs() -> None:
    """Put the folder holding this kinesync package first on ``PYTHONPATH`` for the jobs Snakemake starts.

    With ``--sdm conda`` a rule's script runs in the environment of ``envs/kinesync.yaml``, which holds the
    pinned dependencies but not kinesync itself; this makes the jobs import the library the workflow was
    planned with.
    """
    import os

    src = str(Path(__file__).resolve().parents[1])
    parts = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and p != src]
    os.environ["PYTHONPATH"] = os.pathsep.join([src, *parts])
