"""Evaluate a policy on fixed scene seeds with the metrics of method.md."""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from controller.expert import close_in_action
from controller.stats import summarise as summarise_values
from controller.task import other_arm
from sim.env import DualArmHarvestEnv, EnvConfig

Policy = Callable[[np.ndarray], np.ndarray]  # observation (n,) float32 -> action (12,) in [-1, 1]


def close_in(env: DualArmHarvestEnv, radius: float, max_steps: int = 15) -> dict:
    """After the policy's success: the controller's Jacobian close-in (`controller.expert`), i.e.
    the IK hint for each arm still farther than `radius` (m) from its observed target, until both
    are inside or `max_steps`; reports whether it touched anything and where the TCPs ended."""
    b = env.obs_builder
    roles = {"tomato": env.tomato_arm, "branch": other_arm(env.tomato_arm)}
    seen = {arm: env.observed_targets()[role] for role, arm in roles.items()}
    info, steps = {}, 0
    while steps < max_steps:
        a, inside = close_in_action(b, env.q, seen, radius)
        if inside:
            break
        _, _, _, _, info = env.step(b.to_role_order(a, env.tomato_arm))
        steps += 1
        if info["collision"]:
            break
    m = env.measure(env.q)
    return {"steps": steps, "contact": bool(info.get("collision", False)), "contacts": info.get("contacts", []),
            "final_error_mm": {"tomato_arm": 1000 * m["dist_tomato"], "branch_arm": 1000 * m["dist_branch"]}}


def run_episode(env: DualArmHarvestEnv, policy: Policy, seed: int, target_noise: float = 0.0,
                timer: list | None = None, close_in_radius: float | None = None) -> dict:
    """One episode on scene `seed`; returns its per-episode record (with the controller's close-in
    after a success when `close_in_radius` (m) is given)."""
    obs, info = env.reset(seed=seed, options={"scene_seed": seed, "target_noise": target_noise})
    done, steps, infer = False, 0, env.setup_s  # the observation's set-up counts
    while not done:
        t0 = time.perf_counter()
        action = policy(obs)
        infer += time.perf_counter() - t0
        obs, _, term, trunc, info = env.step(action)
        steps += 1
        done = term or trunc
    tr = env.trace
    zone_t = [m["theta"] for m in tr if m["zone_tomato"]]
    zone_d = [m["d_line"] for m in tr if m["zone_branch"]]
    ok_steps = sum(m["ok_tomato"] for m in tr if m["zone_tomato"]) + sum(m["ok_branch"] for m in tr if m["zone_branch"])
    zone_steps = len(zone_t) + len(zone_d)
    q_path = float(getattr(env, "joint_path", 0.0))
    return {
        "seed": seed,
        "success": bool(info["is_success"]),
        "collision": bool(info["collision"]),
        "contacts": info["contacts"],
        "timeout": (not term) and trunc,
        "final_error_mm": {"tomato_arm": 1000 * info["dist_tomato"], "branch_arm": 1000 * info["dist_branch"]},
        "theta_deg": [math.degrees(v) for v in zone_t],
        "d_mm": [1000 * v for v in zone_d],
        "orientation_ok_steps": int(ok_steps),
        "zone_steps": int(zone_steps),
        "steps": steps,
        "joint_path_rad": q_path,
        "inference_s": infer,
        "tomato_arm": info["tomato_arm"],
        "close_in": close_in(env, close_in_radius) if close_in_radius and info["is_success"] else None,
        "setup_s": env.setup_s,
        "routes": route_kinds(env),
    }


def route_kinds(env: DualArmHarvestEnv) -> dict[str, str] | None:
    """By role, how this episode's goal hint went round the plant (`controller.route.Route.kind`;
    "none" where no clear route was found); None when the hint does not route."""
    goal = env.obs_builder.goal
    if goal is None or goal.route_spec is None:
        return None
    roles = {"tomato": env.tomato_arm, "branch": other_arm(env.tomato_arm)}
    return {role: (goal.routes[arm].kind if goal.routes.get(arm) is not None else "none")
            for role, arm in roles.items() if arm in goal.routes}


