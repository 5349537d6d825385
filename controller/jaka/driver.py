"""`JakaTcpDriver`: one JAKA arm over its TCP/IP protocol (ports 10001 commands, 10000 state).

- Commands: one JSON object per request; replies matched by `cmdName`, stale ones drained.
  `servo_j` replies are consumed by the reader thread (errors recorded, never waited on).
- State feed: concatenated frames, split incrementally; reconnects with back-off.
- Servo stream: a thread sends `servo_j` every 8 ms (absolute, stepNum 1) along a jerk-limited
  ruckig trajectory towards the latest target; no step ever implies more than the joint speed
  limit. If the command link drops the stream stops and the state says so.
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from controller.drivers import ArmDriver, ArmState, DriverError
from controller.jaka import wire
from controller.robot_model import DEFAULT_MODEL
from controller.smoothing import rest_at, scrub

log = logging.getLogger("controller.jaka")


class JakaTcpDriver(ArmDriver):
    """One arm. Inside: rad, m, s. `speed_fraction` scales the 180°/s limit for the stream; `accel`
    (rad/s²) is the arm's rated acceleration unless given."""

    def __init__(self, host: str = "10.5.5.100", command_port: int = 10001, state_port: int = 10000,
                 name: str = "arm", command_timeout: float = 2.0, servo_timeout: float = 3.0,
                 power_timeout: float = 10.0, speed_fraction: float = 0.5, accel: float | None = None,
                 jerk: float = 80 * np.pi, stale_feed: float = 0.2) -> None:
        self.name = name
        self.host, self.command_port, self.state_port = host, int(command_port), int(state_port)
        self.command_timeout, self.servo_timeout, self.power_timeout = command_timeout, servo_timeout, power_timeout
        arm = DEFAULT_MODEL.arm
        self.period = arm.servo_period
        self.v_max = float(np.clip(speed_fraction, 0.05, 0.95)) * arm.max_joint_speed
        self.step_max = 0.98 * arm.max_joint_speed * self.period  # never more than the limit per 8 ms
        self.accel, self.jerk = arm.max_joint_accel if accel is None else accel, jerk  # rad/s², rad/s³
        self.stale_feed = stale_feed
        self._cmd_sock: socket.socket | None = None
        self._cmd_lock = threading.Lock()
        self._replies: queue.Queue = queue.Queue()
        self._state = ArmState()
        self._state_lock = threading.Lock()
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._stream: threading.Thread | None = None
        self._stream_stop = threading.Event()
        self._target: np.ndarray | None = None
        self._target_lock = threading.Lock()
        self._commanded: np.ndarray | None = None
        self.fault: str | None = None
        self.stale_replies = 0
        self.servo_errors: list[str] = []
        self.servo_sent = 0
        self.servo_acked = 0
        self.implausible_frames = 0
        margin = np.radians(5.0)  # readings beyond the range by more than this are not a real arm
        self._q_lo, self._q_hi = arm.lower - margin, arm.upper + margin

    # ------------------------------------------------------------------ links
    def connect(self, attempts: int = 5, backoff: float = 0.1) -> None:
        """Open the command link and start the feed; retries with exponential back-off."""
        self._closing.clear()
        delay, last = backoff, None
        for _ in range(max(1, attempts)):
            try:
                sock = socket.create_connection((self.host, self.command_port), timeout=self.command_timeout)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.settimeout(None)
                self._cmd_sock = sock
                break
            except OSError as exc:
                last = exc
                time.sleep(delay)
                delay = min(2.0, delay * 2)
        else:
            raise DriverError(f"{self.name}: cannot reach {self.host}:{self.command_port} ({last})")
        self.fault = None
        self._replies = queue.Queue()
        self._spawn(self._reader, "reader")
        if not any(t.name.endswith("feed") and t.is_alive() for t in self._threads):
            self._spawn(self._feed, "feed")
        deadline = time.monotonic() + self.command_timeout
        while self._state.stamp == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        if self._state.stamp == 0:
            raise DriverError(f"{self.name}: no state feed from {self.host}:{self.state_port}")

    def reconnect(self, attempts: int = 8) -> None:
        """After a lost link: drop everything and connect again (servo mode needs a new handshake)."""
        self._stop_stream()
        self._close_cmd()
        self.connect(attempts=attempts)

    def _spawn(self, fn, what: str) -> None:
        t = threading.Thread(target=fn, name=f"jaka-{self.name}-{what}", daemon=True)
        t.start()
        self._threads = [x for x in self._threads if x.is_alive()] + [t]

    def _close_cmd(self) -> None:
        sock, self._cmd_sock = self._cmd_sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def _lost(self, why: str) -> None:
        if self.fault is None and not self._closing.is_set():
            log.warning("%s: command link lost: %s", self.name, why)
        self.fault = self.fault or f"link lost: {why}"
        self._stream_stop.set()
        self._close_cmd()

    def _reader(self) -> None:
        """Replies to commands; any failure in here is a lost link the loop sees, never a silent death."""
        try:
            self._read_replies()
        except Exception as exc:  # a dead reader must become a fault
            log.error("%s: command reader failed: %s: %s", self.name, type(exc).__name__, exc)
            self._lost(f"command reader failed ({type(exc).__name__})")

    def _read_replies(self) -> None:
        sock = self._cmd_sock
        splitter = wire.JsonStreamSplitter()
        while sock is not None and not self._closing.is_set():
            try:
                data = sock.recv(65536)
            except OSError as exc:
                self._lost(str(exc))
                return
            if not data:
                self._lost("closed by the controller")
                return
            for reply in splitter.feed(data):
                if reply.get("cmdName") in ("servo_j", "servo_p"):
                    self.servo_acked += 1
                    if not wire.is_success(reply):
                        self.servo_errors.append(f"{wire.error_code(reply)}: {reply.get('errorMsg', '')}")
                        self._stream_stop.set()
                        self.fault = self.fault or f"servo_j refused ({wire.error_code(reply)} {reply.get('errorMsg', '')})"
                else:
                    self._replies.put(reply)

    def _plausible(self, q: np.ndarray) -> str | None:
        """Why a reading cannot be real (a joint outside its range plus a margin), or None."""
        bad = np.flatnonzero((q < self._q_lo) | (q > self._q_hi))
        if bad.size == 0:
            return None
        j = int(bad[0])
        return f"the feed reports joint {j + 1} at {np.degrees(q[j]):.6g} deg, outside its range"

    def _feed(self) -> None:
        """The state feed, reconnecting for as long as the driver lives: a failure while reading
        (a bad frame, a bug) drops this connection and opens a new one, never ends the thread."""
        while not self._closing.is_set():
            try:
                self._feed_once()
            except Exception as exc:  # the feed must recover from anything
                log.error("%s: state feed failed: %s: %s; reconnecting", self.name, type(exc).__name__, exc)
                with self._state_lock:
                    self._state.link_ok = False
                time.sleep(0.05)

    def _feed_once(self) -> None:
        delay = 0.05
        while not self._closing.is_set():
            try:
                sock = socket.create_connection((self.host, self.state_port), timeout=1.0)
            except OSError:
                with self._state_lock:
                    self._state.link_ok = False
                time.sleep(delay)
                delay = min(1.0, delay * 2)
                continue
            delay = 0.05
            sock.settimeout(0.5)
            splitter = wire.JsonStreamSplitter()
            try:
                while not self._closing.is_set():
                    try:
                        data = sock.recv(65536)
                    except socket.timeout:
                        continue  # staleness is judged from the frame age
                    if not data:
                        break
                    for frame in splitter.feed(data):
                        try:
                            fs = wire.parse_feed(frame)
                        except ValueError:
                            continue
                        why = self._plausible(fs.q)
                        if why is not None:
                            # never taken for the arm's state: it goes stale (the guard halts) and
                            # no servo stream starts until a plausible frame arrives
                            self.implausible_frames += 1
                            if self.fault is None:
                                log.error("%s: %s; ignoring the frame", self.name, why)
                            self.fault = self.fault or why
                            self._stream_stop.set()
                            continue
                        with self._state_lock:
                            s = self._state
                            s.q, s.tcp_position, s.tcp_rpy = fs.q, fs.tcp_position, fs.tcp_rpy
                            s.powered, s.enabled, s.estop = fs.powered, fs.enabled, fs.estop
                            s.protective_stop, s.error_code, s.error_msg = fs.protective_stop, fs.error_code, fs.error_msg
                            s.stamp, s.link_ok = time.monotonic(), True
            except OSError:
                pass
            finally:
                sock.close()
                with self._state_lock:
                    self._state.link_ok = False

    # ------------------------------------------------------------------ commands
    def call(self, cmd: str, timeout: float | None = None, **fields) -> dict:
        """Send one command and wait for its reply (matched by cmdName); raises DriverError."""
        timeout = self.command_timeout if timeout is None else timeout
        with self._cmd_lock:
            sock = self._cmd_sock
            if sock is None:
                raise DriverError(f"{self.name}: not connected ({self.fault or 'no link'})")
            while True:  # drain replies of earlier, abandoned calls
                try:
                    self._replies.get_nowait()
                    self.stale_replies += 1
                except queue.Empty:
                    break
            try:
                sock.sendall(wire.encode_command(cmd, **fields))
            except OSError as exc:
                self._lost(str(exc))
                raise DriverError(f"{self.name}: {cmd}: link lost ({exc})") from None
            deadline = time.monotonic() + timeout
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DriverError(f"{self.name}: {cmd}: no reply within {timeout:.1f} s")
                try:
                    reply = self._replies.get(timeout=min(left, 0.05))
                except queue.Empty:
                    if self._cmd_sock is None:
                        raise DriverError(f"{self.name}: {cmd}: link lost ({self.fault})") from None
                    continue
                name = reply.get("cmdName")
                if name == cmd or (name is None and "errorCode" in reply):
                    return reply
                self.stale_replies += 1

    def _ok(self, cmd: str, **fields) -> dict:
        reply = self.call(cmd, **fields)
        if not wire.is_success(reply):
            raise DriverError(f"{self.name}: {cmd} refused: {wire.error_code(reply)} {reply.get('errorMsg', '')}".rstrip())
        return reply

    def _wait_feed(self, pred, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._state_lock:
                if pred(self._state):
                    return
            time.sleep(0.01)
        raise DriverError(f"{self.name}: {what} not confirmed by the state feed within {timeout:.1f} s")

    def power_on(self) -> None:
        self._ok("power_on")
        self._wait_feed(lambda s: s.powered, self.power_timeout, "power on")

    def enable(self) -> None:
        self._ok("enable_robot")
        self._wait_feed(lambda s: s.enabled, self.power_timeout, "enable")

    def clear_error(self, timeout: float = 1.0) -> None:
        """clear_error, then wait (≤ `timeout` s) for a state frame sent after it that shows the
        error gone, so a following servo handshake does not act on the pre-clear state."""
        t_sent = time.monotonic()
        self._ok("clear_error")
        deadline = t_sent + timeout
        while time.monotonic() < deadline:
            with self._state_lock:
                s = self._state
                if s.stamp > t_sent and not s.protective_stop and s.error_code in ("0x0", "0", ""):
                    return
            time.sleep(0.005)
        raise DriverError(f"{self.name}: the error is still reported {timeout:.1f} s after clear_error")

    def in_servomove(self) -> bool:
        reply = self._ok("is_in_servomove")
        v = reply.get("in_servomove")
        return v is True or v in (1, "1", "true", "True")

    def enter_servo(self) -> None:
        """servo_move relFlag 1, poll is_in_servomove (it can silently fail), then start the stream."""
        with self._state_lock:
            s = self._state
            if s.estop or s.protective_stop:
                raise DriverError(f"{self.name}: cannot enter servo mode during {'e-stop' if s.estop else 'protective stop'}")
        self._stop_stream()
        self._ok("servo_move", relFlag=1)
        deadline = time.monotonic() + self.servo_timeout
        while not self.in_servomove():
            if time.monotonic() > deadline:
                raise DriverError(f"{self.name}: servo mode not entered within {self.servo_timeout:.1f} s")
            time.sleep(0.02)
        with self._state_lock:
            age, q = self._state.age, self._state.q.copy()
        if age > self.stale_feed:
            raise DriverError(f"{self.name}: state feed is stale; not starting the servo stream")
        if self._plausible(q) is not None or (self.fault and "feed reports" in self.fault):
            raise DriverError(f"{self.name}: {self.fault or self._plausible(q)}; not starting the servo stream")
        with self._target_lock:
            self._target = q.copy()
            self._commanded = q.copy()
        self.servo_errors = []
        self._stream_stop.clear()
        self._stream = threading.Thread(target=self._run_stream, args=(q,), name=f"jaka-{self.name}-servo", daemon=True)
        self._stream.start()

    def leave_servo(self) -> None:
        self._stop_stream()
        if self._cmd_sock is not None:
            self._ok("servo_move", relFlag=0)

    def _stop_stream(self) -> None:
        self._stream_stop.set()
        if self._stream is not None and self._stream is not threading.current_thread():
            self._stream.join(timeout=1.0)
        self._stream = None

    @property
    def streaming(self) -> bool:
        return self._stream is not None and self._stream.is_alive()

    # ------------------------------------------------------------------ servo stream
    def _run_stream(self, q0: np.ndarray) -> None:
        """The servo stream; any failure in here stops it and is a fault the loop sees."""
        try:
            self._stream_loop(q0)
        except Exception as exc:  # a dead stream must become a fault
            log.error("%s: servo stream failed: %s: %s", self.name, type(exc).__name__, exc)
            self.fault = self.fault or f"servo stream failed ({type(exc).__name__})"

    def _stream_loop(self, q0: np.ndarray) -> None:
        otg = Ruckig(6, self.period)
        inp, out = InputParameter(6), OutputParameter(6)
        inp.current_position = q0.tolist()
        inp.current_velocity = [0.0] * 6
        inp.current_acceleration = [0.0] * 6
        inp.max_velocity = [self.v_max] * 6
        inp.max_acceleration = [self.accel] * 6
        inp.max_jerk = [self.jerk] * 6
        inp.target_velocity = [0.0] * 6
        inp.target_acceleration = [0.0] * 6
        last = q0.copy()
        nxt = time.monotonic()
        while not self._stream_stop.is_set():
            with self._state_lock:
                st = self._state
                stopped = "e-stop" if st.estop else "protective stop" if st.protective_stop else None
                code = st.error_code
            if stopped:
                self.fault = self.fault or f"{stopped} ({code})"
                log.warning("%s: %s (%s): servo stream stopped", self.name, stopped, code)
                break
            with self._target_lock:
                target = self._target.copy()
            inp.target_position = target.tolist()
            scrub(inp)
            try:
                res = otg.update(inp, out)
            except Exception as exc:  # ruckig raises on invalid input: hold, at rest
                log.error("%s: ruckig failed (%s); holding", self.name, str(exc).splitlines()[1:2])
                res = None
            if res in (Result.Working, Result.Finished):
                q = np.array(out.new_position)
                out.pass_to_input(inp)
            else:
                q = last
                rest_at(inp, last)
            step = np.clip(q - last, -self.step_max, self.step_max)  # final guard on the 180°/s limit
            q = last + step
            sock = self._cmd_sock
            if sock is None:
                break
            try:
                sock.sendall(wire.encode_command("servo_j", jointPosition=wire.deg_list(q), relFlag=0, stepNum=1))
            except OSError as exc:
                self._lost(str(exc))
                break
            self.servo_sent += 1
            last = q
            with self._target_lock:
                self._commanded = q
            nxt += self.period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                nxt = time.monotonic()  # overrun: skip, never burst

    # ------------------------------------------------------------------ interface
    def command(self, q_target: np.ndarray) -> None:
        q = np.asarray(q_target, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise DriverError(f"{self.name}: joint target must be 6 finite values (rad)")
        if not self.streaming:
            raise DriverError(f"{self.name}: not streaming ({self.fault or 'servo mode not active'})")
        with self._target_lock:
            self._target = q.copy()

    def stop(self) -> None:
        """Smooth halt: retarget the stream to where it is now; ruckig decelerates jerk-limited."""
        with self._target_lock:
            if self._commanded is not None:
                self._target = self._commanded.copy()

    def commanded(self) -> np.ndarray | None:
        with self._target_lock:
            return None if self._commanded is None else self._commanded.copy()

    def state(self) -> ArmState:
        with self._state_lock:
            s = self._state
            copy = ArmState(q=s.q.copy(), tcp_position=s.tcp_position.copy(), tcp_rpy=s.tcp_rpy.copy(),
                            powered=s.powered, enabled=s.enabled, estop=s.estop, protective_stop=s.protective_stop,
                            error_code=s.error_code, error_msg=s.error_msg, stamp=s.stamp, link_ok=s.link_ok)
        copy.in_servo = self.streaming
        copy.link_ok = copy.link_ok and self._cmd_sock is not None
        if self.fault and copy.error_msg == "":
            copy.error_msg = self.fault
        return copy

    def close(self) -> None:
        self._closing.set()
        self._stop_stream()
        self._close_cmd()
        for t in self._threads:
            t.join(timeout=1.0)
        self._threads = []
