"""Atomic, deterministic writers with provenance."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from kinesync.io import (
    atomic_path,
    config_hash,
    provenance,
    read_json,
    read_parquet,
    read_parquet_metadata,
    write_json,
    write_parquet,
)


def frame() -> pd.DataFrame:
    return pd.DataFrame({"frame": np.arange(5), "marker": ["hip"] * 5, "u_px": np.linspace(0, 1, 5)})


def test_parquet_roundtrip_metadata_and_determinism(tmp_path):
    meta = provenance(config={"b": 1, "a": [1, 2]}, inputs={"x": __file__})
    write_parquet(frame(), tmp_path / "a.parquet", metadata=meta)
    write_parquet(frame(), tmp_path / "b.parquet", metadata=meta)
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()
    pd.testing.assert_frame_equal(read_parquet(tmp_path / "a.parquet"), frame())
    got = read_parquet_metadata(tmp_path / "a.parquet")
    assert got["config_sha256"] == config_hash({"a": [1, 2], "b": 1})  # key order does not matter
    assert set(got["inputs_sha256"]) == {"x"}
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_failed_write_leaves_nothing(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_temporary_of_a_killed_writer_is_replaced(tmp_path):
    """A SIGKILLed job cannot delete its temporary; the job's rerun must not leave it behind."""
    target = tmp_path / "out.json"
    stale = tmp_path / ".out.json.part"
    stale.write_text("half of an earlier, killed write")
    write_json({"a": 1}, target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    assert read_json(target) == {"a": 1}


def test_json_sorted_and_nan_as_null(tmp_path):
    write_json({"b": np.float64(np.nan), "a": np.arange(2)}, tmp_path / "x.json")
    text = (tmp_path / "x.json").read_text()
    assert text.index('"a"') < text.index('"b"')
    assert read_json(tmp_path / "x.json") == {"a": [0, 1], "b": None}
    json.loads(text)
