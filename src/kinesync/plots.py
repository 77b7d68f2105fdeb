"""Figures for the report: independent functions that each build and return a matplotlib Figure.

Conventions for every figure here (and for functions added later):

* built with :func:`_new_figure` (a :class:`~matplotlib.figure.Figure` on an Agg canvas, not pyplot, so
  no global figure registry is touched) inside :func:`_style`, so that fonts are legible (>= 9 pt) at
  100 dpi on a ~7 x 4 in figure;
* ``layout="constrained"`` so that nothing is clipped;
* colours from the Okabe-Ito palette, each series also differing in marker shape / fill / line style so
  that the figure still reads in grayscale;
* every axis label names its unit in parentheses, e.g. ``"rod centre X (mm)"``.

The caller saves a figure with :func:`save_figure` (atomic, deterministic PNG) or embeds it with
:func:`figure_to_base64_png`.
"""

from __future__ import annotations

import base64
import contextlib
import io
from collections.abc import Iterator, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402  (after selecting the backend)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from kinesync.io import atomic_path  # noqa: E402

__all__ = [
    "figure_to_base64_png",
    "plot_error_along_walkway",
    "plot_separation_means",
    "save_figure",
]

_RC = {
    "font.size": 10,
    "axes.titlesize": 10,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "figure.titlesize": 11,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "savefig.dpi": 150,
}

#: per 3D variant: label, colour, marker, marker face ("full"/"none"), line style
_VARIANT_STYLE: dict[str, tuple[str, str, str, str, str]] = {
    "sync_filtered": ("synchronised, filtered", "#0072B2", "o", "full", "-"),
    "sync_unfiltered": ("synchronised, unfiltered", "#56B4E9", "s", "none", "--"),
    "unsync_filtered": ("unsynchronised, filtered", "#D55E00", "^", "full", "-."),
    "unsync_unfiltered": ("unsynchronised, unfiltered", "#E69F00", "v", "none", ":"),
}
_OTHER_STYLE = ("#000000", "D", "full", "-")
_ORIENTATIONS = ("vertical", "progressional", "lateral")
_VARIANTS = tuple(_VARIANT_STYLE)


@contextlib.contextmanager
def _style() -> Iterator[None]:
    """Apply the house rcParams while a figure is being built (artists take their fonts at creation)."""
    with matplotlib.rc_context(_RC):
        yield


def _new_figure(**kwargs) -> Figure:
    """A Figure with an Agg canvas attached (drawable and savable without pyplot)."""
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _variant_style(variant: str) -> dict:
    label, color, marker, fill, ls = _VARIANT_STYLE.get(variant, (variant, *_OTHER_STYLE))
    return {
        "label": label,
        "color": color,
        "marker": marker,
        "markerfacecolor": color if fill == "full" else "white",
        "markeredgecolor": color,
        "linestyle": ls,
    }


def _ordered(values: Sequence[object], known: Sequence[str]) -> list:
    present = list(pd.unique(pd.Series(values, dtype=object)))
    return [v for v in known if v in present] + [v for v in present if v not in known]


def plot_separation_means(
    stats: pd.DataFrame,
    /,
    *,
    true_length_mm: float | None = None,
    figsize: tuple[float, float] = (7.0, 4.0),
) -> Figure:
    """Mean measured rod length per orientation and variant, with +/- 1 SD error bars (the paper's Figure 4).

    Parameters
    ----------
    stats : DataFrame
        Output of :func:`kinesync.accuracy.separation_stats` grouped by ``("orientation", "variant")``
        (columns ``orientation, variant, mean_mm, mean_error_mm, sd_mm``).
    true_length_mm : float, optional
        True rod length in mm for the horizontal reference line; default ``mean_mm - mean_error_mm``.
    figsize : (float, float)
        Figure size in inches.

    Returns
    -------
    Figure
        One axes: orientations along x, one marker per variant offset within each group, y in mm.
    """
    if true_length_mm is None:
        true_length_mm = float(np.nanmedian(stats["mean_mm"] - stats["mean_error_mm"]))
    orients = _ordered(stats["orientation"], _ORIENTATIONS)
    variants = _ordered(stats["variant"], _VARIANTS)
    with _style():
        fig = _new_figure(figsize=figsize, layout="constrained")
        ax = fig.add_subplot()
        width = 0.7
        step = width / max(len(variants), 1)
        x0 = np.arange(len(orients), dtype=float)
        ax.axhline(
            true_length_mm, color="0.35", lw=1.2, ls="--", zorder=1, label=f"true {true_length_mm:g} mm"
        )
        for i, v in enumerate(variants):
            sub = stats.loc[stats["variant"] == v].set_index("orientation").reindex(orients)
            x = x0 - width / 2 + step * (i + 0.5)
            st = _variant_style(str(v))
            st.pop("linestyle")
            ax.errorbar(
                x,
                sub["mean_mm"].to_numpy(dtype=float),
                yerr=sub["sd_mm"].to_numpy(dtype=float),
                linestyle="none",
                markersize=7,
                capsize=4,
                elinewidth=1.3,
                zorder=3,
                **st,
            )
        ax.set_xticks(x0, [str(o) for o in orients])
        ax.set_xlim(-0.5, len(orients) - 0.5)
        ax.grid(axis="x", visible=False)
        ax.set_xlabel("rod orientation")
        ax.set_ylabel("measured rod length (mm)")
        ax.set_title("90 cm rod test: mean length \u00b1 SD")
        handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncols=3, frameon=False)
    return fig


