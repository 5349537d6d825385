"""End-effectors over python-can's virtual bus: DBC, client, firmware nodes, faults, heartbeats."""

from __future__ import annotations

import time
import uuid

import can
import pytest

from controller.endeffectors.bus import BusConfig, Codec, open_bus
from controller.endeffectors.client import EndEffectorClient, GripperError
from firmware_stubs.gripper import GripperNode


@pytest.fixture
def rig():
    channel = f"test-{uuid.uuid4().hex[:8]}"
    fw_bus = open_bus(BusConfig(channel=channel))
    nodes = {n: GripperNode(fw_bus if n == "branch" else open_bus(BusConfig(channel=channel)), n).start()
             for n in ("branch", "tomato")}
    client = EndEffectorClient(BusConfig(channel=channel))
    client.channel = channel
    client.wait_alive(1.0)
    yield client, nodes
    client.close()
    for n in nodes.values():
        n.close()
        time.sleep(0.02)
        n.bus.shutdown()


def test_dbc_round_trip_and_strict_ranges():
    c = Codec()
    msg = c.encode("tomato", "CMD", Command="CLOSE", ForcePct=40, Seq=3)
    assert msg.arbitration_id == 0x102
    assert c.decode(msg) == ("tomato", "CMD", {"Command": "CLOSE", "ForcePct": 40, "Seq": 3})
    with pytest.raises(Exception):
        c.encode("tomato", "CMD", Command="CLOSE", ForcePct=140, Seq=3)
    with pytest.raises(ValueError):
        c.decode(can.Message(arbitration_id=0x182, data=b"\x01", is_extended_id=False))
    assert c.decode(can.Message(arbitration_id=0x555, data=b"", is_extended_id=False)) is None


def test_close_detach_release(rig):
    client, nodes = rig
    nodes["branch"].object_width = 0.012
    s = client.close_on_object("branch")
    assert s.state == "HOLDING" and abs(s.width - 0.012) < 1e-3 and s.force > 0
    nodes["tomato"].object_width = 0.10
    client.close_on_object("tomato")
    assert client.detach().state == "DETACHED"
    assert client.open("tomato").state == "OPEN"
    assert client.open("branch").width == pytest.approx(0.12, abs=1e-3)


def test_opening_until_clear_returns_on_the_way_and_the_jaws_go_on_opening(rig):
    client, nodes = rig
    nodes["branch"].object_width = 0.012
    client.close_on_object("branch")
    t0 = time.monotonic()
    s = client.open("branch", clear=0.042)
    early = time.monotonic() - t0
    assert s.state == "OPENING" and 0.042 <= s.width < 0.12  # free of the peduncle, not yet open
    t0 = time.monotonic()
    assert client.open("branch").state == "OPEN"  # and they do open all the way
    assert early < 0.6 and time.monotonic() - t0 > 0.2  # 3 cm of the 10.8 cm of travel (0.15 m/s)


def test_a_fruit_that_slips_out_during_detach_fails_it_at_once(rig):
    import threading

    client, nodes = rig
    nodes["tomato"].object_width = 0.10
    client.close_on_object("tomato")
    threading.Timer(0.1, nodes["tomato"].lose_object).start()
    t0 = time.monotonic()
    with pytest.raises(GripperError, match="slipped out"):
        client.detach(timeout=5.0)
    assert time.monotonic() - t0 < 1.0  # not the 5 s time-out


def test_closing_on_nothing_is_an_error(rig):
    client, _ = rig
    with pytest.raises(GripperError, match="nothing"):
        client.close_on_object("branch")


def test_stall_fault_and_reset(rig):
    client, nodes = rig
    nodes["tomato"].object_width = 0.1
    nodes["tomato"].inject("stall")
    with pytest.raises(GripperError, match="STALL"):
        client.close_on_object("tomato")
    nodes["tomato"].inject("clear")
    client.reset("tomato")
    assert client.state("tomato").fault == "NONE"
    client.close_on_object("tomato")


def test_missing_heartbeat_means_a_lost_node(rig):
    client, nodes = rig
    nodes["branch"].inject("mute_heartbeat")
    time.sleep(client.heartbeat_timeout + 0.1)
    assert not client.alive("branch") and client.alive("tomato")
    with pytest.raises(GripperError, match="lost"):
        client.close_on_object("branch")


def test_ignored_command_times_out(rig):
    client, nodes = rig
    nodes["branch"].inject("ignore_commands")
    with pytest.raises(GripperError, match="not done"):
        client.execute("branch", "CLOSE", {"HOLDING"}, timeout=0.3)


def test_a_lost_command_frame_is_sent_again_and_run_once(rig):
    client, nodes = rig
    nodes["branch"].object_width = 0.01
    nodes["branch"].inject("drop_next_command")
    assert client.close_on_object("branch").state == "HOLDING"
    assert client.resent >= 1
    assert nodes["branch"].commands.count("CLOSE") == 1
    seq = client.send("branch", "OPEN")  # a repeat of a frame that did arrive runs once
    client.send("branch", "OPEN", seq=seq)
    time.sleep(0.15)
    assert nodes["branch"].commands.count("OPEN") == 1


def test_garbage_frames_are_counted_not_fatal(rig):
    client, nodes = rig
    other = open_bus(BusConfig(channel=client.channel))
    other.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))  # a truncated status
    other.send(can.Message(arbitration_id=0x7FF, data=b"\xff" * 8, is_extended_id=False))  # someone else's id
    time.sleep(0.1)
    other.shutdown()
    assert client.bad_frames >= 1
    nodes["branch"].object_width = 0.01
    assert client.close_on_object("branch").state == "HOLDING"
