"""Harvest records in an embedded SQLite database (WAL, one transaction per attempt, migrations).

A crash or power cut loses nothing already committed and never leaves a half-written row: each
attempt is one INSERT inside its own transaction, with `synchronous=FULL` in WAL mode.
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from pathlib import Path

SCHEMA_VERSION = 3

MIGRATIONS = {
    1: [
        """CREATE TABLE attempts (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            started REAL NOT NULL,            -- unix time (s)
            scene_id TEXT NOT NULL,
            outcome TEXT NOT NULL CHECK (outcome IN ('success', 'failed')),
            failure_state TEXT,
            failure_cause TEXT,
            tomato_arm TEXT,
            target_json TEXT NOT NULL,        -- perceived targets (m, robot frame) and confidence
            timings_json TEXT NOT NULL,       -- s per state
            models_json TEXT NOT NULL         -- model file checksums
        )""",
        "CREATE INDEX attempts_started ON attempts(started)",
    ],
    2: [
        "ALTER TABLE attempts ADD COLUMN loop_json TEXT NOT NULL DEFAULT '{}'",  # loop timing stats
        "ALTER TABLE attempts ADD COLUMN phases_json TEXT NOT NULL DEFAULT '{}'",  # per-phase ms
    ],
    3: [  # whole trusses (controller/truss_harvest.py): one row per truss, its fruits' attempts point to it
        """CREATE TABLE trusses (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            started REAL NOT NULL,            -- unix time (s)
            truss_id TEXT NOT NULL,
            outcome TEXT NOT NULL CHECK (outcome IN ('done', 'failed', 'stopped')),
            end_cause TEXT,
            order_rule TEXT,
            picked INTEGER NOT NULL,          -- fruits picked
            failed INTEGER NOT NULL,          -- fruit attempts that failed (each fruit left on the truss)
            seen_json TEXT NOT NULL,          -- fruits per ripeness stage at the first look
            seen_last_json TEXT NOT NULL,     -- and at the last (what was left on the truss)
            seconds REAL NOT NULL,            -- first look to both arms home
            home_s REAL                       -- of which: releasing the truss and the branch arm's way home
        )""",
        "ALTER TABLE attempts ADD COLUMN truss_id TEXT",
        "CREATE INDEX attempts_truss ON attempts(truss_id)",
    ],
}


class RecordsError(ValueError):
    """A records database that cannot be used: a folder, an impossible path, not SQLite, another
    schema, or a newer version of this one. The message says which, in one line."""


def records_problem(path: str | Path) -> str | None:
    """Why `path` cannot hold the records (one line), or None. Creates and writes nothing."""
    path = Path(path)
    if path.is_dir():
        return f"{path} is a folder, not a records database"
    if path.exists():
        if path.stat().st_size == 0:
            return None if os.access(path, os.W_OK) else f"{path} is not writable"
        try:
            RecordStore(path, readonly=True).close()
        except RecordsError as exc:
            return str(exc)
        return None if os.access(path, os.W_OK) else f"{path} is not writable"
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        return f"{path} cannot be created: {parent} is a file"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{path} cannot be created: {parent} is not writable"
    return None


class RecordStore:
    """The attempts table. `readonly`: open an existing database for reading only (the report):
    nothing is created, migrated or written."""

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise RecordsError(f"{self.path} is a folder, not a records database")
        try:
            if readonly:
                if not self.path.is_file() or self.path.stat().st_size == 0:
                    raise RecordsError(f"{self.path} is not a harvest records database (missing or empty)")
                self.db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=5.0, isolation_level=None)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.db = sqlite3.connect(str(self.path), timeout=5.0, isolation_level=None)
                self.db.execute("PRAGMA journal_mode=WAL")
                self.db.execute("PRAGMA synchronous=FULL")
            self._check_schema(readonly)
        except RecordsError:
            self._close_quietly()
            raise
        except (sqlite3.Error, OSError) as exc:
            self._close_quietly()
            raise RecordsError(f"{self.path}: cannot be used as the records database ({exc})") from None

    def _close_quietly(self) -> None:
        db = getattr(self, "db", None)
        if db is not None:
            db.close()

    def _check_schema(self, readonly: bool) -> None:
        v = self.version()
        if v > SCHEMA_VERSION:
            raise RecordsError(f"{self.path}: records schema version {v} is newer than this software's "
                               f"({SCHEMA_VERSION}); upgrade the software")
        tables = {r[0] for r in self.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if v == 0 and tables - {"sqlite_sequence"}:
            raise RecordsError(f"{self.path} is an SQLite database of another schema (tables: "
                               f"{', '.join(sorted(tables))})")
        if readonly:
            if v < 1 or "attempts" not in tables:
                raise RecordsError(f"{self.path} is not a harvest records database")
            return
        self.migrate()

    def version(self) -> int:
        return int(self.db.execute("PRAGMA user_version").fetchone()[0])

    def migrate(self) -> None:
        v = self.version()
        for target in range(v + 1, SCHEMA_VERSION + 1):
            self.db.execute("BEGIN IMMEDIATE")
            try:
                for stmt in MIGRATIONS[target]:
                    self.db.execute(stmt)
                self.db.execute(f"PRAGMA user_version={target}")
                self.db.execute("COMMIT")
            except Exception:
                self.db.execute("ROLLBACK")
                raise

    def add(self, attempt: dict, started: float | None = None) -> int:
        """Store one attempt (a dict with the Attempt fields) in its own transaction; returns its id."""
        self.db.execute("BEGIN IMMEDIATE")
        try:
            rowid = self._insert_attempt(attempt, started)
            self.db.execute("COMMIT")
        except Exception:
            self.db.execute("ROLLBACK")
            raise
        return rowid

    def add_truss(self, truss: dict) -> int:
        """Store one truss (a dict with the TrussHarvest fields, "fruits" its attempts as dicts)
        and its fruits' attempts, all in one transaction; returns the truss row's id."""
        fruits = truss.get("fruits", [])
        row = (truss.get("started", time.time()), str(truss["truss_id"]), truss["outcome"], truss.get("end_cause"),
               truss.get("order"), sum(f["outcome"] == "success" for f in fruits),
               sum(f["outcome"] != "success" for f in fruits), json.dumps(truss.get("seen", {})),
               json.dumps(truss.get("seen_last", {})), float(truss.get("seconds", 0.0)), truss.get("home_s"))
        self.db.execute("BEGIN IMMEDIATE")
        try:
            cur = self.db.execute(
                "INSERT INTO trusses (started, truss_id, outcome, end_cause, order_rule, picked, failed, seen_json, "
                "seen_last_json, seconds, home_s) VALUES (?,?,?,?,?,?,?,?,?,?,?)", row)
            for f in fruits:
                self._insert_attempt({**f, "truss_id": str(truss["truss_id"])}, None)
            self.db.execute("COMMIT")
        except Exception:
            self.db.execute("ROLLBACK")
            raise
        return int(cur.lastrowid)

    def _insert_attempt(self, attempt: dict, started: float | None) -> int:
        row = (
            started if started is not None else time.time(), str(attempt["scene_id"]), attempt["outcome"],
            attempt.get("failure_state"), attempt.get("failure_cause"), attempt.get("tomato_arm"),
            json.dumps(attempt.get("target", {})), json.dumps(attempt.get("timings", {})),
            json.dumps(attempt.get("models", {})), json.dumps(attempt.get("loop", {}), default=str),
            json.dumps(attempt.get("phases", {}), default=str), attempt.get("truss_id"),
        )
        cur = self.db.execute(
            "INSERT INTO attempts (started, scene_id, outcome, failure_state, failure_cause, tomato_arm, "
            "target_json, timings_json, models_json, loop_json, phases_json, truss_id) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
            row)
        return int(cur.lastrowid)

    def attempts(self, since: float | None = None) -> list[dict]:
        q = "SELECT * FROM attempts" + (" WHERE started >= ?" if since is not None else "") + " ORDER BY id"
        cur = self.db.execute(q, (since,) if since is not None else ())
        return _rows(cur)

    def trusses(self, since: float | None = None) -> list[dict]:
        """The truss rows (none in a database older than schema 3), oldest first."""
        if self.version() < 3:
            return []
        q = "SELECT * FROM trusses" + (" WHERE started >= ?" if since is not None else "") + " ORDER BY id"
        cur = self.db.execute(q, (since,) if since is not None else ())
        return _rows(cur)

    def close(self) -> None:
        self.db.close()


def _rows(cur: sqlite3.Cursor) -> list[dict]:
    """A query's rows as dicts, each `<name>_json` column decoded into `<name>`."""
    cols = [c[0] for c in cur.description]
    out = []
    for r in cur.fetchall():
        d = dict(zip(cols, r))
        for k in [k for k in d if k.endswith("_json")]:
            d[k[:-5]] = json.loads(d.pop(k))
        out.append(d)
    return out


