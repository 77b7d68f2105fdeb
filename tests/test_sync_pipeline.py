"""Sub-frame synchronisation on rendered simulated studies (video -> digitise -> filter -> sync).

Offsets of whole frames plus a fraction, of either sign. The geometric method is checked against the
simulator's true clock offset; the paper's peak method and cross-correlation are printed beside it.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from kinesync.digitise import digitise_markers
from kinesync.filtering import filter_tracks
from kinesync.simulate import SimulationConfig, simulate_study
from kinesync.study import load_study
from kinesync.sync import estimate_offsets


@pytest.mark.parametrize("offset_frames", [7.37, -3.62, 0.5])
def test_geometric_sync_on_rendered_studies(tmp_path, offset_frames):
    cfg = SimulationConfig(
        seed=int(abs(offset_frames) * 100),
        short=True,
        gait_trials=1,
        rod_orientations=("vertical",),
        offset_frames=(offset_frames,),
    )
    simulate_study(tmp_path / "s", cfg)
    study = load_study(tmp_path / "s")
    cams = json.loads((tmp_path / "s" / "truth" / "cameras.json").read_text())["cameras"]
    truth = {c["name"]: c for c in cams}
    calibs = {c: np.asarray(truth[c]["dlt"], dtype=float) for c in study.cameras}
    lines, results = [], {}
    for trial in ("gait01", "rod_vertical"):
        markers = study.markers_of(trial)
        kind = study.trial(trial).kind
        filtered = {
            c: filter_tracks(
                digitise_markers(study.video(trial, c), markers=markers, kind=kind, fps=study.fps[c]),
                fps=study.fps[c],
                markers=markers,
            )
            for c in study.cameras
        }
        errors = {}
        for method in ("geometric", "xcorr", "peak"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = estimate_offsets(
                    filtered,
                    calibs,
                    reference=study.reference,
                    fps=study.fps,
                    markers=markers,
                    method=method,
                    swap_pairs=[tuple(study.rod_markers)] if kind == "rod" else [],
                )
            err = (res.offsets_s["right"] - truth["right"]["t0_s"]) * 25.0
            errors[method] = (err, res.uncertainty_s["right"] * 25.0)
        lines.append(
            f"{trial} offset {offset_frames:+.2f} fr: "
            + ", ".join(f"{m} {e:+.4f} fr (sd {s:.4f})" for m, (e, s) in errors.items())
        )
        results[trial] = errors["geometric"]
    print("\n" + "\n".join(lines))
    for trial, (err, sd) in results.items():
        assert abs(err) <= 3 * sd, f"{trial}: the reported uncertainty must cover the true error"
    # 0.02 frame = 0.8 ms at 25 fps (the bound), for gait and rods; whole-frame alignment is off by up
    # to 0.5 frame and the peak method by whole strides. A rod carried along the walkway moves mostly within
    # the epipolar planes (the cameras' baseline runs along X), so only its 2-4 cm bobbing tells the offset:
    # on these 1.6 s rod trials the reported SD is ~0.005 frame with Gaussian-refined centroids (it was
    # 0.01-0.02 with plain weighted centroids, when the rod bound had to be 0.05).
    assert abs(results["gait01"][0]) <= 0.02
    assert abs(results["rod_vertical"][0]) <= 0.02