def plot_error_along_walkway(
    lengths: pd.DataFrame,
    /,
    *,
    true_length_mm: float,
    variants: Sequence[str] = ("sync_filtered", "unsync_filtered"),
    figsize: tuple[float, float] = (7.0, 4.5),
) -> Figure:
    """Length error against the rod centre's X (walking direction) position, one panel per orientation.

    Parameters
    ----------
    lengths : DataFrame
        Output of :func:`kinesync.accuracy.rod_lengths` for one or more rod trials (columns
        ``orientation, variant, frame, length_mm, x_mm``).
    true_length_mm : float
        True rod length in mm; the error is ``length_mm - true_length_mm``.
    variants : sequence of str
        Variants to draw (default: synchronised vs unsynchronised, both filtered).
    figsize : (float, float)
        Figure size in inches.

    Returns
    -------
    Figure
        One panel per orientation present (shared y axis), a zero-error line and a shared legend.
    """
    data = lengths.loc[lengths["variant"].isin(list(variants))]
    orients = _ordered(data["orientation"], _ORIENTATIONS) if len(data) else []
    with _style():
        fig = _new_figure(figsize=figsize, layout="constrained")
        axes = fig.subplots(1, max(len(orients), 1), sharey=True, squeeze=False)[0]
        for ax, o in zip(axes, orients, strict=False):
            ax.axhline(0.0, color="0.35", lw=1.0, ls="--", zorder=1)
            sub_o = data.loc[data["orientation"] == o]
            for v in variants:
                sub = sub_o.loc[sub_o["variant"] == v].sort_values("x_mm", kind="stable")
                if sub.empty:
                    continue
                st = _variant_style(str(v))
                ax.plot(
                    sub["x_mm"].to_numpy(dtype=float),
                    sub["length_mm"].to_numpy(dtype=float) - float(true_length_mm),
                    markersize=4,
                    lw=1.0,
                    zorder=3,
                    **st,
                )
            ax.set_title(str(o))
            ax.set_xlabel("rod centre X (mm)")
        axes[0].set_ylabel("length error (mm)")
        fig.supxlabel("X: walking direction of the lab frame", fontsize=9, color="0.3")
        handles, labels = axes[0].get_legend_handles_labels()
        for ax in axes[1:]:  # a variant may be absent from the first panel
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        if handles:
            fig.legend(handles, labels, loc="outside upper center", ncols=len(labels), frameon=False)
    return fig


