"""`harvest compare`: the shipped DRL policies, the scripted controllers and RRT-Connect on the same scenes.

Every method runs in the same environment (the ideal simulator, the policies' 300-step horizon,
the same collision pairs and success definition), so the figures are comparable. Compute is the
summed inference time over an episode for the policies, and the planning time for RRT.
Writes JSON (`{"methods": {...}}`), a Markdown table and a picture of one scene's paths.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from controller.stats import summarise as summarise_values
from sim import MODELS
from sim.env import DualArmHarvestEnv, EnvConfig
from sim.evaluate import run_episode, summarise
from sim.rrt import RRTConnectPlanner

METHODS = ("decoupled", "mlp", "hint", "goal-hint", "rrt", "rrt-constrained")
POLICIES = ("decoupled", "mlp", "hint", "goal-hint")  # methods that act from the observation


class PathReplay:
    """A 'policy' that replays a joint path (n, 12) as role-ordered actions, then holds still."""

    def __init__(self, env: DualArmHarvestEnv, path: np.ndarray | None) -> None:
        self.actions = [] if path is None else list(env.obs_builder.path_to_actions(path, env.tomato_arm))
        self.k = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        a = self.actions[self.k] if self.k < len(self.actions) else np.zeros(12)
        self.k += 1
        return np.clip(a, -1.0, 1.0)


class PlannedReplay:
    """RRT-Connect as a policy (`harvest eval --policy rrt|rrt-constrained`): on an episode's first
    step it plans the scene of `env` (that time counts as the episode's inference), then replays it."""

    def __init__(self, env: DualArmHarvestEnv, constrained: bool, time_limit: float = 5.0) -> None:
        self.env = env
        self.planner = RRTConnectPlanner(env.sampler, env.task, time_limit=time_limit, constrained=constrained)
        self._replay: PathReplay | None = None
        self.statuses: dict[str, int] = {}

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.env.steps == 0:  # a new episode
            plan = self.planner.plan(self.env.scene)
            self.env.world.set_joints(self.env.q)  # planning moved the world's arms
            self.statuses[plan.status] = self.statuses.get(plan.status, 0) + 1
            self._replay = PathReplay(self.env, plan.path)
        return self._replay(obs)


def _method_summary(records: list[dict], compute_ms: list[float], wall: float, extra: dict | None = None) -> dict:
    out = summarise(records, wall)
    out["theta_max_deg"] = max((max(r["theta_deg"]) for r in records if r["theta_deg"]), default=None)
    out["d_max_mm"] = max((max(r["d_mm"]) for r in records if r["d_mm"]), default=None)
    out["compute_ms_per_scene"] = summarise_values(compute_ms)
    out.update(extra or {})
    return out


def compare(seeds: list[int], rrt_time_limit: float = 5.0, methods=METHODS, progress: bool = True,
            picture_seed: int | None = None, tier: str = "simple") -> tuple[dict, dict]:
    """Run each method on every seed; returns (report, traces of the pictured seed)."""
    from tqdm import tqdm

    from controller.expert import hint_policy
    from controller.runtime import OnnxPolicy
    from sim.scenebank import load_or_sample

    scenes = load_or_sample(seeds, progress=progress, tier=tier)
    envs: dict[str, DualArmHarvestEnv] = {}

    def env_for(layout: str) -> DualArmHarvestEnv:
        """One environment per observation layout, over the same scenes."""
        if layout not in envs:
            envs[layout] = DualArmHarvestEnv(EnvConfig(layout=layout, tier=tier), scenes=scenes)
        return envs[layout]

    picture_seed = seeds[0] if picture_seed is None else picture_seed
    report: dict = {"seeds": f"{seeds[0]}:{len(seeds)}", "episodes": len(seeds), "tier": tier, "methods": {},
                    "environment": "ideal simulator, 300-step horizon, Δmax 1°/step at 30 Hz, same success rule"}
    traces: dict = {}
    for method in methods:
        records, compute, statuses = [], [], {}
        t0 = time.perf_counter()
        if method in ("decoupled", "mlp"):
            policy = OnnxPolicy(MODELS / f"policy-{method}.onnx")
            env = env_for(policy.layout)
        elif method in ("hint", "goal-hint"):
            policy = hint_policy("relative", "hint") if method == "hint" else hint_policy("goal", "goal")
            env = env_for(policy.layout)
        else:
            env = env_for("relative")
            planner = RRTConnectPlanner(env.sampler, env.task, time_limit=rrt_time_limit,
                                        constrained=(method == "rrt-constrained"))
        for seed in tqdm(seeds, desc=f"compare {method}", disable=not progress, mininterval=5):
            if method in POLICIES:
                rec = run_episode(env, policy, seed)
                compute.append(1000 * rec["inference_s"])
            else:
                env.reset(seed=seed, options={"scene_seed": seed})
                plan = planner.plan(env.scene)
                statuses[plan.status] = statuses.get(plan.status, 0) + 1
                compute.append(1000 * plan.planning_s)
                rec = run_episode(env, PathReplay(env, plan.path), seed)
                rec["plan_status"] = plan.status
                if plan.path is None:
                    rec["success"] = False
            records.append(rec)
            if seed == picture_seed:
                traces[method] = {"tomato": np.array([m["tcp_tomato"] for m in env.trace]),
                                  "branch": np.array([m["tcp_branch"] for m in env.trace]),
                                  "violation": np.array([(m["zone_tomato"] and not m["ok_tomato"]) or
                                                         (m["zone_branch"] and not m["ok_branch"]) for m in env.trace]),
                                  "success": rec["success"]}
        extra = {"plan_status": statuses, "rrt_time_limit_s": rrt_time_limit} if statuses else {}
        report["methods"][method] = _method_summary(records, compute, time.perf_counter() - t0, extra)
    for env in envs.values():
        env.close()
    report["picture_seed"] = picture_seed
    return report, traces


def markdown_table(report: dict) -> str:
    rows = ["| method | success | collision | orientation ok (last 10 cm) | θ max (°) | final error tomato / branch, median (mm) "
            "| steps, median | joint path, median (rad) | compute per scene, median / p95 (ms) |",
            "|---|---|---|---|---|---|---|---|---|"]
    for name, m in report["methods"].items():
        fe = m["final_error_mm"]
        ok = "—" if m["orientation_ok_fraction"] is None else f"{100 * m['orientation_ok_fraction']:.1f} %"
        th = "—" if m["theta_max_deg"] is None else f"{m['theta_max_deg']:.1f}"
        c = m["compute_ms_per_scene"]
        rows.append(
            f"| {name} | {100 * m['success_rate']:.1f} % | {100 * m['collision_rate']:.1f} % | {ok} | {th} | "
            f"{fe['tomato_arm']['median']:.1f} / {fe['branch_arm']['median']:.1f} | {m['steps']['median']:.0f} | "
            f"{m['joint_path_rad']['median']:.2f} | {c['median']:.1f} / {c['p95']:.1f} |")
    return "\n".join(rows) + "\n"


def picture(report: dict, traces: dict, scene, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    colours = {"decoupled": "tab:blue", "mlp": "tab:orange", "hint": "tab:olive", "goal-hint": "tab:cyan",
               "rrt": "tab:purple", "rrt-constrained": "tab:gray"}
    for method, tr in traces.items():
        for role, ls in (("tomato", "-"), ("branch", "--")):
            p = tr[role]
            ax.plot(p[:, 0], p[:, 1], p[:, 2], ls, color=colours.get(method, "k"), lw=1.5,
                    label=f"{method} ({role} arm){'' if tr['success'] else ' ✗'}" if role == "tomato" else None)
        if method == "rrt" and tr["violation"].any():
            v = tr["violation"]
            for role in ("tomato", "branch"):
                p = tr[role][v]
                ax.scatter(p[:, 0], p[:, 1], p[:, 2], color="red", marker="x", s=25,
                           label="RRT outside θ ≤ 10° / d ≤ 10 mm" if role == "tomato" else None)
    u, v = np.mgrid[0:2 * np.pi:20j, 0:np.pi:10j]
    c, r = np.array(scene.tomato_center), scene.tomato_radius
    ax.plot_wireframe(c[0] + r * np.cos(u) * np.sin(v), c[1] + r * np.sin(u) * np.sin(v), c[2] + r * np.cos(v),
                      color="red", lw=0.3)
    b = np.array([scene.branch_start, scene.branch_end])
    ax.plot(b[:, 0], b[:, 1], b[:, 2], color="darkgreen", lw=4, label="branch")
    pts = np.vstack([tr[r] for tr in traces.values() for r in ("tomato", "branch")] + [b])
    ax.set_box_aspect(np.ptp(pts, axis=0) + 1e-3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"scene {scene.seed}: TCP paths (solid: tomato arm, dashed: branch arm)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_compare(seeds: list[int], json_path: Path, rrt_time_limit: float = 5.0, tier: str = "simple") -> dict:
    from sim.scenebank import load_or_sample

    report, traces = compare(seeds, rrt_time_limit, tier=tier)
    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    md = markdown_table(report)
    json_path.with_suffix(".md").write_text(
        f"Scenes {report['seeds']} ({report['episodes']}, tier {tier}), "
        f"`harvest compare --tier {tier} --seeds {report['seeds']}`\n\n" + md)
    scene = next(s for s in load_or_sample(seeds, tier=tier) if s.seed == report["picture_seed"])
    picture(report, traces, scene, json_path.with_suffix(".png"))
    json_path.write_text(json.dumps(report, indent=2) + "\n")
    report["files"] = {"json": str(json_path), "markdown": str(json_path.with_suffix(".md")),
                       "picture": str(json_path.with_suffix(".png"))}
    print(md)
    return report

