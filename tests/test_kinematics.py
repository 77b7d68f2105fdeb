"""Tests of kinesync.kinematics (sagittal angles, heel strikes, gait-cycle normalisation) and its figures.

Ground truth: the simulator's joint-angle model (kinesync.simulate.joint_angles) and heel-strike times
(gait_truth), and real Vicon / Qualisys gait with recorded foot-strike events (../shared/realdata).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from realdata import REALDATA

from kinesync import kinematics as kin
from kinesync import plots
from kinesync import simulate as sim
from kinesync.errors import TrackError
from kinesync.io import read_parquet, write_parquet

HC050_TRC = REALDATA / "derived" / "HC050A11_right6.trc"
HC050_C3D = REALDATA / "biomechzoo" / "HC050A11.c3d"
QUALISYS_C3D = REALDATA / "ezc3d_testfiles" / "Qualisys.c3d"
FPS = 25.0


# ----------------------------------------------------------------------------------------------- helpers


def points_table(pos_mm: np.ndarray, times_s: np.ndarray, markers) -> pd.DataFrame:
    """A 3D table (design.md) from positions (T, M, 3) mm, sorted by marker then frame."""
    n, m = pos_mm.shape[:2]
    return pd.DataFrame(
        {
            "frame": np.tile(np.arange(n, dtype=np.int64), m),
            "time_s": np.tile(times_s, m),
            "marker": np.repeat(np.asarray(markers, dtype=object), n),
            "x_mm": pos_mm[:, :, 0].T.ravel(),
            "y_mm": pos_mm[:, :, 1].T.ravel(),
            "z_mm": pos_mm[:, :, 2].T.ravel(),
            "residual_px": 0.0,
            "n_cameras": np.int64(2),
        }
    )


def c3d_parameters(path: Path) -> tuple[dict, bytes]:
    """Parameters ``{"GROUP:NAME": value}`` of an Intel-format C3D file, read with plain Python."""
    b = path.read_bytes()
    p = (b[0] - 1) * 512
    assert b[p + 3] == 84, "only Intel-format C3D files are parsed here"
    i, groups, params = p + 4, {}, {}
    while True:
        nchar, gid = struct.unpack("bb", b[i : i + 2])
        if nchar == 0:
            break
        name = b[i + 2 : i + 2 + abs(nchar)].decode("latin1")
        j = i + 2 + abs(nchar)
        offset = struct.unpack("<h", b[j : j + 2])[0]
        if gid < 0:
            groups[-gid] = name
        else:
            k = j + 2
            typ, nd = struct.unpack("bB", b[k : k + 2])
            dims = list(b[k + 2 : k + 2 + nd])
            k += 2 + nd
            n = int(np.prod(dims)) if nd else 1
            raw = b[k : k + n * abs(typ)]
            if typ == -1:
                w = dims[0] if dims else len(raw)
                val = [raw[q * w : (q + 1) * w].decode("latin1").strip() for q in range(max(n // w, 1))]
            else:
                val = np.frombuffer(raw, {1: np.uint8, 2: "<i2", 4: "<f4"}[typ])
                if nd > 1:
                    val = val.reshape(dims[::-1])
            params[(gid, name)] = val
        if offset == 0:
            break
        i = j + offset
    return {f"{groups.get(g, g)}:{n}": v for (g, n), v in params.items()}, b


def c3d_events(path: Path, label: str, context: str | None = None) -> np.ndarray:
    """Times (s) of the named events, relative to the file's first frame (its frame 0 at time 0)."""
    par, b = c3d_parameters(path)
    first_frame = struct.unpack("<H", b[6:8])[0]  # 1-based frame number of the capture
    rate = float(par["POINT:RATE"][0])
    times = np.asarray(par["EVENT:TIMES"], dtype=float).reshape(-1, 2)
    t = times[:, 0] * 60.0 + times[:, 1]
    labels = par["EVENT:LABELS"]
    contexts = par.get("EVENT:CONTEXTS", [None] * len(labels))
    keep = [
        lab == label and (context is None or c == context) for lab, c in zip(labels, contexts, strict=True)
    ]
    return np.sort(t[np.asarray(keep)] - (first_frame - 1) / rate)  # capture frame f is at (f - 1) / rate


