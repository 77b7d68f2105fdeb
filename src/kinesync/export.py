"""Exports for other tools: C3D (Visual3D, Vicon Nexus, Mokka), OpenSim TRC, DLT CSV (Argus, DLTdv).

Conventions of every export
---------------------------
* **Lab frame kept as is**: X walking direction, Y up, Z lateral (right-handed, +Z is the walker's right);
  mm. OpenSim's ground frame is also Y up (X forward), so a TRC loads upright without rotation. Vicon and
  Visual3D usually work Z up: the C3D says so in the standard ``POINT:X_SCREEN = "+X"`` and
  ``POINT:Y_SCREEN = "+Y"`` parameters (viewers such as Mokka show Y up), and a Visual3D user sets the lab
  axes once (or maps (X, Y, Z) to (X, -Z, Y), +90 deg about X) if a Z-up model is wanted. Nothing is
  rotated here, so the numbers in every export equal the ``points3d`` table.
* **Frames**: the reference camera's frames from the first to the last reconstructed one (any marker), at
  the reference camera's frame rate; a marker missing in a frame is invalid there (C3D: NaN with residual
  -1; TRC: blank cells). Frame numbers in both files are 1-based (C3D and Vicon convention): file frame
  ``n`` is reference frame ``n - 1`` of the ``points3d`` table, at ``time_s = (n - 1) / fps`` on the
  reference clock (the TRC ``Time`` column holds that time; the C3D header's first frame is set to it).
* **C3D residuals** (4th word of each point): the C3D rule is residual >= 0 valid, -1 invalid. kinesync
  stores the *reprojection residual in px* (RMS over the cameras used, ``residual_px``) — not mm, because
  a DLT residual is measured in the images; the C3D format packs it into 8 bits in steps of
  ``|POINT:SCALE|``, so the writer sets ``POINT:SCALE = -residual_resolution_px`` (default -0.01: float
  data, residual steps of 0.01 px) and rounds to the nearest step; larger residuals than
  ``255 * residual_resolution_px`` (2.55 px by default) are clipped to it (the point stays valid). The
  choice is recorded in ``POINT:DESCRIPTIONS`` and ``MANUFACTURER``.
* **DLT CSV** (:func:`write_dlt_csv`): the layout Argus writes (``*-dlt-coefficients.csv``) and Argus and
  DLTdv read: comma separated, no header, 11 rows L1..L11, one column per camera. DLT coefficients depend
  on the pixel convention, and the tools differ (:func:`dlt_for_convention`):

  ``kinesync``  u right, v down, centre of the top-left pixel at (0, 0) (OpenCV; our calibration).
  ``dltdv8``    MATLAB image axes as DLTdv8 uses them: origin top left (DLTdv8 dropped the old
                bottom-left origin; its ``dlt_invert.m`` converts old coefficients), pixel centres
                at 1, 2, ... as MATLAB's ``image`` places them, so ``(u + 1, v + 1)``.
  ``argus``     y up from the image bottom, as Argus expects: ``(u, H - v)`` with H the image
                height in px (the flip of Hedrick's ``dlt_invert.m`` and of DLCconverterDLT's
                ``-flipy``). DLTdv 1-7 use the same bottom-left origin but MATLAB's 1-based x, i.e.
                ``(u + 1, H - v)`` — not written here; :mod:`kinesync.manual` reads their xypts files.

  A pixel-coordinate change ``u' = a u + b``, ``v' = c v + d`` is exact on DLT coefficients (rows 1 and 2
  of the projection matrix mix with row 3), so the converted file projects every 3D point to the same
  image position in the other tool's coordinates.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from kinesync import __version__
from kinesync.errors import KinesyncError
from kinesync.io import atomic_path

__all__ = [
    "PIXEL_CONVENTIONS",
    "ExportError",
    "PointArrays",
    "TrcData",
    "dlt_for_convention",
    "points_to_arrays",
    "read_dlt_csv",
    "read_trc",
    "transform_dlt_pixels",
    "write_c3d",
    "write_dlt_csv",
    "write_trc",
]

#: Pixel conventions :func:`dlt_for_convention` converts our DLT coefficients to.
PIXEL_CONVENTIONS = ("kinesync", "dltdv8", "argus")

_POINT_COLUMNS = ("frame", "time_s", "marker", "x_mm", "y_mm", "z_mm", "residual_px")


class ExportError(KinesyncError):
    """A table cannot be exported, or an exported file cannot be read back."""


# ----------------------------------------------------------------------------------------------------------
# 3D table -> arrays


@dataclass
class PointArrays:
    """A 3D table as dense arrays over consecutive reference frames.

    Attributes
    ----------
    frames : ndarray of int, shape (F,)
        Reference frames (0-based) from the first to the last reconstructed frame, consecutive.
    time_s : ndarray, shape (F,)
        Reference-clock time of each frame in s (``time_s`` of the table; ``first + k / rate_hz`` for frames
        where no marker was reconstructed).
    xyz_mm : ndarray, shape (F, M, 3)
        Lab coordinates in mm, markers in the order given; NaN where missing.
    residual_px : ndarray, shape (F, M)
        Reprojection residual in px; NaN where missing (a row with coordinates but a NaN residual gets 0,
        so that the point stays valid in C3D).
    markers : list of str
        The M marker names.
    """

    frames: np.ndarray
    time_s: np.ndarray
    xyz_mm: np.ndarray
    residual_px: np.ndarray
    markers: list[str]


def points_to_arrays(
    points: pd.DataFrame, /, *, rate_hz: float, markers: Sequence[str], source: str = "<table>"
) -> PointArrays:
    """Check a 3D table and lay it out as (frames, markers) arrays.

    Parameters
    ----------
    points : DataFrame
        3D table (``frame, time_s, marker, x_mm, y_mm, z_mm, residual_px``; other columns ignored).
    rate_hz : float
        Reference camera frame rate in Hz; ``time_s`` must advance by ``1 / rate_hz`` per frame.
    markers : sequence of str
        Marker names in output order (study order). Markers without any row are exported as missing.
    source : str
        Name of the table in error messages.

    Returns
    -------
    PointArrays

    Raises
    ------
    ExportError
        Missing columns, an empty table, a marker not in `markers`, a duplicated (frame, marker) row,
        non-finite coordinates, or times that do not match `rate_hz`.
    """
    missing = [c for c in _POINT_COLUMNS if c not in points.columns]
    if missing:
        raise ExportError(f"{source}: 3D table lacks column(s) {', '.join(missing)}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ExportError(f"{source}: rate_hz must be a positive number, got {rate_hz!r}")
    markers = [str(m) for m in markers]
    if not markers or len(set(markers)) != len(markers):
        raise ExportError(f"{source}: markers must be a non-empty list of distinct names, got {markers}")
    if points.empty:
        raise ExportError(f"{source}: 3D table is empty (no reconstructed point); nothing to export")
    names = points["marker"].astype(str).to_numpy()
    unknown = sorted(set(names) - set(markers))
    if unknown:
        raise ExportError(f"{source}: marker(s) {unknown} in the 3D table are not in the markers {markers}")
    frame = points["frame"].to_numpy()
    if not np.all(np.isfinite(frame.astype(float))) or np.any(frame != np.round(frame)):
        raise ExportError(f"{source}: column 'frame' must hold whole frame numbers")
    frame = frame.astype(np.int64)
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    if not np.all(np.isfinite(xyz)):
        raise ExportError(
            f"{source}: 3D table has non-finite coordinates (missing points must be absent rows)"
        )
    dup = pd.DataFrame({"frame": frame, "marker": names}).duplicated()
    if dup.any():
        i = int(np.flatnonzero(dup.to_numpy())[0])
        raise ExportError(f"{source}: marker '{names[i]}' appears twice in frame {frame[i]}")

    first, last = int(frame.min()), int(frame.max())
    frames = np.arange(first, last + 1, dtype=np.int64)
    row = frame - first
    col = _index(markers, names)
    out_xyz = np.full((frames.size, len(markers), 3), np.nan)
    out_res = np.full((frames.size, len(markers)), np.nan)
    out_xyz[row, col] = xyz
    res = points["residual_px"].to_numpy(dtype=float)
    out_res[row, col] = np.where(np.isfinite(res), res, 0.0)

    times = points["time_s"].to_numpy(dtype=float)
    t_first = float(np.median(times - (frame - first) / rate_hz))
    time_s = t_first + (frames - first) / rate_hz
    worst = float(np.max(np.abs(times - time_s[row])))
    if worst > 1e-3 / rate_hz:
        raise ExportError(
            f"{source}: time_s does not advance by 1/{rate_hz:g} s per frame (off by up to {worst:.3g} s); "
            "is rate_hz the reference camera's frame rate?"
        )
    time_s[row] = times
    return PointArrays(frames=frames, time_s=time_s, xyz_mm=out_xyz, residual_px=out_res, markers=markers)


def _index(markers: list[str], names: np.ndarray) -> np.ndarray:
    lookup = {m: i for i, m in enumerate(markers)}
    return np.array([lookup[n] for n in names])


# ----------------------------------------------------------------------------------------------------------
# C3D


def write_c3d(
    points: pd.DataFrame,
    path: str | Path,
    *,
    rate_hz: float,
    markers: Sequence[str],
    residual_resolution_px: float = 0.01,
    description: str = "",
    source: str | None = None,
) -> PointArrays:
    """Write a 3D table as a C3D file (float, POINT data only), atomically.

    Parameters
    ----------
    points : DataFrame
        3D table (see :func:`points_to_arrays`).
    path : str or Path
        Output ``.c3d`` file.
    rate_hz : float
        POINT:RATE, the reference camera frame rate in Hz.
    markers : sequence of str
        POINT:LABELS in this order (study order); a marker without rows is written as invalid throughout.
    residual_resolution_px : float
        Step of the stored reprojection residual in px; written as ``POINT:SCALE = -residual_resolution_px``
        (see the module docstring). Residuals are rounded to it and clipped at 255 steps.
    description : str
        Free text added to each marker's POINT:DESCRIPTIONS entry (e.g. the trial name).
    source : str, optional
        Name of the table in error messages (default: the output path).

    Returns
    -------
    PointArrays
        What was written (frames, coordinates in mm, residuals in px before quantisation).

    Raises
    ------
    ExportError
        Bad table (see :func:`points_to_arrays`), or ezc3d fails to write the file.
    """
    import ezc3d

    source = source or str(path)
    if not (0 < residual_resolution_px < 1e3):
        raise ExportError(f"{source}: residual_resolution_px must be positive, got {residual_resolution_px}")
    arr = points_to_arrays(points, rate_hz=rate_hz, markers=markers, source=source)
    n_frames, n_markers = arr.residual_px.shape

    data = np.ones((4, n_markers, n_frames))
    data[:3] = np.transpose(arr.xyz_mm, (2, 1, 0))
    valid = np.isfinite(arr.residual_px).T  # (M, F)
    steps = np.clip(np.round(np.nan_to_num(arr.residual_px.T) / residual_resolution_px), 0, 255)
    # ezc3d truncates residual / |scale| to an integer: pass the middle of the step so it lands on `steps`
    residuals = np.where(valid, (steps + 0.5) * residual_resolution_px, -1.0)

    c3d = ezc3d.c3d()
    point = c3d["parameters"]["POINT"]
    point["RATE"]["value"] = [float(rate_hz)]
    point["LABELS"]["value"] = list(arr.markers)
    point["UNITS"]["value"] = ["mm"]
    point["SCALE"]["value"] = [-float(residual_resolution_px)]
    c3d["data"]["points"] = data
    c3d["data"]["meta_points"] = {
        "residuals": residuals[np.newaxis],
        "camera_masks": np.zeros((7, n_markers, n_frames), dtype=bool),
    }
    c3d["header"]["points"]["first_frame"] = int(arr.frames[0])
    note = (
        f"kinesync 3D, lab frame X walking Y up Z lateral (mm); residual = DLT reprojection RMS in px, "
        f"steps of {residual_resolution_px:g} px"
    )
    if description:
        note = f"{description}; {note}"
    c3d.add_parameter("POINT", "DESCRIPTIONS", [note] * n_markers)
    c3d.add_parameter("POINT", "X_SCREEN", ["+X"])
    c3d.add_parameter("POINT", "Y_SCREEN", ["+Y"])
    c3d.add_parameter("MANUFACTURER", "COMPANY", ["kinesync"])
    c3d.add_parameter("MANUFACTURER", "SOFTWARE", ["kinesync (residual = reprojection px)"])
    c3d.add_parameter("MANUFACTURER", "VERSION_LABEL", [__version__])

    with atomic_path(path) as tmp:
        named = tmp.with_name(tmp.name + ".c3d")  # ezc3d wants the .c3d suffix
        try:
            c3d.write(str(named))
            os.replace(named, tmp)
        except Exception as exc:
            with contextlib.suppress(FileNotFoundError):
                named.unlink()
            if isinstance(exc, KinesyncError):
                raise
            raise ExportError(f"{path}: ezc3d could not write the C3D file: {exc}") from exc
    return arr


# ----------------------------------------------------------------------------------------------------------
# OpenSim TRC


@dataclass
class TrcData:
    """Contents of a TRC marker file.

    Attributes
    ----------
    header : dict
        The third header line keyed by the second (``DataRate``, ``CameraRate``, ``NumFrames``,
        ``NumMarkers``, ``Units``, ``OrigDataRate``, ``OrigDataStartFrame``, ``OrigNumFrames``); numbers as
        float or int, ``Units`` as str.
    markers : list of str
        Marker names (M).
    frame : ndarray of int, shape (F,)
        ``Frame#`` column.
    time_s : ndarray, shape (F,)
        ``Time`` column in s.
    xyz : ndarray, shape (F, M, 3)
        Coordinates in the file's units; NaN for blank cells.
    file_name : str
        Name given on the first line (may be empty).
    """

    header: dict
    markers: list[str]
    frame: np.ndarray
    time_s: np.ndarray
    xyz: np.ndarray
    file_name: str = ""


def _fmt(values: np.ndarray, decimals: int) -> list[str]:
    return ["" if not math.isfinite(v) else f"{v:.{decimals}f}" for v in values]


def write_trc(
    points: pd.DataFrame,
    path: str | Path,
    *,
    rate_hz: float,
    markers: Sequence[str],
    decimals: int = 5,
    source: str | None = None,
) -> PointArrays:
    """Write a 3D table as an OpenSim TRC marker file (tab separated), atomically.

    Parameters
    ----------
    points : DataFrame
        3D table (see :func:`points_to_arrays`).
    path : str or Path
        Output ``.trc`` file.
    rate_hz : float
        DataRate, CameraRate and OrigDataRate in Hz (the reference camera frame rate).
    markers : sequence of str
        Marker column order (study order).
    decimals : int
        Digits after the decimal point of the coordinates in mm (time is written with 6).
    source : str, optional
        Name of the table in error messages (default: the output path).

    Returns
    -------
    PointArrays
        What was written.

    Notes
    -----
    Layout as OpenSim writes it: ``PathFileType 4 (X/Y/Z) <name>``, the header names and values
    (``Units mm``, ``OrigDataStartFrame`` = the first 1-based frame), ``Frame# Time <marker> ...``, the
    ``X1 Y1 Z1 ...`` line, a blank line, then one row per frame; a missing marker is three blank cells.
    ``Frame#`` is the 1-based reference frame, ``Time`` the reference-clock time in s.
    """
    source = source or str(path)
    arr = points_to_arrays(points, rate_hz=rate_hz, markers=markers, source=source)
    for m in arr.markers:
        if any(ch in m for ch in "\t\r\n"):
            raise ExportError(f"{source}: marker name {m!r} contains a tab or line break")
    n_frames, n_markers = arr.residual_px.shape
    rate = f"{rate_hz:g}"
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{Path(path).name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate}\t{rate}\t{n_frames}\t{n_markers}\tmm\t{rate}\t{int(arr.frames[0]) + 1}\t{n_frames}",
        "\t".join(["Frame#", "Time", *[f"{m}\t\t" for m in arr.markers]]).rstrip("\t"),
        "\t".join(["", "", *[f"X{i}\tY{i}\tZ{i}" for i in range(1, n_markers + 1)]]),
        "",
    ]
    flat = arr.xyz_mm.reshape(n_frames, n_markers * 3)
    for k in range(n_frames):
        lines.append(
            "\t".join([str(int(arr.frames[k]) + 1), f"{arr.time_s[k]:.6f}", *_fmt(flat[k], decimals)])
        )
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8", newline="\n")
    return arr


def _number(text: str) -> float | int | str:
    text = text.strip()
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def read_trc(path: str | Path) -> TrcData:
    """Read a TRC marker file (OpenSim, Vicon, Motive, kinesync; with or without the blank 6th line).

    Parameters
    ----------
    path : str or Path
        The ``.trc`` file.

    Returns
    -------
    TrcData

    Raises
    ------
    ExportError
        The file is missing, not a TRC file (first line not ``PathFileType``), its header is incomplete,
        or a data row has a non-number or more columns than the markers (message names file and line).
    """
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise ExportError(f"{path}: file not found") from None
    lines = text.splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise ExportError(f"{path}: not a TRC file (the first line must start with 'PathFileType')")
    first = lines[0].split("\t")
    file_name = first[3].strip() if len(first) > 3 else ""
    keys = [k.strip() for k in lines[1].split("\t") if k.strip()]
    values = [v.strip() for v in lines[2].split("\t") if v.strip()]
    if len(keys) != len(values) or "NumMarkers" not in keys or "DataRate" not in keys:
        raise ExportError(f"{path} line 2-3: header names {keys} do not match the values {values}")
    header = {k: _number(v) for k, v in zip(keys, values, strict=True)}
    names = lines[3].split("\t")
    if len(names) < 2 or names[0].strip() != "Frame#":
        raise ExportError(
            f"{path} line 4: expected 'Frame#<TAB>Time<TAB>marker names', got {lines[3][:60]!r}"
        )
    markers = [n.strip() for n in names[2:] if n.strip()]
    n_markers = len(markers)
    if n_markers != int(header["NumMarkers"]):
        raise ExportError(f"{path} line 4: {n_markers} marker names but NumMarkers is {header['NumMarkers']}")
    frames: list[int] = []
    times: list[float] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        cells = line.rstrip("\r\n").split("\t")
        if len(cells) > 2 + 3 * n_markers and any(c.strip() for c in cells[2 + 3 * n_markers :]):
            raise ExportError(f"{path} line {lineno}: {len(cells) - 2} coordinates for {n_markers} markers")
        try:
            frames.append(int(float(cells[0])))
            times.append(float(cells[1]))
            vals = [float(c) if c.strip() else math.nan for c in cells[2 : 2 + 3 * n_markers]]
        except (ValueError, IndexError):
            raise ExportError(f"{path} line {lineno}: not a row of numbers: {line[:60]!r}") from None
        vals += [math.nan] * (3 * n_markers - len(vals))
        rows.append(vals)
    xyz = np.array(rows, dtype=float).reshape(len(rows), n_markers, 3)
    return TrcData(
        header=header,
        markers=markers,
        frame=np.array(frames, dtype=np.int64),
        time_s=np.array(times, dtype=float),
        xyz=xyz,
        file_name=file_name,
    )


# ----------------------------------------------------------------------------------------------------------
# DLT coefficients


def transform_dlt_pixels(
    coefficients: np.ndarray, /, *, scale: tuple[float, float], offset: tuple[float, float]
) -> np.ndarray:
    """DLT coefficients for pixels ``u' = scale[0] u + offset[0]``, ``v' = scale[1] v + offset[1]``.

    Parameters
    ----------
    coefficients : array_like, shape (11,) or (C, 11)
        L1..L11 in the old pixel coordinates (px).
    scale : (float, float)
        Factors of u and v (non-zero; -1 flips an axis).
    offset : (float, float)
        Shifts in px.

    Returns
    -------
    ndarray, same shape
        L1..L11 that project every 3D point to the transformed pixel of the old projection (exact).
    """
    L = np.asarray(coefficients, dtype=float)
    if L.shape[-1:] != (11,) or L.ndim > 2:
        raise ValueError(f"coefficients must have shape (11,) or (C, 11), got {L.shape}")
    a, c = (float(s) for s in scale)
    b, d = (float(o) for o in offset)
    if a == 0 or c == 0:
        raise ValueError("scale factors must be non-zero")
    out = L.copy()
    den = np.concatenate([L[..., 8:11], np.ones(L.shape[:-1] + (1,))], axis=-1)  # L9 L10 L11 1
    out[..., 0:4] = a * L[..., 0:4] + b * den
    out[..., 4:8] = c * L[..., 4:8] + d * den
    return out


def dlt_for_convention(
    coefficients: np.ndarray,
    /,
    convention: Literal["kinesync", "dltdv8", "argus"],
    *,
    image_height_px: float | None = None,
) -> np.ndarray:
    """Convert our DLT coefficients to another tool's pixel convention (see the module docstring).

    Parameters
    ----------
    coefficients : array_like, shape (11,) or (C, 11)
        L1..L11 in the kinesync convention (u right, v down, top-left pixel centre at (0, 0)).
    convention : {"kinesync", "dltdv8", "argus"}
        ``kinesync``: unchanged; ``dltdv8``: ``(u + 1, v + 1)``; ``argus``:
        ``(u, image_height_px - v)``.
    image_height_px : float, optional
        Image height in px (rows); required for ``argus``.

    Returns
    -------
    ndarray, same shape
    """
    if convention == "kinesync":
        return np.array(coefficients, dtype=float)
    if convention == "dltdv8":
        return transform_dlt_pixels(coefficients, scale=(1.0, 1.0), offset=(1.0, 1.0))
    if convention == "argus":
        if image_height_px is None or not image_height_px > 0:
            raise ValueError("the 'argus' convention needs image_height_px (the image height in px)")
        return transform_dlt_pixels(coefficients, scale=(1.0, -1.0), offset=(0.0, float(image_height_px)))
    raise ValueError(f"unknown pixel convention {convention!r}; use one of {PIXEL_CONVENTIONS}")


def write_dlt_csv(coefficients: np.ndarray, path: str | Path, /) -> None:
    """Write DLT coefficients as Argus / DLTdv read them: 11 rows L1..L11, one column per camera, no header.

    Parameters
    ----------
    coefficients : array_like, shape (11,) or (C, 11)
        L1..L11 of one camera, or of C cameras (columns in this order). Written with 17 significant
        digits, so :func:`read_dlt_csv` returns exactly the same numbers.
    path : str or Path
        Output CSV (comma separated, ``\\n`` line ends).

    Raises
    ------
    ExportError
        Wrong shape or non-finite coefficients.
    """
    L = np.asarray(coefficients, dtype=float)
    if L.ndim == 1:
        L = L[np.newaxis]
    if L.ndim != 2 or L.shape[1] != 11:
        raise ExportError(
            f"{path}: DLT coefficients must have shape (11,) or (C, 11), got {np.shape(coefficients)}"
        )
    if not np.all(np.isfinite(L)):
        raise ExportError(f"{path}: DLT coefficients must be finite")
    text = "".join(",".join(f"{v:.17g}" for v in L[:, i]) + "\n" for i in range(11))
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="\n")


def read_dlt_csv(path: str | Path, /) -> np.ndarray:
    """Read a DLT coefficient CSV (11 rows, one column per camera, no header; Argus, DLTdv, easyWand).

    Parameters
    ----------
    path : str or Path
        The CSV (comma separated; blank lines ignored).

    Returns
    -------
    ndarray, shape (11,) for one column, else (C, 11)
        L1..L11 of each camera (in the pixel convention the file was written in).

    Raises
    ------
    ExportError
        File missing, not 11 rows, rows of different lengths, or a cell that is not a finite number.
    """
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ExportError(f"{path}: file not found") from None
    rows = [(i, line) for i, line in enumerate(text.splitlines(), start=1) if line.strip()]
    if len(rows) != 11:
        raise ExportError(
            f"{path}: a DLT coefficient file has 11 rows (L1..L11, one column per camera), found {len(rows)}"
        )
    values: list[list[float]] = []
    for lineno, line in rows:
        cells = [c.strip() for c in line.split(",")]
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            raise ExportError(f"{path} line {lineno}: not a list of numbers: {line[:60]!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise ExportError(f"{path} line {lineno}: coefficients must be finite")
        if values and len(vals) != len(values[0]):
            raise ExportError(
                f"{path} line {lineno}: {len(vals)} columns, line {rows[0][0]} has {len(values[0])}"
            )
        values.append(vals)
    L = np.array(values, dtype=float).T  # (C, 11)
    return L[0] if L.shape[0] == 1 else L
