"""`robocopilot` subcommands. Each imports its part of the system lazily, so a command only
pays for (and only needs) what it uses; nothing imports this module."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from server.settings import Settings


from robocopilot.args import UsageError, add_obs, image_size, port, positive_int, seed


def _cmd_urdf(args: argparse.Namespace) -> int:
    from control.robot import models

    robot = models.leader() if args.leader else models.follower()
    text = models.urdf_string(robot)
    if args.out is None:
        sys.stdout.write(text)
    else:
        models.write_urdf(robot, Path(args.out))
    return 0


def _cmd_expert(args: argparse.Namespace) -> int:
    from robocopilot.expert_report import run

    return run(args)


def _cmd_control(args: argparse.Namespace) -> int:
    from robocopilot.control_report import run

    return run(args.rest)


def _settings(**overrides: object) -> Settings:
    from pydantic import ValidationError

    from server.settings import Settings

    try:
        return Settings.model_validate({k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        raise UsageError(str(exc)) from None


def _cmd_db_upgrade(args: argparse.Namespace) -> int:
    from server.manage import db_upgrade

    db_upgrade(_settings(), args.revision)
    return 0


def _cmd_token_create(args: argparse.Namespace) -> int:
    from sqlalchemy.exc import OperationalError

    from server.manage import create_token, db_upgrade
    from server.models import Role

    settings = _settings()
    try:
        # A data dir not made yet is made and migrated, as the server does when it starts.
        db_upgrade(settings)
        token = create_token(settings, Role(args.role), args.name, args.operator)
    except (OperationalError, OSError) as exc:
        reason = getattr(exc, "orig", None) or exc
        raise UsageError(f"cannot create a token in the database at "
                         f"{settings.redacted_url()}: {reason}") from None
    print(token)
    return 0


def _cmd_server(args: argparse.Namespace) -> int:
    from server.manage import exposure_problem, serve

    settings = _settings(host=args.host, port=args.port, tls_certfile=args.tls_cert,
                         tls_keyfile=args.tls_key, forwarded_allow_ips=args.trusted_proxy)
    problem = exposure_problem(settings, args.insecure)
    if problem is not None:
        raise UsageError(problem)
    if args.processes > 1:
        if not settings.sqlalchemy_url.startswith("postgresql"):
            raise UsageError(f"--processes {args.processes} needs PostgreSQL "
                             "(ROBOCOPILOT_DATABASE_URL): processes on one SQLite file "
                             "cannot hear each other's events")
        settings = _settings(**settings.model_dump(include=settings.model_fields_set),
                             relay_events=True)
    serve(settings, access_log=args.access_log, processes=args.processes)
    return 0


def _cmd_up(args: argparse.Namespace) -> int:
    from robocopilot.up import run

    return run(args)


# Parts of the system that bring their own subcommands: each module has
# `add_commands(sub)` and imports what its commands run only when they run.
COMMAND_MODULES: tuple[str, ...] = ("robocopilot.learning_commands",
                                     "robocopilot.hardware_commands",
                                     "robocopilot.lerobot_commands",
                                     "robocopilot.autopilot",
                                     "robocopilot.experiment_report")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robocopilot", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    urdf = sub.add_parser("urdf", help="print or write the robot's URDF (the model's source)")
    urdf.add_argument("--leader", action="store_true", help="the leader device, not the robot")
    urdf.add_argument("--out", help="write to this file instead of stdout")
    urdf.set_defaults(func=_cmd_urdf)

    expert = sub.add_parser("expert", help="run a task's scripted expert headless and report")
    expert.add_argument("--task", required=True, help="pick, transport or kitchen")
    expert.add_argument("--episodes", type=positive_int, default=10)
    expert.add_argument("--seed", type=seed, default=0, help="first episode's seed")
    expert.add_argument("--split", choices=("train", "test"), default="train",
                        help="train or held-out test placements")
    expert.add_argument("--perturb", action="store_true",
                        help="push an object or an arm once, at a random mid-episode step")
    expert.add_argument("--cameras", type=image_size, metavar="HxW",
                        help="also render both wrist cameras at this size every step")
    expert.add_argument("--json", action="store_true", help="print one JSON object last")
    expert.set_defaults(func=_cmd_expert)

    # Its flags are generated from the control process's config (robocopilot.control_report):
    # everything after `control` goes to that parser, --help included.
    ctl = sub.add_parser("control", add_help=False,
                         help="run the control process headless (simulation or the robot's "
                              "CAN buses); robocopilot control --help lists its flags")
    ctl.set_defaults(func=_cmd_control)

    db = sub.add_parser("db", help="the server's database (ROBOCOPILOT_DATABASE_URL)")
    db_sub = db.add_subparsers(dest="db_command", required=True)
    upgrade = db_sub.add_parser("upgrade", help="apply the schema migrations")
    upgrade.add_argument("--revision", default="head")
    upgrade.set_defaults(func=_cmd_db_upgrade)

    token = sub.add_parser("token", help="API tokens")
    token_sub = token.add_subparsers(dest="token_command", required=True)
    create = token_sub.add_parser("create", help="create a token and print it (only once)")
    create.add_argument("--role", required=True,
                        choices=("admin", "operator", "control", "worker", "viewer"))
    create.add_argument("--name", default="cli", help="what the token is for")
    create.add_argument("--operator", help="the person it belongs to (labels carry the name)")
    create.set_defaults(func=_cmd_token_create)

    srv = sub.add_parser("server", help="run the API server (migrates the database first)")
    srv.add_argument("--host", help="bind address (default 127.0.0.1: loopback only)")
    srv.add_argument("--port", type=port)
    srv.add_argument("--tls-cert", metavar="PEM", help="serve HTTPS with this certificate "
                                                        "(ROBOCOPILOT_TLS_CERTFILE)")
    srv.add_argument("--tls-key", metavar="PEM", help="and its private key "
                                                      "(ROBOCOPILOT_TLS_KEYFILE)")
    srv.add_argument("--insecure", action="store_true",
                     help="serve clear HTTP off loopback (behind a TLS-terminating proxy)")
    srv.add_argument("--trusted-proxy", action="append", metavar="ADDRESS",
                     help="a reverse proxy whose X-Forwarded-For is believed (repeat; "
                          "ROBOCOPILOT_FORWARDED_ALLOW_IPS)")
    srv.add_argument("--processes", type=positive_int, default=1, metavar="N",
                     help="serve as N processes on the one address (PostgreSQL; their live "
                          "events relayed to each other: ROBOCOPILOT_RELAY_EVENTS)")
    srv.add_argument("--no-access-log", dest="access_log", action="store_false",
                     help="no line per request (the robot's polls would flood the log)")
    srv.set_defaults(func=_cmd_server)
    up = sub.add_parser("up", help="the whole stack on this machine: server, control process "
                                   "on the simulated robot (supervised; Ctrl-C stops)")
    up.add_argument("--port", type=port, default=8420, help="console and API port")
    up.add_argument("--host", help="address the console binds to (default 127.0.0.1: "
                                   "loopback only; off loopback needs TLS or --insecure)")
    up.add_argument("--tls-cert", metavar="PEM", help="serve the console over HTTPS with "
                                                      "this certificate")
    up.add_argument("--tls-key", metavar="PEM", help="and its private key")
    up.add_argument("--tls-ca", metavar="PEM",
                    help="the CA that signed --tls-cert, for the stack's own processes "
                         "(default: the certificate itself, self-signed)")
    up.add_argument("--insecure", action="store_true",
                    help="serve clear HTTP off loopback (behind a TLS-terminating proxy)")
    up.add_argument("--trusted-proxy", action="append", metavar="ADDRESS",
                    help="a reverse proxy whose X-Forwarded-For the server believes, so the "
                         "login limiter counts each client behind it on its own")
    up.add_argument("--viser-port", type=port, default=8080, help="3D view port")
    up.add_argument("--viser-url", metavar="URL",
                    help="the 3D view's address as browsers reach it, where a TLS proxy "
                         "serves it (docs/deployment.md); default http://127.0.0.1:PORT")
    up.add_argument("--task", default="pick", help="pick, transport or kitchen")
    up.add_argument("--cameras", type=image_size, metavar="HxW", default=(96, 128),
                    help="the wrist cameras' size in the recordings (replayed on the episode "
                         "page; default 96x128)")
    up.add_argument("--no-cameras", action="store_true",
                    help="record no camera video (the console still shows them live)")
    up.add_argument("--operator", choices=("simulated", "server"), default="simulated",
                    help="who holds the simulated leader when the console starts an episode")
    up.add_argument("--data-dir", help="database, artifacts and recordings "
                                       "(default: ROBOCOPILOT_DATA_DIR or the user data dir)")
    up.add_argument("--exit-after", type=positive_int, metavar="SECONDS",
                    help="stop everything after this long (demos, tests)")
    up.add_argument("--autopilot", action="store_true",
                    help="the simulated operator teaches a whole session by itself")
    up.add_argument("--exit-when-done", action="store_true",
                    help="with --autopilot: stop when the session is taught, print its table")
    up.add_argument("--json", action="store_true",
                    help="with --exit-when-done: the session's results as the last line")
    up.add_argument("--warmup", type=positive_int, default=10, help="autopilot: K")
    up.add_argument("--episodes-per-round", type=positive_int, default=10, help="autopilot: M")
    up.add_argument("--max-rounds", type=positive_int, default=5, help="autopilot")
    up.add_argument("--session-name", default="autopilot", help="autopilot")
    up.add_argument("--training-presets", metavar="TOML",
                    help="the lab's training presets, beside the built-in ones "
                         "(default: ROBOCOPILOT_TRAINING_PRESETS)")
    up.add_argument("--preset", default="small",
                    help="autopilot: the training preset after each round")
    up.add_argument("--method", choices=("continual", "batched"), default="continual",
                    help="autopilot: after a DAgger round, fine-tune or train from scratch")
    up.add_argument("--no-batched", action="store_true",
                    help="autopilot: skip the final from-scratch training on all the data")
    add_obs(up)  # autopilot: what its policies observe
    up.set_defaults(func=_cmd_up)
    for module in COMMAND_MODULES:
        importlib.import_module(module).add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if args.command == "control":
        args.rest = rest  # the control process's own parser reads them
    elif rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    func: Callable[[argparse.Namespace], int] = args.func
    # SIGTERM (docker stop, systemd, a supervisor) stops a command as Ctrl-C does: the
    # control process finishes cleanly, drains its uploads and leaves the robot safe.
    # Commands with their own handling (server, worker) install theirs over this one.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        return func(args)
    except UsageError as exc:
        print(f"robocopilot {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