def summary(rows: list[dict]) -> dict:
    """The operator's numbers: attempts, success rate, failures by cause, timing percentiles (s)."""
    from controller.stats import summarise

    n = len(rows)
    causes: dict[str, int] = {}
    for r in rows:
        if r["outcome"] != "success":
            key = f"{r['failure_state']}: {r['failure_cause']}"
            causes[key] = causes.get(key, 0) + 1
    timing: dict[str, dict] = {}
    states = sorted({k for r in rows for k in r["timings"]})
    for s in states:
        timing[s] = summarise([r["timings"][s] for r in rows if s in r["timings"]], ("p50", "p95", "max", "n"))
    total = [sum(r["timings"].values()) for r in rows if r["outcome"] == "success"]
    seen: dict[str, int] = {}
    for r in rows:  # fruits the segmenter saw per ripeness stage, picked or left (harvest.pick)
        for stage, k in (r.get("phases") or {}).get("fruits_seen", {}).items():
            seen[stage] = seen.get(stage, 0) + int(k)
    return {
        "attempts": n,
        "successes": sum(r["outcome"] == "success" for r in rows),
        "success_rate": (sum(r["outcome"] == "success" for r in rows) / n) if n else None,
        "failures_by_cause": dict(sorted(causes.items(), key=lambda kv: -kv[1])),
        "timing_s": timing,
        "cycle_s_successful": summarise(total, ("p50", "max")) if total else None,
        "fruits_seen_by_ripeness": dict(sorted(seen.items())),
    }


