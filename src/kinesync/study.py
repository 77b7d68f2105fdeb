"""Reading and validating study folders.

A study folder holds::

    <study>/
      study.yaml             name, cameras (first = reference clock), fps, interlaced, calibration, markers,
                             rod
      control_points.csv     point,X,Y,Z in mm, lab frame (X walking direction, Y up, Z lateral)
      calibration_clicks.csv camera,point,u,v in px (approximate clicks of each control point)
      trials.tsv             trial <TAB> kind (calibration|gait|rod) <TAB> orientation (rods only)
      raw/<trial>/<camera>.avi   (or .mp4 / .mov / .mkv)
      digitised/<trial>/<camera>.csv   optional manual tracks, used instead of the video (kinesync.manual)

Two levels of checking exist. :func:`load_layout` reads only ``study.yaml`` and ``trials.tsv`` (what the
workflow needs to build its job graph) and :func:`layout_from_dicts` builds the same object from a plan (for
a study that a rule will simulate). :func:`check_files` then reads the CSV files and checks that every
video exists; :func:`load_study` does both. Every problem raises :class:`~kinesync.errors.StudyError`
with the file and, where it helps, the line.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pandas as pd
import yaml

from kinesync.errors import StudyError
from kinesync.manual import DIGITISED_DIR, find_digitised

__all__ = [
    "KINDS",
    "ORIENTATIONS",
    "VIDEO_SUFFIXES",
    "Study",
    "Trial",
    "check_files",
    "layout_from_dicts",
    "load_layout",
    "load_study",
    "read_clicks",
    "read_control_points",
    "resolve_inside",
    "validate_with_defaults",
]

KINDS = ("calibration", "gait", "rod")
ORIENTATIONS = ("vertical", "progressional", "lateral")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv")
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")


@dataclass(frozen=True)
class Trial:
    """One row of ``trials.tsv``."""

    name: str
    kind: str
    orientation: str | None = None


@dataclass(frozen=True)
class Study:
    """A validated study layout.

    Attributes
    ----------
    name : str
        Study name from ``study.yaml``.
    root : Path
        The study folder (absolute, symlinks resolved).
    cameras : list of str
        Camera names; ``cameras[0]`` is the reference clock.
    fps : dict of str to float
        Frame rate of each camera in Hz (the video's).
    interlaced : dict of str to str or None
        Each camera's field order ("top_first", "bottom_first"), None for progressive video.
    markers : list of str
        Gait marker names.
    rod_markers : list of str
        The two rod-end marker names.
    rod_length_mm : float
        True distance between the rod markers in mm.
    calibration_trial : str
        Name of the calibration trial.
    control_points_path, clicks_path : Path
        Absolute paths of the control-point and click tables.
    trials : list of Trial
        Every trial in file order, the calibration trial included.
    """

    name: str
    root: Path
    cameras: list[str]
    fps: dict[str, float]
    markers: list[str]
    rod_markers: list[str]
    rod_length_mm: float
    calibration_trial: str
    control_points_path: Path
    clicks_path: Path
    trials: list[Trial]
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    interlaced: dict[str, str | None] = field(default_factory=dict)

    @property
    def rates(self) -> dict[str, float]:
        """Images per second of each camera's gait and rod tracks, Hz: its fps, twice it when interlaced
        (the fields are digitised as images). What the filter, sync and reconstruction take as rate."""
        return {c: self.fps[c] * (2.0 if self.interlaced.get(c) else 1.0) for c in self.cameras}

    @property
    def reference(self) -> str:
        """The reference camera (the first one)."""
        return self.cameras[0]

    def trial(self, name: str) -> Trial:
        """Return the trial called `name` (StudyError if unknown)."""
        for t in self.trials:
            if t.name == name:
                return t
        raise StudyError(f"study '{self.name}': no trial '{name}' in trials.tsv")

    def trials_of(self, *kinds: str) -> list[Trial]:
        """Trials whose kind is one of `kinds`, in file order."""
        return [t for t in self.trials if t.kind in kinds]

    @property
    def motion_trials(self) -> list[Trial]:
        """Gait and rod trials (everything but the calibration)."""
        return self.trials_of("gait", "rod")

    def markers_of(self, trial: str) -> list[str]:
        """Marker names that the trial's kind carries."""
        kind = self.trial(trial).kind
        if kind == "gait":
            return list(self.markers)
        if kind == "rod":
            return list(self.rod_markers)
        return []

    def video(self, trial: str, camera: str) -> Path:
        """Path of the raw video of `trial` seen by `camera`.

        The first of ``raw/<trial>/<camera>`` + ``.avi``, ``.mp4``, ``.mov``, ``.mkv`` that exists, else the
        ``.avi`` name (so that a workflow can declare it as the output of a rule that makes it).
        """
        base = self.root / "raw" / trial
        for suffix in VIDEO_SUFFIXES:
            p = base / f"{camera}{suffix}"
            if p.exists():
                return resolve_inside(self.root, p.relative_to(self.root), what=f"video of {trial}/{camera}")
        return base / f"{camera}.avi"


def _schema(name: str) -> dict:
    text = resources.files("kinesync").joinpath("schemas", name).read_text(encoding="utf-8")
    return yaml.safe_load(text)


def _extend_with_default(validator_class):
    validate_properties = validator_class.VALIDATORS["properties"]

    def set_defaults(validator, properties, instance, schema):
        if isinstance(instance, dict):
            for prop, sub in properties.items():
                if isinstance(sub, dict) and "default" in sub and prop not in instance:
                    instance[prop] = _copy(sub["default"])
        yield from validate_properties(validator, properties, instance, schema)

    return jsonschema.validators.extend(validator_class, {"properties": set_defaults})


def _copy(value: Any) -> Any:
    return yaml.safe_load(yaml.safe_dump(value))


_DefaultValidator = _extend_with_default(jsonschema.Draft202012Validator)


def validate_with_defaults(instance: dict, schema: dict, *, source: str) -> dict:
    """Validate `instance` against a JSON schema, filling defaults in place.

    Parameters
    ----------
    instance : dict
        The parsed YAML/JSON document; defaults are inserted into it.
    schema : dict
        A JSON schema (draft 2020-12) whose ``default`` keywords give the defaults.
    source : str
        Name of the file, used in the error message.

    Returns
    -------
    dict
        `instance`, with defaults filled.

    Raises
    ------
    StudyError
        Naming `source`, the location inside it and the problem, for the first error found.
    """
    if not isinstance(instance, dict):
        raise StudyError(f"{source}: expected a mapping at the top level, got {type(instance).__name__}")
    errors = sorted(_DefaultValidator(schema).iter_errors(instance), key=lambda e: list(e.path))
    if errors:
        e = errors[0]
        where = (
            "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in e.path).lstrip(".") or "top level"
        )
        raise StudyError(f"{source}: at {where}: {e.message}")
    return instance


def resolve_inside(root: Path, relative: str | Path, *, what: str) -> Path:
    """Resolve a path given in a study file and check that it stays inside the study folder.

    Parameters
    ----------
    root : Path
        The study folder.
    relative : str or Path
        The path as written in the study (must be relative, without ``..``).
    what : str
        What the path is, for the message.

    Raises
    ------
    StudyError
        For an absolute path, a ``..`` component, or a symlink that leads outside `root`.
    """
    rel = Path(relative)
    if rel.is_absolute() or ".." in rel.parts:
        raise StudyError(
            f"{root}: {what} path '{relative}' must be relative to the study folder, without '..'"
        )
    root_resolved = root.resolve()
    target = (root_resolved / rel).resolve()
    if not target.is_relative_to(root_resolved):
        raise StudyError(f"{root}: {what} path '{relative}' leads outside the study folder (to {target})")
    return target


def _read_yaml(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StudyError(f"{path}: file not found (every study folder needs a study.yaml)") from None
    except OSError as exc:
        raise StudyError(f"{path}: cannot be read: {exc}") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise StudyError(f"{path}: malformed YAML: {exc}") from None


def parse_trials(text: str, *, source: str) -> list[Trial]:
    """Parse the text of a ``trials.tsv`` file.

    Parameters
    ----------
    text : str
        File content: a header ``trial<TAB>kind<TAB>orientation`` then one row per trial.
    source : str
        File name for messages.

    Returns
    -------
    list of Trial
        In file order.
    """
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise StudyError(f"{source}: empty file; expected a header 'trial<TAB>kind<TAB>orientation'")
    header = [h.strip() for h in lines[0].split("\t")]
    if header[:2] != ["trial", "kind"] or (len(header) > 2 and header[2] != "orientation") or len(header) > 3:
        raise StudyError(
            f"{source} line 1: header must be 'trial<TAB>kind<TAB>orientation' (tab-separated), "
            f"got {lines[0]!r}"
        )
    trials: list[Trial] = []
    seen: dict[str, int] = {}
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in line.split("\t")]
        if len(cells) > 3 or len(cells) < 2:
            raise StudyError(f"{source} line {lineno}: expected 2 or 3 tab-separated cells, got {len(cells)}")
        name, kind = cells[0], cells[1]
        orientation = cells[2] if len(cells) == 3 and cells[2] else None
        if not NAME_RE.match(name):
            raise StudyError(
                f"{source} line {lineno}: trial name {name!r} must be letters, digits, '_' or '-' "
                "(it becomes a folder name)"
            )
        if name in seen:
            raise StudyError(
                f"{source} line {lineno}: trial '{name}' is listed twice (first on line {seen[name]})"
            )
        seen[name] = lineno
        if kind not in KINDS:
            raise StudyError(f"{source} line {lineno}: kind {kind!r} of trial '{name}' is not one of {KINDS}")
        if kind == "rod":
            if orientation not in ORIENTATIONS:
                raise StudyError(
                    f"{source} line {lineno}: rod trial '{name}' needs an orientation in {ORIENTATIONS}, "
                    f"got {orientation!r}"
                )
        elif orientation is not None:
            raise StudyError(
                f"{source} line {lineno}: only rod trials take an orientation ('{name}' is {kind})"
            )
        trials.append(Trial(name, kind, orientation))
    if not trials:
        raise StudyError(f"{source}: no trials listed")
    return trials


def layout_from_dicts(root: str | Path, study: Mapping[str, Any], trials: Sequence[Trial]) -> Study:
    """Build a :class:`Study` from an already parsed ``study.yaml`` mapping and trial list.

    Parameters
    ----------
    root : str or Path
        The study folder (it need not exist yet, e.g. for a study a rule will simulate).
    study : mapping
        Content of ``study.yaml``; validated against the schema (defaults filled in a copy).
    trials : sequence of Trial
        The trials.

    Returns
    -------
    Study
    """
    root = Path(root).absolute()
    source = str(root / "study.yaml")
    doc = validate_with_defaults(_copy(dict(study)), _schema("study.schema.yaml"), source=source)
    cameras = list(doc["cameras"])
    fps = {c: float(v) for c, v in _per_camera(doc["fps"], cameras, "fps", source).items()}
    interlaced = _per_camera(doc["interlaced"], cameras, "interlaced", source)
    calib = doc["calibration"]
    names = [t.name for t in trials]
    if calib["trial"] not in names:
        raise StudyError(f"{source}: calibration trial '{calib['trial']}' is not listed in {doc['trials']}")
    kinds = {t.name: t.kind for t in trials}
    if kinds[calib["trial"]] != "calibration":
        raise StudyError(f"{source}: calibration trial '{calib['trial']}' has kind '{kinds[calib['trial']]}'")
    n_calib = sum(t.kind == "calibration" for t in trials)
    if n_calib != 1:
        raise StudyError(f"{root / doc['trials']}: exactly one calibration trial expected, found {n_calib}")
    rod = doc["rod"]
    if set(rod["markers"]) & set(doc["markers"]):
        raise StudyError(f"{source}: rod marker names {rod['markers']} clash with the gait markers")
    return Study(
        name=doc["name"],
        root=root.resolve() if root.exists() else root,
        cameras=cameras,
        fps=fps,
        markers=list(doc["markers"]),
        rod_markers=list(rod["markers"]),
        rod_length_mm=float(rod["length_mm"]),
        calibration_trial=calib["trial"],
        control_points_path=_inside_or_plain(root, calib["control_points"], "control_points"),
        clicks_path=_inside_or_plain(root, calib["clicks"], "clicks"),
        trials=list(trials),
        raw=doc,
        interlaced={c: None if v == "none" else str(v) for c, v in interlaced.items()},
    )


def _per_camera(value: Any, cameras: list[str], key: str, source: str) -> dict[str, Any]:
    """A study.yaml entry given once for all cameras or as a mapping camera -> value (every camera)."""
    if not isinstance(value, Mapping):
        return {c: value for c in cameras}
    missing = [c for c in cameras if c not in value]
    if missing:
        raise StudyError(f"{source}: {key} is missing for camera(s) {missing} (give {key} for every camera)")
    unknown = [c for c in value if c not in cameras]
    if unknown:
        raise StudyError(f"{source}: {key} given for unknown camera(s) {unknown}; cameras are {cameras}")
    return {c: value[c] for c in cameras}


def _inside_or_plain(root: Path, rel: str, what: str) -> Path:
    if root.exists():
        return resolve_inside(root, rel, what=what)
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts:
        raise StudyError(f"{root}: {what} path '{rel}' must be relative to the study folder, without '..'")
    return root / p


def load_layout(root: str | Path) -> Study:
    """Read ``study.yaml`` and the trial table of a study folder (no CSV or video is opened).

    Parameters
    ----------
    root : str or Path
        The study folder.

    Returns
    -------
    Study
    """
    root = Path(root)
    if not root.is_dir():
        raise StudyError(f"{root}: study folder not found")
    doc = _read_yaml(root / "study.yaml")
    if not isinstance(doc, dict):
        raise StudyError(f"{root / 'study.yaml'}: expected a mapping at the top level")
    trials_rel = doc.get("trials", "trials.tsv")
    if not isinstance(trials_rel, str):
        raise StudyError(f"{root / 'study.yaml'}: at trials: must be a file name")
    trials_path = resolve_inside(root, trials_rel, what="trials")
    try:
        text = trials_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StudyError(f"{trials_path}: file not found (the trial table of the study)") from None
    return layout_from_dicts(root, doc, parse_trials(text, source=str(trials_path)))


def _read_csv(path: Path, columns: Sequence[str], *, what: str) -> pd.DataFrame:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StudyError(f"{path}: file not found ({what})") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise StudyError(f"{path}: empty file; expected a header {','.join(columns)}")
    header = [h.strip() for h in rows[0]]
    if header != list(columns):
        raise StudyError(f"{path} line 1: header must be {','.join(columns)}, got {','.join(header)}")
    data = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(columns):
            raise StudyError(f"{path} line {lineno}: expected {len(columns)} cells, got {len(row)}")
        data.append((lineno, [c.strip() for c in row]))
    if not data:
        raise StudyError(f"{path}: no data rows")
    return pd.DataFrame([r for _, r in data], columns=list(columns)).assign(_line=[n for n, _ in data])


def _to_float(df: pd.DataFrame, cols: Sequence[str], path: Path) -> pd.DataFrame:
    for c in cols:
        values = pd.to_numeric(df[c], errors="coerce")
        bad = values.isna() | ~np.isfinite(values.to_numpy(dtype=float, na_value=np.nan))
        if bad.any():
            row = df.loc[bad.idxmax()]
            raise StudyError(f"{path} line {row['_line']}: {c} = {row[c]!r} is not a finite number")
        df[c] = values.astype(float)
    return df


def read_control_points(path: str | Path) -> pd.DataFrame:
    """Read ``control_points.csv``: columns ``point, X, Y, Z`` (mm), unique point names."""
    path = Path(path)
    df = _to_float(_read_csv(path, ["point", "X", "Y", "Z"], what="control points"), ["X", "Y", "Z"], path)
    dup = df[df["point"].duplicated()]
    if len(dup):
        raise StudyError(
            f"{path} line {dup['_line'].iloc[0]}: point '{dup['point'].iloc[0]}' is listed twice"
        )
    return df.drop(columns="_line").reset_index(drop=True)


def read_clicks(path: str | Path, *, cameras: Sequence[str], points: Sequence[str]) -> pd.DataFrame:
    """Read ``calibration_clicks.csv``: columns ``camera, point, u, v`` (px).

    Every camera must name known points only, each once.
    """
    path = Path(path)
    df = _to_float(
        _read_csv(path, ["camera", "point", "u", "v"], what="calibration clicks"), ["u", "v"], path
    )
    known = set(points)
    for _, row in df.iterrows():
        if row["camera"] not in cameras:
            raise StudyError(
                f"{path} line {row['_line']}: camera '{row['camera']}' is not in study.yaml {cameras}"
            )
        if row["point"] not in known:
            raise StudyError(
                f"{path} line {row['_line']}: point '{row['point']}' is not in the control points file"
            )
    dup = df[df.duplicated(["camera", "point"])]
    if len(dup):
        r = dup.iloc[0]
        raise StudyError(
            f"{path} line {r['_line']}: point '{r['point']}' clicked twice for camera '{r['camera']}'"
        )
    for cam in cameras:
        n = int((df["camera"] == cam).sum())
        if n < 6:
            raise StudyError(f"{path}: camera '{cam}' has {n} clicked control points; at least 6 are needed")
    return df.drop(columns="_line").reset_index(drop=True)


def check_files(study: Study) -> None:
    """Check the files of a study: the CSVs parse and agree, and every trial has a video per camera.

    A gait or rod trial x camera with manual tracks (``digitised/<trial>/<camera>.csv``, see
    :mod:`kinesync.manual`) needs no video, unless its DLTdv coordinates count rows from the bottom and
    ``study.yaml`` gives no ``image_size`` for the camera (the height then comes from the video). An
    interlaced camera takes no manual tracks (they are per frame) and needs frames of an even height.

    Raises
    ------
    StudyError
        For the first problem found, naming the file.
    """
    points = read_control_points(study.control_points_path)
    read_clicks(study.clicks_path, cameras=study.cameras, points=list(points["point"]))
    image_size = study.raw.get("image_size") or {}
    unknown = [c for c in image_size if c not in study.cameras]
    if unknown:
        raise StudyError(
            f"{study.root / 'study.yaml'}: image_size given for unknown camera(s) {unknown}; "
            f"cameras are {study.cameras}"
        )
    for t in study.trials:
        for cam in study.cameras:
            p = study.video(t.name, cam)
            manual = find_digitised(study.root, t.name, cam) if t.kind != "calibration" else None
            if manual is not None and study.interlaced.get(cam):
                raise StudyError(
                    f"{study.root}: camera '{cam}' is interlaced ({study.interlaced[cam]}) but trial "
                    f"'{t.name}' has manual tracks ({DIGITISED_DIR}/{t.name}/{cam}.csv), which are per "
                    "frame: remove them to digitise the fields, or set interlaced: none for the camera"
                )
            if manual is not None:
                # manual tracks replace the video; DLTdv rows counted from the bottom need the height
                if (
                    not p.exists()
                    and study.raw.get("dltdv_origin") == "bottom-left"
                    and cam not in image_size
                ):
                    raise StudyError(
                        f"{study.root}: trial '{t.name}' camera '{cam}' has manual tracks "
                        f"({DIGITISED_DIR}/{t.name}/{cam}.csv) but no video; with dltdv_origin: "
                        "bottom-left the image height is needed: add "
                        f"image_size: {{{cam}: [width, height]}} to study.yaml"
                    )
                continue
            if not p.exists():
                raise StudyError(
                    f"{study.root}: trial '{t.name}' has no video for camera '{cam}' "
                    f"(expected raw/{t.name}/{cam}.avi, or .mp4/.mov/.mkv, "
                    f"or manual tracks {DIGITISED_DIR}/{t.name}/{cam}.csv)"
                )
    _check_frame_sizes(study)


def _frame_size(path: Path) -> tuple[int, int] | None:
    """(width, height) px of a video from its container header (no frame is decoded); None if unknown."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            return None
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    return (w, h) if w > 0 and h > 0 else None


def _check_frame_sizes(study: Study) -> None:
    """Every video of a camera must have the frame size of its calibration video (the DLT is in its px)."""
    for cam in study.cameras:
        calib_video = study.video(study.calibration_trial, cam)
        ref = _frame_size(calib_video) if calib_video.exists() else None
        if ref is None:
            continue  # an unreadable calibration video is reported by its digitisation job
        if study.interlaced.get(cam) and ref[1] % 2:
            raise StudyError(
                f"{calib_video}: camera '{cam}' is interlaced ({study.interlaced[cam]}) but its frames have "
                f"an odd height ({ref[1]} rows); interlaced frames hold two fields of equal height"
            )
        for t in study.motion_trials:
            p = study.video(t.name, cam)
            size = _frame_size(p) if p.exists() else None
            if size is not None and size != ref:
                raise StudyError(
                    f"{p}: frame size {size[0]}x{size[1]} differs from camera '{cam}''s calibration video "
                    f"{calib_video.name} ({ref[0]}x{ref[1]}); the calibration holds only at one resolution"
                )


def load_study(root: str | Path) -> Study:
    """Read and fully check a study folder (:func:`load_layout` then :func:`check_files`)."""
    study = load_layout(root)
    check_files(study)
    return study
