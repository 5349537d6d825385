"""End-effectors over python-can's virtual bus: DBC, client, firmware nodes, faults, heartbeats."""

from __future__ import annotations

import time
import uuid

import can
import pytest

from controller.endeffectors.bus import BusConfig, Codec, open_bus
from controller.endeffectors.client import EndEffectorClient, GripperError, wire_width_mm
from firmware_stubs.gripper import SPEED, GripperNode


@pytest.fixture
def rig():
    channel = f"test-{uuid.uuid4().hex[:8]}"
    fw_bus = open_bus(BusConfig(channel=channel))
    # one end effector on each arm; until told otherwise the client gives the right one the fruit
    nodes = {role: GripperNode(fw_bus if arm == "left" else open_bus(BusConfig(channel=channel)), arm).start()
             for role, arm in (("branch", "left"), ("tomato", "right"))}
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
    msg = c.encode("right", "CMD", Command="CLOSE", ForcePct=40, Seq=3, Width=0, Twist=0)
    assert msg.arbitration_id == 0x102 and c.encode("left", "CMD", Command="OPEN", ForcePct=40, Seq=3, Width=0,
                                                    Twist=0).arbitration_id == 0x101
    assert c.decode(msg) == ("right", "CMD", {"Command": "CLOSE", "Twist": 0, "ForcePct": 40, "Seq": 3, "Width": 0})
    with pytest.raises(Exception):
        c.encode("right", "CMD", Command="CLOSE", ForcePct=140, Seq=3, Width=0, Twist=0)
    with pytest.raises(Exception):  # every signal of the frame is given
        c.encode("right", "CMD", Command="CLOSE", ForcePct=40, Seq=3, Width=0)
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
    assert client.detach().state == "DETACHED" and nodes["tomato"].twist == 1  # the positive way by default
    client.close_on_object("tomato")
    assert client.detach(twist=-1).state == "DETACHED" and nodes["tomato"].twist == -1
    with pytest.raises(ValueError, match="twist"):
        client.detach(twist=0)
    assert client.open("tomato").state == "OPEN"
    assert client.open("branch").width == pytest.approx(0.12, abs=1e-3)


def test_the_roles_go_to_the_end_effectors_of_the_arms_the_attempt_assigned(rig):
    """Both arms carry the same end effector: bound the other way round, the left arm's takes
    the fruit (CLOSE, DETACH) and the right arm's the branch; a node may also be named."""
    client, nodes = rig
    left, right = nodes["branch"], nodes["tomato"]  # as the fixture's default binding has them
    client.bind("left")
    assert client.node("tomato") == "left" and client.node("branch") == "right" and client.node("right") == "right"
    left.object_width, right.object_width = 0.07, 0.012
    client.close_on_object("tomato")
    assert left.state == "HOLDING" and right.state == "OPEN"
    assert client.detach(twist=-1).state == "DETACHED" and left.twist == -1
    client.close_on_object("branch")
    assert right.state == "HOLDING" and client.state("branch").width == pytest.approx(0.012, abs=1e-3)
    assert client.open("right").state == "OPEN" and client.open("tomato").state == "OPEN"
    with pytest.raises(ValueError, match="unknown gripper"):
        client.state("middle")
    with pytest.raises(ValueError, match="tomato_arm"):
        client.bind("middle")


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


def test_the_wire_width_of_an_open():
    assert wire_width_mm(None) == 0.0  # fully open
    assert wire_width_mm(0.0903) == 90.5  # 0.5 mm steps
    assert wire_width_mm(0.2) == 0.0  # wider than the frame carries: fully open
    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="positive length"):
            wire_width_mm(bad)


def test_pre_shaped_jaws_narrow_without_gripping_and_a_close_goes_on_from_there(rig):
    client, nodes = rig
    s = client.open("tomato", width=0.09)
    assert s.state == "OPEN" and s.width == pytest.approx(0.09, abs=1e-3) and s.force == 0
    nodes["tomato"].object_width = 0.06
    t0 = time.monotonic()
    s = client.close_on_object("tomato")
    took = time.monotonic() - t0
    assert s.state == "HOLDING" and s.width == pytest.approx(0.06, abs=1e-3)
    assert took < 0.8 * (0.12 - 0.06) / SPEED  # from 9 cm, not from wide open
    client.open("tomato")  # no width: fully open again
    assert client.state("tomato").width == pytest.approx(0.12, abs=1e-3)


def test_a_pre_shape_is_sent_without_waiting_and_stops_at_what_lies_between_the_jaws(rig):
    client, nodes = rig
    t0 = time.monotonic()
    client.preshape("tomato", 0.06)
    assert time.monotonic() - t0 < 0.05  # the jaws move while the arm does
    time.sleep(0.05)
    assert client.state("tomato").state == "OPENING"
    deadline = time.monotonic() + 2.0
    while client.state("tomato").state != "OPEN" and time.monotonic() < deadline:
        time.sleep(0.02)
    s = client.state("tomato")
    assert s.state == "OPEN" and s.width == pytest.approx(0.06, abs=1e-3)
    nodes["branch"].object_width = 0.05  # a narrowing meets what lies between the jaws: it stops there, no grip
    s = client.open("branch", width=0.03)
    assert s.state == "OPEN" and s.width == pytest.approx(0.05, abs=1e-3) and s.force == 0
    nodes["branch"].inject("mute_heartbeat")
    time.sleep(0.5)
    with pytest.raises(GripperError, match="node lost"):
        client.preshape("branch", 0.05)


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
