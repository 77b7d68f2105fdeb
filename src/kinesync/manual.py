"""Manual digitisation: 2D tracks digitised by hand, used in place of automatic digitisation.

A file ``digitised/<trial>/<camera>.csv`` in the study folder replaces the automatic digitisation of that
gait or rod trial and camera (the calibration trial always uses its clicks). :func:`read_digitised` turns
it into the 2D tracks table of ``docs/design.md`` (``frame, time_s, marker, u_px, v_px, quality, area_px,
pair_midpoint``; ``time_s = frame / fps`` in the camera's clock, ``quality`` 1.0, ``area_px`` NaN,
``pair_midpoint`` False; rows sorted by marker in
study order, then frame; no row where a marker was not digitised). Two layouts are accepted, told apart by
the header:

1. **DLTdv xypts** (what DLTdv8 exports as ``*xypts.csv``): columns ``<marker>_cam<k>_X``,
   ``<marker>_cam<k>_Y`` for every marker and camera (``k`` is 1-based; ``_cam_<k>_x`` is read too), one
   row per frame (data row i = frame i, the first frame of the video being DLTdv's frame 1), ``NaN`` (or an
   empty cell) where not digitised. A file may hold several cameras: the columns of camera number
   ``camera_index`` are used, which the workflow sets to the camera's 1-based position in ``study.yaml``
   ``cameras`` (a file with a single camera is used whatever its number).
2. **Tidy**: columns ``frame, marker, u, v`` (any order), one row per digitised frame x marker, in
   kinesync's own pixel convention (OpenCV: u right, v down, centre of the top-left pixel at (0, 0)).

DLTdv's pixel coordinates, and what they were checked against
-------------------------------------------------------------
DLTdv is a MATLAB program (T. Hedrick, github.com/tlhedrick/dltdv). MATLAB's ``image`` puts the centres of
the pixels at the integers 1..W and 1..H, so in both conventions below ``u = x - 1``. The vertical axis
depends on the version:

- ``origin="top-left"`` (DLTdv8, the default): DLTdv8 shows the frame as decoded (its reader
  ``DLTdv8a_internal/mediaRead2.m`` does no flip) and its click-to-centroid code indexes the image as
  ``imdat(y, x)`` (``DLTdv8a_internal/click2centroid.m``), so y counts rows from the top, 1-based:
  ``v = y - 1``. B. Jackson's DeepLabCut <-> DLTdv converters say the same
  (backyardbiomech/DLCconverterDLT, ``dlc2dlt.py``: "origin is lower left in Argus and DLTdv 1-7, upper left
  in openCV, DLC, DLTdv8"; flip "necessary for Argus and DLTdv versions 1-7, set to False for DLTdv8").
- ``origin="bottom-left"`` (DLTdv5-7 and files made for them): their readers flip every frame
  (``mov.cdata = flipud(mov.cdata(:,:,1))``) and show it with y up, so the bottom row is y = 1 and the top
  row y = H: ``v = H - y``. This needs the image height H (from the video, or ``image_size`` in
  ``study.yaml`` when the video is absent). DLTdv8's converter of such old coefficients
  (``DLTdv8a_internal/dlt_invert.m``, "image origin in the lower left") flips with ``Vo - height``, i.e.
  ``y' = H - y``, one pixel short of the exact flip ``H + 1 - y`` of the displayed image used here. Argus
  (Python) also counts y from the bottom, but whether its x is 0- or 1-based was not checked: for Argus
  files convert to the tidy layout.

Both conversions are exact inverses (:func:`dltdv_to_opencv`, :func:`opencv_to_dltdv`); a half-pixel slip
is a 4-5 mm error at 320x240, which the tests would see.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from kinesync.errors import StudyError, TrackError

__all__ = [
    "DIGITISED_DIR",
    "ORIGINS",
    "digitised_path",
    "dltdv_to_opencv",
    "find_digitised",
    "opencv_to_dltdv",
    "read_digitised",
    "write_dltdv_xypts",
]

Origin = Literal["top-left", "bottom-left"]

#: Folder of the study holding the manually digitised tracks, ``digitised/<trial>/<camera>.csv``.
DIGITISED_DIR = "digitised"
#: DLTdv vertical conventions: DLTdv8 (rows from the top) and DLTdv 1-7 (rows from the bottom).
ORIGINS: tuple[str, ...] = ("top-left", "bottom-left")

#: Columns of the 2D tracks table (docs/design.md), of manual and automatic digitisation alike.
TRACK_COLUMNS = ["frame", "time_s", "marker", "u_px", "v_px", "quality", "area_px", "pair_midpoint"]
TIDY_COLUMNS = ("frame", "marker", "u", "v")
_DLTDV_COLUMN = re.compile(r"^(?P<marker>.+?)_cam_?(?P<cam>[0-9]+)_(?P<axis>[XYxy])$")
_MISSING = {"", "nan", "na"}


def digitised_path(root: str | Path, trial: str, camera: str) -> Path:
    """Where the manual tracks of `trial` x `camera` would be: ``<root>/digitised/<trial>/<camera>.csv``."""
    return Path(root) / DIGITISED_DIR / trial / f"{camera}.csv"


def find_digitised(root: str | Path, trial: str, camera: str) -> Path | None:
    """The manual tracks file of `trial` x `camera` if it exists (resolved, checked inside `root`), else None.

    Raises
    ------
    StudyError
        If the file is a symlink that leads outside the study folder.
    """
    p = digitised_path(root, trial, camera)
    if not p.is_file():
        return None
    root_resolved = Path(root).resolve()
    target = p.resolve()
    if not target.is_relative_to(root_resolved):
        raise StudyError(f"{root}: manual tracks '{p}' lead outside the study folder (to {target})")
    return target


def _check_origin(origin: str, height_px: float | None, source: str) -> None:
    if origin not in ORIGINS:
        raise StudyError(f"{source}: DLTdv origin {origin!r} is not one of {ORIGINS}")
    if origin == "bottom-left" and height_px is None:
        raise StudyError(
            f"{source}: DLTdv coordinates with a bottom-left origin need the image height; add the video, "
            "or image_size: {camera: [width, height]} (px) to study.yaml"
        )


def dltdv_to_opencv(
    x: np.ndarray, y: np.ndarray, *, origin: Origin = "top-left", height_px: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """DLTdv pixel coordinates to kinesync's (OpenCV's) convention.

    Parameters
    ----------
    x, y : ndarray
        DLTdv coordinates, px (MATLAB: pixel centres at 1..W, 1..H); any shape, NaN passes through.
    origin : {"top-left", "bottom-left"}
        ``"top-left"``: DLTdv8, y counts rows from the top; ``"bottom-left"``: DLTdv 1-7, y counts rows from
        the bottom (see the module docstring).
    height_px : float, optional
        Image height, px; required for ``"bottom-left"``.

    Returns
    -------
    u, v : ndarray
        px, u right, v down, centre of the top-left pixel at (0, 0): ``u = x - 1`` and ``v = y - 1``
        (top-left) or ``v = height_px - y`` (bottom-left).
    """
    _check_origin(origin, height_px, "<array>")
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    v = y - 1.0 if origin == "top-left" else float(height_px) - y  # type: ignore[arg-type]
    return x - 1.0, v


def opencv_to_dltdv(
    u: np.ndarray, v: np.ndarray, *, origin: Origin = "top-left", height_px: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`dltdv_to_opencv`: kinesync pixels (px) to DLTdv's ``x, y`` (px)."""
    _check_origin(origin, height_px, "<array>")
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    y = v + 1.0 if origin == "top-left" else float(height_px) - v  # type: ignore[arg-type]
    return u + 1.0, y


