"""Run episodes of the control process on a plant: the simulation, or the robot's buses.

Wires the pieces the way the control process does on the robot: devices from the plant
(follower, leader, base; `control.plant`), the input bus, an optional policy runner, the
control core at the joint rate, and an operator (simulated, or a person at the keyboard).
Each episode starts with START, ends with SAVE (kept) or DISCARD, and streams its steps to a
sink (the recorder). Headless simulation goes as fast as the CPU allows; with a person, or
on the buses, the loop keeps the wall clock, and on the buses it holds the robot between
episodes too.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, Protocol, TypeVar

import numpy as np

from control.comms import CommsWatch
from control.controller import ControlCore, ControllerConfig, StepRecord
from control.inputs import Button, InputBus
from control.loop import FixedRateLoop, LoopMetrics
from control.modes import Event, Mode, Source
from control.mouse_operator import MouseOperator
from control.plant import Plant, SimPlant
from control.policy import Policy, PolicyRunner, RunnerConfig
from control.safety import Fault
from control.server_link import RobotStatus, ServerLink, StartRequest
from control.sim_operator import OperatorConfig, SimulatedOperator
from control.tasks import make_task
from control.tasks.base import Observation, Split
from control.tasks.env import EnvConfig, TaskEnv
from control.viser_view import RobotView

# Who holds the leader: the simulated operator, a person at the keyboard, the console's
# buttons through the server (nobody's hand in simulation), or nobody.
OperatorKind = Literal["simulated", "keyboard", "server", "none"]


_T = TypeVar("_T")

HELP_WINDOW = 1.0  # s: a take-over this soon after a help request answered it


class PolicyLoadError(Exception):
    """The policy a start command names could not be fetched or loaded."""


class RobotInSafe(Exception):
    """An episode was asked for while the robot is stopped (SAFE): before it, or while it
    was being set up (an e-stop during a policy download); it needs a reset first."""


class EpisodeSink(Protocol):
    """Where recorded steps go (the recorder); one instance per episode."""

    def append(self, record: StepRecord, frames: dict[str, np.ndarray] | None) -> None: ...

    def finish(self, outcome: dict[str, object]) -> str | None: ...

    def discard(self) -> None: ...


SinkFactory = Callable[[int, dict[str, object]], EpisodeSink]


@dataclass(frozen=True)
class SimRunConfig:
    task: str
    episodes: int = 1
    seed: int = 0
    split: Split = "train"
    operator: OperatorKind = "simulated"
    realtime: bool = False  # pace to the wall clock (a person in the loop)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    operator_config: OperatorConfig = field(default_factory=OperatorConfig)
    runner: RunnerConfig = field(default_factory=RunnerConfig)
    image_size: tuple[int, int] | None = None  # wrist frames recorded per step
    episode_seconds: float | None = None  # default: the task's step limit


@dataclass(frozen=True)
class EpisodeSummary:
    seed: int
    steps: int
    human_steps: int
    interventions: int
    success: bool
    subtasks: tuple[bool, ...]
    sim_time: float
    wall_time: float
    saved: str | None
    alerts: tuple[str, ...]
    help_requests: int = 0  # times the copilot asked for help
    # take-overs that came within HELP_WINDOW s after a request: the requests that were right
    interventions_after_help: int = 0
    gave_up: bool = False  # the simulated operator ended it, stuck (OperatorConfig.give_up)


@dataclass
class _Tally:
    steps: int = 0
    human: int = 0

    def add(self, record: StepRecord) -> None:
        self.steps += 1
        self.human += record.source is Source.HUMAN


@dataclass
class _EpisodeState:
    progress: tuple[bool, ...]
    end: str = ""  # the button that ended the episode


class ControlSession:
    """A control process on one plant, reused across episodes."""

    def __init__(self, config: SimRunConfig, policy: Policy | None = None,
                 sink_factory: SinkFactory | None = None, bus: InputBus | None = None,
                 plant: Plant | None = None) -> None:
        """``bus``: the handle's input bus, when other inputs (server link, keyboard)
        already feed one; ``plant``: default, the task in simulation."""
        self.config = config
        self.view: RobotView | None = None
        self.mouse: MouseOperator | None = None  # the view's gizmos, with a person at it
        self.episode_id: str | None = None  # of the episode being recorded
        self.viser_url: str | None = None
        self.on_saved: Callable[[Path], None] | None = None  # a finished episode dir
        # At the policy rate, with the episode's time.
        self.on_status: Callable[[ControlCore, float], None] | None = None
        # Every cycle of the hold between episodes (a continuous plant only).
        self.on_idle_status: Callable[[ControlCore], None] | None = None
        # Fetches a policy by the server's id: a start command naming a policy other than
        # the deployed one gets it (after a restart, too), not whatever happens to be loaded.
        self.policy_loader: Callable[[str], Policy] | None = None
        self.policy = policy
        self.sink_factory = sink_factory
        if plant is None:
            c = config.controller
            env = TaskEnv(make_task(config.task), EnvConfig(
                image_size=config.image_size, timing=c.timing, gains=c.gains), with_leader=True)
            plant = SimPlant(env, realtime=config.realtime, image_size=config.image_size)
        elif plant.env.config.timing.policy_period != config.controller.timing.policy_period:
            # The task env acts and judges episodes on its own policy clock.
            raise ValueError(f"the plant's task env acts every "
                             f"{plant.env.config.timing.policy_period:g} s, the controller "
                             f"every {config.controller.timing.policy_period:g} s")
        if config.operator == "simulated" and plant.sim is None:
            raise ValueError("the simulated operator needs a simulated world (a person holds "
                             "the real leader: operator keyboard or server)")
        self.plant: Plant = plant
        self.env = plant.env
        self.bus = bus or InputBus()
        self.loop = FixedRateLoop(config.controller.timing.joint_period,
                                  realtime=config.realtime or plant.realtime)
        self._idle_core: ControlCore | None = None  # holds a continuous plant between episodes
        self._powered = False  # the plant's devices started (the first cycle ran)
        self._stopped_by: str | None = None  # why the last episode ended in SAFE, if it did
        self.runner: PolicyRunner | None = None
        self.policy_id: str | None = None  # the server's id of the deployed policy, if any
        self._pending_policy: tuple[Policy, str | None] | None = None
        self._lock = threading.Lock()
        if policy is not None:
            self._deploy(policy)

    def _deploy(self, policy: Policy) -> None:
        if self.runner is not None:
            self.runner.close()
        lower, upper = self.env.joint_limits
        self.runner = PolicyRunner(policy, self.env.layout.size, lower, upper,
                                   self.config.runner)
        self.runner.start()

    def request_policy(self, policy: Policy, policy_id: str | None = None) -> None:
        """Deploy a policy from the next episode on (never in the middle of one); any
        thread may call this (the server link does, on a load-policy command)."""
        with self._lock:
            self._pending_policy = (policy, policy_id)

    def record_to(self, out: Path, *, operator: str, session_id: str = "local",
                  round_id: str | None = None) -> list[Path]:
        """Record every episode from now on under ``out``. Episodes a crash left there
        half-written are recovered first (kept, marked partial); returns them."""
        from contract.recorder import recover_partials
        from control.recording import recorder_factory

        recovered = recover_partials(out) if out.is_dir() else []
        leader = self.env.sim.leader_robot
        assert leader is not None
        # The step schema takes the task's object state as it is in this very session.
        self.sink_factory = recorder_factory(
            out, self.env.robot, leader, self.plant.objects(),
            task=self.config.task, session_id=session_id, operator=operator,
            fps=self.config.controller.timing.fps,
            cameras=self.plant.camera_sizes(),
            realtime=self.config.realtime or self.plant.realtime, round_id=round_id)
        return recovered

    def attach_view(self, host: str = "127.0.0.1", port: int = 8080) -> RobotView:
        """A Viser view of this session, kept up to date at the policy rate; its buttons
        press this session's handle."""
        self.view = RobotView(self.bus, self.env.robot, host, port)
        if self.config.operator != "simulated" and self.plant.sim is not None:
            # A person at the console: the view's gizmos teleoperate the simulated leader.
            self.mouse = MouseOperator(self.env.robot, self.bus, self.plant.sim)
            self.view.add_gizmos(self.mouse)
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        self.viser_url = f"http://{shown}:{self.view.port}"
        return self.view

    def close(self) -> None:
        # The plant first: on the buses its close damps the arms and stops the base at once.
        # Nothing commands the motors while the view and the policy's thread wind down (up
        # to seconds), and their 25 ms watchdog would let the arms drop meanwhile.
        try:
            self.plant.close()
        finally:
            if self.view is not None:
                self.view.close()
                self.view = None
            if self.runner is not None:
                self.runner.close()

    def metrics(self) -> LoopMetrics:
        return self.loop.stats.metrics()

    def _show(self, core: ControlCore, obs: Observation) -> None:
        assert self.view is not None and core.last_leader is not None
        chunk = self.runner.current_chunk() if self.runner is not None else None
        alerts = " · ".join(f"{a.kind}: {a.message}" for a in core.alerts[-3:])
        images = self.plant.frames() or None  # the wrist cameras, as they are recorded
        self.view.update(obs.joint_position, obs.base_pose, core.last_leader.position,
                         list(chunk.actions) if chunk is not None else None,
                         f"**{core.mode.name}** · {core.modes.source.name.lower()} drives"
                         + (f"  \n{alerts}" if alerts else ""), images)

    def run(self, on_episode: Callable[[EpisodeSummary], None] | None = None
            ) -> list[EpisodeSummary]:
        out = []
        for k in range(self.config.episodes):
            try:
                summary = self.episode(self.config.seed + k)
            except RobotInSafe as exc:
                # Stopped, on the buses: only a reset at the robot can go on from here.
                print(f"episodes stopped after {k}: {exc}", file=sys.stderr)
                break
            out.append(summary)
            if on_episode is not None:
                on_episode(summary)
        return out

    def serve(self, link: ServerLink, stop: threading.Event, first_seed: int = 0
              ) -> list[EpisodeSummary]:
        """Episodes on the server's command: wait for a `start_episode` command, run the
        episode under its session and round, hand the recording to the link for upload."""
        out = []
        seed = first_seed
        self.on_saved = link.submit_episode
        watch = CommsWatch(link.config.comms_timeout, self.config.operator == "server")
        self.on_status = lambda core, t: _report(link, core, t, watch, self.viser_url,
                                                 self.episode_id, self.loop.stats.rate())
        self.on_idle_status = _IdleReport(link, self.viser_url, self.loop.stats.rate)
        link.status = RobotStatus(viser_url=self.viser_url)  # idle until the first command
        while not stop.is_set():
            if self.plant.continuous and self._powered:
                # The motors need commands all the time: hold the robot while waiting.
                self.hold(lambda: stop.is_set() or not link.starts.empty())
            try:
                request = link.starts.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                out.append(self.episode(seed, request))
                seed += 1
                # Between episodes the robot idles: say so, not the last episode's mode.
                link.status = RobotStatus(alerts=link.status.alerts, viser_url=self.viser_url)
                if self.view is not None:
                    self.view.status.content = "**IDLE** · waiting for the next episode"
                    self.view.show_proposal(False)
            except RobotInSafe as exc:
                _refuse(link, f"start_episode refused: {exc}", mode="safe")
            except PolicyLoadError as exc:
                # Not run at all rather than run with another policy than the one it names.
                _refuse(link, f"start_episode refused: {exc}")
            # Starts that came meanwhile (a double click, Start pressed again during the
            # episode) are not run after it: the robot would set off with nobody expecting.
            while True:
                try:
                    link.starts.get_nowait()
                except queue.Empty:
                    break
                _refuse(link, "start_episode ignored: it came while an episode was running "
                              "or being set up; start again")
        return out

    def episode(self, seed: int, request: StartRequest | None = None) -> EpisodeSummary:
        """One episode; ``RobotInSafe`` when the robot is stopped before it or while it is
        set up (the holds meanwhile take the handle's and the console's e-stop)."""
        self._check_not_safe()
        self._hold_during(lambda: self._prepare_policy(request))
        self._check_not_safe()
        cfg, env, plant = self.config, self.env, self.plant
        episode_info = plant.reset(seed, cfg.split)
        self._drop_idle()  # it held the robot in the last episode's clock
        # The episode's parts take tens of milliseconds to make (the recorder opens its
        # files), longer than the motors' 25 ms watchdog: the robot is held meanwhile.
        core, operator, sink = self._hold_during(
            lambda: self._episode_parts(seed, request, episode_info))
        if self.in_safe:
            if sink is not None:
                self._hold_during(sink.discard)
            self._check_not_safe()
        # The episode's core drives from here. The hold after it is a new one, made where
        # the episode leaves the robot: the one that held it while the parts were made
        # would pull the arms back to the episode's start.
        self._drop_idle()
        # What the console shows as the running episode (None while nothing records).
        self.episode_id = getattr(sink, "episode_id", None)
        tally = _Tally()
        state = _EpisodeState(tuple(False for _ in env.task.subtask_names))
        limit = cfg.episode_seconds or env.task.max_steps * env.config.timing.policy_period

        mouse = self.mouse
        if mouse is not None:
            mouse.let_go(press=False)  # a new episode starts with hands off

        def on_observation(obs: Observation, proposal: np.ndarray | None) -> None:
            with plant.world():
                if operator is not None:
                    operator.observe(obs, proposal, core.mode, state.progress,
                                     core.help_requested)
                if mouse is not None:
                    mouse.observe(obs, core.mode)
            if self.view is not None:
                self._show(core, obs)
            if self.on_status is not None:
                self.on_status(core, obs.time)
            state.progress = plant.progress()
            if state.end:
                return
            finished = all(state.progress) or obs.time >= limit
            if finished and cfg.operator != "keyboard":
                self.bus.press(Button.SAVE, "simulated" if operator else "auto")

        def on_step(record: StepRecord) -> None:
            tally.add(record)
            if sink is not None:
                sink.append(record, plant.frames() or None)

        core.on_observation = on_observation
        core.on_step = on_step
        self.bus.drain()
        self.bus.reset_axes()
        plant.before_start()
        self.bus.press(Button.START, "simulated" if operator else "auto")
        self._power()

        def cycle(_: int) -> bool:
            core.cycle(plant.now())
            for _t, button in core.buttons:
                # RESET resets the scene (the episode so far is dropped); one that left SAFE
                # is not among these buttons.
                if button in (Button.SAVE, Button.DISCARD, Button.RESET):
                    state.end = button.value
            core.buttons.clear()
            if state.end:
                return False
            if operator is not None or mouse is not None:
                with plant.world():
                    if operator is not None:
                        operator.apply()
                    if mouse is not None:
                        mouse.apply()
            plant.advance()
            return True

        start = time.perf_counter()
        self.loop.run(cycle, max_cycles=int((limit + 5.0) / cfg.controller.timing.joint_period))
        wall = time.perf_counter() - start
        if core.mode is not Mode.IDLE and core.mode is not Mode.SAFE:
            core.modes.handle(Event.STOP)
        # A robot stopped during the episode stays stopped while it is held after it.
        self._stopped_by = _safe_reason(core) if core.mode is Mode.SAFE else None
        if self.plant.continuous:
            # Held from the episode's last command on: a gripper closed on an object keeps
            # squeezing it (held where it reads, it would let go), and SAFE stays SAFE.
            self._idle_core = self._new_idle(self._stopped_by, core.last_target)
        progress = plant.progress()
        success = bool(all(progress))
        end_time = plant.now()
        saved = None
        if sink is not None:
            if state.end in (Button.DISCARD.value, Button.RESET.value):
                self._hold_during(sink.discard)
            else:
                outcome = {"success": success, "subtasks": dict(zip(
                    env.task.subtask_names, progress, strict=True))}
                saved = self._hold_during(lambda: sink.finish(outcome))
                if saved is not None and self.on_saved is not None:
                    self.on_saved(Path(saved))
        self.episode_id = None
        takeovers = [t for t, tr in core.transitions
                     if tr.accepted and tr.before is Mode.POLICY and tr.after is Mode.TELEOP]
        after_help = sum(any(0.0 <= t - h <= HELP_WINDOW for h in core.help_requests)
                         for t in takeovers)
        return EpisodeSummary(seed, tally.steps, tally.human, len(takeovers), success, progress,
                              end_time, wall, saved, tuple(f"{a.kind}: {a.message}"
                                                           for a in core.alerts),
                              len(core.help_requests), after_help,
                              operator is not None and operator.gave_up)

    def _episode_parts(self, seed: int, request: StartRequest | None,
                       episode_info: dict[str, object]
                       ) -> tuple[ControlCore, SimulatedOperator | None, EpisodeSink | None]:
        """The episode's control core, simulated operator (if any) and recorder (if any)."""
        cfg, env, plant = self.config, self.env, self.plant
        if self.runner is not None:
            self.runner.reset()
        core = self._core(self.runner)
        operator = None
        if cfg.operator == "simulated":
            assert plant.sim is not None
            operator = SimulatedOperator(env.task.expert(env.robot), env.robot, self.bus,
                                         plant.sim, cfg.operator_config,
                                         teleop_only=self.runner is None)
        info: dict[str, object] = {"task": cfg.task, "seed": seed, **episode_info}
        if self.policy_id is not None:
            info["policy_id"] = self.policy_id
        if request is not None:
            info.update(session_id=request.session_id, round_id=request.round_id,
                        operator=request.issued_by or None)
            if request.policy_id is not None:
                info["policy_id"] = request.policy_id
        sink = self.sink_factory(seed, info) if self.sink_factory is not None else None
        return core, operator, sink

    def _prepare_policy(self, request: StartRequest | None) -> None:
        """The policy the episode runs: a pending deployment, or the one the command names."""
        with self._lock:
            pending, self._pending_policy = self._pending_policy, None
        if pending is not None:
            self._deploy(pending[0])
            self.policy_id = pending[1]
        wanted = request.policy_id if request is not None else None
        if wanted is not None and wanted != self.policy_id and self.policy_loader is not None:
            try:
                policy = self.policy_loader(wanted)
            except Exception as exc:
                raise PolicyLoadError(f"policy {wanted}: {exc}") from exc
            self._deploy(policy)
            self.policy_id = wanted

    # -- between episodes on a continuous plant -----------------------------------------
    def _power(self) -> None:
        if not self._powered:
            self.plant.start()
            self._powered = True

    def _core(self, runner: PolicyRunner | None) -> ControlCore:
        leader_robot = self.env.sim.leader_robot
        assert leader_robot is not None
        p = self.plant
        return ControlCore(self.env.robot, leader_robot, p.follower, p.leader, p.base,
                           self.bus, runner, p.objects, self.config.controller)

    def _idle(self) -> ControlCore:
        if self._idle_core is None:
            self._idle_core = self._new_idle(self._stopped_by, None)
        return self._idle_core

    def _new_idle(self, stopped_by: str | None, target: np.ndarray | None) -> ControlCore:
        """A core that holds the robot between episodes: at ``target`` (else where it
        reads), in SAFE when ``stopped_by`` says why it was stopped."""
        core = self._core(None)
        core.accepts_start = False  # only an episode starts the robot
        if target is not None:
            core.hold_at(target)
        if stopped_by is not None:
            # SAFE (damping only) must not turn into a stiff hold by a new core taking
            # over: the hold starts in SAFE, and a reset is needed as after an e-stop.
            core.modes.handle(Event.ESTOP)
            core.alert(self.plant.now(), "safe", stopped_by)
        return core

    def _drop_idle(self) -> None:
        """The next hold gets a new core; whether the robot is stopped carries over to it
        (a reset the person made at the held robot, too)."""
        core = self._idle_core
        if core is not None:
            self._stopped_by = _safe_reason(core) if core.mode is Mode.SAFE else None
        self._idle_core = None

    def _check_not_safe(self) -> None:
        if self.in_safe:
            assert self._idle_core is not None
            raise RobotInSafe(f"the robot is in SAFE ({_safe_reason(self._idle_core)}); "
                              "reset it first")

    def hold(self, done: Callable[[], bool]) -> None:
        """Hold the robot still (IDLE: the follower keeps its pose, the leader floats) until
        ``done()``; a continuous plant's motors go limp 25 ms after their last command."""
        self._power()
        core = self._idle()
        report = self.on_idle_status

        def cycle(_: int) -> bool:
            core.cycle(self.plant.now())
            if report is not None:
                report(core)
            self.plant.advance()
            return not done()

        self.loop.run(cycle)

    def _hold_during(self, work: Callable[[], _T]) -> _T:
        """``work()``, with the robot held meanwhile where the plant needs it."""
        if not (self.plant.continuous and self._powered):
            return work()
        result: list[_T] = []
        error: list[BaseException] = []

        def run() -> None:
            try:
                result.append(work())
            except BaseException as exc:  # re-raised on the session's thread
                error.append(exc)

        worker = threading.Thread(target=run, name="between-episodes", daemon=True)
        worker.start()
        self.hold(lambda: not worker.is_alive())
        worker.join()
        if error:
            raise error[0]
        return result[0]

    @property
    def in_safe(self) -> bool:
        """The robot was stopped (e-stop, fault) while held between episodes."""
        return self._idle_core is not None and self._idle_core.mode is Mode.SAFE


