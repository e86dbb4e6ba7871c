"""The control process built in one place: `robocopilot control`, the rollouts of evaluation
and DAgger (`learning.rollouts`) and the benchmarks all build it from a
`ControlProcessConfig` through `build_control_process`.

The config is flat on purpose: one field per command-line flag, whose comment is the flag's
help (the CLI generates its flags from this class). What it cannot hold, because it is not
a value a person types, comes as keyword arguments: a policy object that is already loaded
(a batched inference client), the simulated operator's full config, how checkpoints are
loaded (the learning side knows how; the control process does not import it).
"""

from __future__ import annotations

import math
import os
import re
import sys
import tempfile
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from contract.episode import load_episode, unpack_file
from control.core.controller import ControllerConfig
from control.core.safety import SafetyConfig
from control.core.timing import Timing
from control.link.server import ServerLink
from control.operators.inputs import InputBus
from control.operators.simulated import OperatorConfig
from control.policy.runner import Policy, RunnerConfig, observation_of
from control.policy.scripted import Degradation, ExpertPolicy
from control.robot import models
from control.session import ControlSession, SimRunConfig
from control.session.config import OperatorKind
from control.session.plant import Plant
from control.tasks import TASKS, make_task
from control.tasks.evaluation import EpisodeResult
from control.view.login import ViewLogin, nobody
from control.view.replay import EpisodeReplay

BUILTIN_POLICIES = ("scripted", "scripted-degraded")
CheckpointLoader = Callable[[Path, int], Policy]  # (file, doubt samples) -> policy


class BuildError(ValueError):
    """The config asks for a control process that cannot be built; says why in one line."""


@dataclass(frozen=True)
class ControlProcessConfig:
    """What a control process runs: on which robot, who holds the leader, which policy."""

    task: str
    """pick, transport or kitchen"""
    backend: Literal["sim", "can"] = "sim"
    """sim: the MuJoCo robot and leader; can: the motors and base on the buses of --config
    (interfaces all 'virtual': emulated motors with the simulation behind them)"""
    config: Path | None = None
    """robot config (TOML) for --backend can"""
    log_can: Path | None = None
    """write every CAN frame in candump format (--backend can)"""
    emulate: bool = False
    """--backend can on emulated motors and base, with the simulation behind them: the
    config's buses switched to 'virtual'"""
    emulator_timing: bool = False
    """emulated buses model 1 Mbit/s frame times (--backend can, virtual)"""
    operator: OperatorKind = "simulated"
    """who holds the leader: the simulated operator, you (keys), the console's buttons
    (needs --server), or nobody (the policy alone)"""
    policy: str | None = None
    """policy driving the robot: scripted | scripted-degraded | a checkpoint file; none:
    the operator teleoperates (warm-up demos)"""
    doubt_samples: int = 1
    """chunks sampled per observation; their spread is the policy's doubt"""
    chunking: Literal["async", "sync", "rtc"] = "rtc"
    """from one action chunk to the next while inference runs: rtc (real-time chunking)
    inpaints the committed actions and blends at the switch, async switches when the new
    one lands, sync stands still for it; rtc jumps 60-70x less than either at every
    latency measured (benchmarks/async_inference.py)"""
    help_threshold: float | None = None
    """ask the operator for help above this doubt (robocopilot calibrate-help)"""
    answer_help: bool = False
    """the simulated operator takes over when asked"""
    operator_epsilon: float | None = None
    """the simulated operator steps in once the policy's proposal and its own action differ
    by more than this at an arm joint (rad, default 0.35)"""
    operator_patience: float | None = None
    """the simulated operator takes over a policy that has got no subtask done for this
    long (s, default 5)"""
    episodes: int = 1
    """episodes to run (without --server)"""
    seed: int = 0
    """the first episode's seed"""
    split: Literal["train", "test"] = "train"
    """train or held-out test placements"""
    rate: float = 500.0
    """joint loop rate (Hz)"""
    realtime: bool = False
    """pace to the wall clock (always so with the keyboard or the console)"""
    out: Path | None = None
    """record every episode into this directory"""
    cameras: tuple[int, int] | None = None
    """record both wrist cameras at this size, HxW (with --out)"""
    server: str | None = None
    """take episodes from the console's commands, report state, upload recordings (they
    wait in --out while the server is away)"""
    token: str | None = field(default=None, repr=False)
    """control-role API token for --server (or ROBOCOPILOT_CONTROL_TOKEN)"""
    robot_name: str = "sim-1"
    """name this robot registers under"""
    viser: int | None = None
    """serve the Viser 3D view (with handle buttons) on this port"""
    viser_host: str = "127.0.0.1"
    """address the 3D view binds to (default: loopback only)"""
    viser_url: str | None = None
    """the 3D view's address as the console's browsers reach it, where a TLS proxy serves it
    (https://lab.example:8443; docs/deployment.md); default http://HOST:PORT of --viser"""


