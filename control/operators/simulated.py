"""A simulated operator: plays the person at the leader arm, using the task's expert.

It watches the policy the way a person would and decides when to step in:
- `paper` rule (the paper's simulation protocol): intervene while |pi_i(s) − pi*(s)| > eps
  and then drive (1 − beta)·pi_i + beta·pi*;
- `gated` rule (HG-DAgger style): take over once the disagreement has stayed above eps for a
  few policy steps, drive the expert's action, release once it has stayed below a smaller
  release threshold.
Either way it takes over a policy that gets nothing done for a while (its patience), and
gives up, ending the episode as a failure, when it is stuck itself.
It drives like a person: its hand pushes the leader (joint torques from a hand impedance
toward the target) through the same bilateral path, sets the trigger, the joystick and
the gantry, and presses take-over / release / save on the handle's input bus.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from control.core.devices import MotorCommand
from control.core.modes import Mode
from control.operators.inputs import Button, InputBus
from control.robot.description import ARM_SIDES, RobotDescription
from control.sim.backend import SimBackend
from control.tasks.base import ActionLayout, Expert, Observation
from control.tasks.motion import GRIPPER_OPEN

# The person's hand-and-arm impedance on the leader, per joint shoulder to wrist: a firm
# grip on the handle (with a relaxed one, 90 N·m/rad at the shoulder, the force feedback
# held the follower a few centimetres short and only 8 of 12 pick demonstrations landed).
HAND_KP = (270.0, 270.0, 180.0, 180.0, 36.0, 36.0, 36.0)
HAND_KD = (8.7, 8.7, 5.2, 5.2, 1.0, 1.0, 1.0)


@dataclass(frozen=True)
class OperatorConfig:
    rule: Literal["gated", "paper"] = "gated"
    epsilon: float = 0.35  # rad: largest arm-joint disagreement tolerated before stepping in
    release_epsilon: float = 0.12  # rad: back on track
    takeover_steps: int = 2  # policy steps above epsilon before taking over (gated)
    release_steps: int = 8  # policy steps below release_epsilon before releasing (gated)
    beta: float = 1.0  # paper rule: the expert's share of the executed action
    hand_kp: tuple[float, ...] = HAND_KP
    hand_kd: tuple[float, ...] = HAND_KD
    takeover: Literal["button", "grab"] = "button"  # how the person signals a take-over
    hand_speed: float = 3.0  # rad/s: a person moves the handle smoothly, not in steps
    # s a person lets the policy drive without a subtask getting done before stepping in
    # (a policy can wander close to the expert's next step and never finish); None: never.
    patience: float | None = 5.0
    # When a person who is driving gives up and ends the episode (kept, as a failure), in a
    # state the expert cannot get out of: a grasp wedged across the fingers (it re-grasps in
    # a loop), a goal out of reach, a bar off the table. Before, the simulated person stood
    # by to the step limit, and those steps went into the dataset as the person's labels.
    # None: never.
    give_up_still: float | None = 3.0  # s their commands stand still, a subtask left
    give_up: float | None = 10.0  # s driving without getting a subtask done (the longest
    # subtask through the leader takes 7 s: transport's lift and drive)
    answer_help: bool = False  # take over when the copilot asks for help


# How far (rad, m, m/s ÷ 10) the person's commands may wander while standing still: the
# expert's jitter against a contact. A hand moving at its 0.3 m/s leaves it in 2-3 steps.
STILL = 0.05


class LeaderHand:
    """A person's hand on the simulated leader's handles: an impedance pulling the leader's
    joints toward a target, which the hand approaches smoothly rather than in steps; with no
    target the hand is off the handles. Used by every simulated person (the expert-driven
    operator, and someone dragging the 3D view's gizmos)."""

    def __init__(self, sim: SimBackend, kp: tuple[float, ...] = HAND_KP,
                 kd: tuple[float, ...] = HAND_KD, speed: float = 3.0) -> None:
        if sim.leader is None or sim.hand is None:
            raise ValueError("a hand needs a simulated leader")
        self.sim = sim
        self.device = sim.hand
        self.joint_names = sim.leader.joint_names
        self._kp = np.tile(kp, len(ARM_SIDES))
        self._kd = np.tile(kd, len(ARM_SIDES))
        self.speed = speed
        limits = sim.leader_robot.joint_limits() if sim.leader_robot else {}
        self._lower = np.array([limits[n].lower for n in self.joint_names])
        self._upper = np.array([limits[n].upper for n in self.joint_names])
        self.target: np.ndarray | None = None  # leader joint target while holding on
        self._at: np.ndarray | None = None  # where the hand is heading right now
        self._t: float | None = None  # simulated time of the last push

    def hold(self, joints: np.ndarray) -> None:
        # Nobody pushes an arm through its mechanical stops.
        self.target = np.clip(joints, self._lower, self._upper)

    def let_go(self) -> None:
        self.target = None

    def apply(self) -> None:
        """Every physics step, or every joint cycle where physics runs on its own thread
        (the CAN emulators' coupling): the hand's push on the leader (nothing when off)."""
        t = self.sim.time
        dt = self.sim.timestep if self._t is None or t <= self._t else t - self._t
        self._t = t
        if self.target is None:
            self.device.write(MotorCommand.torques(np.zeros(len(self._kp))))
            self._at = None
            return
        if self._at is None:
            self._at = self.device.read().position
        step = self.speed * dt
        self._at = self._at + np.clip(self.target - self._at, -step, step)
        self.device.write(MotorCommand.pd(self._at, self._kp, self._kd))


def disagreement(layout: ActionLayout, robot: RobotDescription, a: np.ndarray,
                 b: np.ndarray) -> float:
    """|pi_i(s) − pi*(s)|: the largest arm-joint difference between two actions (rad)."""
    idx = [layout.index(n) for s in ARM_SIDES for n in robot.arm_joint_names(s)]
    return float(np.max(np.abs(a[idx] - b[idx])))


class SimulatedOperator:
    def __init__(self, expert: Expert, robot: RobotDescription, bus: InputBus, sim: SimBackend,
                 config: OperatorConfig | None = None, teleop_only: bool = False) -> None:
        """``teleop_only``: no policy — the operator demonstrates the whole episode."""
        if sim.leader is None or sim.hand is None:
            raise ValueError("the simulated operator needs a simulated leader")
        self.expert = expert
        self.robot = robot
        self.bus = bus
        self.sim = sim
        self.config = c = config or OperatorConfig()
        self.teleop_only = teleop_only
        self.layout = ActionLayout.for_robot(robot)
        self.hand = LeaderHand(sim, c.hand_kp, c.hand_kd, c.hand_speed)
        self._arm = np.array([self.layout.index(n) for n in self.hand.joint_names])
        self._grip = [self.layout.index(robot.gripper_joint_name(s)) for s in ARM_SIDES]
        self._torso = self.layout.index("torso_lift")
        self._open = GRIPPER_OPEN
        self.driving = teleop_only
        self._above = 0
        self._below = 0
        self._unheld = 0  # observations in TELEOP while the hand was off the handle
        self.interventions = 0
        self.stalls = 0  # take-overs because the policy made no progress
        self.answered = 0  # take-overs because the copilot asked for help
        self.last_disagreement = float("nan")
        self._progress = 0
        self._waiting_since: float | None = None  # the policy has had control since
        self._rescuing = False  # took over a stalled policy: drives to the next subtask
        self.gave_up = False  # ended the episode, stuck
        self._still_at: np.ndarray | None = None  # the commands standing still since...
        self._still_since: float | None = None  # ...this time
        self._working_since: float | None = None  # driving with nothing done since
        self._recovering = False  # in a take-over, not yet back where demonstrations go

    def observe(self, obs: Observation, proposal: np.ndarray | None, mode: Mode,
                progress: tuple[bool, ...] = (), help_requested: bool = False) -> None:
        """At the policy rate: what the person sees (the observation, the policy's proposal,
        the subtasks done so far), and what they decide."""
        expert = self.expert.act(obs)
        c = self.config
        done = sum(progress)
        if self.teleop_only:
            self._drive(expert, obs.time, done > self._progress)
            self._progress = done
            return
        advanced = done > self._progress
        if advanced:
            self._rescuing = False  # the stuck part is done: the usual rules from here
        if mode is not Mode.POLICY or advanced or self._waiting_since is None:
            self._waiting_since = obs.time  # it just got control, or just got something done
        self._progress = done
        stalled = (c.patience is not None and mode is Mode.POLICY and not self.driving
                   and obs.time - self._waiting_since > c.patience)
        if c.answer_help and help_requested and mode is Mode.POLICY and not self.driving:
            self.answered += 1
            self._take_over()
        if proposal is None:
            # Nothing proposed yet (the first chunk is on its way): a person waits to see
            # what the robot does; a chunk that is late or refused shows up as an alert.
            gap = float("nan")
        elif not np.all(np.isfinite(proposal)):
            gap = float("inf") if mode is Mode.POLICY else 0.0
        else:
            gap = disagreement(self.layout, self.robot, proposal, expert)
        self.last_disagreement = gap
        # The robot can go over to the person without their button: the controller feels a
        # grab on the leader (a jerky policy's leader lagging behind it reads as one). The
        # person's hand is on the handle then, so they drive: nobody driving would record
        # a standing leader as their labels up to the step limit. Not the observation
        # right after their own release, which the mode follows a cycle later.
        self._unheld = self._unheld + 1 if mode is Mode.TELEOP and not self.driving else 0
        if self._unheld > c.takeover_steps:
            self._take_over(press=False)
        if c.rule == "paper":
            wants = gap > c.epsilon if not np.isnan(gap) else self.driving  # no news: as is
            if stalled and not self.driving:
                self._take_over(stalled=True)
            wants = wants or self._rescuing
            if wants and not self.driving:
                self._take_over()
            elif not wants and self.driving:
                self._release()
            if self.driving:
                blend = expert if proposal is None or not np.all(np.isfinite(proposal)) else (
                    (1 - c.beta) * proposal + c.beta * expert)
                self._drive(blend, obs.time, advanced)
                self._mark_recovered()
            return
        if not self.driving:
            self._above = self._above + 1 if gap > c.epsilon else 0
            if self._above >= c.takeover_steps or stalled:
                self._take_over(stalled=self._above < c.takeover_steps)
        elif not self._rescuing:
            self._below = self._below + 1 if gap < c.release_epsilon else 0
            if self._below >= c.release_steps:
                self._release()
        if self.driving:
            self._drive(expert, obs.time, advanced)
            self._mark_recovered()

    def _mark_recovered(self) -> None:
        """Press the handle's correction button once the expert, driving since a take-over,
        is back where its demonstrations go (`Expert.on_path`)."""
        if self.driving and self._recovering and self.expert.on_path:
            self._recovering = False
            self.bus.press(Button.MARK_CORRECTION, "simulated")

    def _take_over(self, stalled: bool = False, press: bool = True) -> None:
        if stalled:
            self.stalls += 1
            self._rescuing = True
        self.driving = True
        self._recovering = True
        self.interventions += 1
        self._above = self._below = self._unheld = 0
        self._still_at = self._still_since = self._working_since = None
        if press and self.config.takeover == "button":
            self.bus.press(Button.TAKE_OVER, "simulated")

    @property
    def target(self) -> np.ndarray | None:
        """The leader joints the hand is driving toward (None: hands off)."""
        return self.hand.target

    def _release(self) -> None:
        self.driving = False
        self.hand.let_go()
        self._above = self._below = 0
        self.bus.press(Button.RELEASE, "simulated")

    def _drive(self, action: np.ndarray, now: float, advanced: bool) -> None:
        self._check_stuck(action, now, advanced)
        self.hand.hold(action[self._arm])
        trigger = 1.0 - np.clip(action[self._grip] / self._open, 0.0, 1.0)
        self.bus.set_axes(gripper=trigger, base=self.layout.base(action),
                          torso=float(action[self._torso]))

    def _check_stuck(self, action: np.ndarray, now: float, advanced: bool) -> None:
        """Ends the episode when the person is stuck (``give_up_still``, ``give_up``)."""
        c = self.config
        if self.gave_up:
            return
        if advanced or self._working_since is None:
            self._working_since = now
        commands = np.concatenate([action[self._arm], action[self._grip],
                                   [action[self._torso]], 10.0 * self.layout.base(action)])
        # Standing still: every command within STILL of where it stood when it stopped (the
        # base's velocity scaled so that 5 mm/s counts as moving).
        if (advanced or self._still_at is None
                or np.max(np.abs(commands - self._still_at)) > STILL):
            self._still_at, self._still_since = commands, now
        assert self._still_since is not None
        stuck = ((c.give_up_still is not None and now - self._still_since > c.give_up_still)
                 or (c.give_up is not None and now - self._working_since > c.give_up))
        if stuck:
            self.gave_up = True
            self.bus.press(Button.SAVE, "simulated")

    def apply(self) -> None:
        """Every physics step: the hand's push on the leader (nothing when hands are off)."""
        self.hand.apply()
