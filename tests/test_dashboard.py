"""The dashboard over real sockets (uvicorn on a free loopback port, httpx), the service's live
status and controls channels on real files and SQLite, and the service loop's pause / home."""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import httpx
import numpy as np
import pytest

from controller.camera_model import Intrinsics, look_at
from controller.controls import HOME_CAUSE, ControlChannel, ServiceControls
from controller.records import RecordStore
from controller.status import LiveStatus, read_status

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class FakeArms:
    def states(self):
        s = SimpleNamespace(estop=False, protective_stop=False, link_ok=True, in_servo=True, error_msg="")
        return {"left": s, "right": SimpleNamespace(**{**s.__dict__, "protective_stop": True})}


def attempt(outcome: str, scene: str, cause: str | None = None, total_s: float = 12.0, missed: int = 0, **phases):
    return {"scene_id": scene, "outcome": outcome, "failure_state": "APPROACH" if cause else None,
            "failure_cause": cause, "tomato_arm": "left", "target": {"ripeness": "ripe"},
            "timings": {"PERCEIVE": 1.0, "APPROACH": total_s - 1.0}, "models": {},
            "loop": {"cycles": 300, "missed_cycles": missed, "wake_lateness_ms": {"p99": 1.5}}, "phases": phases}


def serve_app(settings, port: int):
    import uvicorn

    from controller.dashboard.app import create_app

    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning",
                                           limit_concurrency=64))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline and t.is_alive(), "uvicorn did not start"
        time.sleep(0.02)
    return server, t


@pytest.fixture
def site(tmp_path):
    """A records database with three attempts, a live status published by its thread, a dashboard."""
    from controller.dashboard.app import Settings
    from rig.bench_hil import free_ports

    store = RecordStore(tmp_path / "records.sqlite")
    store.add(attempt("success", "scene-1", total_s=10.0, truss_id="truss-A"))
    store.add(attempt("success", "scene-2", total_s=20.0, truss_id="truss-A", missed=2))
    store.add(attempt("failed", "scene-3", cause="timeout after 12.5 s"))
    store.close()
    live_dir = tmp_path / "live"
    controls = ServiceControls(ControlChannel(live_dir / "controls.sqlite"), poll_s=0.05, started=time.time() - 5)
    harvester = SimpleNamespace(state="APPROACH", home_requested=False, current_loop=None,
                                attempt=SimpleNamespace(scene_id="attempt-x", tomato_arm="right"), attempt_started=1.0)
    controls.harvester = harvester
    live = LiveStatus(live_dir, publish_hz=10.0, arms=FakeArms(), controls=controls)
    live.harvester = harvester
    live.set(service="running")
    live.state("APPROACH")
    live.start()
    controls.start()
    deadline = time.monotonic() + 5
    while read_status(live_dir) is None:
        assert time.monotonic() < deadline, "the live status was never written"
        time.sleep(0.02)
    port = free_ports(1)[0]
    server, thread = serve_app(Settings(status_dir=live_dir, records_path=tmp_path / "records.sqlite", token=TOKEN,
                                        requests_per_s=20.0, max_streams=2), port)
    yield SimpleNamespace(url=f"http://127.0.0.1:{port}", live=live, controls=controls, harvester=harvester,
                          dir=tmp_path, live_dir=live_dir)
    server.should_exit = True
    thread.join(timeout=10)
    controls.close()
    live.close()


def events(url: str, seconds: float, headers: dict | None = None) -> list[dict]:
    got = []
    with httpx.stream("GET", url + "/api/events", timeout=5.0, headers=headers) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        t_end = time.monotonic() + seconds
        for line in r.iter_lines():
            if line.startswith("data: "):
                got.append(json.loads(line[6:]))
            if time.monotonic() > t_end:
                break
    return got


def test_the_page_and_its_live_stream_at_two_hertz_or_more(site):
    page = httpx.get(site.url + "/")
    assert page.status_code == 200 and "EventSource" in page.text and 'id="btn-home"' in page.text
    t0 = time.monotonic()
    got = events(site.url, 1.5)
    rate = len(got) / (time.monotonic() - t0)
    assert rate >= 2.0, f"{len(got)} updates in 1.5 s"
    seqs = [g["status"]["seq"] for g in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), seqs
    last = got[-1]
    assert last["service_alive"] and last["status"]["state"] == "APPROACH"
    arms = last["status"]["arms"]
    assert arms["right"]["role"] == "tomato" and arms["left"]["role"] == "branch"
    assert arms["right"]["protective_stop"] and not arms["left"]["estop"]
    s = last["summary"]
    assert s["attempts"] == 3 and s["fruits"] == 2 and s["loop"]["missed_cycles"] == 2
    truss = next(g for g in s["groups"] if g["group"] == "truss-A")
    assert truss["fruits"] == 2 and truss["s_per_fruit"] == pytest.approx(15.0)
    assert s["failures_by_cause"] == [["APPROACH: timeout after # s", 1]]
    site.live.state("PICK")  # a state change reaches the page without a reload
    assert any(g["status"]["state"] == "PICK" for g in events(site.url, 1.0))


