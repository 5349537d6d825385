"""Sweeps of policy trainings (seed × architecture × recipe), fanned out through Ray.

A sweep file (TOML) names the trials; every trial is one `harvest train` run followed by a
`harvest eval` of its best checkpoint on held-out scenes:

    [sweep]
    name = "greenhouse-recipes"     # the sweep's folder: <runs>/sweeps/<name>/
    eval_seeds = "1000000:100"      # held-out scenes every trial is scored on
    eval_tier = "greenhouse"        # default: the trials' tier
    cpus_per_trial = 1              # Ray CPUs (and torch threads) of one trial

    [base]                          # harvest train's options shared by every trial
    preset = "shipped"
    tier = "greenhouse"
    scene_pool = 400

    [grid]                          # every combination of these lists
    arch = ["decoupled", "mlp"]
    seed = [0, 1, 2]

    [recipes.slow-actor]            # optional named variants, crossed with the grid
    actor_lr = 1e-5

Each trial is a Ray task. `ray.init()` joins the cluster that `RAY_ADDRESS` names, or starts one
on this machine with `workers` CPUs: the same file and command run here and on a cluster. A
trial whose `result.json` matches its settings is not run again; one with a checkpoint resumes
(`harvest train --resume`), so an interrupted sweep continues where it stopped. The sweep's
table is `sweep.json` and `sweep.csv` beside the trials, rewritten as each trial ends.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import os
import time
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from controller.options import given as checked
from controller.seeds import parse_seeds
from sim.run_args import TrainArgs

SWEEP_KEYS = {"name", "eval_seeds", "eval_tier", "cpus_per_trial"}
TRAIN_FIELDS = {f.name for f in fields(TrainArgs)} - {"runs", "resume", "threads"}


@dataclass(frozen=True)
class Trial:
    """One training run of a sweep: its name and every `harvest train` setting."""

    name: str
    recipe: str
    args: dict

    @property
    def key(self) -> str:
        """A digest of the settings: a result is reused only for the same settings."""
        return hashlib.sha256(json.dumps(self.args, sort_keys=True).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Sweep:
    name: str
    trials: tuple[Trial, ...]
    eval_seeds: str
    eval_tier: str | None
    cpus_per_trial: int


def _check_train_keys(table: dict, where: str) -> None:
    unknown = sorted(set(table) - TRAIN_FIELDS)
    if unknown:
        raise ValueError(f"{where}: unknown training option(s) {', '.join(unknown)} "
                         f"(harvest train's options: {', '.join(sorted(TRAIN_FIELDS))})")


def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file; ValueError names what is wrong and where."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: not a readable TOML sweep file ({exc})") from None
    unknown = sorted(set(doc) - {"sweep", "base", "grid", "recipes"})
    if unknown:
        raise ValueError(f"{path}: unknown table(s) {', '.join(unknown)} (expected sweep, base, grid, recipes)")
    head = doc.get("sweep", {})
    bad = sorted(set(head) - SWEEP_KEYS)
    if bad:
        raise ValueError(f"{path} [sweep]: unknown key(s) {', '.join(bad)} (expected {', '.join(sorted(SWEEP_KEYS))})")
    name = str(head.get("name") or path.stem)
    if not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"{path} [sweep]: name {name!r} must be letters, digits, - and _ (it names a folder)")
    base, grid, recipes = doc.get("base", {}), doc.get("grid", {}), doc.get("recipes", {"base": {}})
    _check_train_keys(base, f"{path} [base]")
    _check_train_keys(grid, f"{path} [grid]")
    for rname, over in recipes.items():
        if not isinstance(over, dict):
            raise ValueError(f"{path} [recipes]: {rname!r} must be a table of training options")
        _check_train_keys(over, f"{path} [recipes.{rname}]")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ValueError(f"{path} [grid]: {k} must be a non-empty list")
    keys = sorted(grid)
    trials = []
    for rname, over in recipes.items():
        for combo in itertools.product(*(grid[k] for k in keys)):
            try:
                given = checked(TrainArgs, argparse.Namespace(**{**base, **over, **dict(zip(keys, combo))}))
                args = asdict(TrainArgs.from_preset(given.pop("preset", "cpu"), **given))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{path}: trial {rname} {dict(zip(keys, combo))}: {exc}") from None
            label = "-".join(f"{k}{v}" if k == "seed" else str(v) for k, v in zip(keys, combo))
            trials.append(Trial(name=f"{rname}-{label}" if label else rname, recipe=rname,
                                args={k: v for k, v in args.items() if k in TRAIN_FIELDS}))
    names = [t.name for t in trials]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: two trials share a name; make the grid values or recipe names distinct")
    cpus = int(head.get("cpus_per_trial", 1))
    if cpus < 1:
        raise ValueError(f"{path} [sweep]: cpus_per_trial must be at least 1")
    eval_seeds = str(head.get("eval_seeds", "1000000:100"))
    parse_seeds(eval_seeds)  # checked now, not after hours of training
    return Sweep(name, tuple(trials), eval_seeds, head.get("eval_tier"), cpus)


def run_trial(trial: Trial, folder: str, eval_seeds: str, eval_tier: str | None, threads: int) -> dict:
    """Train one trial (resuming its checkpoint if any) and score its best checkpoint; the result
    is written to `folder/result.json` and returned. Runs inside a Ray worker."""
    import contextlib

    from sim.evaluate import evaluate
    from sim.policies import load_policy
    from sim.train import train

    folder_path = Path(folder)
    folder_path.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    args = TrainArgs(**trial.args, runs=str(folder_path), threads=threads)
    args.resume = (folder_path / args.run_name / "model.zip").exists()
    out = {"trial": trial.name, "recipe": trial.recipe, "key": trial.key, "args": trial.args, "pid": os.getpid()}
    log = folder_path / "trial.log"
    try:
        with log.open("a") as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
            run = train(args)
            best = run / "best.zip" if (run / "best.zip").exists() else run / "model.zip"
            policy, layout, _ = load_policy(str(best))
            tier = eval_tier or args.tier
            metrics = evaluate(policy, parse_seeds(eval_seeds), layout=layout, tier=tier)
        out.update(status="done", run=str(run), checkpoint=best.name, eval_tier=tier,
                   metrics={k: metrics[k] for k in ("success_rate", "collision_rate", "timeout_rate",
                                                    "orientation_ok_fraction", "seeds") if k in metrics})
    except Exception as exc:  # noqa: BLE001 - one failed trial must not end the sweep; it is reported
        out.update(status="failed", error=f"{type(exc).__name__}: {exc}")
    out["wall_s"] = round(time.time() - t0, 1)
    (folder_path / "result.json").write_text(json.dumps(out, indent=2))
    return out


def _done(folder: Path, trial: Trial) -> dict | None:
    try:
        res = json.loads((folder / "result.json").read_text())
    except (OSError, ValueError):
        return None
    return res if res.get("status") == "done" and res.get("key") == trial.key else None


def trial_status(sweep: Sweep, runs: str | Path = "runs") -> list[dict]:
    """Each trial's name, settings digest and state (done / checkpointed / new), without Ray."""
    root = Path(runs) / "sweeps" / sweep.name
    out = []
    for t in sweep.trials:
        folder = root / t.name
        state = "done" if _done(folder, t) else \
            "checkpointed" if any(folder.glob("*/model.zip")) else "new"
        out.append({"trial": t.name, "key": t.key, "state": state,
                    **{k: t.args[k] for k in ("arch", "seed", "tier", "preset", "steps")}})
    return out


