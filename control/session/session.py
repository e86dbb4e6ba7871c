"""A control process on one plant, reused across episodes.

Wires the pieces the way the control process does on the robot: devices from the plant
(follower, leader, base; `control.session.plant`), the input bus, an optional policy runner, the
control core at the joint rate, and an operator (simulated, or a person at the keyboard).
The episode itself is `episode.EpisodeRun`, the hold between episodes `hold.RobotHold`,
the server's command loop `serving.serve`; this class owns the plant, the policy and the
view they share.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from control.core.controller import ControlCore
from control.core.loop import FixedRateLoop, LoopMetrics
from control.link.frames import FrameFeed
from control.link.server import ServerLink, StartRequest
from control.operators.inputs import InputBus
from control.operators.mouse import MouseOperator
from control.operators.simulated import SimulatedOperator
from control.policy.runner import Policy, PolicyRunner
from control.session import viewing
from control.session.config import (
    PolicyLoadError,
    ReplayRefused,
    RobotInSafe,
    SimRunConfig,
    SinkFactory,
)
from control.session.episode import EpisodeParts, EpisodeRun
from control.session.hold import RobotHold
from control.session.plant import Plant, SimPlant
from control.session.serving import serve
from control.tasks import make_task
from control.tasks.base import Observation
from control.tasks.env import EnvConfig, TaskEnv
from control.tasks.evaluation import EpisodeResult
from control.view.login import ViewLogin
from control.view.replay import EpisodeReplay
from control.view.viser import RobotView


class ControlSession:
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
        # Fetches a policy by the server's id: a start command naming a policy other than
        # the deployed one gets it (after a restart, too), not whatever happens to be loaded.
        self.policy_loader: Callable[[str], Policy] | None = None
        self.policy = policy
        self.sink_factory = sink_factory
        c = config.controller
        if plant is None:
            env = TaskEnv(make_task(config.task), EnvConfig(
                image_size=config.image_size, timing=c.timing, gains=c.gains), with_leader=True)
            plant = SimPlant(env, realtime=config.realtime, image_size=config.image_size)
        elif plant.env.config.timing.policy_period != c.timing.policy_period:
            # The task env acts and judges episodes on its own policy clock.
            raise ValueError(f"the plant's task env acts every "
                             f"{plant.env.config.timing.policy_period:g} s, the controller "
                             f"every {c.timing.policy_period:g} s")
        if config.operator == "simulated" and plant.sim is None:
            raise ValueError("the simulated operator needs a simulated world (a person holds "
                             "the real leader: operator keyboard or server)")
        self.plant: Plant = plant
        self.env = plant.env
        self.bus = bus or InputBus()
        self.loop = FixedRateLoop(c.timing.joint_period,
                                  realtime=config.realtime or plant.realtime)
        self.holding = RobotHold(plant, self.loop, lambda: self._core(None))
        self.runner: PolicyRunner | None = None
        self.policy_id: str | None = None  # the server's id of the deployed policy, if any
        self._pending_policy: tuple[Policy, str | None] | None = None
        self._lock = threading.Lock()
        # The wrist cameras, live to the console through the server link (while serving).
        self.frame_feed: FrameFeed | None = None
        self._in_episode = False  # from a start's setup to its recording's end
        if policy is not None:
            self._deploy(policy)

    # -- the policy -------------------------------------------------------------------------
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

    # -- recording and the view -------------------------------------------------------------
    def record_to(self, out: Path, *, operator: str, session_id: str = "local",
                  round_id: str | None = None) -> list[Path]:
        """Record every episode from now on under ``out``. Episodes a crash left there
        half-written are recovered first (kept, marked partial); returns them."""
        from contract.recorder import recover_partials
        from control.session.recording import recorder_factory

        recovered = recover_partials(out) if out.is_dir() else []
        leader = self.env.sim.leader_robot
        assert leader is not None
        # The step schema takes the task's object state as it is in this very session.
        self.sink_factory = recorder_factory(
            out, self.env.robot, leader, self.plant.objects(),
            task=self.config.task, session_id=session_id, operator=operator,
            fps=self.config.controller.timing.fps, cameras=self.plant.camera_sizes(),
            realtime=self.config.realtime or self.plant.realtime, round_id=round_id)
        return recovered

    def attach_view(self, host: str = "127.0.0.1", port: int = 8080,
                    login: ViewLogin | None = None, public_url: str | None = None
                    ) -> RobotView:
        """A Viser view of this session, kept up to date at the policy rate; its buttons
        press this session's handle, for those ``login`` lets act. ``public_url``: where
        the console's browsers reach it (a TLS proxy in front), if not at host:port."""
        self.view = RobotView(self.bus, self.env.robot, host, port, login)
        viewing.add_scene(self.view, self.plant)
        if self.config.operator != "simulated" and self.plant.sim is not None:
            # A person at the console: the view's gizmos teleoperate the simulated leader.
            self.mouse = MouseOperator(self.env.robot, self.bus, self.plant.sim)
            self.view.add_gizmos(self.mouse)
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        self.viser_url = public_url or f"http://{shown}:{self.view.port}"
        return self.view

    def replay(self, replay: EpisodeReplay) -> None:
        """Play a stored episode in the 3D view while the robot idles; ReplayRefused when
        there is no view, or an episode runs (the next episode's start ends the replay)."""
        if self.view is None:
            raise ReplayRefused("this control process has no 3D view (start it with --viser)")
        if self._in_episode:
            raise ReplayRefused("an episode is running: replay it once the robot idles")
        self.view.replay(replay)

    def _show(self, core: ControlCore, obs: Observation) -> None:
        chunk = self.runner.current_chunk() if self.runner is not None else None
        self.frame_feed = viewing.show(self.view, self.frame_feed, self.plant, core, obs,
                                       list(chunk.actions) if chunk is not None else None)
        if self.on_status is not None:
            self.on_status(core, obs.time)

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

    # -- episodes ---------------------------------------------------------------------------
    def run(self, on_episode: Callable[[EpisodeResult], None] | None = None
            ) -> list[EpisodeResult]:
        out = []
        for k in range(self.config.episodes):
            try:
                result = self.episode(self.config.seed + k)
            except RobotInSafe as exc:
                # Stopped, on the buses: only a reset at the robot can go on from here.
                print(f"episodes stopped after {k}: {exc}", file=sys.stderr)
                break
            out.append(result)
            if on_episode is not None:
                on_episode(result)
        return out

    def serve(self, link: ServerLink, stop: threading.Event, first_seed: int = 0
              ) -> list[EpisodeResult]:
        """Episodes on the server's command (`serving.serve`) until ``stop``."""
        return serve(self, link, stop, first_seed)

    def episode(self, seed: int, request: StartRequest | None = None) -> EpisodeResult:
        """One episode; ``RobotInSafe`` when the robot is stopped before it or while it is
        set up (the holds meanwhile take the handle's and the console's e-stop)."""
        self._in_episode = True
        try:
            return self._episode(seed, request)
        finally:
            self._in_episode = False

    def _episode(self, seed: int, request: StartRequest | None) -> EpisodeResult:
        hold, cfg, env, plant = self.holding, self.config, self.env, self.plant
        hold.check_not_safe()
        hold.during(lambda: self._prepare_policy(request))
        hold.check_not_safe()
        episode_info = plant.reset(seed, cfg.split)
        hold.drop()  # it held the robot in the last episode's clock
        # The episode's parts take tens of milliseconds to make (the recorder opens its
        # files), longer than the motors' 25 ms watchdog: the robot is held meanwhile.
        parts = hold.during(lambda: self._episode_parts(seed, request, episode_info))
        if hold.in_safe:
            if parts.sink is not None:
                hold.during(parts.sink.discard)
            hold.check_not_safe()
        # The episode's core drives from here. The hold after it is a new one, made where
        # the episode leaves the robot: the one that held it while the parts were made
        # would pull the arms back to the episode's start.
        hold.drop()
        # What the console shows as the running episode (None while nothing records).
        self.episode_id = getattr(parts.sink, "episode_id", None)
        run = EpisodeRun(plant, self.bus, parts, seed=seed,
                         subtasks=len(env.task.subtask_names),
                         limit=cfg.episode_seconds
                         or env.task.max_steps * env.config.timing.policy_period,
                         operator_kind=cfg.operator, mouse=self.mouse,
                         on_observation=self._show)
        wall = run.run(self.loop, cfg.controller.timing.joint_period, hold.power)
        hold.after_episode(parts.core)
        result = run.result(wall)
        sink = parts.sink
        if sink is not None:
            if run.discarded:
                hold.during(sink.discard)
            else:
                outcome = {"success": result.success, "subtasks": dict(zip(
                    env.task.subtask_names, result.subtasks, strict=True))}
                saved = hold.during(lambda: sink.finish(outcome))
                result = replace(result, saved=saved)
                if saved is not None and self.on_saved is not None:
                    self.on_saved(Path(saved))
        self.episode_id = None
        return result

    def _episode_parts(self, seed: int, request: StartRequest | None,
                       episode_info: dict[str, object]) -> EpisodeParts:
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
        return EpisodeParts(core, operator, sink)

    def _core(self, runner: PolicyRunner | None) -> ControlCore:
        leader_robot = self.env.sim.leader_robot
        assert leader_robot is not None
        p = self.plant
        return ControlCore(self.env.robot, leader_robot, p.follower, p.leader, p.base,
                           self.bus, runner, p.objects, self.config.core)

    # -- between episodes -------------------------------------------------------------------
    def hold(self, done: Callable[[], bool]) -> None:
        """Hold the robot still (IDLE: the follower keeps its pose, the leader floats) until
        ``done()``; a continuous plant's motors go limp 25 ms after their last command."""
        self.holding.until(done)

    @property
    def in_safe(self) -> bool:
        """The robot was stopped (e-stop, fault) while held between episodes."""
        return self.holding.in_safe
