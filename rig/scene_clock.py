"""When a rig scene is over: the plant in front of the robot is swapped for the next one then.

A scene ends when its fruit is picked and the arms are home, or (`advance_on_home`) whenever the
arms come back home after leaving it; in both cases only once they have stayed home `home_dwell`
seconds (a controller that tries a fruit again from home sets out within that), and the scene's
time ends when they came home. It also ends after `scene_timeout` s, or after `idle_timeout` s
(when > 0) if the arms never left home (every attempt refused before moving). Times in s
(monotonic), angles in rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

AT_HOME_RAD = math.radians(1.0)  # every joint this near home: the arms are home
LEFT_HOME_RAD = math.radians(5.0)  # a joint this far from home: the arms have left it


@dataclass
class SceneClock:
    """One scene's clock (`update` each reading of the arms, `next` for the next scene)."""

    since: float  # s, when the scene began
    scene_timeout: float = 90.0
    idle_timeout: float = 0.0
    advance_on_home: bool = False
    home_dwell: float = 0.0
    left_home: bool = False
    home_at: float | None = None  # s, when the arms last came home after leaving it
    #: the scene's time runs from the first camera frame asked for in it (`looked`), not from when
    #: the plant was put there: a pause the controller takes before it starts is not the plant's
    from_first_look: bool = False
    first_look: float | None = None  # s, the first frame asked for since the scene began

    def update(self, deviation: float, picked: bool, now: float) -> tuple[bool, bool]:
        """(done, timed_out) after a reading whose largest joint deviation from home is
        `deviation` (rad); `picked`: the scene's fruit is in the hand or the bin."""
        at_home = deviation < AT_HOME_RAD
        self.left_home = self.left_home or deviation > LEFT_HOME_RAD
        if at_home and self.left_home:
            self.home_at = self.home_at if self.home_at is not None else now
        else:
            self.home_at = None
        dwelt = self.home_at is not None and now - self.home_at >= self.home_dwell
        done = dwelt and (picked or self.advance_on_home)
        waited = now - self.since
        timed_out = waited > self.scene_timeout or (self.idle_timeout > 0 and not self.left_home
                                                    and waited > self.idle_timeout)
        return done, timed_out and not done

    def looked(self, at: float) -> None:
        """A camera frame was asked for at `at` (s); the first since the scene began is kept."""
        if self.first_look is None and at >= self.since:
            self.first_look = at

    @property
    def start(self) -> float:
        """When the scene's time starts (s): its first look with `from_first_look` (once there is
        one), else when it began."""
        return self.first_look if self.from_first_look and self.first_look is not None else self.since

    def elapsed(self, now: float, done: bool) -> float:
        """The scene's time (s): from `start` until the arms came home when it is done, else
        until `now`."""
        end = self.home_at if done and self.home_at is not None else now
        return end - self.start

    def next(self, now: float) -> None:
        """The next scene begins at `now`."""
        self.since, self.left_home, self.home_at, self.first_look = now, False, None, None