def _safe_reason(core: ControlCore) -> str:
    """Why a core is in SAFE: its last safe alert (an e-stop, a fault)."""
    return next((a.message for a in reversed(core.alerts) if a.kind == "safe"), "stopped")


def _refuse(link: ServerLink, message: str, mode: str | None = None) -> None:
    """A console command the robot did not carry out: said in the robot's state, which the
    console shows as an alert (a start that did nothing, said nowhere, leaves the person
    clicking it again), and on stderr."""
    link.last_error = message
    print(message, file=sys.stderr)
    status = link.status
    link.status = replace(status, mode=mode or status.mode,
                          alerts=(*status.alerts, f"refused: {message}")[-20:])


class _IdleReport:
    """What the held robot tells the console between episodes: its mode, and the alerts it
    raised since (an e-stop, a reset, a fault), on top of what the console was told last,
    so that the last episode's alerts and a refused command stay in view. Said only when
    something changed: the hold runs at the joint rate. No comms watch here: a robot held
    still has nothing for it to stop."""

    def __init__(self, link: ServerLink, viser_url: str | None,
                 loop_hz: Callable[[], float]) -> None:
        self._link, self._viser_url, self._loop_hz = link, viser_url, loop_hz
        self._core: ControlCore | None = None
        self._said = 0  # of the core's alerts

    def __call__(self, core: ControlCore) -> None:
        if core is not self._core:
            # A new hold's own alerts restate how the episode ended, which it reported.
            self._core, self._said = core, len(core.alerts)
        status, mode = self._link.status, core.mode.name.lower()
        new = core.alerts[self._said:]
        if not new and status.mode == mode:
            return
        self._said = len(core.alerts)
        self._link.status = RobotStatus(
            mode, core.modes.source.name.lower(), None, self._loop_hz() or None,
            (*status.alerts, *(f"{a.kind}: {a.message}" for a in new))[-20:], self._viser_url)


def _report(link: ServerLink, core: ControlCore, t: float, watch: CommsWatch,
            viser_url: str | None, episode_id: str | None, loop_hz: float) -> None:
    lost = link.unreachable_for()
    action = watch.check(lost, core.mode)
    if action == "fault":
        core.fault(t, Fault("comms", "server", f"no answer for {lost:.1f} s: the console "
                                               "can no longer take over or stop the robot"))
    elif action == "alert":
        core.alert(t, "comms", f"server unreachable for {lost:.1f} s: recording goes on, "
                               "uploads wait in the outbox")
    link.status = RobotStatus(core.mode.name.lower(), core.modes.source.name.lower(),
                              episode_id, loop_hz or None,
                              tuple(f"{a.kind}: {a.message}" for a in core.alerts[-5:]),
                              viser_url)