def check(config: ControlProcessConfig) -> ControlProcessConfig:
    """The config, or a `BuildError` for what no process could run; the token is taken
    from ROBOCOPILOT_CONTROL_TOKEN when not given."""
    c = config
    if c.task not in TASKS:
        raise BuildError(f"unknown task {c.task!r}; choose one of {', '.join(TASKS)}")
    token = c.token or os.environ.get("ROBOCOPILOT_CONTROL_TOKEN")
    if c.operator == "server" and c.server is None:
        raise BuildError("--operator server needs --server URL")
    if c.server is not None and not token:
        raise BuildError("--server needs a control token: --token or ROBOCOPILOT_CONTROL_TOKEN")
    if c.episodes < 1 or c.seed < 0 or c.doubt_samples < 1:
        raise BuildError("--episodes and --doubt-samples must be at least 1, --seed not "
                         "negative")
    for flag, value in (("--operator-epsilon", c.operator_epsilon),
                        ("--operator-patience", c.operator_patience)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise BuildError(f"{flag} must be a positive number, got {value:g}")
    if c.help_threshold is not None and c.doubt_samples < 2:
        raise BuildError("--help-threshold needs --doubt-samples 2 or more (the doubt is "
                         "the spread of several sampled chunks)")
    if c.viser_url is not None and (c.viser is None or not re.fullmatch(
            r"https?://[^\s/?#]+(/[^\s?#]*)?", c.viser_url) or len(c.viser_url) > 200):
        raise BuildError(f"--viser-url {c.viser_url!r}: the http(s) address the console "
                         "opens the --viser view at (https://lab.example:8443)")
    if not 50 <= c.rate <= 2000:
        raise BuildError(f"--rate {c.rate:g} Hz is outside 50..2000 Hz")
    if c.backend == "can" and c.config is None:
        raise BuildError("--backend can needs --config FILE (config/robocopilot.example.toml "
                         "shows the paper's robot)")
    if c.backend == "sim" and (c.config or c.log_can or c.emulate or c.emulator_timing):
        raise BuildError("--config, --log-can, --emulate and --emulator-timing are for "
                         "--backend can")
    if c.operator != "simulated" and (c.operator_epsilon is not None
                                      or c.operator_patience is not None):
        raise BuildError("--operator-epsilon and --operator-patience are for the simulated "
                         "operator")
    if c.cameras is not None and not all(8 <= n <= 2048 for n in c.cameras):
        raise BuildError(f"--cameras {c.cameras[0]}x{c.cameras[1]}: out of range 8..2048")
    if c.viser is not None and not 0 <= c.viser <= 65535:
        raise BuildError(f"--viser {c.viser}: not a TCP port")
    if c.log_can is not None and not c.log_can.parent.is_dir():
        raise BuildError(f"--log-can {c.log_can}: no such directory {c.log_can.parent}")
    return replace(c, token=token)


def operator_config(config: ControlProcessConfig) -> OperatorConfig:
    """The simulated operator's config from the flags that tune it."""
    op = OperatorConfig(answer_help=config.answer_help)
    if config.operator_epsilon is not None:
        op = replace(op, epsilon=config.operator_epsilon)
    if config.operator_patience is not None:
        op = replace(op, patience=config.operator_patience)
    if op.release_epsilon >= op.epsilon:
        raise BuildError(f"--operator-epsilon {op.epsilon:g} must be above the release "
                         f"threshold of {op.release_epsilon:g} rad")
    return op


def can_plant(config: ControlProcessConfig) -> Plant:
    """The robot on the buses of ``config.config`` (or its emulation)."""
    from control.hardware.bus import BusFault
    from control.hardware.config import ConfigError, as_virtual, load_config
    from control.hardware.plant import CanPlant, is_emulated
    from control.tasks.env import EnvConfig, TaskEnv

    assert config.config is not None
    try:
        robot = load_config(config.config)
        # The log names the buses as the config does, so that `can decode --config` reads it.
        log_channels = {b.name: b.channel for b in robot.buses}
        if robot.base is not None:
            log_channels["base"] = robot.base.channel
        if config.emulate:  # channels tagged per process: two emulated robots never meet
            robot = as_virtual(robot, f"{os.getpid()}-{uuid.uuid4().hex[:8]}")
        emulated = is_emulated(robot)
    except ConfigError as exc:
        raise BuildError(f"--config {config.config}: {exc}") from None
    if config.operator == "simulated" and not emulated:
        raise BuildError("--operator simulated needs the emulated robot (every interface "
                         "'virtual'); on the real robot a person holds the leader: "
                         "--operator keyboard or server")
    if config.emulator_timing and not emulated:
        raise BuildError("--emulator-timing is for the emulated robot (interfaces 'virtual')")
    env = TaskEnv(make_task(config.task),
                  EnvConfig(image_size=config.cameras if emulated else None,
                            timing=Timing.at(config.rate)), with_leader=True)
    try:
        # Emulated motors answer from threads of this interpreter, not from their own
        # firmware: give them most of the cycle rather than real hardware's 3 ms.
        return CanPlant(env, robot, log_can=config.log_can, log_channels=log_channels,
                        timing=config.emulator_timing,
                        reply_timeout=0.6 / config.rate if emulated else 0.003)
    except (ConfigError, BusFault, OSError) as exc:
        env.sim.close()
        raise BuildError(f"--backend can: {exc}") from None


def named_policy(config: ControlProcessConfig, load_checkpoint: CheckpointLoader | None
                 ) -> Policy | None:
    """The policy ``config.policy`` names: a built-in expert or a checkpoint file."""
    name = config.policy
    if name is None:
        return None
    if name in BUILTIN_POLICIES:
        spells = 0.05 if name == "scripted-degraded" else 0.0
        return ExpertPolicy(make_task(config.task), models.follower(),
                            action_dt=Timing.at(config.rate).policy_period,
                            degradation=Degradation(spell_probability=spells), seed=config.seed)
    if not Path(name).is_file():
        raise BuildError(f"--policy {name!r}: no such checkpoint (built-in: "
                         f"{', '.join(BUILTIN_POLICIES)})")
    if load_checkpoint is None:
        raise BuildError(f"--policy {name!r}: this process cannot load checkpoints")
    return load_checkpoint(Path(name), config.doubt_samples)  # says what is wrong itself


@dataclass
class ControlProcess:
    """A built control process: its session, and the server link and 3D view it has."""

    config: ControlProcessConfig
    session: ControlSession
    link: ServerLink | None = None
    recovered: list[Path] = field(default_factory=list)  # partial episodes kept at start

    def start(self) -> None:
        """Connect to the server (if any): heartbeats and commands begin."""
        if self.link is not None:
            self.link.status.viser_url = self.session.viser_url  # before the first heartbeat
            self.link.start()

    def run(self, on_episode: Callable[[EpisodeResult], None],
            stop: threading.Event | None = None) -> None:
        """Run the episodes, each reported as it ends: ``config.episodes`` of them, or the
        server's until ``stop`` is set."""
        if self.link is None:
            self.session.run(on_episode=on_episode)
            return
        for e in self.session.serve(self.link, stop or threading.Event(), self.config.seed):
            on_episode(e)

    def close(self, drain_seconds: float = 10.0) -> None:
        self.session.close()
        if self.link is not None:
            self.link.close(drain_seconds=drain_seconds)


def check_observation(config: ControlProcessConfig, policy: Policy) -> None:
    """On the robot's buses, only a policy of what the robot has: a "state" policy reads
    object poses that only the simulation knows (the emulated robot stands for the real one
    here, whatever simulation is behind it)."""
    if config.backend == "can" and observation_of(policy) == "state":
        name = config.policy or "this policy"
        raise BuildError(f"{name} observes the simulator's state (object poses), which the "
                         "real robot does not measure: on --backend can, run a policy "
                         "trained with --obs cameras (the wrist cameras and the robot's own "
                         "joints)")


def build_control_process(config: ControlProcessConfig, *, policy: Policy | None = None,
                          operator: OperatorConfig | None = None,
                          load_checkpoint: CheckpointLoader | None = None,
                          episode_seconds: float | None = None, session_id: str = "local",
                          round_id: str | None = None,
                          runner: RunnerConfig | None = None) -> ControlProcess:
    """Build what ``config`` asks for. ``policy``: already loaded, used instead of
    ``config.policy``; ``operator``: the simulated operator's whole config, instead of the
    flags that tune it; ``runner``: the policy runner's whole config (a benchmark's
    replanning and simulated inference latency), instead of ``--chunking``."""
    c = check(config)
    op = operator if operator is not None else operator_config(c)
    if policy is None:
        policy = named_policy(c, load_checkpoint)
    if policy is not None:
        check_observation(c, policy)
    if policy is None and c.operator == "none":
        raise BuildError("episodes without a policy need an operator")
    plant = can_plant(c) if c.backend == "can" else None
    safety = SafetyConfig()
    if plant is not None:
        # A reply lost on a loaded bus is not yet a silent motor: stale readings for 5 cycles
        # (10 ms at 500 Hz) stop the arm, well before the firmware's 25 ms watchdog lets go.
        # The emulated robot shares this interpreter with the host: allow it more.
        safety = SafetyConfig(watchdog_periods=10.0 if plant.sim is not None else 5.0)
    realtime = c.realtime or c.operator in ("keyboard", "server")
    # In real time the policy computes on a thread of its own while the robot executes
    # (the loop never waits for a chunk); in simulated time, at a simulated latency, so a
    # run is deterministic.
    if runner is None:
        runner = RunnerConfig(mode=c.chunking,
                              lockstep=not (realtime or (plant is not None and plant.realtime)))
    run = SimRunConfig(task=c.task, episodes=c.episodes, seed=c.seed, split=c.split,
                       operator=c.operator,
                       realtime=realtime,
                       controller=ControllerConfig(timing=Timing.at(c.rate),
                                                   help_threshold=c.help_threshold,
                                                   safety=safety),
                       image_size=c.cameras, operator_config=op,
                       runner=runner, episode_seconds=episode_seconds)
    bus = InputBus()
    try:
        session = ControlSession(run, policy, None, bus, plant)
    except ValueError as exc:
        if plant is not None:
            plant.close()
        raise BuildError(str(exc)) from None
    out = c.out
    if c.server is not None and out is None:
        out = Path("data/outbox")  # recordings wait here until the server has them
        c = replace(c, out=out)
    process = ControlProcess(c, session)
    try:
        if out is not None:
            recorded_by = {"none": "policy"}.get(c.operator, c.operator)
            process.recovered = session.record_to(out, operator=recorded_by,
                                                  session_id=session_id, round_id=round_id)
        if c.viser is not None:
            from control.view.viser import PortTaken

            try:
                session.attach_view(host=c.viser_host, port=c.viser,
                                    login=_view_login(c, process), public_url=c.viser_url)
            except PortTaken as exc:
                raise BuildError(str(exc)) from None
        if c.server is not None:
            assert out is not None and c.token is not None
            process.link = _link(c, session, bus, out, load_checkpoint)
    except BaseException:
        session.close()
        raise
    return process


def _view_login(c: ControlProcessConfig, process: ControlProcess) -> ViewLogin | None:
    """Who may act in the 3D view: operators the console logs in, when there is a server
    to issue their logins; nobody but the E-stop when the view is served beyond this
    machine with no server; anyone on loopback alone (the person at the machine)."""
    if c.server is not None:
        return ViewLogin(lambda: process.link.view_credentials() if process.link else None)
    if c.viser_host not in ("127.0.0.1", "localhost", "::1") or c.viser_url is not None:
        # A proxy in front (--viser-url) reaches the loopback view from beyond this machine.
        served = c.viser_url or c.viser_host
        return nobody(f"the view is served at {served} with no server to log operators "
                      "in: serve it on 127.0.0.1 alone, or link the control process to a "
                      "server")
    return None


def _link(c: ControlProcessConfig, session: ControlSession, bus: InputBus, out: Path,
          load_checkpoint: CheckpointLoader | None) -> ServerLink:
    """The server link, with policies the console deploys fetched and loaded through it."""
    assert c.server is not None and c.token is not None
    link = ServerLink(c.server, c.token, c.robot_name,
                      "hardware" if c.backend == "can" else "sim", bus, out, task=c.task)
    policies_dir = out / ".policies"

    def fetch_policy(policy_id: str) -> Policy:
        path = link.download_policy(policy_id, policies_dir)
        if load_checkpoint is None:
            raise BuildError("this process cannot load checkpoints")
        policy = load_checkpoint(path, c.doubt_samples)
        check_observation(replace(c, policy=f"policy {policy_id}"), policy)
        return policy

    def load_policy(policy_id: str) -> None:
        session.request_policy(fetch_policy(policy_id), policy_id)
        print(f"policy {policy_id} deployed from the next episode on", file=sys.stderr)

    def replay_episode(episode_id: str) -> None:
        session.replay(fetch_replay(link, session, episode_id, out / ".replays"))
        print(f"episode {episode_id} replays in the 3D view", file=sys.stderr)

    session.policy_loader = fetch_policy
    link.on_load_policy = load_policy
    link.on_replay_episode = replay_episode
    return link


# An episode archive is a few MB at the recorded camera sizes; past this it is no replay.
MAX_REPLAY_BYTES = 1 << 30


def fetch_replay(link: ServerLink, session: ControlSession, episode_id: str, scratch: Path
                 ) -> EpisodeReplay:
    """A stored episode, downloaded and read into a replay for this session's robot; what
    was downloaded is gone once it is read."""
    scratch.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        archive = link.download_episode(episode_id, Path(tmp) / "episode.tar")
        episode = load_episode(unpack_file(archive, Path(tmp) / "episode", MAX_REPLAY_BYTES))
        leader = session.env.sim.leader_robot
        assert leader is not None
        return EpisodeReplay.from_episode(episode_id, episode, session.env.robot, leader)
