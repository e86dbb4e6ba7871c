"""`robocopilot up`: the whole stack on one machine, as supervised child processes.

Applies the migrations to the embedded SQLite (or ROBOCOPILOT_DATABASE_URL), makes sure the
control process, the worker and the console operator have tokens, then runs the server, the
control process on the simulated robot and one training worker. A child that dies is
restarted with backoff, every line it prints is shown with its name in front, and Ctrl-C
stops them all. Starting again resumes with everything the data directory holds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from robocopilot.args import UsageError

if TYPE_CHECKING:
    from server.settings import Settings

TOKENS_FILE = "up-tokens.json"  # tokens of the processes `up` runs (mode 0600)


@dataclass
class Child:
    name: str
    argv: list[str]
    env: dict[str, str]
    process: subprocess.Popen[str] | None = None
    restarts: int = 0
    next_start: float = 0.0
    backoff: float = 1.0
    started_at: float = 0.0
    readers: list[threading.Thread] = field(default_factory=list)
    once: bool = False  # a job with an end: exit status 0 means done, not restart
    done: bool = False
    # The others talk to it (the server): it is stopped once they have let go, so the
    # control process's last uploads and the worker's last report still reach it.
    stops_last: bool = False


class Supervisor:
    def __init__(self, out: TextIO | None = None) -> None:
        self.children: list[Child] = []
        self._lock = threading.Lock()
        self._stopping = False
        self._out = out or sys.stdout

    def say(self, name: str, line: str) -> None:
        with self._lock:
            print(f"[{name:>7}] {line}", file=self._out, flush=True)

    def add(self, child: Child) -> Child:
        self.children.append(child)
        self._start(child)
        return child

    def _start(self, child: Child) -> None:
        child.process = subprocess.Popen(
            child.argv, env=child.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, text=True, bufsize=1, start_new_session=True,
            preexec_fn=_die_with_parent)
        child.started_at = time.monotonic()
        reader = threading.Thread(target=self._pump, args=(child, child.process), daemon=True)
        reader.start()
        child.readers = [reader]
        self.say(child.name, f"started (pid {child.process.pid})")

    def _pump(self, child: Child, process: subprocess.Popen[str]) -> None:
        assert process.stdout is not None
        for line in process.stdout:
            self.say(child.name, line.rstrip())

    def watch(self, until: float | None = None, stop_when_done: bool = False) -> None:
        """Restart children that exit, until `stop()` (or the ``until`` monotonic time, or
        with ``stop_when_done`` once every `once` child has finished)."""
        while not self._stopping and (until is None or time.monotonic() < until):
            once = [c for c in self.children if c.once]
            if stop_when_done and once and all(c.done for c in once):
                return
            now = time.monotonic()
            for child in self.children:
                p = child.process
                if child.done:
                    continue
                if p is not None and child.once and p.poll() == 0:
                    child.done = True
                    self.say(child.name, "finished")
                    continue
                if p is None or p.poll() is None:
                    if p is not None and now - child.started_at > 30:
                        child.backoff = 1.0  # stayed up: a later crash restarts quickly
                    continue
                if child.next_start == 0.0:
                    self.say(child.name, f"exited with {p.returncode}; restarting in "
                                         f"{child.backoff:.0f} s")
                    child.next_start = now + child.backoff
                elif now >= child.next_start:
                    child.restarts += 1
                    child.next_start = 0.0
                    child.backoff = min(30.0, child.backoff * 2)
                    self._start(child)
            time.sleep(0.2)

    def request_stop(self, signum: int = signal.SIGINT, _frame: object = None) -> None:
        """The handler of SIGINT and SIGTERM while the children run: a flag that `watch`
        sees within its poll, never an exception thrown into whatever the supervisor was
        doing (a KeyboardInterrupt there can leave the output lock held, or a child
        half-started, and `up` then never stops)."""
        self._stopping = True

    def stop(self, grace: float = 10.0) -> None:
        """SIGINT to every child but those that stop last, and a wait for them (within
        ``grace``, then SIGKILL); then the same for those that stop last."""
        self._stopping = True
        first = [c for c in self.children if not c.stops_last]
        self._stop_all(first[::-1], grace)  # the autopilot, the worker, control
        self._stop_all([c for c in self.children if c.stops_last], grace)

    def _stop_all(self, children: list[Child], grace: float) -> None:
        for child in children:
            p = child.process
            if p is not None and p.poll() is None:
                _signal_group(p, signal.SIGINT)
        deadline = time.monotonic() + grace
        for child in children:
            p = child.process
            if p is None:
                continue
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(p, signal.SIGKILL)
                try:
                    p.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    self.say(child.name, f"did not die (pid {p.pid}); left behind")
                    continue
            self.say(child.name, f"stopped ({p.returncode})")


def _signal_group(process: subprocess.Popen[str], signum: int) -> None:
    with contextlib.suppress(ProcessLookupError):  # it ended between check and signal
        os.killpg(process.pid, signum)


def _prctl() -> Callable[..., int] | None:
    """libc's prctl, looked up here in the parent: between fork and exec the child may
    take no lock another thread could have held at the fork (the loader's, the import
    system's), so it only calls what is already resolved."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl: Callable[..., int] = ctypes.CDLL(None, use_errno=True).prctl
    return prctl


_PRCTL = _prctl()
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when `up` itself dies, even by SIGKILL (Linux),
    so no server, control process or worker outlives the supervisor that owned it."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, signal.SIGTERM)


def _tokens(settings: object, data_dir: Path) -> tuple[dict[str, str], str | None]:
    """Tokens for the control process (and later workers), made once and kept; the console
    operator's token is made once and printed that one time."""
    from server import manage
    from server.models import Role

    path = data_dir / TOKENS_FILE
    tokens: dict[str, str] = json.loads(path.read_text()) if path.exists() else {}
    fresh_operator = None
    for role, name in ((Role.CONTROL, "control"), (Role.WORKER, "worker"),
                       (Role.OPERATOR, "operator")):
        if name not in tokens:
            tokens[name] = manage.create_token(settings, role, f"up-{name}",  # type: ignore[arg-type]
                                               operator="console operator")
            if name == "operator":
                fresh_operator = tokens[name]
    data_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(tokens))
    path.chmod(0o600)
    return tokens, fresh_operator


