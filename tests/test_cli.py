"""The `harvest` CLI: JSON outputs, and one-line errors with exit status 2 on bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harvest", *args], capture_output=True, text=True, timeout=120)


def test_fk_json():
    r = run("fk", "--joints-deg=-263.40,106.91,75.55,89.83,-93.43,-13.41")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"position_mm", "rpy_deg"}
    assert abs(out["position_mm"][1] - (-612.25)) < 1.0


@pytest.mark.parametrize("args", [
    ["fk", "--joints-deg=1,2,3"],
    ["fk", "--joints-deg=1,2,3,4,5,x"],
    ["fk", "--joints-deg=1,2,3,4,5,nan"],
    ["scene", "--seed", "abc", "--out", "/tmp/never"],
    ["scene", "--seed", "-4", "--out", "/tmp/never"],
    ["eval", "--seeds", "5:10"],
    ["eval", "--seeds", "nonsense"],
])
def test_bad_input_is_one_line_and_exit_2(args):
    r = run(*args)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_scene_command_writes_a_frame(tmp_path):
    r = run("scene", "--seed", "7", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    for name in ("color.png", "depth.png", "mask.png", "scene.json"):
        assert (tmp_path / name).exists()
    meta = json.loads((tmp_path / "scene.json").read_text())
    assert meta["scene"]["seed"] == 7 and meta["intrinsics"]["width"] == 640


def test_camera_that_sees_nothing(tmp_path):
    r = run("scene", "--seed", "7", "--out", str(tmp_path), "--camera-target=0.6,0,4")
    assert r.returncode == 2 and "sees neither" in r.stderr


def test_demo_writes_its_report_and_picture(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "harvest.cli", "demo", "--episodes", "1", "--policy", "goal-hint",
                        "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    for k in ("episodes", "success_rate", "failures_by_cause", "loop", "trusses", "ripe_fruits", "picked",
              "pick_rate", "unripe_picked", "damaged_or_dropped"):
        assert k in rep, k
    assert rep["mode"] == "truss" and rep["trusses"] == 1 and rep["ripe_fruits"] >= 1  # a truss by default
    assert rep["episodes"] >= 1 and {"p50", "p99", "max"} <= set(rep["loop"]["wake_lateness_ms"])
    assert "missed_cycles" in rep["loop"] and rep["mask_source"].startswith("segmenter")
    assert (out / "harvest.png").stat().st_size > 10_000 and (out / "records.sqlite").exists()
    from controller.records import RecordStore

    store = RecordStore(out / "records.sqlite")
    try:
        (row,) = store.trusses()  # the truss and its fruits are in the records
        assert len(store.attempts()) == rep["episodes"] and row["outcome"] in ("done", "failed", "stopped")
    finally:
        store.close()


def test_eval_scores_the_constrained_planner_like_a_policy(tmp_path):
    out = tmp_path / "rrt.json"
    r = run("eval", "--policy", "rrt-constrained", "--seeds", "1000000:1", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["episodes"] == 1 and sum(res["plan_status"].values()) == 1
    assert res["policy"].startswith("rrt-constrained")
    assert res["inference_ms_per_episode"]["median"] > 1.0  # the planning time is its compute
