"""`harvest demo`: harvest simulated scenes with the controller against the emulated hardware.

Starts the two JAKA emulators, the gripper firmware on a CAN bus and the camera server in this
process, connects the controller through its real interfaces (TCP, CAN, camera socket), runs the
shipped ONNX policy, and writes a JSON report and a picture of one harvest. The operator's
dashboard (`harvest dashboard`, when its extra is installed) shows the run live: its address is
printed first; the token for its controls is in OUT/dashboard.token.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import secrets
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from controller.expert import hint_policy
from controller.robot_model import DEFAULT_MODEL
from rig.hil import SimulatedRig, score, summarise_hil, truss_totals
from sim import MODELS
from sim.scenebank import load_or_sample


def load_demo_policy(spec: str):
    """`shipped` (models/policy-decoupled.onnx, checked), `hint` / `goal-hint` (the scripted
    baselines) or a path."""
    from controller.runtime import OnnxPolicy

    if spec == "hint":
        return hint_policy(), {"policy": "ik-hint scripted controller"}
    if spec == "goal-hint":
        return hint_policy("goal", "goal"), {"policy": "goal-hint scripted controller"}
    path = MODELS / "policy-decoupled.onnx" if spec == "shipped" else Path(spec)
    pol = OnnxPolicy(path)  # refuses a missing, corrupt or foreign model (ModelError)
    return pol, {"policy": str(path.name), "policy_sha256": pol.card.get("sha256")}


def load_demo_segmenter(spec: str):
    """`shipped` (models/segmenter.onnx, checked), `truth` (the simulator's mask) or a path."""
    if spec == "truth":
        return None, {"mask_source": "simulator ground-truth mask"}
    from controller.segmentation import OnnxSegmenter

    path = MODELS / "segmenter.onnx" if spec == "shipped" else Path(spec)
    seg = OnnxSegmenter(path)  # refuses a missing, corrupt or foreign model (ModelError)
    return seg, {"mask_source": f"segmenter {path.name}", "segmenter_sha256": seg.card.get("sha256")}


def start_dashboard(out: Path) -> tuple[subprocess.Popen | None, str]:
    """`harvest dashboard` on this run's records and live folder (port 8090, or a free one when
    that is taken); (process or None, what to print)."""
    if importlib.util.find_spec("fastapi") is None or importlib.util.find_spec("uvicorn") is None:
        return None, "dashboard: not installed (pip install '.[dashboard]')"
    token = out / "dashboard.token"
    if not token.exists():
        token.write_text(secrets.token_urlsafe(24) + "\n")
        token.chmod(0o600)
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", 8090))
        except OSError:
            s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "harvest", "dashboard", "--records", str(out / "records.sqlite"),
                             "--status-dir", str(out / "live"), "--token-file", str(token), "--port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return proc, f"dashboard: http://127.0.0.1:{port}/ (controls token: {token})"


MODES = ("truss", "fruit")


def run_demo(episodes: int, out: Path, start_seed: int = 1_000_000, policy: str = "shipped",
             segmenter: str = "shipped", mode: str = "truss") -> dict:
    """`mode` "truss": one greenhouse truss a scene, every ripe fruit of it (truss physics,
    `TrussHarvester`); "fruit": one fruit a `simple` scene (`Harvester`)."""
    from tqdm import tqdm

    if mode not in MODES:
        raise ValueError(f"--mode: {mode!r} is not one of {', '.join(MODES)}")
    truss = mode == "truss"

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out.mkdir(parents=True, exist_ok=True)
    pol, models = load_demo_policy(policy)
    seg, seg_info = load_demo_segmenter(segmenter)
    models.update(seg_info)
    scenes = load_or_sample(list(range(start_seed, start_seed + episodes)), tier="greenhouse" if truss else "simple",
                            progress=True)
    from controller.controls import ControlChannel, ServiceControls
    from controller.records import RecordStore
    from controller.status import LiveStatus, attach

    store = RecordStore(out / "records.sqlite")
    dashboard, line = start_dashboard(out)
    print(line, file=sys.stderr, flush=True)
    rig = SimulatedRig(render_process=truss)  # a truss's looks are taken while the tomato arm moves
    records, pictured = [], False
    t0 = time.perf_counter()
    live = controls = None
    try:
        harvester = rig.connect_controller(pol, models=models, segment=seg, truss=truss)
        controls = ServiceControls(ControlChannel(out / "live" / "controls.sqlite")).start()
        controls.harvester = harvester
        live = LiveStatus(out / "live", arms=rig._controller[0], controls=controls).start()
        for h in logging.getLogger().handlers:  # the console keeps showing warnings only; the page the rest
            h.setLevel(max(h.level, logging.WARNING))
        logging.getLogger("controller").addHandler(live.handler)
        logging.getLogger("controller").setLevel(logging.INFO)
        attach(harvester, live)
        live.set(service="running")
        for k, scene in enumerate(tqdm(scenes, desc="harvest", unit="scene")):
            while controls.paused:  # the dashboard's "pause after this fruit" / "home now"
                live.set(service="paused")
                time.sleep(0.1)
            live.set(service="running")
            harvester.home_requested = False
            rig.load(scene)
            time.sleep(0.1)  # let the feeds report the new pose
            if truss:
                res = harvester.harvest_truss(f"truss-{scene.seed}")
                for a in res.fruits:
                    live.attempt_finished(a)
                store.add_truss({**res.__dict__, "fruits": [dict(a.__dict__) for a in res.fruits]})
                rec = score_truss(rig, res)
                records.append(rec)
                if not pictured and (rec["truss"]["picked"] or k == episodes - 1):
                    _picture_truss(rig, scene, res, out / "harvest.png", rec)
                    pictured = True
                continue
            att = harvester.harvest(f"scene-{scene.seed}")
            live.attempt_finished(att)
            rec = score(rig, att)
            records.append(rec)
            store.add({**rec, "outcome": "success" if rec["success"] else "failed"})
            if not pictured and (att.trace or k == episodes - 1):  # a picture even if no attempt moved
                _picture(rig, scene, att, out / "harvest.png", rec)
                pictured = True
    finally:
        for part in (live, controls):
            if part is not None:
                part.close()
        rig.close()
        store.close()
        if dashboard is not None:
            dashboard.terminate()
            dashboard.wait(timeout=10)
            print(f"dashboard stopped with the demo; to look at its records again: harvest dashboard --records "
                  f"{out / 'records.sqlite'} --status-dir {out / 'live'}", file=sys.stderr)
    report = summarise_trusses(records, time.perf_counter() - t0) if truss else \
        summarise_hil(records, time.perf_counter() - t0)
    report.update(models)
    report["mode"] = mode
    report["scenes"] = f"{start_seed}:{episodes}"
    report["dashboard"] = line
    (out / "episodes.json").write_text(json.dumps(records, indent=1, default=str))
    return report


def score_truss(rig: SimulatedRig, res) -> dict:
    """One truss as the rig saw it (`SimulatedRig.truss_tally`: the truth) beside what the
    controller says of it."""
    return {"scene_id": res.truss_id, "outcome": res.outcome, "end_cause": res.end_cause,
            "seconds": res.seconds, "truss": rig.truss_tally() or {},
            "attempts": [{"success": a.outcome == "success", "failure_state": a.failure_state,
                          "failure_cause": a.failure_cause, "timings": a.timings, "target": a.target,
                          "loop": a.loop} for a in res.fruits]}


def summarise_trusses(records: list[dict], wall_s: float) -> dict:
    """The demo's report in truss mode: the fruit attempts as `summarise_hil` gives them
    (episodes = attempts, their success rate, failures by cause, loop timing), and per truss the
    ripe fruits, picked, unripe picked, dropped, and the seconds per picked fruit (from the
    controller's first look to both arms home)."""
    report = summarise_hil([a for r in records for a in r["attempts"]], wall_s)
    per_fruit = [r["seconds"] / r["truss"]["ripe_picked"] for r in records if r["truss"].get("ripe_picked")]
    report.update({
        "trusses": len(records), **truss_totals([r["truss"] for r in records]),
        "seconds_per_fruit_median": float(np.median(per_fruit)) if per_fruit else None,
        "truss_outcomes": {o: sum(r["outcome"] == o for r in records) for o in sorted({r["outcome"] for r in records})},
    })
    return report


def _camera_view(ax, scene, title: str) -> None:
    """The scene as the rig's camera sees it before the harvest, on the matplotlib axes `ax`."""
    from sim.camera import CameraConfig, render
    from sim.world import HarvestWorld

    w = HarvestWorld()
    w.load_scene(scene)
    frame = render(w, CameraConfig())
    w.close()
    ax.imshow(frame.rgb)
    ax.set_title(title)
    ax.axis("off")


def _picture_truss(rig: SimulatedRig, scene, res, path: Path, rec: dict) -> None:
    """The camera's view of the truss before the harvest, and in 3-D the peduncle, each fruit
    (picked, left ripe, left unripe) and both TCPs' paths over every attempt."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 4.2))
    _camera_view(fig.add_subplot(1, 2, 1), scene, f"camera view, truss of scene {scene.seed}")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    kin = rig.kin
    # the roles the harvester gave the arms (its last try at the first fruit's; the truss keeps them)
    tomato_arm = next((a.tomato_arm for a in reversed(res.fruits) if a.tomato_arm), scene.tomato_arm)
    for k, arm in enumerate(("left", "right")):
        role = "tomato" if arm == tomato_arm else "branch"
        for i, a in enumerate(res.fruits):
            if not a.trace:
                continue
            p = kin.tcp(arm, np.array(a.trace)[:, 6 * k: 6 * k + 6])[:, :3, 3]
            ax3.plot(p[:, 0], p[:, 1], p[:, 2], color="tab:red" if role == "tomato" else "tab:green", lw=1,
                     label=f"{arm} arm TCP ({role})" if i == 0 else None)
    ped = np.array(scene.truss.peduncle)
    ax3.plot(ped[:, 0], ped[:, 1], ped[:, 2], color="darkgreen", lw=3, label="peduncle")
    picked, ripe_ones = set(rec["truss"].get("picked", [])), set(scene.truss.ripe())
    for i, f in enumerate(scene.truss.fruits):
        ripe = i in ripe_ones
        style = dict(marker="x", color="black", s=60) if i in picked else \
            dict(marker="o", color="red" if ripe else "tab:olive", s=60)
        ax3.scatter(*f.center, **style)
    ax3.scatter([], [], marker="x", color="black", label="picked")
    ax3.scatter([], [], marker="o", color="red", label="left (ripe)")
    ax3.scatter([], [], marker="o", color="tab:olive", label="left (not ripe)")
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.legend(fontsize=7)
    t = rec["truss"]
    ax3.set_title(f"{t.get('ripe_picked', 0)} of {t.get('ripe', 0)} ripe fruits picked, {res.seconds:.0f} s "
                  f"({res.outcome}: {res.end_cause})"[:70], fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _picture(rig: SimulatedRig, scene, att, path: Path, rec: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q = np.array(att.trace) if att.trace else DEFAULT_MODEL.home_dual()[None, :]  # it never left home
    kin = rig.kin
    fig = plt.figure(figsize=(11, 4.2))
    _camera_view(fig.add_subplot(1, 2, 1), scene, f"camera view, scene {scene.seed}")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    for k, arm in enumerate(("left", "right")):
        p = kin.tcp(arm, q[:, 6 * k: 6 * k + 6])[:, :3, 3]
        role = "tomato" if arm == (att.tomato_arm or scene.tomato_arm) else "branch"  # as the harvester gave them
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], color="tab:red" if role == "tomato" else "tab:green",
                 label=f"{arm} arm TCP ({role})")
    ax3.scatter(*scene.tomato_center, color="red", s=80)
    b = np.array([scene.branch_start, scene.branch_end])
    ax3.plot(b[:, 0], b[:, 1], b[:, 2], color="darkgreen", lw=3)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.legend(fontsize=7)
    ax3.set_title(("harvested" if rec["success"] else f"failed: {rec.get('failure_cause')}")[:60])
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
