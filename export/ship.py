"""Ship a trained policy: checkpoint → models/policy-<arch>.pt and .onnx, each with its card.

The card records how it was trained (command, seed, steps, wall time, which checkpoint), on what
(scene seed ranges), its measured metrics (held-out scenes at 0 and 5 mm target noise, for the
torch original and the ONNX file) and its SHA-256.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

from controller.runtime import card_path, sha256_file
from controller.seeds import HELD_OUT, TRAIN_SEEDS, VALIDATION_SEEDS
from controller.signing import write_signed_card
from sim import MODELS
from sim.policies import save_actor


def _metrics_summary(res: dict) -> dict:
    keep = ("episodes", "success_rate", "collision_rate", "timeout_rate", "final_error_mm", "theta_deg", "d_mm",
            "orientation_ok_fraction", "steps", "wall_s", "seeds", "target_noise_mm", "setup_ms_per_episode",
            "routes")
    return {k: res[k] for k in keep if k in res}


def ship_policy(run_dir: Path, checkpoint: str = "best.zip", out_dir: Path = MODELS, evaluate_seeds=None,
                noises_mm=(0.0, 5.0)) -> dict:
    """Write the .pt and .onnx of the run's checkpoint into `out_dir` and evaluate both."""
    from controller.runtime import OnnxPolicy
    from export.policy import export_policy, parity, random_observations
    from sim.evaluate import evaluate
    from sim.policies import TorchActorPolicy

    run_dir = Path(run_dir)
    arch_info = json.loads((run_dir / "arch.json").read_text())
    state = json.loads((run_dir / "state.json").read_text())
    actor = TorchActorPolicy.from_checkpoint(run_dir / checkpoint)
    arch, preset, layout = arch_info["arch"], arch_info["preset"], arch_info["layout"]
    tier = arch_info.get("tier", "simple")
    name = f"policy-{arch}"
    out_dir.mkdir(parents=True, exist_ok=True)
    pt = out_dir / f"{name}.pt"
    save_actor(actor.net, pt, arch, layout, preset, residual=actor.residual)
    import csv
    import re

    steps, wall = state["steps"], state["wall_s"]
    m = re.search(r"model-(\d+)\.zip$", checkpoint)
    if m:  # a periodic snapshot: its step and the wall time of that step's evaluation row
        steps = int(m.group(1))
        for row in csv.DictReader((run_dir / "eval.csv").open()):
            if int(row["step"]) == steps:
                wall = float(row["wall_s"])
    elif checkpoint == "best.zip":
        steps = state.get("best_step", steps)
    val = {}
    if (run_dir / "eval.csv").exists():
        for row in csv.DictReader((run_dir / "eval.csv").open()):
            if int(row["step"]) == steps:
                val = {k: float(v) for k, v in row.items() if v not in ("", None) and k != "step"}
    from sim.run_args import train_command

    args_path = run_dir / "train_args.json"
    train_args = json.loads(args_path.read_text()) if args_path.exists() else {}
    command = (train_command(json.loads(args_path.read_text())) if args_path.exists() else
               f"harvest train --arch {arch} --preset {preset} --layout {layout} --seed {arch_info['seed']} --steps {steps}")
    trained = {
        "command": command,
        "shipped_step": steps,
        "seed": arch_info["seed"],
        "steps": steps,
        "wall_s": round(wall, 1),
        "wall_s_total": round(wall + state.get("pretrain_s", 0.0), 1),
        "checkpoint": checkpoint,
        "validation_at_checkpoint": val,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip() + ", 2 CPU cores, no GPU",
        "algorithm": (("Residual policy: the actor learns a correction on the goal hint, executed as clip(goal hint "
                       f"+ {train_args.get('residual')} x correction, -1, 1). " if train_args.get("residual") else "")
                      + "SAC (stable-baselines3 2.9.2) + behaviour-cloning regularisation (SAC+BC): "
                      f"{train_args.get('demo_source', 'hint')} demonstrations in the replay buffer, BC "
                      "initialisation, DAgger rounds, critic warm-up, then "
                      "SAC actor updates with the BC term"
                      + (" where the critic rates the teacher's action at least as high as the actor's (Q filter)"
                         if train_args.get("bc_filter") else "")
                      + "; sensing/actuation randomisation (sim/env.py "
                      "RobustConfig.training). See docs/training.md."),
    }
    seeds = evaluate_seeds or list(range(HELD_OUT[0], HELD_OUT[0] + HELD_OUT[1]))
    pool = train_args.get("scene_pool") or 0
    data = {"tier": tier,
            "training_scenes": f"seeds 0..{pool - 1:,} (a pool of {pool})" if pool else
            f"seeds {TRAIN_SEEDS[0]:,}..{TRAIN_SEEDS[1] - 1:,}",
            "validation_scenes": f"seeds {VALIDATION_SEEDS[0]:,}..{VALIDATION_SEEDS[0] + 49:,} (50, during training)",
            "held_out_scenes": f"seeds {seeds[0]:,}..{seeds[-1]:,} ({len(seeds)})"}
    torch_pol = TorchActorPolicy(pt)
    recorded: list = []

    def recording(obs):
        if len(recorded) < 10_000:
            recorded.append(obs.copy())
        return torch_pol(obs)

    # scored as the service runs it: a policy trained on the routed goal hint follows the route
    route = bool(train_args.get("route"))
    data["route"] = route
    metrics = {}
    for n in noises_mm:
        res = evaluate(recording, seeds, layout=layout, target_noise=n / 1000.0, progress=True, tier=tier,
                       route=route)
        metrics[f"target_noise_{n:g}mm"] = _metrics_summary(res)
    card = {"name": name, "arch": arch, "preset": preset, "layout": layout, "trained": trained, "data": data,
            "metrics": metrics, "sha256": sha256_file(pt), "written": time.strftime("%Y-%m-%d %H:%M:%S")}
    write_signed_card(card_path(pt), card)

    onnx_path = out_dir / f"{name}.onnx"
    onnx_card = {k: v for k, v in card.items() if k not in ("sha256", "metrics")}
    onnx_card["torch_metrics"] = metrics
    export_policy(pt, onnx_path, onnx_card)
    import numpy as np

    par = {"random": parity(pt, onnx_path, random_observations(layout, 10_000, seed=1)),
           "recorded": parity(pt, onnx_path, np.array(recorded))}
    ort_pol = OnnxPolicy(onnx_path)
    onnx_metrics = {}
    for n in noises_mm[:1]:  # the ONNX file against its torch original at 0 mm
        res = evaluate(ort_pol, seeds, layout=layout, target_noise=n / 1000.0, progress=True, tier=tier,
                       route=route)
        onnx_metrics[f"target_noise_{n:g}mm"] = _metrics_summary(res)
    full = json.loads(onnx_path.with_suffix(".json").read_text())
    full["onnx_metrics"] = onnx_metrics
    full["parity"] = par
    write_signed_card(card_path(onnx_path), full)
    return {"pt": str(pt), "onnx": str(onnx_path), "torch": metrics, "onnx_metrics": onnx_metrics, "parity": par}