def _read_cells(path: Path) -> pd.DataFrame:
    try:
        table = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except FileNotFoundError:
        raise TrackError(f"{path}: file not found (manual tracks)") from None
    except pd.errors.EmptyDataError:
        raise TrackError(f"{path}: empty file; expected a DLTdv xypts header or frame,marker,u,v") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise TrackError(f"{path}: not a readable CSV file: {exc}") from None
    table.columns = [str(c).strip() for c in table.columns]
    return table


def _numeric(table: pd.DataFrame, columns: Sequence[str], path: Path) -> np.ndarray:
    """Cells of `columns` as floats (T, K); NaN for empty/NaN cells; TrackError naming line and column."""
    out = np.empty((len(table), len(columns)))
    for j, col in enumerate(columns):
        cells = table[col].astype(str).str.strip()
        missing = cells.str.lower().isin(_MISSING).to_numpy()
        values = pd.to_numeric(cells.where(~missing, "nan"), errors="coerce").to_numpy(dtype=float)
        bad = ~missing & ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            raise TrackError(f"{path} line {i + 2}: column {col}: {cells.iloc[i]!r} is not a finite number")
        out[:, j] = values
    return out


def _check_markers(found: Sequence[str], markers: Sequence[str], path: Path) -> None:
    unknown = [m for m in dict.fromkeys(found) if m not in markers]
    if unknown:
        raise TrackError(f"{path}: unknown marker name(s) {unknown}; the study's markers are {list(markers)}")


