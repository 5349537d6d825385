"""The robot-PC service: `python -m controller --config FILE` (what the systemd unit runs).

Start-up: validate the config → load and warm the models → connect both arms and complete the
handshake → grippers alive → READY=1. Then harvest attempt after attempt, recording each in
SQLite; the watchdog is petted only from healthy cycles. SIGTERM: STOPPING=1, halt, leave servo
mode, exit 0. Exit status 2: bad config or model; 1: hardware not ready.
"""

from __future__ import annotations

import argparse
import gc
import logging
import math
import re
import signal
import sqlite3
import sys
import time

import numpy as np

from controller.config import ConfigError, load_config, policy_mismatches
from controller.notify import notify, watchdog_interval
from controller.status import attach

log = logging.getLogger("controller.service")


class Watchdog:
    """Pets systemd at most every half interval, only when called from a healthy cycle."""

    def __init__(self) -> None:
        self.interval = watchdog_interval()
        self._last = 0.0

    def pet(self) -> None:
        if self.interval is None:
            return
        now = time.monotonic()
        if now - self._last >= self.interval / 4:  # systemd asks for half; a quarter leaves margin
            notify("WATCHDOG=1")
            self._last = now


def _setup_logging() -> None:
    logging.basicConfig(stream=sys.stdout, level=logging.INFO,
                        format="<%(levelno)s>%(levelname)s %(name)s: %(message)s")


def load_models(cfg: dict):
    """The policy and the segmenter (or None) of a validated config, each checked (card, checksum,
    signature, fingerprint, warm-up) and the policy against the config's rate and joint step;
    returns (policy, segmenter, models record). ModelError or ConfigError on what is wrong.
    `harvest config check` runs exactly this."""
    from controller.runtime import OnnxPolicy

    trusted = cfg["models"]["trusted_keys"]
    policy = OnnxPolicy(cfg["models"]["policy"], trusted_keys=trusted)
    mismatches = policy_mismatches(cfg, policy.fingerprint)
    if mismatches:
        raise ConfigError(mismatches)  # before any hardware is touched
    models = {"policy": cfg["models"]["policy"], "policy_sha256": policy.card.get("sha256")}
    segment = None
    if cfg["models"].get("segmenter"):
        from controller.segmentation import OnnxSegmenter

        segment = OnnxSegmenter(cfg["models"]["segmenter"], trusted_keys=trusted)
        models.update(segmenter=cfg["models"]["segmenter"], segmenter_sha256=segment.card.get("sha256"))
    return policy, segment, models


def build(cfg: dict):
    """Models, drivers, grippers and camera from the config (raises on what is not ready)."""
    from controller.camera import RealSenseCamera, SocketCamera
    from controller.drivers import DualArmDriver, load_backend
    from controller.endeffectors.bus import BusConfig
    from controller.endeffectors.client import EndEffectorClient
    from controller.perception import warm_up

    policy, segment, models = load_models(cfg)
    warm_up()  # perception's point-cloud library, imported and exercised before READY

    backend = load_backend(cfg["arms"]["backend"])
    arms = DualArmDriver(*(backend(host=cfg["arms"][a]["host"], command_port=cfg["arms"][a]["command_port"],
                                   state_port=cfg["arms"][a]["state_port"], name=a,
                                   speed_fraction=cfg["arms"]["speed_fraction"]) for a in ("left", "right")))
    c = cfg["can"]
    grippers = EndEffectorClient(BusConfig(interface=c["interface"], channel=c["channel"]),
                                 heartbeat_timeout=c["heartbeat_timeout_s"])
    cam = cfg["camera"]
    extrinsic = np.array(cam["extrinsic"], dtype=float)
    camera = (SocketCamera(cam["host"], cam["port"], timeout=cam["timeout_s"],
                           cam_to_robot=extrinsic if cam["extrinsic_from"] == "config" else None)
              if cam["backend"] == "socket" else RealSenseCamera(extrinsic))
    return policy, models, arms, grippers, camera, segment


EXIT_OK, EXIT_NOT_READY, EXIT_BAD_INPUT, EXIT_REPEATED_FAILURE = 0, 1, 2, 3


class Stop:
    """SIGTERM / SIGINT: set the flag; a running attempt halts at its next cycle."""

    def __init__(self) -> None:
        self.requested = False
        self.harvester = None

    def __call__(self, signum, frame) -> None:
        self.requested = True
        if self.harvester is not None:
            self.harvester.stop_requested = True
        log.info("signal %d: stopping", signum)


def failure_key(att) -> tuple[str, str] | None:
    """What identifies a failure across attempts (numbers blurred: "20.1 deg" = "20.3 deg")."""
    if att.outcome == "success":
        return None
    return str(att.failure_state), re.sub(r"[-+]?\d+(\.\d+)?", "#", str(att.failure_cause))


def startup_arms(arms, stop: Stop) -> bool:
    """The handshake, arm by arm, honouring a stop request between steps; True once both stream.
    Nothing enters servo mode after a stop was requested."""
    for d in arms.arms.values():
        for step in (d.connect, d.power_on, d.enable, d.enter_servo):
            if stop.requested:
                return False
            step()
    return not stop.requested


