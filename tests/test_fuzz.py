"""Fuzzing every parser that reads the outside world: no crash, no hang, a clear error.

Each parser either returns a well-formed value or raises its documented error type, never
another exception; what it returns is checked against an independent statement of the format
(the bit layout of the DBC, the schema, the scene invariants), not just caught.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import Phase, example, find, given, settings
from hypothesis import strategies as st

from controller.config import SCHEMA, ConfigError, load_config
from controller.endeffectors.bus import NODES, Codec
from controller.jaka import wire
from sim.scene import Obstacle, Scene

ROOT = Path(__file__).resolve().parent.parent

scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10)
json_values = st.recursive(scalars,
                           lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=8), c, max_size=5),
                           max_leaves=20)
# JSON that survives a round trip with ==: no NaN (NaN != NaN)
json_comparable = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=10),
                               lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                               max_leaves=12)
json_objects = st.dictionaries(st.text(max_size=8), json_comparable, max_size=5)


# ---------------------------------------------------------------------- JSON stream splitter
def feed_in_parts(sp: wire.JsonStreamSplitter, data: bytes, cuts: list[int]) -> list[dict]:
    bounds = sorted({min(c, len(data)) for c in cuts})
    out: list[dict] = []
    for a, b in zip([0, *bounds], [*bounds, len(data)]):
        out += sp.feed(data[a:b])
    return out


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000), st.lists(st.integers(0, 2000), max_size=8))
def test_splitter_survives_any_bytes_in_any_read_sizes(data, cuts):
    """TCP keeps no message boundaries: the same bytes, read in any sizes, give the same objects,
    the same count of refused objects and the same partial object left over."""
    whole = wire.JsonStreamSplitter(max_object=512)
    objs = whole.feed(data)
    assert all(isinstance(o, dict) for o in objs)
    assert whole.pending_bytes <= len(data)
    parts = wire.JsonStreamSplitter(max_object=512)
    assert feed_in_parts(parts, data, cuts) == objs
    assert (parts.bad_objects, parts.pending_bytes) == (whole.bad_objects, whole.pending_bytes)


garbage = st.binary(max_size=30).map(lambda b: b.replace(b"{", b""))  # anything but an object's start


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(garbage, json_objects, st.booleans()), max_size=6), garbage,
       st.lists(st.integers(0, 3000), max_size=8))
def test_splitter_finds_every_object_between_garbage(items, tail, cuts):
    """Objects (strings with braces, escapes, UTF-8 included) between bytes that cannot start an
    object: every object comes out, in order, and only the non-whitespace garbage is counted."""
    stream = b"".join(g + json.dumps(o, ensure_ascii=ascii_only).encode() for g, o, ascii_only in items) + tail
    sp = wire.JsonStreamSplitter()
    assert feed_in_parts(sp, stream, cuts) == [o for _, o, _ in items]
    assert sp.bad_objects == 0 and sp.pending_bytes == 0
    dropped = b"".join(g for g, _, _ in items) + tail
    assert sp.garbage_bytes == len(dropped) - sum(dropped.count(c) for c in b" \t\r\n")


# ---------------------------------------------------------------------- state feed frames
def six_values(elements):
    """Lists of 6 (the wire's joint and pose arrays) as well as any other JSON value."""
    return st.lists(elements, min_size=6, max_size=6)


wire_arrays = st.one_of(json_values, six_values(scalars), six_values(st.floats(-720, 720)),
                        six_values(st.integers(-720, 720)))
FEED_KEYS = ["joint_actual_position", "actual_position", "powered_on", "enabled", "emergency_stop",
             "protective_stop", "errcode", "errmsg", "len"]


@st.composite
def feed_frames(draw):
    keys = draw(st.lists(st.sampled_from(FEED_KEYS), unique=True, max_size=len(FEED_KEYS)))
    return {k: draw(wire_arrays if k.endswith("position") else json_values) for k in keys}


def verdict(values) -> str:
    """Whether the wire's "6 finite numbers" must be accepted ("ok"), refused ("bad"), or either:
    a numeric string or a bool is not a number on the wire, but the format does not forbid it."""
    if not isinstance(values, list) or len(values) != 6:
        return "bad"
    out = "ok"
    for v in values:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if not math.isfinite(v):
                return "bad"
        elif isinstance(v, bool):
            out = "either"
        elif isinstance(v, str):
            try:
                if not math.isfinite(float(v)):
                    return "bad"
            except ValueError:
                return "bad"
            out = "either"
        else:
            return "bad"  # None, a list, an object
    return out


@settings(max_examples=300, deadline=None)
@given(feed_frames())
def test_feed_parser_accepts_or_raises_valueerror(frame):
    try:
        fs = wire.parse_feed(frame)
    except ValueError:
        fs = None
    vq = verdict(frame["joint_actual_position"]) if "joint_actual_position" in frame else "bad"
    vp = verdict(frame.get("actual_position", [0] * 6))
    if "bad" in (vq, vp):
        assert fs is None, f"accepted a frame with bad arrays: {frame}"
    elif vq == vp == "ok":
        assert fs is not None, f"refused a well-formed frame: {frame}"
    if fs is None:
        return
    assert fs.q.shape == (6,) and fs.q.dtype == float and np.all(np.isfinite(fs.q))
    assert fs.tcp_position.shape == (3,) and fs.tcp_rpy.shape == (3,)
    if vq == "ok":  # degrees on the wire, rad inside
        np.testing.assert_allclose(fs.q, np.radians(np.array(frame["joint_actual_position"], dtype=float)), rtol=1e-12)
    if vp == "ok":  # mm and deg on the wire, m and rad inside
        pose = frame.get("actual_position", [0] * 6)
        np.testing.assert_allclose(fs.tcp_position, np.array(pose[:3], dtype=float) / 1000.0, rtol=1e-12)
        np.testing.assert_allclose(fs.tcp_rpy, np.radians(np.array(pose[3:], dtype=float)), rtol=1e-12)
    for key, flag in (("powered_on", fs.powered), ("enabled", fs.enabled), ("emergency_stop", fs.estop),
                      ("protective_stop", fs.protective_stop)):
        assert type(flag) is bool
        v = frame.get(key)
        if isinstance(v, bool):
            assert flag is v, (key, v)
        elif v is None or isinstance(v, (list, dict)):
            assert flag is False, (key, v)  # absent or not a flag: not set
    assert fs.error_code == str(frame.get("errcode", "0x0")) and fs.error_msg == str(frame.get("errmsg", ""))


def test_feed_parser_refuses_an_integer_beyond_float_range():
    frame = json.loads('{"joint_actual_position": [1' + "0" * 400 + ", 0, 0, 0, 0, 0]}")
    with pytest.raises(ValueError):
        wire.parse_feed(frame)


# ---------------------------------------------------------------------- command replies
@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["errorCode", "errorMsg", "cmdName", "x"]), json_values, max_size=4))
def test_command_reply_checks_never_crash(reply):
    ok, code = wire.is_success(reply), wire.error_code(reply)
    assert isinstance(ok, bool) and isinstance(code, str)
    assert code == str(reply.get("errorCode"))
    # success is exactly the two spellings of zero the protocol uses; a bool or float is malformed
    c = reply.get("errorCode")
    assert ok == (c == "0" or (type(c) is int and c == 0)), reply


