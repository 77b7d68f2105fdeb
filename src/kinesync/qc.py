"""Quality summaries of intermediate tables (for the logs, the report and a quick look by a person)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

__all__ = ["tracks2d_summary"]


def tracks2d_summary(
    tables: Mapping[tuple[str, str], pd.DataFrame],
    /,
    *,
    n_frames: Mapping[tuple[str, str], int] | None = None,
) -> pd.DataFrame:
    """One row per trial x camera x marker describing how well the marker was digitised.

    Parameters
    ----------
    tables : mapping of (trial, camera) to DataFrame
        2D track tables (columns ``frame, marker, quality, ...``).
    n_frames : mapping of (trial, camera) to int, optional
        Number of frames of each video; default: the largest frame index seen + 1.

    Returns
    -------
    DataFrame
        Columns ``trial, camera, marker, n_found, n_frames, found_fraction, longest_gap_frames,
        median_quality, n_pair_midpoint``, sorted by trial, camera and marker order of appearance.
        ``n_found`` counts the marker's own rows; ``n_pair_midpoint`` the stand-in rows (``pair_midpoint``:
        merged with, or not told from, another foot marker; see :func:`kinesync.digitise.digitise_markers`).
    """
    rows = []
    for (trial, camera), df in tables.items():
        total = int((n_frames or {}).get((trial, camera), int(df["frame"].max()) + 1 if len(df) else 0))
        stand_in = (
            df["pair_midpoint"].to_numpy(dtype=bool) if "pair_midpoint" in df else np.zeros(len(df), bool)
        )
        for marker, g_all in df.assign(_stand_in=stand_in).groupby("marker", sort=False):
            g = g_all[~g_all["_stand_in"].to_numpy()]
            frames = np.sort(g["frame"].to_numpy())
            edges = np.concatenate([[-1], frames, [total]])
            rows.append(
                {
                    "trial": trial,
                    "camera": camera,
                    "marker": marker,
                    "n_found": int(len(frames)),
                    "n_frames": total,
                    "found_fraction": float(len(frames) / total) if total else 0.0,
                    "longest_gap_frames": int(np.max(np.diff(edges)) - 1),
                    "median_quality": float(np.median(g["quality"]))
                    if "quality" in g and len(g)
                    else float("nan"),
                    "n_pair_midpoint": int(g_all["_stand_in"].sum()),
                }
            )
    return pd.DataFrame(
        rows,
        columns=[
            "trial",
            "camera",
            "marker",
            "n_found",
            "n_frames",
            "found_fraction",
            "longest_gap_frames",
            "median_quality",
            "n_pair_midpoint",
        ],
    )
