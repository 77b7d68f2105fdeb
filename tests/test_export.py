"""Exports for other tools (kinesync.export): C3D, OpenSim TRC and DLT coefficient CSVs, read back.

The 3D tables are the simulator's true marker trajectories at the reference camera's frame times (with rows
removed to make gaps), so every value read back is compared with a number the test knows. C3D is read with
ezc3d (what Visual3D/Vicon users' scripts use), TRC with our reader (also checked on real TRC files), DLT
CSVs by projecting the true 3D points with the coefficients read back.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from realdata import REALDATA
from workflow_helpers import snakemake_cmd

from kinesync import dlt
from kinesync.errors import KinesyncError
from kinesync.export import (
    dlt_for_convention,
    read_dlt_csv,
    read_trc,
    transform_dlt_pixels,
    write_c3d,
    write_dlt_csv,
    write_trc,
)
from kinesync.io import write_json, write_parquet
from kinesync.simulate import SimulationConfig, marker_positions, plan_study, simulate_study

REPO = Path(__file__).resolve().parents[1]
REAL_TRC = REALDATA / "derived" / "HC050A11_right6.trc"
OPENSIM_TRC = REALDATA / "opensim_models" / "Rajagopal_motion_capture_walk.trc"
CFG = SimulationConfig(seed=5, short=True, gait_trials=1, rod_orientations=("vertical",))
FPS = 25.0


@pytest.fixture(scope="module")
def plan():
    return plan_study(CFG)


def truth_table(
    plan, trial: str, *, first: int = 3, drop: dict[str, list[int]] | None = None
) -> pd.DataFrame:
    """The 3D table of `trial` from the simulator's truth at reference frames first..N-3, rows dropped."""
    tp = plan.trial(trial)
    frames = np.arange(first, tp.n_frames[0] - 3)
    pos = marker_positions(plan, trial, frames / FPS)  # (F, M, 3)
    rng = np.random.default_rng(1)
    parts = []
    for j, m in enumerate(tp.markers):
        parts.append(
            pd.DataFrame(
                {
                    "frame": frames.astype(np.int64),
                    "time_s": frames / FPS,
                    "marker": m,
                    "x_mm": pos[:, j, 0],
                    "y_mm": pos[:, j, 1],
                    "z_mm": pos[:, j, 2],
                    "residual_px": rng.uniform(0.0, 3.0, frames.size),
                    "n_cameras": np.int64(2),
                }
            )
        )
    table = pd.concat(parts, ignore_index=True)
    for marker, gone in (drop or {}).items():
        table = table[~((table["marker"] == marker) & table["frame"].isin(gone))]
    return table.reset_index(drop=True)


# ---------------------------------------------------------------------------------------------------- C3D