def test_command_reply_zero_spellings():
    assert wire.is_success({"errorCode": "0"}) and wire.is_success({"errorCode": 0})
    for bad in (False, 0.0, "0.0", "", None, "00", [0]):
        assert not wire.is_success({"errorCode": bad}), bad
    assert not wire.is_success({})


# ---------------------------------------------------------------------- CAN frames
CODEC = Codec()
DBC = {m.frame_id: m for m in CODEC.db.messages}
NODE_OF = {v: k for k, v in NODES.items()}


def expected_signals(m, data: bytes) -> dict:
    """The DBC's layout read independently of cantools: every signal is little-endian unsigned
    (@1+), value = raw · scale + offset, or the choice's name where the DBC names that raw value."""
    bits = int.from_bytes(data[: m.length], "little")
    out = {}
    for s in m.signals:
        assert s.byte_order == "little_endian" and not s.is_signed, "the oracle reads @1+ signals only"
        raw = (bits >> s.start) & ((1 << s.length) - 1)
        out[s.name] = str(s.choices[raw]) if s.choices and raw in s.choices else raw * s.scale + s.offset
    return out


@settings(max_examples=500, deadline=None)
@given(st.one_of(st.integers(0, 0x7FF), st.sampled_from(sorted(DBC))), st.binary(max_size=8), st.booleans())
def test_can_decode_never_crashes(arb_id, data, extended):
    msg = can.Message(arbitration_id=arb_id, data=data, is_extended_id=extended)
    m = DBC.get(arb_id)
    try:
        out = CODEC.decode(msg)
    except ValueError:
        assert m is not None and not extended, "ValueError for a frame that is not ours"
        assert len(data) < m.length, f"a full-length {m.name} frame refused"
        return
    if m is None or extended:
        assert out is None, "an unknown frame decoded"
        return
    assert len(data) >= m.length, f"a short {m.name} frame ({len(data)} of {m.length} bytes) decoded"
    node, kind, signals = out
    assert f"{NODES[node]}_{kind}" == m.name and NODE_OF[m.name.split('_', 1)[0]] == node
    want = expected_signals(m, data)
    assert set(signals) == set(want)
    for k, v in want.items():
        assert signals[k] == (v if isinstance(v, str) else pytest.approx(v)), (m.name, k, signals[k], v)


