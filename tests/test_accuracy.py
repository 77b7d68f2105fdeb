"""The 90 cm rod separation test: lengths, statistics, tables and figures, against hand-computed values."""

from __future__ import annotations

import base64
import math

import matplotlib.text
import numpy as np
import pandas as pd
import pytest

from kinesync import accuracy as acc
from kinesync import plots
from kinesync.errors import StudyError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def lengths_table(values, *, orientation="vertical", variant="sync_filtered") -> pd.DataFrame:
    n = len(values)
    return pd.DataFrame(
        {
            "orientation": orientation,
            "frame": np.arange(n, dtype=np.int64),
            "time_s": np.arange(n) / 25.0,
            "variant": variant,
            "length_mm": np.asarray(values, dtype=float),
            "x_mm": np.linspace(-1000.0, 1000.0, n),
            "y_mm": 900.0,
            "z_mm": 0.0,
        }
    )


def synthetic_lengths(seed: int = 0) -> pd.DataFrame:
    """Three orientations x four variants, 40 frames each, with variant-dependent bias and noise."""
    rng = np.random.default_rng(seed)
    parts = []
    for i, o in enumerate(acc.ORIENTATIONS):
        for j, v in enumerate(acc.VARIANTS):
            bias = 3.0 if v.startswith("unsync") else 0.3
            vals = 900.0 + bias + (0.5 + 0.3 * i + 0.1 * j) * rng.standard_normal(40)
            parts.append(lengths_table(vals, orientation=o, variant=v))
    return pd.concat(parts, ignore_index=True)


# --------------------------------------------------------------------------------------------- statistics


def test_stats_equal_hand_computed_values():
    # lengths 899, 901, 902, 898, 905 -> errors -1, 1, 2, -2, 5
    stats = acc.separation_stats(lengths_table([899, 901, 902, 898, 905]), true_length_mm=900.0)
    assert len(stats) == 1
    row = stats.iloc[0]
    assert row["n_frames"] == 5
    assert row["mean_mm"] == pytest.approx(901.0, abs=1e-12)
    assert row["mean_error_mm"] == pytest.approx(1.0, abs=1e-12)
    assert row["mean_abs_error_mm"] == pytest.approx((1 + 1 + 2 + 2 + 5) / 5, abs=1e-12)  # 2.2
    assert row["max_error_mm"] == 5.0
    assert row["min_error_mm"] == -2.0
    # deviations from the mean error: -2, 0, 1, -3, 4 -> sum of squares 30; ddof=1 -> sqrt(30 / 4).
    # ddof=0 would give sqrt(6) = 2.449, 0.29 mm away, so the tolerance separates the two.
    assert row["sd_mm"] == pytest.approx(math.sqrt(30 / 4), abs=1e-12)
    assert row["rmse_mm"] == pytest.approx(math.sqrt((1 + 1 + 4 + 4 + 25) / 5), abs=1e-12)


def test_stats_true_length_shifts_errors_not_lengths():
    stats = acc.separation_stats(lengths_table([899, 901, 902, 898, 905]), true_length_mm=901.0)
    row = stats.iloc[0]
    assert row["mean_mm"] == pytest.approx(901.0)
    assert row["mean_error_mm"] == pytest.approx(0.0, abs=1e-12)
    assert row["mean_abs_error_mm"] == pytest.approx((2 + 0 + 1 + 3 + 4) / 5)
    assert row["sd_mm"] == pytest.approx(math.sqrt(30 / 4))  # SD does not depend on the true length
    with pytest.raises(StudyError, match="true_length_mm"):
        acc.separation_stats(lengths_table([900.0]), true_length_mm=-1.0)


def test_stats_one_frame_has_nan_sd():
    row = acc.separation_stats(lengths_table([903.0])).iloc[0]
    assert row["n_frames"] == 1 and row["mean_error_mm"] == pytest.approx(3.0)
    assert np.isnan(row["sd_mm"])


