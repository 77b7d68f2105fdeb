"""Benchmarks of kinesync against their limits, measured side by side in one run (issue 7).

Usage: ``.venv/bin/python benchmarks/run.py [--quick]`` (from the repository root). Writes
``benchmarks/results.md`` and ``benchmarks/results.json``; everything else goes to ``benchmarks/work/``.
Every timed comparison runs its two sides interleaved in the same process, repeated, and reports the median.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import statistics
import subprocess
import sys
import textwrap
import time
import traceback
import warnings
from pathlib import Path
from typing import Any
from unittest.mock import patch

import numpy as np
import pandas as pd
import yaml

from kinesync import dlt, video
from kinesync.calibration import calibrate_from_videos
from kinesync.digitise import digitise_markers
from kinesync.filtering import filter_tracks, gap_frames
from kinesync.reconstruct import reconstruct_trial
from kinesync.sim.render import write_avi
from kinesync.simulate import (
    SimulationConfig,
    marker_positions,
    plan_study,
    simulate_study,
    truth_projections,
)
from kinesync.study import load_study
from kinesync.sync import estimate_offsets
from kinesync.video import iter_frames, prestart_decoder, stop_decoder
from kinesync.workflow import FOOT_MARKERS

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
WORK = HERE / "work"
FILTER = {"method": "dft", "cutoff_hz": 6.0, "upsample": 100}
CALIBRATION = {"refine": True}  # the workflow's default (calibration.refine)
# Noise draws averaged for the floor of each trial. The mean abs error of a 40-frame rod trial scatters by
# ~13 % between draws; with 3 draws (before 2026-12-20) the floor of one trial moved its ratio by up to 0.25.
FLOOR_SEEDS = 20


def filter_kw(kind: str, fps: float) -> dict[str, Any]:
    """The workflow's default filter for a trial kind and frame rate: gait adaptive (``filter.adaptive``),
    rods fixed; gaps up to ``filter.max_gap_s`` (0.1 s) filled."""
    return {**FILTER, "adaptive": kind == "gait", "max_gap_frames": gap_frames(0.1, fps)}


RESOLUTIONS = ((320, 240), (640, 480))
#: The pipeline's 3D error re-measured with true parts swapped in (section 5): row key -> column title.
DECOMPOSITION = {
    "digitised_true_cams": "true cameras, true offset",
    "clicked_cams_true_offset": "cameras from clicks, true offset",
    "true_cams_estimated_offset": "true cameras, estimated offset",
}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def cached_study(root: Path, cfg: SimulationConfig) -> Path:
    """Simulate `cfg` into `root` unless `root` already holds exactly that simulation (truth/config.json)."""
    cfg_file = root / "truth" / "config.json"
    if not (cfg_file.exists() and json.loads(cfg_file.read_text()) == json.loads(json.dumps(cfg.to_json()))):
        fresh(root)
        simulate_study(root, cfg)
    return root


def fresh(path: Path) -> Path:
    if path.exists():
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


# ----------------------------------------------------------------------------------------------------------
# 1 + 2: digitiser vs decode-only, memory


def long_gait_study(width: int, height: int) -> Path:
    """A study whose gait trial has ~250 frames (the demo walk recorded at 102 Hz)."""
    root = WORK / f"speed_{width}x{height}"
    if not (root / "study.yaml").exists():
        fresh(root)
        simulate_study(
            root,
            SimulationConfig(width_px=width, height_px=height, fps=102.0, rod_orientations=(), gait_trials=1),
        )
    return root


def decode_fps(path: Path, **kw: Any) -> tuple[float, int]:
    t = time.perf_counter()
    n = 0
    for _, _gray in iter_frames(path, **kw):
        n += 1
    return n / (time.perf_counter() - t), n


def digitise_fps(path: Path, markers: list[str], fps: float, n: int) -> float:
    t = time.perf_counter()
    digitise_markers(path, markers=markers, kind="gait", fps=fps)
    return n / (time.perf_counter() - t)


def handed_over(run: Any, *args: Any) -> tuple[Any, int]:
    """``run(*args)`` and the number of frames this process decoded from packets the decoder process handed
    over (``kinesync.video`` decodes them with ``_decode_packet``, which the thread decoders also call:
    count only with the kept process)."""
    calls = 0
    decode = video._decode_packet

    def counting(packet: np.ndarray) -> np.ndarray | None:
        nonlocal calls
        calls += 1
        return decode(packet)

    with patch.object(video, "_decode_packet", counting):
        out = run(*args)
    return out, calls


def processing_ms_per_frame(path: Path, markers: list[str], fps: float, repeats: int) -> float:
    """The digitiser's own work per frame, ms: the video's frames decoded beforehand and fed to it from memory
    (median of `repeats`); with the decode-only time it tells what limits the digitiser's speed."""
    frames = list(iter_frames(path))
    with patch("kinesync.digitise.iter_frames", lambda *a, **k: iter(frames)):
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            digitise_markers(path, markers=markers, kind="gait", fps=fps)
            times.append(time.perf_counter() - t)
    return 1000 * median(times) / len(frames)


class _OtherCpuBusy:
    """Context: a pure-Python spin loop in another process, on the other CPUs, for as long as it lasts
    (what the kept decoder process is to the digitiser, without its memory traffic)."""

    def __enter__(self) -> _OtherCpuBusy:
        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.3)  # started and spinning
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait()


def _kept_decoder() -> int:
    """PID of the decoder process kept waiting (started now if none waits, and waited for)."""
    if not prestart_decoder(wait=True) or video._WARM is None:
        raise RuntimeError("the decoder process did not start")
    return video._WARM.proc.pid


def bench_speed(repeats: int) -> dict[str, Any]:
    """Section 1, per resolution, interleaved repeats of five runs on the same video: OpenCV decoding alone
    in the calling thread (the strict baseline); decode-only and the digitiser with nothing waiting (a
    short video: the decoder thread); and both again with a decoder process kept waiting
    (``prestart_decoder``; it serves one video after another), as a job digitising several videos has."""
    out: dict[str, Any] = {}
    for w, h in RESOLUTIONS:
        root = long_gait_study(w, h)
        study = load_study(root)
        cam = study.cameras[0]
        video_path = study.video("gait01", cam)
        markers = study.markers_of("gait01")
        fps = study.fps[cam]
        runs: dict[str, list[float]] = {k: [] for k in ("inline", "thread_decode", "thread_digitise")}
        runs |= {"process_decode": [], "process_digitise": []}
        caller_decoded: list[int] = []
        stop_decoder()
        t = time.perf_counter()
        pid = _kept_decoder()
        startup_s = time.perf_counter() - t
        n = 0
        for _ in range(repeats):  # interleaved: the machine's noise hits all alike
            stop_decoder()
            f, n = decode_fps(video_path, prefetch=0)
            runs["inline"].append(f)
            runs["thread_decode"].append(decode_fps(video_path)[0])
            runs["thread_digitise"].append(digitise_fps(video_path, markers, fps, n))
            pid = _kept_decoder()
            runs["process_decode"].append(decode_fps(video_path)[0])
            f, k = handed_over(digitise_fps, video_path, markers, fps, n)
            runs["process_digitise"].append(f)
            caller_decoded.append(k)
            if video._WARM is None or video._WARM.proc.pid != pid:
                raise RuntimeError("the kept decoder process was not the one that served the videos")
        stop_decoder()
        med = {k: median(v) for k, v in runs.items()}
        best = max(med["thread_digitise"], med["process_digitise"])
        out[f"{w}x{h}"] = {
            "frames": n,
            "decode_alone_fps": med["inline"],
            "thread": {
                "decode_fps": med["thread_decode"],
                "digitise_fps": med["thread_digitise"],
                "ratio": med["thread_digitise"] / med["thread_decode"],
            },
            "kept_process": {
                "decode_fps": med["process_decode"],
                "digitise_fps": med["process_digitise"],
                "ratio": med["process_digitise"] / med["process_decode"],
                "startup_s": startup_s,
                # frames the digitiser's process decoded itself (handed over undecoded), median
                "caller_decoded_fraction": median(caller_decoded) / n,
            },
            "ratio": best / med["inline"],  # the target's ratio: the faster digitiser vs decoding alone
            "runs_fps": runs,
            "decode_ms_per_frame": 1000 / med["inline"],
            "processing_ms_per_frame": processing_ms_per_frame(video_path, markers, fps, repeats),
        }
        with _OtherCpuBusy():  # how much a busy second CPU slows the digitiser's own work on this machine
            out[f"{w}x{h}"]["processing_busy_ms_per_frame"] = processing_ms_per_frame(
                video_path, markers, fps, repeats
            )
        log(f"speed {w}x{h}: {out[f'{w}x{h}']['ratio']:.2f} x decode alone")
    return out