def in_range_signals(m):
    """Values every signal of `m` may carry: a named choice or a number on its scale within [min, max]."""
    parts = {}
    for s in m.signals:
        if s.choices:
            parts[s.name] = st.sampled_from([str(c) for c in s.choices.values()])
        else:
            lo, hi = round((s.minimum - s.offset) / s.scale), round((s.maximum - s.offset) / s.scale)
            parts[s.name] = st.integers(lo, hi).map(lambda r, s=s: r * s.scale + s.offset)
    return st.fixed_dictionaries(parts)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(DBC)).flatmap(lambda i: st.tuples(st.just(i), in_range_signals(DBC[i]))))
def test_can_encode_decode_round_trip(case):
    arb_id, signals = case
    m = DBC[arb_id]
    prefix, kind = m.name.split("_", 1)
    msg = CODEC.encode(NODE_OF[prefix], kind, **signals)
    assert msg.arbitration_id == arb_id and len(msg.data) == m.length and not msg.is_extended_id
    node, kind2, back = CODEC.decode(msg)
    assert (node, kind2) == (NODE_OF[prefix], kind)
    assert back == {k: (v if isinstance(v, str) else pytest.approx(v)) for k, v in signals.items()}


# ---------------------------------------------------------------------- service configuration
def _leaves(schema: dict, prefix: str = "") -> dict:
    out = {}
    for k, spec in schema.items():
        out.update(_leaves(spec, prefix + k + ".") if isinstance(spec, dict) else {prefix + k: spec})
    return out


LEAVES = _leaves(SCHEMA)


