"""Writing and reading the tables and documents that flow between workflow rules.

Every writer here is *atomic* (it writes a temporary file in the destination folder and renames it over the
destination only when complete, so a killed job leaves no file that looks finished) and *deterministic*
(fixed Parquet settings, sorted JSON keys, no timestamps), and stores provenance: Parquet files carry a
``kinesync`` key in their schema metadata, JSON documents a ``provenance`` field.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from kinesync import __version__
from kinesync.errors import KinesyncError

__all__ = [
    "atomic_path",
    "config_hash",
    "file_hash",
    "provenance",
    "read_json",
    "read_parquet",
    "read_parquet_metadata",
    "to_jsonable",
    "write_csv",
    "write_json",
    "write_parquet",
    "write_text",
]

METADATA_KEY = b"kinesync"
_UMASK = os.umask(0o022)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to `path`; rename it to `path` if the block succeeds, else delete it.

    The temporary is ``.<name>.part`` in the same folder: one name per target, so a temporary that a killed
    process (SIGKILL, power loss) could not delete is replaced and renamed away when the job runs again,
    instead of staying behind. Two writers of the same target at once are not supported (Snakemake never
    runs two jobs with the same output).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.part")
    tmp.unlink(missing_ok=True)
    tmp.touch(mode=0o600)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_UMASK)  # the temporary is private while written; outputs are ordinary files
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, paths and tuples to plain JSON types; NaN and inf become None."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _canonical(obj: Any) -> str:
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def config_hash(section: Any) -> str:
    """SHA-256 (hex, first 16 digits) of a config section in canonical JSON form."""
    return hashlib.sha256(_canonical(section).encode()).hexdigest()[:16]


def file_hash(path: str | Path, *, chunk: int = 1 << 20) -> str:
    """SHA-256 (hex, first 16 digits) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()[:16]


def provenance(*, config: Any = None, inputs: Mapping[str, str | Path] | None = None, **extra: Any) -> dict:
    """Provenance record: kinesync version, hash of the config section used, hashes of the input files.

    Input paths are recorded by their key, not their absolute path, so that the record does not depend on
    where the study lives.
    """
    record: dict[str, Any] = {"kinesync_version": __version__, "config_sha256": config_hash(config)}
    if inputs:
        record["inputs_sha256"] = {k: file_hash(p) for k, p in sorted(inputs.items())}
    record.update(extra)
    return to_jsonable(record)


def write_parquet(df: pd.DataFrame, path: str | Path, *, metadata: Mapping[str, Any] | None = None) -> None:
    """Write `df` atomically as Parquet with fixed settings (zstd, no index) and provenance metadata."""
    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta[METADATA_KEY] = _canonical(metadata or {}).encode()
    table = table.replace_schema_metadata(meta)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", compression_level=3, write_statistics=True)


def read_parquet(path: str | Path) -> pd.DataFrame:
    """Read a Parquet table written by :func:`write_parquet` (KinesyncError naming the file on failure)."""
    try:
        return pq.read_table(path).to_pandas()
    except FileNotFoundError:
        raise KinesyncError(f"{path}: file not found") from None
    except (pa.ArrowException, OSError) as exc:
        raise KinesyncError(f"{path}: not a readable Parquet file: {exc}") from None


def read_parquet_metadata(path: str | Path) -> dict:
    """The ``kinesync`` provenance metadata of a Parquet file (empty dict if none)."""
    meta = pq.read_schema(path).metadata or {}
    raw = meta.get(METADATA_KEY)
    return json.loads(raw) if raw else {}


def write_json(obj: Any, path: str | Path) -> None:
    """Write `obj` atomically as indented JSON with sorted keys (NaN/inf written as null)."""
    text = json.dumps(to_jsonable(obj), sort_keys=True, indent=2, allow_nan=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def read_json(path: str | Path) -> Any:
    """Read a JSON document (KinesyncError naming the file on failure)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise KinesyncError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise KinesyncError(f"{path}: malformed JSON: {exc}") from None


def write_csv(df: pd.DataFrame, path: str | Path, *, float_format: str = "%.6g") -> None:
    """Write `df` atomically as CSV (no index) for people and other tools."""
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=False, float_format=float_format, lineterminator="\n")


def write_text(text: str, path: str | Path) -> None:
    """Write a text document (Markdown, HTML) atomically, UTF-8, ``\\n`` line ends."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="\n")