def test_stats_grouping_and_order_fixed():
    lengths = synthetic_lengths()
    shuffled = lengths.sample(frac=1.0, random_state=3).reset_index(drop=True)  # lateral may come first
    stats = acc.separation_stats(shuffled, true_length_mm=900.0)
    assert list(stats.columns) == ["orientation", "variant", *acc.STAT_COLUMNS]
    assert list(acc.STAT_COLUMNS) == [
        "n_frames",
        "mean_mm",
        "mean_error_mm",
        "mean_abs_error_mm",
        "max_error_mm",
        "min_error_mm",
        "sd_mm",
        "rmse_mm",
    ]
    expected = [(o, v) for o in ("vertical", "progressional", "lateral") for v in acc.VARIANTS]
    assert list(zip(stats["orientation"], stats["variant"], strict=True)) == expected
    assert (stats["n_frames"] == 40).all()
    # each group equals the statistic of its own rows
    one = lengths.query("orientation == 'lateral' and variant == 'unsync_filtered'")["length_mm"] - 900.0
    row = stats.iloc[expected.index(("lateral", "unsync_filtered"))]
    assert row["mean_abs_error_mm"] == pytest.approx(one.abs().mean(), rel=1e-12)
    assert row["sd_mm"] == pytest.approx(one.std(ddof=1), rel=1e-12)

    pooled = acc.separation_stats(lengths, by=())
    assert list(pooled.columns) == list(acc.STAT_COLUMNS) and len(pooled) == 1
    assert pooled["n_frames"].iloc[0] == len(lengths)
    by_variant = acc.separation_stats(shuffled, by=("variant",))
    assert list(by_variant["variant"]) == list(acc.VARIANTS)
    with pytest.raises(StudyError, match="orientation"):
        acc.separation_stats(lengths.drop(columns="orientation"))


# --------------------------------------------------------------------------------------------- rod lengths


def test_rod_lengths_from_hand_built_points():
    rows = []
    for variant, shift in (("unsync_filtered", 1.0), ("sync_filtered", 0.0)):  # not in table order
        for frame in range(4):
            a = np.array([10.0 * frame, 0.0, 0.0])
            b = a + np.array([3.0, 4.0, 12.0]) * (1.0 + shift)  # length 13 (sync), 26 (unsync)
            rows.append((frame, frame / 25.0, "A", *a, variant))
            if frame != 2:  # B missing in frame 2 -> frame 2 dropped
                rows.append((frame, frame / 25.0, "B", *b, variant))
    pts = pd.DataFrame(rows, columns=["frame", "time_s", "marker", "x_mm", "y_mm", "z_mm", "variant"])
    nan_row = (pts["frame"] == 3) & (pts["marker"] == "A") & (pts["variant"] == "sync_filtered")
    pts.loc[nan_row, "x_mm"] = np.nan
    pts["residual_px"] = 0.1
    pts["n_cameras"] = 2

    out = acc.rod_lengths(pts)
    assert list(out.columns) == ["frame", "time_s", "variant", "length_mm", "x_mm", "y_mm", "z_mm"]
    assert list(out["variant"]) == ["sync_filtered"] * 2 + ["unsync_filtered"] * 3
    assert list(out["frame"]) == [0, 1, 0, 1, 3]  # frame 2 (no B) and the NaN frame are gone
    np.testing.assert_allclose(out["length_mm"], [13, 13, 26, 26, 26], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["time_s"], [0, 0.04, 0, 0.04, 0.12], atol=1e-15)
    # centre = A + (B - A) / 2
    sync1 = out.iloc[1]
    np.testing.assert_allclose(sync1[["x_mm", "y_mm", "z_mm"]].to_numpy(float), [11.5, 2.0, 6.0], atol=1e-12)

    tagged = acc.rod_lengths(pts, orientation="lateral", trial="rod_lateral")
    assert list(tagged.columns[:2]) == ["trial", "orientation"]
    assert set(tagged["orientation"]) == {"lateral"}

    single = acc.rod_lengths(pts.loc[pts["variant"] == "sync_filtered"].drop(columns="variant"))
    assert "variant" not in single.columns and list(single["length_mm"]) == pytest.approx([13, 13])

    with pytest.raises(StudyError, match="more than once"):
        acc.rod_lengths(pd.concat([pts, pts.iloc[:1]]), source="rod.parquet")
    with pytest.raises(StudyError, match="rod.parquet.*z_mm"):
        acc.rod_lengths(pts.drop(columns="z_mm"), source="rod.parquet")


