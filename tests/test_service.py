"""The service as systemd runs it: notify protocol order, watchdog, SIGTERM, bad config/model, the unit."""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
import torch as th

ROOT = Path(__file__).resolve().parent.parent
HARVESTED = re.compile(r"STATUS=attempt \d+: success")  # a full harvest (not always the first attempt)


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    from export.policy import export_policy
    from sim.networks import PRESETS, build_actor_net
    from sim.policies import save_actor

    d = tmp_path_factory.mktemp("model")
    th.manual_seed(0)
    save_actor(build_actor_net("decoupled", "relative", PRESETS["cpu"]), d / "a.pt", "decoupled", "relative", "cpu")
    export_policy(d / "a.pt", d / "policy.onnx")
    return d / "policy.onnx"


@pytest.fixture(scope="module")
def rig():
    from rig.bench_hil import free_ports, start_rig

    p = free_ports(5)
    group = f"239.74.{p[0] % 250}.{p[1] % 250}"
    proc, info = start_rig(p, group, (1_000_000, 3))
    yield {"ports": p, "group": group, "info": info}
    proc.terminate()
    proc.wait(timeout=20)


def write_config(tmp: Path, rig: dict, policy: Path, hil_limits: bool = False) -> Path:
    from rig.bench_hil import service_config

    return service_config(tmp / "harvester.toml", rig["ports"], rig["group"], policy, tmp / "records.sqlite",
                          idle_s=0.2, hil_limits=hil_limits)


SYSTEMD_VARS = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


def service_env(sock_path: str, **extra: str) -> dict:
    """The test's environment without any systemd variables it may itself run under, plus these."""
    env = {k: v for k, v in os.environ.items() if k not in SYSTEMD_VARS}
    return {**env, "NOTIFY_SOCKET": sock_path, **extra}


def launch_with_own_watchdog_pid(cfg: Path, env: dict) -> subprocess.Popen:
    """Start the service as systemd does with WatchdogSec: WATCHDOG_PID is the service's own pid.
    The shell exports its pid and exec's Python, which keeps that pid."""
    return subprocess.Popen(["sh", "-c", 'export WATCHDOG_PID=$$; exec "$0" -m controller --config "$1"',
                             sys.executable, str(cfg)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def environ_of(pid: int) -> dict:
    raw = Path(f"/proc/{pid}/environ").read_bytes()
    return dict(kv.split("=", 1) for kv in raw.decode(errors="replace").split("\0") if "=" in kv)


def notify_socket(tmp_path: Path) -> tuple[socket.socket, str]:
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(0.5)
    return srv, sock_path


def drain(srv: socket.socket) -> list[str]:
    """The datagrams still queued (those sent just before the service exited)."""
    out = []
    srv.settimeout(0.2)
    while True:
        try:
            out.append(srv.recv(4096).decode())
        except (socket.timeout, OSError):
            return out


def finish(proc: subprocess.Popen) -> str:
    """The service's output once it has exited (killed, and the test failed, if not within 30 s)."""
    try:
        return proc.communicate(timeout=30)[0]
    except subprocess.TimeoutExpired:
        proc.kill()  # never leave a service running behind the test session
        out = proc.communicate()[0]
        pytest.fail(f"no exit within 30 s: {out[-2000:]}")


def test_watchdog_interval_follows_systemds_rules(monkeypatch):
    """sd_watchdog_enabled(3): pets are wanted when WATCHDOG_USEC is set and WATCHDOG_PID is unset
    or this process's pid; the interval is half of WATCHDOG_USEC."""
    from controller.notify import watchdog_interval

    for k in SYSTEMD_VARS:
        monkeypatch.delenv(k, raising=False)
    assert watchdog_interval() is None
    monkeypatch.setenv("WATCHDOG_USEC", "3000000")
    assert watchdog_interval() == pytest.approx(1.5)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_interval() == pytest.approx(1.5)
    for other in (str(os.getpid() + 1), "1", "not-a-pid"):
        monkeypatch.setenv("WATCHDOG_PID", other)
        assert watchdog_interval() is None, f"WATCHDOG_PID={other} is not this process"
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    monkeypatch.setenv("WATCHDOG_USEC", "soon")
    assert watchdog_interval() is None


def test_watchdog_pets_through_the_socket_at_most_every_quarter_interval(tmp_path, monkeypatch):
    from controller.service import Watchdog

    srv, sock_path = notify_socket(tmp_path)
    srv.settimeout(0.05)
    got: list[str] = []
    done = threading.Event()

    def read() -> None:  # read all along: a full socket buffer would block the sender, not fail the test
        while not done.is_set():
            try:
                got.append(srv.recv(4096).decode())
            except socket.timeout:
                pass

    def received() -> list[str]:
        time.sleep(0.15)
        out = got[:]
        del got[: len(out)]
        return out

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", sock_path)
        monkeypatch.setenv("WATCHDOG_USEC", "400000")  # interval 0.2 s: at most one pet per 0.05 s
        monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
        wd = Watchdog()
        assert wd.interval == pytest.approx(0.2)
        t0 = time.monotonic()
        while time.monotonic() < t0 + 0.5:
            wd.pet()
            time.sleep(0.002)
        elapsed = time.monotonic() - t0
        pets = received()
        assert set(pets) == {"WATCHDOG=1"}, pets
        assert 3 <= len(pets) <= 1 + elapsed / 0.05, f"{len(pets)} pets in {elapsed:.3f} s"
        monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))  # another process's watchdog
        wd = Watchdog()
        for _ in range(20):
            wd.pet()
        assert received() == []
    finally:
        done.set()
        reader.join(timeout=2)
        srv.close()