def truss_summary(trusses: list[dict]) -> dict | None:
    """Per-truss yield and time per fruit (s) over the truss rows, or None when there are none.
    Yield: fruits picked over the fruits the truss offered at the picked stages (picked, those
    still there at its last look, and the one whose failure ended it); time per fruit: a truss's
    seconds over the fruits it gave."""
    from controller.stats import summarise

    if not trusses:
        return None
    per_fruit = [t["seconds"] / t["picked"] for t in trusses if t["picked"]]
    # a fruit whose attempt failed is still on the truss: seen at the last look of a truss that
    # went on to the end, and only counted apart when a failure ended the truss
    offered = [t["picked"] + t["seen_last"].get("ripe", 0) + (t["failed"] if t["outcome"] != "done" else 0)
               for t in trusses]
    yields = [t["picked"] / n for t, n in zip(trusses, offered) if n]
    outcomes: dict[str, int] = {}
    for t in trusses:
        outcomes[t["outcome"]] = outcomes.get(t["outcome"], 0) + 1
    return {
        "trusses": len(trusses),
        "fruits_picked": sum(t["picked"] for t in trusses),
        "outcomes": outcomes,
        "yield_per_truss": summarise(yields, ("p50", "min", "n")) if yields else None,
        "seconds_per_fruit": summarise(per_fruit, ("p50", "p95", "max", "n")) if per_fruit else None,
        "left_unripe": sum(sum(n for k, n in t["seen"].items() if k != "ripe") for t in trusses),
    }