def test_c3d_read_back_with_ezc3d(plan, tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    markers = list(plan.trial("gait01").markers)
    # knee gap in the middle, toe missing in the first exported frame, shoulder missing in the last one
    table = truth_table(plan, "gait01", drop={"knee": [10, 11, 12], "toe": [3]})
    last = int(table["frame"].max())
    table = table[~((table["marker"] == "shoulder") & (table["frame"] == last))]
    out = tmp_path / "gait01.c3d"
    write_c3d(table, out, rate_hz=FPS, markers=markers)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gait01.c3d"]  # no temporary left behind

    c3d = ezc3d.c3d(str(out))
    point = c3d["parameters"]["POINT"]
    assert point["LABELS"]["value"] == markers
    assert point["RATE"]["value"][0] == FPS
    assert point["UNITS"]["value"] == ["mm"]
    header = c3d["header"]["points"]
    assert (header["first_frame"], header["last_frame"]) == (3, last)  # reference frames, 0-based in ezc3d

    xyz = c3d["data"]["points"][:3]  # (3, M, F)
    res = c3d["data"]["meta_points"]["residuals"][0]  # (M, F)
    frames = np.arange(3, last + 1)
    assert xyz.shape == (3, len(markers), frames.size)
    truth = np.transpose(marker_positions(plan, "gait01", frames / FPS), (2, 1, 0))
    present = np.zeros((len(markers), frames.size), dtype=bool)
    present[table["marker"].map(markers.index).to_numpy(), table["frame"].to_numpy() - 3] = True
    assert (~present).sum() == 5
    # float32 storage: relative error <= 6e-8, i.e. < 2e-4 mm at 2.5 m; a unit or axis slip is metres off
    assert np.max(np.abs(xyz[:, present] - truth[:, present])) < 2e-4
    assert np.all(np.isnan(xyz[:, ~present]))
    assert np.all(res[~present] == -1)
    # residual px in steps of 0.01 px (POINT:SCALE = -0.01), rounded, clipped at 2.55 px
    want = np.full(present.shape, np.nan)
    want[table["marker"].map(markers.index).to_numpy(), table["frame"].to_numpy() - 3] = table["residual_px"]
    assert point["SCALE"]["value"][0] == pytest.approx(-0.01)
    expect = np.minimum(np.round(want[present] / 0.01) * 0.01, 2.55)
    assert np.max(np.abs(res[present] - expect)) < 1e-6
    assert np.all(res[present] >= 0)


def test_c3d_marker_without_rows_is_invalid_throughout(plan, tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    table = truth_table(plan, "rod_vertical")
    table = table[table["marker"] == "A"]
    write_c3d(table, tmp_path / "rod.c3d", rate_hz=FPS, markers=["A", "B"])
    c3d = ezc3d.c3d(str(tmp_path / "rod.c3d"))
    assert c3d["parameters"]["POINT"]["LABELS"]["value"] == ["A", "B"]
    assert np.all(c3d["data"]["meta_points"]["residuals"][0, 1] == -1)
    assert np.all(np.isfinite(c3d["data"]["points"][:3, 0]))


# ---------------------------------------------------------------------------------------------------- TRC


def test_trc_read_back(plan, tmp_path):
    markers = list(plan.trial("gait01").markers)
    table = truth_table(plan, "gait01", first=5, drop={"heel": [7, 8], "hip": [5]})
    out = tmp_path / "gait01.trc"
    write_trc(table, out, rate_hz=FPS, markers=markers)
    trc = read_trc(out)
    last = int(table["frame"].max())
    frames = np.arange(5, last + 1)
    assert trc.header == {
        "DataRate": 25,
        "CameraRate": 25,
        "NumFrames": frames.size,
        "NumMarkers": 6,
        "Units": "mm",
        "OrigDataRate": 25,
        "OrigDataStartFrame": 6,
        "OrigNumFrames": frames.size,
    }
    assert trc.markers == markers
    np.testing.assert_array_equal(trc.frame, frames + 1)  # 1-based frame numbers
    np.testing.assert_allclose(trc.time_s, frames / FPS, atol=5e-7)
    truth = marker_positions(plan, "gait01", frames / FPS)
    gone = np.zeros(truth.shape[:2], dtype=bool)
    gone[[2, 3], markers.index("heel")] = True
    gone[0, markers.index("hip")] = True
    assert np.all(np.isnan(trc.xyz[gone])) and np.all(np.isfinite(trc.xyz[~gone]))
    assert np.max(np.abs(trc.xyz[~gone] - truth[~gone])) <= 5e-6 + 1e-9  # 5 decimals printed
    # OpenSim layout: blank 6th line, tab separated, no trailing tabs on the marker-name line
    lines = out.read_text().splitlines()
    assert lines[5] == "" and lines[3].split("\t")[:3] == ["Frame#", "Time", "shoulder"]
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"]


@pytest.mark.skipif(not REAL_TRC.exists(), reason="real TRC file not available")
def test_read_real_trc():
    trc = read_trc(REAL_TRC)
    assert trc.header["DataRate"] == 100 and trc.header["CameraRate"] == 100
    assert trc.header["NumFrames"] == 309 and trc.header["NumMarkers"] == 6
    assert trc.header["Units"] == "mm" and trc.header["OrigDataStartFrame"] == 1
    assert trc.markers == ["RSHO", "RASI", "RKNE", "RANK", "RHEE", "RTOE"]
    assert trc.xyz.shape == (309, 6, 3) and not np.isnan(trc.xyz).any()
    np.testing.assert_array_equal(trc.frame, np.arange(1, 310))
    np.testing.assert_allclose(np.diff(trc.time_s), 0.01, atol=1e-9)
    np.testing.assert_allclose(trc.xyz[0, 0], [383.3899, -1544.8748, 1213.3926])  # first row of the file
    np.testing.assert_allclose(trc.xyz[308, 1, :2], [292.1018, 2254.6621])


@pytest.mark.skipif(not OPENSIM_TRC.exists(), reason="OpenSim example TRC not available")
def test_read_opensim_trc():
    trc = read_trc(OPENSIM_TRC)  # header values padded with spaces and extra tabs, blank 6th line
    assert trc.header["DataRate"] == 100.0 and trc.header["NumFrames"] == 238
    assert len(trc.markers) == 41 and trc.markers[0] == "R.Shoulder"
    assert trc.xyz.shape == (238, 41, 3)


# ---------------------------------------------------------------------------------------------------- DLT


def test_dlt_csv_round_trip_and_layout(plan, tmp_path):
    L = np.stack([cam.dlt for cam in plan.cameras])  # (2, 11)
    write_dlt_csv(L[0], tmp_path / "left.csv")
    rows = (tmp_path / "left.csv").read_text().splitlines()
    assert len(rows) == 11 and all("," not in r for r in rows)  # 11 rows, one column, no header
    np.testing.assert_array_equal(read_dlt_csv(tmp_path / "left.csv"), L[0])  # exact (17 digits)
    write_dlt_csv(L, tmp_path / "both.csv")
    rows = (tmp_path / "both.csv").read_text().splitlines()
    assert len(rows) == 11 and all(len(r.split(",")) == 2 for r in rows)  # one column per camera
    back = read_dlt_csv(tmp_path / "both.csv")
    np.testing.assert_array_equal(back, L)
    X = marker_positions(plan, "gait01", np.arange(20) / FPS).reshape(-1, 3)
    np.testing.assert_allclose(dlt.project(back, X), np.stack([cam.project(X) for cam in plan.cameras]))


def test_dlt_pixel_conventions(plan):
    cam = plan.cameras[1]
    X = marker_positions(plan, "gait01", np.arange(30) / FPS).reshape(-1, 3)
    uv = cam.project(X)
    H = CFG.height_px
    np.testing.assert_allclose(dlt.project(dlt_for_convention(cam.dlt, "kinesync"), X), uv, atol=1e-9)
    np.testing.assert_allclose(dlt.project(dlt_for_convention(cam.dlt, "dltdv8"), X), uv + 1.0, atol=1e-9)
    argus = dlt.project(dlt_for_convention(cam.dlt, "argus", image_height_px=H), X)
    np.testing.assert_allclose(argus, np.column_stack([uv[:, 0], H - uv[:, 1]]), atol=1e-9)
    general = dlt.project(transform_dlt_pixels(cam.dlt, scale=(2.0, -0.5), offset=(3.0, 7.0)), X)
    np.testing.assert_allclose(general, uv * [2.0, -0.5] + [3.0, 7.0], atol=1e-9)
    with pytest.raises(ValueError, match="image_height_px"):
        dlt_for_convention(cam.dlt, "argus")
    with pytest.raises(ValueError, match="unknown pixel convention"):
        dlt_for_convention(cam.dlt, "opencv")  # type: ignore[arg-type]


def test_dlt_csv_errors_name_the_file(tmp_path):
    bad = tmp_path / "ten.csv"
    bad.write_text("\n".join(["1.0"] * 10) + "\n")
    with pytest.raises(KinesyncError, match=r"ten\.csv.*11 rows.*found 10"):
        read_dlt_csv(bad)
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("\n".join(["1.0,2.0"] * 10 + ["1.0"]) + "\n")
    with pytest.raises(KinesyncError, match=r"ragged\.csv line 11: 1 columns"):
        read_dlt_csv(ragged)
    text = tmp_path / "text.csv"
    text.write_text("\n".join(["1.0"] * 5 + ["L6"] + ["1.0"] * 5) + "\n")
    with pytest.raises(KinesyncError, match=r"text\.csv line 6"):
        read_dlt_csv(text)
    with pytest.raises(KinesyncError, match="missing.csv: file not found"):
        read_dlt_csv(tmp_path / "missing.csv")
    with pytest.raises(KinesyncError, match=r"shape \(11,\) or \(C, 11\)"):
        write_dlt_csv(np.ones(12), tmp_path / "x.csv")
    assert not (tmp_path / "x.csv").exists()


# ------------------------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize("writer", [write_c3d, write_trc], ids=["c3d", "trc"])
def test_bad_tables_are_refused_with_clear_errors(plan, tmp_path, writer):
    markers = list(plan.trial("gait01").markers)
    table = truth_table(plan, "gait01")
    out = tmp_path / "t.out"
    with pytest.raises(KinesyncError, match="3D table is empty"):
        writer(table.iloc[:0], out, rate_hz=FPS, markers=markers)
    odd = table.copy()
    odd.loc[odd.index[0], "marker"] = "elbow"
    with pytest.raises(KinesyncError, match=r"marker\(s\) \['elbow'\].*not in the markers"):
        writer(odd, out, rate_hz=FPS, markers=markers)
    with pytest.raises(KinesyncError, match="appears twice in frame"):
        writer(pd.concat([table, table.iloc[:1]]), out, rate_hz=FPS, markers=markers)
    with pytest.raises(KinesyncError, match="time_s does not advance by 1/30"):
        writer(table, out, rate_hz=30.0, markers=markers)
    with pytest.raises(KinesyncError, match="lacks column"):
        writer(table.drop(columns="residual_px"), out, rate_hz=FPS, markers=markers)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left


def test_trc_reader_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.trc"
    bad.write_text("hello\n")
    with pytest.raises(KinesyncError, match=r"bad\.trc: not a TRC file"):
        read_trc(bad)
    good = "PathFileType\t4\t(X/Y/Z)\tx.trc\nDataRate\tNumMarkers\n25\t1\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n\n"
    bad.write_text(good + "1\t0.0\t1\t2\tthree\n")
    with pytest.raises(KinesyncError, match=r"bad\.trc line 7: not a row of numbers"):
        read_trc(bad)


# ------------------------------------------------------------------------------------------------- workflow


def test_export_rules(plan, tmp_path):
    """Rules export and export_dlt on hand-made 3D tables and calibrations (upstream rules not run)."""
    pytest.importorskip("snakemake")
    pytest.importorskip("ezc3d")
    study = tmp_path / "mini"
    simulate_study(study, CFG)
    work = tmp_path / "work"
    for trial in ("gait01", "rod_vertical"):
        write_parquet(truth_table(plan, trial), work / f"results/mini/points3d/{trial}.parquet")
    for cam in plan.cameras:
        result = dlt.CalibrationResult(coefficients=cam.dlt, rms_px=0.0, condition_number=1.0)
        write_json(
            {**dlt.to_dict(result), "camera": cam.name}, work / f"results/mini/calibration/{cam.name}.json"
        )
    (work / "studies.yaml").write_text(yaml.safe_dump({"studies": {"mini": str(study)}}))
    targets = [
        "results/mini/export/gait01.c3d",
        "results/mini/export/rod_vertical.trc",
        "results/mini/export/dlt/right.csv",
        "results/mini/export/dlt/argus/right.csv",
    ]
    cmd = snakemake_cmd(work, *targets)
    cmd += ["--configfile", "studies.yaml", "--allowed-rules", "export", "export_dlt"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=work, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    import ezc3d

    c3d = ezc3d.c3d(str(work / targets[0]))
    assert c3d["parameters"]["POINT"]["RATE"]["value"][0] == FPS
    assert c3d["parameters"]["POINT"]["LABELS"]["value"] == list(plan.trial("gait01").markers)
    trc = read_trc(work / targets[1])
    assert trc.markers == ["A", "B"] and trc.header["DataRate"] == 25
    right = plan.cameras[1]
    np.testing.assert_array_equal(read_dlt_csv(work / targets[2]), right.dlt)
    X = marker_positions(plan, "gait01", np.arange(5) / FPS).reshape(-1, 3)
    uv = right.project(X)
    np.testing.assert_allclose(
        dlt.project(read_dlt_csv(work / targets[3]), X), np.column_stack([uv[:, 0], CFG.height_px - uv[:, 1]])
    )
    assert (work / "results/mini/logs/export/gait01.log").exists()
