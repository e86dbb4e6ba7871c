"""One cycle of the joint loop: read, check, decide who drives, command, record.

`ControlCore` owns no thread and no clock: the loop runtime calls `cycle(now)` at the joint
rate. It is the same on simulation and hardware — it sees only the device interface, the
input bus, an optional policy runner, and callables for task object state and camera frames.
Its parts: the devices read with their checks and damped in SAFE (`guarded`), the leader's
alignment and grab watch (`leader`), what each mode asks for and its shaping (`command`),
what the operator is told about the policy (`policy_watch`), and the work at the policy
rate, observing and recording (`policy_rate`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.core import bilateral, command
from control.core.devices import BaseDevice, JointDevice, JointState, MotorCommand
from control.core.guarded import GuardedDevices, Readings
from control.core.labels import StepLabels
from control.core.leader import LeaderArm
from control.core.modes import Event, Mode, ModeMachine, Transition
from control.core.policy_rate import ObjectsFn, PolicyRate
from control.core.policy_watch import PolicyWatch
from control.core.safety import Fault, GrabConfig, SafetyConfig, alignment_error, limits_for
from control.core.segments import RetreatRule
from control.core.timing import Timing
from control.operators.inputs import Button, InputBus
from control.policy.runner import PolicyRunner
from control.robot.description import ARM_SIDES, RobotDescription
from control.robot.dynamics import RobotModel
from control.tasks.base import ActionLayout
from control.tasks.motion import GRIPPER_OPEN

# Leader gains while it tracks the follower in POLICY mode: stiffer than the TELEOP
# feedback (alpha·kp), so the two arms stay within milliradians and a take-over starts
# aligned; the momentum observer still reads a hand on the handle at once.
POLICY_LEADER_KP = (100.0, 100.0, 60.0, 60.0, 15.0, 15.0, 15.0)
POLICY_LEADER_KD = (2.0, 2.0, 1.2, 1.2, 0.3, 0.3, 0.3)


@dataclass(frozen=True)
class ControllerConfig:
    # The joint loop's and the policy's periods (the session's one clock: control.core.timing).
    timing: Timing = field(default_factory=Timing)
    gains: bilateral.FollowerGains = field(default_factory=bilateral.FollowerGains)
    alpha: float = 0.15  # force feedback in TELEOP (paper eq. 1): light to move, still felt
    beta: float = 0.15
    inertia_compensation: float = 0.0  # fraction of the leader's inertia cancelled in TELEOP
    policy_leader_kp: tuple[float, ...] = POLICY_LEADER_KP
    policy_leader_kd: tuple[float, ...] = POLICY_LEADER_KD
    handover_blend: float = 0.10  # s over which the follower's target moves to its new source
    policy_max_speed: float = 2.0  # rad/s cap on the arm targets a policy may ask for
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    grab: GrabConfig = field(default_factory=GrabConfig)
    grab_takes_over: bool = True  # a detected grab switches POLICY → TELEOP by itself
    # The copilot asks for help: while the policy drives and its doubt about the chunk it
    # runs exceeds this (rad, `learning.doubt.calibrate`), a "help" alert goes to the
    # operator, once per spell. None: never asks.
    help_threshold: float | None = None
    # Ends a take-over's recovery when nobody marks it (control.core.segments); None: only
    # a mark does (an operator who always marks, as the simulated one).
    retreat: RetreatRule | None = field(default_factory=RetreatRule)


@dataclass(frozen=True)
class Alert:
    t: float
    # "safe" | "policy_fallback" | "take_over" | "release" | "refused" | "help" | "correction"
    kind: str
    message: str


# Presses that are a mode event, and what the operator is told when it changes the mode
# (an e-stop is reported even in SAFE: the press was seen).
_PRESSES = {
    Button.ESTOP: (Event.ESTOP, "safe", "e-stop"),
    Button.TAKE_OVER: (Event.TAKE_OVER, "take_over", "operator took over (button)"),
    Button.RELEASE: (Event.RELEASE, "release", "control handed back to the policy"),
    Button.STOP: (Event.STOP, "", ""),
}


class ControlCore:
    def __init__(self, robot: RobotDescription, leader_robot: RobotDescription,
                 follower: JointDevice, leader: JointDevice, base: BaseDevice, bus: InputBus,
                 runner: PolicyRunner | None = None, objects: ObjectsFn | None = None,
                 config: ControllerConfig | None = None) -> None:
        self.config = c = config or ControllerConfig()
        self.robot, self.leader_robot = robot, leader_robot
        self.bus, self.runner = bus, runner
        self.layout = ActionLayout.for_robot(robot)
        if tuple(follower.joint_names) != self.layout.joint_names:
            raise ValueError("follower device joints differ from the action layout")
        self.arm_names = tuple(n for s in ARM_SIDES for n in robot.arm_joint_names(s))
        if tuple(leader.joint_names) != self.arm_names:
            raise ValueError("leader device joints must be the follower's arm joints")
        names = self.layout.joint_names
        self._arm = np.array([names.index(n) for n in self.arm_names])
        self._grip = np.array([names.index(robot.gripper_joint_name(s)) for s in ARM_SIDES])
        self._joints = command.Joints(self._arm, self._grip, names.index("torso_lift"))
        self.follower_model = RobotModel(robot, names)
        self.follower_limits = limits_for(names, robot.joint_limits())
        self._rated_velocity = self.follower_limits.velocity.copy()
        self.follower_limits.velocity[self._grip] *= (c.safety.gripper_velocity_factor
                                                      / c.safety.velocity_factor)
        self._kp, self._kd = c.gains.per_joint(names, [j.suffix for j in robot.arm.joints])
        self.gains = bilateral.BilateralGains(self._kp[self._arm], self._kd[self._arm],
                                              c.alpha, c.beta, c.inertia_compensation)
        self.leader_arm = LeaderArm(leader_robot, self.arm_names,
                                    np.tile(c.policy_leader_kp, len(ARM_SIDES)),
                                    np.tile(c.policy_leader_kd, len(ARM_SIDES)), c.grab,
                                    c.safety.align_speed * c.timing.joint_period)
        safe_kd = np.full(len(names), c.safety.safe_kd_arm)
        safe_kd[self._grip] = c.safety.safe_kd_gripper
        safe_kd[self._joints.torso] = c.gains.torso_kd
        self.devices = GuardedDevices(
            follower, leader, base, (self.follower_limits, self.leader_arm.limits),
            (self.follower_model, self.leader_arm.model),
            (safe_kd, np.full(len(self.arm_names), c.safety.safe_kd_arm)),
            c.timing.joint_period, c.safety)
        self.modes = ModeMachine()
        self.modes.policy_deployed = runner is not None
        self.policy_watch = PolicyWatch(c.help_threshold)
        self.policy_rate = PolicyRate(c.timing.policy_period, self.layout.size, objects or dict,
                                      self.policy_watch, self.alert)
        self.alerts: list[Alert] = []
        self.faults: list[Fault] = []
        self._faults_in_safe: set[Fault] = set()
        self.transitions: list[tuple[float, Transition]] = []
        self.buttons: list[tuple[float, Button]] = []  # episode buttons for the session
        self.accepts_start = True  # False: START is ignored (the robot held between episodes)
        self.last_leader: JointState | None = None  # the leader's latest reading
        self.target = command.FollowerTarget(self.follower_limits.lower,
                                             self.follower_limits.upper, c.handover_blend)
        self._had_proposal = False
        self.labels = StepLabels(self.follower_model, robot, c.retreat)
        self.last_action = np.zeros(self.layout.size)

    # -- public controls ------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        return self.modes.mode

    def set_feedback(self, alpha: float, beta: float) -> None:
        """Change the force the operator feels, live (paper: alpha, beta at run time)."""
        self.gains = self.gains.with_feedback(alpha, beta)

    def alert(self, t: float, kind: str, message: str) -> None:
        self.alerts.append(Alert(t, kind, message))

    def fault(self, now: float, fault: Fault) -> None:
        """A fault found outside the loop (the server link gone): SAFE, as from a device."""
        self._fault(now, fault)

    # -- the cycle ----------------------------------------------------------------------------
    def cycle(self, now: float) -> None:
        states = self._read(now)
        if states is None:
            # The buttons still count while a device cannot be read: an e-stop, the save or
            # discard that ends the episode, the reset once the cause is gone.
            for event in self.bus.drain():
                self._button(now, event.button, None, None)
            self.devices.write_safe()
            self._stopped()
            return
        f, lead, b = states
        for event in self.bus.drain():
            self._button(now, event.button, f, lead)
        a_leader = self.leader_arm.acceleration.update(lead.velocity, now)
        if self.mode is Mode.POLICY and not self.leader_arm.aligning:
            self._detect_grab(now, lead)
        proposal = self.runner.proposal(now) if self.runner is not None else None
        if self.runner is not None:
            message = self.policy_watch.fallback(self.mode is Mode.POLICY, self.runner.status,
                                                 self.runner.last_error)
            if message is not None:
                self.alert(now, "policy_fallback", message)
        if self.mode is not Mode.SAFE:
            try:
                self._command(now, f, lead, proposal, a_leader)
            except Exception as exc:  # a failed write is a device fault: the loop goes on
                self._fault(now, Fault("device", "bus", f"write failed: {exc!r}"))
        if self.mode is Mode.SAFE:
            self.devices.write_safe(f, lead)
            self._stopped()
        if self.policy_rate.due(now):
            try:
                label, retreated = self.labels.label(now, self.modes.source,
                                                     self.target.blend_weight, f.position)
                if retreated:
                    self.alert(now, "correction",
                               "recovery over: its retreat ended (or never began)")
                self.policy_rate.tick(now, (f, lead, b), proposal, self.runner, self.mode,
                                      label, self.last_action)
            except Exception as exc:  # recorder or operator trouble never stops the motors
                self.alert(now, "error", f"observation/recording failed: {exc!r}")

    def _read(self, now: float) -> Readings | None:
        readings = self.devices.read()
        if isinstance(readings, Fault):
            self._fault(now, readings)
            return None
        for fault in self.devices.check(now, readings):
            self._fault(now, fault)
        self.last_leader = readings[1]
        return readings

    def _fault(self, now: float, fault: Fault) -> None:
        if self.mode is Mode.SAFE and fault in self._faults_in_safe:
            return  # a standing fault, already reported: no growth at 500 Hz
        self._faults_in_safe.add(fault)
        self.faults.append(fault)
        if self.mode is not Mode.SAFE:
            self._transition(now, Event.FAULT)
            self.alert(now, "safe", str(fault))

    def _transition(self, now: float, event: Event) -> Transition:
        tr = self.modes.handle(event)
        self.transitions.append((now, tr))
        if not tr.accepted:
            self.alert(now, "refused", f"{event.value}: {tr.reason}")
        elif tr.changed:
            if tr.before is Mode.SAFE:
                self._faults_in_safe.clear()
            self.target.start_blend(now)
            self.labels.changed(tr)
            self.leader_arm.reset_contact()
            self.target.let_go()
            if tr.after is Mode.POLICY and self.runner is not None:
                self.runner.reset()  # the next chunk must start from the current state
                self.policy_rate.next_at = now  # and is asked for in this very cycle
        return tr

    def _button(self, now: float, button: Button, f: JointState | None,
                lead: JointState | None) -> None:
        """One press; ``f`` and ``lead`` are None in a cycle whose readings failed."""
        if button in _PRESSES:
            event, kind, message = _PRESSES[button]
            if (self._transition(now, event).changed or button is Button.ESTOP) and kind:
                self.alert(now, kind, message)
        elif button is Button.MARK_CORRECTION:
            self.alert(now, *self.labels.mark())
        elif button is Button.START and self.accepts_start:
            if f is None or lead is None:
                self.alert(now, "refused", "start: the robot cannot be read")
            else:
                self.start(now, f, lead)
        elif button is Button.RESET and self.mode is Mode.SAFE:
            self.devices.clear_faults()
            self._transition(now, Event.RESET)
            return  # it left SAFE; the scene was not reset, and the episode goes on
        if button in (Button.SAVE, Button.DISCARD, Button.RESET):
            self.buttons.append((now, button))

    def start(self, now: float, f: JointState, lead: JointState) -> bool:
        """Safe start: refuse when the leader is far from the follower; otherwise ramp the
        leader into alignment (in the mode's own command) and start."""
        err = alignment_error(lead.position, f.position[self._arm])
        if err > self.config.safety.max_alignment_error:
            self.alert(now, "refused", f"leader and follower {err:.2f} rad apart: align first")
            return False
        event = Event.START_POLICY if self.runner is not None else Event.START_TELEOP
        tr = self._transition(now, event)
        if tr.accepted and tr.changed:
            self.leader_arm.begin_alignment(lead, f.position[self._arm])
        return tr.accepted

    def _detect_grab(self, now: float, lead: JointState) -> None:
        if (self.leader_arm.grabbed(now, lead) and self.config.grab_takes_over
                and self._transition(now, Event.TAKE_OVER).changed):
            self.alert(now, "take_over", "operator grabbed the leader")

    # -- commands -------------------------------------------------------------------------
    def _command(self, now: float, f: JointState, lead: JointState, proposal: np.ndarray | None,
                 a_leader: np.ndarray) -> None:
        c = self.config
        wanted = self._wanted(now, f, lead, proposal, a_leader)
        if self.mode is not Mode.POLICY:
            self._had_proposal = False
        # Never ask a joint to move faster than its motor is rated for (a trigger pulled all
        # the way); a policy's targets, slower still (a jumpy policy must not whip the arm).
        speed = self._rated_velocity
        if self.mode is Mode.POLICY:
            speed = speed.copy()
            speed[self._arm] = np.minimum(speed[self._arm], c.policy_max_speed)
        target, velocity = self.target.shape(now, wanted, f.position,
                                             speed * c.timing.joint_period)
        g_f = self.follower_model.gravity(f.position)
        d = self.devices
        d.follower.write(bilateral.tracking_command(target, velocity, self._kp, self._kd, g_f))
        d.leader.write(wanted.leader)
        d.base.write(*wanted.base)
        self.last_action = np.concatenate([target, wanted.base])

    def _wanted(self, now: float, f: JointState, lead: JointState,
                proposal: np.ndarray | None, a_leader: np.ndarray) -> command.Wanted:
        """What the mode asks of the follower, the leader and the base this cycle."""
        leader_model = self.leader_arm.model
        g_l = leader_model.gravity(lead.position)
        mode = self.mode
        if self.leader_arm.aligning and mode in (Mode.TELEOP, Mode.POLICY):
            return command.hold(self.target.held(f.position),
                                self.leader_arm.align(lead, f.position[self._arm], g_l))
        if mode is Mode.TELEOP:
            axes = self.bus.axes()
            inertia = None
            if self.gains.inertia_compensation > 0:
                inertia = bilateral.inertia_torque(leader_model.mass_matrix(lead.position),
                                                   a_leader, self.gains.inertia_compensation)
            leader = bilateral.leader_command(self._joints.arms_of(f), g_l, self.gains, inertia)
            return command.teleop(self.target.held(f.position), lead, self._joints,
                                  gripper=axes.gripper, torso=axes.torso, base=axes.base,
                                  open_width=GRIPPER_OPEN, leader=leader)
        if mode is Mode.POLICY:
            leader = command.leader_tracking(f, self._joints, self.leader_arm.kp,
                                             self.leader_arm.kd, g_l)
            had, self._had_proposal = self._had_proposal, proposal is not None
            if proposal is None:
                return command.hold(self.target.held(f.position), leader)
            if not had:
                self.target.start_blend(now)  # resuming after a hold: no step
                self.labels.resumed()
            self.target.let_go()
            return command.policy(proposal, self.layout.joints(proposal),
                                  self.layout.base(proposal), leader)
        # IDLE: the follower holds, the leader floats under gravity compensation
        return command.hold(self.target.held(f.position), MotorCommand.torques(g_l))

    @property
    def last_target(self) -> np.ndarray | None:
        """The follower's last commanded target (joint order), None before the first."""
        return None if self.target.last is None else self.target.last.copy()

    def hold_at(self, target: np.ndarray) -> None:
        """Hold still at ``target`` rather than where the follower reads (a core taking over
        from another: its last command)."""
        self.target.hold_at(target)

    def _stopped(self) -> None:
        """SAFE: nothing commanded any more, and a restart begins from the readings."""
        self.last_action = np.full(self.layout.size, np.nan)
        self.target.clear()