def hold_while_paused(controls, stop: Stop, pet, live=None) -> None:
    """The operator paused (controller/controls.py): stay in IDLE, arms at rest, watchdog petted,
    until resumed or stopped."""
    if controls is None or not controls.paused:
        return
    log.info("paused by the operator")
    notify("STATUS=paused by the operator")
    if live is not None:
        live.set(service="paused")
    while controls.paused and not stop.requested:
        pet()
        time.sleep(0.05)
    if live is not None:
        live.set(service="running")
    if not stop.requested:
        log.info("resumed by the operator")


def serve(harvester, store, service: dict, stop: Stop, pet, controls=None, live=None) -> tuple[int, int]:
    """Attempt after attempt, each recorded, until stopped, `service.max_attempts`, or
    `service.max_identical_failures` attempts in a row that failed the same way (exit 3: the
    cause will not go away by itself, e.g. arms left away from home). Returns (attempts, code).
    `controls`: the operator's pause / home (ServiceControls, checked before each attempt);
    `live`: the status the dashboard shows (LiveStatus); both optional."""
    from controller.controls import HOME_CAUSE

    n, same, last = 0, 0, None
    while not stop.requested:
        hold_while_paused(controls, stop, pet, live)
        if stop.requested:
            break
        if hasattr(harvester, "harvest_truss"):  # harvest.mode = "truss": one truss an iteration
            res = harvester.harvest_truss(f"truss-{int(time.time())}-{n}")
            store.add_truss({**res.__dict__, "fruits": [dict(a.__dict__) for a in res.fruits]})
            if live is not None:
                for a in res.fruits:
                    live.attempt_finished(a)
            att = res.fruits[-1]
            log.info("truss %d: %s, %d picked (%s)", n + 1, res.outcome, res.picked, res.end_cause)
        else:
            att = harvester.harvest(f"attempt-{int(time.time())}-{n}")
            store.add({**att.__dict__})
            if live is not None:
                live.attempt_finished(att)
        n += 1
        why = f" ({att.failure_state}: {att.failure_cause})" if att.failure_cause else ""
        log.info("attempt %d: %s%s", n, att.outcome, why)
        notify(f"STATUS=attempt {n}: {att.outcome}{why}")  # systemctl status says why
        key = None if att.failure_cause == HOME_CAUSE else failure_key(att)  # the operator's, not a fault
        same = 0 if key is None else same + 1 if key == last else 1
        last = key
        if service["max_identical_failures"] and same >= service["max_identical_failures"]:
            log.error("stopping: %d attempts in a row failed the same way%s; an operator must look", same, why)
            notify(f"STATUS=stopped: {same} attempts in a row failed{why}")
            return n, EXIT_REPEATED_FAILURE
        if service["max_attempts"] and n >= service["max_attempts"]:
            break
        # a pause between attempts: the plant settles, the platform may move on; the full
        # garbage collection happens here, with the arms at rest (controller/loop.py)
        gc.collect()
        t_end = time.monotonic() + service["idle_s"]
        while time.monotonic() < t_end and not stop.requested:
            pet()
            time.sleep(0.05)
        harvester.stop_requested = stop.requested
    return n, EXIT_OK


