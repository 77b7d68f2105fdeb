"""The 90 cm separation test of the Clinical Gait Analysis Forum of Japan, and its tables.

A rigid rod with a marker at each end (``A`` and ``B``, 900 mm apart) is moved through the measurement
volume held vertical, along the walking direction (progressional) and across it (lateral). Each frame in
which both ends are reconstructed gives one measured length; its error is ``length - true length``. The
test is run on the four 3D variants of :mod:`kinesync.reconstruct` (synchronised / unsynchronised x
filtered / unfiltered) so that the effect of sub-frame synchronisation and of low-pass filtering can be
read off one table.

Workflow use::

    lengths = pd.concat(
        [rod_lengths(points3d_variants[t], orientation=o, trial=t) for t, o in rod_trials.items()]
    )
    stats = separation_stats(lengths, true_length_mm=study.rod_length_mm)
    table_markdown(separation_table(stats)); table_markdown(comparison_table(stats)); sync_gain(stats)

Statistics (all in mm, one row per group):

================== ===========================================================================
column             meaning
================== ===========================================================================
n_frames           frames with both ends reconstructed
mean_mm            mean measured length
mean_error_mm      mean of ``error = length - true``
mean_abs_error_mm  mean of ``|error|``
max_error_mm       largest (signed) error
min_error_mm       smallest (signed) error
sd_mm              sample standard deviation of the error (``ddof=1``; NaN for one frame)
rmse_mm            root mean square of the error
================== ===========================================================================
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

from kinesync.errors import StudyError

__all__ = [
    "ORIENTATIONS",
    "REFERENCE_SYSTEMS",
    "STAT_COLUMNS",
    "VARIANTS",
    "comparison_table",
    "report_markdown",
    "rod_lengths",
    "separation_stats",
    "separation_table",
    "sync_gain",
    "table_html",
    "table_markdown",
]

#: rod orientations in the order of the paper (and of every table here)
ORIENTATIONS: tuple[str, ...] = ("vertical", "progressional", "lateral")
#: 3D variants in table order (the keys of :data:`kinesync.reconstruct.VARIANTS`)
VARIANTS: tuple[str, ...] = ("sync_filtered", "sync_unfiltered", "unsync_filtered", "unsync_unfiltered")
#: statistic columns of :func:`separation_stats`, after the group columns
STAT_COLUMNS: tuple[str, ...] = (
    "n_frames",
    "mean_mm",
    "mean_error_mm",
    "mean_abs_error_mm",
    "max_error_mm",
    "min_error_mm",
    "sd_mm",
    "rmse_mm",
)
_ORDERS: dict[str, tuple[str, ...]] = {"orientation": ORIENTATIONS, "variant": VARIANTS}
_XYZ = ("x_mm", "y_mm", "z_mm")
_COMPARE_COLUMNS = ["system", "mean_abs_error_mm", "max_error_mm", "min_error_mm", "sd_mm"]

#: The commercial systems of the paper's Table 2 (90 cm rod test; mm): mean absolute error, largest and
#: smallest error, SD.
REFERENCE_SYSTEMS: pd.DataFrame = pd.DataFrame(
    {
        "system": ["Ariel APAS", "Peak5", "Vicon 370"],
        "mean_abs_error_mm": [11.61, 3.85, 0.94],
        "max_error_mm": [13.47, 8.10, 4.37],
        "min_error_mm": [-24.07, -10.39, -8.57],
        "sd_mm": [5.36, 2.04, 0.39],
    },
    columns=_COMPARE_COLUMNS,
)

_TABLE_LABELS = {
    "mean_mm": "mean (mm)",
    "mean_abs_error_mm": "mean abs error (mm)",
    "max_error_mm": "max error (mm)",
    "min_error_mm": "min error (mm)",
    "sd_mm": "SD (mm)",
}


def _require(df: pd.DataFrame, columns: Sequence[str], what: str, source: str) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise StudyError(f"{source}: {what} lacks column(s) {missing}; it has {list(df.columns)}")


def _order_rank(values: pd.Series, key: str) -> np.ndarray:
    """Sort rank of `values`: the known order of `key` first, then unknown values by first appearance."""
    known = list(_ORDERS.get(key, ()))
    extra = [v for v in pd.unique(values) if v not in known]
    rank = {v: i for i, v in enumerate(known + extra)}
    return values.map(rank).to_numpy()


def _sort_by_order(df: pd.DataFrame, keys: Sequence[str]) -> pd.DataFrame:
    if df.empty or not keys:
        return df.reset_index(drop=True)
    ranks = pd.DataFrame({f"_r{i}": _order_rank(df[k], k) for i, k in enumerate(keys)}, index=df.index)
    order = ranks.sort_values(list(ranks.columns), kind="stable").index
    return df.loc[order].reset_index(drop=True)


def rod_lengths(
    points: pd.DataFrame,
    /,
    *,
    markers: tuple[str, str] = ("A", "B"),
    orientation: str | None = None,
    trial: str | None = None,
    source: str = "<array>",
) -> pd.DataFrame:
    """Rod length and rod centre in every frame where both ends are reconstructed.

    Parameters
    ----------
    points : DataFrame
        3D (variants) table, one row per frame x marker: ``frame, time_s, marker, x_mm, y_mm, z_mm`` and
        usually ``variant`` (a table without it is treated as one variant). ``trial`` and ``orientation``
        columns, when present, are kept as group keys.
    markers : (str, str)
        Names of the two rod ends.
    orientation, trial : str, optional
        Add an ``orientation`` / ``trial`` column with this value (for pooling several rod trials).
    source : str
        Name of the input for error messages.

    Returns
    -------
    DataFrame
        Columns ``[trial, orientation,] frame, time_s, variant, length_mm, x_mm, y_mm, z_mm``: one row per
        variant x frame with both ends present and finite; ``length_mm`` is the Euclidean distance A-B
        and ``x_mm, y_mm, z_mm`` the rod centre (midpoint). ``time_s`` is that of the first marker.
        Sorted by trial (first appearance), orientation, variant (order of :data:`VARIANTS`) and frame.

    Raises
    ------
    StudyError
        A required column is missing, or a marker appears twice in one frame of one variant.
    """
    _require(points, ["frame", "time_s", "marker", *_XYZ], "3D points table", source)
    if len(markers) != 2 or markers[0] == markers[1]:
        raise StudyError(f"{source}: markers must be two distinct names, got {markers!r}")
    pts = points
    if orientation is not None:
        pts = pts.assign(orientation=orientation)
    if trial is not None:
        pts = pts.assign(trial=trial)
    has_variant = "variant" in pts.columns
    if not has_variant:
        pts = pts.assign(variant="")
    keys = [c for c in ("trial", "orientation", "variant") if c in pts.columns]

    ends = []
    for m in markers:
        part = pts.loc[pts["marker"] == m, [*keys, "frame", "time_s", *_XYZ]]
        dup = part.duplicated([*keys, "frame"])
        if dup.any():
            row = part.loc[dup].iloc[0]
            raise StudyError(
                f"{source}: marker {m!r} appears more than once in frame {int(row['frame'])}"
                + (f" of variant {row['variant']!r}" if has_variant else "")
            )
        ends.append(part)
    both = ends[0].merge(ends[1], on=[*keys, "frame"], how="inner", suffixes=("_a", "_b"), sort=False)
    a = both[[f"{c}_a" for c in _XYZ]].to_numpy(dtype=float)
    b = both[[f"{c}_b" for c in _XYZ]].to_numpy(dtype=float)
    out = both[[*keys, "frame"]].copy()
    out["time_s"] = both["time_s_a"].to_numpy(dtype=float)
    out["length_mm"] = np.linalg.norm(b - a, axis=1)
    centre = 0.5 * (a + b)
    for i, c in enumerate(_XYZ):
        out[c] = centre[:, i]
    out = out.loc[np.isfinite(out["length_mm"].to_numpy())]
    out = _sort_by_order(out.sort_values("frame", kind="stable"), keys)
    columns = [k for k in ("trial", "orientation") if k in keys] + ["frame", "time_s", "variant"]
    columns += ["length_mm", *_XYZ]
    out = out[columns]
    return out if has_variant else out.drop(columns="variant")


def _group_frame(df: pd.DataFrame, by: Sequence[str]) -> tuple[pd.DataFrame, list[str]]:
    """`df` and grouping keys; a constant key when `by` is empty so that groupby still works."""
    by = list(by)
    if by:
        return df, by
    return df.assign(_all=0), ["_all"]


def separation_stats(
    lengths: pd.DataFrame,
    /,
    *,
    true_length_mm: float = 900.0,
    by: Sequence[str] = ("orientation", "variant"),
    source: str = "<array>",
) -> pd.DataFrame:
    """Error statistics of the measured rod length per group (see the module table).

    Parameters
    ----------
    lengths : DataFrame
        Output of :func:`rod_lengths` (``length_mm`` plus the `by` columns), possibly several trials
        concatenated.
    true_length_mm : float
        True distance between the rod markers in mm (the study's ``rod_length_mm``).
    by : sequence of str
        Group columns; ``()`` pools everything into one row.
    source : str
        Name of the input for error messages.

    Returns
    -------
    DataFrame
        Columns ``*by`` then :data:`STAT_COLUMNS` (``n_frames, mean_mm, mean_error_mm, mean_abs_error_mm,
        max_error_mm, min_error_mm, sd_mm, rmse_mm``), one row per group present. ``sd_mm`` uses
        ``ddof=1``. Rows are sorted by orientation (vertical, progressional, lateral), then variant
        (sync_filtered, sync_unfiltered, unsync_filtered, unsync_unfiltered); other keys and unknown
        values follow in order of first appearance.
    """
    by = list(by)
    _require(lengths, ["length_mm", *by], "rod lengths table", source)
    if not (math.isfinite(true_length_mm) and true_length_mm > 0):
        raise StudyError(f"{source}: true_length_mm must be a positive number, got {true_length_mm!r}")
    df, keys = _group_frame(lengths, by)
    length = df["length_mm"].to_numpy(dtype=float)
    err = length - float(true_length_mm)
    work = df[keys].assign(_len=length, _err=err, _abs=np.abs(err), _sq=err * err)
    g = work.groupby(keys, sort=False, dropna=False)
    stats = pd.DataFrame(
        {
            "n_frames": g["_err"].count().astype("int64"),
            "mean_mm": g["_len"].mean(),
            "mean_error_mm": g["_err"].mean(),
            "mean_abs_error_mm": g["_abs"].mean(),
            "max_error_mm": g["_err"].max(),
            "min_error_mm": g["_err"].min(),
            "sd_mm": g["_err"].std(ddof=1),
            "rmse_mm": np.sqrt(g["_sq"].mean()),
        }
    ).reset_index()
    if not by:
        stats = stats.drop(columns="_all")
        if len(stats) == 0:  # no frames at all: one row of n_frames 0
            stats = pd.DataFrame([{c: (0 if c == "n_frames" else np.nan) for c in STAT_COLUMNS}])
    stats = _sort_by_order(stats, by)
    return stats[[*by, *STAT_COLUMNS]]


def _split_variant(variant: str) -> tuple[str, str]:
    sync, _, filt = variant.partition("_")
    sync_label = {"sync": "synchronised", "unsync": "unsynchronised"}.get(sync, sync)
    filt_label = {"filtered": "filtered", "unfiltered": "unfiltered"}.get(filt, filt)
    return sync_label, filt_label


def separation_table(stats: pd.DataFrame, /) -> pd.DataFrame:
    """The statistics laid out like the paper's Table 1.

    Parameters
    ----------
    stats : DataFrame
        Output of :func:`separation_stats` grouped by ``("orientation", "variant")`` (or ``("variant",)``).

    Returns
    -------
    DataFrame
        Columns ``orientation`` (if grouped by it), ``synchronisation`` (synchronised / unsynchronised),
        ``filtering`` (filtered / unfiltered), ``mean (mm)`` (mean measured length), ``mean abs error (mm)``,
        ``max error (mm)``, ``min error (mm)``, ``SD (mm)``; rows in the order of `stats`.
    """
    _require(stats, ["variant", *_TABLE_LABELS], "separation statistics", "<stats>")
    parts = [_split_variant(str(v)) for v in stats["variant"]]
    out = pd.DataFrame(index=stats.index)
    if "orientation" in stats.columns:
        out["orientation"] = stats["orientation"].to_numpy()
    out["synchronisation"] = [p[0] for p in parts]
    out["filtering"] = [p[1] for p in parts]
    for col, label in _TABLE_LABELS.items():
        out[label] = stats[col].to_numpy(dtype=float)
    return out.reset_index(drop=True)


def _pool(stats: pd.DataFrame) -> dict[str, float]:
    """Exact pooled statistics of several groups from their per-group statistics."""
    n = stats["n_frames"].to_numpy(dtype=float)
    total = n.sum()
    if total == 0:
        return {c: (0 if c == "n_frames" else math.nan) for c in STAT_COLUMNS}
    mean_err = stats["mean_error_mm"].to_numpy(dtype=float)
    keep = n > 0
    n, mean_err = n[keep], mean_err[keep]
    sub = stats.loc[keep]
    grand = float(np.sum(n * mean_err) / total)
    sd = sub["sd_mm"].to_numpy(dtype=float)
    within = np.where(n > 1, (n - 1) * np.nan_to_num(sd) ** 2, 0.0)  # one-frame groups have no spread
    ss = float(np.sum(within) + np.sum(n * (mean_err - grand) ** 2))
    return {
        "n_frames": int(total),
        "mean_mm": float(np.sum(n * sub["mean_mm"].to_numpy(dtype=float)) / total),
        "mean_error_mm": grand,
        "mean_abs_error_mm": float(np.sum(n * sub["mean_abs_error_mm"].to_numpy(dtype=float)) / total),
        "max_error_mm": float(sub["max_error_mm"].max()),
        "min_error_mm": float(sub["min_error_mm"].min()),
        "sd_mm": math.sqrt(ss / (total - 1)) if total > 1 else math.nan,
        "rmse_mm": math.sqrt(float(np.sum(n * sub["rmse_mm"].to_numpy(dtype=float) ** 2)) / total),
    }


def comparison_table(stats: pd.DataFrame, /, *, variant: str = "sync_filtered") -> pd.DataFrame:
    """One variant of ours (all orientations pooled, then each orientation) beside :data:`REFERENCE_SYSTEMS`.

    Parameters
    ----------
    stats : DataFrame
        Output of :func:`separation_stats` grouped by ``("orientation", "variant")``.
    variant : str
        Which of our variants to show.

    Returns
    -------
    DataFrame
        Columns ``system, mean_abs_error_mm, max_error_mm, min_error_mm, sd_mm`` (those of
        :data:`REFERENCE_SYSTEMS`). Our rows are named ``kinesync <variant> (all orientations)`` and
        ``kinesync <variant> (<orientation>)``; the pooled row is computed exactly from the group
        statistics (frame-weighted means, pooled SD with ``ddof=1`` including the between-group spread).

    Raises
    ------
    StudyError
        `variant` is not in `stats`.
    """
    _require(stats, ["orientation", "variant", *STAT_COLUMNS], "separation statistics", "<stats>")
    ours = stats.loc[stats["variant"] == variant]
    if ours.empty:
        raise StudyError(f"<stats>: variant {variant!r} not found; have {list(pd.unique(stats['variant']))}")
    ours = _sort_by_order(ours, ["orientation"])
    rows = [{"system": f"kinesync {variant} (all orientations)", **_pool(ours)}]
    for _, r in ours.iterrows():  # a handful of orientation rows, not frames
        rows.append({"system": f"kinesync {variant} ({r['orientation']})", **r[list(STAT_COLUMNS)].to_dict()})
    mine = pd.DataFrame(rows)[_COMPARE_COLUMNS]
    return pd.concat([mine, REFERENCE_SYSTEMS], ignore_index=True)[_COMPARE_COLUMNS]


def sync_gain(
    stats: pd.DataFrame,
    /,
    *,
    synchronised: str = "sync_filtered",
    unsynchronised: str = "unsync_filtered",
) -> pd.DataFrame:
    """How much sub-frame synchronisation lowers the mean absolute error, per orientation.

    Parameters
    ----------
    stats : DataFrame
        Output of :func:`separation_stats` grouped by ``("orientation", "variant")``.
    synchronised, unsynchronised : str
        The two variants compared.

    Returns
    -------
    DataFrame
        Columns ``orientation, unsync_mean_abs_error_mm, sync_mean_abs_error_mm, gain_mm`` (unsync - sync;
        positive = synchronisation helps) and ``gain_pct`` (``100 * gain_mm / unsync_mean_abs_error_mm``,
        the share of the unsynchronised error removed). NaN where a variant is missing.
    """
    _require(stats, ["orientation", "variant", "mean_abs_error_mm"], "separation statistics", "<stats>")
    wide = stats.pivot_table(
        index="orientation", columns="variant", values="mean_abs_error_mm", aggfunc="first", sort=False
    )
    orient = pd.Series(wide.index, dtype=object)
    wide = wide.reindex(columns=[unsynchronised, synchronised])
    out = pd.DataFrame(
        {
            "orientation": orient.to_numpy(),
            "unsync_mean_abs_error_mm": wide[unsynchronised].to_numpy(dtype=float),
            "sync_mean_abs_error_mm": wide[synchronised].to_numpy(dtype=float),
        }
    )
    out["gain_mm"] = out["unsync_mean_abs_error_mm"] - out["sync_mean_abs_error_mm"]
    with np.errstate(divide="ignore", invalid="ignore"):
        out["gain_pct"] = 100.0 * out["gain_mm"] / out["unsync_mean_abs_error_mm"]
    return _sort_by_order(out, ["orientation"])


def _cell(value: object, float_format: str) -> str:
    if value is None or (isinstance(value, (float, np.floating)) and not math.isfinite(float(value))):
        return "–"
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return float_format.format(float(value))
    return str(value)


def _is_numeric(s: pd.Series) -> bool:
    return pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s)


def table_markdown(df: pd.DataFrame, /, *, float_format: str = "{:.2f}") -> str:
    """A GitHub-flavoured Markdown pipe table of `df` (no index; numbers right-aligned; NaN as "–").

    Parameters
    ----------
    df : DataFrame
        Table to render.
    float_format : str
        :meth:`str.format` pattern for floats; integers are written as they are.

    Returns
    -------
    str
        The table, lines joined by ``\\n``, ending with a newline.
    """

    def esc(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    header = "| " + " | ".join(esc(str(c)) for c in df.columns) + " |"
    align = "|" + "|".join("---:" if _is_numeric(df[c]) else ":---" for c in df.columns) + "|"
    body = [
        "| " + " | ".join(esc(_cell(v, float_format)) for v in row) + " |"
        for row in df.itertuples(index=False, name=None)
    ]
    return "\n".join([header, align, *body]) + "\n"


def table_html(df: pd.DataFrame, /, *, float_format: str = "{:.2f}") -> str:
    """A plain HTML ``<table>`` of `df` (escaped text; numeric cells carry ``class="num"``; NaN as "–").

    Parameters
    ----------
    df : DataFrame
        Table to render.
    float_format : str
        :meth:`str.format` pattern for floats.

    Returns
    -------
    str
        ``<table>...</table>`` with a ``<thead>`` and a ``<tbody>``, ending with a newline.
    """
    numeric = [_is_numeric(df[c]) for c in df.columns]

    def td(value: object, num: bool, tag: str = "td") -> str:
        cls = ' class="num"' if num else ""
        return f"<{tag}{cls}>{html.escape(_cell(value, float_format))}</{tag}>"

    head = "<tr>" + "".join(td(c, n, "th") for c, n in zip(df.columns, numeric, strict=True)) + "</tr>"
    rows = [
        "<tr>" + "".join(td(v, n) for v, n in zip(row, numeric, strict=True)) + "</tr>"
        for row in df.itertuples(index=False, name=None)
    ]
    return (
        "\n".join(["<table>", "<thead>", head, "</thead>", "<tbody>", *rows, "</tbody>", "</table>"]) + "\n"
    )


def report_markdown(stats: pd.DataFrame, /, *, float_format: str = "{:.2f}") -> str:
    """The separation-test tables as one Markdown document.

    Parameters
    ----------
    stats : DataFrame
        Output of :func:`separation_stats` grouped by orientation and variant.

    Returns
    -------
    str
        Three tables: the paper's Table 1 layout, the comparison with the commercial systems of its Table 2,
        and the gain of synchronisation per orientation.
    """
    return "\n".join(
        [
            "## Separation test (rod length error, mm)",
            "",
            table_markdown(separation_table(stats), float_format=float_format),
            "",
            "## Synchronised and filtered, beside commercial systems (mm)",
            "",
            table_markdown(comparison_table(stats), float_format=float_format),
            "",
            "## Gain of sub-frame synchronisation (mean absolute error, filtered)",
            "",
            table_markdown(sync_gain(stats), float_format=float_format),
            "",
        ]
    )
