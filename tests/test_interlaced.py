"""Interlaced (camcorder) video: each frame's two fields, exposed half a frame apart, are digitised as images
at twice the frame rate.

Unit tests of the field split and of the simulator's weave, then a rendered 640x480 interlaced study
(bottom field first, as PAL DV) digitised against the true projection of every field, and the workflow
end to end on it (sync, 3D, rods) against the simulator's truth.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml

import kinesync.study
from kinesync.digitise import digitise_markers, field_phase, unlock_field_rows
from kinesync.errors import ConfigError, StudyError, TrackError, VideoError
from kinesync.sim.render import interlace
from kinesync.simulate import SimulationConfig, marker_positions, plan_study, simulate_study
from kinesync.study import Trial, check_files, layout_from_dicts, load_layout
from kinesync.video import comb_fraction, field_row_offset_px, field_times_s, split_fields
from kinesync.workflow import digitise_params, filter_params, trial_params

FPS = 25.0


def frames_of(images):
    return iter(enumerate(images))


# ------------------------------------------------------------------------------------------------- units


@pytest.mark.parametrize("first", ["top_first", "bottom_first"])
def test_split_fields_gives_both_fields_in_exposure_order_line_doubled(first: str) -> None:
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, (12, 5), dtype=np.uint8) for _ in range(3)]
    out = list(split_fields(frames_of(frames), first=first))
    assert [i for i, _ in out] == [0, 1, 2, 3, 4, 5]
    p_first = 0 if first == "top_first" else 1
    for index, image in out:
        frame = frames[index // 2]
        p = p_first if index % 2 == 0 else 1 - p_first
        assert field_row_offset_px(index, first) == p
        assert image.shape == frame.shape and image.dtype == np.uint8
        np.testing.assert_array_equal(image[0::2], frame[p::2])  # the field's own rows, unchanged
        between = (frame[p::2][:-1].astype(float) + frame[p::2][1:]) / 2.0
        assert np.abs(image[1:-1:2] - between).max() <= 0.5 + 1e-9  # the rows between: the mean, rounded


def test_a_spot_seen_in_one_field_is_located_in_frame_pixels() -> None:
    """A Gaussian spot drawn only on the rows of one field (another spot place on the other field's rows,
    as a moving marker gives) is found, in the field's line-doubled image plus its row offset, at its place
    in the frame: a half-row or one-row slip of the field geometry fails this."""
    h, w = 40, 30
    v, u = np.mgrid[0:h, 0:w].astype(float)
    for first in ("top_first", "bottom_first"):
        for centre in ((11.3, 17.8), (12.7, 18.55)):
            frame = np.zeros((h, w))
            at = {0: centre, 1: (centre[0] + 4.0, centre[1] + 6.0)}  # field j = 0 (first), 1 (second)
            p_first = 0 if first == "top_first" else 1
            for j, (uc, vc) in at.items():
                p = p_first if j == 0 else 1 - p_first
                spot = 200.0 * np.exp(-((u - uc) ** 2 + (v - vc) ** 2) / (2 * 1.6**2))
                frame[p::2] = spot[p::2]
            img = np.rint(frame).astype(np.uint8)
            for index, image in split_fields(frames_of([img]), first=first):
                uc, vc = at[index]
                box = image.astype(float)[int(vc) - 6 : int(vc) + 7, int(uc) - 6 : int(uc) + 7]
                rows = np.arange(int(vc) - 6, int(vc) + 7)[:, None]
                v_found = float((box * rows).sum() / box.sum()) + field_row_offset_px(index, first)
                assert abs(v_found - vc) < 0.05, (first, index, v_found, vc)


def test_split_fields_refuses_an_odd_height_naming_the_video_and_closes_its_source() -> None:
    closed = []

    def source():
        try:
            yield 0, np.zeros((7, 4), np.uint8)
        finally:
            closed.append(True)

    with pytest.raises(VideoError, match=r"cam\.avi.*frame 0.*even height.*7 rows"):
        list(split_fields(source(), first="top_first", source="cam.avi"))
    assert closed == [True]
    with pytest.raises(ValueError, match="field order"):
        list(split_fields(frames_of([np.zeros((4, 4), np.uint8)]), first="left_first"))


def _spots(shape, centres, sigma_px=0.8):
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    img = np.full(shape, 40.0)
    for uc, vc in centres:
        img += 200.0 * np.exp(-((u - uc) ** 2 + (v - vc) ** 2) / (2 * sigma_px**2))
    return img


def test_comb_fraction_tells_combed_spots_from_small_progressive_ones() -> None:
    rng = np.random.default_rng(3)
    shape = (120, 160)
    progressive, interlaced = [], []
    for _ in range(5):
        centres = rng.uniform([15, 15], [140, 100], (6, 2))
        img = _spots(shape, centres)
        progressive.append(np.clip(np.rint(img + rng.normal(0, 1.5, shape)), 0, 255).astype(np.uint8))
        later = _spots(shape, centres + [7.0, 2.0])  # the second field: every spot moved 7 px
        img[1::2] = later[1::2]
        interlaced.append(np.clip(np.rint(img + rng.normal(0, 1.5, shape)), 0, 255).astype(np.uint8))
    frac_p, n_p = comb_fraction(progressive)
    frac_i, n_i = comb_fraction(interlaced)
    assert n_p == 30 and frac_p == 0.0
    assert n_i >= 50 and frac_i >= 0.9, (frac_i, n_i)


def test_field_phase_times_the_second_field_from_the_tracks() -> None:
    """Markers moving along curves, tracked per field: the second field's time within the frame is +0.5
    (right order), -0.5 (the order reversed) or 0 (a progressive video split into fields), also with some
    mislabelled samples; still markers with noise are not used."""
    rng = np.random.default_rng(5)
    n_frames, m = 60, 4
    times = {
        "right": np.arange(2 * n_frames) / 2.0,
        "reversed": (np.arange(2 * n_frames) // 2) + np.where(np.arange(2 * n_frames) % 2 == 0, 0.5, 0.0),
        "progressive": (np.arange(2 * n_frames) // 2).astype(float),
    }
    expected = {"right": 0.5, "reversed": -0.5, "progressive": 0.0}
    for name, t in times.items():
        uv = np.stack(
            [np.stack([100 + 3.0 * (j + 1) * t, 80 + 20 * np.sin(0.2 * t + j)], axis=1) for j in range(m)],
            axis=1,
        )  # (T, M, 2) px, 3-12 px per frame
        uv += rng.normal(0, 0.05, uv.shape)
        uv[rng.random(uv.shape[:2]) < 0.05] += rng.normal(0, 30, 2)  # mislabelled samples
        uv[rng.random(uv.shape[:2]) < 0.1] = np.nan
        tau, n = field_phase(uv)
        assert abs(tau - expected[name]) < 0.05, (name, tau)
        assert n > 0.5 * n_frames * m
    still = 50 + rng.normal(0, 0.1, (2 * n_frames, m, 2))  # centroid noise, px
    assert field_phase(still)[1] == 0


@pytest.mark.parametrize("first", ["top_first", "bottom_first"])
def test_the_lock_of_field_centres_to_their_rows_is_removed(first: str) -> None:
    """Markers moving up and down by a few px (and one barely), tracked per field with a lock b(phi) of
    the vertical centre to the field's rows (either sign, as spot sizes give) plus noise: the correction
    takes the error to about the noise; without a lock it changes nothing that matters."""
    rng = np.random.default_rng(7)
    n = 160
    t = np.arange(n, dtype=float)
    parity = np.asarray(field_row_offset_px(np.arange(n), first))
    true = np.stack(
        [
            200 + amp * np.sin(2 * np.pi * t / period + j)
            for j, (amp, period) in enumerate([(3.0, 54.0), (8.0, 54.0), (0.6, 80.0), (15.0, 27.0)])
        ],
        axis=1,
    )  # (T, M) px
    noise = rng.normal(0, 0.02, true.shape)
    for amplitude in (0.15, -0.1):
        phi = 2 * np.pi * (((true - parity[:, None]) / 2.0) % 1.0)
        lock = amplitude * (np.sin(phi) + 0.4 * np.sin(2 * phi + 0.3))
        measured = true + lock + noise
        measured[rng.random(measured.shape) < 0.05] = np.nan
        fixed = unlock_field_rows(measured, first)
        ok = np.isfinite(measured)
        before = np.sqrt(np.mean((measured - true)[ok] ** 2))
        after = np.sqrt(np.mean((fixed - true)[ok] ** 2))
        assert after < 0.45 * before and after < 0.045, (amplitude, before, after)  # noise: 0.02 px
        assert np.isnan(fixed[~ok]).all()
    plain = true + noise
    assert np.sqrt(np.mean((unlock_field_rows(plain, first) - true) ** 2)) < 1.1 * np.sqrt(np.mean(noise**2))


def test_field_times_put_the_second_field_half_a_frame_after_the_first() -> None:
    np.testing.assert_allclose(
        field_times_s(np.array([0.0, 0.04, 0.081]), 25.0), [0, 0.02, 0.04, 0.06, 0.081, 0.101]
    )


def test_interlace_weaves_the_first_image_into_its_rows() -> None:
    a, b, c, d = (np.full((6, 3), x, np.uint8) for x in (10, 20, 30, 40))
    top = list(interlace([a, b, c, d], first="top_first"))
    assert len(top) == 2
    np.testing.assert_array_equal(top[0][:, 0], [10, 20, 10, 20, 10, 20])
    np.testing.assert_array_equal(top[1][:, 0], [30, 40, 30, 40, 30, 40])
    bottom = next(iter(interlace([a, b], first="bottom_first")))
    np.testing.assert_array_equal(bottom[:, 0], [20, 10, 20, 10, 20, 10])
    with pytest.raises(ValueError, match="odd number"):
        list(interlace([a, b, c], first="top_first"))


# ------------------------------------------------------------------------------------------------- study


def _layout(interlaced, tmp_path=None):
    doc = {
        "name": "s",
        "cameras": ["left", "right"],
        "fps": 25,
        "calibration": {"trial": "calib"},
        "markers": ["shoulder", "hip", "knee", "ankle", "heel", "toe"],
    }
    if interlaced is not None:
        doc["interlaced"] = interlaced
    trials = [Trial("calib", "calibration"), Trial("gait01", "gait")]
    return layout_from_dicts(tmp_path or "/nonexistent/s", doc, trials)


def test_study_interlaced_for_all_cameras_or_per_camera_and_the_rates_it_gives() -> None:
    assert _layout(None).interlaced == {"left": None, "right": None}
    assert _layout(None).rates == {"left": 25.0, "right": 25.0}
    both = _layout("bottom_first")
    assert both.interlaced == {"left": "bottom_first", "right": "bottom_first"}
    assert both.rates == {"left": 50.0, "right": 50.0}
    mixed = _layout({"left": "top_first", "right": "none"})
    assert mixed.rates == {"left": 50.0, "right": 25.0}
    # the jobs: a motion trial's digitiser gets the field order, the calibration's does not; the filter,
    # sync and reconstruction get the rate of the images
    assert digitise_params(mixed, "gait01", "left")["interlaced"] == "top_first"
    assert "interlaced" not in digitise_params(mixed, "gait01", "right")
    assert "interlaced" not in digitise_params(mixed, "calib", "left")
    assert digitise_params(mixed, "gait01", "left")["fps"] == 25.0
    assert filter_params(mixed, "gait01", "left")["fps"] == 50.0
    assert filter_params(mixed, "gait01", "right")["fps"] == 25.0
    assert filter_params(mixed, "gait01", "right")["reference_fps"] == 50.0
    assert trial_params(mixed, "gait01")["fps"] == {"left": 50.0, "right": 25.0}
    with pytest.raises(StudyError, match=r"interlaced is missing for camera\(s\) \['right'\]"):
        _layout({"left": "top_first"})
    with pytest.raises(StudyError, match="interlaced"):
        _layout("odd_first")


# ------------------------------------------------------------------------------------ a rendered study


@pytest.fixture(scope="module")
def interlaced_study(tmp_path_factory) -> tuple:
    cfg = SimulationConfig(
        seed=820,
        short=True,
        width_px=640,
        height_px=480,
        gait_trials=1,
        rod_orientations=("vertical",),
        offset_frames=(6.29,),
        interlaced="bottom_first",
    )
    root = tmp_path_factory.mktemp("interlaced") / "il"
    plan = simulate_study(root, cfg)
    return root, plan


def test_the_simulated_truth_has_a_row_per_field(interlaced_study) -> None:
    import cv2

    root, plan = interlaced_study
    assert yaml.safe_load((root / "study.yaml").read_text())["interlaced"] == "bottom_first"
    truth = pd.read_parquet(root / "truth" / "gait01" / "projections.parquet")
    for i, cam in enumerate(plan.cameras):
        t = truth[(truth["camera"] == cam.name) & (truth["marker"] == "hip")]
        n = plan.trial("gait01").n_frames[i]
        assert len(t) == 2 * n
        np.testing.assert_allclose(t["time_s"], np.arange(2 * n) / (2 * FPS))
        np.testing.assert_allclose(t["time_ref_s"], cam.t0_s + np.arange(2 * n) / (2 * FPS))
        cap = cv2.VideoCapture(str(root / "raw" / "gait01" / f"{cam.name}.avi"))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
        cap.release()
    with pytest.raises(ConfigError, match="at most half a frame"):
        plan_study(SimulationConfig(interlaced="top_first", exposure_s=0.03))


def test_every_field_is_digitised_at_its_true_projection(interlaced_study) -> None:
    root, plan = interlaced_study
    lines = []
    for trial, markers, kind in (
        ("gait01", list(plan.study["markers"]), "gait"),
        ("rod_vertical", ["A", "B"], "rod"),
    ):
        truth = pd.read_parquet(root / "truth" / trial / "projections.parquet")
        for cam in plan.camera_names:
            df = digitise_markers(
                root / "raw" / trial / f"{cam}.avi",
                markers=markers,
                kind=kind,
                fps=FPS,
                fields="bottom_first",
            )
            np.testing.assert_allclose(df["time_s"], df["frame"] / (2 * FPS))
            t = truth[truth["camera"] == cam][["marker", "frame", "u_px", "v_px"]]
            m = df.merge(t, on=["marker", "frame"], suffixes=("", "_true"))
            if kind == "rod":  # which end is A is a cross-camera matter (resolved by geometry later)
                alt = df.assign(marker=df["marker"].map({"A": "B", "B": "A"})).merge(
                    t, on=["marker", "frame"], suffixes=("", "_true")
                )
                if np.median(np.hypot(alt.u_px - alt.u_px_true, alt.v_px - alt.v_px_true)) < np.median(
                    np.hypot(m.u_px - m.u_px_true, m.v_px - m.v_px_true)
                ):
                    m = alt
            err = np.hypot(m["u_px"] - m["u_px_true"], m["v_px"] - m["v_px_true"])
            dv = m["v_px"] - m["v_px_true"]
            lines.append(
                f"{trial} {cam}: {len(df)} of {len(t)} fields x markers, error median {np.median(err):.3f} "
                f"p99 {np.percentile(err, 99):.3f} max {err.max():.3f} px, mean dv {dv.mean():+.3f} px, "
                f"RMS du {np.sqrt(np.mean((m['u_px'] - m['u_px_true']) ** 2)):.3f} "
                f"dv {np.sqrt(np.mean(dv**2)):.3f}"
            )
            assert len(df) >= 0.98 * len(t), lines[-1]
            assert np.median(err) <= 0.1 and np.percentile(err, 99) <= 0.3, lines[-1]
            # the field rows' lock removed (gait: the left camera's v RMS was 0.057 px with it, u 0.014)
            assert np.sqrt(np.mean(dv**2)) <= 0.045, lines[-1]
            # both fields' rows in frame pixels: a field's half-row or one-row slip shows here
            for parity in (0, 1):
                sel = (m["frame"] % 2) == parity
                assert abs(dv[sel].mean()) <= 0.05, (lines[-1], parity)
    print("\n" + "\n".join(lines))


def test_container_times_of_an_interlaced_video_time_both_fields(interlaced_study) -> None:
    """A variable-frame-rate video's container times (here a frame interval wandering by +-4 %): each
    field is timed at its frame's time, the second half a nominal frame later."""
    import cv2

    root, _ = interlaced_study
    video = root / "raw" / "rod_vertical" / "left.avi"
    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    rng = np.random.default_rng(9)
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.96, 1.04, n - 1) / FPS)])
    df = digitise_markers(
        video, markers=["A", "B"], kind="rod", fps=FPS, fields="bottom_first", frame_times_s=times
    )
    expected = np.where(df["frame"] % 2 == 0, 0.0, 0.5 / FPS) + times[df["frame"].to_numpy() // 2]
    np.testing.assert_allclose(df["time_s"], expected, atol=1e-12)


def test_an_interlaced_walk_digitised_as_frames_fails_with_a_hint(interlaced_study) -> None:
    root, plan = interlaced_study
    video, markers = root / "raw" / "gait01" / "left.avi", list(plan.study["markers"])
    with pytest.raises(TrackError, match=r"gait01/left\.avi.*looks interlaced.*set interlaced: top_first or"):
        digitise_markers(video, markers=markers, kind="gait", fps=FPS)
    # three or more cameras: the rarely found marker is kept with a warning, which says it too
    with pytest.warns(UserWarning, match=r"looks interlaced.*; kept: the other cameras"):
        digitise_markers(video, markers=markers, kind="gait", fps=FPS, rarely_found="warn")


def test_a_wrong_field_order_or_a_progressive_video_is_refused(interlaced_study, tmp_path) -> None:
    root, plan = interlaced_study
    markers = list(plan.study["markers"])
    with pytest.raises(TrackError, match=r"left\.avi.*\(top_first\).*reversed.*set interlaced: bottom_first"):
        digitise_markers(
            root / "raw" / "gait01" / "left.avi", markers=markers, kind="gait", fps=FPS, fields="top_first"
        )
    progressive = tmp_path / "p"
    simulate_study(
        progressive,
        SimulationConfig(
            seed=820, short=True, width_px=640, height_px=480, gait_trials=0, rod_orientations=("vertical",)
        ),
    )
    with pytest.raises(TrackError, match=r"right\.avi.*looks progressive.*set interlaced: none"):
        digitise_markers(
            progressive / "raw" / "rod_vertical" / "right.avi",
            markers=["A", "B"],
            kind="rod",
            fps=FPS,
            fields="bottom_first",
        )


# ------------------------------------------------------------------------------------------ the workflow


def test_the_workflow_on_an_interlaced_study_matches_the_truth(interlaced_study, tmp_path) -> None:
    """Digitised fields through filter, sync and reconstruction at 50 images/s: the clock offset within
    0.02 frame, the walk's 3D RMSE and the rod's separation error well under a millimetre (digitised as
    progressive frames the same videos fail: a marker shows twice in most frames of the walk)."""
    pytest.importorskip("snakemake")
    from workflow_helpers import snakemake

    root, plan = interlaced_study
    work = tmp_path / "work"
    work.mkdir()
    (work / "studies.yaml").write_text(yaml.safe_dump({"studies": {"il": str(root)}}))
    snakemake(work, "--configfile", "studies.yaml")
    res = work / "results" / "il"
    true_s = plan.cameras[1].t0_s - plan.cameras[0].t0_s
    for trial in ("gait01", "rod_vertical"):
        sync = json.loads((res / "sync" / f"{trial}.json").read_text())
        err_frames = (sync["offsets_s"]["right"] - true_s) * FPS
        assert abs(err_frames) < 0.02, (trial, err_frames)
    pts = pd.read_parquet(res / "points3d" / "gait01.parquet")
    np.testing.assert_allclose(np.diff(np.sort(pts["time_s"].unique())), 1 / (2 * FPS), atol=1e-9)
    frames = np.sort(pts["frame"].unique())
    truth = marker_positions(plan, "gait01", frames / (2 * FPS))
    markers = list(plan.study["markers"])
    t_i = np.searchsorted(frames, pts["frame"].to_numpy())
    m_i = pts["marker"].map({m: i for i, m in enumerate(markers)}).to_numpy()
    diff = pts[["x_mm", "y_mm", "z_mm"]].to_numpy() - truth[t_i, m_i]
    rmse = float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))
    assert len(pts) >= 0.95 * len(frames) * len(markers)
    assert rmse < 0.25, rmse
    sep = pd.read_csv(res / "accuracy" / "separation.csv")
    row = sep[(sep["variant"] == "sync_filtered") & (sep["orientation"] == "vertical")].iloc[0]
    assert row["mean_abs_error_mm"] < 0.2, row
    # the exports and the report at the image rate, the report saying which cameras are interlaced
    rate_line = (res / "export" / "gait01.trc").read_text().splitlines()[2].split("\t")
    assert rate_line[:2] == ["50", "50"], rate_line
    html = (res / "report.html").read_text()
    assert "Interlaced: left (bottom_first, fields at 50 Hz), right (bottom_first, fields at 50 Hz)" in html
    print(f"\n[interlaced] offset errors ok, gait RMSE {rmse:.3f} mm, rod {row['mean_abs_error_mm']:.3f} mm")


def test_an_interlaced_camera_with_manual_tracks_or_an_odd_height_is_refused(
    interlaced_study, tmp_path, monkeypatch
) -> None:
    src, _ = interlaced_study
    root = tmp_path / "il"
    root.mkdir()
    for name in ("study.yaml", "trials.tsv", "control_points.csv", "calibration_clicks.csv"):
        shutil.copy(src / name, root / name)
    shutil.copytree(src / "raw", root / "raw")
    check_files(load_layout(root))  # as simulated: fine
    (root / "digitised" / "gait01").mkdir(parents=True)
    (root / "digitised" / "gait01" / "left.csv").write_text("frame,marker,u,v\n0,hip,1,1\n")
    with pytest.raises(StudyError, match=r"'left' is interlaced \(bottom_first\).*gait01.*manual tracks"):
        check_files(load_layout(root))
    shutil.rmtree(root / "digitised")
    # OpenCV's writers round the height to even; the header of some other file may not
    monkeypatch.setattr(kinesync.study, "_frame_size", lambda path: (640, 479))
    with pytest.raises(
        StudyError, match=r"calib/left\.avi.*interlaced \(bottom_first\).*odd height \(479 rows\)"
    ):
        check_files(load_layout(root))
