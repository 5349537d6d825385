"""Whole-truss harvest through the service as systemd runs it (`harvest bench truss`).

One truss per scene seed: `python -m rig --truss` (emulators, CAN grippers, camera, truss
physics) and the service with `harvest.mode = "truss"`. The rig's line per scene is the truth
(ripe fruits on the truss, which were picked, unripe ones picked, fruits dropped); the service's
records give the trusses' outcomes and the fruit attempts' causes. Time per fruit is a scene's
time, from the plant appearing to both arms home, over the ripe fruits it gave.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from controller.config import defaults
from rig.bench_hil import ServiceRig, loop_stats, run_scenes
from rig.hil import truss_totals


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)), "n": len(values)}


def render_wait(attempts: list[dict], start: float, end: float) -> float:
    """What the looks of the attempts that began between `start` and `end` (unix s) waited for
    the camera's frame (s)."""
    return sum((a.get("phases") or {}).get("frame_ms", 0.0) / 1e3 for a in attempts
               if start <= a["started"] <= end)


def state_medians(attempts: list[dict]) -> dict:
    """Median seconds per state of `attempts` (records' rows), split into first fruits (with a
    STABILIZE) and later ones; each with its count n."""
    out = {}
    for kind, rows in (("first", [a for a in attempts if "STABILIZE" in a["timings"]]),
                       ("later", [a for a in attempts if "STABILIZE" not in a["timings"]])):
        states = sorted({k for a in rows for k in a["timings"]}, key=lambda k: min(
            list(a["timings"]).index(k) for a in rows if k in a["timings"]))
        out[kind] = {"n": len(rows), **{k: round(float(np.median([a["timings"][k] for a in rows
                                                                    if k in a["timings"]])), 3) for k in states}}
    return out


#: s: the arms stay home this long before the rig moves to the next plant (a truss's first fruit
#: that fails is tried again from home: the arms set out again within a look, 1-3 s here)
HOME_DWELL_S = 6.0
#: s: the service's pause between trusses, longer than the dwell: the platform moves on to the
#: next truss while the arms rest, as in the greenhouse (one truss a stand). A shorter pause let
#: the service start on a neighbouring plant's truss where the one in front was bare, an attempt
#: the rig's static neighbours always stop.
BETWEEN_TRUSSES_S = HOME_DWELL_S + 1.0


def bench_truss(seeds: list[int], out_dir: Path, policy: Path, segmenter: Path | None, tier: str = "greenhouse",
                order: str = "top-down", stabilize: bool = True, scene_timeout: float = 100.0,
                progress: bool = True, return_speed_deg_s: float | None = None,
                home_speed_deg_s: float | None = None, look_ahead: bool = True,
                route: bool = True, policy_steps_per_cycle: int | None = None, preshape: bool = True,
                hold_first: bool = False) -> dict:
    """Harvest the truss of each seed of `tier` through the HIL stack; returns the report.
    `return_speed_deg_s`, `home_speed_deg_s`, `look_ahead`, `route`, `policy_steps_per_cycle`,
    `preshape`: the service's `harvest.return_speed_deg_s` and `harvest.home_speed_deg_s` (None:
    the schema's), `harvest.look_ahead`, `harvest.route`,
    `harvest.policy_steps_per_cycle` (None: the schema's), `harvest.preshape_jaws` and
    `harvest.hold_first`."""

    from controller.records import RecordStore, truss_summary

    t0 = time.monotonic()
    sr = ServiceRig(out_dir, (seeds[0], len(seeds)), policy, segmenter, scene_timeout=scene_timeout,
                    stabilize=stabilize, max_identical_failures=0, idle_s=BETWEEN_TRUSSES_S,
                    rig_args=("--tier", tier, "--truss", "--idle-timeout", "25", "--home-dwell",
                              str(HOME_DWELL_S), "--time-from-look"),
                    harvest={"mode": "truss", "truss_order": order, "look_ahead": look_ahead, "route": route,
                             "preshape_jaws": preshape, "hold_first": hold_first,
                             **({} if return_speed_deg_s is None else {"return_speed_deg_s": return_speed_deg_s}),
                             **({} if home_speed_deg_s is None else {"home_speed_deg_s": home_speed_deg_s}),
                             **({} if policy_steps_per_cycle is None else
                                {"policy_steps_per_cycle": policy_steps_per_cycle})})
    scenes = run_scenes(sr, len(seeds), "trusses", progress)
    store = RecordStore(sr.db)
    try:
        attempts, trusses = store.attempts(), store.trusses()
    finally:
        store.close()
    tallies = [s.get("truss") or {} for s in scenes]
    per_fruit = [s["s"] / t["ripe_picked"] for s, t in zip(scenes, tallies) if t.get("ripe_picked")]
    # the same less what the looks waited for the simulated camera's render (one frame period on
    # the robot): the frame waits of the attempts that began within each scene's time
    no_render = [(s["s"] - render_wait(attempts, s["started"], s["started"] + s["s"])) / t["ripe_picked"]
                 for s, t in zip(scenes, tallies) if t.get("ripe_picked") and "started" in s]
    fruit_cycle = [sum(a["timings"].values()) for a in attempts if a["outcome"] == "success"]
    ahead = [(a.get("phases") or {}).get("look_ahead") for a in attempts if a["timings"].get("PERCEIVE") is not None]
    report = {
        "seeds": f"{seeds[0]}:{len(seeds)}", "tier": tier, "order": order, "stabilize": stabilize,
        "return_speed_deg_s": return_speed_deg_s or defaults()["harvest"]["return_speed_deg_s"],
        "home_speed_deg_s": home_speed_deg_s or defaults()["harvest"]["home_speed_deg_s"],
        "look_ahead": look_ahead,
        "route": route,
        "preshape_jaws": preshape,
        "hold_first": hold_first,
        "policy_steps_per_cycle": policy_steps_per_cycle or defaults()["harvest"]["policy_steps_per_cycle"],
        "policy": str(policy), "segmenter": str(segmenter) if segmenter else "simulator mask",
        "trusses": len(scenes),
        **truss_totals(tallies),
        "seconds_per_fruit": _percentiles(per_fruit),
        "seconds_per_fruit_less_render_wait": _percentiles(no_render),
        "trusses_with_a_pick": sum(1 for t in tallies if t.get("ripe_picked")),
        "scenes_timed_out": sum(s["timed_out"] for s in scenes),
        "scenes_arms_homed_by_operator": sum(bool(s.get("operator_homed")) for s in scenes),
        "fruit_attempt_cycle_s": _percentiles(fruit_cycle),
        # of which each look waited for the simulated camera (a render here, one frame on the robot)
        "frame_wait_s": _percentiles([a["phases"]["frame_ms"] / 1000 for a in attempts
                                      if "frame_ms" in (a.get("phases") or {})]),
        # where a picked fruit's time went: the median of each state, for the first fruits of the
        # trusses (both arms set out) and for the later ones (the branch held)
        "state_s": state_medians([a for a in attempts if a["outcome"] == "success"]),
        # how the looks of the later fruits went: taken on the way to the bin, or why not
        "looks_ahead": {k: ahead.count(k) for k in sorted({str(v) for v in ahead})},
        "service_trusses": truss_summary(trusses),
        "wall_s": time.monotonic() - t0,
    }
    report.update(loop_stats(attempts))
    return report
