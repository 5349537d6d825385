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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sim.csvlog import append_row
from sim.env import VALIDATION_SEEDS, DualArmHarvestEnv, EnvConfig, RobustConfig
from sim.evaluate import evaluate
from sim.networks import PRESETS, StructuredSACPolicy


@dataclass
class TrainArgs:
    arch: str = "decoupled"
    preset: str = "cpu"
    layout: str = "relative"
    seed: int = 0
    steps: int = 300_000
    resume: bool = False
    runs: str = "runs"
    n_envs: int = 2
    demos: int = 200  # IK-demonstration episodes put in the replay buffer before learning
    eval_every: int = 20_000  # env steps between validation runs
    eval_episodes: int = 50
    checkpoint_every: int = 10_000
    robust: bool = True
    learning_rate: float = 5e-4
    batch_size: int = 128
    buffer_size: int = 1_000_000
    gradient_steps: int = 1
    threads: int = 1
    demo_source: str = "hint"  # "hint": the IK-hint controller; "plan": the sampler's IK path
    bc_steps: int = 15000  # behaviour-cloning updates of the actor on the demonstrations (0 = none)
    critic_warmup: int = 10_000  # env steps during which only the critic learns (actor lr 0)
    ent_init: float = 0.02  # initial entropy coefficient (auto-tuned afterwards)
    bc_alpha: float = 0.05  # weight of the |Q|-normalised SAC actor loss against the BC error
    actor_lr: float | None = None  # actor learning rate once the critic warm-up ends (None: learning_rate)
    bc_replay: bool = False  # BC term also on the SAC batch itself, labelled by the hint in each observation
    ent_fixed: float | None = None  # a fixed entropy coefficient instead of auto-tuning
    dagger_rounds: int = 0  # DAgger rounds after behaviour cloning (learner rollouts labelled by the hint)
    dagger_episodes: int = 100  # learner episodes per DAgger round

    @property
    def run_name(self) -> str:
        return f"{self.arch}-{self.preset}-{self.layout}-s{self.seed}"


def _make_env(args: TrainArgs, rank: int):
    def thunk():
        robust = RobustConfig.training() if args.robust else RobustConfig()
        env = DualArmHarvestEnv(EnvConfig(layout=args.layout, robust=robust))
        env.reset(seed=args.seed * 1000 + rank)
        return env

    return thunk