# --------------------------------------------------------------------------------------------- tables


def test_separation_table_layout():
    stats = acc.separation_stats(synthetic_lengths())
    table = acc.separation_table(stats)
    assert list(table.columns) == [
        "orientation",
        "synchronisation",
        "filtering",
        "mean (mm)",
        "mean abs error (mm)",
        "max error (mm)",
        "min error (mm)",
        "SD (mm)",
    ]
    assert len(table) == 12
    assert list(table["synchronisation"][:4]) == ["synchronised"] * 2 + ["unsynchronised"] * 2
    assert list(table["filtering"][:4]) == ["filtered", "unfiltered"] * 2
    np.testing.assert_array_equal(table["mean (mm)"], stats["mean_mm"])
    np.testing.assert_array_equal(table["SD (mm)"], stats["sd_mm"])
    np.testing.assert_array_equal(table["min error (mm)"], stats["min_error_mm"])


def test_reference_systems_exact():
    ref = acc.REFERENCE_SYSTEMS
    assert list(ref.columns) == ["system", "mean_abs_error_mm", "max_error_mm", "min_error_mm", "sd_mm"]
    assert ref.set_index("system").loc["Ariel APAS"].tolist() == [11.61, 13.47, -24.07, 5.36]
    assert ref.set_index("system").loc["Peak5"].tolist() == [3.85, 8.10, -10.39, 2.04]
    assert ref.set_index("system").loc["Vicon 370"].tolist() == [0.94, 4.37, -8.57, 0.39]


def test_comparison_table_pools_exactly():
    lengths = synthetic_lengths()
    stats = acc.separation_stats(lengths)
    comp = acc.comparison_table(stats)
    assert list(comp.columns) == list(acc.REFERENCE_SYSTEMS.columns)
    assert list(comp["system"]) == [
        "kinesync sync_filtered (all orientations)",
        "kinesync sync_filtered (vertical)",
        "kinesync sync_filtered (progressional)",
        "kinesync sync_filtered (lateral)",
        "Ariel APAS",
        "Peak5",
        "Vicon 370",
    ]
    # the pooled row must equal the statistics of all sync_filtered frames computed directly (the pooled SD
    # includes the spread between orientation means; averaging the three SDs would differ)
    direct = acc.separation_stats(lengths.query("variant == 'sync_filtered'"), by=()).iloc[0]
    pooled = comp.iloc[0]
    for col in ("mean_abs_error_mm", "max_error_mm", "min_error_mm", "sd_mm"):
        assert pooled[col] == pytest.approx(direct[col], rel=1e-10), col
    pd.testing.assert_frame_equal(comp.iloc[4:].reset_index(drop=True), acc.REFERENCE_SYSTEMS)
    with pytest.raises(StudyError, match="nope"):
        acc.comparison_table(stats, variant="nope")


def test_sync_gain_hand_values():
    parts = []
    for o, sync_err, unsync_err in (("lateral", 1.0, 4.0), ("vertical", 0.5, 2.0)):
        parts.append(lengths_table([900 + sync_err, 900 - sync_err], orientation=o, variant="sync_filtered"))
        parts.append(lengths_table([900 + unsync_err] * 2, orientation=o, variant="unsync_filtered"))
    gain = acc.sync_gain(acc.separation_stats(pd.concat(parts)))
    assert list(gain["orientation"]) == ["vertical", "lateral"]
    assert list(gain.columns) == [
        "orientation",
        "unsync_mean_abs_error_mm",
        "sync_mean_abs_error_mm",
        "gain_mm",
        "gain_pct",
    ]
    np.testing.assert_allclose(gain["gain_mm"], [1.5, 3.0])
    np.testing.assert_allclose(gain["gain_pct"], [75.0, 75.0])