def _port_free(host: str, port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        # As a server binds it (uvicorn and viser set SO_REUSEADDR): a port in TIME_WAIT
        # after a stack just stopped is free, one listened on is not.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def _wait_healthy(url: str, timeout: float, cafile: str | None = None) -> bool:
    import ssl

    context = ssl.create_default_context(cafile=cafile) if url.startswith("https") else None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/api/v1/health", timeout=2,
                                        context=context) as r:
                if r.status == 200:
                    return True
        except OSError:
            pass
        time.sleep(0.25)
    return False


def server_args(settings: Settings, insecure: bool) -> list[str]:
    """The stack's `robocopilot server` command line for ``settings``."""
    argv = ["--host", settings.host, "--port", str(settings.port), "--no-access-log"]
    if settings.tls:
        assert settings.tls_certfile is not None and settings.tls_keyfile is not None
        argv += ["--tls-cert", str(settings.tls_certfile), "--tls-key",
                 str(settings.tls_keyfile)]
    if insecure:
        argv.append("--insecure")
    for proxy in settings.forwarded_allow_ips:
        argv += ["--trusted-proxy", proxy]
    return argv


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from server import manage
    from server.settings import Settings

    overrides = {"port": args.port, "host": args.host, "data_dir": args.data_dir,
                 "tls_certfile": args.tls_cert, "tls_keyfile": args.tls_key,
                 "training_presets": args.training_presets,
                 "forwarded_allow_ips": args.trusted_proxy}
    try:
        settings = Settings.model_validate({k: v for k, v in overrides.items()
                                            if v is not None})
    except ValidationError as exc:
        raise UsageError(str(exc)) from None
    problem = manage.exposure_problem(settings, args.insecure)
    if problem is not None:
        raise UsageError(problem)
    if args.tls_ca is not None and not settings.tls:
        raise UsageError("--tls-ca is for --tls-cert and --tls-key")
    if args.autopilot and args.obs == "cameras" and args.no_cameras:
        raise UsageError("--obs cameras teaches on the wrist cameras' recordings: drop "
                         "--no-cameras")
    data_dir = Path(settings.data_dir)
    # Before anything starts: a port in use (a second `up`, say) would otherwise pass the
    # health check on the other stack's server, and the 3D view would move to another port.
    for what, host, port in (("console", settings.host, settings.port),
                             ("3D view", "127.0.0.1", args.viser_port)):
        if not _port_free(host, port):
            raise UsageError(f"the {what}'s port {port} on {host} is in use (another "
                             f"`robocopilot up`?): stop it or choose another "
                             f"{'--port' if what == 'console' else '--viser-port'}")
    manage.db_upgrade(settings)
    tokens, fresh_operator = _tokens(settings, data_dir)
    # The stack's own processes reach the server here: over loopback when it listens on
    # every address, by the name its certificate carries otherwise.
    reach = "127.0.0.1" if settings.host in ("0.0.0.0", "::", "") else settings.host
    url = f"{'https' if settings.tls else 'http'}://{reach}:{settings.port}"
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(data_dir),
           "ROBOCOPILOT_PORT": str(settings.port), "PYTHONUNBUFFERED": "1"}
    if settings.training_presets is not None:
        env["ROBOCOPILOT_TRAINING_PRESETS"] = str(Path(settings.training_presets).resolve())
    server_argv = server_args(settings, args.insecure)
    cafile = None
    if settings.tls:
        # The children trust the certificate (self-signed) or the CA that signed it.
        cafile = str(args.tls_ca or settings.tls_certfile)
        env["SSL_CERT_FILE"] = cafile
    me = [sys.executable, "-m", "robocopilot.cli"]
    sup = Supervisor()
    sup.add(Child("server", [*me, "server", *server_argv], env, stops_last=True))
    if not _wait_healthy(url, 60, cafile):
        sup.stop()
        raise UsageError(f"the server did not come up on {url}")
    cameras = None if args.no_cameras else "{}x{}".format(*args.cameras)
    if cameras is not None:
        from control.sim.backend import offscreen_rendering_problem

        if (problem := offscreen_rendering_problem()) is not None:
            print(f"the wrist cameras are not recorded: {problem}", file=sys.stderr)
            cameras = None
    if args.autopilot and args.obs == "cameras" and cameras is None:
        sup.stop()
        raise UsageError("--obs cameras teaches on the wrist cameras' recordings, and this "
                         "machine cannot render them offscreen")
    sup.add(Child("control", [
        *me, "control", "--task", args.task, "--server", url, "--operator", args.operator,
        "--robot-name", "sim-1", "--out", str(data_dir / "outbox"),
        *(["--cameras", cameras] if cameras else []),
        "--viser", str(args.viser_port),
        *(["--viser-url", args.viser_url] if args.viser_url else [])],
        {**env, "ROBOCOPILOT_CONTROL_TOKEN": tokens["control"]}))
    sup.add(Child("worker", [*me, "worker", "--server", url, "--name", "local-worker",
                             "--workdir", str(data_dir / "worker")],
                  {**env, "ROBOCOPILOT_WORKER_TOKEN": tokens["worker"]}))
    result_file = data_dir / "autopilot" / f"{args.session_name}.json"
    if args.autopilot:
        sup.add(Child("autopilot", [
            *me, "autopilot", "--server", url, "--task", args.task, "--warmup", str(args.warmup),
            "--episodes-per-round", str(args.episodes_per_round),
            "--max-rounds", str(args.max_rounds), "--session-name", args.session_name,
            "--preset", args.preset, "--method", args.method, "--obs", args.obs,
            "--out", str(result_file),
            "--quiet", *(["--no-batched"] if args.no_batched else [])],
            {**env, "ROBOCOPILOT_OPERATOR_TOKEN": tokens["operator"]}, once=True))
    print(f"console:  {url}/", flush=True)
    print(f"3D view:  {args.viser_url or f'http://127.0.0.1:{args.viser_port}'}", flush=True)
    if fresh_operator is not None:
        print(f"operator token (shown once): {fresh_operator}", flush=True)
    else:
        print(f"operator token: in {data_dir / TOKENS_FILE}", flush=True)
    until = time.monotonic() + args.exit_after if args.exit_after else None
    handlers = {s: signal.signal(s, sup.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        sup.watch(until, stop_when_done=args.exit_when_done)
    finally:
        sup.stop()
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
    if args.autopilot and args.exit_when_done:
        return _summary(result_file, args.json)
    return 0


def _summary(result_file: Path, as_json: bool) -> int:
    """The autopilot's session table (and its JSON as the last line with ``as_json``)."""
    from rich.console import Console

    from robocopilot.autopilot import AutopilotResult, RoundRow, table

    if not result_file.is_file():
        print("the autopilot did not finish; nothing to summarise", file=sys.stderr)
        return 1
    data = json.loads(result_file.read_text())
    result = AutopilotResult(data["session_id"], [
        RoundRow(**{**r, "autonomous_success_ci95": tuple(r["autonomous_success_ci95"])})
        for r in data["rows"]], data["final_policy_id"], data["stop_reason"])
    Console(stderr=as_json, width=150).print(table(result))
    if as_json:
        sys.stdout.write(json.dumps(data) + "\n")
        sys.stdout.flush()
    return 0
