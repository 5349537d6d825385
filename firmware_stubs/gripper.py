"""Firmware stand-ins for the two grippers on the CAN bus (python-can; messages from the DBC).

Each node runs its own thread: status every 20 ms, heartbeat every 100 ms, jaws moving at a
finite speed (an OPEN with a Width takes them to it, narrower or wider, without gripping; a
DETACH's Twist says which way the wrist turns),
force building up on an object. It decodes with cantools directly (not the
controller's client code). Faults on request: `stall` (the next close stops half-way and
reports STALL), `mute_heartbeat`, `ignore_commands`, `overtemp`.
"""

from __future__ import annotations

import threading
import time

import can
import cantools

from controller.endeffectors.bus import DBC_PATH

OPEN_WIDTH = 0.12  # m
SPEED = 0.15  # m/s of jaw travel
STATES = {"OPEN": 0, "CLOSING": 1, "HOLDING": 2, "OPENING": 3, "FAULT": 4, "DETACHING": 5, "DETACHED": 6,
          "CLOSED_EMPTY": 7}
FAULTS = {"NONE": 0, "STALL": 1, "OVERCURRENT": 2, "OVERTEMP": 3, "CMD_TIMEOUT": 4}


class GripperNode:
    """One end effector, named for the arm it is on ("left" or "right"); either may take the fruit
    (DETACH) or the branch."""

    def __init__(self, bus: can.BusABC, node: str, status_period: float = 0.02, heartbeat_period: float = 0.1,
                 detach_time: float = 0.5) -> None:
        self.db = cantools.database.load_file(str(DBC_PATH))
        self.bus, self.node = bus, node
        prefix = node.upper()
        self.m_cmd = self.db.get_message_by_name(f"{prefix}_CMD")
        self.m_status = self.db.get_message_by_name(f"{prefix}_STATUS")
        self.m_fault = self.db.get_message_by_name(f"{prefix}_FAULT")
        self.m_hb = self.db.get_message_by_name(f"{prefix}_HEARTBEAT")
        self.status_period, self.heartbeat_period, self.detach_time = status_period, heartbeat_period, detach_time
        self.state, self.width, self.force, self.seq = "OPEN", OPEN_WIDTH, 0.0, 0
        self.object_width: float | None = None  # m: what lies between the jaws (None: nothing)
        self.goal = "OPEN"
        self.open_to = OPEN_WIDTH  # m: the width an OPEN goes to (its Width; fully open without one)
        self.force_pct = 50
        self.fault = "NONE"
        self.faults: set[str] = set()
        self._detach_until = 0.0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self.commands: list[str] = []
        self.closed_from: list[float] = []  # m: the width each CLOSE began at
        self.twist = 1  # the way the last DETACH turns the wrist about the approach axis (right hand: +1)

    def start(self) -> "GripperNode":
        threading.Thread(target=self._rx, name=f"gripper-{self.node}-rx", daemon=True).start()
        threading.Thread(target=self._run, name=f"gripper-{self.node}", daemon=True).start()
        return self

    def close(self) -> None:
        self._stop.set()

    def inject(self, fault: str) -> None:
        if fault == "clear":
            self.faults.clear()
        elif fault in ("stall", "mute_heartbeat", "ignore_commands", "overtemp", "drop_next_command"):
            self.faults.add(fault)
        else:
            raise ValueError(f"unknown gripper fault {fault!r}")

    # ------------------------------------------------------------------ receive
    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanError:
                continue
            if msg is None or msg.arbitration_id != self.m_cmd.frame_id:
                continue
            if "ignore_commands" in self.faults:
                continue
            if "drop_next_command" in self.faults:  # one frame lost on the bus
                self.faults.discard("drop_next_command")
                continue
            try:
                sig = self.m_cmd.decode(bytes(msg.data), decode_choices=True)
            except Exception:
                continue  # a malformed frame is ignored, as a CAN node would
            self._command(str(sig["Command"]), int(sig["ForcePct"]), int(sig["Seq"]), float(sig["Width"]) / 1000.0,
                          -1 if int(sig["Twist"]) else 1)

    def _command(self, cmd: str, force_pct: int, seq: int, width: float = 0.0, twist: int = 1) -> None:
        """Run one command; `width` (m): where an OPEN takes the jaws (0: fully open); `twist`
        (+1 | -1): the way a DETACH turns the wrist about the approach axis (right hand: +1)."""
        with self._lock:
            if seq == self.seq and self.commands and self.commands[-1] == cmd:
                return  # the client repeated a frame it saw no echo of: already done, echoed again
            self.commands.append(cmd)
            self.seq = seq
            if cmd == "RESET":
                self.fault = "NONE"
                self.state = "HOLDING" if self.force > 0 else "OPEN" if self.width >= self.open_to - 1e-4 \
                    else "CLOSED_EMPTY"
                self.goal = self.state
                return
            if self.state == "FAULT":
                return  # a faulted node only answers RESET
            if cmd == "CLOSE":
                if "overtemp" in self.faults:
                    self._set_fault("OVERTEMP")
                    return
                self.state, self.goal, self.force_pct = "CLOSING", "CLOSED", force_pct
                self.closed_from.append(self.width)
            elif cmd == "OPEN":
                self.state, self.goal, self.force = "OPENING", "OPEN", 0.0
                self.open_to = min(width, OPEN_WIDTH) if width > 0 else OPEN_WIDTH
            elif cmd == "DETACH":
                if self.state == "HOLDING":
                    self.state, self.twist = "DETACHING", twist
                    self._detach_until = time.monotonic() + self.detach_time
            elif cmd == "STOP":
                self.goal = "STOP"

    def lose_object(self) -> None:
        """What lay between the closed jaws is gone (it slipped out): they close on, holding
        nothing, and end CLOSED_EMPTY; a DETACH under way ends with them."""
        with self._lock:
            if self.state in ("HOLDING", "DETACHING", "DETACHED"):
                self.object_width, self.force = None, 0.0
                self.state, self.goal = "CLOSING", "CLOSED"

    def _set_fault(self, code: str) -> None:
        self.state, self.fault = "FAULT", code
        self.bus.send(can.Message(arbitration_id=self.m_fault.frame_id, is_extended_id=False,
                                  data=self.m_fault.encode({"Code": FAULTS[code], "Detail": 0})))

    # ------------------------------------------------------------------ firmware loop
    def _run(self) -> None:
        nxt_status = nxt_hb = time.monotonic()
        counter = 0
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            dt, last = now - last, now
            with self._lock:
                self._step(now, dt)
                status = self.m_status.encode({"State": STATES[self.state], "Object": int(self.force > 0),
                                               "Width": round(self.width * 1000.0, 1), "Force": round(self.force, 1),
                                               "SeqEcho": self.seq})
                hb_state = STATES[self.state]
            try:
                if now >= nxt_status:
                    nxt_status += self.status_period
                    self.bus.send(can.Message(arbitration_id=self.m_status.frame_id, data=status, is_extended_id=False))
                if now >= nxt_hb:
                    nxt_hb += self.heartbeat_period
                    counter = (counter + 1) % 256
                    if "mute_heartbeat" not in self.faults:
                        hb = self.m_hb.encode({"Counter": counter, "State": hb_state,
                                               "UptimeS": int(now - self._t0) % 65536})
                        self.bus.send(can.Message(arbitration_id=self.m_hb.frame_id, data=hb, is_extended_id=False))
            except can.CanError:
                pass
            time.sleep(0.005)

    def _step(self, now: float, dt: float) -> None:
        if self.state == "CLOSING":
            stop_at = self.object_width if self.object_width is not None else 0.0
            if "stall" in self.faults and self.width <= (OPEN_WIDTH + stop_at) / 2:
                self._set_fault("STALL")
                return
            self.width = max(stop_at, self.width - SPEED * dt)
            if self.width <= stop_at + 1e-6:
                if self.object_width is not None:
                    self.state, self.force = "HOLDING", 0.5 * self.force_pct  # N
                else:
                    self.state = "CLOSED_EMPTY"
        elif self.state == "OPENING":  # towards `open_to`, either way; a narrowing stops at what lies between
            if self.width < self.open_to:
                self.width = min(self.open_to, self.width + SPEED * dt)
                done = self.width >= self.open_to - 1e-6
            else:
                stop_at = max(self.open_to, self.object_width or 0.0)
                self.width = max(stop_at, self.width - SPEED * dt)
                done = self.width <= stop_at + 1e-6
            if done:
                self.state = "OPEN"
        elif self.state == "DETACHING" and now >= self._detach_until:
            self.state = "DETACHED"
