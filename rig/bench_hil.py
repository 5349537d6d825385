"""Hardware-in-the-loop benchmarks through the service as systemd runs it (`harvest bench hil|soak`).

`ServiceRig` starts `python -m rig` (two JAKA emulators over TCP, gripper firmware on a
python-can udp_multicast bus, the camera server) and `python -m controller --config FILE` against
it, exactly as on the robot PC. The rig prints one line per finished scene (what really happened);
the service writes its attempts to SQLite. Nothing here reaches into either process.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from rig.camera_server import CAMERA_TIMEOUT_S

ROOT = Path(__file__).resolve().parent.parent


def free_ports(n: int) -> list[int]:
    """`n` loopback TCP ports free right now."""
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def start_rig(ports: list[int], channel: str, seeds: tuple[int, int], *extra: str) -> tuple[subprocess.Popen, dict]:
    """`python -m rig` on ports (left cmd, left state, right cmd, right state, camera) and a
    udp_multicast CAN group; returns the process and its ready line (raises if it did not start)."""
    p = ports
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig", "--left", f"{p[0]},{p[1]}", "--right", f"{p[2]},{p[3]}",
         "--camera-port", str(p[4]), "--can-channel", channel, "--scenes", f"{seeds[0]}:{seeds[1]}", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    ready = proc.stdout.readline()
    if not ready.startswith("{"):
        proc.kill()
        raise RuntimeError("the rig did not start")
    return proc, json.loads(ready)




def service_config(path: Path, ports: list[int], channel: str, policy: Path, records: Path,
                   segmenter: Path | None = None, idle_s: float = 0.5, hil_limits: bool = True,
                   stabilize: bool = True, camera_extra: str = "", extra: str = "",
                   max_identical_failures: int | None = None, harvest: dict | None = None) -> Path:
    """Write the service's TOML for a rig on `ports` (as `start_rig`) and return its path.
    `hil_limits`: the emulators run in Python on the same 2 cores, so use the HIL safety limits
    (rig.hil.HIL_SAFETY) instead of the robot PC's defaults. `stabilize`: `harvest.stabilize`.
    `camera_extra`: more `[camera]` lines (e.g. a calibrated extrinsic); `extra`: more tables.
    `max_identical_failures`: `service.max_identical_failures` (None: the schema's default);
    `harvest`: more `[harvest]` keys (e.g. mode = "truss")."""
    from rig.hil import HIL_SAFETY

    p = ports
    seg = f'segmenter = "{segmenter}"\n' if segmenter else ""
    safety = ("[safety]\n" + "".join(f"{k} = {v}\n" for k, v in HIL_SAFETY.items())) if hil_limits else ""
    repeat = "" if max_identical_failures is None else f"max_identical_failures = {max_identical_failures}\n"
    more = "".join(f"{k} = {json.dumps(v)}\n" for k, v in (harvest or {}).items())
    path.write_text(f"""[arms.left]
host = "127.0.0.1"
command_port = {p[0]}
state_port = {p[1]}
[arms.right]
host = "127.0.0.1"
command_port = {p[2]}
state_port = {p[3]}
[camera]
port = {p[4]}
timeout_s = {CAMERA_TIMEOUT_S}
{camera_extra}[can]
interface = "udp_multicast"
channel = "{channel}"
[models]
policy = "{policy}"
{seg}[rates]
realtime = false
{safety}[harvest]
stabilize = {"true" if stabilize else "false"}
{more}[records]
path = "{records}"
[service]
idle_s = {idle_s}
{repeat}{extra}""")
    return path


class ServiceRig:
    """The rig and the service as two processes; `scenes()` yields the rig's per-scene lines."""

    def __init__(self, workdir: Path, seeds: tuple[int, int], policy: Path, segmenter: Path | None,
                 scene_timeout: float = 60.0, idle_s: float = 0.5, stabilize: bool = True,
                 rig_args: tuple[str, ...] = (), camera_extra: str = "", extra: str = "",
                 max_identical_failures: int | None = None, harvest: dict | None = None) -> None:
        """`rig_args`: more `python -m rig` flags (e.g. a perturbed camera mount); `camera_extra`,
        `extra`, `max_identical_failures` and `harvest`: more config (`service_config`)."""
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        p = free_ports(5)
        group = f"239.74.{p[0] % 250}.{p[1] % 250}"
        self.service = None
        self.rig, self.ready = start_rig(p, group, seeds, "--scene-timeout", str(scene_timeout), "--advance-on-home",
                                         "--home-on-timeout", *rig_args)
        self.db = self.workdir / "records.sqlite"
        if self.db.exists():  # an earlier run's records: kept aside, never counted in this one
            stamp = time.strftime("%Y%m%dT%H%M%S")
            for suffix in ("", "-wal", "-shm"):
                old = self.db.with_name(self.db.name + suffix)
                if old.exists():
                    old.rename(self.db.with_name(f"records-{stamp}.sqlite{suffix}"))
        self.config = service_config(self.workdir / "harvester.toml", p, group, policy, self.db, segmenter, idle_s,
                                     stabilize=stabilize, camera_extra=camera_extra, extra=extra,
                                     max_identical_failures=max_identical_failures, harvest=harvest)
        self.log = (self.workdir / "service.log").open("w")
        self.service = subprocess.Popen([sys.executable, "-m", "controller", "--config", str(self.config)], cwd=ROOT,
                                        stdout=self.log, stderr=subprocess.STDOUT)
        self._lines: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.rig.stdout:
            try:
                self._lines.append(json.loads(line))
            except ValueError:
                continue

    def finished(self) -> list[dict]:
        return list(self._lines)

    def close(self) -> None:
        for proc in (self.service, self.rig):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
        self.log.close()


def _load(cores: int) -> list[subprocess.Popen]:
    """CPU hogs beside the stack (one busy process per requested core); each stops by itself when
    the benchmark process is gone, so an interrupted run leaves none behind."""
    code = f"import os\nwhile os.getppid() == {os.getpid()}:\n    sum(i * i for i in range(10000))\n"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(cores)]


