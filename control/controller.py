"""One cycle of the joint loop: read, check, decide who drives, command, record.

`ControlCore` owns no thread and no clock: the loop runtime calls `cycle(now)` at the joint
rate. It is the same on simulation and hardware — it sees only the device interface, the
input bus, an optional policy runner, and callables for task object state and camera frames.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from control import bilateral, command
from control.devices import BaseDevice, BaseState, JointDevice, JointState, MotorCommand
from control.inputs import Button, InputBus
from control.modes import Event, Mode, ModeMachine, Source, Transition
from control.policy import PolicyRunner, ProposalStatus
from control.robot.description import ARM_SIDES, RobotDescription
from control.robot.dynamics import RobotModel
from control.safety import (
    Fault,
    GrabConfig,
    GrabDetector,
    MomentumObserver,
    SafetyConfig,
    Watchdog,
    alignment_error,
    check_limits,
    limits_for,
    ramp_toward,
)
from control.tasks.base import ActionLayout, Observation
from control.tasks.motion import GRIPPER_OPEN
from control.timing import Timing

# Leader gains while it tracks the follower in POLICY mode: stiffer than the TELEOP
# feedback (alpha·kp), so the two arms stay within milliradians and a take-over starts
# aligned; the momentum observer still reads a hand on the handle at once.
POLICY_LEADER_KP = (100.0, 100.0, 60.0, 60.0, 15.0, 15.0, 15.0)
POLICY_LEADER_KD = (2.0, 2.0, 1.2, 1.2, 0.3, 0.3, 0.3)


@dataclass(frozen=True)
class ControllerConfig:
    # The joint loop's and the policy's periods (the session's one clock: control.timing).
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


@dataclass(frozen=True)
class Alert:
    t: float
    kind: str  # "safe" | "policy_fallback" | "take_over" | "release" | "refused" | "help"
    message: str


@dataclass
class StepRecord:
    """What one recorded step holds (DESIGN §9); `fields()` is the recorder's row."""

    t: float
    observation: Observation
    follower: JointState
    leader: JointState
    action: np.ndarray  # what the follower was commanded (ActionLayout)
    proposal: np.ndarray  # what the policy proposed (NaN when it had nothing)
    source: Source
    mode: Mode
    doubt: float = float("nan")  # the policy's doubt about the chunk it ran (NaN: none)


ObjectsFn = Callable[[], dict[str, np.ndarray]]


