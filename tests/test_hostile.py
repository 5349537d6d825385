"""Hostile and clumsy input: the CLI, the config, the records database, signals at start-up.

The rule (docs/testing.md, "What bad input gets"): a command given bad input prints one line
per problem on stderr, exits with status 2, shows no traceback and leaves no file behind; the
service refuses it before any arm is touched; once the arms were touched, every way out leaves
servo mode first.
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.config import ConfigError, load_config
from controller.options import OptionError
from controller.records import SCHEMA_VERSION, RecordsError, RecordStore, records_problem
from harvest.cli import main

ROOT = Path(__file__).resolve().parent.parent
POLICY = ROOT / "models" / "policy-decoupled.onnx"


# ---------------------------------------------------------------------------- the command line
def bad_cli_corpus(tmp: Path) -> list[list[str]]:
    a_file = tmp / "a-file"
    a_file.write_text("x")
    not_sqlite = tmp / "notes.sqlite"
    not_sqlite.write_text("not a database")
    empty = tmp / "empty.sqlite"
    empty.write_bytes(b"")
    newer = tmp / "newer.sqlite"
    db = sqlite3.connect(newer)
    db.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    db.close()
    return [
        ["fk", "--joints-deg=1e300,0,0,0,0,0"], ["fk", "--joints-deg=nan,0,0,0,0,0"], ["fk", "--joints-deg=1,2,3"],
        ["scene", "--seed", "-1", "--out", str(tmp / "s1")], ["scene", "--seed", str(2**31), "--out", str(tmp / "s2")],
        ["scene", "--seed", "1", "--out", str(a_file)], ["dataset", "--split", "train", "--count", "1", "--out", str(a_file)],
        ["dataset", "--split", "train", "--count", "0"], ["demo", "--out", str(a_file)],
        ["demo", "--episodes", "99999999999", "--out", str(tmp / "d1")], ["demo", "--json", str(tmp), "--out", str(tmp / "d2")],
        ["demo", "--policy", str(a_file), "--out", str(tmp / "d3")],
        ["eval", "--seeds", "1000000:99999999999"], ["eval", "--seeds", "5:10"], ["eval", "--seeds", "x"],
        ["eval", "--seeds", "2147483600:100"], ["eval", "--json", str(tmp)], ["eval", "--policy", str(tmp / "none.onnx")],
        ["eval", "--policy", str(a_file)], ["eval", "--target-noise-mm", "nan"], ["eval", "--close-in-mm", "0"],
        ["train", "--bc-alpha", "abc"], ["train", "--bc-alpha", "nan"], ["train", "--actor-lr", "1e400"],
        ["train", "--ent-fixed", "-0.1"], ["train", "--steps", "0"], ["train", "--runs", str(a_file)],
        ["train-seg", "--epochs", "x"], ["train-seg", "--run", str(a_file)],
        ["train-seg", "--data", str(tmp / "no-data"), "--run", str(tmp / "seg-run")],
        ["report", "--db", str(tmp)], ["report", "--db", str(not_sqlite)], ["report", "--db", str(empty)],
        ["report", "--db", str(newer)], ["report", "--db", str(tmp / "missing.sqlite")],
        ["report", "--since", "yesterday-ish"], ["bench", "hil", "--seeds", "1000000:2", "--episodes", "2"],
        ["bench", "inference", "--n", "0"], ["bench", "hil", "--minutes", "-1"], ["bench", "hil", "--out", str(a_file)],
        ["config", "check", str(tmp / "missing.toml")], ["sign", str(tmp / "none.onnx")],
        ["keys", "init", "--out", str(a_file)], ["export", "policy", "--run", str(tmp)],
        ["compare", "--rrt-time-limit", "0"], ["eval-seg", "--model", str(a_file)],
    ]


def test_every_bad_invocation_gets_one_line_exit_2_and_leaves_nothing(tmp_path, capsys):
    corpus = bad_cli_corpus(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    for argv in corpus:
        code = main(argv)
        captured = capsys.readouterr()
        lines = [ln for ln in captured.err.splitlines() if ln.strip()]
        assert code == 2, (argv, code, captured.err[-500:])
        assert len(lines) == 1 and lines[0].startswith(f"harvest {argv[0]}"), (argv, lines)
        assert "Traceback" not in captured.err
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert after == before  # no folder, database or JSON left behind by a refused command
    assert (tmp_path / "empty.sqlite").stat().st_size == 0  # the report wrote no schema into it


def test_a_traceback_never_reaches_the_user_of_the_installed_command(tmp_path):
    """The same rule through the console script, for a few of the corpus (a real process)."""
    harvest = Path(sys.executable).with_name("harvest")
    for argv in (["fk", "--joints-deg=1e300,0,0,0,0,0"], ["report", "--db", str(tmp_path)],
                 ["train", "--bc-alpha", "nan"]):
        r = subprocess.run([str(harvest), *argv], capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=30))
def test_any_option_text_is_a_value_or_a_one_line_refusal(text):
    import argparse

    from controller.options import add_options, from_namespace
    from sim.run_args import TrainArgs

    p = argparse.ArgumentParser()
    add_options(p, TrainArgs)
    for flag in ("--bc-alpha", "--steps", "--actor-lr"):
        ns = p.parse_args([f"{flag}={text}"])
        try:
            a = from_namespace(TrainArgs, ns)
        except OptionError as exc:
            assert flag in str(exc) and "\n" not in str(exc)
        else:
            v = getattr(a, flag[2:].replace("-", "_"))
            assert v == v and abs(v) != float("inf")  # finite, never NaN


# ---------------------------------------------------------------------------- the config
BAD_CONFIGS = {
    "same endpoint for both arms": '[arms.left]\nhost = "10.0.0.9"\n[arms.right]\nhost = "10.0.0.9"\n',
    "command port = state port": "[arms.left]\ncommand_port = 10005\nstate_port = 10005\n",
    "NaN in the extrinsic": "[camera]\nextrinsic = [[nan, 0, 1, 0.15], [-1, 0, 0, 0], [0, -1, 0, 0.75], [0, 0, 0, 1]]\n",
    "inf in the extrinsic": "[camera]\nextrinsic = [[0, 0, 1, inf], [-1, 0, 0, 0], [0, -1, 0, 0.75], [0, 0, 0, 1]]\n",
    "not a rotation": "[camera]\nextrinsic = [[2, 0, 1, 0.15], [-1, 0, 0, 0], [0, -1, 0, 0.75], [0, 0, 0, 1]]\n",
    "empty host": '[arms.left]\nhost = ""\n',
    "malformed host": '[arms.right]\nhost = "10.0.0.1; rm -rf /"\n',
    "deeply nested": "x = " + "[" * 3000 + "]" * 3000 + "\n",
    "port 0": "[arms.left]\ncommand_port = 0\n",
    "NaN loop rate": "[rates]\nloop_hz = nan\n",
    "untrusted key text": '[models]\ntrusted_keys = ["rsa:abc"]\n',
    "no trusted key": "[models]\ntrusted_keys = []\n",
    "unknown key": "[safety]\nmax_speed = 3\n",
    "unknown ripeness stage": "[harvest]\npick = [\"ripe\", \"overripe\"]\n",
    "no ripeness stage": "[harvest]\npick = []\n",
}


@pytest.mark.parametrize("name", sorted(BAD_CONFIGS))
def test_bad_configs_are_refused_in_one_line_each(tmp_path, capsys, name):
    path = tmp_path / "harvester.toml"
    text = BAD_CONFIGS[name]
    if "[models]" not in text:
        text = f'[models]\npolicy = "{POLICY}"\n' + text
    else:
        text = text.replace("[models]\n", f'[models]\npolicy = "{POLICY}"\n')
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert exc.value.problems and all("\n" not in p for p in exc.value.problems)
    assert main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("harvest config check:")


@pytest.mark.parametrize("kind", ["folder", "under a file", "not sqlite", "another schema", "newer"])
def test_config_check_refuses_records_it_cannot_use(tmp_path, capsys, kind):
    target = tmp_path / "records.sqlite"
    if kind == "folder":
        target.mkdir()
    elif kind == "under a file":
        (tmp_path / "blocker").write_text("x")
        target = tmp_path / "blocker" / "records.sqlite"
    elif kind == "not sqlite":
        target.write_text("hello")
    else:
        db = sqlite3.connect(target)
        if kind == "another schema":
            db.execute("CREATE TABLE notes (x TEXT)")
        else:
            db.execute(f"PRAGMA user_version={SCHEMA_VERSION + 5}")
        db.commit()
        db.close()
    assert records_problem(target) is not None
    with pytest.raises(RecordsError):
        RecordStore(target)
    cfg = tmp_path / "harvester.toml"
    cfg.write_text(f'[models]\npolicy = "{POLICY}"\n[records]\npath = "{target}"\n')
    assert main(["config", "check", str(cfg)]) == 2
    assert "records.path" in capsys.readouterr().err


def test_a_usable_records_path_passes(tmp_path):
    assert records_problem(tmp_path / "new" / "records.sqlite") is None
    RecordStore(tmp_path / "r.sqlite").close()
    assert records_problem(tmp_path / "r.sqlite") is None


# ---------------------------------------------------------------------------- the service
def run_service(tmp_path: Path, extra: str, timeout: float = 60) -> subprocess.CompletedProcess:
    cfg = tmp_path / "harvester.toml"
    # nothing listens on these ports: reaching the arms would end in "hardware not ready" (exit 1)
    cfg.write_text(f'[models]\npolicy = "{POLICY}"\n[arms.left]\nhost = "127.0.0.1"\ncommand_port = 9\n'
                   f'state_port = 7\n[arms.right]\nhost = "127.0.0.1"\ncommand_port = 13\nstate_port = 11\n'
                   f'[camera]\nport = 15\n{extra}')
    return subprocess.run([sys.executable, "-m", "controller", "--config", str(cfg)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_the_service_checks_the_records_before_anything_else(tmp_path):
    (tmp_path / "db").mkdir()
    r = run_service(tmp_path, f'[records]\npath = "{tmp_path / "db"}"\n')
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert "records:" in out and "is a folder" in out and "Traceback" not in out
    assert "connecting arms" not in out and "ready" not in out


def test_the_service_checks_the_camera_before_the_arms(tmp_path):
    r = run_service(tmp_path, f'[records]\npath = "{tmp_path / "r.sqlite"}"\n[can]\ninterface = "virtual"\n'
                              f'channel = "hostile-{time.monotonic_ns()}"\nheartbeat_timeout_s = 0.1\n')
    out = r.stdout + r.stderr
    assert r.returncode == 1 and "hardware not ready" in out, out
    assert "Traceback" not in out


class FakeAttempt:
    def __init__(self, outcome: str, state: str | None = None, cause: str | None = None) -> None:
        self.scene_id, self.outcome, self.failure_state, self.failure_cause = "x", outcome, state, cause


class FakeHarvester:
    def __init__(self, attempts: list[FakeAttempt]) -> None:
        self.attempts, self.stop_requested = list(attempts), False

    def harvest(self, scene_id: str) -> FakeAttempt:
        return self.attempts.pop(0)


class FakeStore:
    def __init__(self) -> None:
        self.rows: list[dict] = []

    def add(self, row: dict) -> None:
        self.rows.append(row)


def test_the_same_failure_again_and_again_stops_the_service():
    from controller.service import EXIT_REPEATED_FAILURE, Stop, serve

    away = [FakeAttempt("failed", "PREPARE", f"arms {d:.1f} deg from home: move them home first")
            for d in (20.1, 20.1, 20.2, 20.1, 20.1, 20.1)]
    h, store = FakeHarvester(away), FakeStore()
    n, code = serve(h, store, {"max_identical_failures": 5, "max_attempts": 0, "idle_s": 0.0}, Stop(), lambda: None)
    assert (n, code) == (5, EXIT_REPEATED_FAILURE) and len(store.rows) == 5
    # different failures, or a success between them, do not add up
    mixed = [FakeAttempt("failed", "PREPARE", "a"), FakeAttempt("failed", "APPROACH", "b"),
             FakeAttempt("success"), FakeAttempt("failed", "PREPARE", "a"), FakeAttempt("failed", "PREPARE", "a")]
    n, code = serve(FakeHarvester(mixed), FakeStore(), {"max_identical_failures": 3, "max_attempts": 5, "idle_s": 0.0},
                    Stop(), lambda: None)
    assert (n, code) == (5, 0)


def test_a_stop_during_start_up_never_enters_servo_mode():
    from test_approach import HOME, FakeArm

    from controller.drivers import DualArmDriver
    from controller.service import Stop, startup_arms

    arms = DualArmDriver(FakeArm("left", HOME[:6]), FakeArm("right", HOME[6:]))
    stop = Stop()
    enable = arms.arms["right"].enable

    def enable_then_sigterm():
        enable()
        stop(15, None)  # SIGTERM arrives while the right arm enables

    arms.arms["right"].enable = enable_then_sigterm
    assert startup_arms(arms, stop) is False
    assert arms.arms["left"].in_servo and not arms.arms["right"].in_servo  # the right arm never entered it


def test_a_stop_while_perceiving_ends_the_attempt_before_any_motion():
    from test_approach import make_harvester

    h, arms, _ = make_harvester()
    get_frame = h.camera.get_frame

    def frame_then_sigterm():
        h.stop_requested = True
        return get_frame()

    h.camera.get_frame = frame_then_sigterm
    att = h.harvest("sigterm-in-perceive")
    assert (att.failure_state, att.failure_cause) == ("PERCEIVE", "stop requested")
    assert "APPROACH" not in att.timings and all(not a.commands for a in arms.arms.values())


@pytest.mark.slow
def test_bench_hil_runs_from_any_folder_with_relative_paths(tmp_path):
    """The bench hands the service its config and records as absolute paths (item 12 of #16)."""
    harvest = Path(sys.executable).with_name("harvest")
    r = subprocess.run([str(harvest), "bench", "hil", "--episodes", "1", "--mask-source", "truth", "--out", "bench"],
                       capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "bench" / "hil.json").exists() and "Traceback" not in r.stderr