def records_attempts(db: Path) -> list[dict]:
    """The attempts the service recorded in `db`, oldest first."""
    from controller.records import RecordStore

    store = RecordStore(db)
    try:
        return store.attempts()
    finally:
        store.close()


def run_scenes(sr: "ServiceRig", n: int, desc: str, progress: bool = True) -> list[dict]:
    """Wait (with a progress bar) until the rig has finished `n` scenes, then stop both
    processes; returns those scenes' lines and writes all of them to scenes.jsonl. RuntimeError
    when the service exits on the way."""
    from tqdm import tqdm

    bar = tqdm(total=n, desc=desc, disable=not progress)
    try:
        while len(sr.finished()) < n:
            if sr.service.poll() is not None:
                raise RuntimeError(f"the service exited with {sr.service.returncode}; see {sr.workdir / 'service.log'}")
            bar.update(len(sr.finished()) - bar.n)
            time.sleep(0.5)
        bar.update(len(sr.finished()) - bar.n)
    finally:
        bar.close()
        sr.close()
    (sr.workdir / "scenes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in sr.finished()))
    return sr.finished()[:n]


def loop_stats(rows: list[dict]) -> dict:
    """Attempts, their failures by cause and the loop timing, from the service's records."""
    from rig.hil import summarise_hil

    s = summarise_hil([{**r, "success": r["outcome"] == "success"} for r in rows], 0.0)
    loop = s["loop"]
    loop["missed_fraction"] = loop["missed_cycles"] / loop["cycles"] if loop["cycles"] else None
    faults = Counter(f"{arm}: {why}" for r in rows
                     for arm, why in (r.get("phases") or {}).get("arm_faults", {}).items())
    return {"attempts": len(rows), "attempt_failures_by_cause": s["failures_by_cause"],
            "arm_faults": dict(faults.most_common()), "loop": loop}


def run_hil_condition(workdir: Path, seeds: list[int], policy: Path, segmenter: Path | None, load: int,
                      progress: bool = True, stabilize: bool = True, **service_rig) -> dict:
    """One HIL run; `service_rig`: more `ServiceRig` settings (rig flags, config text)."""
    hogs = _load(load)
    t0 = time.monotonic()
    # a bench counts every outcome: the service's stop after repeated identical failures is off
    sr = ServiceRig(workdir, (seeds[0], len(seeds)), policy, segmenter, stabilize=stabilize,
                    max_identical_failures=0, **service_rig)
    try:
        scenes = run_scenes(sr, len(seeds), f"hil (load {load})", progress)
    finally:
        for h in hogs:
            h.kill()
    out = {"episodes": len(scenes), "cpu_load_processes": load,
           "failed_scenes": [s["scene"] for s in scenes if not s["picked"]],
           "success_rate": sum(s["picked"] for s in scenes) / len(scenes),
           "scenes_timed_out": sum(s["timed_out"] for s in scenes),
           "scenes_arms_homed_by_operator": sum(bool(s.get("operator_homed")) for s in scenes),
           "scene_s": {"median": float(np.median([s["s"] for s in scenes]))}, "wall_s": time.monotonic() - t0}
    out.update(loop_stats(records_attempts(sr.db)))
    return out


def bench_hil(seeds: list[int], out_dir: Path, policy: Path, segmenter: Path | None, loads=(0, 1),
              stabilize: bool = True, tier: str = "simple", track: bool = False, route: bool = True) -> dict:
    """HIL success and loop timing with and without CPU load, and `harvest eval` on the same scenes
    of `tier`. `stabilize=False`: the branch arm does not hold the peduncle (`--no-stabilize`);
    `track`: the service re-perceives the targets during the approach (`--track`); `route`: the
    service's `harvest.route`, and `harvest eval --route` where the policy reads the goal hint."""
    from controller.observation import get_layout
    from controller.runtime import OnnxPolicy
    from sim.evaluate import evaluate

    onnx = OnnxPolicy(policy)
    routes = route and bool(get_layout(onnx.layout).goal_hint_indices)
    report: dict = {"seeds": f"{seeds[0]}:{len(seeds)}", "policy": str(policy),
                    "segmenter": str(segmenter) if segmenter else "simulator mask", "stabilize": stabilize,
                    "tier": tier, "tracking": track, "route": routes, "conditions": {}}
    ev = evaluate(onnx, seeds, layout=onnx.layout, progress=True, tier=tier, route=routes)
    report["eval_success_rate"] = ev["success_rate"]
    report["eval_failed_scenes"] = ev["failed_seeds"]
    for load in loads:
        res = run_hil_condition(out_dir / f"load{load}", seeds, policy, segmenter, load, stabilize=stabilize,
                                rig_args=("--tier", tier) + (("--render-process",) if track else ()),
                                extra="[tracking]\nenabled = true\n" if track else "", harvest={"route": route})
        res["difference_from_eval_points"] = 100 * (res["success_rate"] - ev["success_rate"])
        report["conditions"][f"load{load}"] = res
    return report


def soak(minutes: float, out_dir: Path, policy: Path, segmenter: Path | None, seeds=(1_000_000, 50),
         sample_s: float = 10.0) -> dict:
    """Run the HIL stack for `minutes`: service memory, loop timing per attempt, drift; JSON + PNG."""
    from tqdm import tqdm

    sr = ServiceRig(out_dir, seeds, policy, segmenter)
    samples = []
    t0 = time.monotonic()
    total = minutes * 60.0
    try:
        with tqdm(total=int(total), desc="soak", unit="s") as bar:
            while time.monotonic() - t0 < total:
                if sr.service.poll() is not None:
                    raise RuntimeError(f"the service exited with {sr.service.returncode}")
                samples.append({"t_s": time.monotonic() - t0, "rss_mb": _rss_mb(sr.service.pid),
                                "scenes": len(sr.finished())})
                time.sleep(sample_s)
                bar.update(int(time.monotonic() - t0) - bar.n)
    finally:
        sr.close()
    rows = records_attempts(sr.db)
    stats = loop_stats(rows)
    rss = np.array([s["rss_mb"] for s in samples if s["rss_mb"] is not None])
    half = len(rss) // 2
    per_attempt_p99 = [r.get("loop", {}).get("wake_lateness_ms", {}).get("p99") for r in rows]
    per_attempt_p99 = [v for v in per_attempt_p99 if v is not None]
    k = max(1, len(per_attempt_p99) // 2)
    scenes = sr.finished()
    report = {
        "minutes": minutes, "scenes": len(scenes), "success_rate": (sum(s["picked"] for s in scenes) / len(scenes))
        if scenes else None, **stats,
        "rss_mb": {"after_1_min": next((s["rss_mb"] for s in samples if s["t_s"] >= 60 and s["rss_mb"]), None),
                   "last": float(rss[-1]) if rss.size else None,
                   "max": float(rss.max()) if rss.size else None,
                   "growth_second_half_mb": float(rss[-1] - rss[half]) if rss.size > 2 else None},
        "lateness_p99_first_half_ms": float(np.median(per_attempt_p99[:k])) if per_attempt_p99 else None,
        "lateness_p99_second_half_ms": float(np.median(per_attempt_p99[k:])) if len(per_attempt_p99) > 1 else None,
    }
    (out_dir / "soak-samples.json").write_text(json.dumps(samples))
    _plot_soak(samples, per_attempt_p99, out_dir / "soak.png")
    return report


def _plot_soak(samples: list[dict], p99: list[float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot([s["t_s"] / 60 for s in samples], [s["rss_mb"] for s in samples])
    ax[0].set_xlabel("minutes")
    ax[0].set_ylabel("service RSS (MB)")
    ax[1].plot(p99, ".")
    ax[1].set_xlabel("attempt")
    ax[1].set_ylabel("wake lateness p99 (ms)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)



