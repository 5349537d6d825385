"""Pick success on trusses with and without the branch arm holding (the in-process rig).

`python -m rig.truss_bench --seeds 1000000:10 --json out/truss-bench.json` harvests the same
scenes twice through `SimulatedRig` (JAKA emulators over TCP, gripper firmware on CAN, the camera
socket; truss dynamics from `sim.truss`): once with `HarvestConfig.stabilize` on, once off, and
prints one JSON object: success rate and failures by cause per condition, the truss physics'
step rate and the CPU time its thread used. `--physics-only`: the same pick in the physics alone
(jaws at each scene's IK goal; no controller, no timing). `--scenes greenhouse|cluttered` picks
from that tier's own trusses (the default), `--scenes hand` from `simple` scenes with a hand-built
truss (`sim.truss.hand_truss`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from rig.demo import load_demo_policy
from rig.hil import SimulatedRig, hil_harvest_config, score, summarise_hil


def truss_scenes(seeds: list[int], source: str = "greenhouse") -> tuple[list, str]:
    """The scenes to pick from and where they came from (`source`: greenhouse | cluttered, the
    scene tier's own trusses; hand: `simple` scenes with `sim.truss.hand_truss`)."""
    from sim.scenebank import load_or_sample

    if source == "hand":
        from sim.truss import hand_truss

        return [hand_truss(s) for s in load_or_sample(seeds)], "simple scenes + sim.truss.hand_truss"
    return load_or_sample(seeds, tier=source), f"{source} tier"


def run(seeds: list[int], policy: str = "shipped", source: str = "greenhouse") -> dict:
    scenes, source = truss_scenes(seeds, source)
    pol, models = load_demo_policy(policy)
    rig = SimulatedRig()
    out: dict = {"seeds": f"{seeds[0]}:{len(seeds)}", "scenes": source, "policy": models.get("policy"),
                 "conditions": {}}
    try:
        for stabilize in (True, False):
            cfg = hil_harvest_config(stabilize=stabilize)
            # the shared 2-core machine renders and segments slowly; pick success, not timing, is measured here
            cfg.timeouts["PERCEIVE"] = 15.0
            cfg.safety = dataclasses.replace(cfg.safety, max_perception_age=15.0)
            h = rig.connect_controller(pol, models, config=cfg)
            h.camera.timeout = 6.0  # renders take 1-3 s on this shared 2-core machine (the client allows 2 s)
            records, t0 = [], time.monotonic()
            steps0, cpu0 = 0, rig.truss_cpu_s
            for s in scenes:
                rig.load(s)
                try:  # the camera server's first render of a plant is slow on a busy machine
                    h.camera.get_frame()
                except Exception:  # noqa: BLE001 - a warm-up only; the attempt perceives afresh
                    pass
                att = h.harvest(f"truss-{s.seed}-{'held' if stabilize else 'free'}")
                rec = score(rig, att)
                records.append({k: rec.get(k) for k in ("scene_id", "success", "failure_state", "failure_cause",
                                                        "controller_cause", "truss", "loop")})
                steps0 += rig.physics.steps if rig.physics else 0
            summary = summarise_hil(records, time.monotonic() - t0)
            summary["attempts"] = [{k: r[k] for k in ("scene_id", "success", "failure_cause", "truss")}
                                   for r in records]
            wall = time.monotonic() - t0
            summary["physics"] = {"steps": steps0, "steps_per_s_of_wall": steps0 / wall,
                                  "cpu_fraction_of_one_core": (rig.truss_cpu_s - cpu0) / wall}
            out["conditions"]["stabilize" if stabilize else "no-stabilize"] = summary
            rig._controller[0].leave_servo()
            rig._controller[0].close()
            rig._controller[1].close()
            rig._controller[2].close()
            del rig._controller
    finally:
        rig.close()
    return out


def physics_only(seeds: list[int], source: str = "greenhouse") -> dict:
    """The pick in the truss physics alone, with and without the branch held: jaws placed at each
    scene's IK goal (no controller, no timing), closed to what lies between them, the DETACH
    bend-and-pull over 0.5 s, then 5 cm of retreat along the approach. Success: the target's
    pedicel broke with the fruit in the hand."""
    import numpy as np

    from controller.kinematics import DualArmKinematics
    from sim.truss import PULL_M, TWIST_RAD, TrussPhysics

    scenes, source = truss_scenes(seeds, source)
    kin, idx = DualArmKinematics(), {"left": 0, "right": 1}
    out: dict = {"seeds": f"{seeds[0]}:{len(seeds)}", "scenes": source, "conditions": {}}
    for hold in (True, False):
        causes: dict[str, int] = {}
        ok, steps, cpu = 0, 0, 0.0
        for s in scenes:
            q = np.array(s.goal_q)
            tcp = {g: kin.tcp(a, q[6 * idx[a]: 6 * idx[a] + 6]) for g, a in (("tomato", s.tomato_arm),
                                                                              ("branch", s.branch_arm))}
            t0 = time.process_time()
            with TrussPhysics(s, grippers=("tomato", "branch")) as ph:
                w = {"tomato": 0.12, "branch": 0.12}
                ph.step(tcp, w, 0.2)
                got = {g: ph.between_jaws(g) for g in ("tomato", "branch")}
                w = {g: (got[g][1] if got[g] else 0.0) for g in got}
                if not hold:
                    w["branch"] = 0.12
                ph.step(tcp, w, 0.2)
                kind = ph.grasp("tomato", force=20.0)
                if hold:
                    ph.grasp("branch", force=20.0)
                target = f"fruit:{s.truss.target}"
                if kind != target:
                    cause = "pinched leaf" if kind == "leaf" else "missed"
                else:
                    for k in range(1, 31):
                        a = k / 30
                        ph.step(tcp, w, 1 / 60, {"tomato": TWIST_RAD * a}, {"tomato": PULL_M * a})
                    for k in range(1, 31):
                        ph.step(tcp, w, 1 / 60, {"tomato": TWIST_RAD}, {"tomato": PULL_M + 0.05 * k / 30})
                    held = ph.holding("tomato") == target and s.truss.target in ph.detached
                    cause = None if held else "slipped" if ph.slipped["tomato"] else "not detached"
                steps += ph.steps
            cpu += time.process_time() - t0
            if cause is None:
                ok += 1
            else:
                causes[cause] = causes.get(cause, 0) + 1
        out["conditions"]["stabilize" if hold else "no-stabilize"] = {
            "success_rate": ok / len(scenes), "failures_by_cause": causes,
            "physics_steps_per_cpu_s": steps / cpu if cpu else None}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rig.truss_bench")
    ap.add_argument("--seeds", default="1000000:10", help="START:COUNT held-out scene seeds")
    ap.add_argument("--policy", default="shipped", help="shipped | hint | goal-hint | PATH.onnx")
    ap.add_argument("--json", default=None, help="also write the result here")
    ap.add_argument("--physics-only", action="store_true", help="the pick in the truss physics alone (jaws at the "
                    "IK goal; no controller, no rig)")
    ap.add_argument("--scenes", default="greenhouse", choices=("greenhouse", "cluttered", "hand"),
                    help="a scene tier's own trusses, or hand: simple scenes + sim.truss.hand_truss")
    a = ap.parse_args(argv)
    start, count = (int(x) for x in a.seeds.split(":"))
    seeds = list(range(start, start + count))
    res = physics_only(seeds, a.scenes) if a.physics_only else run(seeds, a.policy, a.scenes)
    text = json.dumps(res, indent=2)
    print(text)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
