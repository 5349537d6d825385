"""The one wrapper around python-can: opening a bus from configuration, encoding via the DBC.

Interfaces: "virtual" (python-can's in-process bus, the default), "udp_multicast" (a virtual bus
that crosses processes on one machine), "socketcan" (a real or vcan interface, when configured).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can
import cantools

DBC_PATH = Path(__file__).with_name("endeffector.dbc")
#: end effector node (the arm it is on) → DBC message prefix; both arms carry the same end effector
NODES = {"left": "LEFT", "right": "RIGHT"}


@dataclass
class BusConfig:
    interface: str = "virtual"
    channel: str = "harvest"
    bitrate: int = 1_000_000


def load_db():
    return cantools.database.load_file(str(DBC_PATH))


def open_bus(cfg: BusConfig) -> can.BusABC:
    """Open the configured bus; raises can.CanError (with the reason) when it is not available."""
    kw: dict = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.interface == "virtual":
        kw["receive_own_messages"] = False
    elif cfg.interface == "udp_multicast":
        from can.interfaces.udp_multicast import UdpMulticastBus

        kw["channel"] = cfg.channel if cfg.channel.count(".") == 3 else UdpMulticastBus.DEFAULT_GROUP_IPv4
    elif cfg.interface == "socketcan":
        pass
    else:
        raise can.CanInterfaceNotImplementedError(f"unsupported CAN interface {cfg.interface!r}")
    return can.Bus(**kw)


class Codec:
    """Encode and decode the end-effector messages by node and kind (CMD, STATUS, FAULT, HEARTBEAT)."""

    def __init__(self) -> None:
        self.db = load_db()
        self._by_id = {m.frame_id: m for m in self.db.messages}

    def message(self, node: str, kind: str):
        return self.db.get_message_by_name(f"{NODES[node]}_{kind}")

    def encode(self, node: str, kind: str, **signals) -> can.Message:
        m = self.message(node, kind)
        data = m.encode(signals, strict=True)  # strict: out-of-range values raise EncodeError
        return can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)

    def decode(self, msg: can.Message) -> tuple[str, str, dict] | None:
        """(node, kind, signals) of a known frame; None for unknown ids; ValueError for bad data."""
        m = self._by_id.get(msg.arbitration_id)
        if m is None or msg.is_extended_id:
            return None
        try:
            signals = m.decode(bytes(msg.data), decode_choices=True, allow_truncated=False)
        except Exception as exc:  # cantools raises DecodeError / ValueError on short or bad frames
            raise ValueError(f"bad {m.name} frame: {exc}") from None
        node_prefix, kind = m.name.split("_", 1)
        node = {v: k for k, v in NODES.items()}[node_prefix]
        return node, kind, {k: (str(v) if hasattr(v, "name") else v) for k, v in signals.items()}
