"""`robocopilot control`: the control process headless, on the simulation or the CAN buses."""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.table import Table

from robocopilot.args import UsageError

if TYPE_CHECKING:
    from control.plant import Plant
    from control.policy import Policy
    from control.sim_operator import OperatorConfig

BUILTIN_POLICIES = ("scripted", "scripted-degraded")


def _checkpoint_policy(path: Path, doubt_samples: int = 1) -> Policy:
    if not path.is_file():
        raise UsageError(f"--policy {str(path)!r}: no such checkpoint (built-in: "
                         f"{', '.join(BUILTIN_POLICIES)})")
    from learning.checkpoint import CheckpointError
    from learning.policy_adapter import load_policy

    try:
        return load_policy(path, doubt_samples=doubt_samples)
    except CheckpointError as exc:
        raise UsageError(f"--policy {str(path)!r}: {exc}") from None


def _can_plant(args: argparse.Namespace) -> Plant:
    from control.hardware.bus import BusFault
    from control.hardware.config import ConfigError, as_virtual, load_config
    from control.hardware.plant import CanPlant, is_emulated
    from control.tasks import make_task
    from control.tasks.env import EnvConfig, TaskEnv
    from control.timing import Timing

    try:
        robot = load_config(args.config)
        # The log names the buses as the config does, so that `can decode --config` reads it.
        log_channels = {b.name: b.channel for b in robot.buses}
        if robot.base is not None:
            log_channels["base"] = robot.base.channel
        if args.emulate:  # channels tagged per process: two emulated robots never meet
            robot = as_virtual(robot, f"{os.getpid()}-{uuid.uuid4().hex[:8]}")
        emulated = is_emulated(robot)
    except ConfigError as exc:
        raise UsageError(f"--config {args.config}: {exc}") from None
    if args.operator == "simulated" and not emulated:
        raise UsageError("--operator simulated needs the emulated robot (every interface "
                         "'virtual'); on the real robot a person holds the leader: "
                         "--operator keyboard or server")
    if args.emulator_timing and not emulated:
        raise UsageError("--emulator-timing is for the emulated robot (interfaces 'virtual')")
    env = TaskEnv(make_task(args.task), EnvConfig(image_size=args.cameras if emulated else None,
                                                  timing=Timing.at(args.rate)),
                  with_leader=True)
    log = Path(args.log_can) if args.log_can else None
    if log is not None and not log.parent.is_dir():
        raise UsageError(f"--log-can {log}: no such directory {log.parent}")
    try:
        # Emulated motors answer from threads of this interpreter, not from their own
        # firmware: give them most of the cycle rather than real hardware's 3 ms.
        return CanPlant(env, robot, log_can=log, log_channels=log_channels,
                        timing=args.emulator_timing,
                        reply_timeout=0.6 / args.rate if emulated else 0.003)
    except (ConfigError, BusFault, OSError) as exc:
        env.sim.close()
        raise UsageError(f"--backend can: {exc}") from None


def _operator_config(args: argparse.Namespace) -> OperatorConfig:
    from control.sim_operator import OperatorConfig

    if args.operator != "simulated" and (args.operator_epsilon is not None
                                         or args.operator_patience is not None):
        raise UsageError("--operator-epsilon and --operator-patience are for the simulated "
                         "operator")
    given = {"epsilon": args.operator_epsilon, "patience": args.operator_patience}
    config = OperatorConfig(answer_help=args.answer_help,
                            **{k: v for k, v in given.items() if v is not None})
    if config.release_epsilon >= config.epsilon:
        raise UsageError(f"--operator-epsilon {config.epsilon:g} must be above the release "
                         f"threshold of {config.release_epsilon:g} rad")
    return config


