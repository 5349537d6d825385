"""`python -m rig`: the simulated robot as its own process, for the service (HIL).

Two JAKA emulators (TCP), the gripper firmware on a python-can `udp_multicast` bus (crosses
processes on this machine) and the camera server. It puts a new scene in front of the robot
whenever the tomato has been picked and both arms are back home, or after `--scene-timeout`.
Prints one JSON line with its ports when ready.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

import numpy as np

from controller.endeffectors.bus import BusConfig
from controller.robot_model import DEFAULT_MODEL
from rig.hil import SimulatedRig
from rig.scene_clock import AT_HOME_RAD, SceneClock
from sim.scenebank import load_or_sample


def _mount_camera(rig: SimulatedRig, args) -> np.ndarray:
    """The camera where the flags put it (the drawing's pose unless shifted or tilted), and the
    boards in the grippers if asked; returns the true camera→robot transform."""
    import math

    from controller.config import defaults
    from rig.board import MountedCamera, equip, nominal_mount, perturbed_mount

    if args.camera_shift_mm or args.camera_tilt_deg:
        mount = perturbed_mount(args.camera_seed, args.camera_shift_mm / 1000, math.radians(args.camera_tilt_deg))
    else:
        mount = rig.camera.cfg.cam_to_robot()
    if args.boards:
        equip(rig, mount, defaults()["calibration"], args.camera_seed)
    elif not np.allclose(mount, nominal_mount()):
        c = rig.camera.cfg
        rig.camera.cfg = MountedCamera(mount, intrinsics=c.intrinsics, near=c.near, far=c.far)
    return mount


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rig")
    p.add_argument("--left", default="10001,10000", help="command,state ports of the left arm")
    p.add_argument("--right", default="10003,10002", help="command,state ports of the right arm")
    p.add_argument("--camera-port", type=int, default=10100)
    p.add_argument("--can-interface", default="udp_multicast")
    p.add_argument("--can-channel", default="239.74.163.2")
    p.add_argument("--scenes", default="1000000:20", help="START:COUNT scene seeds, cycled")
    p.add_argument("--tier", default="simple", choices=("simple", "greenhouse", "cluttered"), help="scene tier")
    p.add_argument("--scene-timeout", type=float, default=90.0)
    p.add_argument("--idle-timeout", type=float, default=0.0,
                   help="a scene whose arms have not left home this long (s; every attempt refused before moving, "
                        "e.g. nothing found to pick) is over; 0: only --scene-timeout ends it")
    p.add_argument("--advance-on-home", action="store_true",
                   help="next scene whenever the arms come back home after leaving it (picked or not)")
    p.add_argument("--time-from-look", action="store_true",
                   help="a scene's time runs from the first camera frame asked for in it, not from when its plant "
                        "was put there (the scene line's before_look_s says how long that was)")
    p.add_argument("--home-dwell", type=float, default=0.0,
                   help="a scene ends only once the arms have stayed home this long (s; a controller that tries "
                        "a fruit again from home sets out within it); its time ends when they came home")
    p.add_argument("--empty", action="store_true", help="no plant: an empty cell (for calibration)")
    p.add_argument("--boards", action="store_true",
                   help="a ChArUco board in each gripper (the config schema's board, rig/board.py)")
    p.add_argument("--camera-shift-mm", type=float, default=0.0,
                   help="mount the camera this far from the drawing's pose, in a seeded random direction")
    p.add_argument("--camera-tilt-deg", type=float, default=0.0, help="and turned this much about a random axis")
    p.add_argument("--camera-seed", type=int, default=0, help="seed of the camera's and the boards' offsets")
    p.add_argument("--render-process", action="store_true",
                   help="render frames in a child process: frames taken while the arms move (target tracking, "
                        "a truss's looks on the way to the bin; --truss implies it) then do not stall the emulators")
    p.add_argument("--home-on-timeout", action="store_true",
                   help="a scene that timed out with the arms away from home: put them home for the next one (what "
                        "an operator would do; the scene line says operator_homed)")
    p.add_argument("--truss", action="store_true",
                   help="whole-truss harvest: the tomato gripper may touch every fruit of the truss, and each scene "
                        "line tallies the truss's fruits")
    args = p.parse_args(argv)
    lc, ls = (int(x) for x in args.left.split(","))
    rc, rs = (int(x) for x in args.right.split(","))
    start, count = (int(x) for x in args.scenes.split(":"))
    scenes = [] if args.empty else load_or_sample(list(range(start, start + count)), tier=args.tier)
    rig = SimulatedRig(bus=BusConfig(interface=args.can_interface, channel=args.can_channel),
                       ports=(lc, ls, rc, rs), camera_port=args.camera_port,
                       render_process=args.render_process or args.truss)  # a truss's looks come while an arm moves
    rig.world.tool_touches_truss = args.truss
    mount = _mount_camera(rig, args)
    stop = {"flag": False}
    signal.signal(signal.SIGTERM, lambda *a: stop.update(flag=True))
    k = 0
    if not args.empty:
        rig.load(scenes[0])
    clock = SceneClock(time.monotonic(), scene_timeout=args.scene_timeout, idle_timeout=args.idle_timeout,
                       advance_on_home=args.advance_on_home, home_dwell=args.home_dwell,
                       from_first_look=args.time_from_look)
    rig.camera.on_request = clock.looked
    print(json.dumps({"ready": True, "left": [rig.emu.left.command_port, rig.emu.left.state_port],
                      "right": [rig.emu.right.command_port, rig.emu.right.state_port],
                      "camera": rig.camera.port, "can": [args.can_interface, args.can_channel],
                      "camera_mount": mount.tolist(), "boards": bool(args.boards)}), flush=True)
    home = DEFAULT_MODEL.home_dual()
    try:
        while args.empty and not stop["flag"]:
            time.sleep(0.1)
        while not stop["flag"]:
            time.sleep(0.1)
            dev = float(np.abs(rig.emu.shared.q - home).max())
            now = time.monotonic()
            done, timed_out = clock.update(dev, bool(rig.picked), now)
            if done or timed_out:
                # one line per finished scene: what really happened (the bench scores from this)
                line = {"scene": scenes[k % count].seed, "picked": bool(rig.picked),
                        "timed_out": timed_out, "s": round(clock.elapsed(now, done), 2),
                        "started": round(time.time() - (now - clock.start), 3),  # unix s
                        # s from the plant put there to the first look (the controller's pause)
                        "before_look_s": round(clock.start - clock.since, 2)}
                if args.truss:
                    line["truss"] = rig.truss_tally()
                    line["closes"] = rig.truss_events.get("closes", [])  # each close of the jaws, what it met
                    line["detached"] = rig.truss_events.get("detached", [])  # each pedicel that broke, and how
                if timed_out and dev >= AT_HOME_RAD and args.home_on_timeout:
                    line["operator_homed"] = True
                    rig.emu.left.teleport(home[:6])
                    rig.emu.right.teleport(home[6:])
                print(json.dumps(line), flush=True)
                k += 1
                rig.swap_scene(scenes[k % count])
                clock.next(time.monotonic())
    finally:
        rig.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
