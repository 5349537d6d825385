"""The arm driver interface (SI units inside: rad, m, s), the dual-arm composition, and backends by name.

A backend is named in the configuration ("jaka-tcp", "pybullet"); the registry maps each name to
"module:Class" and imports it only when asked, so the controller never imports the simulator.
"""

from __future__ import annotations

import importlib
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np


class DriverError(RuntimeError):
    """A driver operation failed (time-out, refused command, lost link)."""


@dataclass
class ArmState:
    """One arm's latest state. Angles rad, lengths m, `stamp` = time.monotonic() of the frame (s)."""

    q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    tcp_position: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m, in the arm's base frame
    tcp_rpy: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad, fixed-axis X-Y-Z
    powered: bool = False
    enabled: bool = False
    in_servo: bool = False
    estop: bool = False
    protective_stop: bool = False
    error_code: str = "0x0"
    error_msg: str = ""
    stamp: float = 0.0
    link_ok: bool = False

    @property
    def age(self) -> float:
        """Seconds since this state was received (inf when never)."""
        return time.monotonic() - self.stamp if self.stamp > 0 else float("inf")

    @property
    def faulted(self) -> bool:
        return self.estop or self.protective_stop or self.error_code not in ("0x0", "0", "")


class ArmDriver(ABC):
    """One arm's controller. Implementations: JakaTcpDriver (the real protocol), BulletArmDriver (sim)."""

    name: str = "arm"
    fault: str | None = None

    def reconnect(self) -> None:
        self.close()
        self.connect()

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def power_on(self) -> None: ...

    @abstractmethod
    def enable(self) -> None: ...

    @abstractmethod
    def enter_servo(self) -> None:
        """Enter servo mode and start streaming from the measured joints."""

    @abstractmethod
    def leave_servo(self) -> None: ...

    @abstractmethod
    def state(self) -> ArmState: ...

    @abstractmethod
    def command(self, q_target: np.ndarray) -> None:
        """Hand over the latest joint target (rad, 6); the stream moves there jerk-limited."""

    @abstractmethod
    def stop(self) -> None:
        """Halt: hold the current position (the stream keeps the arm where it is)."""

    @abstractmethod
    def close(self) -> None: ...

    def clear_error(self) -> None:  # pragma: no cover - optional
        raise DriverError(f"{self.name}: clear_error not supported")

    def startup(self) -> None:
        """The full handshake: connect → power on → enable → servo mode."""
        self.connect()
        self.power_on()
        self.enable()
        self.enter_servo()


class DualArmDriver:
    """Both arms in the robot model's joint order (left j1-j6, right j1-j6)."""

    def __init__(self, left: ArmDriver, right: ArmDriver) -> None:
        self.arms = {"left": left, "right": right}

    def startup(self) -> None:
        for d in self.arms.values():
            d.startup()

    def states(self) -> dict[str, ArmState]:
        return {k: d.state() for k, d in self.arms.items()}

    def faults(self) -> dict[str, str]:
        """What each faulted arm's controller says of its fault ("code message"), by arm name;
        an arm whose state cannot be read says why."""
        out = {}
        for k, d in self.arms.items():
            try:
                s = d.state()
            except DriverError as exc:
                out[k] = f"state unreadable: {exc}"
                continue
            if s.faulted:
                out[k] = " ".join(x for x in (s.error_code, s.error_msg, "e-stop" if s.estop else "") if x)
        return out

    def joints(self) -> np.ndarray:
        s = self.states()
        return np.concatenate([s["left"].q, s["right"].q])

    def command(self, q12: np.ndarray) -> None:
        q12 = np.asarray(q12, dtype=float)
        if q12.shape != (12,) or not np.all(np.isfinite(q12)):
            raise DriverError("dual-arm command must be 12 finite joint values (rad)")
        self.arms["left"].command(q12[:6])
        self.arms["right"].command(q12[6:])

    def stop(self) -> None:
        for d in self.arms.values():
            d.stop()

    def leave_servo(self) -> None:
        for d in self.arms.values():
            try:
                d.leave_servo()
            except DriverError:
                pass

    def close(self) -> None:
        for d in self.arms.values():
            d.close()


BACKENDS = {
    "jaka-tcp": "controller.jaka.driver:JakaTcpDriver",
    "pybullet": "rig.bullet_driver:BulletArmDriver",
}


def load_backend(name: str):
    """The driver class registered under `name` (imported on demand)."""
    if name not in BACKENDS:
        raise ValueError(f"unknown driver backend {name!r}; expected one of {sorted(BACKENDS)}")
    module, cls = BACKENDS[name].split(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as exc:
        raise ValueError(f"driver backend {name!r} needs {exc.name}, which is not installed") from None
