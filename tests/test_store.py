"""The SQLite results store: schema, idempotent inserts, refusal of foreign and corrupt files."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from momp_opt.study import MISSION_COLUMNS, ResultStore, StoreError


def _row(seed: int, **extra) -> dict:
    return {"sweep": "t", "cell": "c", "config_hash": "h", "strategy": "naive", "solver": "grid", "horizon": 1,
            "seed": seed, "status": "declared", "success": True, "declared": True, "end_time": 1.5,
            "final_error": 2.0, **extra}


def test_new_store_round_trips_rows_series_and_trajectories(tmp_path):
    path = tmp_path / "r.sqlite"
    series = {"nees_position": np.array([1.0, np.nan, 3.0]), "nis": np.arange(4.0)}
    record = {"t": np.linspace(0, 1, 5), "truth": np.ones((5, 6))}
    with ResultStore(path) as st:
        assert st.add_mission("h:naive:0", _row(0), series, record)
        assert st.add_mission("h:naive:1", _row(1, success=False))
    with ResultStore(path, create=False) as st:
        rows = st.missions(series=True)
        assert [r["seed"] for r in rows] == [0, 1]
        assert rows[0]["success"] is True and rows[1]["success"] is False
        np.testing.assert_array_equal(rows[0]["_nees_position"], series["nees_position"])
        np.testing.assert_array_equal(rows[0]["_nis"], series["nis"])
        assert "_nis" not in rows[1]
        traj = st.trajectory("h:naive:0")
        np.testing.assert_array_equal(traj["truth"], record["truth"])
        assert st.trajectory("h:naive:1") is None
        assert set(MISSION_COLUMNS) <= set(rows[0])


def test_duplicate_key_is_ignored_not_duplicated(tmp_path):
    with ResultStore(tmp_path / "r.sqlite") as st:
        assert st.add_mission("k", _row(0, end_time=1.0))
        assert not st.add_mission("k", _row(0, end_time=99.0))
        assert st.count() == 1
        assert st.missions()[0]["end_time"] == 1.0
        assert st.completed_keys() == {"k"}


def test_cells_keep_raw_config(tmp_path):
    with ResultStore(tmp_path / "r.sqlite") as st:
        st.add_cell("h", sweep="s", label="L", solver="grid", horizon=1, estimator="ekf", scenario="x",
                    environment=None, raw_config={"a": [1.0, 2.0]})
        st.add_cell("h", sweep="s2", label="other", solver="grid", horizon=1, estimator="ekf", scenario="x",
                    environment=None, raw_config={})
        cells = st.cells()
        assert len(cells) == 1 and cells[0]["label"] == "L" and cells[0]["raw_config"] == {"a": [1.0, 2.0]}


def test_missing_file_without_create(tmp_path):
    with pytest.raises(StoreError, match="does not exist"):
        ResultStore(tmp_path / "none.sqlite", create=False)
    assert not (tmp_path / "none.sqlite").exists()


@pytest.mark.parametrize("content", [b"not a database at all\n" * 10, b"\x00\x01\x02" * 100])
def test_non_sqlite_file_is_refused_and_untouched(tmp_path, content):
    path = tmp_path / "notes.sqlite"
    path.write_bytes(content)
    with pytest.raises(StoreError, match="not an SQLite database"):
        ResultStore(path)
    assert path.read_bytes() == content


def test_foreign_sqlite_database_is_refused_and_untouched(tmp_path):
    path = tmp_path / "other.db"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE users (name TEXT)")
    con.execute("INSERT INTO users VALUES ('ada')")
    con.commit()
    con.close()
    before = path.read_bytes()
    with pytest.raises(StoreError, match="not a momp-opt results database"):
        ResultStore(path)
    assert path.read_bytes() == before


def test_truncated_database_is_an_error(tmp_path):
    path = tmp_path / "r.sqlite"
    with ResultStore(path) as st:
        for i in range(50):
            st.add_mission(f"k{i}", _row(i))
    con = sqlite3.connect(path)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    data = path.read_bytes()
    damaged = data[:100] + b"\xff" * 4000 + data[4100:]
    path.write_bytes(damaged)
    with pytest.raises(StoreError):
        ResultStore(path)
    assert path.read_bytes() == damaged


def test_wrong_schema_version_is_refused(tmp_path):
    path = tmp_path / "r.sqlite"
    ResultStore(path).close()
    con = sqlite3.connect(path)
    con.execute("UPDATE meta SET value = '999' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match="schema version '999'"):
        ResultStore(path)


def test_export_csv_and_parquet(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    with ResultStore(tmp_path / "r.sqlite") as st:
        for i in range(3):
            st.add_mission(f"k{i}", _row(i, final_error=float(i)))
        csv_path = st.export_csv(tmp_path / "out" / "m.csv")
        pq_path = st.export_parquet(tmp_path / "out" / "m.parquet")
    lines = csv_path.read_text().splitlines()
    assert len(lines) == 4 and lines[0].startswith("key,")
    table = pq.read_table(pq_path)
    assert table.num_rows == 3
    assert table.column("final_error").to_pylist() == [0.0, 1.0, 2.0]
    assert table.column("seed").to_pylist() == [0, 1, 2]


def test_a_reader_reports_a_wrong_file_without_talking_of_writing(tmp_path):
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    with pytest.raises(StoreError, match="is an empty file, not a momp-opt results database") as info:
        ResultStore(empty, create=False)
    assert "writ" not in str(info.value) and empty.stat().st_size == 0
    text = tmp_path / "runs.csv"
    text.write_text("key,seed\n")
    with pytest.raises(StoreError, match="not an SQLite database") as info:
        ResultStore(text, create=False)
    assert "overwrite" not in str(info.value)
    with pytest.raises(StoreError, match="refusing to overwrite it"):
        ResultStore(text)
    assert text.read_text() == "key,seed\n"
