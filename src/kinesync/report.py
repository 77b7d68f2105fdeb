"""A self-contained HTML report of one study (figures embedded as PNG data URIs, no external files).

The report collects what a reader of a gait-lab publication needs to judge the numbers: calibration
residuals, synchronisation offsets with their uncertainty, 3D reconstruction residuals, the 90 cm
separation-test tables beside the commercial reference systems, the joint-angle curves, and the provenance
(kinesync, Python and library versions, hashes of the configuration).
"""

from __future__ import annotations

import html
import platform
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata

import numpy as np
import pandas as pd

from kinesync import __version__

__all__ = [
    "Section",
    "calibration_table",
    "df_to_html",
    "points3d_table",
    "render_report",
    "software_versions",
    "sync_table",
]

_PACKAGES = ("numpy", "scipy", "pandas", "pyarrow", "opencv-python-headless", "matplotlib", "snakemake")


@dataclass
class Section:
    """One section of the report: a title, paragraphs, tables (HTML) and figures (base64 PNG)."""

    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[tuple[str, str]] = field(default_factory=list)  # (caption, html)
    figures: list[tuple[str, str]] = field(default_factory=list)  # (caption, base64 png)


def software_versions() -> dict[str, str]:
    """Versions of Python, kinesync and the libraries it computes with."""
    out = {"python": platform.python_version(), "kinesync": __version__}
    for pkg in _PACKAGES:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def df_to_html(df: pd.DataFrame, /, *, float_format: str = "{:.2f}", index: bool = False) -> str:
    """A plain HTML table (escaped) with fixed float formatting."""
    cols = list(df.columns)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in ([df.index.name or ""] if index else []) + cols)
    rows = []
    for idx, row in df.iterrows():
        cells = [idx] if index else []
        cells += [row[c] for c in cols]
        tds = []
        for v in cells:
            if isinstance(v, (float, np.floating)):
                text = "–" if not np.isfinite(v) else float_format.format(v)
                tds.append(f'<td class="num">{text}</td>')
            elif isinstance(v, (int, np.integer)) and not isinstance(v, bool):
                tds.append(f'<td class="num">{int(v)}</td>')
            else:
                tds.append(f"<td>{html.escape(str(v))}</td>")
        rows.append("<tr>" + "".join(tds) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def calibration_table(calibrations: Mapping[str, Mapping], /) -> pd.DataFrame:
    """One row per camera: points, lens model (radial k1, k2 or none), RMS and worst reprojection residual
    (px), condition, LOO 3D error."""
    rows = []
    for cam, doc in calibrations.items():
        res = [p["residual_px"] for p in doc.get("points", [])]
        dist = doc.get("distortion") or {}
        rows.append(
            {
                "camera": cam,
                "control points": int(doc["n_points"]),
                "lens distortion": (
                    f"k1 {dist['k1']:.4f}" + (f", k2 {dist['k2']:.4f}" if dist.get("k2") else "")
                    if dist
                    else "none"
                ),
                "RMS residual (px)": float(doc["rms_px"]),
                "max residual (px)": float(max(res)) if res else float("nan"),
                "condition number": float(doc["condition_number"]),
                "leave-one-out RMS (mm)": float(doc["loo_rms_mm"]),
                "leave-one-out max (mm)": float(doc["loo_max_mm"]),
            }
        )
    return pd.DataFrame(rows)


def sync_table(syncs: Mapping[str, Mapping], /, *, fps: Mapping[str, float]) -> pd.DataFrame:
    """One row per trial x camera: estimated offset (s and frames) and its 1-SD uncertainty (ms, frames)."""
    rows = []
    for trial, doc in syncs.items():
        for cam, off in doc["offsets_s"].items():
            unc = doc["uncertainty_s"].get(cam)
            unc = float("nan") if unc is None else float(unc)
            rows.append(
                {
                    "trial": trial,
                    "camera": cam,
                    "method": doc.get("method", ""),
                    "offset (s)": float(off),
                    "offset (frames)": float(off) * float(fps[cam]),
                    "uncertainty (ms)": unc * 1e3,
                    "uncertainty (frames)": unc * float(fps[cam]),
                    "label swaps": ", ".join("-".join(p) for p in doc.get("swapped", {}).get(cam, []))
                    or "none",
                }
            )
    return pd.DataFrame(rows)


def points3d_table(points: Mapping[str, pd.DataFrame], /) -> pd.DataFrame:
    """One row per trial x marker: frames reconstructed, median and 95th percentile reprojection residual."""
    rows = []
    for trial, df in points.items():
        for marker, g in df.groupby("marker", sort=False):
            r = g["residual_px"].to_numpy()
            rows.append(
                {
                    "trial": trial,
                    "marker": marker,
                    "frames": int(len(g)),
                    "median residual (px)": float(np.median(r)),
                    "95th pct residual (px)": float(np.percentile(r, 95)),
                    "cameras (median)": float(np.median(g["n_cameras"])),
                }
            )
    return pd.DataFrame(rows)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.7em;margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.8em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em}th{background:#f2f2f2;text-align:left}
td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption,.caption{color:#555;font-size:.9em}
code{background:#f5f5f5;padding:0 .2em}
"""


def render_report(
    title: str, sections: Sequence[Section], /, *, provenance: Mapping[str, object] | None = None
) -> str:
    """The whole report as one HTML document (UTF-8, no external resources).

    Parameters
    ----------
    title : str
        Page title and heading.
    sections : sequence of Section
        In order.
    provenance : mapping, optional
        Extra provenance lines (e.g. config hashes); software versions are always added.

    Returns
    -------
    str
        The HTML text; deterministic for the same inputs and software.
    """
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    toc = "".join(f'<li><a href="#s{i}">{html.escape(s.title)}</a></li>' for i, s in enumerate(sections))
    parts.append(f"<nav><ol>{toc}</ol></nav>")
    for i, s in enumerate(sections):
        parts.append(f'<section id="s{i}"><h2>{html.escape(s.title)}</h2>')
        parts += [f"<p>{p}</p>" for p in s.paragraphs]
        for caption, table in s.tables:
            parts.append(f'<p class="caption">{html.escape(caption)}</p>{table}')
        for caption, png in s.figures:
            parts.append(
                f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{png}">'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>"
            )
        parts.append("</section>")
    prov = {**software_versions(), **(provenance or {})}
    rows = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in prov.items()
    )
    parts.append(f'<section id="provenance"><h2>Provenance</h2><table><tbody>{rows}</tbody></table>')
    parts.append(
        f'<p class="caption">Generated by kinesync {__version__} on Python {sys.version.split()[0]}.</p>'
    )
    parts.append("</section></body></html>")
    return "\n".join(parts) + "\n"


def _png(data: bytes) -> str:
    import base64

    return base64.b64encode(data).decode("ascii")


def study_report(
    name: str,
    /,
    *,
    calibrations: Mapping[str, Mapping],
    syncs: Mapping[str, Mapping],
    fps: Mapping[str, float],
    points: Mapping[str, pd.DataFrame],
    tracks_summary: pd.DataFrame | None = None,
    accuracy_stats: pd.DataFrame | None = None,
    accuracy_figures: Sequence[tuple[str, bytes]] = (),
    kinematics_summaries: Mapping[str, pd.DataFrame] | None = None,
    kinematics_figures: Sequence[tuple[str, bytes]] = (),
    provenance: Mapping[str, object] | None = None,
    file_provenance: Mapping[str, Mapping] | None = None,
    interlaced: Mapping[str, str] | None = None,
) -> str:
    """The HTML report of one study from the workflow's outputs.

    Parameters
    ----------
    name : str
        Study name.
    calibrations : mapping camera -> dict
        Contents of ``calibration/<camera>.json``.
    syncs : mapping trial -> dict
        Contents of ``sync/<trial>.json``.
    fps : mapping camera -> float
        Image rates in Hz (twice the frame rate for an interlaced camera, whose fields are the images).
    points : mapping trial -> DataFrame
        3D tables.
    tracks_summary : DataFrame, optional
        ``summary/tracks2d.parquet``.
    accuracy_stats : DataFrame, optional
        ``accuracy/separation.parquet`` (absent for a study without rod trials).
    accuracy_figures, kinematics_figures : sequence of (caption, PNG bytes)
        Figures to embed.
    kinematics_summaries : mapping trial -> DataFrame, optional
        Mean/SD curves per trial (``kinesync.kinematics.cycle_summary``), summarised as peak values.
    provenance : mapping, optional
        Extra provenance rows.
    file_provenance : mapping of file name to dict, optional
        The provenance record each input file carries (``kinesync.io.provenance``), listed in a table.
    interlaced : mapping camera -> str, optional
        The field order of each interlaced camera (said in the synchronisation section).

    Returns
    -------
    str
        The HTML document.
    """
    from kinesync import accuracy

    sections = []
    cal = Section("Calibration (11-parameter DLT)")
    cal.paragraphs.append(
        "Reprojection residuals of the control points and the leave-one-out 3D error (each point left out of "
        "every camera's calibration, then reconstructed from all cameras)."
    )
    cal.tables.append(
        ("Calibration per camera", df_to_html(calibration_table(calibrations), float_format="{:.3f}"))
    )
    sections.append(cal)

    if tracks_summary is not None and len(tracks_summary):
        dig = Section("Digitisation")
        worst = tracks_summary.sort_values("found_fraction").head(12)
        dig.paragraphs.append(
            f"{len(tracks_summary)} marker tracks; lowest found fraction "
            f"{tracks_summary['found_fraction'].min():.3f}, longest gap "
            f"{int(tracks_summary['longest_gap_frames'].max())} frames."
        )
        dig.tables.append(("Tracks with the fewest frames found", df_to_html(worst, float_format="{:.3f}")))
        sections.append(dig)

    syn = Section("Synchronisation")
    syn.paragraphs.append(
        "Clock offset t0(camera) − t0(reference) of every non-reference camera, estimated per trial, "
        "with its 1-SD uncertainty."
    )
    if interlaced:
        syn.paragraphs.append(
            "Interlaced: "
            + ", ".join(f"{cam} ({order}, fields at {fps[cam]:g} Hz)" for cam, order in interlaced.items())
            + ". Their fields are digitised as images, so their offsets are counted in fields."
        )
    syn.tables.append(("Estimated offsets", df_to_html(sync_table(syncs, fps=fps), float_format="{:.4f}")))
    sections.append(syn)

    rec = Section("3D reconstruction")
    rec.tables.append(("Reprojection residual per trial and marker", df_to_html(points3d_table(points))))
    sections.append(rec)

    if accuracy_stats is not None and len(accuracy_stats):
        acc = Section("Accuracy: the 90 cm separation test")
        gain = accuracy.sync_gain(accuracy_stats)
        lines = ", ".join(
            f"{r.orientation} {r.unsync_mean_abs_error_mm:.2f} → {r.sync_mean_abs_error_mm:.2f} mm"
            for r in gain.itertuples()
        )
        acc.paragraphs.append(
            "Distance between the rod's two markers against its true length, for synchronised (sub-frame "
            "offset) and unsynchronised (nearest whole frame) x filtered and unfiltered reconstruction. "
            f"Mean absolute error, unsynchronised → synchronised (filtered): {lines}."
        )
        acc.tables.append(("Table 1 layout", accuracy.table_html(accuracy.separation_table(accuracy_stats))))
        acc.tables.append(
            (
                "Beside commercial systems (Table 2)",
                accuracy.table_html(accuracy.comparison_table(accuracy_stats)),
            )
        )
        acc.tables.append(("Gain of synchronisation", accuracy.table_html(gain)))
        acc.figures += [(c, _png(b)) for c, b in accuracy_figures]
        sections.append(acc)

    if kinematics_summaries:
        kin = Section("Gait kinematics")
        rows = []
        for trial, summ in kinematics_summaries.items():
            row = {"trial": trial}
            for joint in ("hip", "knee", "ankle"):
                col = f"{joint}_mean_deg"
                if col in summ:
                    row[f"{joint} max (deg)"] = float(summ[col].max())
                    row[f"{joint} min (deg)"] = float(summ[col].min())
            rows.append(row)
        kin.paragraphs.append(
            "Sagittal-plane angles (flexion positive, ankle dorsiflexion positive), strides normalised "
            "from heel strike to heel strike."
        )
        kin.tables.append(("Range of the mean curves", df_to_html(pd.DataFrame(rows))))
        kin.figures += [(c, _png(b)) for c, b in kinematics_figures]
        sections.append(kin)

    if file_provenance:
        prov = Section("Provenance of the results")
        prov.paragraphs.append(
            "Every table and document records the kinesync version that wrote it, the SHA-256 of the "
            "configuration section it used and of each of its input files (first 16 hex digits)."
        )
        rows = [
            {
                "file": f,
                "kinesync": rec.get("kinesync_version", "?"),
                "config sha256": rec.get("config_sha256", "?"),
                "inputs": ", ".join(f"{k}={v}" for k, v in sorted((rec.get("inputs_sha256") or {}).items())),
            }
            for f, rec in file_provenance.items()
        ]
        prov.tables.append(("Provenance per file", df_to_html(pd.DataFrame(rows))))
        sections.append(prov)
    return render_report(f"kinesync report: study {name}", sections, provenance=provenance)
