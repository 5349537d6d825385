"""SQLite harvest records: WAL, one transaction per attempt, migrations, crash safety, the report."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap

import pytest

from controller.records import SCHEMA_VERSION, RecordStore, summary


def attempt(i: int, ok: bool) -> dict:
    return {"scene_id": f"scene-{i}", "outcome": "success" if ok else "failed",
            "failure_state": None if ok else "PICK", "failure_cause": None if ok else "gripper: STALL",
            "tomato_arm": "left", "target": {"tomato_center": [0.6, 0.1, 0.4]},
            "timings": {"PERCEIVE": 0.3, "APPROACH": 4.0 + i}, "models": {"policy": "abc"}}


def test_store_and_summary(tmp_path):
    s = RecordStore(tmp_path / "r.sqlite")
    for i in range(5):
        s.add(attempt(i, i != 2))
    rows = s.attempts()
    assert [r["scene_id"] for r in rows] == [f"scene-{i}" for i in range(5)]
    assert s.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    sm = summary(rows)
    assert sm["attempts"] == 5 and sm["success_rate"] == pytest.approx(0.8)
    assert sm["failures_by_cause"] == {"PICK: gripper: STALL": 1}
    assert sm["timing_s"]["APPROACH"]["max"] == pytest.approx(8.0)
    s.close()


def test_migration_from_version_1(tmp_path):
    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    from controller.records import MIGRATIONS

    for stmt in MIGRATIONS[1]:
        db.execute(stmt)
    db.execute("PRAGMA user_version=1")
    db.execute("INSERT INTO attempts (started, scene_id, outcome, target_json, timings_json, models_json) "
               "VALUES (1.0, 'old', 'success', '{}', '{}', '{}')")
    db.commit()
    db.close()
    s = RecordStore(path)
    assert s.version() == SCHEMA_VERSION
    rows = s.attempts()
    assert rows[0]["scene_id"] == "old" and rows[0]["loop"] == {}
    s.close()


def test_killed_writer_loses_nothing_committed(tmp_path):
    path = tmp_path / "crash.sqlite"
    code = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(tmp_path.parent)!r})
        from controller.records import RecordStore
        s = RecordStore({str(path)!r})
        for i in range(20):
            s.add({{"scene_id": f"s{{i}}", "outcome": "success", "timings": {{}}, "target": {{}}, "models": {{}}}})
        s.db.execute("BEGIN IMMEDIATE")
        s.db.execute("INSERT INTO attempts (started, scene_id, outcome, target_json, timings_json, models_json) "
                     "VALUES (0, 'half', 'success', '{{}}', '{{}}', '{{}}')")
        os._exit(9)  # killed in the middle of a transaction
    """)
    r = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert r.returncode == 9
    s = RecordStore(path)
    names = [x["scene_id"] for x in s.attempts()]
    assert names == [f"s{i}" for i in range(20)]
    s.close()


def test_report_command(tmp_path):
    s = RecordStore(tmp_path / "r.sqlite")
    for i in range(3):
        s.add(attempt(i, i > 0))
    s.close()
    r = subprocess.run([sys.executable, "-m", "harvest", "report", "--db", str(tmp_path / "r.sqlite"),
                        "--json", str(tmp_path / "s.json"), "--png", str(tmp_path / "s.png")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "attempts      3" in r.stdout and "PICK: gripper: STALL" in r.stdout
    assert json.loads((tmp_path / "s.json").read_text())["successes"] == 2
    assert (tmp_path / "s.png").stat().st_size > 1000
    bad = subprocess.run([sys.executable, "-m", "harvest", "report", "--db", str(tmp_path / "none.sqlite")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no records" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "harvest", "report", "--db", str(tmp_path / "r.sqlite"),
                          "--since", "yesterday-ish"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--since" in bad.stderr
