"""The controller's end-effector client: commands, status tracking, heartbeat supervision (SI inside).

A python-can Notifier delivers frames to `_on_message` on its own thread; the state of each
gripper is kept with timestamps (time.monotonic). A node whose heartbeat is older than
`heartbeat_timeout` is reported lost.

Both arms carry the same end effector, one node each ("left", "right": the arm it is on). An
attempt gives one the fruit and the other the branch (`bind`, from the arms' assignment); the
commands and queries take a role ("tomato", "branch") or a node.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import can

from controller.endeffectors.bus import BusConfig, Codec, open_bus

log = logging.getLogger("controller.endeffectors")


class GripperError(RuntimeError):
    """A gripper did not do what it was told: fault, stall, time-out or lost node."""


@dataclass
class GripperState:
    state: str = "UNKNOWN"
    object: bool = False
    width: float = 0.0  # m
    force: float = 0.0  # N
    seq_echo: int = -1
    fault: str = "NONE"
    status_stamp: float = 0.0
    heartbeat_stamp: float = 0.0
    heartbeats: int = 0
    history: list = field(default_factory=list)


#: mm: the widest OPEN the command frame's Width carries (endeffector.dbc); 0 means fully open
WIRE_WIDTH_MAX_MM = 127.5


def wire_width_mm(width: float | None) -> float:
    """The command frame's Width (mm, 0.5 mm steps) for an OPEN to `width` (m): 0 (fully open)
    for None or one wider than the frame carries; ValueError for a width that is not positive."""
    if width is None:
        return 0.0
    if not (width > 0 and math.isfinite(width)):
        raise ValueError(f"a gripper width must be a positive length in m, got {width!r}")
    mm = round(width * 2000.0) / 2.0
    return 0.0 if mm > WIRE_WIDTH_MAX_MM else max(mm, 0.5)


#: what an end effector does in an attempt
ROLES = ("tomato", "branch")


class EndEffectorClient:
    """Both grippers on one bus."""

    RESEND_S = 0.3  # s without an echo before a command frame is repeated

    def __init__(self, bus_config: BusConfig | None = None, bus: can.BusABC | None = None,
                 heartbeat_timeout: float = 0.35, tomato_arm: str = "right") -> None:
        """`tomato_arm`: the arm whose end effector takes the fruit until `bind` says otherwise."""
        self.codec = Codec()
        self.bus = bus or open_bus(bus_config or BusConfig())
        self._own_bus = bus is None
        self.heartbeat_timeout = heartbeat_timeout
        self.grippers = {"left": GripperState(), "right": GripperState()}  # by node
        self.roles: dict[str, str] = {}  # role → node
        self._lock = threading.Condition()
        self.bind(tomato_arm)
        self._seq = 0
        self.resent = 0  # command frames sent again for want of an echo
        #: called every ≤ 50 ms while a command waits for its gripper (the service pets its
        #: watchdog there: the wait is progress, bounded by the command's own time-out)
        self.on_wait: Callable[[], None] | None = None
        self.bad_frames = 0
        self.notifier = can.Notifier(self.bus, [self], timeout=0.05)

    # can.Listener protocol
    def __call__(self, msg: can.Message) -> None:
        self.on_message_received(msg)

    def on_message_received(self, msg: can.Message) -> None:
        try:
            decoded = self.codec.decode(msg)
        except ValueError:
            self.bad_frames += 1
            return
        if decoded is None:
            return
        node, kind, sig = decoded
        now = time.monotonic()
        with self._lock:
            g = self.grippers[node]
            if kind == "STATUS":
                g.state, g.object = sig["State"], bool(sig["Object"])
                g.width, g.force, g.seq_echo = sig["Width"] / 1000.0, float(sig["Force"]), int(sig["SeqEcho"])
                g.status_stamp = now
            elif kind == "HEARTBEAT":
                g.heartbeat_stamp, g.heartbeats = now, g.heartbeats + 1
            elif kind == "FAULT":
                g.fault = sig["Code"]
                log.warning("%s gripper fault: %s (detail %s)", node, sig["Code"], sig["Detail"])
            self._lock.notify_all()

    def on_error(self, exc: Exception) -> None:  # keeps the Notifier thread alive
        log.error("CAN receive error: %s", exc)

    def stop(self) -> None:
        pass

    # ------------------------------------------------------------------ roles
    def bind(self, tomato_arm: str) -> None:
        """The end effector on `tomato_arm` ("left" | "right") takes the fruit and the other one
        the branch, for the roles the commands and queries name from now on."""
        if tomato_arm not in self.grippers:
            raise ValueError(f"tomato_arm must be one of {sorted(self.grippers)}, not {tomato_arm!r}")
        other = next(n for n in self.grippers if n != tomato_arm)
        with self._lock:
            self.roles = {"tomato": tomato_arm, "branch": other}

    def node(self, name: str) -> str:
        """The node (the arm it is on) that `name`, a role ("tomato", "branch") or a node, means now."""
        if name in self.roles:
            return self.roles[name]
        if name in self.grippers:
            return name
        raise ValueError(f"unknown gripper {name!r}: a role ({', '.join(ROLES)}) or a node ({', '.join(self.grippers)})")

    # ------------------------------------------------------------------ queries
    def alive(self, node: str) -> bool:
        g = self.grippers[self.node(node)]
        return g.heartbeat_stamp > 0 and time.monotonic() - g.heartbeat_stamp < self.heartbeat_timeout

    def state(self, node: str) -> GripperState:
        with self._lock:
            g = self.grippers[self.node(node)]
            return GripperState(g.state, g.object, g.width, g.force, g.seq_echo, g.fault, g.status_stamp,
                                g.heartbeat_stamp, g.heartbeats)

    def _check_alive(self, node: str) -> None:
        """GripperError unless `node`'s heartbeat is recent."""
        if not self.alive(node):
            raise GripperError(f"{node} gripper: node lost (no heartbeat for {self.heartbeat_timeout:.2f} s)")

    def wait_alive(self, timeout: float = 1.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(self.alive(n) for n in self.grippers):
                return
            time.sleep(0.01)
        lost = [n for n in self.grippers if not self.alive(n)]
        raise GripperError(f"no heartbeat from the {' and '.join(lost)} gripper")

    # ------------------------------------------------------------------ commands
    def send(self, node: str, command: str, force_pct: int = 50, seq: int | None = None,
             width: float | None = None, twist: int = 1) -> int:
        """One command frame; `seq` repeats an earlier frame (the node runs a repeated seq once);
        `width` (m): where an OPEN takes the jaws (None, or wider than the wire carries: fully
        open); `twist` (+1 | -1): the way a DETACH turns the wrist about the approach axis (right
        hand about the tool's z: +1)."""
        if twist not in (1, -1):
            raise ValueError(f"twist must be +1 or -1, not {twist!r}")
        if seq is None:
            with self._lock:
                self._seq = (self._seq + 1) % 256
                seq = self._seq
        msg = self.codec.encode(self.node(node), "CMD", Command=command, ForcePct=int(force_pct), Seq=seq,
                                Width=wire_width_mm(width), Twist=int(twist < 0))
        try:
            self.bus.send(msg, timeout=0.1)
        except can.CanError as exc:
            raise GripperError(f"{node} gripper: cannot send {command}: {exc}") from None
        return seq

    def execute(self, node: str, command: str, done: set[str], timeout: float, force_pct: int = 50,
                fail: dict[str, str] | None = None, wide: float | None = None,
                width: float | None = None, twist: int = 1) -> GripperState:
        """Send `command` and wait until the gripper reports one of `done` for it; GripperError otherwise,
        at once when it reports a state of `fail` (state → what that means) for it. `wide` (m): also
        done once it reports OPENING at least this wide.
        A frame the node has not echoed within `RESEND_S` is sent again with the same seq (a frame
        lost on the bus must not fail the attempt; the node runs a repeated seq only once).
        `width`, `twist`: as `send` has them."""
        self._check_alive(node)
        seq = self.send(node, command, force_pct, width=width, twist=twist)
        t_sent = time.monotonic()
        deadline = t_sent + timeout
        with self._lock:
            while True:
                g = self.grippers[self.node(node)]
                if g.seq_echo != seq and time.monotonic() - t_sent >= self.RESEND_S:
                    self.send(node, command, force_pct, seq=seq, width=width, twist=twist)
                    self.resent += 1
                    t_sent = time.monotonic()
                if g.seq_echo == seq and (g.state in done or (wide is not None and g.state == "OPENING"
                                                              and g.width >= wide)):
                    return self.state(node)
                if g.seq_echo == seq and g.state == "FAULT":
                    raise GripperError(f"{node} gripper: {command} failed with fault {g.fault}")
                if g.seq_echo == seq and fail and g.state in fail:
                    raise GripperError(f"{node} gripper: {fail[g.state]} during {command} (state {g.state})")
                if not self.alive(node):
                    raise GripperError(f"{node} gripper: node lost during {command}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise GripperError(f"{node} gripper: {command} not done within {timeout:.1f} s (state {g.state})")
                if self.on_wait is not None:
                    self.on_wait()
                self._lock.wait(min(left, 0.05))

    def close_on_object(self, node: str, timeout: float = 2.0, force_pct: int = 40) -> GripperState:
        s = self.execute(node, "CLOSE", {"HOLDING", "CLOSED_EMPTY"}, timeout, force_pct)
        if s.state != "HOLDING":
            raise GripperError(f"{node} gripper closed on nothing")
        return s

    def open(self, node: str, timeout: float = 2.0, clear: float | None = None,
             width: float | None = None) -> GripperState:
        """Open the jaws, fully or to `width` (m, `send`); `clear` (m): return as soon as they are
        this wide on the way (what they held is free of them), not only once open."""
        return self.execute(node, "OPEN", {"OPEN"}, timeout, wide=clear, width=width)

    def preshape(self, node: str, width: float) -> None:
        """Send the jaws to `width` (m) round what they are to close on, without waiting: they
        move while the arm does, and a CLOSE closes from wherever they are (a frame lost on the
        bus leaves them wider, not closed)."""
        self._check_alive(node)
        self.send(node, "OPEN", width=width)

    def detach(self, timeout: float = 3.0, twist: int = 1) -> GripperState:
        """Twist the held fruit off, the wrist turned the `twist` way (+1 | -1, right hand about
        the approach axis); a fruit that slips out of the jaws on the way (they close on empty)
        fails at once, not at the time-out."""
        return self.execute("tomato", "DETACH", {"DETACHED"}, timeout, twist=twist,
                            fail={"CLOSED_EMPTY": "the fruit slipped out", "CLOSING": "the fruit slipped out"})

    def reset(self, node: str, timeout: float = 1.0) -> GripperState:
        s = self.execute(node, "RESET", {"OPEN", "HOLDING", "CLOSED_EMPTY"}, timeout)
        with self._lock:
            self.grippers[self.node(node)].fault = "NONE"
        return s

    def close(self) -> None:
        self.notifier.stop(timeout=1.0)
        if self._own_bus:
            self.bus.shutdown()