def start_live(cfg: dict, arms) -> tuple:
    """The dashboard's channels (controller/status.py, controller/controls.py): (ServiceControls
    or None, LiveStatus or None). Neither can stop the service: a folder that cannot be used is
    logged and the harvest runs without them."""
    from controller.config import status_dir
    from controller.controls import ControlChannel, ServiceControls
    from controller.status import LiveStatus

    folder = status_dir(cfg)
    controls = live = None
    try:
        controls = ServiceControls(ControlChannel(folder / "controls.sqlite")).start()
    except (sqlite3.Error, OSError) as exc:
        log.warning("the operator's controls are unavailable (%s: %s); the harvest runs without them", folder, exc)
    if cfg["dashboard"]["publish_hz"] == 0:
        return controls, None
    try:
        live = LiveStatus(folder, cfg["dashboard"]["publish_hz"], arms=arms, controls=controls,
                          rate_hz=cfg["rates"]["loop_hz"]).start()
        logging.getLogger().addHandler(live.handler)
    except OSError as exc:
        log.warning("the live status is unavailable (%s: %s)", folder, exc)
    return controls, live


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m controller", description="harvester controller service")
    p.add_argument("--config", required=True)
    args = p.parse_args(argv)
    _setup_logging()
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        for problem in exc.problems:
            log.error("config: %s", problem)
        return EXIT_BAD_INPUT
    stop = Stop()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    notify("STATUS=loading models")
    from controller.camera import CameraError
    from controller.drivers import DriverError
    from controller.endeffectors.client import GripperError
    from controller.records import RecordsError, RecordStore
    from controller.runtime import ModelError

    # everything that can be checked is checked before the arms are touched
    try:
        store = RecordStore(cfg["records"]["path"])
    except RecordsError as exc:
        log.error("records: %s", exc)
        notify("STATUS=records database unusable")
        return EXIT_BAD_INPUT
    try:
        policy, models, arms, grippers, camera, segment = build(cfg)
    except ModelError as exc:
        log.error("model: %s", exc)
        notify("STATUS=refused model")
        store.close()
        return EXIT_BAD_INPUT
    except ConfigError as exc:
        for problem in exc.problems:
            log.error("config: %s", problem)
        notify("STATUS=config disagrees with the policy")
        store.close()
        return EXIT_BAD_INPUT
    except Exception as exc:  # bus or camera backends raise their own types
        log.error("start-up: %s", exc)
        store.close()
        return EXIT_NOT_READY

    controls, live = start_live(cfg, arms)

    def release() -> None:
        closers = [arms.close, grippers.close, camera.close, store.close]
        closers += [c for c in (getattr(controls, "close", None), getattr(live, "close", None)) if c is not None]
        for close in closers:
            try:
                close()
            except Exception as exc:  # closing must never hide the cause of the exit
                log.warning("while closing: %s", exc)

    notify("STATUS=checking grippers and camera")
    try:
        grippers.wait_alive(3.0)
        camera.get_frame()
    except (GripperError, CameraError, OSError) as exc:
        log.error("hardware not ready: %s", exc)
        release()
        return EXIT_NOT_READY
    if stop.requested:
        release()
        return EXIT_OK
    notify("STATUS=connecting arms")
    n, code = 0, EXIT_OK
    try:
        try:
            if not startup_arms(arms, stop):
                log.info("stopped during start-up")
                return EXIT_OK
        except DriverError as exc:
            log.error("hardware not ready: %s", exc)
            return EXIT_NOT_READY
        from controller.approach import ApproachLimits
        from controller.harvester import HarvestConfig, Harvester
        from controller.perception import Localizer
        from controller.safety import SafetyLimits
        from controller.target_noise import noisy_localizer
        from controller.tracking import TrackingLimits
        from controller.truss_harvest import TrussHarvester

        hc = HarvestConfig(rate_hz=cfg["rates"]["loop_hz"], realtime=cfg["rates"]["realtime"],
                           safety=SafetyLimits.from_config(cfg["safety"]), stabilize=cfg["harvest"]["stabilize"],
                           pick=tuple(cfg["harvest"]["pick"]), truss_order=cfg["harvest"]["truss_order"],
                           ripe_min_probability=cfg["harvest"]["ripe_min_probability"],
                           truss_max_fruits=cfg["harvest"]["truss_max_fruits"],
                           truss_max_failures=cfg["harvest"]["truss_max_failures"],
                           truss_first_tries=cfg["harvest"]["truss_first_tries"],
                           truss_fruit_tries=cfg["harvest"]["truss_fruit_tries"],
                           return_speed=math.radians(cfg["harvest"]["return_speed_deg_s"]),
                           home_speed=math.radians(cfg["harvest"]["home_speed_deg_s"]),
                           look_ahead=cfg["harvest"]["look_ahead"], route=cfg["harvest"]["route"],
                           preshape_jaws=cfg["harvest"]["preshape_jaws"], hold_first=cfg["harvest"]["hold_first"],
                           tracking=TrackingLimits.from_config(cfg["tracking"]),
                           approach=ApproachLimits(policy_steps=cfg["harvest"]["policy_steps_per_cycle"]))
        wd = Watchdog()
        localizer = noisy_localizer(Localizer, cfg["bench"]["localisation_noise_mm"] / 1000, cfg["bench"]["noise_seed"])
        kind = TrussHarvester if cfg["harvest"]["mode"] == "truss" else Harvester
        harvester = kind(arms, grippers, camera, policy, localizer, segment=segment, layout=policy.layout,
                              config=hc, models=models, on_status=lambda st: notify(f"STATUS={st}"), healthy=wd.pet)
        if live is not None:
            attach(harvester, live, also=lambda st: notify(f"STATUS={st}"))
        if controls is not None:
            controls.harvester = harvester
            harvester.pause_requested = lambda: controls.paused  # a truss ends after its fruit in hand
        stop.harvester = harvester
        harvester.stop_requested = stop.requested
        if stop.requested:
            return EXIT_OK
        notify("READY=1", "STATUS=ready")
        log.info("ready: policy %s, arms %s / %s", models["policy"], cfg["arms"]["left"]["host"],
                 cfg["arms"]["right"]["host"])
        if live is not None:
            live.set(service="running")
        n, code = serve(harvester, store, cfg["service"], stop, wd.pet, controls=controls, live=live)
    except Exception as exc:  # anything unforeseen after the arms were touched: stop them first (finally)
        log.error("stopping on an unexpected error: %s: %s", type(exc).__name__, exc)
        code = EXIT_NOT_READY
    finally:
        notify("STOPPING=1", "STATUS=stopping")
        if live is not None:
            live.set(service="stopping")
        try:
            arms.stop()
            time.sleep(0.2)
            arms.leave_servo()
        except Exception as exc:
            log.warning("while leaving servo mode: %s", exc)
        finally:
            release()
        log.info("stopped after %d attempts", n)
    return code