def figure_to_base64_png(fig: Figure, /, *, dpi: float = 100, close: bool = False) -> str:
    """PNG bytes of `fig` as base64 text, for ``<img src="data:image/png;base64,...">`` in an HTML report.

    Parameters
    ----------
    fig : Figure
        Figure to render.
    dpi : float
        Resolution in dots per inch.
    close : bool
        Close the figure afterwards (frees it when it was created with pyplot).

    Returns
    -------
    str
        ASCII base64 of the PNG, without the ``data:`` prefix; deterministic (no version or time in it).
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    if close:
        plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def save_figure(fig: Figure, path: str | Path, /, *, dpi: float = 150) -> None:
    """Write `fig` as PNG atomically (temporary name, then rename) with deterministic bytes, then close it.

    Parameters
    ----------
    fig : Figure
        Figure to write.
    path : str or Path
        Destination ``.png``; its folder is created if needed.
    dpi : float
        Resolution in dots per inch.
    """
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi, metadata={"Software": None})
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------------- gait kinematics (Figure 2)
# Added by the kinematics engineer; these work on the tables of :mod:`kinesync.kinematics`.

from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

__all__ += ["plot_gait_cycles", "plot_joint_angles"]

#: per joint: panel title, colour (Okabe-Ito)
_JOINT_STYLE: dict[str, tuple[str, str]] = {
    "hip": ("Hip: flexion (+)", "#0072B2"),
    "knee": ("Knee: flexion (+)", "#D55E00"),
    "ankle": ("Ankle: dorsiflexion (+)", "#009E73"),
}


def plot_gait_cycles(
    summary: pd.DataFrame,
    cycles: pd.DataFrame | None = None,
    /,
    *,
    title: str | None = None,
    figsize: tuple[float, float] = (9.0, 3.6),
) -> Figure:
    """Hip, knee and ankle angles over the gait cycle, mean +/- 1 SD over strides (the paper's Figure 2).

    Parameters
    ----------
    summary : DataFrame
        Output of :func:`kinesync.kinematics.cycle_summary` (``percent``, ``<joint>_mean_deg``,
        ``<joint>_sd_deg`` for joint in hip, knee, ankle).
    cycles : DataFrame, optional
        Output of :func:`kinesync.kinematics.normalise_cycles` (``stride``, ``percent``, ``<joint>_deg``);
        each stride is drawn as a thin grey line behind the mean.
    title : str, optional
        Figure title; default names the number of strides.
    figsize : (float, float)
        Figure size in inches.

    Returns
    -------
    Figure
        Three panels (hip, knee, ankle): x = gait cycle (%) from heel strike (0) to the next heel strike
        (100), y = angle (deg), with a zero line, the mean curve and the +/- 1 SD band.
    """
    n_strides = int(cycles["stride"].nunique()) if cycles is not None and len(cycles) else None
    if n_strides is None and "n_strides" in summary and len(summary):
        n_strides = int(summary["n_strides"].max())
    pct = summary["percent"].to_numpy(dtype=float)
    with _style():
        fig = _new_figure(figsize=figsize, layout="constrained")
        axes = fig.subplots(1, len(_JOINT_STYLE), squeeze=False)[0]
        for ax, (joint, (panel_title, color)) in zip(axes, _JOINT_STYLE.items(), strict=True):
            ax.axhline(0.0, color="0.5", lw=0.8, zorder=1)
            if cycles is not None:
                for i, (_, stride) in enumerate(cycles.groupby("stride", sort=True)):
                    ax.plot(
                        stride["percent"].to_numpy(dtype=float),
                        stride[f"{joint}_deg"].to_numpy(dtype=float),
                        color="0.45",
                        lw=0.7,
                        alpha=0.8,
                        zorder=2,
                        label="single strides" if i == 0 else None,
                    )
            mean = summary[f"{joint}_mean_deg"].to_numpy(dtype=float)
            sd = summary[f"{joint}_sd_deg"].to_numpy(dtype=float)
            ax.fill_between(
                pct, mean - sd, mean + sd, color=color, alpha=0.25, lw=0, zorder=3, label="\u00b1 1 SD"
            )
            ax.plot(pct, mean, color=color, lw=2.0, zorder=4, label="mean")
            ax.set_xlim(0.0, 100.0)
            ax.set_xticks(np.arange(0, 101, 20))
            ax.set_title(panel_title)
            ax.set_xlabel("gait cycle (%)")
            ax.set_ylabel("angle (deg)")
        # neutral legend proxies: every panel has its own colour, the panel titles name the joint
        handles = [
            Line2D([], [], color="0.2", lw=2.0, label="mean over strides"),
            Patch(facecolor="0.2", alpha=0.25, lw=0, label="\u00b1 1 SD"),
        ]
        if cycles is not None:
            handles.append(Line2D([], [], color="0.45", lw=0.7, label="single strides"))
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), frameon=False)
        if title is None:
            title = "Sagittal joint angles over the gait cycle" + (
                f" (n = {n_strides} strides)" if n_strides else ""
            )
        fig.suptitle(title)
    return fig


def plot_joint_angles(
    angles: pd.DataFrame,
    strikes_s: Sequence[float] | np.ndarray = (),
    /,
    *,
    title: str = "Sagittal joint angles and detected heel strikes",
    figsize: tuple[float, float] = (7.0, 6.0),
) -> Figure:
    """Hip, knee and ankle angles against time with the detected heel strikes (checks the event detection).

    Parameters
    ----------
    angles : DataFrame
        Output of :func:`kinesync.kinematics.sagittal_angles` (``time_s``, ``hip_deg``, ``knee_deg``,
        ``ankle_deg``).
    strikes_s : sequence of float
        Heel-strike times, s (same clock as ``angles.time_s``), drawn as vertical dashed lines.
    title : str
        Figure title.
    figsize : (float, float)
        Figure size in inches.

    Returns
    -------
    Figure
        Three stacked panels sharing the time axis ("time (s)"), y = angle (deg).
    """
    t = angles["time_s"].to_numpy(dtype=float)
    with _style():
        fig = _new_figure(figsize=figsize, layout="constrained")
        axes = fig.subplots(len(_JOINT_STYLE), 1, sharex=True, squeeze=False)[:, 0]
        for ax, (joint, (panel_title, color)) in zip(axes, _JOINT_STYLE.items(), strict=True):
            ax.plot(t, angles[f"{joint}_deg"].to_numpy(dtype=float), color=color, lw=1.4, marker=".", ms=3)
            for i, s in enumerate(np.asarray(strikes_s, dtype=float)):
                ax.axvline(s, color="0.3", lw=1.0, ls="--", label="heel strike" if i == 0 else None)
            ax.set_title(panel_title)
            ax.set_ylabel("angle (deg)")
        axes[-1].set_xlabel("time (s)")
        handles, labels = axes[0].get_legend_handles_labels()
        if handles:
            fig.legend(handles, labels, loc="outside lower center", frameon=False)
        fig.suptitle(title)
    return fig
