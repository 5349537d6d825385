"""Simulated hardware in the loop: the controller against the emulated robot over real interfaces.

On this machine: two JAKA emulators on loopback TCP sharing one PyBullet world, the two gripper
firmware nodes on a python-can bus, and a camera server rendering the scene. The controller
talks to them only through `JakaTcpDriver`, `EndEffectorClient` and `SocketCamera`.

The harness is the world's truth: it loads each scene, homes the arms between attempts, tells the
gripper firmware whether something lies between its jaws, takes the tomato out of the world once
detached, and scores the attempt against the true scene. A `simple` scene keeps the first rule:
the TCP within 2 cm of the true target holds, the firmware's DETACH timer picks. A scene with a
`Truss` runs `sim.truss.TrussPhysics` instead: the jaws hold what they really close on, DETACHING
twists the wrist, and the fruit is picked only when its pedicel broke with the fruit in the hand.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import uuid
from dataclasses import asdict

import numpy as np

from controller.camera import SocketCamera
from controller.drivers import DualArmDriver
from controller.endeffectors.bus import BusConfig, open_bus
from controller.endeffectors.client import EndEffectorClient
from controller.harvester import Attempt, HarvestConfig, Harvester
from controller.jaka.driver import JakaTcpDriver
from controller.kinematics import DualArmKinematics
from controller.perception import Localizer, warm_up
from controller.robot_model import DEFAULT_MODEL
from controller.safety import SafetyLimits
from controller.task import DEFAULT_TASK
from controller.truss_harvest import TrussHarvester
from firmware_stubs.gripper import GripperNode
from firmware_stubs.jaka import DualJakaEmulator, EmulatorConfig
from rig.camera_server import CAMERA_TIMEOUT_S, CameraServer
from sim.scene import Scene
from sim.truss import PULL_M, TWIST_RAD, TrussPhysics
from sim.world import HarvestWorld

_CLOSED_ON_SOMETHING = ("HOLDING", "DETACHING", "DETACHED")  # gripper states with the jaws on an object
ARMS = ("left", "right")  # each carries an end effector, its CAN node named for it

#: The simulated rig shares this machine's two cores (and, in-process, the GIL) with the emulators
#: and the renderer: it allows 6 cycles of state age, 10 missed cycles in a row (0.33 s), 0.25 rad of tracking
#: lag and 2 s from frame to approach; the robot PC keeps the config schema's defaults. Keys as in
#: the config's [safety].
HIL_SAFETY = {"max_state_age_s": 0.2, "max_consecutive_overruns": 10, "max_tracking_error_rad": 0.25,
              "max_perception_age_s": 2.0}


def hil_harvest_config(**kw) -> HarvestConfig:
    """The controller's settings on the simulated rig: the HIL safety limits, the rest default."""
    from controller.config import defaults

    return HarvestConfig(safety=SafetyLimits.from_config({**defaults()["safety"], **HIL_SAFETY}), **kw)