def c3d_points(path: Path, names: list[str]) -> tuple[np.ndarray, float]:
    """Positions (T, len(names), 3) mm of float-format C3D point data, and the frame rate (Hz)."""
    par, b = c3d_parameters(path)
    n_points, analog_per_frame, first, last = struct.unpack("<HHHH", b[2:10])
    scale = struct.unpack("<f", b[12:16])[0]
    data_start = struct.unpack("<H", b[16:18])[0]
    assert scale < 0, "integer C3D data not handled here"
    n = last - first + 1
    per_frame = 4 * n_points + analog_per_frame
    raw = np.frombuffer(b, "<f4", count=n * per_frame, offset=(data_start - 1) * 512).reshape(n, per_frame)
    pts = raw[:, : 4 * n_points].reshape(n, n_points, 4)[:, :, :3].astype(float)
    labels = par["POINT:LABELS"]
    return pts[:, [labels.index(x) for x in names]], float(par["POINT:RATE"][0])


def read_trc(path: Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Times (T,) s, positions (T, M, 3) and marker names of an OpenSim TRC file (plain Python)."""
    lines = path.read_text().splitlines()
    names = [x for x in lines[3].split("\t")[2:] if x]
    rows = np.array(
        [[float(x) for x in ln.split("\t")[: 2 + 3 * len(names)]] for ln in lines[5:] if ln.strip()]
    )
    return rows[:, 1], rows[:, 2:].reshape(len(rows), len(names), 3), names


# ----------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def walk():
    """The simulated walk gait01 sampled at 25 Hz frame times: (plan, times_s, positions (T, 6, 3) mm)."""
    plan = sim.plan_study(sim.SimulationConfig(gait_trials=2, rod_orientations=()))
    times = sim.frame_times(plan, "gait01", plan.camera_names[0])
    return plan, times, sim.marker_positions(plan, "gait01", times)


@pytest.fixture(scope="module")
def hc050():
    """HC050A11 (Vicon, 100 Hz) as a 3D table in our lab frame, or skip."""
    if not HC050_TRC.exists():
        pytest.skip(f"real data {HC050_TRC} absent")
    t, xyz, names = read_trc(HC050_TRC)
    assert names == ["RSHO", "RASI", "RKNE", "RANK", "RHEE", "RTOE"]
    # C3D axes: Z up, walking along +Y. Ours: X walking, Y up, Z = X x Y (right-handed) = C3D +X
    lab = np.stack([xyz[..., 1], xyz[..., 2], xyz[..., 0]], axis=-1)
    return points_table(lab, t, kin.ROLES)


# ------------------------------------------------------------------------------------------------- angles


def test_angles_recover_simulator_truth_exactly(walk):
    plan, times, pos = walk
    angles = kin.sagittal_angles(points_table(pos, times, plan.trial("gait01").markers))
    truth = sim.joint_angles(plan, "gait01", times)
    assert list(angles.columns) == ["frame", "time_s", "hip_deg", "knee_deg", "ankle_deg"]
    np.testing.assert_array_equal(angles["time_s"], times)
    for joint in kin.JOINTS:
        # the simulator builds the chain from these angles, so a correct definition is exact to rounding;
        # a wrong sign, a swapped vector or a missing -90 deg is off by >= several deg somewhere in the cycle
        err = np.abs(angles[f"{joint}_deg"].to_numpy() - truth[joint])
        assert err.max() < 0.01, (joint, err.max())
    # physiological sanity of the model itself: knee swing peak ~60 deg, hip +30 .. -10
    assert 55 < angles["knee_deg"].max() < 70


def test_angles_with_1mm_noise_within_2_deg(walk):
    plan, times, pos = walk
    noisy = pos + np.random.default_rng(7).normal(0.0, 1.0, pos.shape)
    angles = kin.sagittal_angles(points_table(noisy, times, plan.trial("gait01").markers))
    truth = sim.joint_angles(plan, "gait01", times)
    for joint in kin.JOINTS:
        err = np.abs(angles[f"{joint}_deg"].to_numpy() - truth[joint])
        # 1 mm on 200-420 mm segments moves an angle by ~0.3-0.6 deg rms; measured max 1.05 deg (ankle)
        assert err.max() < 2.0, (joint, err.max())
        assert np.sqrt(np.mean(err**2)) < 0.8


def test_walking_in_minus_x_gives_the_same_angles(walk):
    plan, times, pos = walk
    markers = plan.trial("gait01").markers
    forward = kin.sagittal_angles(points_table(pos, times, markers))
    # mirror the walk: X -> -X (and Z -> -Z, so the mirrored walker is still right-handed: a 180 deg turn)
    back = pos * np.array([-1.0, 1.0, -1.0])
    table = points_table(back, times, markers)
    assert kin.walking_direction(table) == -1
    assert kin.walking_direction(points_table(pos, times, markers)) == 1
    backward = kin.sagittal_angles(table)
    for col in ("hip_deg", "knee_deg", "ankle_deg"):
        np.testing.assert_allclose(backward[col], forward[col], atol=1e-9)
    # without the mirroring, the sign would flip: forcing the wrong direction must fail the comparison
    wrong = kin.sagittal_angles(table, direction=1)
    assert np.abs(wrong["knee_deg"] - forward["knee_deg"]).max() > 50


def test_missing_markers_give_nan_only_where_needed(walk):
    plan, times, pos = walk
    table = points_table(pos, times, plan.trial("gait01").markers)
    drop = ((table["marker"] == "toe") & table["frame"].between(3, 5)) | (
        (table["marker"] == "shoulder") & (table["frame"] == 10)
    )
    angles = kin.sagittal_angles(table[~drop].sample(frac=1.0, random_state=1))  # row order must not matter
    assert len(angles) == len(times)
    np.testing.assert_array_equal(angles["frame"], np.arange(len(times)))
    nan = angles[["hip_deg", "knee_deg", "ankle_deg"]].isna()
    assert nan["ankle_deg"].tolist() == [f in (3, 4, 5) for f in range(len(times))]
    assert nan["hip_deg"].tolist() == [f == 10 for f in range(len(times))]
    assert not nan["knee_deg"].any()


def test_custom_marker_names_and_bad_role(walk):
    plan, times, pos = walk
    names = {
        "shoulder": "RSHO",
        "hip": "RASI",
        "knee": "RKNE",
        "ankle": "RANK",
        "heel": "RHEE",
        "toe": "RTOE",
    }
    table = points_table(pos, times, [names[m] for m in plan.trial("gait01").markers])
    truth = sim.joint_angles(plan, "gait01", times)
    angles = kin.sagittal_angles(table, markers=names)
    np.testing.assert_allclose(angles["knee_deg"], truth["knee"], atol=1e-6)
    with pytest.raises(ValueError, match="unknown marker roles"):
        kin.sagittal_angles(table, markers={"pelvis": "RASI"})


def test_unusable_tables_raise_track_error_naming_the_file(walk):
    plan, times, pos = walk
    table = points_table(pos, times, plan.trial("gait01").markers)
    only_knee = table[table["marker"] == "knee"]
    with pytest.raises(TrackError, match=r"gait01\.parquet: cannot tell the walking direction"):
        kin.kinematics_table(only_knee, fps=FPS, source="points3d/gait01.parquet")
    with pytest.raises(TrackError, match=r"lacks the columns \['x_mm'\]"):
        kin.sagittal_angles(table.drop(columns="x_mm"), source="gait01.parquet")


def test_treadmill_direction_from_the_foot(walk):
    plan, times, pos = walk
    hip_x = pos[:, 1:2, 0]
    fixed = pos.copy()
    fixed[:, :, 0] -= hip_x - hip_x.mean()  # hip stands still: treadmill; the foot still points along +X
    assert kin.walking_direction(points_table(fixed, times, plan.trial("gait01").markers)) == 1
    fixed[:, :, 0] *= -1
    assert kin.walking_direction(points_table(fixed, times, plan.trial("gait01").markers)) == -1


# ------------------------------------------------------------------------------------------- heel strikes


@pytest.mark.parametrize("trial", ["gait01", "gait02"])
@pytest.mark.parametrize("noise_mm", [0.0, 1.0])
def test_heel_strikes_within_one_frame_of_truth(walk, trial, noise_mm):
    plan = walk[0]
    times = sim.frame_times(plan, trial, plan.camera_names[0])
    pos = sim.marker_positions(plan, trial, times) + np.random.default_rng(3).normal(
        0, noise_mm, (len(times), 6, 3)
    )
    strikes = kin.heel_strikes(points_table(pos, times, plan.trial(trial).markers), fps=FPS)
    truth = np.asarray(sim.gait_truth(plan, trial)["heel_strikes_s"])
    truth = truth[(truth > times[0]) & (truth < times[-1])]
    # every strike found, none invented; each within one frame (40 ms) - a heel-height minimum (phase ~0.16,
    # +170 ms) or the swing-speed peak (-190 ms) would fail this. Measured here: +10 .. +17 ms (+8 .. +22 ms
    # over 12 seeded walks).
    assert len(strikes) == len(truth) == 3
    assert np.abs(strikes - truth).max() < 1.0 / FPS
    assert np.abs(strikes - truth).max() < 0.025


def test_heel_strikes_same_for_walking_in_minus_x(walk):
    plan, times, pos = walk
    markers = plan.trial("gait01").markers
    fwd = kin.heel_strikes(points_table(pos, times, markers), fps=FPS)
    back = kin.heel_strikes(points_table(pos * np.array([-1.0, 1.0, -1.0]), times, markers), fps=FPS)
    np.testing.assert_allclose(back, fwd, atol=1e-9)


def test_heel_strikes_with_a_gap_and_no_heel(walk):
    plan, times, pos = walk
    table = points_table(pos, times, plan.trial("gait01").markers)
    truth = np.asarray(sim.gait_truth(plan, "gait01")["heel_strikes_s"])
    # drop the heel for 5 frames around the second strike: that strike cannot be timed, the others stay
    gap = (table["marker"] == "heel") & (np.abs(table["time_s"] - truth[1]) < 0.1)
    strikes = kin.heel_strikes(table[~gap], fps=FPS)
    assert len(strikes) == 2
    assert np.abs(strikes - truth[[0, 2]]).max() < 1.0 / FPS
    assert len(kin.heel_strikes(table[table["marker"] != "heel"], fps=FPS)) == 0


def test_heel_strikes_with_a_stance_only_segment(walk):
    """A heel track whose first piece lies in stance (no swing peak in it, found on a rendered 3-camera walk
    where it raised): that piece gives no strike, the rest are timed as before."""
    plan, times, pos = walk
    table = points_table(pos, times, plan.trial("gait01").markers)
    truth = np.asarray(sim.gait_truth(plan, "gait01")["heel_strikes_s"])
    t = table["time_s"]
    heel = table["marker"] == "heel"
    stance = (t > truth[0] + 0.08) & (t < truth[0] + 0.4)
    keep = ~heel | stance | (t > truth[0] + 0.6)
    strikes = kin.heel_strikes(table[keep], fps=FPS)
    assert len(strikes) == len(truth) - 1
    assert np.abs(strikes - truth[1:]).max() < 1.0 / FPS


@pytest.mark.parametrize("frame", [20, 28, 30, 50])  # stance, swing top, mid-swing, late stance
@pytest.mark.parametrize("jump_mm", [100.0, -100.0])
def test_heel_strikes_survive_one_bad_heel_sample(walk, frame, jump_mm):
    plan, times, pos = walk
    bad = pos.copy()
    bad[frame, 4, 0] += jump_mm  # one mislabelled / mis-triangulated heel sample, 10 cm off
    strikes = kin.heel_strikes(points_table(bad, times, plan.trial("gait01").markers), fps=FPS)
    truth = np.asarray(sim.gait_truth(plan, "gait01")["heel_strikes_s"])
    # its velocity spike (~2500 mm/s, one frame wide) would otherwise add a strike, or win over the real swing
    # peak and lose one; a narrow-peak test and a heel-height test reject it
    assert len(strikes) == 3
    assert np.abs(strikes - truth).max() < 1.0 / FPS


# ---------------------------------------------------------------------------------------- normalisation


def test_normalise_periodic_series_gives_identical_cycles():
    period, fps = 1.1, 25.0
    t = np.arange(0.0, 5.0, 1.0 / fps)
    phase = 2 * np.pi * (t - 0.3) / period
    curves = {
        "hip_deg": 10 + 20 * np.cos(phase),
        "knee_deg": 30 - 25 * np.cos(phase) + 8 * np.sin(2 * phase),
        "ankle_deg": 5 * np.sin(phase) - 3 * np.cos(3 * phase),
    }
    angles = pd.DataFrame({"frame": np.arange(len(t)), "time_s": t, **curves})
    strikes = 0.3 + period * np.arange(4)  # 0.3 .. 3.6 s: 3 full strides, not aligned with the frames
    cycles = kin.normalise_cycles(angles, strikes, n_points=101)
    assert list(cycles.columns[:3]) == ["stride", "percent", "time_s"]
    assert len(cycles) == 3 * 101
    pct = cycles.loc[cycles["stride"] == 0, "percent"].to_numpy()
    np.testing.assert_allclose(pct, np.arange(101.0))
    assert pct[0] == 0.0 and pct[-1] == 100.0
    p = 2 * np.pi * pct / 100
    expected = {
        "hip_deg": 10 + 20 * np.cos(p),
        "knee_deg": 30 - 25 * np.cos(p) + 8 * np.sin(2 * p),
        "ankle_deg": 5 * np.sin(p) - 3 * np.cos(3 * p),
    }
    for col, exp in expected.items():
        by_stride = cycles.pivot(index="percent", columns="stride", values=col).to_numpy()
        # identical cycles, and equal to the analytic curve: a cubic spline at 25 Hz is within ~0.02 deg;
        # linear interpolation would be off by up to ~0.4 deg on the knee, a one-frame shift by > 5 deg
        assert np.abs(by_stride - by_stride[:, :1]).max() < 0.05, col
        assert np.abs(by_stride - exp[:, None]).max() < 0.05, col
    summary = kin.cycle_summary(cycles)
    assert (summary["n_strides"] == 3).all()
    np.testing.assert_allclose(summary["knee_mean_deg"], expected["knee_deg"], atol=0.05)
    assert summary["knee_sd_deg"].max() < 0.05


def test_normalise_gaps_and_bad_input():
    t = np.arange(0, 3, 0.04)
    angles = pd.DataFrame({"frame": np.arange(len(t)), "time_s": t, "hip_deg": np.sin(t)})
    angles["knee_deg"] = np.where((t > 1.0) & (t < 1.3), np.nan, np.cos(t))
    angles["ankle_deg"] = 0.0
    cycles = kin.normalise_cycles(angles, np.array([0.2, 1.2, 2.2]))
    valid_t = t[angles["knee_deg"].notna()]
    before, after = valid_t[valid_t < 1.1].max(), valid_t[valid_t > 1.1].min()  # the samples around the gap
    in_gap = (cycles["time_s"] > before + 1e-9) & (cycles["time_s"] < after - 1e-9)
    assert in_gap.sum() > 20
    assert cycles.loc[in_gap, "knee_deg"].isna().all() and cycles.loc[~in_gap, "knee_deg"].notna().all()
    assert cycles["hip_deg"].notna().all()
    assert len(kin.normalise_cycles(angles, np.array([0.5]))) == 0
    with pytest.raises(ValueError, match="increasing"):
        kin.normalise_cycles(angles, np.array([1.0, 0.5]))


def test_cycles_of_the_simulated_walk_match_the_model(walk):
    plan, times, pos = walk
    table = points_table(pos, times, plan.trial("gait01").markers)
    angles, cycles, summary, strikes = kin.kinematics_table(table, fps=FPS)
    truth = sim.gait_truth(plan, "gait01")
    np.testing.assert_allclose(strikes["time_s"], truth["heel_strikes_s"], atol=1.0 / FPS)
    # with the true strikes, the normalised curves are the model curves at those phases
    exact = kin.normalise_cycles(angles, np.asarray(truth["heel_strikes_s"]))
    model = sim.joint_angles(plan, "gait01", exact["time_s"].to_numpy())
    for joint in kin.JOINTS:
        assert np.nanmax(np.abs(exact[f"{joint}_deg"] - model[joint])) < 0.3, joint
    assert summary["n_strides"].min() == 2
    assert 55 < summary["knee_mean_deg"].max() < 70
    assert 55 < summary.loc[summary["knee_mean_deg"].idxmax(), "percent"] < 85  # swing peak after toe-off


def test_long_parquet_layout_round_trips(walk, tmp_path):
    plan, times, pos = walk
    tables = kin.kinematics_table(points_table(pos, times, plan.trial("gait01").markers), fps=FPS)
    long = kin.kinematics_long(*tables)
    assert list(long.columns) == [
        "table",
        "stride",
        "frame",
        "time_s",
        "percent",
        "hip_deg",
        "knee_deg",
        "ankle_deg",
    ]
    assert set(long["table"]) == {"angles", "cycles", "mean", "sd", "strikes"}
    assert long["stride"].dtype == np.int64 and long["frame"].dtype == np.int64
    frames = long[long["table"] == "angles"]
    inside = frames["stride"] >= 0
    assert frames.loc[inside, "percent"].between(0, 100).all() and frames.loc[~inside, "percent"].isna().all()
    write_parquet(long, tmp_path / "k.parquet", metadata={"stage": "kinematics"})
    back = kin.split_kinematics(read_parquet(tmp_path / "k.parquet"))
    for got, want in zip(back, tables, strict=True):
        pd.testing.assert_frame_equal(got, want[got.columns.tolist()], check_dtype=False)


# -------------------------------------------------------------------------------------------- real data


def test_real_vicon_gait_hc050a11(hc050):
    strikes = kin.heel_strikes(hc050, fps=100.0)
    # SOURCES.md: 3 right heel contacts (2 full strides); a child's stride is ~1 s
    assert len(strikes) == 3
    assert np.all((np.diff(strikes) > 0.8) & (np.diff(strikes) < 1.3))
    if HC050_C3D.exists():
        events = c3d_events(HC050_C3D, "Foot Strike", "Right")
        assert len(events) >= 1  # this file labels only one right foot strike (at 0.72 s)
        for e in events:
            # within 2 frames of the recorded event (measured: -0.9 frame)
            assert np.abs(strikes - e).min() < 0.02 + 1e-9
    angles, cycles, summary, _ = kin.kinematics_table(hc050, fps=100.0)
    assert cycles["stride"].nunique() == 2
    knee_peak = summary["knee_mean_deg"].max()
    assert 50 < knee_peak < 75, knee_peak  # measured 52.4 deg (thigh line from ASIS, not the hip centre)
    assert 60 < summary.loc[summary["knee_mean_deg"].idxmax(), "percent"] < 80  # peak in swing
    # ankle: plantarflexion peak just after toe-off (~60-65 %), hip: extension peak in late stance (~50 %)
    assert 55 < summary.loc[summary["ankle_mean_deg"].idxmin(), "percent"] < 70
    assert 40 < summary.loc[summary["hip_mean_deg"].idxmin(), "percent"] < 60


def test_real_opensim_rajagopal_walk():
    path = REALDATA / "opensim_models" / "Rajagopal_motion_capture_walk.trc"
    if not path.exists():
        pytest.skip(f"real data {path} absent")
    t, xyz, names = read_trc(path)  # Y up, walking along +X: already our lab frame
    cols = [names.index(n) for n in ("R.Shoulder", "R.ASIS", "R.Knee", "R.Ankle", "R.Heel", "R.Toe")]
    table = points_table(xyz[:, cols], t, kin.ROLES)
    angles, cycles, summary, strikes = kin.kinematics_table(table, fps=100.0)
    # SOURCES.md: 2 right heel contacts (1 full stride); an adult stride lasts ~1.0-1.3 s (measured 1.14 s)
    assert len(strikes) == 2
    assert 0.9 < np.diff(strikes["time_s"])[0] < 1.4
    assert 50 < summary["knee_mean_deg"].max() < 75  # measured 55.3 deg
    assert 60 < summary.loc[summary["knee_mean_deg"].idxmax(), "percent"] < 80


def test_real_qualisys_gait_heel_strikes():
    if not QUALISYS_C3D.exists():
        pytest.skip(f"real data {QUALISYS_C3D} absent")
    names = ["R_SAJ", "R_FTC", "R_FLE", "R_FAL", "R_FCC", "R_FM5"]
    xyz, rate = c3d_points(QUALISYS_C3D, names)
    lab = np.stack([xyz[..., 0], xyz[..., 2], -xyz[..., 1]], axis=-1)  # Z up, walking along +X
    table = points_table(lab, np.arange(len(lab)) / rate, kin.ROLES)
    strikes = kin.heel_strikes(table, fps=rate)
    events = c3d_events(QUALISYS_C3D, "RHS")
    assert len(events) == len(strikes) == 2
    # within 2 frames at 200 Hz (measured -1.5 and -0.3 frames)
    assert np.abs(strikes - events).max() < 2.0 / rate
    angles = kin.sagittal_angles(table)
    assert 50 < angles["knee_deg"].max() < 75  # measured 63.9 deg


# ---------------------------------------------------------------------------------------------- figures


def _texts_inside(fig) -> None:
    """Everything drawn (titles, labels, tick labels, legend) lies inside the figure: nothing is clipped."""
    fig.canvas.draw()
    tight = fig.get_tightbbox(fig.canvas.get_renderer())  # inches
    width, height = fig.get_size_inches()
    assert tight.x0 >= -0.01 and tight.y0 >= -0.01, tight
    assert tight.x1 <= width + 0.01 and tight.y1 <= height + 0.01, tight


def test_plot_gait_cycles(walk, tmp_path):
    plan, times, pos = walk
    noisy = pos + np.random.default_rng(0).normal(0, 1.0, pos.shape)
    angles, cycles, summary, strikes = kin.kinematics_table(
        points_table(noisy, times, plan.trial("gait01").markers), fps=FPS
    )
    fig = plots.plot_gait_cycles(summary, cycles)
    axes = fig.get_axes()
    assert len(axes) == 3
    assert [ax.get_title().split(":")[0] for ax in axes] == ["Hip", "Knee", "Ankle"]
    for ax in axes:
        assert ax.get_xlabel() == "gait cycle (%)"
        assert ax.get_ylabel() == "angle (deg)"
        assert ax.get_xlim() == (0.0, 100.0)
        assert len(ax.collections) >= 1  # the SD band
    assert "2 strides" in fig._suptitle.get_text()
    _texts_inside(fig)
    plots.save_figure(fig, tmp_path / "fig2.png", dpi=100)
    assert (tmp_path / "fig2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = plots.plot_gait_cycles(summary)  # without the single strides
    _texts_inside(fig)
    fig = plots.plot_joint_angles(angles, strikes["time_s"])
    assert fig.get_axes()[-1].get_xlabel() == "time (s)"
    _texts_inside(fig)
    plots.save_figure(fig, tmp_path / "angles.png", dpi=100)
    assert (tmp_path / "angles.png").stat().st_size > 1000
