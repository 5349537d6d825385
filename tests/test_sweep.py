"""`harvest sweep`: trials from a TOML file, fanned out through a real local Ray instance, resumed
and skipped when done; bad files refused with the place named."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.sweep import load_sweep, trial_status

ROOT = Path(__file__).resolve().parent.parent

TINY = """
[sweep]
name = "tiny"
eval_seeds = "1000000:1"

[base]
preset = "cpu"
steps = 16
n_envs = 1
demos = 2
bc_steps = 10
critic_warmup = 0
eval_every = 16
eval_episodes = 1
checkpoint_every = 16
buffer_size = 1000
batch_size = 16

[grid]
arch = ["decoupled", "mlp"]
"""


def test_the_grid_crosses_the_recipes_and_keeps_the_base(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(TINY.replace('arch = ["decoupled", "mlp"]', 'arch = ["decoupled", "mlp"]\nseed = [0, 3]')
                 + "\n[recipes.a]\n[recipes.b]\nactor_lr = 1e-5\n")
    sw = load_sweep(f)
    assert [t.name for t in sw.trials] == [f"{r}-{a}-seed{s}" for r in "ab" for a in ("decoupled", "mlp")
                                           for s in (0, 3)]
    b = [t for t in sw.trials if t.recipe == "b"]
    assert all(t.args["actor_lr"] == 1e-5 and t.args["steps"] == 16 for t in b)
    assert all(t.args["actor_lr"] is None for t in sw.trials if t.recipe == "a")
    assert len({t.key for t in sw.trials}) == len(sw.trials)
    assert {s["state"] for s in trial_status(sw, tmp_path)} == {"new"}


@pytest.mark.parametrize("text, match", [
    ("[grid]\narch = []\n", "non-empty list"),
    ("[base]\nlearning_rat = 1\n", r"\[base\]: unknown training option\(s\) learning_rat"),
    ("[grid]\narch = ['transformer']\n", "transformer"),
    ("[sweep]\nname = '../x'\n", "names a folder"),
    ("[sweep]\neval_seeds = '5:10'\n", "1,000,000"),
    ("[swep]\n", "unknown table"),
    ("[grid\n", "not a readable TOML"),
])
def test_a_bad_sweep_file_is_refused_with_its_place(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_sweep(f)


def test_a_sweep_runs_through_ray_and_is_not_run_twice(tmp_path):
    f = tmp_path / "tiny.toml"
    f.write_text(TINY)
    cmd = [sys.executable, "-m", "harvest", "sweep", str(f), "--workers", "2", "--runs", str(tmp_path / "runs")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout)
    assert [t["status"] for t in res["trials"]] == ["done", "done"], res
    root = tmp_path / "runs" / "sweeps" / "tiny"
    for t in res["trials"]:
        assert 0.0 <= t["metrics"]["success_rate"] <= 1.0 and t["metrics"]["seeds"] == "1000000:1"
        r = json.loads((root / t["trial"] / "result.json").read_text())
        assert (Path(r["run"]) / "eval.csv").exists() and (Path(r["run"]) / "model.zip").exists()
    pids = {json.loads((root / t["trial"] / "result.json").read_text())["pid"] for t in res["trials"]}
    assert len(pids) == 2, "the two trials ran in two Ray workers"
    rows = (root / "sweep.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("trial,recipe,arch")
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert again.returncode == 0 and again.stderr.count("done before") == 2, again.stderr[-2000:]


@pytest.mark.parametrize("path", sorted((ROOT / "sweeps").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_sweep_file_loads(path):
    sweep = load_sweep(path)
    assert sweep.trials and len({t.name for t in sweep.trials}) == len(sweep.trials)