def summarise(records: list[dict], wall_s: float) -> dict:
    n = len(records)
    thetas = [v for r in records for v in r["theta_deg"]]
    ds = [v for r in records for v in r["d_mm"]]
    zone = sum(r["zone_steps"] for r in records)
    return {
        "episodes": n,
        "success_rate": sum(r["success"] for r in records) / n,
        "collision_rate": sum(r["collision"] for r in records) / n,
        "timeout_rate": sum(r["timeout"] for r in records) / n,
        "final_error_mm": {
            "tomato_arm": summarise_values([r["final_error_mm"]["tomato_arm"] for r in records]),
            "branch_arm": summarise_values([r["final_error_mm"]["branch_arm"] for r in records]),
        },
        "theta_deg": summarise_values(thetas),
        "d_mm": summarise_values(ds),
        "orientation_ok_fraction": (sum(r["orientation_ok_steps"] for r in records) / zone) if zone else None,
        "steps": summarise_values([r["steps"] for r in records]),
        "joint_path_rad": summarise_values([r["joint_path_rad"] for r in records]),
        "inference_ms_per_episode": summarise_values([1000 * r["inference_s"] for r in records]),
        "wall_s": wall_s,
        "failed_seeds": [r["seed"] for r in records if not r["success"]][:50],
        "setup_ms_per_episode": summarise_values([1000 * r["setup_s"] for r in records]),
        **_route_summary(records),
        **_close_in_summary(records),
    }


def _route_summary(records: list[dict]) -> dict:
    """How often each arm's route was direct, turned, via or not found (`route_kinds`), and the
    success rate of the episodes where either arm left its direct line."""
    routed = [r for r in records if r.get("routes")]
    if not routed:
        return {}
    kinds = {role: {} for role in ("tomato", "branch")}
    for r in routed:
        for role, kind in r["routes"].items():
            kinds[role][kind] = kinds[role].get(kind, 0) + 1
    detour = [r for r in routed if any(k != "direct" for k in r["routes"].values())]
    return {"routes": {"by_role": kinds, "episodes_off_the_direct_line": len(detour),
                       "success_rate_off_the_direct_line": (sum(r["success"] for r in detour) / len(detour))
                       if detour else None}}


def _close_in_summary(records: list[dict]) -> dict:
    ci = [(r["seed"], r["close_in"]) for r in records if r.get("close_in")]
    if not ci:
        return {}
    return {"close_in": {
        "after_successes": len(ci), "contacts": sum(c["contact"] for _, c in ci),
        "contact_seeds": [s for s, c in ci if c["contact"]], "steps": summarise_values([c["steps"] for _, c in ci]),
        "final_error_mm": {k: summarise_values([c["final_error_mm"][k] for _, c in ci]) for k in ("tomato_arm", "branch_arm")}}}


def evaluate(policy: Policy, seeds: list[int], layout: str = "relative", target_noise: float = 0.0,
             env: DualArmHarvestEnv | None = None, progress: bool = False,
             close_in_radius: float | None = None, tier: str = "simple", route: bool = False) -> dict:
    """Run `policy` deterministically on every seed of `tier` (ideal simulator + optional target noise);
    `route`: the goal hint goes around the plant (`EnvConfig.route`)."""
    own = env is None
    if env is None:
        from sim.scenebank import load_or_sample

        env = DualArmHarvestEnv(EnvConfig(layout=layout, tier=tier, route=route),
                                scenes=load_or_sample(seeds, progress=progress, tier=tier))
    t0 = time.perf_counter()
    it = seeds
    if progress:
        from tqdm import tqdm

        it = tqdm(seeds, desc="eval", unit="scene")
    records = [run_episode(env, policy, s, target_noise, close_in_radius=close_in_radius) for s in it]
    out = summarise(records, time.perf_counter() - t0)
    out["target_noise_mm"] = 1000 * target_noise
    out["seeds"] = f"{seeds[0]}:{len(seeds)}"
    out["tier"] = env.cfg.tier
    if own:
        env.close()
    return out
