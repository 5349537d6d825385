"""Harvesting a whole truss: every ripe fruit of it, one after another, the branch held throughout.

One look at the truss, then per fruit: approach (the branch arm keeps still where it holds the
peduncle), pick, a short retreat, and the tomato arm alone takes the fruit to the bin and comes
back for the next. After each pick the camera looks again (a picked fruit changes what it sees
and how the truss hangs) and the next fruit is chosen among those still hanging from the held
peduncle; a fruit an earlier look saw that this one cannot (behind the arm that holds the truss,
or out of the frame) is still a candidate when none in view may be picked:

- "top-down" (the default): the highest first. On a truss that is the one nearest the stem and
  the branch arm's hold, so the pick's bend and pull swing the truss least; fruits ripen from the
  stem outwards, so it is also the ripest; and taking the top fruit first unloads the rachis
  rather than leaving the lower fruits swinging on it.
- "nearest": the one nearest the tomato gripper (the usual greedy order), for comparison.

The bin is at the tomato arm's home (clear of the camera's view; the single-fruit attempt drops
there too): only the tomato arm goes there, at `return_speed`, and comes back. The branch arm's
hold stays unchanged from the first pick to the last; a lost hold ends the truss. A later
fruit that fails on its approach, pick or retreat: the tomato arm alone backs out to the bin, the
hold stays, and the truss goes on from a fresh look; the fruit is tried again, and left after
`truss_fruit_tries` failed tries (at most `truss_max_failures` failed tries a truss). The first
fruit that fails after the arms moved: both arms back out home and it is tried again from a
fresh look (`truss_first_tries`). Any other failure ends the truss: both grippers open and both
arms back out along their recorded paths (`Harvester._recover`), and the record says which
fruits were picked before it. Every motion goes through the same safety guard and smoother.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from controller.controls import HOME_CAUSE
from controller.drivers import DriverError
from controller.endeffectors.client import GripperError
from controller.harvester import Attempt, AttemptFailed, Harvester, backout_path, paced, thinned
from controller.lookahead import LookAhead
from controller.perception import NoTarget, Target
from controller.robot_model import DEFAULT_MODEL
from controller.smoothing import Smoother
from controller.task import other_arm
from controller.view import arm_hides

log = logging.getLogger("controller.harvester")

ORDERS = ("top-down", "nearest")
#: where a later fruit's failure leaves the truss going on (the tomato arm backs out alone); a
#: failure elsewhere (the bin, a lost hold, a stop) ends the truss
_GO_ON_AFTER = ("APPROACH", "PICK", "RETREAT")
#: where a failed first fruit is tried again from home (a fresh look may see what the first
#: missed: a truss swung by the branch gripper, a grasp point refitted)
_TRY_FIRST_AGAIN = ("APPROACH", "STABILIZE", "PICK", "RETREAT")
#: where a first fruit's failure sends the next try to another fruit of the truss, if it has one
#: (the same look would lead the arm into the same leaf; a branch gripper that closed on nothing
#: is the peduncle's, and a fresh look at the same fruit may find it), the failed fruit tried
#: again later, with the branch held, until `truss_fruit_tries` tries failed there
_AVOID_AFTER = ("APPROACH", "PICK", "RETREAT")
NEAR_PLANT_M = 0.12  # m: how far from the truss the ways back keep the approach's own pace
SKIP_RADIUS = 0.03  # m: a fruit seen this near where an attempt failed is that fruit
#: fruits of one look passed over for a fit too poor to go for (`min_confidence`) before the next
#: is taken: a fruit half hidden by the arm that holds the truss does not end the truss
MAX_WEAK_FITS = 4
#: m: at the bin, the fruit drops once the jaws are this much wider than they held it (1.5 cm a
#: side); the arm moves on from there while they go on opening (each approach starts with them open)
JAW_CLEARANCE_M = 0.03
#: m: with `harvest.hold_first`, how near the first fruit's front the tomato TCP stops on its way in
#: and waits while the branch closes (the pads reach 2 cm ahead of it: 3 cm clear of the fruit)
WAIT_SHORT_M = 0.05


@dataclass
class TrussHarvest:
    """One truss: its fruit attempts in order, what was seen and why it ended."""

    truss_id: str
    outcome: str = "running"  # "done": no fruit left to pick | "failed": a pick failed | "stopped"
    end_cause: str | None = None
    order: str = "top-down"
    fruits: list[Attempt] = field(default_factory=list)
    seen: dict = field(default_factory=dict)  # fruits per ripeness stage at the first look
    seen_last: dict = field(default_factory=dict)  # and at the last look (what is left on the truss)
    home_s: float | None = None  # s, RELEASE and the branch arm's way HOME at the end
    started: float = field(default_factory=time.time)  # unix time (s)
    seconds: float = 0.0
    recovery: str | None = None

    @property
    def picked(self) -> int:
        return sum(a.outcome == "success" for a in self.fruits)

    @property
    def left_unripe(self) -> int:
        """Fruits seen at the first look at a stage that is not picked (they stay on the plant)."""
        return sum(n for stage, n in self.seen.items() if stage != "ripe")


def _joined(q_arm: np.ndarray, arm: str, q_other: np.ndarray) -> np.ndarray:
    """Twelve joints (rad): `q_arm` for `arm`, `q_other` for the other."""
    q = np.empty(12)
    k = 0 if arm == "left" else 1
    q[6 * k: 6 * k + 6] = q_arm
    q[6 * (1 - k): 6 * (1 - k) + 6] = q_other
    return q


def _less(memory: list[dict], picked: np.ndarray) -> list[dict]:
    """A truss's remembered fruits without the one at `picked` (m; the nearest within
    `SKIP_RADIUS`)."""
    if not memory:
        return []
    d = [float(np.linalg.norm(np.asarray(f["center"], float) - np.asarray(picked, float))) for f in memory]
    k = int(np.argmin(d))
    return [f for i, f in enumerate(memory) if i != k or d[k] > SKIP_RADIUS]


def tried_out(failed: list[np.ndarray], tries: int) -> list[np.ndarray]:
    """Where fruits were tried `tries` times and failed each time (m): of the points in `failed`
    (one per failed try), those with at least `tries` of them within `SKIP_RADIUS` (the same
    fruit, swung a little between the looks)."""
    pts = np.asarray(failed, float).reshape(-1, 3)
    return [p for p in pts if int((np.linalg.norm(pts - p, axis=1) <= SKIP_RADIUS).sum()) >= tries]


def truss_region(target) -> np.ndarray:
    """Points of the truss a look must see (m, robot frame): the branch grasp point, the truss's
    fruits as seen (the target's among them) and every 8th of its peduncle points."""
    pts = [np.asarray(target.branch_point, float), np.asarray(target.tomato_center, float)]
    pts += [np.asarray(f["center"], float) for f in target.details.get("truss_fruits", [])]
    ped = np.asarray(target.details.get("peduncle_points", np.zeros((0, 3))), float).reshape(-1, 3)
    return np.vstack([np.stack(pts), ped[::8]])


def _half(q12: np.ndarray, arm: str) -> np.ndarray:
    k = 0 if arm == "left" else 1
    return np.asarray(q12, float)[6 * k: 6 * k + 6]


class TrussHarvester(Harvester):
    """A `Harvester` that picks a truss's fruits in one go (`harvest_truss`)."""

    #: the operator's "pause after this fruit" (controller/controls.py; the service sets it): the
    #: truss ends after the fruit in hand, the branch let go and both arms home
    pause_requested: Callable[[], bool] = staticmethod(lambda: False)
    _drop_s = 0.3  # s, what the last drop into the bin took (the gripper opening); before the first

    def _reach(self, att: Attempt, path: list[np.ndarray]) -> Target:
        """A truss's first fruit: as `Harvester._reach`, or, with `cfg.hold_first` (and the branch
        to be held), the tomato arm first stops on its way in, once its TCP comes within
        `WAIT_SHORT_M` of the fruit's front, while the branch arm reaches the hold and closes on it
        (the branch jaws centring the peduncle move the truss; a fruit already between the tomato
        jaws is pulled off its pedicel), then goes on alone, the branch arm held, to the fruit as
        the look saw it: the same approach, in two parts (the frame's age is that of its start).
        `path` receives both parts. Returns the target."""
        if not (self.cfg.hold_first and self.cfg.stabilize):
            return super()._reach(att, path)
        target = self._look_from_home(att)
        self._assign(att, target)
        began = time.monotonic()
        self._approach(att, target, path, wait_short=target.tomato_radius + WAIT_SHORT_M)
        self._stabilize(att)
        self._check_holding()
        self._approach(att, target, path, held=other_arm(att.tomato_arm), began=began)
        return target

    def harvest_truss(self, truss_id: str) -> TrussHarvest:
        """Pick every fruit of the truss in view whose ripeness `cfg.pick` allows, at most
        `cfg.truss_max_fruits`; returns the truss record with one `Attempt` per fruit tried."""
        order = self.cfg.truss_order
        res = TrussHarvest(truss_id=truss_id, order=order)
        t_start = time.monotonic()
        self._ahead: LookAhead | None = None  # the next fruit's look, taken on the way to the bin
        self._why_none: str | None = None  # why the last look found no fruit to pick
        self._region: np.ndarray | None = None  # m, the truss the tomato arm must not hide for it
        failed: list[np.ndarray] = []  # m: where fruits were tried and failed (the first's tries too)
        while True:  # the first fruit: tried again from home, with a fresh look, when a try fails
            self.avoid = list(failed)  # the next try takes another fruit of the truss, if it has one
            first = Attempt(scene_id=f"{truss_id}/{len(res.fruits) + 1}", models=self.models,
                            phases={"truss_id": truss_id})
            res.fruits.append(first)
            branch_path: list[np.ndarray] = []  # both arms, home → the hold (the first approach)
            try:
                target = self._reach(first, branch_path)
                self._region = truss_region(target)
                self._pick_and_bin(first, target, branch_path)
                first.outcome = "success"
                break
            except AttemptFailed as exc:
                self._ahead = None
                res.seen = dict(first.phases.get("fruits_seen", {}))
                self._failed(first, exc)
                if exc.state in _AVOID_AFTER and first.target:
                    failed.append(np.asarray(first.target["tomato_center"], float))
                way = branch_path
                if exc.state not in ("PREPARE", "PERCEIVE", "ASSIGN", "APPROACH", "STABILIZE"):
                    # the arms have parted (the tomato arm on its way to the bin): each its own way
                    way = self._way_back(branch_path, branch_path, first.tomato_arm)
                res.recovery = first.phases["recovery"] = self._recover(way)
                if not self._try_again(exc, res):
                    return self._end(res, "failed", f"{exc.state}: {exc.cause}", t_start)
                res.recovery = None  # the try's own recovery stays in its phases
                log.info("%s: the first fruit is tried again (%s: %s)", truss_id, exc.state, exc.cause)
        res.seen = dict(first.phases.get("fruits_seen", {}))
        tomato_arm = first.tomato_arm
        branch_arm = other_arm(tomato_arm)
        peduncle = target.details.get("peduncle_points", np.zeros((0, 3)))
        hold_point = np.asarray(target.branch_point, float)
        # the truss's fruits as the looks saw them, less those picked (`Localizer.locate_on`)
        memory = _less(target.details.get("truss_fruits", []), target.tomato_center)
        self.avoid = []
        end = ("done", "no fruit left to pick")
        left = 0  # later fruits that failed
        while res.picked < self.cfg.truss_max_fruits:
            if self.stop_requested:
                end = ("stopped", "stop requested")
                break
            if self.home_requested or self.pause_requested():
                end = ("stopped", HOME_CAUSE if self.home_requested else "paused by the operator")
                break
            att = Attempt(scene_id=f"{truss_id}/{len(res.fruits) + 1}", models=self.models, tomato_arm=tomato_arm,
                          phases={"truss_id": truss_id})
            path: list[np.ndarray] = []
            try:
                q, _, _ = self._joints()
                tool = self.kin.tcp(tomato_arm, _half(q, tomato_arm))[:3, 3]
                skip = tried_out(failed, self.cfg.truss_fruit_tries)
                ahead, self._ahead = self._ahead, None
                nxt = self._perceive_next(att, peduncle, hold_point, order, tool, skip, memory, ahead)
                if nxt is None:
                    res.seen_last = dict(att.phases.get("fruits_seen", {}))
                    if self._why_none:  # what the look found instead, for the record
                        end = ("done", f"no fruit left to pick ({self._why_none})")
                    break  # nothing left to pick: this look is not an attempt
                res.fruits.append(att)
                self._check_interrupt("PERCEIVE")
                self._check_holding()
                self._approach(att, nxt, path, held=branch_arm if self.cfg.stabilize else None)
                self._check_holding()
                memory = _less(nxt.details.get("truss_fruits", memory), nxt.tomato_center)
                self._pick_and_bin(att, nxt, path)
                att.outcome = "success"
            except AttemptFailed as exc:
                self._ahead = None  # a look taken before the failure shows the truss as it was
                if att not in res.fruits:
                    res.fruits.append(att)
                self._failed(att, exc)
                left += 1
                if exc.state in _GO_ON_AFTER and left <= self.cfg.truss_max_failures and \
                        not (self.stop_requested or self.home_requested):
                    # this fruit is left: the tomato arm alone backs out, the hold stays, and the
                    # truss goes on with the next fruit
                    att.phases["recovery"] = self._recover_tomato_arm(path, tomato_arm)
                    if att.phases["recovery"] == "bin" and self._still_holding():
                        if att.target:
                            failed.append(np.asarray(att.target["tomato_center"], float))
                        continue
                res.recovery = att.phases["recovery"] = self._recover(
                    self._way_back(branch_path, path, tomato_arm))
                return self._end(res, "failed", f"{exc.state}: {exc.cause}", t_start)
        else:
            end = ("done", f"the most fruits a truss may give ({self.cfg.truss_max_fruits})")
        try:
            self._release_and_home(res, branch_path)
        except AttemptFailed as exc:
            res.recovery = self._recover(self._way_back(branch_path, [], tomato_arm))
            return self._end(res, "failed", f"{exc.state}: {exc.cause}", t_start)
        return self._end(res, *end, t_start)

    # ------------------------------------------------------------------ steps
    def _way_back(self, branch_path: list[np.ndarray], tomato_path: list[np.ndarray],
                  tomato_arm: str) -> list[np.ndarray]:
        """The recorded way from home to where the arms are once they have parted, for
        `_recover` to walk back: the branch arm's part of the first approach (the tomato arm at
        home), then the tomato arm's part of `tomato_path` (the branch arm where it holds)."""
        branch_arm = other_arm(tomato_arm)
        home_t = _half(self.home, tomato_arm)
        way = [_joined(_half(p, branch_arm), branch_arm, home_t) for p in branch_path]
        if branch_path:
            hold = _half(branch_path[-1], branch_arm)
            way += [_joined(_half(p, tomato_arm), tomato_arm, hold) for p in tomato_path]
        return way

    def _try_again(self, exc: AttemptFailed, res: TrussHarvest) -> bool:
        """Whether a truss's first fruit, whose try just failed, is tried again: the failure came
        after the arms moved and before the fruit was in the bin, both arms are back home, nothing
        asks the harvest to stop, and `cfg.truss_first_tries` are not used up."""
        return exc.state in _TRY_FIRST_AGAIN and res.recovery == "home" and \
            len(res.fruits) < self.cfg.truss_first_tries and \
            not (self.stop_requested or self.home_requested or self.pause_requested())

    def _failed(self, att: Attempt, exc: AttemptFailed) -> None:
        att.outcome, att.failure_state, att.failure_cause = "failed", exc.state, exc.cause
        log.warning("%s failed in %s: %s", att.scene_id, exc.state, exc.cause)

    def _end(self, res: TrussHarvest, outcome: str, cause: str, t_start: float) -> TrussHarvest:
        self.avoid, self._ahead = [], None
        res.outcome, res.end_cause = outcome, cause
        res.seconds = round(time.monotonic() - t_start, 3)
        self.state = "IDLE"
        self.on_status("IDLE")
        log.info("truss %s: %s (%s), %d picked", res.truss_id, outcome, cause, res.picked)
        return res

    def _perceive_next(self, att: Attempt, peduncle: np.ndarray, hold_point: np.ndarray, order: str,
                       tool: np.ndarray, skip: list[np.ndarray] = (), memory: list[dict] = (),
                       ahead: LookAhead | None = None):
        """The next fruit on the held truss, or None when none is left to pick; fruits within
        `SKIP_RADIUS` of a point in `skip` (m, where earlier attempts failed) are left; `memory`:
        the truss's fruits as earlier looks saw them (one hidden now is still a candidate);
        `ahead`: the look taken on the way to the bin, if one was."""
        t0 = self._enter("PERCEIVE", att)
        self._why_none = None
        deadline = time.monotonic() + self.cfg.timeouts["PERCEIVE"]
        frame, mask, ripeness = self._look(att, deadline, ahead)
        localizer = self.localizer_factory(frame.intrinsics, frame.cam_to_robot)
        pick = tuple(self.cfg.pick) if ripeness is not None else None
        weak: list[np.ndarray] = []  # m: fruits this look sees too poorly to go for; the next best is taken
        while True:
            result = self._bounded(lambda: localizer.locate_on(
                frame.depth_mm, mask, peduncle, hold_point, ripeness, pick, order=order, tool=tool,
                skip=list(skip) + weak, skip_radius=SKIP_RADIUS, remembered=memory), deadline)
            if isinstance(result, NoTarget) or result.confidence >= self.cfg.min_confidence \
                    or len(weak) >= MAX_WEAK_FITS:
                break
            weak.append(np.asarray(result.tomato_center, float))
        if weak:
            att.phases["weak_fits_passed"] = len(weak)
        seen = result.seen if isinstance(result, NoTarget) else result.details.get("seen", {})
        if seen:
            att.phases["fruits_seen"] = dict(seen)
        self._leave("PERCEIVE", t0, att)
        if isinstance(result, NoTarget) or result.confidence < self.cfg.min_confidence:
            self._why_none = result.reason if isinstance(result, NoTarget) else \
                f"confidence {result.confidence:.2f} below {self.cfg.min_confidence:.2f}"
            if weak:
                self._why_none += f"; {len(weak)} seen with confidence below {self.cfg.min_confidence:.2f}"
            return None
        att.target = {"tomato_center": result.tomato_center.tolist(), "tomato_radius": result.tomato_radius,
                      "branch_point": result.branch_point.tolist(), "confidence": result.confidence,
                      "hanging": result.details.get("hanging")}
        if result.details.get("ripeness"):
            att.target["ripeness"] = result.details["ripeness"]
        if result.details.get("remembered"):
            att.target["remembered"] = True  # hidden now: where an earlier look saw it
        self._perceived_at = frame.stamp
        self._remember_look(frame)
        return result

    def _still_holding(self) -> bool:
        """The branch gripper still holds the peduncle (always True when it is not to hold it)."""
        try:
            self._check_holding()
        except (AttemptFailed, GripperError):
            return False
        return True

    def _recover_tomato_arm(self, path: list[np.ndarray], tomato_arm: str) -> str:
        """After a failed fruit of a held truss: halt, open the tomato gripper only, clear a
        protective stop, and back the tomato arm alone out along its `path` to the bin (the
        branch arm keeps still where it holds). Returns "bin" or "stuck: <why>"."""
        self._halt()
        try:
            self._open_at_plant("tomato")
        except GripperError:
            pass
        t_end = time.monotonic() + self.cfg.recover_pause_s
        while time.monotonic() < t_end:
            self.healthy()
            time.sleep(0.05)
        try:
            self.prepare()  # a protective stop (a contact) is cleared; a fresh servo handshake
            q, _, _ = self._joints()
            still = _half(q, other_arm(tomato_arm))
            back = [_joined(_half(p, tomato_arm), tomato_arm, still) for p in reversed(backout_path(path, q))]
            self._follow(back or [q], "BIN", speed=self.cfg.return_speed)
        except (AttemptFailed, DriverError) as exc:
            log.warning("the tomato arm could not back out alone: %s", exc)
            return f"stuck: {exc}"
        return "bin"

    def _check_holding(self) -> None:
        """The branch gripper still holds the peduncle (when it is to hold it)."""
        if not self.cfg.stabilize:
            return
        st = self.grippers.state("branch").state
        if st != "HOLDING":
            raise AttemptFailed("APPROACH", f"the branch hold is lost (gripper {st})")

    def _pick_and_bin(self, att: Attempt, target: Target, path: list[np.ndarray]) -> None:
        """PICK `target`, RETREAT (the last `retreat_steps` of `path` walked back), then BIN: the
        tomato arm alone back along the rest of its path to the bin, where the fruit is let go."""
        t0 = self._enter("PICK", att)
        self._gripper(lambda: self.grippers.close_on_object("tomato", timeout=2.0))
        self._detach(att, target)
        self._leave("PICK", t0, att)
        arm = att.tomato_arm
        q, _, _ = self._joints()
        still = _half(q, other_arm(arm))  # the branch arm stays where it holds
        # the fruit in hand among the truss: one policy step a cycle (`paced`)
        back = paced([_joined(_half(p, arm), arm, still) for p in reversed(path)], self.builder.task.dq_max)
        t0 = self._enter("RETREAT", att)
        # one walk: the arm does not stop between the retreat and the way to the bin
        sm = self._follow(back[: self.cfg.retreat_steps], "RETREAT", gentle=True, settle=False)
        self._check_fruit_in_hand("RETREAT")
        self._leave("RETREAT", t0, att)
        t0 = self._enter("BIN", att)
        held = self.grippers.state("tomato").width
        look = self._look_watch(arm)
        opened: list[float] = []

        def watch(q: np.ndarray, left: int) -> None:
            if look is not None:
                look(q, left)
            if left == 0 and not opened:  # the last point sent: the fruit drops as the arm comes to rest
                opened.append(time.monotonic())
                self._gripper(lambda: self.grippers.send("tomato", "OPEN"))
        self._walk_back(back[self.cfg.retreat_steps:] or back[-1:], "BIN", arm, watch=watch,
                        gentle=True, smoother=sm, origin=self.kin.tcp(arm, _half(back[0], arm))[:3, 3])
        td = opened[0] if opened else time.monotonic()
        self._open_clear("tomato", held)  # the fruit is in the bin once the jaws are clear of it
        self._drop_s = time.monotonic() - td
        self._leave("BIN", t0, att)

    def _walk_back(self, points: list[np.ndarray], state_name: str, arm: str,
                   watch: Callable[[np.ndarray, int], None] | None = None, gentle: bool = False,
                   smoother: Smoother | None = None, origin: np.ndarray | None = None,
                   speed: float | None = None) -> None:
        """Walk recorded joint `points` back: at the approach's own pace (`gentle`: one policy step a
        cycle, a fruit in hand) while `arm`'s TCP is within `NEAR_PLANT_M` of where it starts, or
        of `origin` (m) when given (where the fruit was picked, before the retreat): among the
        leaves and the truss's other fruits, where a faster walk cuts the recorded path's corners
        and brushes them; then at `speed` (rad/s; default `cfg.return_speed`); `watch`
        as `Harvester._follow` has it, over the whole way (`left` counts the points still to send
        on both parts). One walk: the arms do not stop between the parts; `smoother`: the one a
        walk before this left moving (`Harvester._follow`)."""
        if not points:
            return
        start = self.kin.tcp(arm, _half(points[0], arm))[:3, 3] if origin is None else np.asarray(origin, float)
        near = 0
        while near < len(points) and \
                float(np.linalg.norm(self.kin.tcp(arm, _half(points[near], arm))[:3, 3] - start)) < NEAR_PLANT_M:
            near += 1
        fast = points[max(near - 1, 0):]
        speed = min(self.cfg.return_speed if speed is None else speed, DEFAULT_MODEL.arm.max_joint_speed)
        n_fast = len(thinned(fast, speed, 1.0 / self.cfg.rate_hz))
        sm = self._follow(points[:near], state_name, watch=watch and (lambda q, left: watch(q, left + n_fast)),
                          gentle=gentle, smoother=smoother, settle=False)
        self._follow(fast, state_name, speed=speed, watch=watch, smoother=sm)

    def _look_watch(self, arm: str) -> Callable[[np.ndarray, int], None] | None:
        """The watch of the way to the bin that starts the next fruit's look (`self._ahead`) once
        `arm` no longer hides the truss from the camera and the rest of the way, with the drop,
        takes no longer than the last look did; None when looks are not taken ahead."""
        if not (self.cfg.look_ahead and self._region is not None and len(self._region)
                and self.last_camera is not None):
            return None
        intr, cam_to_robot = self.last_camera
        period = 1.0 / self.cfg.rate_hz

        def watch(q: np.ndarray, left: int) -> None:
            if self._ahead is not None or left * period + self._drop_s > self.look_s:
                return
            if not arm_hides(self.kin, q, arm, self._region, intr, cam_to_robot):
                self._ahead = self._start_look(q)
        return watch

    def _open_clear(self, gripper: str, held: float, width: float | None = None) -> None:
        """Open `gripper` until what it held, `held` (m) wide, is clear of its jaws
        (`JAW_CLEARANCE_M` wider); they go on opening, to `width` (m; None: wide open)."""
        self._gripper(lambda: self.grippers.open(gripper, clear=held + JAW_CLEARANCE_M, width=width))

    def _release_and_home(self, res: TrussHarvest, branch_path: list[np.ndarray]) -> None:
        """The truss is done: RELEASE the peduncle, and the branch arm goes HOME."""
        t0 = time.monotonic()
        self.state = "RELEASE"
        self.on_status("RELEASE")
        # the arm backs out once the jaws are clear of the peduncle; they go on opening on the way,
        # as wide as they came in (wider, among the truss's fruits, the pads would sweep into them)
        self._open_clear("branch", self.grippers.state("branch").width, self.came_in.get("branch"))
        q, _, _ = self._joints()
        tomato_arm = res.fruits[-1].tomato_arm  # the first fruit may have taken tries
        branch_arm = other_arm(tomato_arm)
        here = _half(q, tomato_arm)
        # the approach's pace, less the cycles the branch arm stood still in (waiting for the
        # other arm, the hold): walked one a cycle, it would stand still there again
        back = paced([_joined(_half(p, branch_arm), branch_arm, here) for p in reversed(branch_path)],
                     self.builder.task.dq_max * self.cfg.approach.policy_steps)
        self.state = "HOME"
        self.on_status("HOME")
        self._walk_back(back, "HOME", branch_arm, speed=self.cfg.home_speed)  # nothing in hand
        res.home_s = round(time.monotonic() - t0, 4)
