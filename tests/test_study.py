"""Study-folder reading and validation: every bad input gets a message naming the file and the problem."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

from kinesync.errors import StudyError
from kinesync.study import load_layout, load_study, parse_trials, resolve_inside

STUDY = {
    "name": "lab",
    "cameras": ["left", "right"],
    "fps": 25,
    "calibration": {
        "trial": "calib",
        "control_points": "control_points.csv",
        "clicks": "calibration_clicks.csv",
    },
    "markers": ["shoulder", "hip", "knee", "ankle", "heel", "toe"],
    "rod": {"length_mm": 900},
}
TRIALS = "trial\tkind\torientation\ncalib\tcalibration\t\ngait01\tgait\t\nrod_v\trod\tvertical\n"


def make_study(root: Path, study: dict | None = None, trials: str = TRIALS) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "study.yaml").write_text(yaml.safe_dump(study or STUDY))
    (root / "trials.tsv").write_text(trials)
    pts = "point,X,Y,Z\n" + "".join(f"cp{i:02d},{i * 10},{i * 20},{(i % 3) * 100}\n" for i in range(8))
    (root / "control_points.csv").write_text(pts)
    clicks = "camera,point,u,v\n" + "".join(
        f"{c},cp{i:02d},{10 + i},{20 + i}\n" for c in ("left", "right") for i in range(8)
    )
    (root / "calibration_clicks.csv").write_text(clicks)
    for t in ("calib", "gait01", "rod_v"):
        for c in ("left", "right"):
            p = root / "raw" / t / f"{c}.avi"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"x")
    return root


def test_valid_study_loads_with_defaults(tmp_path):
    s = load_study(make_study(tmp_path / "s"))
    assert s.cameras == ["left", "right"] and s.reference == "left"
    assert s.fps == {"left": 25.0, "right": 25.0}
    assert s.rod_markers == ["A", "B"] and s.rod_length_mm == 900.0
    assert [t.name for t in s.motion_trials] == ["gait01", "rod_v"]
    assert s.trial("rod_v").orientation == "vertical"
    assert s.markers_of("gait01")[0] == "shoulder"
    assert s.video("gait01", "right").name == "right.avi"


def test_fps_per_camera(tmp_path):
    s = load_layout(make_study(tmp_path / "s", {**STUDY, "fps": {"left": 25, "right": 30}}))
    assert s.fps == {"left": 25.0, "right": 30.0}
    with pytest.raises(StudyError, match=r"fps is missing for camera\(s\) \['right'\]"):
        load_layout(make_study(tmp_path / "t", {**STUDY, "fps": {"left": 25}}))


@pytest.mark.parametrize(
    "change, message",
    [
        ({"cameras": ["left"]}, r"study.yaml: at cameras: .* too short"),
        ({"fps": "fast"}, r"study.yaml: at fps"),
        ({"colour": "red"}, r"study.yaml: at top level: Additional properties"),
        ({"calibration": {"trial": "nope"}}, r"calibration trial 'nope' is not listed"),
        ({"calibration": {"trial": "gait01"}}, r"calibration trial 'gait01' has kind 'gait'"),
    ],
)
def test_schema_errors_name_file_and_place(tmp_path, change, message):
    with pytest.raises(StudyError, match=message):
        load_layout(make_study(tmp_path / "s", {**STUDY, **change}))


def test_malformed_yaml(tmp_path):
    root = make_study(tmp_path / "s")
    (root / "study.yaml").write_text("name: [unclosed\n")
    with pytest.raises(StudyError, match=r"study.yaml: malformed YAML"):
        load_layout(root)


@pytest.mark.parametrize(
    "text, message",
    [
        ("trial,kind\ncalib,calibration\n", r"line 1: header must be"),
        (TRIALS + "gait01\tgait\t\n", r"line 5: trial 'gait01' is listed twice \(first on line 3\)"),
        (TRIALS + "g2\twalk\t\n", r"line 5: kind 'walk'"),
        (TRIALS + "r2\trod\t\n", r"line 5: rod trial 'r2' needs an orientation"),
        (TRIALS + "../x\tgait\t\n", r"line 5: trial name '../x'"),
        ("trial\tkind\torientation\n", r"no trials listed"),
    ],
)
def test_trials_errors(text, message):
    with pytest.raises(StudyError, match=message):
        parse_trials(text, source="trials.tsv")


def test_missing_video_named(tmp_path):
    root = make_study(tmp_path / "s")
    (root / "raw" / "gait01" / "right.avi").unlink()
    with pytest.raises(StudyError, match=r"trial 'gait01' has no video for camera 'right'"):
        load_study(root)


def test_click_of_unknown_point_named(tmp_path):
    root = make_study(tmp_path / "s")
    with open(root / "calibration_clicks.csv", "a") as fh:
        fh.write("left,cp99,1,2\n")
    with pytest.raises(
        StudyError, match=r"calibration_clicks.csv line 18: point 'cp99' is not in the control"
    ):
        load_study(root)


def test_bad_number_in_control_points(tmp_path):
    root = make_study(tmp_path / "s")
    with open(root / "control_points.csv", "a") as fh:
        fh.write("cp50,1,two,3\n")
    with pytest.raises(StudyError, match=r"control_points.csv line 10: Y = 'two' is not a finite number"):
        load_study(root)


def test_paths_cannot_escape_the_study(tmp_path):
    root = make_study(tmp_path / "s")
    with pytest.raises(StudyError, match="without '..'"):
        resolve_inside(root, "../secret.csv", what="clicks")
    with pytest.raises(StudyError, match="without '..'"):
        resolve_inside(root, "/etc/passwd", what="clicks")
    (tmp_path / "outside.csv").write_text("x")
    os.symlink(tmp_path / "outside.csv", root / "link.csv")
    with pytest.raises(StudyError, match="leads outside the study folder"):
        resolve_inside(root, "link.csv", what="clicks")
    bad = {**STUDY, "calibration": {**STUDY["calibration"], "clicks": "../clicks.csv"}}
    with pytest.raises(StudyError, match="clicks path '../clicks.csv'"):
        load_layout(make_study(tmp_path / "t", bad))