class ControlCore:
    def __init__(self, robot: RobotDescription, leader_robot: RobotDescription,
                 follower: JointDevice, leader: JointDevice, base: BaseDevice, bus: InputBus,
                 runner: PolicyRunner | None = None, objects: ObjectsFn | None = None,
                 config: ControllerConfig | None = None) -> None:
        self.config = c = config or ControllerConfig()
        self.robot, self.leader_robot = robot, leader_robot
        self.follower, self.leader, self.base = follower, leader, base
        self.bus, self.runner = bus, runner
        self._objects = objects or dict
        self.layout = ActionLayout.for_robot(robot)
        if tuple(follower.joint_names) != self.layout.joint_names:
            raise ValueError("follower device joints differ from the action layout")
        self.arm_names = tuple(n for s in ARM_SIDES for n in robot.arm_joint_names(s))
        if tuple(leader.joint_names) != self.arm_names:
            raise ValueError("leader device joints must be the follower's arm joints")
        names = self.layout.joint_names
        self._arm = np.array([names.index(n) for n in self.arm_names])
        self._grip = np.array([names.index(robot.gripper_joint_name(s)) for s in ARM_SIDES])
        self._torso = names.index("torso_lift")
        self._joints = command.Joints(self._arm, self._grip, self._torso)
        self.follower_model = RobotModel(robot, names)
        self.leader_model = RobotModel(leader_robot, self.arm_names)
        self.follower_limits = limits_for(names, robot.joint_limits())
        self._rated_velocity = self.follower_limits.velocity.copy()
        self.follower_limits.velocity[self._grip] *= (c.safety.gripper_velocity_factor
                                                      / c.safety.velocity_factor)
        self.leader_limits = limits_for(self.arm_names, leader_robot.joint_limits())
        n_arms = len(ARM_SIDES)
        self._kp, self._kd = c.gains.per_joint(names, [j.suffix for j in robot.arm.joints])
        self.gains = bilateral.BilateralGains(self._kp[self._arm], self._kd[self._arm],
                                              c.alpha, c.beta, c.inertia_compensation)
        self._leader_kp = np.tile(c.policy_leader_kp, n_arms)
        self._leader_kd = np.tile(c.policy_leader_kd, n_arms)
        self._open = GRIPPER_OPEN  # trigger released: the opening experts and policies use
        self.modes = ModeMachine()
        self.modes.policy_deployed = runner is not None
        self.grab = GrabDetector(c.grab)
        self._accel_leader = bilateral.AccelerationEstimate(len(self.arm_names))
        self.observer = MomentumObserver(len(self.arm_names), c.grab.observer_gain,
                                         self.leader_model.damping())
        self._watchdogs = {name: Watchdog(name, c.timing.joint_period, c.safety)
                           for name in ("follower", "leader")}
        self._watchdogs["base"] = Watchdog("base", c.timing.joint_period, c.safety,
                                           c.safety.base_watchdog)
        self._fresh: dict[str, bool] = {}
        self.alerts: list[Alert] = []
        self.faults: list[Fault] = []
        self._faults_in_safe: set[Fault] = set()
        self.transitions: list[tuple[float, Transition]] = []
        self.help_requested = False  # a help request stands (the doubt is above threshold)
        self.help_requests: list[float] = []  # when each request started
        self.buttons: list[tuple[float, Button]] = []  # episode buttons for the session
        self.accepts_start = True  # False: START is ignored (the robot held between episodes)
        self.last_leader: JointState | None = None  # the leader's latest reading
        self._hold: np.ndarray | None = None  # follower target while holding still
        self._last_target: np.ndarray | None = None
        self._blend: command.Blend | None = None  # a hand-over in progress
        self._aligning = False  # safe start: the leader ramps onto the follower first
        self._leader_setpoint: np.ndarray | None = None
        self._had_proposal = False
        self._next_obs = 0.0
        self._fallback_reported = ""
        self.last_action = np.zeros(self.layout.size)
        self.last_proposal = np.full(self.layout.size, np.nan)
        self.on_step: Callable[[StepRecord], None] | None = None
        # Called at the policy rate with the observation and the policy's current proposal.
        self.on_observation: Callable[[Observation, np.ndarray | None], None] | None = None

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
            self._command_safe()
            return
        f, lead, b = states
        for fault in (check_limits("follower", f, self.follower_limits, self.config.safety)
                      + check_limits("leader", lead, self.leader_limits, self.config.safety)):
            self._fault(now, fault)
        for event in self.bus.drain():
            self._button(now, event.button, f, lead)
        a_leader = self._accel_leader.update(lead.velocity, now)
        if self.mode is Mode.POLICY and not self._aligning:
            self._detect_grab(now, lead)
        proposal = self.runner.proposal(now) if self.runner is not None else None
        self._report_policy(now, proposal)
        if self.mode is not Mode.SAFE:
            try:
                self._command(now, f, lead, proposal, a_leader)
            except Exception as exc:  # a failed write is a device fault: the loop goes on
                self._fault(now, Fault("device", "bus", f"write failed: {exc!r}"))
        if self.mode is Mode.SAFE:
            self._command_safe(f, lead)
        if now + 1e-9 >= self._next_obs:
            self._next_obs = max(self._next_obs + self.config.timing.policy_period, now)
            try:
                self._observe(now, f, lead, b, proposal)
            except Exception as exc:  # recorder or operator trouble never stops the motors
                self.alert(now, "error", f"observation/recording failed: {exc!r}")

    def _read(self, now: float) -> tuple[JointState, JointState, BaseState] | None:
        try:
            f = self.follower.read()
            lead = self.leader.read()
            b = self.base.read()
        except Exception as exc:  # a bus error is a fault, not a crash of the loop
            self._fault(now, Fault("device", "bus", f"{type(exc).__name__}: {exc}"))
            return None
        for name, stamp, position in (("follower", f.stamp, f.position),
                                      ("leader", lead.stamp, lead.position),
                                      ("base", b.stamp, b.pose)):
            fault = self._watchdogs[name].check(stamp, now)
            self._fresh[name] = fault is None and bool(np.all(np.isfinite(position)))
            if fault is not None:
                self._fault(now, fault)
        # What the devices report of themselves: a motor's error code (over-temperature, an
        # encoder), the base's e-stop or error bits. Simulated devices report none.
        for device in (self.follower, self.leader, self.base):
            for fault in device.faults():
                self._fault(now, fault)
        self.last_leader = lead
        return f, lead, b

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
            self._start_blend(now)
            self.grab.reset()
            self.observer.reset()
            self._hold = None
            if tr.after is Mode.POLICY and self.runner is not None:
                self.runner.reset()  # the next chunk must start from the current state
                self._next_obs = now  # and is asked for in this very cycle
        return tr

    def _start_blend(self, now: float) -> None:
        """The follower's target moves from where it was to the new source's over
        `handover_blend` (mode switch, or a policy resuming after a hold)."""
        self._blend = (None if self._last_target is None
                       else command.Blend(self._last_target, now, self.config.handover_blend))

    def _button(self, now: float, button: Button, f: JointState | None,
                lead: JointState | None) -> None:
        """One press; ``f`` and ``lead`` are None in a cycle whose readings failed."""
        if button is Button.ESTOP:
            self._transition(now, Event.ESTOP)
            self.alert(now, "safe", "e-stop")
        elif button is Button.TAKE_OVER:
            if self._transition(now, Event.TAKE_OVER).changed:
                self.alert(now, "take_over", "operator took over (button)")
        elif button is Button.RELEASE:
            if self._transition(now, Event.RELEASE).changed:
                self.alert(now, "release", "control handed back to the policy")
        elif button is Button.START and self.accepts_start:
            if f is None or lead is None:
                self.alert(now, "refused", "start: the robot cannot be read")
            else:
                self.start(now, f, lead)
        elif button is Button.STOP:
            self._transition(now, Event.STOP)
        elif button is Button.RESET and self.mode is Mode.SAFE:
            # A device that latched its fault (the base after a feedback timeout) is given
            # another chance: if the cause is still there, its next reading faults again.
            for device in (self.follower, self.leader, self.base):
                device.clear_fault()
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
        if tr.accepted and tr.changed and err > 0.02:
            self._aligning = True
            self._leader_setpoint = lead.position.copy()
        return tr.accepted

    def _detect_grab(self, now: float, lead: JointState) -> None:
        m = self.leader_model
        q, v = lead.position, lead.velocity
        external = self.observer.update(now, m.mass_matrix(q), m.coriolis_matrix(q, v),
                                        m.gravity(q), v, lead.torque)
        grabbed = self.grab.update(external, now)
        if (grabbed and self.config.grab_takes_over
                and self._transition(now, Event.TAKE_OVER).changed):
            self.alert(now, "take_over", "operator grabbed the leader")

    def _report_policy(self, now: float, proposal: np.ndarray | None) -> None:
        if self.runner is None:
            return
        status = self.runner.status
        if self.mode is Mode.POLICY and status in (ProposalStatus.LATE, ProposalStatus.INVALID):
            if self._fallback_reported != status:
                detail = self.runner.last_error if status == ProposalStatus.INVALID else (
                    "no fresh action chunk")
                self.alert(now, "policy_fallback", f"holding position: policy {status}: "
                                                   f"{detail}")
            self._fallback_reported = status
        elif status == ProposalStatus.OK:
            self._fallback_reported = ""

    # -- commands -------------------------------------------------------------------------
    def _command(self, now: float, f: JointState, lead: JointState, proposal: np.ndarray | None,
                 a_leader: np.ndarray) -> None:
        c = self.config
        wanted = self._wanted(now, f, lead, proposal, a_leader)
        if self.mode is not Mode.POLICY:
            self._had_proposal = False
        if self._last_target is None:
            self._last_target = f.position.copy()
        # Never ask a joint to move faster than its motor is rated for (a trigger pulled all
        # the way); a policy's targets, slower still (a jumpy policy must not whip the arm).
        speed = self._rated_velocity
        if self.mode is Mode.POLICY:
            speed = speed.copy()
            speed[self._arm] = np.minimum(speed[self._arm], c.policy_max_speed)
        blend = self._blend
        weight = blend.weight(now) if blend is not None else 0.0
        if blend is not None and weight <= 0:
            self._blend = None
        limits = self.follower_limits
        target, velocity = command.shape(wanted.target, wanted.velocity, self._last_target,
                                         limits.lower, limits.upper,
                                         speed * c.timing.joint_period, weight,
                                         blend.origin if blend is not None else None)
        self._last_target = target.copy()
        g_f = self.follower_model.gravity(f.position)
        self.follower.write(bilateral.tracking_command(target, velocity, self._kp, self._kd, g_f))
        self.leader.write(wanted.leader)
        self.base.write(*wanted.base)
        self.last_action = np.concatenate([target, wanted.base])

    def _wanted(self, now: float, f: JointState, lead: JointState,
                proposal: np.ndarray | None, a_leader: np.ndarray) -> command.Wanted:
        """What the mode asks of the follower, the leader and the base this cycle."""
        g_l = self.leader_model.gravity(lead.position)
        mode = self.mode
        if self._aligning and mode in (Mode.TELEOP, Mode.POLICY):
            # Safe start: the follower holds while the leader's setpoint ramps onto it; only
            # then does the person (or the policy) get the arm.
            return command.hold(self._held(f), self._align_leader(f, lead, g_l))
        if mode is Mode.TELEOP:
            axes = self.bus.axes()
            inertia = None
            if self.gains.inertia_compensation > 0:
                inertia = bilateral.inertia_torque(self.leader_model.mass_matrix(lead.position),
                                                   a_leader, self.gains.inertia_compensation)
            arm_f = JointState(f.position[self._arm], f.velocity[self._arm],
                               f.torque[self._arm], f.stamp)
            return command.teleop(self._held(f), lead, self._joints, gripper=axes.gripper,
                                  torso=axes.torso, base=axes.base, open_width=self._open,
                                  leader=bilateral.leader_command(arm_f, g_l, self.gains,
                                                                  inertia))
        if mode is Mode.POLICY:
            leader = command.leader_tracking(f, self._joints, self._leader_kp,
                                             self._leader_kd, g_l)
            had, self._had_proposal = self._had_proposal, proposal is not None
            if proposal is None:
                return command.hold(self._held(f), leader)
            if not had:
                self._start_blend(now)  # resuming after a hold: no step
            self._hold = None
            return command.policy(proposal, self.layout.joints(proposal),
                                  self.layout.base(proposal), leader)
        # IDLE: the follower holds, the leader floats under gravity compensation
        return command.hold(self._held(f), MotorCommand.torques(g_l))

    def _align_leader(self, f: JointState, lead: JointState, g_l: np.ndarray
                      ) -> MotorCommand:
        """One step of the leader's ramp onto the follower's arms; alignment ends once it
        is there and the leader with it."""
        arm_q = f.position[self._arm]
        start = lead.position if self._leader_setpoint is None else self._leader_setpoint
        self._leader_setpoint = ramp_toward(
            start, arm_q, self.config.safety.align_speed * self.config.timing.joint_period)
        if (alignment_error(self._leader_setpoint, arm_q) < 1e-9
                and alignment_error(lead.position, arm_q) < 0.02):
            self._aligning = False
            self._leader_setpoint = None
            self.observer.reset()
        return bilateral.tracking_command(start if self._leader_setpoint is None
                                          else self._leader_setpoint, np.zeros(len(arm_q)),
                                          self._leader_kp, self._leader_kd, g_l)

    @property
    def last_target(self) -> np.ndarray | None:
        """The follower's last commanded target (joint order), None before the first."""
        return None if self._last_target is None else self._last_target.copy()

    def hold_at(self, target: np.ndarray) -> None:
        """Hold still at ``target`` rather than where the follower reads (a core taking over
        from another: its last command)."""
        self._last_target = np.array(target, float)
        self._hold = None

    def _held(self, f: JointState) -> np.ndarray:
        if self._hold is None:
            self._hold = (self._last_target if self._last_target is not None
                          else f.position).copy()
        return self._hold.copy()

    def _command_safe(self, f: JointState | None = None,
                      lead: JointState | None = None) -> None:
        """Damping on every motor that still listens; a device whose readings are fresh also
        gets its gravity compensation, so it holds instead of sinking."""
        s = self.config.safety
        kd_f = np.full(len(self.layout.joint_names), s.safe_kd_arm)
        kd_f[self._grip] = s.safe_kd_gripper
        kd_f[self._torso] = self.config.gains.torso_kd
        kd_l = np.full(len(self.arm_names), s.safe_kd_arm)
        for name, device, kd, state, model in (
                ("follower", self.follower, kd_f, f, self.follower_model),
                ("leader", self.leader, kd_l, lead, self.leader_model)):
            command = MotorCommand.damping(len(kd), kd)
            if state is not None and self._fresh.get(name, False):
                command = MotorCommand(command.position, command.velocity, command.kp,
                                       command.kd, model.gravity(state.position))
            # The bus may be the fault: damping goes to whoever still hears it.
            with contextlib.suppress(Exception):
                device.write(command)
        with contextlib.suppress(Exception):
            self.base.write(0.0, 0.0, 0.0)
        self.last_action = np.full(self.layout.size, np.nan)
        self._last_target = None

    # -- observation and record -------------------------------------------------------------
    def _observe(self, now: float, f: JointState, lead: JointState, b: BaseState,
                 proposal: np.ndarray | None) -> None:
        obs = Observation(now, f.position.copy(), f.velocity.copy(), b.pose.copy(),
                          b.velocity.copy(), self._objects())
        if self.runner is not None:
            self.runner.observe(obs)
            proposal = self.runner.proposal(now)
        doubt = self._ask_for_help(now)
        if self.on_observation is not None:
            self.on_observation(obs, proposal)
        self.last_proposal = (proposal.copy() if proposal is not None
                              else np.full(self.layout.size, np.nan))
        if self.on_step is not None:
            self.on_step(StepRecord(now, obs, f, lead, self.last_action.copy(),
                                    self.last_proposal.copy(), self.modes.source, self.mode,
                                    doubt))

    def _ask_for_help(self, now: float) -> float:
        """The running chunk's doubt; raises a help request when it crosses the threshold
        while the policy drives."""
        chunk = self.runner.current_chunk() if self.runner is not None else None
        doubt = chunk.doubt if chunk is not None and chunk.doubt is not None else float("nan")
        threshold = self.config.help_threshold
        asking = (threshold is not None and self.mode is Mode.POLICY
                  and bool(doubt > threshold))
        if asking and not self.help_requested:
            self.help_requests.append(now)
            self.alert(now, "help", f"the policy is unsure (doubt {doubt:.3f} rad > "
                                    f"{threshold:.3f}): take over?")
        self.help_requested = asking
        return doubt
