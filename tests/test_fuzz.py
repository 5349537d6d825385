"""Fuzzing every parser that reads the outside world: no crash, no hang, a clear error."""

from __future__ import annotations

import json

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.config import ConfigError, load_config
from controller.endeffectors.bus import Codec
from controller.jaka import wire
from sim.scene import Scene

json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
                           lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=8), c, max_size=5),
                           max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_splitter_survives_any_bytes(data):
    sp = wire.JsonStreamSplitter(max_object=512)
    for obj in sp.feed(data):
        assert isinstance(obj, dict)
    assert sp.pending_bytes <= len(data)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["joint_actual_position", "actual_position", "powered_on", "enabled",
                                        "emergency_stop", "protective_stop", "errcode", "errmsg", "len"]),
                       json_values, max_size=9))
def test_feed_parser_accepts_or_raises_valueerror(frame):
    try:
        fs = wire.parse_feed(frame)
    except ValueError:
        return
    assert fs.q.shape == (6,)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["errorCode", "errorMsg", "cmdName", "x"]), json_values, max_size=4))
def test_command_reply_checks_never_crash(reply):
    ok, code = wire.is_success(reply), wire.error_code(reply)
    assert isinstance(ok, bool) and isinstance(code, str)
    if ok:  # only the two spellings of zero the protocol uses; a bool or float is malformed
        assert reply["errorCode"] == "0" or (type(reply["errorCode"]) is int and reply["errorCode"] == 0)
    assert not wire.is_success({"errorCode": False}) and not wire.is_success({"errorCode": 0.0})


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_can_decode_never_crashes(arb_id, data):
    c = Codec()
    try:
        c.decode(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
    except ValueError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=400))
def test_config_parser_gives_problems_not_tracebacks(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_text(text)
    try:
        load_config(path)
    except ConfigError as exc:
        assert exc.problems and all(isinstance(p, str) and "\n" not in p for p in exc.problems)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["seed", "tomato_center", "tomato_radius", "branch_start", "branch_end",
                                        "branch_radius", "branch_point", "tomato_arm", "tomato_approach",
                                        "branch_approach", "goal_q", "obstacles", "version", "bogus"]),
                       json_values, max_size=12))
def test_scene_loader_raises_valueerror_only(d):
    try:
        Scene.from_dict(json.loads(json.dumps(d)))
    except ValueError:
        pass


_record = st.fixed_dictionaries({
    "seed": st.one_of(st.integers(-5, 10**7), st.text(max_size=5), st.none(), st.floats(allow_nan=True)),
    "files": st.one_of(st.dictionaries(st.sampled_from(["color", "depth", "mask"]),
                                       st.one_of(st.text(max_size=12), st.integers(), st.none())),
                       st.text(max_size=5), st.none()),
})


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(_record.map(json.dumps), st.text(max_size=40)), max_size=6))
def test_dataset_index_reader_raises_valueerror_only(tmp_path_factory, lines):
    from sim.dataset import read_index

    d = tmp_path_factory.mktemp("idx")
    (d / "frames.jsonl").write_text("\n".join(lines))
    try:
        frames = read_index(d)
    except ValueError:
        return
    for f in frames:  # what it accepts is usable: integer seeds, three relative file names
        int(f["seed"])
        assert all(".." not in f["files"][k] for k in ("color", "depth", "mask"))
