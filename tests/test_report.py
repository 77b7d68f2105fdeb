"""The HTML report parses, is self-contained, and holds every table and figure it is given."""

from __future__ import annotations

import base64
from html.parser import HTMLParser

import numpy as np
import pandas as pd

from kinesync import accuracy, plots
from kinesync.report import study_report


class Collector(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags: dict[str, int] = {}
        self.images: list[str] = []
        self.text: list[str] = []
        self.stack: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags[tag] = self.tags.get(tag, 0) + 1
        if tag == "img":
            self.images.append(dict(attrs)["src"])
        if tag not in ("img", "meta", "br"):
            self.stack.append(tag)

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, f"unbalanced </{tag}> after {self.stack[-3:]}"
        self.stack.pop()

    def handle_data(self, data):
        self.text.append(data)


def inputs():
    calib = {
        "n_points": 28,
        "rms_px": 0.04,
        "condition_number": 3.6,
        "loo_rms_mm": 0.67,
        "loo_max_mm": 1.8,
        "points": [{"residual_px": 0.05}, {"residual_px": 0.12}],
    }
    sync = {
        "offsets_s": {"right": 0.2948},
        "uncertainty_s": {"right": 0.0002},
        "method": "geometric",
        "swapped": {},
    }
    pts = pd.DataFrame(
        {"frame": [0, 1], "marker": ["A", "A"], "residual_px": [0.02, 0.03], "n_cameras": [2, 2]}
    )
    rng = np.random.default_rng(0)
    rows = []
    for o in accuracy.ORIENTATIONS:
        for v in accuracy.VARIANTS:
            for f in range(20):
                rows.append(
                    {
                        "orientation": o,
                        "variant": v,
                        "frame": f,
                        "x_mm": f * 50.0,
                        "length_mm": 900 + rng.normal(0, 1 if v.startswith("sync") else 3),
                    }
                )
    lengths = pd.DataFrame(rows)
    stats = accuracy.separation_stats(lengths, true_length_mm=900.0)
    fig = plots.plot_separation_means(stats, true_length_mm=900.0)
    png = base64.b64decode(plots.figure_to_base64_png(fig, close=True))
    return calib, sync, pts, stats, png


def test_report_holds_tables_and_figures():
    calib, sync, pts, stats, png = inputs()
    html = study_report(
        "lab",
        calibrations={"left": calib, "right": calib},
        syncs={"rod_vertical": sync},
        fps={"left": 25.0, "right": 25.0},
        points={"rod_vertical": pts},
        accuracy_stats=stats,
        accuracy_figures=[("separation means", png), ("error along walkway", png)],
        kinematics_summaries={"gait01": pd.DataFrame({"percent": [0, 50], "knee_mean_deg": [5.0, 60.0]})},
        kinematics_figures=[("gait01: gait cycle", png)],
    )
    p = Collector()
    p.feed(html)
    p.close()
    assert p.stack == [], "every element is closed"
    text = " ".join(p.text)
    assert len(p.images) == 3 and all(src.startswith("data:image/png;base64,") for src in p.images)
    assert base64.b64decode(p.images[0].split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    # tables: calibration, sync, 3D, Table 1, Table 2 comparison, gain, kinematics, provenance
    assert p.tags["table"] == 8
    for needle in ("Vicon 370", "Peak5", "Ariel APAS", "7.3700", "geometric", "leave-one-out", "numpy"):
        assert needle in text, needle
    assert "lens distortion" in text  # the calibration table names each camera's lens model
    assert "http://" not in html and "https://" not in html, "self-contained: nothing loaded from elsewhere"


def test_report_is_deterministic():
    calib, sync, pts, stats, png = inputs()
    kwargs = dict(
        calibrations={"left": calib},
        syncs={"t": sync},
        fps={"right": 25.0},
        points={"t": pts},
        accuracy_stats=stats,
    )
    assert study_report("lab", **kwargs) == study_report("lab", **kwargs)


def test_calibration_table_names_the_lens_model():
    from kinesync.report import calibration_table

    base = {"n_points": 20, "rms_px": 0.1, "condition_number": 3.0, "loo_rms_mm": 1.0, "loo_max_mm": 2.0}
    k1 = {"model": "radial", "k1": -0.0512, "k2": 0.0, "cx_px": 160.0, "cy_px": 120.0, "f_px": 400.0}
    table = calibration_table(
        {
            "plain": {**base, "distortion": {}},
            "k1": {**base, "distortion": k1},
            "k2": {**base, "distortion": {**k1, "k2": 0.013}},
        }
    )
    assert table["lens distortion"].tolist() == ["none", "k1 -0.0512", "k1 -0.0512, k2 0.0130"]