MEM_CHILD = textwrap.dedent(
    """
    import sys, json
    from kinesync.digitise import digitise_markers
    def hwm():
        for line in open('/proc/self/status'):
            if line.startswith('VmHWM'):
                return int(line.split()[1])
    before = hwm()
    df = digitise_markers(sys.argv[1], markers=sys.argv[3].split(','), kind='gait', fps=float(sys.argv[2]),
                          min_found_fraction=0.0)
    print(json.dumps({'hwm_kib': hwm(), 'hwm_before_kib': before, 'rows': len(df)}))
    """
)


def bench_memory(factor: int) -> dict[str, Any]:
    root = long_gait_study(*RESOLUTIONS[0])
    study = load_study(root)
    cam = study.cameras[0]
    src = study.video("gait01", cam)
    markers = study.markers_of("gait01")
    fps = study.fps[cam]
    frames = [g for _, g in iter_frames(src)]
    short, long_ = WORK / "mem_short.avi", WORK / f"mem_long_x{factor}.avi"
    write_avi(short, frames, fps=fps, quality=95)  # same encoder for both: only the length differs
    write_avi(
        long_,
        (g for k in range(factor) for g in (frames if k % 2 == 0 else frames[::-1])),
        fps=fps,
        quality=95,
    )
    del frames
    res: dict[str, Any] = {"factor": factor, "frames_short": 0, "runs": []}
    for _ in range(2):
        for name, path in (("short", short), ("long", long_)):
            proc = subprocess.run(
                [sys.executable, "-c", MEM_CHILD, str(path), str(fps), ",".join(markers)],
                capture_output=True,
                text=True,
            )
            if proc.returncode != 0:
                raise RuntimeError(f"digitising {path} failed: {proc.stderr[-800:]}")
            doc = json.loads(proc.stdout.strip().splitlines()[-1])
            res["runs"].append({"video": name, **doc})
    peak = {k: median([r["hwm_kib"] for r in res["runs"] if r["video"] == k]) for k in ("short", "long")}
    base = median([r["hwm_before_kib"] for r in res["runs"]])
    res.update(
        peak_short_mib=peak["short"] / 1024,
        peak_long_mib=peak["long"] / 1024,
        after_imports_mib=base / 1024,
        ratio=peak["long"] / peak["short"],
        frames_short=sum(1 for _ in iter_frames(short)),
    )
    log(f"memory: x{factor} video -> {res['ratio']:.3f} x peak RSS")
    return res


# ----------------------------------------------------------------------------------------------------------
# 3: triangulation vs aniposelib