def expected_config(data: dict, base: Path) -> tuple[dict, set[str]]:
    """What load_config must make of parsed TOML `data`: the full configuration (given values,
    else defaults; ints promoted for float keys; files resolved against `base`) and the keys that
    must each be named in a problem (unknown, not a table, wrong type, out of range, no such file)."""
    cfg: dict = {}
    bad: set[str] = set()

    def walk(section: dict, given, prefix: str, out: dict) -> None:
        if not isinstance(given, dict):
            bad.add(prefix.rstrip(".") or "config")
            given = {}
        bad.update(prefix + k for k in given if k not in section)
        for k, spec in section.items():
            if isinstance(spec, dict):
                out[k] = {}
                walk(spec, given.get(k, {}), prefix + k + ".", out[k])
                continue
            if k not in given:
                out[k] = spec.default
                continue
            v = given[k]
            if spec.type is float and type(v) is int:
                v = float(v)
            ok = isinstance(v, spec.type) and not (isinstance(v, bool) and spec.type is not bool)
            ok = ok and not (spec.check and spec.check(v))
            if ok and spec.file:
                p = Path(v) if Path(v).is_absolute() else base / v
                ok, v = p.is_file(), str(p)
            if ok:
                out[k] = v
            else:
                bad.add(prefix + k)

    walk(SCHEMA, data, "", cfg)
    return cfg, bad


def keys_clash(cfg: dict) -> bool:
    """The rules between keys, broken: the four arm endpoints (host, port), hosts
    case-insensitive, are not distinct, or the approach's policy steps a cycle × the joint step ×
    the loop rate drive a joint faster than the arms' rated 180 deg/s."""
    ends = [(cfg["arms"][a]["host"].lower(), cfg["arms"][a][k]) for a in ("left", "right")
            for k in ("command_port", "state_port")]
    pace = cfg["harvest"]["policy_steps_per_cycle"] * cfg["safety"]["max_joint_step_deg"] * cfg["rates"]["loop_hz"]
    return len(set(ends)) < len(ends) or pace > 180.0 + 1e-9


def problem_key(problem: str) -> str:
    return problem.split(": ", 1)[0]


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=400))
def test_config_parser_gives_problems_not_tracebacks(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_text(text)
    try:
        data = tomllib.loads(path.read_text())  # what the loader reads: text mode ("\r" → "\n")
    except (tomllib.TOMLDecodeError, UnicodeDecodeError):
        data = None
    try:
        cfg = load_config(path, base=ROOT)
    except ConfigError as exc:
        assert exc.problems and all(isinstance(p, str) and "\n" not in p for p in exc.problems)
        if data is None:
            assert len(exc.problems) == 1 and "not valid TOML" in exc.problems[0]
        else:
            want, bad = expected_config(data, ROOT)
            assert bad or keys_clash(want), f"a valid config refused: {exc.problems}"
        return
    assert data is not None, "text that is not TOML accepted"
    want, bad = expected_config(data, ROOT)
    assert not bad and not keys_clash(want) and cfg == want


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # printable ASCII only: JSON's escapes are TOML's
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)  # int, or a float: 0.5, 1e-05, inf, -inf are TOML floats


config_keys = st.sampled_from(sorted(LEAVES) + ["arms.wheels", "camera.zoom", "bogus.key", "rates.loop_hz_max"])
#: a value each key accepts and that differs from its default (so an accepted file shows it was read)
GOOD = {"arms.backend": "pybullet", "arms.speed_fraction": 0.3, "arms.left.host": "10.0.0.9", "arms.left.command_port": 1,
        "arms.left.state_port": 65535, "arms.right.host": "robot-b", "arms.right.command_port": 20001,
        "arms.right.state_port": 20000, "camera.backend": "realsense", "camera.host": "10.0.0.5", "camera.port": 7,
        "camera.extrinsic": [[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]], "can.interface": "socketcan",
        "can.channel": "can0", "can.heartbeat_timeout_s": 5, "models.policy": "models/policy-mlp.onnx",
        "models.segmenter": "models/segmenter.onnx", "rates.loop_hz": 125, "rates.realtime": False,
        "safety.limit_margin_deg": 0.0, "safety.max_state_age_s": 0.2, "safety.max_perception_age_s": 2.0,
        "safety.max_policy_age_s": 1, "safety.max_tracking_error_rad": 0.25, "records.path": "/tmp/r.sqlite",
        "service.max_attempts": 1_000_000_000, "service.idle_s": 0.2}