def test_markdown_and_html_renderers():
    df = pd.DataFrame({"name": ["a|b", "<c>"], "n": [3, 40], "v": [1.23456, np.nan]})
    md = acc.table_markdown(df)
    assert md.splitlines() == [
        "| name | n | v |",
        "|:---|---:|---:|",
        "| a\\|b | 3 | 1.23 |",
        "| <c> | 40 | – |",
    ]
    assert acc.table_markdown(df, float_format="{:.1f}").splitlines()[2].endswith("| 1.2 |")
    page = acc.table_html(df)
    assert page.startswith("<table>") and page.rstrip().endswith("</table>")
    assert "&lt;c&gt;" in page and '<td class="num">1.23</td>' in page and "<th>name</th>" in page
    assert page.count("<tr>") == 3


# --------------------------------------------------------------------------------------------- figures


def assert_readable(fig) -> None:
    """Every visible text is >= 9 pt and everything drawn lies inside the figure (nothing clipped)."""
    fig.canvas.draw()
    for t in fig.findobj(matplotlib.text.Text):
        if t.get_visible() and t.get_text().strip():
            assert t.get_fontsize() >= 9, (t.get_text(), t.get_fontsize())
    tight = fig.get_tightbbox(fig.canvas.get_renderer())  # inches; only artists that are drawn
    width, height = fig.get_size_inches()
    assert tight.x0 >= -0.01 and tight.y0 >= -0.01, tight
    assert tight.x1 <= width + 0.01 and tight.y1 <= height + 0.01, tight


def test_plot_separation_means_builds_and_saves_deterministically(tmp_path):
    stats = acc.separation_stats(synthetic_lengths())
    fig = plots.plot_separation_means(stats)
    ax = fig.axes[0]
    assert ax.get_ylabel() == "measured rod length (mm)"
    assert [t.get_text() for t in ax.get_xticklabels()] == list(acc.ORIENTATIONS)
    assert any(np.allclose(line.get_ydata(), 900.0) for line in ax.get_lines())  # true-length line
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "synchronised, filtered" in labels and "unsynchronised, unfiltered" in labels
    assert_readable(fig)

    plots.save_figure(fig, tmp_path / "a" / "means.png", dpi=100)
    plots.save_figure(plots.plot_separation_means(stats), tmp_path / "b" / "means.png", dpi=100)
    first = (tmp_path / "a" / "means.png").read_bytes()
    assert first.startswith(PNG_SIGNATURE)
    assert first == (tmp_path / "b" / "means.png").read_bytes()
    assert b"Matplotlib" not in first  # no Software (version) chunk
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["means.png"]  # no temporary left


def test_plot_error_along_walkway_builds(tmp_path):
    lengths = synthetic_lengths()
    fig = plots.plot_error_along_walkway(lengths, true_length_mm=900.0)
    assert len(fig.axes) == 3
    assert [ax.get_title() for ax in fig.axes] == list(acc.ORIENTATIONS)
    for ax in fig.axes:
        assert "(mm)" in ax.get_xlabel() and "X" in ax.get_xlabel()
        assert len([ln for ln in ax.get_lines() if ln.get_label().endswith("filtered")]) == 2
    assert fig.axes[0].get_ylabel() == "length error (mm)"
    # plotted y = length - true, sorted by x
    line = next(ln for ln in fig.axes[0].get_lines() if ln.get_label() == "synchronised, filtered")
    sub = lengths.query("orientation == 'vertical' and variant == 'sync_filtered'").sort_values("x_mm")
    np.testing.assert_allclose(line.get_xdata(), sub["x_mm"])
    np.testing.assert_allclose(line.get_ydata(), sub["length_mm"] - 900.0)
    assert_readable(fig)

    text = plots.figure_to_base64_png(fig, dpi=60, close=True)
    assert base64.b64decode(text).startswith(PNG_SIGNATURE)
    for name in ("w1.png", "w2.png"):
        fig = plots.plot_error_along_walkway(lengths, true_length_mm=900.0)
        plots.save_figure(fig, tmp_path / name, dpi=60)
    assert (tmp_path / "w1.png").read_bytes() == (tmp_path / "w2.png").read_bytes()
