"""Serves rendered RGB-D frames of the simulated scene over a local socket (see controller/camera.py).

The server renders with its own PyBullet world (a second client), copying the current joints of
the shared world first. A render holds the GIL for its whole length (~0.35 s here), which stalls
every other thread of the process, the emulators' state feeds among them: frames taken while the
arms move (the approach's target tracking) need `render_process=True`, which renders in a child
process with a world of its own (`python -m rig --render-process`). Frames with decorations (the
calibration boards) are rendered here, with the arms still.
"""

from __future__ import annotations

import json
import multiprocessing
import socket
import threading
import time
from typing import Callable

import numpy as np

from sim.camera import CameraConfig, depth_to_mm16, render
from sim.scene import Scene
from sim.sensor_noise import camera_colour, noisy_depth
from sim.world import HarvestWorld

#: s: the rig's camera renders each frame in software (about 1 s here, more on a loaded machine):
#: its clients wait for it longer than for a real camera's next frame
CAMERA_TIMEOUT_S = 8.0


def _show(world: HarvestWorld, scene: Scene | None) -> None:
    """Put `scene` in `world` (None: an empty cell)."""
    if scene is None:
        world.clear_scene()
    else:
        world.load_scene(scene)


def _draw(world: HarvestWorld, cfg: CameraConfig, rng: np.random.Generator | None):
    """Render `world`; with `rng`, the frame carries the camera's depth noise and colour effects.
    The frame's truth mask (`--mask-source truth`) is an oracle of the scene's target truss: its
    branch class is that truss's peduncle only."""
    fr = render(world, cfg, peduncles="target")
    if rng is not None:
        fr.depth = noisy_depth(fr.depth, rng)
        fr.rgb = camera_colour(fr.rgb, rng)
    return fr


def _render_worker(conn, seed: int) -> None:
    """The child process of `RenderProcess`: renders each request in a world of its own."""
    world = HarvestWorld()
    rng = np.random.default_rng(seed)
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if "scene" in msg:
                _show(world, msg["scene"])
            world.set_joints(msg["q"])
            conn.send(_draw(world, msg["cfg"], rng if msg["noise"] else None))
    finally:
        world.close()


class RenderProcess:
    """Renders frames in a child process (spawned: no threads are forked), one request at a time."""

    def __init__(self, seed: int = 0) -> None:
        self._seed = seed
        self._lock = threading.Lock()
        self._spawn()

    def _spawn(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_render_worker, args=(child, self._seed), name="camera-render", daemon=True)
        self._proc.start()
        child.close()
        self._scene: object = self  # nothing sent yet

    def render(self, scene: Scene | None, q: np.ndarray, cfg: CameraConfig, sensor_noise: bool):
        """The frame (sim.camera.Frame) of `scene` with the arms at `q` (rad)."""
        with self._lock:
            msg = {"q": np.asarray(q, float), "cfg": cfg, "noise": sensor_noise}
            if scene is not self._scene:
                msg["scene"], self._scene = scene, scene
            try:
                self._conn.send(msg)
                if self._conn.poll(30.0):
                    return self._conn.recv()
                why = "did not answer within 30 s"
            except (EOFError, OSError) as exc:
                why = f"failed ({exc})"
            self._close_child()  # its late answer must never pass for the next frame: a new one
            self._spawn()
            raise OSError(f"the render process {why}; restarted")

    def _close_child(self) -> None:
        self._conn.close()
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)

    def close(self) -> None:
        with self._lock:
            self._close_child()


class CameraServer:
    def __init__(self, get_state: Callable[[], tuple[Scene | None, np.ndarray]], host: str = "127.0.0.1",
                 port: int = 0, config: CameraConfig | None = None, send_mask: bool = True,
                 sensor_noise: bool = True, seed: int = 0, render_process: bool = False) -> None:
        """`sensor_noise`: frames carry a real camera's depth noise, holes and colour effects
        (sim/sensor_noise.py); the mask sent alongside stays the simulator's ground truth.
        `render_process`: render undecorated frames in a child process (`RenderProcess`)."""
        self.get_state = get_state
        self.sensor_noise = sensor_noise
        self._rng = np.random.default_rng(seed)
        self._worker: RenderProcess | None = None
        self.cfg = config or CameraConfig()
        self.world = HarvestWorld()
        self.send_mask = send_mask
        self._scene = None
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((host, port))
        self._srv.listen(2)
        self._srv.settimeout(0.2)
        self.port = self._srv.getsockname()[1]
        if render_process:  # after the bind: a port in use leaves no child behind
            self._worker = RenderProcess(seed)
        self._stop = threading.Event()
        self.frames = 0
        self.fail_next = 0  # fault injection: drop this many requests
        #: called as f(t) with the monotonic time (s) of each frame asked for, before it renders
        self.on_request: Callable[[float], None] | None = None
        #: called as f(world, q12) after the arms are posed and before each render (e.g. a
        #: calibration board carried by a tool, rig/board.py)
        self.decorations: list[Callable[[HarvestWorld, np.ndarray], None]] = []

    @property
    def renders_in_child(self) -> bool:
        """Whether undecorated frames render in a child process (`render_process`)."""
        return self._worker is not None

    def start(self) -> "CameraServer":
        threading.Thread(target=self._accept, name="camera-server", daemon=True).start()
        return self

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except (socket.timeout, OSError):
                continue
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        f = conn.makefile("rb")
        try:
            while not self._stop.is_set():
                line = f.readline()
                if not line:
                    break
                if line.strip() != b"FRAME":
                    continue
                if self.on_request is not None:
                    self.on_request(time.monotonic())
                if self.fail_next > 0:
                    self.fail_next -= 1
                    break
                conn.sendall(self._frame())
        except OSError:
            pass
        finally:
            conn.close()

    def _frame(self) -> bytes:
        scene, q = self.get_state()
        if self._worker is not None and not self.decorations:
            return self._encode(self._worker.render(scene, q, self.cfg, self.sensor_noise))
        if scene is not self._scene:
            _show(self.world, scene)
            self._scene = scene
        self.world.set_joints(q)
        for decorate in list(self.decorations):
            decorate(self.world, q)
        return self._encode(_draw(self.world, self.cfg, self._rng if self.sensor_noise else None))

    def _encode(self, fr) -> bytes:
        """One frame on the wire: a JSON header line, then colour, depth (uint16 mm) and mask."""
        rgb = np.ascontiguousarray(fr.rgb).tobytes()
        depth = depth_to_mm16(fr.depth).tobytes()
        mask = fr.mask.tobytes() if self.send_mask else b""
        head = {"width": fr.intrinsics.width, "height": fr.intrinsics.height, "intrinsics": fr.intrinsics.as_dict(),
                "cam_to_robot": fr.cam_to_robot.tolist(), "sizes": {"rgb": len(rgb), "depth": len(depth), "mask": len(mask)}}
        self.frames += 1
        return json.dumps(head).encode() + b"\n" + rgb + depth + mask

    def close(self) -> None:
        self._stop.set()
        self._srv.close()
        if self._worker is not None:
            self._worker.close()
        self.world.close()