config_values = st.one_of(
    st.integers(-10, 200_000), st.floats(allow_nan=False), st.booleans(),
    st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=12),
    st.sampled_from(["jaka-tcp", "pybullet", "socket", "realsense", "virtual", "udp_multicast",
                     "models/policy-mlp.onnx", "models/segmenter.onnx", "models/none.onnx"]),
    st.lists(st.lists(st.integers(-2, 2) | st.floats(-2, 2), min_size=4, max_size=4), min_size=3, max_size=5),
)


@st.composite
def config_entries(draw, min_size: int = 0):
    keys = draw(st.lists(config_keys, unique=True, min_size=min_size, max_size=8))
    return {k: draw(st.sampled_from([GOOD[k]]) if k in GOOD and draw(st.booleans()) else config_values) for k in keys}


def test_good_config_values_differ_from_the_defaults():
    assert set(GOOD) <= set(LEAVES), "GOOD names a key the schema no longer has"
    for k, v in GOOD.items():
        assert v != LEAVES[k].default, k


@settings(max_examples=300, deadline=None)
@given(config_entries())
@example(given_values={"rates.loop_hz": 125})  # 2 steps of 1 deg at 125 Hz: faster than the arms' rating
@example(given_values={"rates.loop_hz": 90})  # 180 deg/s: just within it
def test_config_parser_accepts_exactly_the_schema(tmp_path_factory, given_values):
    """TOML of schema keys (and a few unknown ones) with values of every type: accepted exactly
    when every value fits its key, then with those values and the defaults; else one problem per
    offending key, and none for a key that is fine."""
    tables: dict[str, list[str]] = {}
    for dotted, v in given_values.items():
        table, key = dotted.rsplit(".", 1)
        tables.setdefault(table, []).append(f"{key} = {toml_value(v)}")
    text = "".join(f"[{t}]\n" + "\n".join(lines) + "\n" for t, lines in tables.items())
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_text(text)
    data = tomllib.loads(path.read_text())
    want, bad = expected_config(data, ROOT)
    try:
        cfg = load_config(path, base=ROOT)
    except ConfigError as exc:
        assert all("\n" not in p for p in exc.problems)
        if bad:  # the keys' own problems are reported (the rules between keys only when there are none)
            assert {problem_key(p) for p in exc.problems} == bad, exc.problems
        else:
            assert keys_clash(want), f"refused {text!r}: {exc.problems}"
            assert all(problem_key(p).startswith(("arms.left", "arms.right", "harvest.policy_steps_per_cycle"))
                       for p in exc.problems), exc.problems
        return
    assert not bad, f"accepted {text!r} though {sorted(bad)} are wrong"
    assert not keys_clash(want), f"accepted {text!r} though it breaks a rule between keys"
    assert cfg == want


# ---------------------------------------------------------------------- scene files
BASE_SCENE = Scene(
    seed=7, tomato_center=(0.5, 0.1, 0.6), tomato_radius=0.03, branch_start=(0.5, 0.15, 0.5),
    branch_end=(0.5, 0.15, 0.8), branch_radius=0.005, branch_point=(0.5, 0.15, 0.65), tomato_arm="left",
    tomato_approach=(1.0, 0.0, 0.0), branch_approach=(0.0, -1.0, 0.0), goal_q=tuple([0.1] * 12),
    obstacles=[Obstacle("stem", "stem", "cylinder", (0.5, 0.2, 0.5), (0.0, 0.0, 0.0, 1.0), (0.01, 0.5))])
SCENE_KEYS = ["seed", "tomato_center", "tomato_radius", "branch_start", "branch_end", "branch_radius",
              "branch_point", "tomato_arm", "tomato_approach", "branch_approach", "goal_q", "obstacles",
              "version", "bogus"]