def test_the_frame_with_mask_and_grasp_points(site):
    assert httpx.get(site.url + "/api/frame.jpg").status_code == 404
    intr = Intrinsics(width=160, height=120, fx=150, fy=150, cx=80, cy=60)
    cam = look_at(np.array([0.0, -0.5, 0.5]), np.array([0.0, 0.0, 0.5]))
    rgb = np.full((120, 160, 3), 90, np.uint8)
    mask = np.zeros((120, 160), np.uint8)
    mask[40:80, 60:100] = 1
    frame = SimpleNamespace(rgb=rgb, intrinsics=intr, cam_to_robot=cam)
    result = SimpleNamespace(tomato_center=np.array([0.0, 0.0, 0.5]), branch_point=np.array([0.0, 0.0, 0.56]),
                             tomato_radius=0.03, confidence=0.9, details={"ripeness": "ripe"})
    site.live.perceived(frame, mask, None, result)
    deadline = time.monotonic() + 3
    while (read_status(site.live_dir) or {}).get("frame") is None:
        assert time.monotonic() < deadline, "no frame published"
        time.sleep(0.05)
    r = httpx.get(site.url + "/api/frame.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (120, 160, 3)
    assert int(img[42, 62, 2]) > int(img[42, 62, 0]) + 40  # the fruit tinted red (BGR)
    assert img[60, 80].min() > 150  # the tomato grasp point's white cross, projected onto the fruit's centre
    assert int(img[10, 10, 2]) < 120  # the background untouched
    assert read_status(site.live_dir)["frame"]["target"]["ripeness"] == "ripe"


def test_controls_need_the_token_and_are_recorded_and_applied(site):
    url = site.url + "/api/control"
    body = {"action": "pause", "operator": "ana"}
    r = httpx.post(url, json=body)
    assert r.status_code == 401 and "token" in r.json()["error"]
    r = httpx.post(url, json=body, headers={"Authorization": "Bearer not-the-token"})
    assert r.status_code == 403 and r.json()["error"] == "wrong operator token"
    r = httpx.post(url, json={"action": "jump"})  # no token: refused before the body is even looked at
    assert r.status_code == 401
    r = httpx.post(url, json={"action": "move_joints", "operator": "ana", "q": [0] * 12}, headers=AUTH)
    assert r.status_code == 422 and "action" in r.json()["error"]
    r = httpx.post(url, content=b"{not json", headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 400 and "JSON" in r.json()["error"]
    r = httpx.post(url, json={"action": "pause", "operator": "x" * 5000}, headers=AUTH)
    assert r.status_code == 413
    r = httpx.post(url, json={"action": "pause", "operator": "<script>"}, headers=AUTH)
    assert r.status_code == 422
    r = httpx.post(url, json=body, headers=AUTH)
    assert r.status_code == 202, r.text
    cid = r.json()["id"]
    deadline = time.monotonic() + 3
    while not site.controls.paused:
        assert time.monotonic() < deadline, "the service side never applied the pause"
        time.sleep(0.02)
    r = httpx.post(url, json={"action": "home", "operator": "ana"}, headers=AUTH)
    assert r.status_code == 202
    while not site.harvester.home_requested:
        assert time.monotonic() < deadline, "home never requested"
        time.sleep(0.02)
    time.sleep(0.2)
    rows = {c["id"]: c for c in ControlChannel(site.live_dir / "controls.sqlite").recent()}
    assert rows[cid]["operator"] == "ana" and rows[cid]["source"] == "127.0.0.1" and rows[cid]["handled"]
    assert rows[cid]["result"] == "pausing after the attempt in progress"
    assert rows[cid + 1]["result"].startswith("stopping the attempt in APPROACH")
    httpx.post(url, json={"action": "resume", "operator": "ana"}, headers=AUTH)
    while site.controls.paused or site.harvester.home_requested:
        assert time.monotonic() < deadline + 2, "never resumed"
        time.sleep(0.02)


def test_a_flood_is_refused_with_429_and_the_site_recovers(site):
    with httpx.Client(base_url=site.url, timeout=5.0) as c:
        replies = [c.get("/api/status") for _ in range(120)]
    codes = [r.status_code for r in replies]
    assert codes.count(429) >= 60 and codes.count(200) >= 20, codes
    # a refusal of the flood itself (one more request after it may meet a refilled token on a
    # busy machine)
    refused = next(r for r in reversed(replies) if r.status_code == 429)
    assert refused.status_code == 429 and "too many requests" in refused.json()["error"]
    assert refused.headers["retry-after"] == "1"
    time.sleep(1.2)
    assert httpx.get(site.url + "/healthz").status_code == 200
    streams = [httpx.stream("GET", site.url + "/api/events", timeout=5.0) for _ in range(3)]
    opened = [s.__enter__() for s in streams]
    try:
        assert [r.status_code for r in opened] == [200, 200, 429]  # max_streams = 2
    finally:
        for s in streams:
            s.__exit__(None, None, None)


def test_metrics_in_prometheus_text_format(site):
    from prometheus_client.parser import text_string_to_metric_families

    r = httpx.get(site.url + "/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    fams = {f.name: f for f in text_string_to_metric_families(r.text)}
    attempts = {s.labels["outcome"]: s.value for s in fams["harvest_attempts"].samples if s.name.endswith("_total")}
    assert attempts == {"success": 2.0, "failed": 1.0}
    hist = {s.labels.get("le"): s.value for s in fams["harvest_cycle_seconds"].samples if s.name.endswith("_bucket")}
    assert hist["10"] == 1 and hist["20"] == 2 and hist["+Inf"] == 2
    missed = [s.value for s in fams["harvest_loop_missed_cycles"].samples if s.name.endswith("_total")]
    assert missed == [2.0]
    assert [s.value for s in fams["harvest_service_up"].samples] == [1.0]


def test_on_the_lan_every_read_needs_the_token(tmp_path):
    from controller.dashboard.app import Settings
    from rig.bench_hil import free_ports

    port = free_ports(1)[0]
    server, thread = serve_app(Settings(status_dir=tmp_path, records_path=tmp_path / "r.sqlite", host="192.0.2.7",
                                        token=TOKEN), port)
    url = f"http://127.0.0.1:{port}"
    try:
        assert httpx.get(url + "/").status_code == 200  # the page holds no data
        for path in ("/api/status", "/metrics", "/api/events", "/api/frame.jpg"):
            assert httpx.get(url + path).status_code == 401, path
        assert httpx.get(url + "/api/status", headers=AUTH).status_code == 200
        assert httpx.post(url + "/api/session", json={"token": "wrong"}).status_code == 403
        with httpx.Client(base_url=url) as c:
            assert c.post("/api/session", json={"token": TOKEN}).status_code == 204
            assert c.get("/api/status").status_code == 200  # the cookie reads ...
            r = c.post("/api/control", json={"action": "pause", "operator": "ana"})
            assert r.status_code == 401  # ... but never controls (no other site can trigger one)
    finally:
        server.should_exit = True
        thread.join(timeout=10)


class FakeHarvester:
    """Attempts that take `attempt_s`; "home now" ends one as the real one does (HOME_CAUSE)."""

    def __init__(self, attempt_s: float = 0.05) -> None:
        self.state, self.home_requested, self.stop_requested = "IDLE", False, False
        self.attempt_s = attempt_s
        self.started: list[float] = []

    def harvest(self, scene_id: str):
        self.started.append(time.monotonic())
        self.state = "APPROACH"
        t_end = time.monotonic() + self.attempt_s
        while time.monotonic() < t_end and not self.home_requested:
            time.sleep(0.005)
        self.state = "IDLE"
        cause = HOME_CAUSE if self.home_requested else None
        return SimpleNamespace(scene_id=scene_id, outcome="failed" if cause else "success",
                               failure_state="APPROACH" if cause else None, failure_cause=cause, timings={}, loop={})


class ListStore:
    def __init__(self) -> None:
        self.rows: list[dict] = []

    def add(self, row: dict) -> None:
        self.rows.append(row)


def test_the_service_loop_pauses_after_the_attempt_and_goes_home_through_a_failure(tmp_path):
    from controller.service import Stop, serve

    channel = ControlChannel(tmp_path / "controls.sqlite")
    controls = ServiceControls(channel, poll_s=0.02, started=time.time() - 1)
    h = FakeHarvester(attempt_s=0.3)
    controls.harvester = h
    controls.start()
    stop, store = Stop(), ListStore()
    svc = {"max_identical_failures": 1, "max_attempts": 0, "idle_s": 0.0}
    result = {}
    t = threading.Thread(target=lambda: result.update(r=serve(h, store, svc, stop, lambda: None, controls=controls)))
    t.start()
    try:
        while h.state != "APPROACH":
            time.sleep(0.005)
        channel.submit("pause", "ana", "test")
        time.sleep(0.8)
        n_paused = len(store.rows)
        assert controls.paused and h.state == "IDLE"
        assert store.rows[-1]["outcome"] == "success", "the attempt in progress finished"
        time.sleep(0.3)
        assert len(store.rows) == n_paused, "an attempt started while paused"
        channel.submit("resume", "ana", "test")
        while h.state != "APPROACH":
            time.sleep(0.005)
        channel.submit("home", "ana", "test")
        deadline = time.monotonic() + 3
        while not any(r["failure_cause"] == HOME_CAUSE for r in store.rows):
            assert time.monotonic() < deadline, "home now did not end the attempt"
            time.sleep(0.01)
        time.sleep(0.3)
        assert controls.paused and t.is_alive(), "home now is not a failure that stops the service (exit 3)"
        # a stale request from before the service started is recorded, never applied
        channel.submit("resume", "bob", "test", at=time.time() - 3600)
        time.sleep(0.2)
        assert controls.paused
        assert channel.recent(1)[0]["result"].startswith("not applied")
    finally:
        stop.requested = True
        t.join(timeout=5)
        controls.close()
    assert result["r"][1] == 0


def test_the_status_thread_never_lets_the_loop_wait(tmp_path):
    """Handing over a state costs microseconds, whatever the writer is doing (here: a slow disk,
    stood in for by a writer that holds its file for 0.3 s)."""
    import controller.status as status

    live = LiveStatus(tmp_path / "live", publish_hz=20.0, arms=FakeArms())
    slow = threading.Event()
    real = status.write_atomic

    def slow_write(path: Path, data: bytes) -> None:
        slow.set()
        time.sleep(0.3)
        real(path, data)

    status.write_atomic = slow_write
    try:
        live.start()
        slow.wait(2)
        worst = 0.0
        for k in range(2000):
            t0 = time.perf_counter()
            live.state("APPROACH" if k % 2 else "PICK")
            worst = max(worst, time.perf_counter() - t0)
        assert worst < 0.01, f"a state hand-over took {worst * 1e3:.1f} ms"
    finally:
        status.write_atomic = real
        live.close()
    assert read_status(tmp_path / "live")["service"] == "stopped"


def test_a_status_folder_that_cannot_be_written_changes_nothing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    live = LiveStatus(blocker / "live", publish_hz=20.0).start()  # a file where the folder should be
    live.state("PERCEIVE")
    time.sleep(0.2)
    live.close()
    assert live.written == 0 and live._problem


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_the_dashboard_unit_verifies_is_unprivileged_and_starts_after_the_service(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    text = (root / "systemd" / "harvester-dashboard.service").read_text()
    assert "After=harvester.service" in text and "CapabilityBoundingSet=\n" in text and "User=harvester" in text
    assert "ExecStart=/opt/harvester/.venv/bin/harvest dashboard --config /etc/harvester/harvester.toml" in text
    unit = tmp_path / "harvester-dashboard.service"
    unit.write_text(text.replace("/opt/harvester/.venv/bin/harvest", str(Path(sys.executable).with_name("harvest")))
                    .replace("User=harvester\n", "").replace("Group=harvester\n", ""))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(root / "systemd" / unit.name)],
                       capture_output=True, text=True, timeout=60)
    level = float(r.stdout.split("Overall exposure level for harvester-dashboard.service:")[1].split()[0])
    assert level <= 2.5


def test_the_command_refuses_a_lan_address_without_a_token_and_a_bad_config(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    run = lambda *a: subprocess.run([sys.executable, "-m", "harvest", "dashboard", *a], cwd=root,  # noqa: E731
                                    capture_output=True, text=True, timeout=60)
    r = run("--host", "0.0.0.0", "--token-file", str(tmp_path / "none"), "--records", str(tmp_path / "r.sqlite"))
    assert r.returncode == 2 and "needs an operator token" in r.stderr and "missing" in r.stderr, r.stderr
    short = tmp_path / "short.token"
    short.write_text("abc\n")
    r = run("--host", "10.1.2.3", "--token-file", str(short))
    assert r.returncode == 2 and "16 characters" in r.stderr, r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[dashboard]\nport = 0\nhost = 'not a host!'\n")
    r = run("--config", str(bad))
    assert r.returncode == 2 and "dashboard.port" in r.stderr and "dashboard.host" in r.stderr, r.stderr