def run(args: argparse.Namespace) -> int:
    import control  # noqa: F401  (chooses the offscreen GL backend before MuJoCo loads)
    from control.controller import ControllerConfig
    from control.inputs import InputBus
    from control.robot import models
    from control.safety import SafetyConfig
    from control.scripted_policy import Degradation, ExpertPolicy
    from control.server_link import ServerLink
    from control.session import ControlSession, SimRunConfig
    from control.tasks import TASKS, make_task
    from control.timing import Timing

    if args.task not in TASKS:
        raise UsageError(f"unknown task {args.task!r}; choose one of {', '.join(TASKS)}")
    token = args.token or os.environ.get("ROBOCOPILOT_CONTROL_TOKEN")
    if args.operator == "server" and args.server is None:
        raise UsageError("--operator server needs --server URL")
    if args.server is not None and not token:
        raise UsageError("--server needs a control token: --token or ROBOCOPILOT_CONTROL_TOKEN")
    if args.help_threshold is not None and args.doubt_samples < 2:
        raise UsageError("--help-threshold needs --doubt-samples 2 or more (the doubt is "
                         "the spread of several sampled chunks)")
    if not 50 <= args.rate <= 2000:
        raise UsageError(f"--rate {args.rate:g} Hz is outside 50..2000 Hz")
    if args.backend == "can" and args.config is None:
        raise UsageError("--backend can needs --config FILE (config/robocopilot.example.toml "
                         "shows the paper's robot)")
    if args.backend == "sim" and (args.config or args.log_can or args.emulate
                                  or args.emulator_timing):
        raise UsageError("--config, --log-can, --emulate and --emulator-timing are for "
                         "--backend can")
    policy: Policy | None = None
    if args.policy in BUILTIN_POLICIES:
        spells = 0.05 if args.policy == "scripted-degraded" else 0.0
        policy = ExpertPolicy(make_task(args.task), models.follower(),
                              degradation=Degradation(spell_probability=spells), seed=args.seed)
    elif args.policy is not None:
        policy = _checkpoint_policy(Path(args.policy), args.doubt_samples)
    safety = SafetyConfig()
    plant = _can_plant(args) if args.backend == "can" else None
    if plant is not None:
        # A reply lost on a loaded bus is not yet a silent motor: stale readings for 5 cycles
        # (10 ms at 500 Hz) stop the arm, well before the firmware's 25 ms watchdog lets go.
        # The emulated robot shares this interpreter with the host: allow it more.
        safety = SafetyConfig(watchdog_periods=10.0 if plant.sim is not None else 5.0)
    config = SimRunConfig(task=args.task, episodes=args.episodes, seed=args.seed,
                          split=args.split, operator=args.operator,
                          realtime=args.realtime or args.operator in ("keyboard", "server"),
                          controller=ControllerConfig(timing=Timing.at(args.rate),
                                                      help_threshold=args.help_threshold,
                                                      safety=safety),
                          image_size=args.cameras,
                          operator_config=_operator_config(args))
    bus = InputBus()
    try:
        session = ControlSession(config, policy, None, bus, plant)
    except ValueError as exc:
        if plant is not None:
            plant.close()
        raise UsageError(str(exc)) from None
    if args.server is not None and args.out is None:
        args.out = "data/outbox"  # recordings wait here until the server has them
    if args.out is not None:
        for path in session.record_to(Path(args.out), operator=args.operator):
            print(f"recovered partial episode {path.name}", file=sys.stderr)
    if args.viser is not None:
        from control.viser_view import PortTaken

        try:
            view = session.attach_view(host=args.viser_host, port=args.viser)
        except PortTaken as exc:
            session.close()
            raise UsageError(str(exc)) from None
        print(f"3D view: http://{args.viser_host}:{view.port}", file=sys.stderr)
    link = None
    if args.server is not None:
        link = ServerLink(args.server, token or "", args.robot_name,
                          "hardware" if args.backend == "can" else "sim", bus,
                          Path(args.out))
        policies_dir = Path(args.out) / ".policies"

        def fetch_policy(policy_id: str) -> Policy:
            assert link is not None
            return _checkpoint_policy(link.download_policy(policy_id, policies_dir),
                                      args.doubt_samples)

        def load_policy(policy_id: str) -> None:
            session.request_policy(fetch_policy(policy_id), policy_id)
            print(f"policy {policy_id} deployed from the next episode on", file=sys.stderr)

        session.policy_loader = fetch_policy
        link.on_load_policy = load_policy
        link.status.viser_url = session.viser_url  # before the first heartbeat goes out
        link.start()
    if args.operator == "keyboard":
        from control.inputs import keyboard_thread

        keyboard_thread(session.bus)
        print("keys: g start · t take over · r release · s save · d discard · x reset · "
              "space e-stop", file=sys.stderr)
    table = Table(title=f"robocopilot control · {args.task} · {args.backend} · operator "
                        f"{args.operator}"
                        + (f" · policy {args.policy}" if args.policy else " · teleoperation"))
    for col in ("seed", "steps", "human steps", "interventions", "success", "subtasks",
                "sim s", "wall s"):
        table.add_column(col, justify="right")
    rows = []
    err = Console(stderr=True)

    def show(e: object) -> None:
        from control.tasks.evaluation import EpisodeResult

        assert isinstance(e, EpisodeResult)
        rows.append(e)
        err.print(f"episode seed {e.seed}: {'success' if e.success else 'failure'}, "
                  f"{e.steps} steps, {e.human_steps} by the person, "
                  f"{e.interventions} interventions")

    try:
        if link is None:
            session.run(on_episode=show)
        else:
            print(f"serving {args.server} as robot {args.robot_name!r}; Ctrl-C stops",
                  file=sys.stderr)
            stop = threading.Event()
            try:
                for e in session.serve(link, stop, args.seed):
                    show(e)
            except KeyboardInterrupt:
                stop.set()
    finally:
        session.close()
        if link is not None:
            link.close(drain_seconds=10)
    for e in rows:
        table.add_row(str(e.seed), str(e.steps), str(e.human_steps), str(e.interventions),
                      "yes" if e.success else "no", "".join("✓" if s else "·" for s in e.subtasks),
                      f"{e.sim_time:.1f}", f"{e.wall_time:.1f}")
    console = Console()
    console.print(table)
    m = session.metrics()
    pacing = "real time" if config.realtime else "headless, as fast as the CPU allows"
    console.print(
        f"joint loop ({pacing}): {m.cycles} cycles at {1 / m.period_s:.0f} Hz nominal · ran "
        f"{m.achieved_hz:.0f} Hz · jitter p50/p99/max {m.jitter_p50_ms:.3f}/"
        f"{m.jitter_p99_ms:.3f}/{m.jitter_max_ms:.3f} ms · overruns {m.overruns} · compute "
        f"mean/p99/max {m.compute_mean_frac:.0%}/{m.compute_p99_frac:.0%}/"
        f"{m.compute_max_frac:.0%} of the period")
    if args.json:
        out_obj = {
            "task": args.task, "operator": args.operator, "policy": args.policy,
            "episodes": [{"seed": e.seed, "steps": e.steps, "human_steps": e.human_steps,
                          "interventions": e.interventions, "success": e.success,
                          "subtasks": list(e.subtasks), "sim_time": e.sim_time,
                          "wall_time": e.wall_time, "saved": e.saved,
                          "alerts": list(e.alerts)} for e in rows],
            "loop": m.to_dict(),
        }
        sys.stdout.write(json.dumps(out_obj) + "\n")
    return 0
