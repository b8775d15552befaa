"""The Parquet store of a sweep: part files written whole, the union of their columns, the newest row per key."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from hopopt.sweep.store import ResultStore, rows_to_table


def test_rows_with_different_columns_become_one_table_in_a_stable_order():
    table = rows_to_table([{"status": "ok", "key": "a", "hops": 2, "x": 1.5}, {"key": "b", "status": "error", "error": "E: boom"},
                           {"key": "c", "status": "ok", "hops": 3, "x": 2}])  # fmt: skip
    assert table.column_names == ["key", "status", "hops", "x", "error"]
    assert table.column("hops").to_pylist() == [2, None, 3] and table.column("x").to_pylist() == [1.5, None, 2.0]
    mixed = rows_to_table([{"key": "a", "v": 1.0}, {"key": "b", "v": "text"}])
    assert mixed.column("v").to_pylist() == ["1.0", "text"]  # no common type: strings, nothing lost


def test_parts_are_written_whole_and_the_newest_row_of_a_key_wins(tmp_path):
    store = ResultStore(tmp_path)
    assert not store.has_rows() and store.write_rows([]) is None
    store.write_rows([{"key": "a", "status": "error", "error": "E: transient"}, {"key": "b", "status": "ok", "hops": 1}])
    store.write_rows([{"key": "a", "status": "fell", "error": None, "hops": 0}])
    (store.rows_dir / ".part-x.parquet.123.tmp").write_bytes(b"half a file")  # an interrupted write
    assert len(store.part_files()) == 2
    rows = store.read_rows()
    assert rows["a"]["status"] == "fell" and rows["a"]["hops"] == 0 and rows["b"]["hops"] == 1
    assert store.done_keys() == {"a", "b"}
    store.write_rows([{"key": "c", "status": "error", "error": "E: boom"}])
    assert store.done_keys() == {"a", "b"}  # an error row is run again on --resume
    with pytest.raises(FileNotFoundError, match="no results"):
        store.read_results()
    path = store.write_results([rows["a"], rows["b"]])
    assert [r["key"] for r in pq.read_table(path).to_pylist()] == ["a", "b"] == [r["key"] for r in store.read_results()]
    assert not list(tmp_path.glob(".results.parquet*"))
    assert store.write_log("a", b"npz").read_bytes() == b"npz"
