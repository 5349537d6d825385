"""A look taken in the background while the arms move: one frame and its segmentation.

The truss harvest starts one while the tomato arm walks to the bin, as soon as the arm no longer
hides the truss (`controller.view.arm_hides`) and the rest of the walk is no longer than a look
takes; the next PERCEIVE then waits only for what is left of it. The thread reads the camera and
runs the segmenter; it never talks to the arms. Times s (monotonic).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np


@dataclass
class Look:
    """A frame, its class mask and ripeness map, and the joints (rad) when it was asked for."""

    frame: Any
    mask: np.ndarray
    ripeness: np.ndarray | None
    q: np.ndarray
    asked: float  # monotonic s
    frame_s: float  # s the camera took
    segment_s: float  # s the segmenter took


class LookAhead:
    """One background look: made with the camera's `frame()` and a `segment(frame)` giving (mask,
    ripeness), both called at once in a thread of its own; `q` (rad): the joints as it is asked for."""

    def __init__(self, frame: Callable[[], Any], segment: Callable[[Any], tuple], q: np.ndarray) -> None:
        self._done = threading.Event()
        self.look: Look | None = None
        self.error: str | None = None
        self.asked = time.monotonic()
        self._thread = threading.Thread(target=self._run, args=(frame, segment, np.array(q, float)),
                                        name="look-ahead", daemon=True)
        self._thread.start()

    def _run(self, frame: Callable[[], Any], segment: Callable[[Any], tuple], q: np.ndarray) -> None:
        try:
            fr = frame()
            t1 = time.monotonic()
            mask, ripeness = segment(fr)
            self.look = Look(fr, mask, ripeness, q, self.asked, t1 - self.asked, time.monotonic() - t1)
        except Exception as exc:  # the camera or the segmenter: the next look is taken the usual way
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._done.set()

    def wait(self, timeout: float, tick: Callable[[], None] = lambda: None) -> Look | None:
        """The look once it is taken, within `timeout` (s), calling `tick` every 0.1 s meanwhile;
        None when it failed or is still out."""
        end = time.monotonic() + max(timeout, 0.0)
        while not self._done.wait(min(0.1, max(end - time.monotonic(), 0.0))):
            tick()
            if time.monotonic() >= end:
                return None
        return self.look

    @property
    def done(self) -> bool:
        return self._done.is_set()
