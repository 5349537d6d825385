"""The service configuration (TOML): schema, validation with one message per problem, defaults.

`load_config(path)` returns a nested dict with every key filled in, or raises `ConfigError` whose
`problems` list says, one line each, what is wrong (unknown key, wrong type, out-of-range value,
missing file). `example_toml()` renders the schema as a commented example.
"""

from __future__ import annotations

import math

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package
    import tomli as tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from controller.robot_model import DEFAULT_MODEL
from controller.signing import DEVELOPMENT_KEY, SignatureError, parse_public_key
from controller.task import DEFAULT_TASK

#: deg/s, every joint of the arms (jaka.md; `controller.robot_model`)
RATED_JOINT_SPEED_DEG_S = math.degrees(DEFAULT_MODEL.arm.max_joint_speed)


class ConfigError(ValueError):
    def __init__(self, problems: list[str]) -> None:
        super().__init__("; ".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class Key:
    type: type | tuple
    default: Any
    doc: str
    check: Callable[[Any], str | None] | None = None
    file: bool = False  # must name an existing file
    optional: bool = False  # None / absent allowed


def rng(lo: float, hi: float) -> Callable[[Any], str | None]:
    return lambda v: None if lo <= v <= hi else f"must be within [{lo}, {hi}]"


def one_of(*options) -> Callable[[Any], str | None]:
    return lambda v: None if v in options else f"must be one of {', '.join(map(str, options))}"


def _matrix4(v) -> str | None:
    ok = isinstance(v, list) and len(v) == 4 and all(isinstance(r, list) and len(r) == 4 and
                                                      all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                          for x in r) for r in v)
    if not ok:
        return "must be a 4x4 list of numbers (camera→robot transform, m)"
    if not all(math.isfinite(x) for r in v for x in r):
        return "must hold finite numbers only"
    rot = [r[:3] for r in v[:3]]
    gram = [[sum(rot[k][i] * rot[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    det = (rot[0][0] * (rot[1][1] * rot[2][2] - rot[1][2] * rot[2][1]) - rot[0][1] * (rot[1][0] * rot[2][2] - rot[1][2] * rot[2][0])
           + rot[0][2] * (rot[1][0] * rot[2][1] - rot[1][1] * rot[2][0]))
    if any(abs(gram[i][j] - (i == j)) > 1e-3 for i in range(3) for j in range(3)) or det < 0 or v[3] != [0, 0, 0, 1]:
        return "must be a rigid transform (orthonormal rotation, last row 0 0 0 1)"
    if max(abs(v[i][3]) for i in range(3)) > 10.0:
        return "puts the camera more than 10 m from the robot"
    return None


def _host(v) -> str | None:
    """A host name or an IPv4/IPv6 address, nothing else."""
    if not v or len(v) > 253:
        return "must be a host name or an IP address"
    if ":" in v:
        import ipaddress

        try:
            ipaddress.IPv6Address(v)
            return None
        except ValueError:
            return "is not a valid IPv6 address"
    labels = v.split(".")
    if all(lbl and len(lbl) <= 63 and lbl[0] != "-" and lbl[-1] != "-" and all(c.isalnum() or c == "-" for c in lbl)
           and lbl.isascii() for lbl in labels):
        return None
    return "must be a host name or an IP address"


def _ripeness_list(v) -> str | None:
    from controller.classes import RIPENESS

    if not v or not all(isinstance(x, str) and x in RIPENESS for x in v):
        return f"must list one or more of {', '.join(RIPENESS)}"
    return None


def _public_keys(v) -> str | None:
    if not v:
        return "must list at least one public key"
    for k in v:
        try:
            parse_public_key(k)
        except SignatureError as exc:
            return str(exc)
    return None


PORT = rng(1, 65535)
ARM = {
    "host": Key(str, "10.5.5.100", "controller address", _host),
    "command_port": Key(int, 10001, "JSON command port", PORT),
    "state_port": Key(int, 10000, "state feed port", PORT),
}
SCHEMA: dict[str, dict[str, Key] | dict] = {
    "arms": {
        "backend": Key(str, "jaka-tcp", "driver backend", one_of("jaka-tcp", "pybullet")),
        "speed_fraction": Key(float, 0.5, "servo stream speed limit as a fraction of 180 deg/s", rng(0.05, 0.95)),
        "left": ARM,
        "right": {**ARM, "host": Key(str, "10.5.5.101", "controller address", _host)},
    },
    "camera": {
        "backend": Key(str, "socket", "socket (simulated camera server) or realsense", one_of("socket", "realsense")),
        "host": Key(str, "127.0.0.1", "camera server address (socket backend)", _host),
        "port": Key(int, 10100, "camera server port (socket backend)", PORT),
        "timeout_s": Key(float, 2.0, "longest wait for one frame (socket backend), s; a camera silent this long is "
                         "a failed look", rng(0.1, 30.0)),
        "extrinsic": Key(list, [[0, 0, 1, 0.15], [-1, 0, 0, 0], [0, -1, 0, 0.75], [0, 0, 0, 1]],
                         "camera→robot transform (m), measured by harvest calibrate; used by the realsense backend, "
                         "and by the socket backend when extrinsic_from is config", _matrix4),
        "extrinsic_from": Key(str, "camera", "socket backend: the frames' transform comes from the camera server "
                              "(camera: a simulator knows it) or from camera.extrinsic (config)",
                              one_of("camera", "config")),
    },
    "calibration": {
        "board_squares": Key(list, [5, 7], "ChArUco board: squares along its width and height (harvest calibrate)",
                             lambda v: None if len(v) == 2 and all(isinstance(n, int) and not isinstance(n, bool)
                                                                   and 3 <= n <= 20 for n in v)
                             else "must be two integers within [3, 20]"),
        "board_square_m": Key(float, 0.030, "board square side (m)", rng(0.005, 0.2)),
        "board_marker_m": Key(float, 0.022, "board marker side (m); smaller than the square", rng(0.003, 0.19)),
        "board_dictionary": Key(str, "DICT_4X4_100", "ArUco dictionary (the right arm's board takes the ids after "
                                "the left one's)", one_of("DICT_4X4_100", "DICT_4X4_250", "DICT_5X5_100",
                                                          "DICT_5X5_250", "DICT_6X6_250")),
        "board_clamp_m": Key(float, 0.010, "the board's edge sticks out this far beyond the TCP (m, roughly)",
                             rng(-0.1, 0.2)),
        "poses": Key(int, 16, "views per arm", rng(4, 200)),
        "speed_fraction": Key(float, 0.12, "servo stream speed while calibrating, as a fraction of 180 deg/s (at "
                              "most arms.speed_fraction)", rng(0.02, 0.95)),
        "seed": Key(int, 0, "seed of the generated poses", rng(0, 2**31 - 1)),
        "max_rms_px": Key(float, 1.0, "refuse a solution whose reprojection error exceeds this (px RMS)",
                          rng(0.05, 20.0)),
        "max_residual_mm": Key(float, 3.0, "refuse when kinematics and camera disagree on a board by more (mm)",
                               rng(0.1, 100.0)),
        "max_residual_deg": Key(float, 2.0, "refuse when a view's board orientation differs from its own PnP by more "
                                "(deg; one view's PnP alone is noisy)", rng(0.01, 20.0)),
        "max_arm_disagreement_mm": Key(float, 3.0, "refuse when the two arms' solutions differ by more (mm)",
                                       rng(0.1, 100.0)),
        "check_bound_mm": Key(float, 3.0, "harvest check-calibration passes within this (mm)", rng(0.1, 100.0)),
        "date": Key(str, None, "when harvest calibrate wrote camera.extrinsic (ISO 8601, UTC)", optional=True),
        "arms": Key(list, None, "the arms whose views solved it", optional=True),
        "rms_px": Key(float, None, "its reprojection error (px RMS)", optional=True),
        "residual_mm": Key(float, None, "its worst board disagreement (mm)", optional=True),
        "residual_deg": Key(float, None, "its worst board disagreement (deg)", optional=True),
        "board_left": Key(list, None, "TCP→board of the left gripper's board, as calibrated (m)", _matrix4,
                          optional=True),
        "board_right": Key(list, None, "TCP→board of the right gripper's board, as calibrated (m)", _matrix4,
                           optional=True),
    },
    "bench": {
        "localisation_noise_mm": Key(float, 0.0, "benchmarks only (harvest bench hil --perception-noise-mm): seeded "
                                     "Gaussian noise (std per axis) on every perceived target; 0 on a robot",
                                     rng(0.0, 100.0)),
        "noise_seed": Key(int, 0, "seed of that noise", rng(0, 2**31 - 1)),
    },
    "can": {
        "interface": Key(str, "virtual", "python-can interface", one_of("virtual", "udp_multicast", "socketcan")),
        "channel": Key(str, "harvest", "bus channel (vcan0 / can0 for socketcan)"),
        "heartbeat_timeout_s": Key(float, 0.35, "a gripper without heartbeat this long is lost", rng(0.05, 5.0)),
    },
    "models": {
        "policy": Key(str, "models/policy-decoupled.onnx", "ONNX policy (its card must sit beside it)", file=True),
        "segmenter": Key(str, None, "ONNX segmenter; absent = use the simulator's mask", file=True, optional=True),
        "trusted_keys": Key(list, [DEVELOPMENT_KEY], "Ed25519 public keys whose signed models this robot runs "
                            "(replace the development key with your site's: harvest keys init)", _public_keys),
    },
    "rates": {
        "loop_hz": Key(float, DEFAULT_TASK.rate_hz, "control loop rate (Hz); must be the policy's (its card)",
                       rng(1.0, 125.0)),
        "realtime": Key(bool, True, "try SCHED_FIFO and mlockall for the loop"),
    },
    "safety": {
        "limit_margin_deg": Key(float, round(math.degrees(DEFAULT_TASK.limit_margin), 6),
                                "keep this far inside each joint range", rng(0.0, 20.0)),
        "max_joint_step_deg": Key(float, round(math.degrees(DEFAULT_TASK.dq_max), 6),
                                  "largest joint step per cycle; must be the policy's (its card)", rng(0.01, 5.0)),
        "max_state_age_s": Key(float, 0.083, "robot state older than this halts", rng(0.01, 2.0)),
        "max_perception_age_s": Key(float, 1.0, "the approach starts only on a camera frame younger than this, "
                                    "and with tracking steers only by frames younger than this",
                                    rng(0.05, 10.0)),
        "max_policy_age_s": Key(float, 0.1, "policy output older than this halts", rng(0.01, 1.0)),
        "max_consecutive_overruns": Key(int, 3, "control cycles missed in a row before the approach halts",
                                        rng(1, 30)),
        "max_tracking_error_rad": Key(float, 0.05, "commanded-vs-measured bound", rng(0.005, 0.5)),
    },
    "harvest": {
        "stabilize": Key(bool, True, "the branch arm holds the peduncle during the pick (false: it only goes there)"),
        "pick": Key(list, ["ripe"], "ripeness stages to pick (green, turning, ripe); fruits at other stages are "
                    "left and recorded as seen (needs a segmenter that tells ripeness)", _ripeness_list),
        "ripe_min_probability": Key(float, 0.7, "a fruit counts as ripe only when the segmenter's mean probability of "
                                    "ripe over its pixels is at least this (below it: turning, left)", rng(0.0, 1.0)),
        "mode": Key(str, "fruit", "fruit: one fruit an attempt, both arms home after it; truss: every fruit of the "
                    "truss in view that `pick` allows, the branch held throughout (controller/truss_harvest.py)",
                    one_of("fruit", "truss")),
        "truss_order": Key(str, "top-down", "truss mode: the order of the picks (top-down: the highest fruit first; "
                           "nearest: the one nearest the tomato gripper)", one_of("top-down", "nearest")),
        "truss_max_fruits": Key(int, 8, "truss mode: the most fruits one truss may give", rng(1, 30)),
        "truss_first_tries": Key(int, 3, "truss mode: tries at a truss's first fruit (a failed try backs both arms "
                                 "out home, and the next starts from a fresh look, on another fruit where the truss "
                                 "has one)", rng(1, 5)),
        "truss_fruit_tries": Key(int, 2, "truss mode: tries at each later fruit (a failed try backs the tomato arm "
                                 "out alone to the bin; the fruit is left after the last)", rng(1, 5)),
        "truss_max_failures": Key(int, 3, "truss mode: failed tries at later fruits (the tomato arm backing out "
                                  "alone each time) before the truss ends", rng(0, 30)),
        "look_ahead": Key(bool, True, "truss mode: take the next fruit's look on the way to the bin, once the tomato "
                          "arm no longer hides the truss (controller/lookahead.py)"),
        "route": Key(bool, True, "the goal hint checks its way to the pre-grasp against the plant that the look's depth "
                     "cloud shows and goes around it: another approach or a via configuration (controller/route.py; "
                     "policies that read the goal hint)"),
        "policy_steps_per_cycle": Key(int, 2, "the most policy steps a control cycle of the approach, each the "
                                      "trained joint step from where the last one left the joints: the policy's "
                                      "own path, walked faster (at most the arms' 180 deg/s with "
                                      "safety.max_joint_step_deg and rates.loop_hz)", rng(1, 6)),
        "preshape_jaws": Key(bool, True, "each approach takes the tomato jaws to the fruit's width and 1.5 cm each "
                             "side, and the first the branch jaws to 4.5 cm, not wide open, while the arms "
                             "move: the closes that follow are shorter"),
        "hold_first": Key(bool, False, "truss mode: the tomato arm stops on its way to the first fruit 5 cm from it "
                          "until the branch is held, then goes on (the branch jaws centring the peduncle move "
                          "the truss; a fruit between the tomato jaws then is pulled off)"),
        "return_speed_deg_s": Key(float, 90.0, "truss mode: joint speed of the ways back to the bin, a fruit in "
                                  "hand (deg/s; the arms are rated for 180)", rng(10.0, 180.0)),
        "home_speed_deg_s": Key(float, 150.0, "truss mode: joint speed of the branch arm's way home once it has let "
                                "the truss go, its jaws empty (deg/s; the arms are rated for 180)", rng(10.0, 180.0)),
    },
    "tracking": {
        "enabled": Key(bool, False, "re-perceive the targets while the arms approach and steer to the fused estimate "
                       "(controller/tracking.py); the frames must stay younger than safety.max_perception_age_s"),
        "window": Key(int, 8, "estimates fused (per-axis median)", rng(1, 100)),
        "gate_mm": Key(float, 30.0, "an estimate farther than this from the fused one is rejected (mm)",
                       rng(1.0, 200.0)),
        "max_shift_mm": Key(float, 40.0, "and one farther than this from the PERCEIVE estimate: the targets never "
                            "move further (mm)", rng(1.0, 200.0)),
        "freeze_radius_mm": Key(float, 80.0, "a TCP this close to its target hides it: the targets freeze (mm)",
                                rng(0.0, 500.0)),
    },
    "records": {
        "path": Key(str, "/var/lib/harvester/records.sqlite", "SQLite database of harvest attempts"),
    },
    "dashboard": {
        "host": Key(str, "127.0.0.1", "address the dashboard (harvest dashboard) listens on; any address other than "
                    "loopback needs token_file", _host),
        "port": Key(int, 8090, "its TCP port", PORT),
        "token_file": Key(str, "/etc/harvester/dashboard.token", "a file whose first line is the operator token: "
                          "the controls need it, and so does every page on an address other than loopback "
                          "(no file: the controls are refused)"),
        "status_dir": Key(str, "", "where the service publishes its live status and last frame and reads the "
                          "operator's controls (empty: the folder `live` beside records.path)"),
        "publish_hz": Key(float, 4.0, "how often the service writes its live status (Hz; from its own thread, "
                          "never the control loop); 0: it publishes nothing (the controls still work)",
                          lambda v: None if v == 0 or 0.5 <= v <= 20.0 else "must be 0 or within [0.5, 20.0]"),
        "requests_per_s": Key(float, 20.0, "requests per second one client may make (a burst of twice that); more "
                              "are refused with 429", rng(1.0, 1000.0)),
        "max_streams": Key(int, 8, "live pages open at once; more are refused with 429", rng(1, 64)),
    },
    "service": {
        "max_attempts": Key(int, 0, "stop after this many attempts (0 = run until stopped)", rng(0, 10**9)),
        "idle_s": Key(float, 2.0, "pause between attempts (s)", rng(0.0, 3600.0)),
        "max_identical_failures": Key(int, 5, "stop (exit 3, not restarted) after this many attempts in a row fail "
                                      "the same way (0 = never)", rng(0, 10**6)),
    },
}


def status_dir(cfg: dict) -> Path:
    """The folder of the live status channel (`dashboard.status_dir`, or `live` beside the records)."""
    given = cfg["dashboard"]["status_dir"]
    return Path(given) if given else Path(cfg["records"]["path"]).parent / "live"


def default(dotted: str) -> Any:
    """The schema's default of a key, e.g. `default("safety.max_state_age_s")`."""
    node: Any = SCHEMA
    for part in dotted.split("."):
        node = node[part]
    if not isinstance(node, Key):
        raise KeyError(f"{dotted} is a section, not a key")
    return node.default


def defaults() -> dict:
    """Every key with its default, nested like `load_config`'s result."""
    def walk(section: dict) -> dict:
        return {k: walk(s) if isinstance(s, dict) else s.default for k, s in section.items()}
    return walk(SCHEMA)


def _typename(t) -> str:
    return " or ".join(x.__name__ for x in t) if isinstance(t, tuple) else t.__name__


def _validate(section: dict, data: dict, prefix: str, base: Path, problems: list[str]) -> dict:
    out = {}
    if not isinstance(data, dict):
        problems.append(f"{prefix.rstrip('.') or 'config'}: must be a table")
        return out
    for k in data:
        if k not in section:
            problems.append(f"{prefix}{k}: unknown key")
    for k, spec in section.items():
        name = prefix + k
        if isinstance(spec, dict):
            out[k] = _validate(spec, data.get(k, {}), name + ".", base, problems)
            continue
        if k not in data:
            out[k] = spec.default
            continue
        v = data[k]
        want = spec.type
        if want is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if (isinstance(v, bool) and want is not bool) or not isinstance(v, want):
            problems.append(f"{name}: expected {_typename(want)}, got {type(v).__name__} {v!r}")
            continue
        if spec.check is not None:
            msg = spec.check(v)
            if msg:
                problems.append(f"{name}: {v!r} {msg}")
                continue
        if spec.file and v is not None:
            p = Path(v) if Path(v).is_absolute() else base / v
            if not p.is_file():
                problems.append(f"{name}: file {p} does not exist")
                continue
            v = str(p)
        out[k] = v
    return out


def _cross_checks(cfg: dict) -> list[str]:
    """Rules between keys: every arm endpoint distinct, command and state ports apart."""
    problems = []
    arms = cfg["arms"]
    ends: dict[tuple[str, int], str] = {}
    for a in ("left", "right"):
        if arms[a]["command_port"] == arms[a]["state_port"]:
            problems.append(f"arms.{a}: command_port and state_port are both {arms[a]['command_port']}")
        for kind in ("command_port", "state_port"):
            end = (arms[a]["host"].lower(), arms[a][kind])
            if end in ends and not ends[end].startswith(f"arms.{a}."):
                problems.append(f"arms.{a}.{kind}: {end[0]}:{end[1]} is also {ends[end]}")
            ends.setdefault(end, f"arms.{a}.{kind}")
    steps, step, hz = cfg["harvest"]["policy_steps_per_cycle"], cfg["safety"]["max_joint_step_deg"], cfg["rates"]["loop_hz"]
    if steps * step * hz > RATED_JOINT_SPEED_DEG_S + 1e-9:
        problems.append(f"harvest.policy_steps_per_cycle: {steps} steps of {step:g} deg at {hz:g} Hz is "
                        f"{steps * step * hz:g} deg/s, above the arms' rated {RATED_JOINT_SPEED_DEG_S:g} deg/s")
    return problems


def load_config(path: str | Path, base: Path | None = None) -> dict:
    """Parse and validate; relative model paths resolve against `base` (default: the working directory)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError([f"{path}: config file does not exist"])
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{path}: not valid TOML ({exc})"]) from None
    except RecursionError:
        raise ConfigError([f"{path}: nested too deeply to be a harvester config"]) from None
    except OSError as exc:
        raise ConfigError([f"{path}: cannot be read ({exc.strerror})"]) from None
    problems: list[str] = []
    cfg = _validate(SCHEMA, data, "", base or Path.cwd(), problems)
    if not problems:
        problems += _cross_checks(cfg)
    if cfg.get("models", {}).get("policy") is None and "models.policy" not in " ".join(problems):
        problems.append("models.policy: required")
    if problems:
        raise ConfigError(problems)
    return cfg


def policy_mismatches(cfg: dict, fingerprint: dict) -> list[str]:
    """What in a validated config disagrees with the rate and joint step the policy was trained
    for (its fingerprint: `rate_hz`, `dq_max_rad`), one line each; [] when they agree."""
    problems = []
    rate = fingerprint.get("rate_hz")
    if rate is None or not math.isclose(cfg["rates"]["loop_hz"], float(rate), rel_tol=1e-6):
        problems.append(f"rates.loop_hz: {cfg['rates']['loop_hz']} Hz, but the policy was trained at {rate} Hz")
    step = fingerprint.get("dq_max_rad")
    want = math.radians(cfg["safety"]["max_joint_step_deg"])
    if step is None or not math.isclose(want, float(step), rel_tol=1e-6):
        shown = "unknown" if step is None else f"{math.degrees(float(step)):g} deg"
        problems.append(f"safety.max_joint_step_deg: {cfg['safety']['max_joint_step_deg']:g} deg, but the policy's "
                        f"joint step is {shown}")
    return problems


def example_toml() -> str:
    """Every key with its default and meaning, as TOML."""
    lines = ["# Harvester service configuration (python -m controller --config FILE).",
             "# Every key is optional; the value shown is the default. Units: SI unless the key says otherwise.", ""]

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        return repr(v)

    def emit(section: dict, prefix: str) -> None:
        scalars = {k: s for k, s in section.items() if not isinstance(s, dict)}
        if scalars:
            lines.append(f"[{prefix.rstrip('.')}]")
            for k, s in scalars.items():
                lines.append(f"# {s.doc}")
                lines.append(f"# {k} = (unset)" if s.default is None else f"{k} = {fmt(s.default)}")
            lines.append("")
        for k, s in section.items():
            if isinstance(s, dict):
                emit(s, prefix + k + ".")

    for k, s in SCHEMA.items():
        emit(s, k + ".")
    return "\n".join(lines)