DELETE = object()
scene_values = st.one_of(json_values, st.just(DELETE), st.sampled_from(["left", "right", "sphere"]),
                         st.sampled_from([0, 0.03, 0.999, 1, 1.5, 20, -0.01, True, 3, -4]),  # near the bounds
                         st.lists(st.floats(-2, 2), min_size=3, max_size=3),
                         st.lists(st.floats(width=64), min_size=12, max_size=12),
                         st.lists(st.fixed_dictionaries({"name": st.text(max_size=4), "kind": st.just("leaf"),
                                                         "shape": st.sampled_from(["box", "sphere", "cone"]),
                                                         "position": st.just([0.4, 0.0, 0.6]),
                                                         "quat": st.just([0, 0, 0, 1]),
                                                         "size": json_values}), max_size=2))


def well_formed(s: Scene) -> None:
    """The invariants the loader promises for what it returns."""
    assert type(s.seed) is int
    for name in ("tomato_center", "branch_start", "branch_end", "branch_point", "tomato_approach", "branch_approach"):
        v = getattr(s, name)
        assert isinstance(v, tuple) and len(v) == 3 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)
    assert all(isinstance(r, (int, float)) and 0 < r < 1 for r in (s.tomato_radius, s.branch_radius))
    assert s.tomato_arm in ("left", "right")
    assert s.goal_q == () or (len(s.goal_q) == 12 and all(type(v) in (int, float) and math.isfinite(v) for v in s.goal_q))
    assert all(o.shape in ("cylinder", "box", "sphere") and isinstance(o.size, tuple) for o in s.obstacles)


def test_the_base_scene_loads_unchanged():
    assert Scene.from_dict(json.loads(BASE_SCENE.to_json())) == BASE_SCENE


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(SCENE_KEYS), scene_values, min_size=1, max_size=3))
def test_scene_loader_raises_valueerror_only(changes):
    """A valid scene with some keys replaced, added or deleted: either a ValueError naming one of
    the changed keys, or a well-formed scene that survives its own JSON round trip."""
    d = json.loads(BASE_SCENE.to_json())
    for k, v in changes.items():
        if v is DELETE:
            d.pop(k, None)
        else:
            d[k] = v
    d = json.loads(json.dumps(d))
    try:
        scene = Scene.from_dict(d)
    except ValueError as exc:
        named = [k for k in changes if k in str(exc)] or ("obstacle" in str(exc) and "obstacles" in changes)
        assert named, f"{exc} names none of {sorted(changes)}"
        return
    well_formed(scene)
    assert Scene.from_dict(json.loads(scene.to_json())).to_json() == scene.to_json()  # (NaN != NaN: as text)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(SCENE_KEYS), json_values, max_size=12))
def test_scene_loader_refuses_arbitrary_objects(d):
    """Arbitrary objects with a scene's keys: a ValueError (nothing else), or a well-formed scene."""
    try:
        scene = Scene.from_dict(json.loads(json.dumps(d)))
    except ValueError:
        return
    well_formed(scene)


def test_scene_loader_refuses_an_integer_beyond_float_range():
    d = json.loads(BASE_SCENE.to_json())
    d["tomato_center"] = [10**400, 0, 0]
    with pytest.raises(ValueError):
        Scene.from_dict(d)


# ---------------------------------------------------------------------- dataset index
_good_files = st.fixed_dictionaries({k: st.sampled_from(["color/000001.png", "d/0.png", "m.png"])
                                     for k in ("color", "depth", "mask")})
_bad_files = st.one_of(st.dictionaries(st.sampled_from(["color", "depth", "mask"]),
                                       st.one_of(st.text(max_size=12), st.integers(), st.none(),
                                                 st.sampled_from(["000001.png", "../etc/passwd", "a/../b.png"]))),
                       st.fixed_dictionaries({k: st.sampled_from(["color/000001.png", "x..png", "d/0.png"])
                                              for k in ("color", "depth", "mask")}),
                       st.text(max_size=5), st.none())
