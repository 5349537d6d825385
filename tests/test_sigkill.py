"""SIGKILL of the service while it moves the arms: the emulators' link-loss stop holds the arms
within 0.5 s, servo mode is left, a new client that skips the handshake cannot move them, and the
records written before the kill are intact.

Its own module: the rig here runs in the test process, and no other rig may share the process's
cores and GIL with it (tests/test_faults.py keeps one alive for its whole module).
"""

from __future__ import annotations

import json
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from approach_probe import wait_still

from rig.hil import SimulatedRig
from sim.scenebank import load_or_sample

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def scenes():
    return load_or_sample([1_000_000])


def _service_config(tmp: Path, rig: SimulatedRig, channel: str) -> Path:
    from rig.bench_hil import service_config
    from sim import MODELS

    e = rig.emu
    ports = [e.left.command_port, e.left.state_port, e.right.command_port, e.right.state_port, rig.camera.port]
    return service_config(tmp / "harvester.toml", ports, channel, MODELS / "policy-decoupled.onnx",
                          tmp / "records.sqlite", idle_s=0.2)


def test_sigkill_of_the_service_stops_the_arms_and_a_restart_needs_a_handshake(tmp_path, scenes):
    from controller.endeffectors.bus import BusConfig

    channel = f"239.74.{int(time.time()) % 200 + 20}.7"
    rig = SimulatedRig(bus=BusConfig(interface="udp_multicast", channel=channel))
    try:
        rig.load(scenes[0])
        cfg = _service_config(tmp_path, rig, channel)
        log = tmp_path / "service.log"
        with log.open("w") as out:
            proc = subprocess.Popen([sys.executable, "-m", "controller", "--config", str(cfg)], cwd=ROOT,
                                    stdout=out, stderr=subprocess.STDOUT)
        home = rig.emu.shared.q.copy()
        t_end = time.monotonic() + 90
        while (time.monotonic() < t_end and proc.poll() is None
               and np.abs(rig.emu.shared.q - home).max() < np.radians(3)):
            time.sleep(0.01)  # wait until the service is moving the arms
        moved = np.abs(rig.emu.shared.q - home).max() >= np.radians(3)
        assert moved, f"the service never moved the arms (exit {proc.poll()}):\n{log.read_text()[-3000:]}"
        proc.kill()
        proc.wait(timeout=10)
        assert wait_still(rig.emu.shared) <= 0.5
        t_off = time.monotonic() + 2.0  # each arm's emulator notices its own closed link
        while time.monotonic() < t_off and (rig.emu.left.servo or rig.emu.right.servo):
            time.sleep(0.01)
        assert not rig.emu.left.servo and not rig.emu.right.servo  # link loss left servo mode
        # a new client that skips the handshake cannot move the arm
        q_before = rig.emu.shared.q.copy()
        with socket.create_connection(("127.0.0.1", rig.emu.left.command_port), timeout=2) as s:
            s.sendall(json.dumps({"cmdName": "servo_j", "relFlag": 1, "jointPosition": [0.01] * 6}).encode())
            reply = json.loads(s.recv(4096).decode())
        assert reply["errorCode"] != "0"
        time.sleep(0.2)
        assert np.abs(rig.emu.shared.q - q_before).max() < 1e-6
        # records written before the kill are intact
        db = sqlite3.connect(str(tmp_path / "records.sqlite"))
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        db.close()
    finally:
        rig.close()
