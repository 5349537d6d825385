"""Demonstrations for SAC+BC: IK-hint (or planned) episodes into the replay buffer, behaviour
cloning of the actor, and DAgger rounds labelled by the IK-hint expert."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch as th
from stable_baselines3 import SAC

from controller.seeds import VALIDATION_SEEDS
from sim.env import DualArmHarvestEnv, EnvConfig, RobustConfig

if TYPE_CHECKING:
    from sim.run_args import TrainArgs


def training_seed_range(args: TrainArgs) -> tuple[int, int]:
    """The scene seeds a run trains on: its pool, or the whole training range."""
    return (0, args.scene_pool) if args.scene_pool else (0, VALIDATION_SEEDS[0])


def training_env(args: TrainArgs, robust: bool) -> DualArmHarvestEnv:
    """An environment of the run's tier over its training scenes (the pool from the scene cache,
    sampled once), with or without the training randomisation."""
    from sim.scenebank import load_or_sample

    lo, hi = training_seed_range(args)
    scenes = load_or_sample(list(range(lo, hi)), tier=args.tier, progress=True) if args.scene_pool else None
    cfg = EnvConfig(layout=args.layout, tier=args.tier, seed_range=(lo, hi),
                    robust=RobustConfig.training() if robust else RobustConfig(), residual=args.residual,
                    route=args.route)
    return DualArmHarvestEnv(cfg, scenes=scenes)


class PlanExpert:
    """The scene's straight approach (`sampler.plan`: joint-space line from home to the pre-grasp,
    then both TCPs along their approach lines) as an expert at any state: the step towards the
    path's point `lookahead` steps past the nearest one (joint space), in action units, role order.
    A scene without such a path (one certified by RRT-Connect) falls back to the IK hint."""

    def __init__(self, env: DualArmHarvestEnv, lookahead: int = 2) -> None:
        self.env, self.lookahead = env, lookahead
        self.path = env.sampler.plan(env.scene)  # the scene stays loaded in the env's world
        env.world.set_joints(env.q)
        self._hint = hint_expert(env)
        self._k = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        env = self.env
        if self.path is None:
            return self._hint(obs)
        # nearest point at or after the last one matched (the path does not double back)
        window = self.path[self._k:]
        self._k += int(np.argmin(np.abs(window - env.q).max(axis=1)))
        target = self.path[min(self._k + self.lookahead, len(self.path) - 1)]
        step = (target - env.q) / env.task.dq_max
        step /= max(1.0, float(np.abs(step).max()))  # scaled as a whole: clipping a joint would bend the way
        return env.obs_builder.to_role_order(step, env.tomato_arm).astype(np.float32)


def hint_expert(env: DualArmHarvestEnv, source: str = "hint"):
    """A scripted expert the observation carries (obs → action): the IK hint, or the goal hint."""
    idx = env.obs_builder.layout.expert_indices(source)
    return lambda obs: np.asarray(obs, np.float32)[idx]


def expert_for(env: DualArmHarvestEnv, source: str):
    """The demonstrator of the episode `env` has just reset: "hint", "goal" or "plan" (obs → action).
    In a residual environment the goal hint is the base itself: its correction is zero."""
    if env.cfg.residual:
        return lambda obs: np.zeros(12, np.float32)
    return PlanExpert(env) if source == "plan" else hint_expert(env, source)


def fill_demos(model: SAC, args: TrainArgs, n_episodes: int) -> tuple[int, list]:
    """Step an env along demonstrations and add the transitions to the replay buffer.

    Half the episodes run in the ideal simulator, half with the training randomisation, so the
    demonstrations cover what the policy will see.
    """
    rng = np.random.default_rng(args.seed + 12345)
    pending: list[tuple] = []
    envs = [training_env(args, robust=False), training_env(args, robust=True)]
    for ep in range(n_episodes):
        env = envs[ep % 2]
        seed = int(rng.integers(*training_seed_range(args)))
        obs, _ = env.reset(seed=seed, options={"scene_seed": seed})
        expert = expert_for(env, args.demo_source)
        for _ in range(env.task.max_steps):
            a = expert(obs)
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
    action (`demo_source`: the IK hint, already in the observation, or the straight-approach plan),
    add those pairs to the demonstrations, clone again; repeat `dagger_rounds` times. The learner's
    own transitions go into the replay buffer too, so the critic sees the states the actor reaches.
    Returns the grown demonstration list."""
    rng = np.random.default_rng(args.seed + 54321)
    envs = [training_env(args, robust=False), training_env(args, robust=True)]
    actor = model.policy.actor
    for rnd in range(args.dagger_rounds):
        pending, successes = [], 0
        for ep in range(args.dagger_episodes):
            env = envs[ep % 2]
            seed = int(rng.integers(*training_seed_range(args)))
            obs, _ = env.reset(seed=seed, options={"scene_seed": seed})
            expert = expert_for(env, args.demo_source)
            for _ in range(env.task.max_steps):
                with th.no_grad():
                    a = actor.deterministic(th.as_tensor(obs[None], dtype=th.float32))[0].numpy()
                label = expert(obs)  # before the step: the expert's action in the state the learner is in
                nobs, r, term, trunc, info = env.step(a)
                pending.append((obs, nobs, a, r, term))
                demos.append((obs, nobs, label, r, term))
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
    return float(loss.detach())