_record = st.fixed_dictionaries({
    "seed": st.one_of(st.integers(0, 10**7), st.sampled_from([-1, -5]), st.text(max_size=5), st.none(),
                      st.floats(allow_nan=True), st.booleans()),
    "files": st.one_of(_good_files, _bad_files),
})


def valid_record(line: str) -> bool:
    """A frame record: a JSON object with a non-negative integer seed (not a bool) and three file
    names (color, depth, mask) that are strings without '..'."""
    try:
        rec = json.loads(line)
    except ValueError:
        return False
    if not isinstance(rec, dict) or not isinstance(rec.get("files"), dict):
        return False
    files, seed = rec["files"], rec.get("seed")
    return (all(isinstance(files.get(k), str) and ".." not in files[k] for k in ("color", "depth", "mask"))
            and type(seed) is int and seed >= 0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(_record.map(json.dumps), st.text(max_size=40)), max_size=6))
def test_dataset_index_reader_raises_valueerror_only(tmp_path_factory, lines):
    from sim.dataset import read_index

    d = tmp_path_factory.mktemp("idx")
    text = "\n".join(lines)
    (d / "frames.jsonl").write_text(text)
    records = text.splitlines()  # what the reader sees as lines
    try:
        frames = read_index(d)
    except ValueError as exc:
        assert "frames.jsonl:" in str(exc) and not all(valid_record(r) for r in records), exc
        return
    assert all(valid_record(r) for r in records), "a malformed record accepted"
    assert frames == [json.loads(r) for r in records]
    for f in frames:  # what it accepts is usable: integer seeds, three relative file names
        assert type(f["seed"]) is int and f["seed"] >= 0
        assert all(isinstance(f["files"][k], str) and ".." not in f["files"][k] for k in ("color", "depth", "mask"))


def test_dataset_index_without_a_file_is_refused(tmp_path):
    from sim.dataset import read_index

    with pytest.raises(ValueError, match="no frames.jsonl"):
        read_index(tmp_path)


def test_the_strategies_reach_the_accepting_paths():
    """The properties above say something about accepted input only if their strategies produce
    some: each finds an input its parser accepts (and the feed and scene ones, one it refuses)."""
    quick = settings(max_examples=2000, database=None, deadline=None, phases=[Phase.generate])  # found: enough

    def parses(fn, *args) -> bool:
        try:
            fn(*args)
            return True
        except ValueError:
            return False

    find(feed_frames(), lambda f: parses(wire.parse_feed, f), settings=quick)
    find(feed_frames(), lambda f: "joint_actual_position" in f and not parses(wire.parse_feed, f), settings=quick)

    def changed_scene(changes):
        d = json.loads(BASE_SCENE.to_json())
        d.update({k: v for k, v in changes.items() if v is not DELETE})
        return json.loads(json.dumps(d))

    scene_changes = st.dictionaries(st.sampled_from(SCENE_KEYS), scene_values, min_size=1, max_size=5)
    find(scene_changes, lambda c: "obstacles" in c and parses(Scene.from_dict, changed_scene(c)), settings=quick)
    find(config_entries(min_size=3), lambda g: not expected_config(_as_tables(g), ROOT)[1]
         and not keys_clash(expected_config(_as_tables(g), ROOT)[0]), settings=quick)
    find(st.lists(_record.map(json.dumps), min_size=2, max_size=6), lambda ls: all(map(valid_record, ls)), settings=quick)


def _as_tables(given_values: dict) -> dict:
    out: dict = {}
    for dotted, v in given_values.items():
        *tables, key = dotted.split(".")
        d = out
        for t in tables:
            d = d.setdefault(t, {})
        d[key] = v
    return out