PEER = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np, cv2
    from aniposelib.cameras import Camera, CameraGroup
    d = np.load(sys.argv[1])
    cams = [Camera(matrix=d['K'][i], dist=np.zeros(5), rvec=cv2.Rodrigues(d['R'][i])[0].ravel(),
                   tvec=d['t'][i], size=tuple(int(x) for x in d['size'])) for i in range(len(d['K']))]
    group = CameraGroup(cams)
    times = []
    for _ in range(int(sys.argv[3])):
        t = time.perf_counter()
        xyz = group.triangulate(d['uv'], undistort=True, progress=False)
        times.append(time.perf_counter() - t)
    np.save(sys.argv[2], xyz)
    import aniposelib
    print(json.dumps({'times_s': times, 'version': getattr(aniposelib, '__version__', '?')}))
    """
)


def peer_python() -> tuple[Path | None, str]:
    venv = WORK / "peer-venv"
    py = venv / "bin" / "python"
    if not py.exists():
        subprocess.run(["python3", "-m", "venv", str(venv)], check=False)
    ok = subprocess.run([str(py), "-c", "import aniposelib, cv2"], capture_output=True, text=True)
    if ok.returncode != 0:
        inst = subprocess.run(
            [str(venv / "bin" / "pip"), "install", "-q", "aniposelib"], capture_output=True, text=True
        )
        ok = subprocess.run([str(py), "-c", "import aniposelib, cv2"], capture_output=True, text=True)
        if ok.returncode != 0:
            return None, (inst.stderr[-800:] + ok.stderr[-800:]).strip()
    return py, ""


def bench_triangulation(n_points: int, repeats: int, sigma_px: float = 0.3) -> dict[str, Any]:
    root = WORK / "tri_study"
    cached_study(root, SimulationConfig(short=True, gait_trials=1, rod_orientations=()))
    cams = json.loads((root / "truth" / "cameras.json").read_text())["cameras"]
    rng = np.random.default_rng(7)
    # points in the walking volume (X walking, Y up, Z lateral), mm
    xyz = np.column_stack(
        [rng.uniform(-1500, 1500, n_points), rng.uniform(0, 1600, n_points), rng.uniform(-400, 400, n_points)]
    )
    uv = []
    for c in cams:
        P = np.asarray(c["P"], float)
        h = np.c_[xyz, np.ones(n_points)] @ P.T
        uv.append(h[:, :2] / h[:, 2:] + rng.normal(0, sigma_px, (n_points, 2)))
    uv_arr = np.stack(uv)
    inputs = WORK / "tri_inputs.npz"
    np.savez(
        inputs,
        uv=uv_arr,
        K=np.array([c["K"] for c in cams]),
        R=np.array([c["R"] for c in cams]),
        t=np.array([np.ravel(c["t"]) for c in cams]),
        size=np.array([cams[0]["width_px"], cams[0]["height_px"]]),
    )
    L = np.array([c["dlt"] for c in cams], float)
    res: dict[str, Any] = {"points": n_points, "noise_px": sigma_px, "cameras": len(cams)}
    py, why = peer_python()
    own_t, peer_t = [], []
    own = peer = None
    peer_doc: dict[str, Any] = {}
    for _ in range(repeats):  # interleaved
        t = time.perf_counter()
        own = dlt.triangulate(L, uv_arr)
        own_t.append(time.perf_counter() - t)
        if py is not None:
            proc = subprocess.run(
                [str(py), "-c", PEER, str(inputs), str(WORK / "tri_peer.npy"), "1"],
                capture_output=True,
                text=True,
            )
            if proc.returncode != 0:
                py, why = None, proc.stderr[-1500:]
                continue
            peer_doc = json.loads(proc.stdout.strip().splitlines()[-1])
            peer_t.append(peer_doc["times_s"][0])
            peer = np.load(WORK / "tri_peer.npy")

    def err(p: np.ndarray) -> dict[str, float]:
        e = np.linalg.norm(p - xyz, axis=1)
        return {"rmse_mm": float(np.sqrt(np.mean(e**2))), "median_mm": float(np.median(e))}

    assert own is not None
    res["kinesync"] = {"points_per_s": n_points / median(own_t), "times_s": own_t, **err(own)}
    if peer is not None:
        res["aniposelib"] = {
            "points_per_s": n_points / median(peer_t),
            "times_s": peer_t,
            "version": peer_doc.get("version"),
            **err(peer),
        }
    else:
        res["aniposelib"] = {"unavailable": why}
    log(
        f"triangulation: {res['kinesync']['points_per_s']:.0f} pts/s vs "
        f"{res['aniposelib'].get('points_per_s', float('nan')):.0f}"
    )
    return res


# ----------------------------------------------------------------------------------------------------------
# 4 + 5: sync accuracy and the noise floor


def rmse_against_truth(points: pd.DataFrame, plan, trial: str, markers, fps: float) -> float:
    frames = np.sort(points["frame"].unique())
    truth = marker_positions(plan, trial, frames / fps)
    idx = {m: i for i, m in enumerate(markers)}
    t_index = np.searchsorted(frames, points["frame"].to_numpy())
    m_index = points["marker"].map(idx).to_numpy()
    diff = points[["x_mm", "y_mm", "z_mm"]].to_numpy() - truth[t_index, m_index]
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def rod_error(points: pd.DataFrame, length_mm: float) -> float:
    a = points[points.marker == "A"].set_index("frame")[["x_mm", "y_mm", "z_mm"]]
    b = points[points.marker == "B"].set_index("frame")[["x_mm", "y_mm", "z_mm"]]
    a, b = a.align(b, join="inner", axis=0)
    return float(np.nanmean(np.abs(np.linalg.norm(a.to_numpy() - b.to_numpy(), axis=1) - length_mm)))


Sigma = dict[tuple[str, str], tuple[float, float]]


def centroid_errors(
    tracks: dict, plan, trial: str, swap: tuple[str, str] | None = None
) -> dict[str, pd.DataFrame]:
    """Per camera, the digitised rows joined with the true projections: ``frame, time_s, marker`` (true
    label), ``u_px_true, v_px_true`` and the error ``du_px, dv_px`` (digitised minus true). With `swap`,
    per camera the better of both labellings (a rod's end labels are only fixed relative to the reference by
    the sync's swap decision)."""
    truth = truth_projections(plan, trial)
    out = {}
    for cam, df in tracks.items():
        best = None
        for labels in [None, swap] if swap else [None]:
            d = (
                df
                if labels is None
                else df.assign(marker=df.marker.map({labels[0]: labels[1], labels[1]: labels[0]}))
            )
            j = d.merge(
                truth[truth.camera == cam][["frame", "marker", "u_px", "v_px"]],
                on=["frame", "marker"],
                suffixes=("", "_true"),
            )
            j = j.assign(du_px=j.u_px - j.u_px_true, dv_px=j.v_px - j.v_px_true)
            if best is None or np.mean(j[["du_px", "dv_px"]].to_numpy() ** 2) < np.mean(
                best[["du_px", "dv_px"]].to_numpy() ** 2
            ):
                best = j
        out[cam] = best[["frame", "time_s", "marker", "u_px_true", "v_px_true", "du_px", "dv_px"]]
    return out


def centroid_noise_px(errors: dict[str, pd.DataFrame]) -> tuple[float, Sigma]:
    """RMS of the centroid errors (`centroid_errors`) over everything (one number, px) and RMS of u and of
    v per (camera, marker)."""
    per = {}
    for cam, j in errors.items():
        for m, g in j.groupby("marker"):
            rms = np.sqrt(np.mean(g[["du_px", "dv_px"]].to_numpy() ** 2, axis=0))
            per[(cam, str(m))] = (float(rms[0]), float(rms[1]))
    e = np.concatenate([j[["du_px", "dv_px"]].to_numpy() for j in errors.values()])
    return float(np.sqrt(np.mean(e**2))), per


def shuffled_filtered(
    plan, trial: str, markers, errors: dict[str, pd.DataFrame], seed: int
) -> dict[str, pd.DataFrame]:
    """True projections + the digitised centroid errors permuted in time within each camera and marker
    (same frames found, same error values, their order lost), through the workflow's filter: what the
    digitised tracks would give if their errors were white."""
    rng = np.random.default_rng(seed)
    filtered = {}
    for cm in plan.cameras:
        j = errors[cm.name].sort_values(["marker", "frame"]).reset_index(drop=True)
        e = j[["du_px", "dv_px"]].to_numpy()
        for idx in j.groupby("marker").indices.values():
            e[idx] = e[rng.permutation(idx)]
        tracks = j[["frame", "time_s", "marker"]].assign(
            u_px=j.u_px_true + e[:, 0], v_px=j.v_px_true + e[:, 1]
        )
        filtered[cm.name] = _filtered_positions(tracks, cm.fps, plan.trial(trial).kind, markers)
    return filtered


def _filtered_positions(
    tracks: pd.DataFrame, fps: float, kind: str, markers, kw: dict[str, Any] | None = None
) -> pd.DataFrame:
    """A camera's positions (``frame, time_s, marker, u_px, v_px``) as a tracks table through the filter
    (`kw`, default the workflow's for the trial kind)."""
    tracks = tracks.assign(quality=1.0, area_px=4.0).sort_values(["frame", "marker"], ignore_index=True)
    return filter_tracks(tracks, fps=fps, markers=markers, **(kw or filter_kw(kind, fps)))


def true_calibrations(plan) -> dict[str, dlt.CalibrationResult]:
    return {
        cm.name: dlt.CalibrationResult(coefficients=np.asarray(cm.dlt, dtype=float)) for cm in plan.cameras
    }


def calibration_error_px(plan, calibs: dict[str, dlt.CalibrationResult], trials: list[str]) -> float:
    """RMS distance, px, between the projections of the trials' true marker positions through the estimated
    and through the true cameras (all cameras, markers and frames): how far off the calibration is where
    the markers are."""
    d = []
    for trial in trials:
        p = truth_projections(plan, trial)[["x_mm", "y_mm", "z_mm"]].to_numpy()
        for cm in plan.cameras:
            d.append(dlt.project(calibs[cm.name].coefficients, p) - dlt.project(np.asarray(cm.dlt, float), p))
    return float(np.sqrt(np.mean(np.sum(np.concatenate(d) ** 2, axis=1))))


def floor_filtered(
    plan, trial: str, markers, sigma: Sigma, seed: int, kw: dict[str, Any] | None = None
) -> dict[str, pd.DataFrame]:
    """True projections + white noise of the measured centroid size of each camera, marker and axis
    (`sigma`, px), through the same filter (`kw`, default the workflow's for the trial kind)."""
    truth = truth_projections(plan, trial)
    rng = np.random.default_rng(seed)
    pooled = tuple(np.sqrt(np.mean(np.square(list(sigma.values())), axis=0)))  # for markers never found
    filtered = {}
    for cm in plan.cameras:
        t = truth[truth.camera == cm.name][["frame", "time_s", "marker", "u_px", "v_px"]].copy()
        sd = np.array([sigma.get((cm.name, m), pooled) for m in t.marker])
        t[["u_px", "v_px"]] += rng.normal(0.0, 1.0, size=(len(t), 2)) * sd
        filtered[cm.name] = _filtered_positions(t, cm.fps, plan.trial(trial).kind, markers, kw)
    return filtered


def true_points(plan, study, markers, filtered: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """3D points of filtered tracks with the true cameras and the true clock offsets."""
    offsets = {cm.name: cm.t0_s for cm in plan.cameras}
    return reconstruct_trial(
        filtered, true_calibrations(plan), offsets, reference=study.reference, fps=study.fps, markers=markers
    )


def floor_points(
    plan, study, trial: str, markers, sigma: Sigma, seed: int, kw: dict[str, Any] | None = None
) -> pd.DataFrame:
    """True projections + centroid-sized noise, same filter, true cameras, true offset."""
    return true_points(plan, study, markers, floor_filtered(plan, trial, markers, sigma, seed, kw))


def lag1_correlation(errors: dict[str, pd.DataFrame]) -> float:
    """Correlation of the centroid error with itself one frame later, pooled over cameras, markers and both
    axes (each series' mean removed; pairs of consecutive frames found): 0 for white errors, > 0 for errors
    that change slowly (and so pass a low-pass filter more than white noise would)."""
    num = den = 0.0
    for j in errors.values():
        for _, g in j.groupby("marker"):
            g = g.sort_values("frame")
            e = g[["du_px", "dv_px"]].to_numpy()
            e = e - e.mean(axis=0)
            nxt = np.diff(g.frame.to_numpy()) == 1
            num += float(np.sum(e[:-1][nxt] * e[1:][nxt]))
            den += float(np.sum(e**2))
    return num / den if den > 0 else float("nan")


def one_sync_study(i: int, width: int, height: int, offset: float) -> dict[str, Any]:
    root = WORK / "sync" / f"s{i:02d}_{width}"
    cfg = SimulationConfig(
        seed=100 + i,
        width_px=width,
        height_px=height,
        short=True,
        gait_trials=1,
        rod_orientations=(("vertical", "progressional", "lateral")[i % 3],),
        offset_frames=(offset,),
    )
    cached_study(root, cfg)
    plan = plan_study(cfg)
    study = load_study(root)
    calibs = calibrate_from_videos(study, **CALIBRATION)
    L = {c: calibs[c].coefficients for c in calibs}
    calib_err_px = calibration_error_px(
        plan, calibs, [t.name for t in plan.trials if t.kind != "calibration"]
    )
    other = [c for c in study.cameras if c != study.reference][0]
    true_s = plan.camera(other).t0_s - plan.camera(study.reference).t0_s
    fps = study.fps[other]
    rows = []
    for trial in [t.name for t in plan.trials if t.kind != "calibration"]:
        markers = study.markers_of(trial)
        kind = study.trial(trial).kind
        tracks = {
            c: digitise_markers(study.video(trial, c), markers=markers, kind=kind, fps=study.fps[c])
            for c in study.cameras
        }
        filtered = {
            c: filter_tracks(tracks[c], fps=study.fps[c], markers=markers, **filter_kw(kind, study.fps[c]))
            for c in tracks
        }
        swap_pairs = [tuple(study.rod_markers)] if kind == "rod" else []
        row: dict[str, Any] = {
            "study": root.name,
            "calibration_error_px": calib_err_px,
            "trial": trial,
            "kind": kind,
            "resolution": f"{width}x{height}",
            "true_offset_frames": offset,
        }
        geo = None
        for method in ("geometric", "xcorr", "peak"):
            try:
                r = estimate_offsets(
                    filtered,
                    L,
                    reference=study.reference,
                    fps=study.fps,
                    markers=markers,
                    swap_pairs=swap_pairs,
                    method=method,
                )
                e = r.offsets_s[other] - true_s
                row[f"{method}_err_ms"] = 1000 * e
                row[f"{method}_err_frames"] = e * fps
                if method == "geometric":
                    geo = r
            except Exception as exc:  # a method failing is a result too
                row[f"{method}_err_ms"] = float("nan")
                row[f"{method}_failed"] = f"{type(exc).__name__}: {exc}"[:200]
        # 5: pipeline vs noise floor (geometric sync, calibration from clicks)
        if geo is not None:

            def points(filtered_, cams, offsets, swaps, markers=markers) -> pd.DataFrame:
                return reconstruct_trial(
                    filtered_,
                    cams,
                    offsets,
                    reference=study.reference,
                    fps=study.fps,
                    markers=markers,
                    swaps=swaps,
                )

            pts = points(filtered, calibs, geo.offsets_s, geo.swapped)
            errors = centroid_errors(tracks, plan, trial, tuple(study.rod_markers) if kind == "rod" else None)
            noise_px, sigma = centroid_noise_px(errors)
            floors = [floor_points(plan, study, trial, markers, sigma, s) for s in range(FLOOR_SEEDS)]
            row["centroid_noise_px"] = noise_px
            row["centroid_error_lag1"] = lag1_correlation(errors)
            # The information limit of the geometric sync: the same estimator on true projections + white
            # noise of the measured centroid size, with the true cameras (no calibration error).
            true_L = {c: np.asarray(plan.camera(c).dlt, float) for c in study.cameras}
            fl = estimate_offsets(
                floor_filtered(plan, trial, markers, sigma, 0),
                true_L,
                reference=study.reference,
                fps=study.fps,
                markers=markers,
                swap_pairs=swap_pairs,
                method="geometric",
            )
            row["geometric_floor_err_frames"] = (fl.offsets_s[other] - true_s) * fps
            row["geometric_sigma_frames"] = geo.uncertainty_s[other] * fps
            # Decomposition of the pipeline's error: the digitised tracks reconstructed with the true cameras
            # and/or the true offset in place of the estimated ones (DECOMPOSITION).
            true_off = {c: plan.camera(c).t0_s - plan.camera(study.reference).t0_s for c in study.cameras}
            parts = {
                "digitised_true_cams": (true_calibrations(plan), true_off),
                "clicked_cams_true_offset": (calibs, true_off),
                "true_cams_estimated_offset": (true_calibrations(plan), geo.offsets_s),
            }

            def measure(points: pd.DataFrame, trial=trial, kind=kind, markers=markers) -> float:
                if kind == "gait":
                    return rmse_against_truth(points, plan, trial, markers, study.fps[study.reference])
                return rod_error(points, plan.config.rod_length_mm)

            row["pipeline"] = measure(pts)
            for name, (cams, offsets) in parts.items():
                row[name] = measure(points(filtered, cams, offsets, geo.swapped))
            draws = [measure(f) for f in floors]
            row["shuffled"] = float(
                np.mean(
                    [
                        measure(
                            true_points(
                                plan, study, markers, shuffled_filtered(plan, trial, markers, errors, s)
                            )
                        )
                        for s in range(FLOOR_SEEDS)
                    ]
                )
            )
            row["floor"] = float(np.mean(draws))
            row["floor_cv"] = float(np.std(draws, ddof=1) / np.mean(draws))
            row["floor_ratio"] = row["pipeline"] / row["floor"]
            if kind == "gait":  # also the paper's fixed 6 Hz filter, pipeline (own sync) and floor
                fixed = {
                    c: filter_tracks(tracks[c], fps=study.fps[c], markers=markers, **FILTER) for c in tracks
                }
                geo_f = estimate_offsets(
                    fixed, L, reference=study.reference, fps=study.fps, markers=markers, method="geometric"
                )
                row["pipeline_fixed"] = measure(points(fixed, calibs, geo_f.offsets_s, geo_f.swapped))
                row["floor_fixed"] = float(
                    np.mean(
                        [
                            measure(floor_points(plan, study, trial, markers, sigma, s, FILTER))
                            for s in range(FLOOR_SEEDS)
                        ]
                    )
                )
        rows.append(row)
    return {"rows": rows}


def bench_sync(n_studies: int) -> dict[str, Any]:
    rng = np.random.default_rng(2027)
    rows = []
    for i in range(n_studies):
        w, h = RESOLUTIONS[i % 2]
        whole = int(rng.integers(1, 9))
        sign = 1 if (i // 2) % 2 == 0 else -1  # both signs at both resolutions
        offset = float(np.round(sign * (whole + rng.uniform(0.05, 0.95)), 3))
        try:
            rows += one_sync_study(i, w, h, offset)["rows"]
        except Exception as exc:
            rows.append({"study": f"s{i:02d}_{w}", "error": f"{type(exc).__name__}: {exc}"[:300]})
            traceback.print_exc()
        log(f"sync study {i + 1}/{n_studies} done")
    df = pd.DataFrame(rows)
    summary: dict[str, Any] = {"trials": int(df["trial"].notna().sum()) if "trial" in df else 0}
    for method in ("geometric", "xcorr", "peak"):
        col = f"{method}_err_ms"
        if col not in df:
            continue
        for res in ("all", *[f"{w}x{h}" for w, h in RESOLUTIONS], "gait", "rod"):
            if res in ("gait", "rod"):
                sub = df[df.kind == res] if "kind" in df else df.iloc[:0]
            else:
                sub = df if res == "all" else df[df.resolution == res]
            e = sub[col].abs().dropna()
            ef = sub[f"{method}_err_frames"].abs().dropna()
            summary[f"{method}/{res}"] = {
                "n": int(len(e)),
                "failed": int(sub[col].isna().sum()),
                "median_ms": float(e.median()) if len(e) else None,
                "p95_ms": float(e.quantile(0.95)) if len(e) else None,
                "max_ms": float(e.max()) if len(e) else None,
                "median_frames": float(ef.median()) if len(ef) else None,
                "p95_frames": float(ef.quantile(0.95)) if len(ef) else None,
                "max_frames": float(ef.max()) if len(ef) else None,
            }
    if "geometric_floor_err_frames" in df:
        for kind in ("gait", "rod"):
            sub = df[df.kind == kind]
            ef = sub["geometric_floor_err_frames"].abs().dropna()
            eg = sub["geometric_err_frames"].abs().dropna()
            z = (sub["geometric_err_frames"] / sub["geometric_sigma_frames"]).abs().dropna()
            summary[f"geometric_floor/{kind}"] = {
                "n": int(len(ef)),
                "floor_median_frames": float(ef.median()) if len(ef) else None,
                "floor_max_frames": float(ef.max()) if len(ef) else None,
                "pipeline_median_frames": float(eg.median()) if len(eg) else None,
                "pipeline_max_frames": float(eg.max()) if len(eg) else None,
                "within_3_sigma": int((z <= 3).sum()),
            }
    floor: dict[str, Any] = {}
    if "floor_ratio" in df:
        for kind, what in (("rod", "separation mean abs error"), ("gait", "gait 3D RMSE")):
            sub = df[df.kind == kind].dropna(subset=["floor_ratio"])
            floor[kind] = {
                "what": what,
                "n": int(len(sub)),
                "median_ratio": float(sub.floor_ratio.median()),
                "max_ratio": float(sub.floor_ratio.max()),
                "median_pipeline_mm": float(sub.pipeline.median()),
                "median_floor_mm": float(sub.floor.median()),
                "median_floor_cv": float(sub.floor_cv.median()) if "floor_cv" in sub else None,
                "median_centroid_noise_px": float(sub.centroid_noise_px.median()),
                "median_calibration_error_px": float(sub.calibration_error_px.median())
                if "calibration_error_px" in sub
                else None,
            }
            for name in (*DECOMPOSITION, "shuffled"):
                if name in sub:
                    floor[kind][f"median_{name}_mm"] = float(sub[name].median())
                    floor[kind][f"median_{name}_ratio"] = float((sub[name] / sub.floor).median())
            if "centroid_error_lag1" in sub:
                floor[kind]["median_centroid_error_lag1"] = float(sub.centroid_error_lag1.median())
        sub = (
            df[df.kind == "gait"].dropna(subset=["pipeline_fixed"]) if "pipeline_fixed" in df else df.iloc[:0]
        )
        if len(sub):
            floor["gait_fixed"] = {
                "what": "gait 3D RMSE, fixed 6 Hz filter (the paper's; `filter.adaptive: false`)",
                "n": int(len(sub)),
                "median_ratio": float((sub.pipeline_fixed / sub.floor_fixed).median()),
                "max_ratio": float((sub.pipeline_fixed / sub.floor_fixed).max()),
                "median_pipeline_mm": float(sub.pipeline_fixed.median()),
                "median_floor_mm": float(sub.floor_fixed.median()),
            }
    return {"summary": summary, "floor": floor, "rows": df.to_dict(orient="records")}


# ----------------------------------------------------------------------------------------------------------
# 6: whole pipeline with snakemake


MULTICAM = (  # (cameras, seed, offsets of the non-reference cameras in frames)
    (3, 301, (4.31, -6.77)),
    (4, 302, (-2.45, 9.12, 1.58)),
    (6, 303, (3.2, -5.7, 12.9, -1.1, 0.4)),
)


def bench_multicam() -> dict[str, Any]:
    """Sync of 3-6 cameras: each camera against the reference alone (``all_pairs=False``) against all pairs
    (the default), on the same digitised tracks and calibrations from clicks (320x240, short trials): offset
    errors, and the 3D error (gait RMSE against the truth, rod mean abs separation error) with either and with
    the true offsets."""
    rows = []
    for n_cam, seed, offsets in MULTICAM:
        root = WORK / "multicam" / f"c{n_cam}"
        cfg = SimulationConfig(seed=seed, n_cameras=n_cam, short=True, offset_frames=offsets)
        cached_study(root, cfg)
        plan = plan_study(cfg)
        study = load_study(root)
        calibs = calibrate_from_videos(study, **CALIBRATION)
        ref = study.reference
        true = {cm.name: cm.t0_s - plan.camera(ref).t0_s for cm in plan.cameras if cm.name != ref}
        for trial in [t.name for t in plan.trials if t.kind != "calibration"]:
            markers = study.markers_of(trial)
            kind = study.trial(trial).kind
            filtered = {}
            for c in study.cameras:
                tracks = digitise_markers(study.video(trial, c), markers=markers, kind=kind, fps=study.fps[c])
                kw = filter_kw(kind, study.fps[c])
                filtered[c] = filter_tracks(tracks, fps=study.fps[c], markers=markers, **kw)
            labels = {  # the workflow's label options of the trial kind
                "swap_pairs": [tuple(study.rod_markers)] if kind == "rod" else [],
                "label_groups": [FOOT_MARKERS] if kind == "gait" else [],
            }
            row: dict[str, Any] = {"cameras": n_cam, "trial": trial, "kind": kind}
            found = {}
            for name, all_pairs in (("reference_pairs", False), ("all_pairs", True)):
                t0 = time.perf_counter()
                r = estimate_offsets(
                    filtered,
                    calibs,
                    reference=ref,
                    fps=study.fps,
                    markers=markers,
                    all_pairs=all_pairs,
                    **labels,
                )
                row[f"{name}_s"] = time.perf_counter() - t0
                err = [(r.offsets_s[c] - true[c]) * study.fps[c] for c in true]
                row[f"{name}_offset_rms_frames"] = float(np.sqrt(np.mean(np.square(err))))
                row[f"{name}_offset_max_frames"] = float(np.max(np.abs(err)))
                found[name] = r
            for name, off in (
                ("reference_pairs", found["reference_pairs"].offsets_s),
                ("all_pairs", found["all_pairs"].offsets_s),
                ("true_offsets", true),
            ):
                pts = reconstruct_trial(
                    filtered,
                    calibs,
                    off,
                    reference=ref,
                    fps=study.fps,
                    markers=markers,
                    swaps=found["all_pairs"].swapped,
                    label_groups=labels["label_groups"],
                    swap_groups=labels["swap_pairs"],
                )
                row[f"{name}_3d_mm"] = (
                    rmse_against_truth(pts, plan, trial, markers, study.fps[ref])
                    if kind == "gait"
                    else rod_error(pts, study.rod_length_mm)
                )
            rows.append(row)
        log(f"multicam study with {n_cam} cameras done")
    df = pd.DataFrame(rows)
    summary: dict[str, Any] = {"trials": len(df)}
    for name in ("reference_pairs", "all_pairs"):
        summary[f"{name}_offset_rms_frames"] = float(np.sqrt(np.mean(df[f"{name}_offset_rms_frames"] ** 2)))
        summary[f"{name}_3d_mm"] = float(df[f"{name}_3d_mm"].mean())
        summary[f"{name}_s"] = float(df[f"{name}_s"].mean())
    summary["true_offsets_3d_mm"] = float(df["true_offsets_3d_mm"].mean())
    summary["worst_3d_change_mm"] = float((df["all_pairs_3d_mm"] - df["reference_pairs_3d_mm"]).max())
    return {"summary": summary, "rows": rows}


def run_snakemake(workdir: Path, *args: str) -> tuple[float, subprocess.CompletedProcess]:
    """Run the workflow in ``workdir`` on its ``studies.yaml`` (the tests' command line); (wall time s, the
    finished process)."""
    sys.path.insert(0, str(REPO / "tests"))
    from workflow_helpers import snakemake_cmd

    t = time.perf_counter()
    proc = subprocess.run(
        snakemake_cmd(workdir, *args, "--configfile", "studies.yaml"),
        capture_output=True,
        text=True,
        cwd=workdir,
    )
    return time.perf_counter() - t, proc


def snakemake(workdir: Path, *args: str) -> tuple[float, int]:
    """Run the workflow in ``workdir`` (:func:`run_snakemake`); (wall time s, jobs it ran); raises if it
    fails."""
    dt, proc = run_snakemake(workdir, *args)
    from workflow_helpers import jobs_planned  # importable once run_snakemake has put tests/ on the path

    if proc.returncode != 0:
        raise RuntimeError(f"snakemake failed in {workdir}: {proc.stderr[-1500:]}")
    return dt, len(jobs_planned(proc))


def rod_study(n_rods: int, base: Path) -> Path:
    """`base` (1 rod trial) with the rod trial duplicated to `n_rods` trials (video folders + trials.tsv)."""
    root = WORK / "wf" / f"rods{n_rods:02d}"
    fresh(root)
    shutil.copytree(base, root)
    tsv = (root / "trials.tsv").read_text().splitlines()
    rod_rows = [r for r in tsv if r.startswith("rod_")]
    name = rod_rows[0].split("\t")[0]
    for k in range(2, n_rods + 1):
        new = f"{name}{k:02d}"
        shutil.copytree(root / "raw" / name, root / "raw" / new)
        tsv.append(rod_rows[0].replace(name, new, 1))
    (root / "trials.tsv").write_text("\n".join(tsv) + "\n")
    return root


def bench_workflow(rod_counts: tuple[int, ...]) -> dict[str, Any]:
    base = WORK / "wf" / "base"
    if not (base / "study.yaml").exists():
        fresh(base)
        simulate_study(
            base,
            SimulationConfig(
                seed=11, short=True, gait_trials=0, rod_orientations=("vertical",), offset_frames=(-3.62,)
            ),
        )
    gait_base = WORK / "wf" / "small"
    if not (gait_base / "study.yaml").exists():
        fresh(gait_base)
        simulate_study(
            gait_base,
            SimulationConfig(
                seed=11, short=True, gait_trials=1, rod_orientations=("vertical",), offset_frames=(-3.62,)
            ),
        )
    out: dict[str, Any] = {}

    def run(study: Path, tag: str) -> dict[str, float]:
        wd = fresh(WORK / "wf" / f"run_{tag}")
        wd.mkdir()
        (wd / "studies.yaml").write_text(
            yaml.safe_dump({"studies": {study.name.replace("_", "-"): str(study)}})
        )
        first, jobs = snakemake(wd)
        noop, noop_jobs = snakemake(wd)
        return {"from_scratch_s": first, "jobs": jobs, "noop_rerun_s": noop, "noop_jobs": noop_jobs}

    out["small_study(1 gait + 1 rod)"] = run(gait_base, "small")
    log(f"workflow small: {out['small_study(1 gait + 1 rod)']}")
    scaling = {}
    for n in rod_counts:
        scaling[str(n)] = run(rod_study(n, base), f"rods{n}")
        log(f"workflow {n} rod trials: {scaling[str(n)]}")
    out["rod_trials"] = scaling
    return out


# ----------------------------------------------------------------------------------------------------------
# 7: generalisation sweep (opt-in: --only sweep)


def _realdata() -> Path:
    """The shared real recordings (as tests/realdata.py: KINESYNC_REALDATA, the checkout's sibling
    shared/realdata, else the development machine's)."""
    sys.path.insert(0, str(REPO / "tests"))
    from realdata import REALDATA

    return REALDATA


_RAJAGOPAL_MARKERS = ("R.Shoulder", "R.ASIS", "R.Knee", "R.Ankle", "R.Heel", "R.Toe")
#: Studies unlike the demo (short trials): name -> (what varies, SimulationConfig fields; "trc" names a file
#: of the shared real recordings, the case is skipped when it is absent).
SWEEP: dict[str, tuple[str, dict[str, Any]]] = {
    "c3": ("3 cameras", {"seed": 401, "n_cameras": 3, "offset_frames": (3.41, -8.77)}),
    "c6": ("6 cameras", {"seed": 403, "n_cameras": 6, "offset_frames": (1.3, -4.6, 7.9, -2.2, 9.45)}),
    "r640": ("640x480", {"seed": 405, "width_px": 640, "height_px": 480, "offset_frames": (12.52,)}),
    "conv25": ("cameras 25 deg apart", {"seed": 502, "convergence_deg": 25.0, "offset_frames": (8.64,)}),
    "conv90": ("cameras 90 deg apart", {"seed": 501, "convergence_deg": 90.0, "offset_frames": (-5.31,)}),
    "small": ("15 mm markers", {"seed": 504, "marker_diameter_mm": 15.0, "offset_frames": (-2.83,)}),
    "noisy": (
        "noise 4 grey levels, JPEG 60",
        {"seed": 505, "noise_sigma": 4.0, "jpeg_quality": 60, "offset_frames": (6.12,)},
    ),
    "shutter100": ("1/100 s shutter", {"seed": 511, "exposure_s": 0.01, "offset_frames": (-3.72,)}),
    "shutter50": ("1/50 s shutter", {"seed": 506, "exposure_s": 0.02, "offset_frames": (-9.45,)}),
    "fast": (
        "walk 1.7 m/s, rods 2 m/s",
        {
            "seed": 507,
            "stride_period_s": 0.85,
            "walking_speed_mm_s": 1700.0,
            "rod_speed_mm_s": 2000.0,
            "offset_frames": (4.58,),
        },
    ),
    "fps3": (
        "3 cameras at 25, 30, 50 fps",
        {"seed": 705, "n_cameras": 3, "fps": (25.0, 30.0, 50.0), "offset_frames": (3.3, -6.6)},
    ),
    "wide": ("offset 37.6 frames (1.5 s)", {"seed": 704, "offset_frames": (37.61,)}),
    "pal_dv": (
        "720x576 interlaced, bottom field first (PAL DV)",
        {
            "seed": 513,
            "width_px": 720,
            "height_px": 576,
            "interlaced": "bottom_first",
            "offset_frames": (-6.58,),
        },
    ),
    "rec3": (
        "recorded walk (Vicon), 3 cameras",
        {"seed": 604, "n_cameras": 3, "offset_frames": (2.57, -4.91), "trc": "derived/HC050A11_right6.trc"},
    ),
    "rec_rj": (
        "recorded walk (OpenSim Rajagopal)",
        {
            "seed": 510,
            "offset_frames": (5.03,),
            "trc": "opensim_models/Rajagopal_motion_capture_walk.trc",
            "gait_trc_markers": _RAJAGOPAL_MARKERS,
        },
    ),
}


def _sweep_score(root: Path, results: Path) -> dict[str, Any]:
    """One sweep study's workflow results against its truth: the largest offset error (frames, over cameras
    and trials), each rod's mean abs separation error (synchronised, filtered), each walk's 3D RMSE and the
    fraction of its frame x marker points reconstructed."""
    cfg = SimulationConfig.from_json(json.loads((root / "truth" / "config.json").read_text()))
    plan, study = plan_study(cfg), load_study(root)
    ref = study.reference
    true = {cm.name: cm.t0_s - plan.camera(ref).t0_s for cm in plan.cameras if cm.name != ref}
    out: dict[str, Any] = {
        "cameras": len(study.cameras),
        "offset_error_frames": 0.0,
        "rods_mm": {},
        "gait": {},
    }
    for t in study.trials:
        if t.kind == "calibration":
            continue
        sync = json.loads((results / "sync" / f"{t.name}.json").read_text())
        err = [abs(sync["offsets_s"][c] - true[c]) * study.fps[c] for c in true]
        out["offset_error_frames"] = max(out["offset_error_frames"], max(err))
        if t.kind == "gait":
            pts = pd.read_parquet(results / "points3d" / f"{t.name}.parquet")
            markers = study.markers_of(t.name)
            out["gait"][t.name] = {
                "rmse_mm": rmse_against_truth(pts, plan, t.name, markers, study.rates[ref]),
                "markers_per_frame": len(pts) / (pts["frame"].nunique() * len(markers)),
            }
    sep = pd.read_csv(results / "accuracy" / "separation.csv")
    sep = sep[sep["variant"] == "sync_filtered"]
    out["rods_mm"] = {r.orientation: float(r.mean_abs_error_mm) for r in sep.itertuples()}
    return out


def bench_sweep(quick: bool) -> dict[str, Any]:
    """Section 7: simulate the :data:`SWEEP` studies, run the workflow on all of them at once (``snakemake
    --cores 2 --keep-going``, the default config), and score each against its truth."""
    cases = dict(list(SWEEP.items())[:3]) if quick else SWEEP
    realdata = _realdata()
    roots: dict[str, Path] = {}
    skipped: dict[str, str] = {}
    for name, (_, kw) in cases.items():
        kw = dict(kw)
        trc = kw.pop("trc", None)
        if trc is not None:
            if not (realdata / trc).is_file():
                skipped[name] = f"{realdata / trc} absent"
                continue
            kw["gait_trc"] = str(realdata / trc)
        roots[name] = cached_study(WORK / "sweep" / name, SimulationConfig(short=True, name=name, **kw))
    wd = fresh(WORK / "sweep" / "run")
    wd.mkdir()
    (wd / "studies.yaml").write_text(yaml.safe_dump({"studies": {n: str(r) for n, r in roots.items()}}))
    wall_s, proc = run_snakemake(wd, "--keep-going")
    rows: dict[str, Any] = {"wall_s": wall_s, "returncode": proc.returncode, "cases": {}}
    if proc.returncode:  # which studies failed, and why, is in the workflow's own log
        rows["stderr_tail"] = proc.stderr[-3000:]
    for name, root in roots.items():
        what = cases[name][0]
        try:
            rows["cases"][name] = {"what": what, **_sweep_score(root, wd / "results" / name)}
        except Exception as exc:  # a failed study: its outputs are missing
            rows["cases"][name] = {"what": what, "error": f"{type(exc).__name__}: {exc}"}
        log(f"sweep {name}: {rows['cases'][name]}")
    rows["skipped"] = skipped
    return rows


# ----------------------------------------------------------------------------------------------------------
# report


def fmt(x: Any, spec: str = ".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def verdict(ok: bool) -> str:
    return "**met**" if ok else "**MISSED**"


def _spin(n: int) -> float:
    """Seconds of a fixed pure-Python loop (one core's speed)."""
    t = time.perf_counter()
    acc = 0
    for i in range(n):
        acc += i * i
    return time.perf_counter() - t


def machine_probe(n: int = 3_000_000) -> dict[str, Any]:
    """The CPU model, one core's speed, and how much two busy processes slow each other down (shared
    or hyper-threaded cores give > 1): speed ratios of two runs are only comparable on like machines."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    alone = min(_spin(n) for _ in range(3))
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2) as pool:
        pool.submit(_spin, 1000).result()  # workers started before timing
        together = max(pool.map(_spin, [n, n]))
    return {"cpu_model": model, "spin_loop_s": alone, "two_process_slowdown": together / alone}


def write_markdown(res: dict[str, Any], path: Path) -> None:
    L: list[str] = [
        "# kinesync benchmarks",
        "",
        f"Run {res['meta']['started_utc']} UTC, {res['meta']['mode']} mode, {res['meta']['wall_s']:.0f} s, "
        f"{res['meta']['machine']}. Generated by `benchmarks/run.py`; raw numbers in `results.json`.",
        "",
    ]
    meta = res["meta"]
    if "spin_loop_s" in meta:
        L += [
            f"CPU: {meta['cpu_model'] or 'unknown'}; a fixed pure-Python loop took "
            f"{meta['spin_loop_s']:.3f} s on one core, and two copies at once ran "
            f"{meta['two_process_slowdown']:.2f}x slower each (1.0 = two independent cores). Speed ratios "
            "depend on the machine: compare runs on like machines.",
            "",
        ]
    up = res["meta"].get("updated")
    if up:
        L += [f"Sections {', '.join(up['sections'])} re-run at {up['started_utc']} UTC (`--only`).", ""]
    s = res.get("speed")
    if isinstance(s, dict) and "error" not in s:
        L += [
            "## 1. Digitiser vs decode-only (target: digitiser >= 0.8 x decode)",
            "",
            f"Median of {res['meta']['repeats']} interleaved repeats, one camera's gait video, frames/s. "
            "*Decode alone*: OpenCV decoding in the calling thread, nothing else (the strict baseline). "
            "*Thread*: nothing waiting, so `iter_frames` decodes a short video in a background thread. "
            "*Kept process*: a decoder process waits (`prestart_decoder`; after a video it waits for the "
            "next one), as in a job digitising several videos; its start-up is paid once. Each set-up's "
            "ratio is "
            "against its own decode-only run; the target's ratio is the faster digitiser against decoding "
            "alone.",
            "",
            "| video | frames | decode alone | thread: decode / digitiser (ratio) "
            "| kept process: decode / digitiser (ratio) | target ratio | target | decode alone ms/frame "
            "| digitiser's own work ms/frame (the other CPU busy) | process start-up s "
            "| frames the digitiser decoded itself |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for k, v in s.items():
            own, busy = v.get("processing_ms_per_frame"), v.get("processing_busy_ms_per_frame")
            th, kp = v.get("thread", {}), v.get("kept_process", {})
            if not th or not kp:  # results of an older runner
                continue
            L.append(
                f"| {k} | {v['frames']} | {v['decode_alone_fps']:.0f} | {th['decode_fps']:.0f} / "
                f"{th['digitise_fps']:.0f} ({th['ratio']:.2f}) | {kp['decode_fps']:.0f} / "
                f"{kp['digitise_fps']:.0f} ({kp['ratio']:.2f}) | {v['ratio']:.2f} | "
                f"{verdict(v['ratio'] >= 0.8)} | {v['decode_ms_per_frame']:.3f} | "
                f"{fmt(own, '.3f') if own is not None else '-'}"
                f"{' (' + fmt(busy, '.3f') + ')' if busy is not None else ''} | {kp['startup_s']:.2f} | "
                f"{fmt(kp.get('caller_decoded_fraction'), '.0%')} |"
            )
        L += [
            "",
            "The digitiser's own work is measured on frames decoded beforehand (fed from memory). A second "
            "core decodes while the first tracks; a decoder thread needs the GIL back after every frame, so "
            "against the Python tracking loop the two mostly take turns, and a decoder process costs a "
            "record each way through its pipes and a copy out of its ring per frame. When the digitiser is "
            "about to wait for a frame (and the ring has not been full lately), the process hands it the "
            "next MJPG frame undecoded and the digitiser decodes it itself, so both cores decode: the "
            "ratio can then exceed 1 (last column: the share of frames so decoded). Where the own work is "
            "larger than the decode time, the digitiser is the slower side and the ratio stays below "
            "decode / own work. In brackets, the own work again with a spin loop busy in another process "
            "(the decoder process keeps the other CPU busy too): where CPUs share a core or the host is "
            "loaded, it is slower, and so is the digitiser with a decoder process.",
            "",
        ]
    m = res.get("memory")
    if isinstance(m, dict) and "error" not in m:
        L += [
            f"## 2. Memory (target: peak RSS of a {m['factor']}x longer video <= 1.1 x)",
            "",
            f"Fresh subprocess per run (VmHWM), 320x240 gait video of {m['frames_short']} frames vs the same "
            f"frames played {m['factor']}x forwards/backwards alternately "
            "(continuous motion, re-encoded alike). "
            "After imports: "
            f"{m['after_imports_mib']:.0f} MiB.",
            "",
            "| short | long | ratio | target |",
            "|---|---|---|---|",
            f"| {m['peak_short_mib']:.0f} MiB | {m['peak_long_mib']:.0f} MiB | {m['ratio']:.3f} | "
            f"{verdict(m['ratio'] <= 1.1)} |",
            "",
        ]
    t = res.get("triangulation")
    if isinstance(t, dict) and "error" not in t:
        k, a = t["kinesync"], t["aniposelib"]
        L += [
            "## 3. Triangulation vs aniposelib (target: at least as fast and as accurate)",
            "",
            f"{t['points']} random points in the walking volume, {t['cameras']} simulated cameras "
            f"(true K, R, t, no distortion), true projections + {t['noise_px']} px Gaussian noise; "
            "same .npz for both; "
            f"aniposelib in its own venv (subprocess, its own timing around `CameraGroup.triangulate`).",
            "",
            "| library | points/s | 3D RMSE mm | median error mm |",
            "|---|---|---|---|",
            f"| kinesync.dlt.triangulate | {k['points_per_s']:.0f} | {k['rmse_mm']:.3f} | "
            f"{k['median_mm']:.3f} |",
        ]
        if "unavailable" in a:
            L += ["", f"aniposelib unavailable: `{a['unavailable'][-300:]}`"]
        else:
            L.append(
                f"| aniposelib {a.get('version')} | {a['points_per_s']:.0f} | {a['rmse_mm']:.3f} | "
                f"{a['median_mm']:.3f} |"
            )
            ok = k["points_per_s"] >= a["points_per_s"] and k["rmse_mm"] <= a["rmse_mm"] * 1.001
            L += [
                "",
                f"Target {verdict(ok)}: {k['points_per_s'] / a['points_per_s']:.1f}x the speed, "
                f"RMSE ratio {k['rmse_mm'] / a['rmse_mm']:.4f}.",
            ]
        L.append("")
    y = res.get("sync")
    if isinstance(y, dict) and "error" not in y:
        sm = y["summary"]
        L += [
            "## 4. Sync accuracy (target: geometric median <= 0.5 ms)",
            "",
            f"{sm['trials']} trials (short studies, 1 gait + 1 rod each, rendered and digitised, "
            "calibrated from clicks), random offsets of whole frames + fraction, both signs; "
            "|error| of the offset at 25 Hz "
            "(1 frame = 40 ms).",
            "",
            "| method | videos | n | failed | median ms | p95 ms | max ms | median frames | p95 frames | "
            "max frames |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for key, v in sm.items():
            if key == "trials" or key.startswith("geometric_floor/"):
                continue
            meth, r = key.split("/")
            L.append(
                f"| {meth} | {r} | {v['n']} | {v['failed']} | {fmt(v['median_ms'])} | {fmt(v['p95_ms'])} | "
                f"{fmt(v['max_ms'])} | {fmt(v['median_frames'], '.3f')} | {fmt(v['p95_frames'], '.3f')} | "
                f"{fmt(v['max_frames'], '.3f')} |"
            )
        g = sm.get("geometric/all", {})
        if g.get("median_ms") is not None:
            L += ["", f"Target {verdict(g['median_ms'] <= 0.5)}: geometric median {g['median_ms']:.2f} ms."]
        L += [
            "",
            "`peak` (highest point of one marker in each view) pairs different maxima of periodic "
            "motion: the library warns 'periodic motion ... may pair different maxima' on these trials, "
            "and on a full-length walk (demo gait at 102 Hz, checked by hand) it paired toe maxima 2.24 s "
            "apart (error 2169 ms) while geometric erred by 0.09 ms. Its errors here are pairing failures, "
            "not noise.",
        ]
        gf = {k.split("/")[1]: v for k, v in sm.items() if k.startswith("geometric_floor/")}
        if gf:
            L += [
                "",
                "Information limit of the geometric sync: the same estimator on the true projections + white "
                "noise of each trial's measured centroid size (per camera, marker and axis), with the true "
                "cameras (no calibration error, "
                "one noise draw per trial). |error| in frames:",
                "",
                "| trials | n | floor median | floor max | pipeline median | pipeline max | "
                "pipeline within 3 sigma |",
                "|---|---|---|---|---|---|---|",
            ]
            for kind, v in gf.items():
                L.append(
                    f"| {kind} | {v['n']} | {fmt(v['floor_median_frames'], '.4f')} | "
                    f"{fmt(v['floor_max_frames'], '.4f')} | {fmt(v['pipeline_median_frames'], '.4f')} | "
                    f"{fmt(v['pipeline_max_frames'], '.4f')} | {v['within_3_sigma']}/{v['n']} |"
                )
        L.append("")
        fl = y.get("floor", {})
        if fl:
            L += [
                "## 5. Accuracy vs the noise floor (target: ratio <= 1.2)",
                "",
                "Pipeline (calibration from clicks, geometric sync, digitised tracks) vs floor (true "
                "projections + white noise of the measured centroid error's RMS per camera, marker and axis, "
                "true offset, true cameras, same DFT filter as "
                "the workflow's default: gait with the adaptive cut-off, rods at 6 Hz; mean of "
                f"{FLOOR_SEEDS} noise draws), per trial of section 4.",
                "",
                "| measure | trials | median pipeline mm | median floor mm | median ratio | max ratio "
                "| target |",
                "|---|---|---|---|---|---|---|",
            ]
            for v in fl.values():
                L.append(
                    f"| {v['what']} | {v['n']} | {v['median_pipeline_mm']:.3f} | "
                    f"{v['median_floor_mm']:.3f} | {v['median_ratio']:.2f} | {v['max_ratio']:.2f} | "
                    f"{verdict(v['median_ratio'] <= 1.2)} |"
                )
            cv = {k: v.get("median_floor_cv") for k, v in fl.items() if v.get("median_floor_cv") is not None}
            if cv:
                L += [
                    "",
                    "How noisy one trial's ratio is: between noise draws the floor of a trial varies by "
                    + ", ".join(f"{100 * c:.0f} % ({fl[k]['what']})" for k, c in cv.items())
                    + " (median coefficient of variation); the pipeline is one draw of its noise, so a "
                    "single trial's ratio carries about that scatter, and the median of n trials about "
                    "1.25 / sqrt(n) of it.",
                ]
            ce = {k: v for k, v in fl.items() if v.get("median_calibration_error_px") is not None}
            if ce:
                L += [
                    "",
                    "Calibration error against centroid noise (median per trial): the cameras from clicks "
                    "project the true marker positions "
                    + ", ".join(
                        f"{v['median_calibration_error_px']:.4f} px off the true cameras' projections "
                        f"({v['what']} trials; centroid noise {v['median_centroid_noise_px']:.4f} px RMS per "
                        "axis)"
                        for v in ce.values()
                    )
                    + ". The filter averages the centroid noise over frames, not the calibration error, "
                    "which "
                    "is the same in every frame; the floor has neither calibration error nor sync error.",
                ]
            L += [
                "",
                "Where the pipeline's excess over the floor comes from: the same digitised and filtered "
                "tracks reconstructed with the true cameras and/or the true clock offset in place of the "
                "estimated ones (median mm, and median ratio to the floor):",
                "",
                "| measure | " + " | ".join(DECOMPOSITION.values()) + " | all estimated (pipeline) |",
                "|---|" + "---|" * (len(DECOMPOSITION) + 1),
            ]
            for v in fl.values():
                cells = [
                    f"{v[f'median_{k}_mm']:.3f} ({v[f'median_{k}_ratio']:.2f})"
                    if f"median_{k}_mm" in v
                    else "-"
                    for k in DECOMPOSITION
                ]
                L.append(
                    f"| {v['what']} | " + " | ".join(cells) + f" | {v['median_pipeline_mm']:.3f} "
                    f"({v['median_ratio']:.2f}) |"
                )
            sh = {
                k: v
                for k, v in fl.items()
                if "median_shuffled_mm" in v and "median_digitised_true_cams_mm" in v
            }
            if sh:
                L += [
                    "",
                    "The digitised errors' order against their size: the same error values permuted in time "
                    "within each camera and marker (true cameras, true offset, same filter; mean of "
                    f"{FLOOR_SEEDS} permutations) give "
                    + ", ".join(
                        f"{v['median_shuffled_mm']:.3f} mm ({v['median_shuffled_ratio']:.2f} x the floor) "
                        f"against {v['median_digitised_true_cams_mm']:.3f} mm "
                        f"({v['median_digitised_true_cams_ratio']:.2f}) in their own order ({v['what']})"
                        for v in sh.values()
                    )
                    + ". Correlation of a centroid error with the next frame's (median per trial; 0 for "
                    "white noise): "
                    + ", ".join(
                        f"{v['median_centroid_error_lag1']:+.3f} ({v['what']})"
                        for v in sh.values()
                        if "median_centroid_error_lag1" in v
                    )
                    + ". Errors that change slowly (positive correlation) pass the low-pass filter more than "
                    "white noise of the same size and raise the ratio in their own order above that of the "
                    "permuted errors; a ratio of the permuted errors near 1 says the floor's noise has the "
                    "right size.",
                ]
            L.append("")
    mc = res.get("multicam")
    if isinstance(mc, dict) and "error" not in mc:
        sm = mc["summary"]
        L += [
            "## 4b. Sync of 3-6 cameras: pairs with the reference alone vs all pairs (`sync.all_pairs`)",
            "",
            f"{sm['trials']} trials (3, 4 and 6 cameras at 320x240, short), the same digitised tracks and "
            "calibrations from clicks. Offset error: RMS over cameras and trials, in frames. 3D error: gait "
            "RMSE against the truth or rod mean abs separation error, mean over trials, mm.",
            "",
            "| | offset RMS error, frames | 3D error, mm | sync time per trial, s |",
            "|---|---|---|---|",
            f"| pairs with the reference alone | {sm['reference_pairs_offset_rms_frames']:.4f} | "
            f"{sm['reference_pairs_3d_mm']:.3f} | {sm['reference_pairs_s']:.2f} |",
            f"| all pairs (default) | {sm['all_pairs_offset_rms_frames']:.4f} | "
            f"{sm['all_pairs_3d_mm']:.3f} | {sm['all_pairs_s']:.2f} |",
            f"| true offsets | 0 | {sm['true_offsets_3d_mm']:.3f} | - |",
            "",
            f"Largest increase of one trial's 3D error with all pairs: {sm['worst_3d_change_mm']:+.3f} mm.",
            "",
            "| cameras | trial | offset RMS (ref. pairs / all pairs), frames | "
            "3D (ref. pairs / all pairs / true offsets), mm |",
            "|---|---|---|---|",
        ]
        for r in mc["rows"]:
            L.append(
                f"| {r['cameras']} | {r['trial']} | {r['reference_pairs_offset_rms_frames']:.4f} / "
                f"{r['all_pairs_offset_rms_frames']:.4f} | {r['reference_pairs_3d_mm']:.3f} / "
                f"{r['all_pairs_3d_mm']:.3f} / {r['true_offsets_3d_mm']:.3f} |"
            )
        L.append("")
    w = res.get("workflow")
    if isinstance(w, dict) and "error" not in w:
        L += [
            "## 6. Whole pipeline (`snakemake --cores 2`)",
            "",
            "| study | from scratch s | jobs | no-op rerun s | jobs rerun |",
            "|---|---|---|---|---|",
        ]
        sm_ = w["small_study(1 gait + 1 rod)"]
        L.append(
            f"| small (1 gait + 1 rod, short) | {sm_['from_scratch_s']:.1f} | {sm_.get('jobs', '-')} | "
            f"{sm_['noop_rerun_s']:.1f} | {sm_.get('noop_jobs', '-')} |"
        )
        for n, v in w["rod_trials"].items():
            L.append(
                f"| {n} rod trial(s) (short, duplicated folders) | {v['from_scratch_s']:.1f} | "
                f"{v.get('jobs', '-')} | {v['noop_rerun_s']:.1f} | {v.get('noop_jobs', '-')} |"
            )
        ns = sorted(int(n) for n in w["rod_trials"])
        if len(ns) >= 2:
            a_, b_ = w["rod_trials"][str(ns[0])], w["rod_trials"][str(ns[-1])]
            per = (b_["from_scratch_s"] - a_["from_scratch_s"]) / (ns[-1] - ns[0])
            L += ["", f"Marginal cost: {per:.1f} s per extra rod trial (from {ns[0]} to {ns[-1]} trials)."]
        L.append("")
    sw = res.get("sweep")
    if sw and "error" not in sw:
        L += [
            "## 7. Generalisation sweep (`--only sweep`; reported)",
            "",
            "Studies unlike the demo (`SWEEP` in `benchmarks/run.py`; short trials, 320x240 and 2 cameras "
            "unless said), all run by one `snakemake --cores 2 --keep-going` with the default config "
            f"({sw['wall_s']:.0f} s, exit code {sw['returncode']}), each scored against its truth: the "
            "largest offset error over its cameras and trials, each rod's mean abs separation error "
            "(synchronised, filtered), each walk's 3D RMSE, and the fraction of the six markers "
            "reconstructed in its frames.",
            "",
            "| study | what varies | cameras | max offset error frames | rods mm (vertical / progressional / "
            "lateral) | walks: 3D RMSE mm | walks: markers per frame |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, c in sw["cases"].items():
            if "error" in c:
                L.append(f"| {name} | {c['what']} | - | **failed**: `{c['error'][-200:]}` | | | |")
                continue
            rods = " / ".join(f"{c['rods_mm'][o]:.3f}" for o in ("vertical", "progressional", "lateral"))
            gait = " / ".join(f"{g['rmse_mm']:.2f}" for g in c["gait"].values())
            found = " / ".join(f"{g['markers_per_frame']:.2f}" for g in c["gait"].values())
            err = c["offset_error_frames"]
            L.append(f"| {name} | {c['what']} | {c['cameras']} | {err:.4f} | {rods} | {gait} | {found} |")
        for name, why in sw.get("skipped", {}).items():
            L.append(f"| {name} | skipped: {why} | | | | | |")
        L.append("")
    errs = {k: v["error"] for k, v in res.items() if isinstance(v, dict) and "error" in v}
    if errs:
        L += ["## Sections that failed", ""] + [f"- {k}: `{v[-400:]}`" for k, v in errs.items()] + [""]
    path.write_text("\n".join(L))


#: Sections run only when named in --only.
OPT_IN = ("sweep",)


def main(argv: list[str] | None = None) -> int:
    warnings.simplefilter("ignore")  # the library's warnings (periodic motion, ...) would drown the log
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="reduced smoke run (fewer repeats and trials)")
    ap.add_argument(
        "--only",
        nargs="*",
        default=None,
        help="sections to run (speed memory triangulation sync multicam workflow sweep); default all but the "
        "opt-in sweep",
    )
    args = ap.parse_args(argv)
    quick = args.quick
    WORK.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    repeats = 3 if quick else 5
    res: dict[str, Any] = {
        "meta": {
            "started_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
            "mode": "quick" if quick else "full",
            "repeats": repeats,
            "machine": f"{platform.machine()}, {platform.python_version()}, "
            f"{__import__('os').cpu_count()} CPUs",
            **machine_probe(),
        }
    }
    sections = {
        "speed": lambda: bench_speed(repeats),
        "memory": lambda: bench_memory(10),
        "triangulation": lambda: bench_triangulation(20_000 if quick else 50_000, 3),
        "sync": lambda: bench_sync(4 if quick else 10),
        "multicam": bench_multicam,
        "workflow": lambda: bench_workflow((1, 4) if quick else (1, 4, 16)),
        "sweep": lambda: bench_sweep(quick),  # opt-in: ~10 min
    }
    for name, fn in sections.items():
        if (args.only and name not in args.only) or (
            name in OPT_IN and not (args.only and name in args.only)
        ):
            continue
        log(f"section {name}")
        try:
            res[name] = fn()
        except Exception as exc:
            traceback.print_exc()
            res[name] = {"error": f"{type(exc).__name__}: {exc}"}
    res["meta"]["wall_s"] = time.time() - t0
    if args.only and (HERE / "results.json").exists():  # update those sections of the previous results
        old = json.loads((HERE / "results.json").read_text())
        old.setdefault("meta", {})["updated"] = {"sections": args.only, **res.pop("meta")}
        res = {**old, **res}
    (HERE / "results.json").write_text(json.dumps(res, indent=1, default=float))
    write_markdown(res, HERE / "results.md")
    log(f"wrote {HERE / 'results.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