def test_a_watchdog_pid_of_another_process_gets_no_pets(tmp_path, rig):
    """WATCHDOG_PID naming another process (a watchdog meant for a parent, say): the service must
    not pet it, through one whole attempt's healthy cycles. One attempt (max_attempts = 1): the
    service ends on its own, with the arms back home, for the tests after it (it runs before
    test_notify_order_watchdog_and_sigterm, which leaves the arms where SIGTERM halted them)."""
    cfg = write_config(tmp_path, rig, ROOT / "models" / "policy-decoupled.onnx", hil_limits=True)
    with cfg.open("a") as f:
        f.write("max_attempts = 1\n")  # [service] is the file's last table
    assert tomllib.loads(cfg.read_text())["service"]["max_attempts"] == 1
    srv, sock_path = notify_socket(tmp_path)
    env = service_env(sock_path, WATCHDOG_USEC="1000000", WATCHDOG_PID=str(os.getpid()))  # ours, not its
    proc = subprocess.Popen([sys.executable, "-m", "controller", "--config", str(cfg)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    msgs: list[str] = []
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            msgs.append(srv.recv(4096).decode())
        except socket.timeout:
            pass
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)  # the attempt did not end in time: stop it, the asserts say why
    out = finish(proc)
    msgs += drain(srv)
    srv.close()
    assert proc.returncode == 0, out[-3000:]
    assert any("READY=1" in m for m in msgs) and any("STOPPING=1" in m for m in msgs), msgs
    # an attempt ran after READY: its first step (Harvester.prepare) reports a healthy cycle, which
    # a matching pid pets at once (test_notify_order_watchdog_and_sigterm: READY < first pet)
    assert any(m.startswith("STATUS=attempt 1:") for m in msgs), msgs
    assert not [m for m in msgs if "WATCHDOG=1" in m], "pets sent for another process's watchdog"


def test_notify_order_watchdog_and_sigterm(tmp_path, rig):
    """Through a whole harvest (the shipped policy): READY before the first pet, pets never
    further apart than the watchdog interval (systemd would kill the service), STOPPING on SIGTERM.
    Started as systemd starts it: WATCHDOG_USEC and WATCHDOG_PID = the service's own pid."""
    cfg = write_config(tmp_path, rig, ROOT / "models" / "policy-decoupled.onnx", hil_limits=True)
    srv, sock_path = notify_socket(tmp_path)
    proc = launch_with_own_watchdog_pid(cfg, service_env(sock_path, WATCHDOG_USEC="1000000"))
    got: list[tuple[float, str]] = []
    deadline = time.monotonic() + 90
    sent_term, service_env_seen = False, None
    while time.monotonic() < deadline:
        try:
            msg = srv.recv(4096).decode()
            got.append((time.monotonic(), msg))
        except socket.timeout:
            pass
        if proc.poll() is not None:
            break
        if service_env_seen is None and any("READY=1" in m for _, m in got):
            service_env_seen = environ_of(proc.pid)  # the Python service, after the exec
        if not sent_term and any(HARVESTED.search(m) for _, m in got) and \
                any("STATUS=APPROACH" in m for _, m in got[-3:]):
            proc.send_signal(signal.SIGTERM)  # mid-approach of the attempt after a harvest
            sent_term, t_term = True, time.monotonic()
    if proc.poll() is None and not sent_term:
        proc.send_signal(signal.SIGTERM)  # no harvest in time: stop it anyway, the asserts say why
    out = finish(proc)
    t_exit = time.monotonic()
    got += [(t_exit, m) for m in drain(srv)]
    srv.close()
    msgs = [m for _, m in got]
    assert proc.returncode == 0, out[-3000:]
    assert sent_term, f"no harvested attempt within 90 s: {[m for m in msgs if 'STATUS=attempt' in m]}"
    assert service_env_seen is not None, "no READY=1"
    assert service_env_seen.get("WATCHDOG_PID") == str(proc.pid) and service_env_seen.get("WATCHDOG_USEC") == "1000000"
    ready = next(i for i, m in enumerate(msgs) if "READY=1" in m)
    first_pet = next(i for i, m in enumerate(msgs) if "WATCHDOG=1" in m)
    stopping = next(i for i, m in enumerate(msgs) if "STOPPING=1" in m)
    assert ready < first_pet < stopping
    pets = [t for t, m in got if "WATCHDOG=1" in m]
    gap, t_gap = max((b - a, a) for a, b in zip(pets, pets[1:]))
    around = [f"{t - t_gap:+.2f} {m}" for t, m in got if t_gap - 1.0 <= t <= t_gap + gap + 0.5 and "WATCHDOG" not in m]
    assert gap < 1.0, f"{gap:.2f} s without a watchdog pet (WATCHDOG_USEC = 1 s); around it: {around}"
    # SIGTERM came in the middle of the next attempt: it stopped within systemd's TimeoutStopSec
    assert t_exit - t_term < 10.0, f"{t_exit - t_term:.1f} s from SIGTERM to exit"
    assert any(m.startswith("STATUS=") for m in msgs)
    assert "ready: policy" in out and "Traceback" not in out
    # the harvest attempts were recorded
    from controller.records import RecordStore

    store = RecordStore(tmp_path / "records.sqlite")
    assert len(store.attempts()) >= 1
    store.close()


def test_malformed_config_exits_2_with_one_line_per_problem(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[arms]\nbackend = "ftp"\nwheels = 4\n[rates]\nloop_hz = "fast"\n')
    r = subprocess.run([sys.executable, "-m", "controller", "--config", str(bad)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2
    lines = [x for x in r.stdout.splitlines() if "config:" in x]
    assert len(lines) >= 3 and "Traceback" not in r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "harvest", "config", "check", str(bad)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "arms.wheels: unknown key" in r.stderr


def test_corrupt_model_exits_2(tmp_path, rig, policy_file):
    bad = tmp_path / "policy.onnx"
    data = bytearray(policy_file.read_bytes())
    data[100] ^= 0xFF
    bad.write_bytes(bytes(data))
    shutil.copy(policy_file.with_suffix(".json"), tmp_path / "policy.json")
    cfg = write_config(tmp_path, rig, bad)
    r = subprocess.run([sys.executable, "-m", "controller", "--config", str(cfg)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "SHA-256" in r.stdout


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_verifies_and_is_hardened(tmp_path):
    unit = (ROOT / "systemd" / "harvester.service").read_text()
    unit = unit.replace("/opt/harvester/.venv/bin/python", sys.executable).replace("User=harvester\n", "") \
               .replace("Group=harvester\n", "")
    path = tmp_path / "harvester.service"
    path.write_text(unit)
    r = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(ROOT / "systemd" / "harvester.service")],
                       capture_output=True, text=True, timeout=60)
    level = float(r.stdout.split("Overall exposure level for harvester.service:")[1].split()[0])
    assert level <= 4.5


def test_the_shipped_example_config_is_the_schema_and_valid():
    from controller.config import example_toml, load_config

    text = (ROOT / "systemd" / "harvester.toml").read_text()
    assert text.strip() == example_toml().strip(), "regenerate systemd/harvester.toml from controller.config"
    assert "[models]" in text and "[safety]" in text
    load_config(ROOT / "systemd" / "harvester.toml", base=ROOT)


def test_policy_steps_above_the_arms_rated_speed_are_refused(tmp_path):
    from controller.config import ConfigError, load_config

    text = (ROOT / "systemd" / "harvester.toml").read_text()
    ok = tmp_path / "ok.toml"
    ok.write_text(text.replace("policy_steps_per_cycle = 2", "policy_steps_per_cycle = 6"))
    assert load_config(ok, base=ROOT)["harvest"]["policy_steps_per_cycle"] == 6  # 6 × 1° at 30 Hz: 180 deg/s
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("policy_steps_per_cycle = 2", "policy_steps_per_cycle = 6")
                   .replace("max_joint_step_deg = 1.0", "max_joint_step_deg = 1.5"))
    with pytest.raises(ConfigError, match="above the arms' rated 180 deg/s"):
        load_config(bad, base=ROOT)


def test_truss_mode_records_the_truss_and_its_fruits(tmp_path, rig):
    """`harvest.mode = "truss"`: the service harvests a truss an iteration and records it with its
    fruits' attempts (a simple scene is a truss of one fruit)."""
    from rig.bench_hil import service_config

    cfg = service_config(tmp_path / "harvester.toml", rig["ports"], rig["group"], ROOT / "models" / "policy-decoupled.onnx",
                         tmp_path / "records.sqlite", idle_s=0.2, extra="max_attempts = 1\n",
                         harvest={"mode": "truss", "truss_order": "nearest"})
    proc = subprocess.Popen([sys.executable, "-m", "controller", "--config", str(cfg)], cwd=ROOT,
                            env=service_env(str(tmp_path / "none.sock")), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        out = proc.communicate(timeout=90)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"the service did not stop after one truss: {proc.communicate()[0][-2000:]}")
    assert proc.returncode == 0, out[-3000:]
    assert "truss 1:" in out
    from controller.records import RecordStore

    store = RecordStore(tmp_path / "records.sqlite")
    (truss,) = store.trusses()
    fruits = store.attempts()
    store.close()
    assert truss["order_rule"] == "nearest" and truss["outcome"] in ("done", "failed")
    assert fruits and all(f["truss_id"] == truss["truss_id"] for f in fruits)
    assert truss["picked"] == sum(f["outcome"] == "success" for f in fruits)