def write_table(root: Path, results: list[dict]) -> None:
    """sweep.json (every trial) and sweep.csv (one row a trial), written whole each time."""
    from sim.csvlog import append_row

    (root / "sweep.json.tmp").write_text(json.dumps(results, indent=2))
    os.replace(root / "sweep.json.tmp", root / "sweep.json")
    csv_path = root / "sweep.csv"
    csv_path.unlink(missing_ok=True)
    for r in results:
        m = r.get("metrics", {})
        append_row(csv_path, {"trial": r["trial"], "recipe": r["recipe"], "arch": r["args"]["arch"],
                              "seed": r["args"]["seed"], "tier": r["args"]["tier"], "status": r["status"],
                              "success_rate": m.get("success_rate", ""), "collision_rate": m.get("collision_rate", ""),
                              "wall_s": r.get("wall_s", "")})


def run_sweep(sweep: Sweep, runs: str | Path = "runs", workers: int = 2, log=print) -> list[dict]:
    """Run every trial not already done through Ray; returns every trial's result."""
    import ray

    root = Path(runs) / "sweeps" / sweep.name
    root.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    todo = []
    for t in sweep.trials:
        done = _done(root / t.name, t)
        if done:
            results[t.name] = done
            log(f"[sweep] {t.name}: done before ({done['metrics'].get('success_rate')})")
        else:
            todo.append(t)
    if todo:
        local = not os.environ.get("RAY_ADDRESS")
        ray.init(**({"num_cpus": workers} if local else {}), include_dashboard=False, log_to_driver=False,
                 ignore_reinit_error=True)
        task = ray.remote(num_cpus=sweep.cpus_per_trial, max_retries=0)(run_trial)
        pending = {task.remote(t, str((root / t.name).resolve()), sweep.eval_seeds, sweep.eval_tier,
                               sweep.cpus_per_trial): t for t in todo}
        log(f"[sweep] {len(todo)} trial(s) on {'this machine, ' + str(workers) + ' workers' if local else 'the cluster'}")
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                t = pending.pop(ready[0])
                res = ray.get(ready[0])
                results[t.name] = res
                log(f"[sweep] {t.name}: {res['status']}"
                    + (f", success {res['metrics']['success_rate']:.1%}" if res["status"] == "done" else
                       f" ({res.get('error')})") + f", {res['wall_s']} s; {len(pending)} to go")
                write_table(root, [results[x.name] for x in sweep.trials if x.name in results])
        finally:
            ray.shutdown()
    ordered = [results[t.name] for t in sweep.trials]
    write_table(root, ordered)
    return ordered