def _dltdv_tracks(
    table: pd.DataFrame,
    path: Path,
    *,
    markers: Sequence[str],
    camera_index: int,
    origin: Origin,
    height_px: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    columns = list(table.columns)
    parsed: dict[tuple[str, int, str], str] = {}
    for col in columns:
        m = _DLTDV_COLUMN.match(col)
        if m is None:
            raise TrackError(
                f"{path} line 1: column {col!r} is not <marker>_cam<k>_X or <marker>_cam<k>_Y (DLTdv xypts)"
            )
        key = (m["marker"], int(m["cam"]), m["axis"].upper())
        if key in parsed:
            raise TrackError(f"{path} line 1: column {col!r} appears twice")
        parsed[key] = col
    found = [k[0] for k in parsed]
    _check_markers(found, markers, path)
    missing = [m for m in markers if m not in found]
    if missing:
        raise TrackError(
            f"{path}: no columns for marker(s) {missing}; the study's markers are {list(markers)} "
            "(give every marker, NaN where not digitised)"
        )
    cams = sorted({k[1] for k in parsed})
    expected = 2 * len(markers) * len(cams)
    if len(columns) != expected or any((m, c, a) not in parsed for m in markers for c in cams for a in "XY"):
        raise TrackError(
            f"{path} line 1: {len(columns)} columns, expected {expected} = 2 (X, Y) x {len(markers)} "
            f"marker(s) x {len(cams)} camera(s) {cams}; every marker needs an X and a Y column per camera"
        )
    if len(cams) == 1:
        cam = cams[0]
    elif camera_index in cams:
        cam = camera_index
    else:
        raise TrackError(
            f"{path}: holds cameras {cams} but this camera is number {camera_index} in study.yaml cameras"
        )
    if origin == "bottom-left":
        _check_origin(origin, height_px, str(path))
    xs = _numeric(table, [parsed[(m, cam, "X")] for m in markers], path)  # (T, M)
    ys = _numeric(table, [parsed[(m, cam, "Y")] for m in markers], path)
    half = np.isnan(xs) != np.isnan(ys)
    if half.any():
        i, j = np.argwhere(half)[0]
        raise TrackError(f"{path} line {i + 2}: marker '{markers[j]}' has only one of X and Y")
    u, v = dltdv_to_opencv(xs, ys, origin=origin, height_px=height_px)
    t_idx, m_idx = np.nonzero(np.isfinite(u))
    return t_idx.astype(np.int64), m_idx, u[t_idx, m_idx], v[t_idx, m_idx]


def _tidy_tracks(
    table: pd.DataFrame, path: Path, *, markers: Sequence[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    frames = _numeric(table, ["frame"], path)[:, 0]
    bad = ~np.isfinite(frames) | (frames != np.round(frames))
    if bad.any():
        i = int(np.argmax(bad))
        raise TrackError(f"{path} line {i + 2}: frame {table['frame'].iloc[i]!r} is not a whole number")
    if (frames < 0).any():
        i = int(np.argmax(frames < 0))
        raise TrackError(f"{path} line {i + 2}: frame {int(frames[i])} is negative (frames count from 0)")
    names = table["marker"].astype(str).str.strip()
    _check_markers(list(names), markers, path)
    uv = _numeric(table, ["u", "v"], path)
    half = np.isnan(uv[:, 0]) != np.isnan(uv[:, 1])
    if half.any():
        i = int(np.argmax(half))
        raise TrackError(f"{path} line {i + 2}: marker '{names.iloc[i]}' has only one of u and v")
    dup = pd.DataFrame({"frame": frames, "marker": names}).duplicated().to_numpy()
    if dup.any():
        i = int(np.argmax(dup))
        raise TrackError(
            f"{path} line {i + 2}: frame {int(frames[i])}, marker '{names.iloc[i]}' is listed twice"
        )
    keep = np.isfinite(uv[:, 0])
    index = {m: k for k, m in enumerate(markers)}
    m_idx = names.map(index).to_numpy(dtype=np.int64)
    return frames[keep].astype(np.int64), m_idx[keep], uv[keep, 0], uv[keep, 1]


def read_digitised(
    path: str | Path,
    *,
    markers: Sequence[str],
    fps: float,
    camera_index: int = 1,
    origin: Origin = "top-left",
    height_px: float | None = None,
) -> pd.DataFrame:
    """Read a manually digitised tracks file (DLTdv xypts or tidy layout) as a 2D tracks table.

    Parameters
    ----------
    path : str or Path
        The CSV file; its layout is detected from the header (module docstring).
    markers : sequence of str
        The trial's markers in study order; the file must name these only (a DLTdv file: all of them).
    fps : float
        The camera's frame rate, Hz (``time_s = frame / fps``).
    camera_index : int
        1-based number of this camera in a DLTdv file holding several cameras (position in ``study.yaml``
        ``cameras``); ignored for a single-camera file and the tidy layout.
    origin : {"top-left", "bottom-left"}
        DLTdv's vertical convention: DLTdv8 (top-left) or DLTdv 1-7 (bottom-left); tidy files are always
        in kinesync's convention.
    height_px : float, optional
        Image height, px; needed for a DLTdv file with ``origin="bottom-left"``.

    Returns
    -------
    DataFrame
        ``frame`` int64, ``time_s`` s (camera clock), ``marker``, ``u_px``, ``v_px`` px (OpenCV convention),
        ``quality`` 1.0, ``area_px`` NaN, ``pair_midpoint`` False; sorted by (marker in study order, frame);
        only digitised points.

    Raises
    ------
    TrackError
        Naming the file (and line) for a header that is neither layout, a DLTdv column set that is not
        2 x markers x cameras or names other markers, an unknown marker, a non-numeric cell, a point with
        only one coordinate, a duplicate frame x marker or a negative frame (tidy), or no point at all.
    StudyError
        For a bottom-left DLTdv file without `height_px`.
    """
    path = Path(path)
    markers = list(markers)
    if origin not in ORIGINS:
        raise StudyError(f"{path}: DLTdv origin {origin!r} is not one of {ORIGINS}")
    table = _read_cells(path)
    if set(table.columns) == set(TIDY_COLUMNS) and len(table.columns) == len(TIDY_COLUMNS):
        frames, m_idx, u, v = _tidy_tracks(table, path, markers=markers)
    elif table.columns.size and any(_DLTDV_COLUMN.match(c) for c in table.columns):
        frames, m_idx, u, v = _dltdv_tracks(
            table, path, markers=markers, camera_index=camera_index, origin=origin, height_px=height_px
        )
    else:
        raise TrackError(
            f"{path} line 1: header {','.join(table.columns)!r} is neither DLTdv xypts "
            "(<marker>_cam<k>_X,<marker>_cam<k>_Y,...) nor frame,marker,u,v"
        )
    if frames.size == 0:
        raise TrackError(f"{path}: no digitised point (every cell is NaN or the file has no rows)")
    order = np.lexsort((frames, m_idx))
    frames, m_idx, u, v = frames[order], m_idx[order], u[order], v[order]
    return pd.DataFrame(
        {
            "frame": frames.astype(np.int64),
            "time_s": frames / float(fps),
            "marker": np.asarray(markers, dtype=object)[m_idx],
            "u_px": u.astype(float),
            "v_px": v.astype(float),
            "quality": np.ones(frames.size),
            "area_px": np.full(frames.size, np.nan),
            "pair_midpoint": np.zeros(frames.size, bool),
        },
        columns=TRACK_COLUMNS,
    )


def write_dltdv_xypts(
    tracks_by_camera: Mapping[str, pd.DataFrame],
    path: str | Path,
    *,
    height_px: float | None = None,
    origin: Origin = "top-left",
    markers: Sequence[str] | None = None,
    n_frames: int | None = None,
) -> None:
    """Write 2D tracks of one or more cameras as a DLTdv xypts CSV (atomic).

    Parameters
    ----------
    tracks_by_camera : mapping of str to DataFrame
        Tracks tables (``frame, marker, u_px, v_px``, OpenCV convention); the mapping's order numbers the
        cameras ``cam1``, ``cam2``, ...
    path : str or Path
        Output CSV.
    height_px : float, optional
        Image height, px; needed for ``origin="bottom-left"``.
    origin : {"top-left", "bottom-left"}
        DLTdv8 (top-left) or DLTdv 1-7 (bottom-left) coordinates.
    markers : sequence of str, optional
        Marker (point) order; default: as they first appear in the tables.
    n_frames : int, optional
        Number of rows (frames 0..n_frames-1); default: last frame + 1.

    Notes
    -----
    Columns are ``<marker>_cam<k>_X, <marker>_cam<k>_Y`` for every marker, then every camera (DLTdv's
    order), one row per frame, ``NaN`` where a marker has no row.
    """
    from kinesync.io import atomic_path

    _check_origin(origin, height_px, str(path))
    tables = list(tracks_by_camera.values())
    if markers is None:
        markers = list(dict.fromkeys(m for t in tables for m in t["marker"]))
    if n_frames is None:
        n_frames = 1 + max((int(t["frame"].max()) for t in tables if len(t)), default=-1)
    data: dict[str, np.ndarray] = {}
    grids = []
    for t in tables:
        x = np.full((n_frames, len(markers)), np.nan)
        y = np.full((n_frames, len(markers)), np.nan)
        index = {m: j for j, m in enumerate(markers)}
        sel = t[t["marker"].isin(index) & (t["frame"] < n_frames)]
        rows, cols = sel["frame"].to_numpy(dtype=np.int64), sel["marker"].map(index).to_numpy(dtype=np.int64)
        xd, yd = opencv_to_dltdv(
            sel["u_px"].to_numpy(), sel["v_px"].to_numpy(), origin=origin, height_px=height_px
        )
        x[rows, cols], y[rows, cols] = xd, yd
        grids.append((x, y))
    for j, m in enumerate(markers):
        for k, (x, y) in enumerate(grids, start=1):
            data[f"{m}_cam{k}_X"] = x[:, j]
            data[f"{m}_cam{k}_Y"] = y[:, j]
    with atomic_path(path) as tmp:
        pd.DataFrame(data).to_csv(tmp, index=False, na_rep="NaN", float_format="%.6f")
