"""SAC training of the dual-arm approach policy (decoupled or MLP), with logs and checkpoints.

Run layout (`runs/<arch>-<preset>-<layout>-s<seed>/`):
  model.zip, replay.pkl, state.json   latest checkpoint (resumable with --resume)
  best.zip                            best validation success so far
  eval.csv                            one row per periodic evaluation (plot: curves.png)
  progress.csv, events.*              SB3 training logs (CSV and TensorBoard)
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from controller.seeds import VALIDATION_SEEDS
from sim.csvlog import append_row
from sim.demos import behaviour_clone, dagger, fill_demos, training_env
from sim.env import DualArmHarvestEnv, EnvConfig
from sim.evaluate import evaluate
from sim.networks import StructuredSACPolicy
from sim.run_args import RECIPES, TrainArgs
from sim.sacbc import WarmupSAC


def _make_env(args: TrainArgs, rank: int):
    def thunk():
        env = training_env(args, robust=args.robust)
        env.reset(seed=args.seed * 1000 + rank)
        return env

    return thunk


class TrainMonitor(BaseCallback):
    """Progress bar, periodic validation (eval.csv, curves.png, best.zip) and checkpoints."""

    def __init__(self, args: TrainArgs, run_dir: Path, total: int) -> None:
        super().__init__()
        self.args, self.run_dir, self.total = args, run_dir, total
        self.val_seeds = list(range(VALIDATION_SEEDS[0], VALIDATION_SEEDS[0] + args.eval_episodes))
        from sim.scenebank import load_or_sample

        scenes = load_or_sample(self.val_seeds, tier=args.tier, progress=True) if args.tier != "simple" else None
        self.eval_env = DualArmHarvestEnv(EnvConfig(layout=args.layout, tier=args.tier, residual=args.residual,
                                                    route=args.route),
                                          scenes=scenes)
        self.state_path = run_dir / "state.json"
        self.state = json.loads(self.state_path.read_text()) if self.state_path.exists() else {"best": -1.0, "wall_s": 0.0}
        self.t_start = time.time()
        self.wall0 = self.state["wall_s"]
        self._next_eval = self._next_ckpt = 0
        self.bar = None

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        n = self.model.num_timesteps
        self.bar = tqdm(total=self.total, initial=n, desc=self.args.run_name, unit="step", mininterval=5)
        self._next_eval = (n // self.args.eval_every + 1) * self.args.eval_every
        self._next_ckpt = (n // self.args.checkpoint_every + 1) * self.args.checkpoint_every

    def _on_step(self) -> bool:
        n = self.model.num_timesteps
        self.bar.update(n - self.bar.n)
        if n >= self._next_eval:
            self._next_eval += self.args.eval_every
            self._evaluate(n)
        if n >= self._next_ckpt:
            self._next_ckpt += self.args.checkpoint_every
            self.checkpoint(save_buffer=(n % (5 * self.args.checkpoint_every) == 0))
        return True

    def wall(self) -> float:
        return self.wall0 + time.time() - self.t_start

    def _evaluate(self, n: int) -> None:
        policy = self.model.policy
        layout = self.args.layout

        def act(obs):
            with th.no_grad():
                return policy.actor.deterministic(th.as_tensor(obs[None], dtype=th.float32))[0].numpy()

        res = evaluate(act, self.val_seeds, layout=layout, env=self.eval_env)
        row = {
            "step": n, "wall_s": round(self.wall(), 1), "success_rate": res["success_rate"],
            "collision_rate": res["collision_rate"], "timeout_rate": res["timeout_rate"],
            "err_tomato_mm": res["final_error_mm"]["tomato_arm"]["median"],
            "err_branch_mm": res["final_error_mm"]["branch_arm"]["median"],
            "orientation_ok": res["orientation_ok_fraction"],
        }
        append_row(self.run_dir / "eval.csv", row)
        for k, v in row.items():
            if k != "step" and v is not None:
                self.logger.record(f"eval/{k}", v)
        self.bar.write(f"[eval] step {n}: success {row['success_rate']:.2f} collision {row['collision_rate']:.2f} "
                       f"err {row['err_tomato_mm']:.0f}/{row['err_branch_mm']:.0f} mm")
        snap = self.run_dir / "snapshots"
        snap.mkdir(exist_ok=True)
        self.model.save(snap / f"model-{n}.zip")
        if res["success_rate"] > self.state["best"]:
            self.state["best"] = res["success_rate"]
            self.state["best_step"] = n
            self.model.save(self.run_dir / "best.zip")
        plot_curves(self.run_dir)

    def checkpoint(self, save_buffer: bool = True) -> None:
        self.model.save(self.run_dir / "model.zip")
        if save_buffer:
            self.model.save_replay_buffer(self.run_dir / "replay.pkl")
        self.state["wall_s"] = self.wall()
        self.state["steps"] = self.model.num_timesteps
        self.state["buffer_saved_at"] = self.model.num_timesteps if save_buffer else self.state.get("buffer_saved_at")
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.state, indent=2))
        os.replace(tmp, self.state_path)

    def _on_training_end(self) -> None:
        if self.bar:
            self.bar.close()


def plot_curves(run_dir: Path) -> None:
    """eval.csv → curves.png (success, collision and final error against steps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = run_dir / "eval.csv"
    if not path.exists():
        return
    rows = list(csv.DictReader(path.open()))
    if not rows:
        return
    x = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot(x, [float(r["success_rate"]) for r in rows], label="success")
    ax[0].plot(x, [float(r["collision_rate"]) for r in rows], label="collision")
    ax[0].set_ylim(0, 1)
    ax[0].set_xlabel("env steps")
    ax[0].legend()
    ax[1].plot(x, [float(r["err_tomato_mm"] or "nan") for r in rows], label="tomato arm")
    ax[1].plot(x, [float(r["err_branch_mm"] or "nan") for r in rows], label="branch arm")
    ax[1].set_yscale("log")
    ax[1].set_ylabel("median final error (mm)")
    ax[1].set_xlabel("env steps")
    ax[1].legend()
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    fig.savefig(run_dir / "curves.png", dpi=90)
    plt.close(fig)


def _configure(model: WarmupSAC, args: TrainArgs, venv) -> None:
    """The SAC+BC settings that are not saved in an SB3 checkpoint (set on new and resumed runs)."""
    model.critic_warmup = args.critic_warmup
    model.bc_alpha = args.bc_alpha
    model.actor_lr = args.actor_lr
    model.bc_filter = args.bc_filter
    model.bc_filter_margin = args.bc_filter_margin
    if args.bc_replay and args.residual:
        model.zero_label = True
    elif args.bc_replay:
        model.hint_idx = venv.envs[0].obs_builder.layout.expert_indices("goal" if args.demo_source == "goal" else "hint")


def train(args: TrainArgs) -> Path:
    """Train (or resume) one run; returns the run directory."""
    if args.preset not in RECIPES:
        raise ValueError(f"unknown preset {args.preset!r}; expected one of {sorted(RECIPES)}")
    t_run = time.time()
    if args.arch not in ("decoupled", "mlp"):
        raise ValueError(f"unknown architecture {args.arch!r}; expected decoupled or mlp")
    if args.demo_source == "goal" and args.layout not in ("goal", "obstacle"):
        raise ValueError("--demo-source goal needs --layout goal or obstacle (only they carry the goal hint)")
    if args.route and args.layout not in ("goal", "obstacle"):
        raise ValueError("--route routes the goal hint: it needs --layout goal or obstacle")
    if args.residual and args.demo_source != "goal":
        raise ValueError("--residual corrects the goal hint: it needs --demo-source goal")
    th.set_num_threads(args.threads)
    run_dir = Path(args.runs) / args.run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    venv = DummyVecEnv([_make_env(args, i) for i in range(args.n_envs)])
    ckpt = run_dir / "model.zip"
    if args.resume and ckpt.exists():
        model = WarmupSAC.load(ckpt, env=venv, device="cpu")
        _configure(model, args, venv)
        saved = json.loads((run_dir / "arch.json").read_text())
        recipe = saved.get("recipe", saved["preset"])
        if saved["arch"] != args.arch or saved["layout"] != args.layout or recipe != args.preset \
                or saved.get("tier", "simple") != args.tier:
            raise ValueError(f"checkpoint in {run_dir} is {saved}, not {args.arch}/{args.preset}/{args.layout}")
        if (run_dir / "replay.pkl").exists():
            model.load_replay_buffer(run_dir / "replay.pkl")
        if (run_dir / "demos.npz").exists() and args.bc_steps:
            d = np.load(run_dir / "demos.npz")
            model.demo_obs = th.as_tensor(d["obs"], dtype=th.float32)
            model.demo_act = th.as_tensor(d["act"], dtype=th.float32)
        reset = False
    elif ckpt.exists():
        raise ValueError(f"{run_dir} already holds a run; pass --resume to continue it or remove it")
    else:
        model = WarmupSAC(
            StructuredSACPolicy, venv,
            policy_kwargs=dict(arch=args.arch, layout=args.layout, preset=args.net, net_arch=[],
                               residual=args.residual),
            learning_rate=args.learning_rate, buffer_size=args.buffer_size, batch_size=args.batch_size,
            learning_starts=0 if args.bc_steps else 2_000, tau=0.005, gamma=0.99, train_freq=1,
            gradient_steps=args.gradient_steps,
            ent_coef=args.ent_fixed if args.ent_fixed is not None else f"auto_{args.ent_init}", target_entropy=-12.0,
            seed=args.seed, device="cpu", verbose=0,
        )
        _configure(model, args, venv)
        (run_dir / "arch.json").write_text(json.dumps(
            {"arch": args.arch, "preset": args.net, "recipe": args.preset, "layout": args.layout, "seed": args.seed,
             "tier": args.tier, "residual": args.residual},
            indent=2))
        (run_dir / "train_args.json").write_text(json.dumps(asdict(args), indent=2))
        if args.demos:
            n, demos = fill_demos(model, args, args.demos)
            print(f"[demos] {n} {args.demo_source} demonstration transitions in the replay buffer", flush=True)
            if args.bc_steps:
                loss = behaviour_clone(model, demos, args.bc_steps, args.seed)
                print(f"[bc] actor initialised by behaviour cloning: {args.bc_steps} updates, loss {loss:.4f}",
                      flush=True)
                if args.dagger_rounds:
                    demos = dagger(model, args, demos, log=lambda m: print(m, flush=True))
                model.set_demos(demos)
            np.savez_compressed(run_dir / "demos.npz", obs=np.stack([d[0] for d in demos]),
                                act=np.stack([d[2] for d in demos]))
        reset = True
    model.set_logger(configure(str(run_dir), ["csv", "tensorboard"]))
    monitor = TrainMonitor(args, run_dir, args.steps)
    if reset:  # demonstrations, behaviour cloning and DAgger happen before the monitored SAC phase
        monitor.state["pretrain_s"] = round(time.time() - t_run, 1)
    remaining = max(0, args.steps - model.num_timesteps)
    if remaining:
        model.learn(total_timesteps=remaining, callback=monitor, reset_num_timesteps=reset, log_interval=10)
    monitor.checkpoint(save_buffer=True)
    plot_curves(run_dir)
    venv.close()
    return run_dir