class WarmupSAC(SAC):
    """SAC with two additions for learning from demonstrations (SAC+BC, after TD3+BC):

    - the actor's learning rate is 0 for the first `critic_warmup` env steps, so the critic learns the
      value of the behaviour-cloned policy before the actor follows its gradient;
    - the actor loss is the SAC loss normalised by the mean |Q| of the batch, times `bc_alpha`, plus
      the mean squared error between tanh(mean) and the demonstrated action on a demo batch.
    Critic, target networks and the entropy coefficient are updated exactly as in SAC.
    """

    critic_warmup: int = 0
    bc_alpha: float = 2.5
    actor_lr: float | None = None
    demo_obs: th.Tensor | None = None
    demo_act: th.Tensor | None = None
    hint_idx: list[int] | None = None  # set: BC also on the replay batch, labelled by the observation's IK hint

    def _update_learning_rate(self, optimizers) -> None:
        super()._update_learning_rate(optimizers)
        frozen = self.num_timesteps < self.critic_warmup
        for g in self.actor.optimizer.param_groups:
            if frozen:
                g["lr"] = 0.0
            elif self.actor_lr is not None:
                g["lr"] = self.actor_lr

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        from stable_baselines3.common.utils import polyak_update
        from torch.nn import functional as F

        if self.demo_obs is None:
            return super().train(gradient_steps, batch_size)
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        actor_frozen = self.num_timesteps < self.critic_warmup
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            actions_pi, log_prob = self.actor.action_log_prob(data.observations)
            log_prob = log_prob.reshape(-1, 1)
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                if not actor_frozen:  # a frozen actor cannot meet the entropy target; do not chase it
                    ent_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                    self.ent_coef_optimizer.zero_grad()
                    ent_loss.backward()
                    self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            with th.no_grad():
                next_a, next_logp = self.actor.action_log_prob(data.next_observations)
                next_q = th.cat(self.critic_target(data.next_observations, next_a), dim=1).min(dim=1, keepdim=True)[0]
                next_q = next_q - ent_coef * next_logp.reshape(-1, 1)
                target_q = data.rewards + (1 - data.dones) * self.gamma * next_q
            current = self.critic(data.observations, data.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            if not actor_frozen:
                q_pi = th.cat(self.critic(data.observations, actions_pi), dim=1).min(dim=1, keepdim=True)[0]
                lam = self.bc_alpha / q_pi.abs().mean().detach().clamp(min=1e-3)
                idx = th.randint(0, len(self.demo_obs), (batch_size,))
                mean, _ = self.actor.net(self.demo_obs[idx])
                bc = th.mean((th.tanh(mean) - self.demo_act[idx]) ** 2)
                if self.hint_idx is not None:  # the expert's label is known in every state the actor visits
                    label = data.observations[:, self.hint_idx].clamp(-1.0, 1.0)
                    mean_b, _ = self.actor.net(data.observations)
                    bc = 0.5 * bc + 0.5 * th.mean((th.tanh(mean_b) - label) ** 2)
                actor_loss = lam * (ent_coef * log_prob - q_pi).mean() + bc
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()
                self.logger.record("train/bc_loss", float(bc))
                self.logger.record("train/actor_loss", float(actor_loss))
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
            self.logger.record("train/critic_loss", float(critic_loss))
            self.logger.record("train/ent_coef", float(ent_coef))
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def set_demos(self, demos: list) -> None:
        self.demo_obs = th.as_tensor(np.stack([d[0] for d in demos]), dtype=th.float32)
        self.demo_act = th.as_tensor(np.stack([d[2] for d in demos]), dtype=th.float32)


def fill_demos(model: SAC, args: TrainArgs, n_episodes: int) -> tuple[int, list]:
    """Step an env along demonstrations and add the transitions to the replay buffer.

    Half the episodes run in the ideal simulator, half with the training randomisation, so the
    demonstrations cover what the policy will see.
    """
    rng = np.random.default_rng(args.seed + 12345)
    pending: list[tuple] = []
    envs = [DualArmHarvestEnv(EnvConfig(layout=args.layout)),
            DualArmHarvestEnv(EnvConfig(layout=args.layout, robust=RobustConfig.training()))]
    hint_idx = envs[0].obs_builder.layout.hint_indices
    for ep in range(n_episodes):
        env = envs[ep % 2] if args.demo_source == "hint" else envs[0]
        seed = int(rng.integers(0, VALIDATION_SEEDS[0]))
        obs, _ = env.reset(seed=seed, options={"scene_seed": seed})
        plan = iter(env.demo_actions()) if args.demo_source == "plan" else None
        for _ in range(env.task.max_steps):
            a = next(plan, None) if plan is not None else np.asarray(obs)[hint_idx]
            if a is None:
                break
            a = np.asarray(a, dtype=np.float32)
            nobs, r, term, trunc, info = env.step(a)
            pending.append((obs, nobs, a, r, term))
            obs = nobs
            if term or trunc:
                break
    for env in envs:
        env.close()
    return _add_transitions(model, pending), pending


def dagger(model: SAC, args: TrainArgs, demos: list, log=print) -> list:
    """DAgger (Ross et al. 2011): run the cloned actor, label every state it visits with the expert's
    action (the IK hint, already in the observation), add those pairs to the demonstrations, clone
    again; repeat `dagger_rounds` times. The learner's own transitions go into the replay buffer too,
    so the critic sees the states the actor reaches. Returns the grown demonstration list."""
    rng = np.random.default_rng(args.seed + 54321)
    envs = [DualArmHarvestEnv(EnvConfig(layout=args.layout)),
            DualArmHarvestEnv(EnvConfig(layout=args.layout, robust=RobustConfig.training()))]
    hint_idx = envs[0].obs_builder.layout.hint_indices
    actor = model.policy.actor
    for rnd in range(args.dagger_rounds):
        pending, successes = [], 0
        for ep in range(args.dagger_episodes):
            env = envs[ep % 2]
            seed = int(rng.integers(0, VALIDATION_SEEDS[0]))
            obs, _ = env.reset(seed=seed, options={"scene_seed": seed})
            for _ in range(env.task.max_steps):
                with th.no_grad():
                    a = actor.deterministic(th.as_tensor(obs[None], dtype=th.float32))[0].numpy()
                nobs, r, term, trunc, info = env.step(a)
                pending.append((obs, nobs, a, r, term))
                demos.append((obs, nobs, np.asarray(obs)[hint_idx].astype(np.float32), r, term))
                obs = nobs
                if term or trunc:
                    successes += int(bool(info.get("is_success")))
                    break
        _add_transitions(model, pending)
        loss = behaviour_clone(model, demos, max(1, args.bc_steps // 2), args.seed + rnd + 1)
        log(f"[dagger] round {rnd + 1}/{args.dagger_rounds}: learner success {successes}/{args.dagger_episodes}, "
            f"{len(demos)} labelled states, BC loss {loss:.4f}")
    for env in envs:
        env.close()
    return demos


def _add_transitions(model: SAC, pending: list) -> int:
    """Append (obs, next_obs, action, reward, terminal) tuples to the replay buffer, n_envs at a time."""
    buf, n, added = model.replay_buffer, model.n_envs, 0
    for i in range(0, len(pending) - n + 1, n):
        chunk = pending[i: i + n]
        buf.add(
            np.stack([c[0] for c in chunk]), np.stack([c[1] for c in chunk]), np.stack([c[2] for c in chunk]),
            np.array([c[3] for c in chunk], dtype=np.float32), np.array([c[4] for c in chunk]),
            [{} for _ in chunk],
        )
        added += n
    return added


def behaviour_clone(model: SAC, demos: list, steps: int, seed: int, log_std: float = -1.6) -> float:
    """Fit the actor's tanh(mean) to the demonstrated actions (MSE) and its log-std to `log_std`."""
    actor = model.policy.actor
    obs = th.as_tensor(np.stack([d[0] for d in demos]), dtype=th.float32)
    act = th.as_tensor(np.stack([d[2] for d in demos]), dtype=th.float32)
    opt = th.optim.Adam(actor.net.parameters(), lr=1e-3)
    sched = th.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps), eta_min=5e-5)
    g = th.Generator().manual_seed(seed)
    loss = th.tensor(0.0)
    for _ in range(steps):
        idx = th.randint(0, len(obs), (256,), generator=g)
        mean, ls = actor.net(obs[idx])
        loss = th.mean((th.tanh(mean) - act[idx]) ** 2) + 0.1 * th.mean((ls - log_std) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return float(loss)


class TrainMonitor(BaseCallback):
    """Progress bar, periodic validation (eval.csv, curves.png, best.zip) and checkpoints."""

    def __init__(self, args: TrainArgs, run_dir: Path, total: int) -> None:
        super().__init__()
        self.args, self.run_dir, self.total = args, run_dir, total
        self.eval_env = DualArmHarvestEnv(EnvConfig(layout=args.layout))
        self.val_seeds = list(range(VALIDATION_SEEDS[0], VALIDATION_SEEDS[0] + args.eval_episodes))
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
    if args.bc_replay:
        model.hint_idx = venv.envs[0].obs_builder.layout.hint_indices


def train(args: TrainArgs) -> Path:
    """Train (or resume) one run; returns the run directory."""
    if args.preset not in PRESETS:
        raise ValueError(f"unknown preset {args.preset!r}; expected one of {sorted(PRESETS)}")
    t_run = time.time()
    if args.arch not in ("decoupled", "mlp"):
        raise ValueError(f"unknown architecture {args.arch!r}; expected decoupled or mlp")
    th.set_num_threads(args.threads)
    run_dir = Path(args.runs) / args.run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    venv = DummyVecEnv([_make_env(args, i) for i in range(args.n_envs)])
    ckpt = run_dir / "model.zip"
    if args.resume and ckpt.exists():
        model = WarmupSAC.load(ckpt, env=venv, device="cpu")
        _configure(model, args, venv)
        saved = json.loads((run_dir / "arch.json").read_text())
        if saved["arch"] != args.arch or saved["layout"] != args.layout or saved["preset"] != args.preset:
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
            policy_kwargs=dict(arch=args.arch, layout=args.layout, preset=args.preset, net_arch=[]),
            learning_rate=args.learning_rate, buffer_size=args.buffer_size, batch_size=args.batch_size,
            learning_starts=0 if args.bc_steps else 2_000, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=args.gradient_steps,
            ent_coef=args.ent_fixed if args.ent_fixed is not None else f"auto_{args.ent_init}", target_entropy=-12.0, seed=args.seed, device="cpu", verbose=0,
        )
        _configure(model, args, venv)
        (run_dir / "arch.json").write_text(json.dumps(
            {"arch": args.arch, "preset": args.preset, "layout": args.layout, "seed": args.seed}, indent=2))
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


def train_command(a: dict) -> str:
    """The `harvest train` command line that reproduces a run from its train_args.json."""
    d = TrainArgs()
    flags = {"arch": "--arch", "preset": "--preset", "layout": "--layout", "seed": "--seed", "steps": "--steps",
             "n_envs": "--n-envs", "demos": "--demos", "eval_every": "--eval-every", "eval_episodes": "--eval-episodes",
             "demo_source": "--demo-source", "bc_steps": "--bc-steps", "critic_warmup": "--critic-warmup",
             "bc_alpha": "--bc-alpha", "dagger_rounds": "--dagger-rounds", "dagger_episodes": "--dagger-episodes",
             "actor_lr": "--actor-lr", "ent_fixed": "--ent-fixed"}
    parts = ["harvest train", f"--arch {a['arch']}", f"--preset {a['preset']}", f"--layout {a['layout']}",
             f"--seed {a['seed']}", f"--steps {a['steps']}"]
    for k, flag in flags.items():
        if k in ("arch", "preset", "layout", "seed", "steps") or k not in a:
            continue
        if a[k] != getattr(d, k) and a[k] is not None:
            parts.append(f"{flag} {a[k]}")
    if a.get("bc_replay"):
        parts.append("--bc-replay")
    if not a.get("robust", True):
        parts.append("--no-robust")
    return " ".join(parts)


def load_actor(path: str | Path):
    """Load a trained SAC zip and return its StructuredActor (eval mode)."""
    model = SAC.load(path, device="cpu", custom_objects={"policy_class": StructuredSACPolicy})
    actor = model.policy.actor
    actor.eval()
    return actor, model.policy

