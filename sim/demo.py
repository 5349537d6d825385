"""`harvest demo` on the simulator alone: sample scenes, render the camera, approach, report.

This is the foundation's demo: it runs the approach in the kinematic simulator with the shipped
decoupled policy when one is in models/ (otherwise the IK demonstration planner, and it says
so), renders each scene's RGB-D frame and writes a JSON report and a picture.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from sim.camera import CameraConfig, render, write_frame
from sim.env import DualArmHarvestEnv, EnvConfig
from sim.evaluate import run_episode, summarise


def _planner(env: DualArmHarvestEnv):
    try:
        from sim.policies import load_policy

        policy, layout, label = load_policy("decoupled")
        return policy, layout, label
    except (FileNotFoundError, ValueError) as exc:
        print(f"[demo] no usable shipped policy ({exc}); using the IK demonstration planner")
        return None, "relative", "ik-demonstration"


def run_demo(episodes: int, out: Path, start_seed: int = 1_000_000) -> dict:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    policy, layout, label = _planner(None)
    env = DualArmHarvestEnv(EnvConfig(layout=layout))
    cam = CameraConfig()
    records, t0 = [], time.perf_counter()
    for i in tqdm(range(episodes), desc="harvest", unit="scene"):
        seed = start_seed + i
        env.reset(options={"scene_seed": seed})
        frame = render(env.world, cam)
        write_frame(frame, out / f"scene_{seed}", extra={"scene": env.scene.to_dict()})
        if policy is None:
            actions = iter(env.demo_actions())
            act = lambda obs, it=actions: next(it, np.zeros(12))  # noqa: E731
        else:
            act = policy
        rec = run_episode(env, act, seed)
        records.append(rec)
        if i == 0:
            _picture(env, frame, out / "harvest.png", rec)
    report = summarise(records, time.perf_counter() - t0)
    report["planner"] = label
    report["failures_by_cause"] = _causes(records)
    report["note"] = "kinematic simulator only; the hardware-in-the-loop demo replaces this when the controller lands"
    (out / "episodes.json").write_text(json.dumps(records, indent=1))
    env.close()
    return report


def _causes(records: list[dict]) -> dict:
    out: dict[str, int] = {}
    for r in records:
        if r["success"]:
            continue
        cause = "collision" if r["collision"] else "timeout" if r["timeout"] else "orientation"
        out[cause] = out.get(cause, 0) + 1
    return out


def _picture(env: DualArmHarvestEnv, frame, path: Path, rec: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = env.trace
    fig = plt.figure(figsize=(11, 4.2))
    ax = fig.add_subplot(1, 2, 1)
    ax.imshow(frame.rgb)
    ax.set_title(f"camera view, scene {rec['seed']}")
    ax.axis("off")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    for key, color in (("tcp_tomato", "tab:red"), ("tcp_branch", "tab:green")):
        p = np.array([m[key] for m in tr])
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], color=color, label=key.replace("tcp_", "") + " arm TCP")
    s = env.scene
    ax3.scatter(*s.tomato_center, color="red", s=80)
    b = np.array([s.branch_start, s.branch_end])
    ax3.plot(b[:, 0], b[:, 1], b[:, 2], color="darkgreen", lw=3)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.legend(fontsize=7)
    ax3.set_title("success" if rec["success"] else "failed")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