class SimulatedRig:
    """Everything on the robot's side of the interfaces, in this process."""

    def __init__(self, emulator_config: EmulatorConfig | None = None, bus: BusConfig | None = None,
                 ports: tuple[int, int, int, int] = (0, 0, 0, 0), camera_port: int = 0,
                 render_process: bool = False) -> None:
        """`render_process`: the camera renders in a child process (rig/camera_server.py), so frames
        taken while the arms move do not stall the emulators."""
        self.world = HarvestWorld()
        self.emu = DualJakaEmulator(ports=ports, collisions=self.world.collisions,
                                    config=emulator_config or EmulatorConfig(power_delay=0.1,
                                                                             feed_period=0.016)).start()
        self.bus_config = bus or BusConfig(channel=f"harvest-{uuid.uuid4().hex[:8]}")
        self.channel = self.bus_config.channel
        self._buses = [open_bus(self.bus_config) for _ in range(2)]
        # the same end effector on each arm, a node each; the controller says which takes the fruit
        self.grippers = {arm: GripperNode(bus, arm).start() for arm, bus in zip(ARMS, self._buses)}
        self.scene: Scene | None = None
        self._world_scene: Scene | None = None  # what the world and the camera show of it
        self.camera = CameraServer(self._camera_state, port=camera_port, render_process=render_process).start()
        self.kin = DualArmKinematics()
        self._stop = threading.Event()
        self.picked = False
        self._opened_on_scene = False
        self.physics: TrussPhysics | None = None  # the truss's dynamics (scenes with a truss)
        self.truss_events: dict = {}
        self.picked_fruits: list[int] = []  # the truss's fruits picked (pedicel broken, fruit in the hand)
        self.truss_cpu_s = 0.0  # CPU time the monitor thread spent on truss physics (s)
        self._phys_lock = threading.Lock()
        threading.Thread(target=self._monitor, name="rig-monitor", daemon=True).start()

    def _camera_state(self):
        with self.emu.shared.lock:
            scene, q = self._world_scene, self.emu.shared.q.copy()
        return self._as_it_hangs(scene), q

    def _as_it_hangs(self, scene: Scene | None) -> Scene | None:
        """What the camera sees of `scene`: with truss physics, the truss as it hangs now (fruits
        where the physics has them, the peduncle as it bends) without the fruits picked or
        dropped; otherwise `scene` itself. The same object while nothing moved by a millimetre."""
        ph = self.physics
        if scene is not None and ph is None and self.picked:  # picked: the tomato is in the bin, out of view
            if getattr(self, "_hangs_key", None) != id(scene):
                self._hangs_key, self._hangs = id(scene), dataclasses.replace(scene, tomato_center=(0.0, 0.0, -10.0))
            return self._hangs
        if ph is None or scene is None or scene.truss is None:
            return scene
        truss = scene.truss
        with self._phys_lock:
            if self.physics is not ph or ph.cid is None:
                return scene
            gone = set(self.picked_fruits) | set(ph.detached)
            poses = {i: ph.fruit_pose(i)[0] for i in range(len(truss.fruits)) if i not in gone}
            peduncle = ph.peduncle_points()
        key = (id(scene), tuple(sorted(gone)),
               tuple(np.round(np.concatenate([*poses.values(), peduncle.ravel()]), 3)))
        if key == getattr(self, "_hangs_key", None):
            return self._hangs
        fruits, index = [], {}
        for i, f in enumerate(truss.fruits):
            if i in poses:
                shift = poses[i] - np.asarray(f.center)
                index[i] = len(fruits)
                fruits.append(dataclasses.replace(f, center=tuple(poses[i]),
                                                  pedicel_top=tuple(np.asarray(f.pedicel_top) + shift)))
        target = index.get(truss.target, 0)
        if fruits:
            centre, radius = fruits[target].center, fruits[target].radius
        else:  # every fruit picked: the world still draws its target; put it in the bin, out of view
            fruits = [dataclasses.replace(truss.fruits[truss.target], center=(0.0, 0.0, -10.0))]
            centre, radius = fruits[0].center, fruits[0].radius
        shown = dataclasses.replace(scene, tomato_center=tuple(centre), tomato_radius=radius,
                                    truss=dataclasses.replace(truss, fruits=fruits, target=target,
                                                              peduncle=[tuple(x) for x in peduncle]))
        self._hangs_key, self._hangs = key, shown
        return shown

    def load(self, scene: Scene) -> None:
        """A new plant in front of the robot, arms at home, grippers open.

        The controller's streams are stopped first (leaving servo mode); its next attempt makes a
        fresh servo handshake from the new measured pose (`Harvester.prepare`).
        """
        if hasattr(self, "_controller"):
            self._controller[0].leave_servo()
        self.swap_scene(scene)
        home = DEFAULT_MODEL.home_dual()
        self.emu.left.teleport(home[:6])
        self.emu.right.teleport(home[6:])
        for g in self.grippers.values():
            g.object_width = None

    def _monitor(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            time.sleep(0.01)
            now = time.monotonic()
            elapsed, last = now - last, now
            scene = self.scene
            if scene is None:
                continue
            with self.emu.shared.lock:
                q = self.emu.shared.q.copy()
            if self.physics is not None:
                with self._phys_lock:
                    if self.physics is not None:
                        self._truss_tick(scene, q, min(elapsed, 0.02))  # behind: slow down, no catching up
                continue
            tcp = {arm: self.kin.tcp(arm, q[6 * k: 6 * k + 6])[:3, 3] for k, arm in enumerate(ARMS)}
            for arm, node in self.grippers.items():  # either end effector may take either target
                t_near = np.linalg.norm(tcp[arm] - scene.tomato_center) <= DEFAULT_TASK.success_radius
                b_near = np.linalg.norm(tcp[arm] - scene.branch_point) <= DEFAULT_TASK.success_radius
                if node.state in ("OPEN", "OPENING", "CLOSING"):
                    node.object_width = (2 * scene.tomato_radius if t_near and not self.picked
                                         else 2 * scene.branch_radius if b_near else None)
                if node.state == "DETACHED" and t_near and not self.picked and self._opened_on_scene:
                    with self.emu.shared.lock:
                        self.world.remove_part("tomato")  # the fruit now travels in the gripper
                    self.picked = True
            if not self.picked and all(n.state not in ("DETACHING", "DETACHED") for n in self.grippers.values()):
                self._opened_on_scene = True  # not (or no longer) carrying the previous plant's fruit

    def _truss_tick(self, scene: Scene, q: np.ndarray, dt: float) -> None:
        """One monitor tick of a truss scene: jaws from the TCPs and the firmware's widths, what
        lies between them to the firmware, grasps on HOLDING (made before the step, so that a
        DETACH the controller sends within a tick of HOLDING bends a held fruit), releases on
        opening, the wrist's bend-and-pull while DETACHING (held until the gripper opens), and the
        pick when the target's pedicel broke with it in the hand."""
        ph, ev = self.physics, self.truss_events
        t_cpu = time.thread_time()
        tcp = {arm: self.kin.tcp(arm, q[6 * k: 6 * k + 6]) for k, arm in enumerate(ARMS)}
        twists = ev.setdefault("twist", {})
        for arm, node in self.grippers.items():  # a DETACH turns the wrist, held until the jaws open
            if node.state == "DETACHING":
                twists[arm] = min(TWIST_RAD, twists.get(arm, 0.0) + TWIST_RAD * dt / node.detach_time)
            elif node.state in ("OPEN", "OPENING"):
                twists[arm] = 0.0
        target = ph.truss.target
        closed_on = ev.setdefault("closed_on", {})
        for arm, node in self.grippers.items():
            prev = ev.get(f"{arm}_state")
            ev[f"{arm}_state"] = node.state
            if node.state in ("OPEN", "OPENING", "CLOSING"):
                if node.state != "CLOSING" and ph.holding(arm):
                    ph.release(arm)
                got = ph.between_jaws(arm)
                node.object_width = got[1] if got else None
            if node.state == prev:
                continue
            if node.state in _CLOSED_ON_SOMETHING and prev not in _CLOSED_ON_SOMETHING:
                # HOLDING, or already DETACHING: the controller may command DETACH within a tick
                # of HOLDING, and the jaws hold what they closed on all the same
                moved = ph.fruit_displacement(target)
                kind = ph.grasp(arm, force=node.force)
                closed_on[arm] = kind
                if kind != "peduncle":  # the jaws that went for a fruit
                    ev["moved_before_close_m"] = round(moved, 4)
                self._log_close(arm, kind, tcp[arm][:3, 3], node)
            elif node.state == "CLOSED_EMPTY":
                closed_on[arm] = None
                ev["moved_before_close_m"] = round(ph.fruit_displacement(target), 4)
                self._log_close(arm, None, tcp[arm][:3, 3], node)
        widths = {arm: node.width for arm, node in self.grippers.items()}
        # the wrist turns the way the DETACH said (the firmware's `twist`), and draws back meanwhile
        ph.step(tcp, widths, max(dt, ph.dt), twist={a: self.grippers[a].twist * tw for a, tw in twists.items()},
                pull={a: PULL_M * tw / TWIST_RAD for a, tw in twists.items()})
        lost = ev.setdefault("lost", {})
        for arm, node in self.grippers.items():  # a grasp the physics let go of: the jaws close on empty
            ev["slipped"] = ev.get("slipped", False) or ph.slipped[arm]
            kind = str(closed_on.get(arm))
            held = kind == "peduncle" or kind.startswith("fruit:")
            if node.state in _CLOSED_ON_SOMETHING and held and ph.holding(arm) is None \
                    and ph.between_jaws(arm) is None:
                node.lose_object()
                lost[arm] = kind
        in_hand = {ph.holding(arm) for arm in ARMS} - {None}
        if target in ph.detached and not ev.get("detached_at"):
            ev["detached_at"] = {arm: node.state for arm, node in self.grippers.items()}
        logged = ev.setdefault("detached", [])
        for k in sorted(ph.detached - {d["fruit"] for d in logged}):
            # each pedicel that broke: what each gripper was doing, how far its jaws were from it
            pos = ph.fruit_pose(k)[0]
            why = next((b for b in ph.breaks if b["fruit"] == k), {"fruit": k})  # pull, bend, pads_on_it
            logged.append({**why, "in_hand": f"fruit:{k}" in in_hand,
                           **{f"{arm}_state": node.state for arm, node in self.grippers.items()},
                           **{f"{arm}_m": round(float(np.linalg.norm(tcp[arm][:3, 3] - pos)), 4) for arm in ARMS}})
        for k in ph.detached:
            if f"fruit:{k}" in in_hand and k not in self.picked_fruits:
                self.picked_fruits.append(k)  # its pedicel broke with it in the hand
                with self.emu.shared.lock:  # the fruit now travels in the gripper
                    self.world.remove_part("tomato" if k == target else f"truss.fruit{k}")
                self.picked = self.picked or k == target
        if ph.steps % 24 < 3:  # about every 0.1 s of physics
            ev["peduncle_deflection_max_m"] = round(max(ev.get("peduncle_deflection_max_m", 0.0),
                                                        ph.peduncle_deflection()), 4)
        self.truss_cpu_s += time.thread_time() - t_cpu  # the physics' share of this thread's CPU time

    def _log_close(self, gripper: str, kind: str | None, centre: np.ndarray, node: GripperNode) -> None:
        """One line of the scene's `truss_events["closes"]`: what `gripper`'s jaws (the arm's)
        closed on, the width they closed from (m), and, unless they hold the peduncle, the nearest
        fruit still on the truss, how far (m) its centre lay from the jaws' centre `centre` (for a
        close on nothing this tells a miss from a fruit pushed out)."""
        ph = self.physics
        line: dict = {"gripper": gripper, "on": kind,
                      "from_m": round(node.closed_from[-1], 4) if node.closed_from else None}
        if kind != "peduncle":
            left = [i for i in range(len(ph.truss.fruits)) if i not in ph.detached]
            if left:
                d = {i: float(np.linalg.norm(ph.fruit_pose(i)[0] - centre)) for i in left}
                k = min(d, key=d.get)
                t = ph.truss.target  # None once the scene's target is off the truss (strict JSON: no NaN)
                line.update({"nearest_fruit": k, "nearest_fruit_m": round(d[k], 4),
                             "target_m": round(d[t], 4) if t in d else None})
        self.truss_events.setdefault("closes", []).append(line)

    def truss_tally(self) -> dict | None:
        """What became of the truss's fruits (None: no truss): ripe ones on it, picked (ripe and
        not), and dropped (pedicel broken, fruit not in the hand)."""
        if self.physics is None or self.scene is None or self.scene.truss is None:
            return None
        ripe = set(self.scene.truss.ripe())
        picked = set(self.picked_fruits)
        return {"fruits": len(self.scene.truss.fruits), "ripe": len(ripe), "picked": sorted(picked),
                "ripe_picked": len(picked & ripe), "unripe_picked": len(picked - ripe),
                "dropped": len(set(self.physics.detached) - picked)}

    def truss_cause(self) -> str | None:
        """Why a truss scene's fruit is not picked, from what the physics saw (None: picked or
        no truss): "pinched leaf", "pushed away", "missed", "slipped", "not detached"."""
        if self.physics is None or self.picked:
            return None
        ev = self.truss_events
        closes = ev.get("closed_on", {})
        # the jaws that went for the fruit: those that closed on anything but the peduncle
        arm = next((a for a, k in closes.items() if k != "peduncle"), None)
        closed = closes[arm] if arm is not None else "never"
        if closed == "leaf":
            return "pinched leaf"
        if ev.get("moved_before_close_m", 0.0) > 0.02:
            return "pushed away"
        if ev.get("slipped") or (arm is not None and arm in ev.get("lost", {})):
            return "slipped"
        if closed is None or (closed != "never" and not str(closed).startswith("fruit:")):
            return "missed"
        if closed == "never":
            return None  # the attempt ended before the pick (its own cause)
        return "not detached"

    def swap_scene(self, scene) -> None:
        """Put `scene`'s plant in the world without touching the arms (the next plant in the row).
        A pick only counts once the tomato gripper has let go of the previous plant's fruit, so a
        fruit still carried from there is not taken for this one's. A scene with a truss gets its
        own `TrussPhysics` (the previous one is closed)."""
        with self._phys_lock:
            if self.physics is not None:
                self.physics.close()
            self.physics = TrussPhysics(scene) if scene.truss is not None else None
            self.truss_events = {}
            self.picked_fruits = []
        # a `simple` scene with a hand-built truss (sim.truss.hand_truss) is shown as the simple
        # scene it was made from; only its physics has the truss
        shown = dataclasses.replace(scene, truss=None) if scene.tier == "simple" and scene.truss else scene
        with self.emu.shared.lock:
            self.world.load_scene(shown)
            self.scene, self._world_scene = scene, shown
            self.picked = False
            self._opened_on_scene = False

    def connect_controller(self, policy, models: dict | None = None, config: HarvestConfig | None = None,
                           segment=None, truss: bool = False) -> Harvester:
        """The controller on the rig's real interfaces; `segment` (rgb → mask, e.g. the ONNX
        segmenter) replaces the simulator's ground-truth mask. `truss`: a `TrussHarvester` (whole
        trusses; the tomato gripper may then touch every fruit of the truss; its looks come while
        the tomato arm moves, so the camera must render in a child process, or `config` must not
        take looks ahead)."""
        cfg = config or hil_harvest_config()
        if truss and cfg.look_ahead and not self.camera.renders_in_child:
            raise ValueError("a truss harvest looks while the tomato arm moves: an in-process render would stall "
                             "the emulators; SimulatedRig(render_process=True), or look_ahead=False")
        left = JakaTcpDriver("127.0.0.1", self.emu.left.command_port, self.emu.left.state_port, name="left")
        right = JakaTcpDriver("127.0.0.1", self.emu.right.command_port, self.emu.right.state_port, name="right")
        arms = DualArmDriver(left, right)
        arms.startup()
        grippers = EndEffectorClient(BusConfig(channel=self.channel))
        grippers.wait_alive(2.0)
        camera = SocketCamera("127.0.0.1", self.camera.port, timeout=CAMERA_TIMEOUT_S)
        warm_up()  # as the service does before READY: the first PERCEIVE pays no import
        self._controller = (arms, grippers, camera)
        self.world.tool_touches_truss = truss
        kind = TrussHarvester if truss else Harvester
        return kind(arms, grippers, camera, policy, Localizer, config=cfg,
                    models=models, segment=segment, layout=getattr(policy, "layout", "relative"))

    def close(self) -> None:
        self._stop.set()
        with self._phys_lock:
            if self.physics is not None:
                self.physics.close()
                self.physics = None
        if hasattr(self, "_controller"):
            arms, grippers, camera = self._controller
            arms.leave_servo()
            arms.close()
            grippers.close()
            camera.close()
        self.camera.close()
        for g in self.grippers.values():
            g.close()
        time.sleep(0.05)
        for b in self._buses:
            b.shutdown()
        self.emu.close()


def score(rig: SimulatedRig, att: Attempt) -> dict:
    """The attempt against the world's truth: picked, branch held, no arm fault."""
    emu = rig.emu
    faults = [e.errcode for e in (emu.left, emu.right) if e.errcode not in ("0x0", "")]
    rec = asdict(att)
    rec.pop("trace", None)
    rec["picked"] = bool(rig.picked)
    rec["arm_faults"] = faults
    rec["success"] = att.outcome == "success" and rig.picked and not faults
    if att.outcome == "success" and not rec["success"]:
        rec["failure_cause"] = "picked nothing" if not rig.picked else f"arm fault {faults}"
    if rig.physics is not None:  # a truss scene: the physics names what went wrong with the fruit
        rec["truss"] = dict(rig.truss_events)
        cause = rig.truss_cause()
        if cause and not rec["success"]:
            rec["controller_cause"] = rec.get("failure_cause")
            rec["failure_cause"] = cause
            rec["failure_state"] = rec.get("failure_state") or "PICK"
    return rec


def truss_totals(tallies: list[dict]) -> dict:
    """The rig's truth over trusses (`SimulatedRig.truss_tally` each): ripe fruits, picked (ripe),
    pick rate, unripe picked, dropped."""
    ripe = sum(t.get("ripe", 0) for t in tallies)
    picked = sum(t.get("ripe_picked", 0) for t in tallies)
    return {"ripe_fruits": ripe, "picked": picked, "pick_rate": picked / ripe if ripe else None,
            "unripe_picked": sum(t.get("unripe_picked", 0) for t in tallies),
            "damaged_or_dropped": sum(t.get("dropped", 0) for t in tallies)}


def summarise_hil(records: list[dict], wall_s: float) -> dict:
    n = len(records)
    causes: dict[str, int] = {}
    lateness, missed, cycles = [], 0, 0
    for r in records:
        if not r["success"]:
            c = f"{r.get('failure_state') or 'END'}: {r.get('failure_cause')}"
            causes[c] = causes.get(c, 0) + 1
        lp = r.get("loop") or {}
        if lp:
            missed += lp.get("missed_cycles", 0)
            cycles += lp.get("cycles", 0)
            w = lp.get("wake_lateness_ms", {})
            if w.get("max") is not None:
                lateness.append(w)
    def agg(key):
        vals = [w[key] for w in lateness if w.get(key) is not None]
        return max(vals) if key == "max" and vals else (float(np.median(vals)) if vals else None)
    return {
        "episodes": n,
        "success_rate": sum(r["success"] for r in records) / max(n, 1),
        "failures_by_cause": causes,
        "loop": {"cycles": cycles, "missed_cycles": missed,
                 "wake_lateness_ms": {"p50": agg("p50"), "p99": agg("p99"), "max": agg("max")},
                 "note": "p50/p99 are medians over attempts of each attempt's percentile; max is the overall max"},
        "wall_s": wall_s,
    }
