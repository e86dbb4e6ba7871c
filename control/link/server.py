"""The control process's link to the server: register, heartbeat with state, take the
operator's commands, and upload finished episodes.

The robot never waits for the server. The link runs on its own thread; commands become
handle presses on the `InputBus` (like any other input) or start requests the session
picks up; finished episodes go to an on-disk outbox and are uploaded with retries, so a
server that is down or restarting loses nothing (uploads are idempotent by content hash),
and a control process restarted later still uploads what its outbox holds.
"""

from __future__ import annotations

import hashlib
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import httpx

from contract.client import ApiClient
from contract.episode import EpisodeError, pack
from control.link import downloads
from control.link.downloads import RejectedError
from control.link.frames import FrameFeed
from control.operators.inputs import Button, InputBus

UPLOADED_MARK = ".uploaded"  # written into an episode dir once the server has it
REJECTED_MARK = ".rejected"  # the server refused it for good: kept, not retried
# Refusals that can pass by themselves: credentials being fixed, a request timeout, the login
# limiter. Not 409: an episode id the server holds with other content stays refused.
RETRIED_REFUSALS = frozenset({401, 403, 408, 429})
_BUTTONS = {"take_over": Button.TAKE_OVER, "release": Button.RELEASE, "estop": Button.ESTOP,
            "stop_episode": Button.SAVE, "mark_correction": Button.MARK_CORRECTION}


@dataclass(frozen=True)
class StartRequest:
    """An operator asked for an episode (the `start_episode` command's payload)."""

    session_id: str
    round_id: str | None
    policy_id: str | None
    issued_by: str


@dataclass
class RobotStatus:
    """What the heartbeat reports (filled in by the control process)."""

    mode: str = "idle"
    in_control: str = "none"
    episode_id: str | None = None
    loop_hz: float | None = None
    alerts: tuple[str, ...] = ()
    viser_url: str | None = None


def state_report(s: RobotStatus, uploads: list[str]) -> dict[str, Any]:
    """The heartbeat: the robot's state as the console shows it, with what the uploads
    have to say."""
    return {"mode": s.mode, "in_control": s.in_control, "episode_id": s.episode_id,
            "loop_hz": s.loop_hz, "alerts": [*s.alerts[-20:], *uploads],
            "viser_url": s.viser_url}


@dataclass(frozen=True)
class LinkConfig:
    heartbeat_period: float = 0.25  # s: the console's live view of the robot
    poll_period: float = 0.1  # s between command polls: a take-over from the console lands
    retry_min: float = 0.5  # s: first retry after the server failed to answer
    retry_max: float = 10.0  # s: backoff cap while the server stays away
    timeout: float = 5.0  # s per request (uploads stream for longer: see `upload_timeout`)
    comms_timeout: float = 2.0  # s without an answer: the server counts as gone (outage.py)
    upload_timeout: float = 120.0
    frame_period: float = 1 / 3  # s between live camera frames to the console


class ServerLink:
    def __init__(self, url: str, token: str, robot_name: str, backend: str, bus: InputBus,
                 outbox: Path, config: LinkConfig | None = None,
                 transport: httpx.BaseTransport | None = None, task: str | None = None
                 ) -> None:
        """``task``: what this process runs, registered with the robot: the server refuses
        episodes for a session of another task."""
        self.config = c = config or LinkConfig()
        self.bus = bus
        self.outbox = outbox
        self.outbox.mkdir(parents=True, exist_ok=True)
        # One attempt per request: the link's own loops retry, with their backoff, so that
        # the comms watch sees a server gone within its timeout.
        self._api = ApiClient(url, token, timeout=c.timeout, read_timeout=None, retries=1,
                              transport=transport)
        self.robot_name, self.backend, self.task = robot_name, backend, task
        self._download_lock = threading.Lock()
        self.robot_id: str | None = None
        self.view_key: str | None = None
        self.status = RobotStatus()
        self.starts: queue.SimpleQueue[StartRequest] = queue.SimpleQueue()
        self.on_load_policy: Callable[[str], None] | None = None
        # A stored episode to play in the 3D view (its id), fetched like a policy.
        self.on_replay_episode: Callable[[str], None] | None = None
        self.connected = False
        self._last_answer = time.monotonic()  # of the state link (heartbeat, commands)
        self.last_error = ""
        self.uploaded: list[str] = []
        self._stop = threading.Event()
        # A Queue, not a SimpleQueue: its count of unfinished tasks covers the upload in
        # flight too, which is what close() waits for.
        self._pending_uploads: queue.Queue[Path] = queue.Queue()
        # Commands that download first (load_policy, replay_episode): (kind, id).
        self._fetches: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
        # What the console is told of the uploads, beside the robot's own alerts: episodes
        # refused for good (kept in the outbox), and uploads failing for now.
        self._refused_uploads: list[str] = []
        self._upload_trouble: str | None = None
        self._threads: list[threading.Thread] = []
        # The wrist cameras, live in the console (never stored by the server).
        self.frames = FrameFeed(self._send_frame, c.frame_period)

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        for path in sorted(self.outbox.iterdir()):
            done = (path / UPLOADED_MARK).exists() or (path / REJECTED_MARK).exists()
            if path.is_dir() and not path.name.startswith(".") and not done:
                self._pending_uploads.put(path)  # left by an earlier run: still to upload
        self._last_answer = time.monotonic()
        # Uploads have a thread of their own: streaming a long episode must never hold up
        # the heartbeat or a take-over / e-stop pressed in the console.
        # So has loading a policy or an episode to replay: a checkpoint download takes
        # seconds, without heartbeats or command polls meanwhile (the comms watch would stop
        # a console-driven robot).
        self._threads = [threading.Thread(target=self._run, name="server-link", daemon=True),
                         threading.Thread(target=self._upload_run, name="server-uploads",
                                          daemon=True),
                         threading.Thread(target=self._fetch_run, name="server-fetches",
                                          daemon=True)]
        for thread in self._threads:
            thread.start()
        self.frames.start()

    def close(self, drain_seconds: float = 0.0) -> None:
        """Stop; with ``drain_seconds``, first give pending uploads that long to land."""
        deadline = time.monotonic() + drain_seconds
        while self._pending_uploads.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.05)
        self._stop.set()
        self.frames.close()
        for thread in self._threads:
            thread.join(timeout=self.config.upload_timeout)
        self._api.close()

    def _send_frame(self, camera: str, jpeg: bytes) -> None:
        if self.robot_id is None or not self.connected:
            raise ConnectionError("not registered with the server yet")
        self._call("PUT", f"/robots/{self.robot_id}/frames/{camera}", content=jpeg,
                   headers={"Content-Type": "image/jpeg"})

    def download_policy(self, policy_id: str, dest_dir: Path) -> Path:
        """The policy's checkpoint, fetched once into ``dest_dir`` (verified by its hash).

        One download at a time: a start command naming the policy that a load command is
        still fetching waits for that download and takes its file. Before, both wrote the
        same partial file and the second found it renamed away ("No such file or
        directory"), so the round's first episode was refused."""
        policy = self._call("GET", f"/policies/{policy_id}").json()
        sha = policy["checkpoint_sha256"]
        with self._download_lock:
            return downloads.checkpoint(self._api, sha, dest_dir / f"{sha}.ckpt",
                                        self.config.upload_timeout)

    def download_episode(self, episode_id: str, target: Path) -> Path:
        """A stored episode's archive (contract.episode.pack), streamed to ``target``."""
        return downloads.episode(self._api, episode_id, target, self.config.upload_timeout)

    def unreachable_for(self) -> float:
        """Seconds since the server last answered the state link (heartbeat and command
        poll, answered every poll period while all is well); grows during a request that
        hangs, not only after it failed."""
        return time.monotonic() - self._last_answer

    def submit_episode(self, episode_dir: Path) -> None:
        """Queue a finished episode (already in the outbox) for upload."""
        self._pending_uploads.put(episode_dir)

    # -- the link thread ----------------------------------------------------------------
    def _run(self) -> None:
        c = self.config
        backoff = c.retry_min
        next_beat = 0.0
        while not self._stop.is_set():
            try:
                if self.robot_id is None:
                    self._register()
                now = time.monotonic()
                # The state report rides on the poll when one is due: one request, not two.
                beat = now >= next_beat
                self._take_commands(report=beat)
                if beat:
                    next_beat = now + c.heartbeat_period
                self.connected, backoff = True, c.retry_min
                self._last_answer = time.monotonic()
                self._stop.wait(c.poll_period)
            except (httpx.HTTPError, ServerError, RejectedError) as exc:
                # A refusal must not end the link either (the thread would be gone for good,
                # and the robot with it from the console): said, and tried again after the
                # backoff. A server that no longer knows this robot (its database was
                # replaced) gets it registered anew.
                if isinstance(exc, RejectedError) and exc.status == 404:
                    self.robot_id = None
                self.connected = False
                self.last_error = f"{type(exc).__name__}: {exc}"
                self._stop.wait(backoff)
                backoff = min(c.retry_max, backoff * 2)

    def _upload_run(self) -> None:
        c = self.config
        backoff = c.retry_min
        while not self._stop.is_set():
            try:
                path = self._pending_uploads.get(timeout=c.poll_period)
            except queue.Empty:
                continue
            try:
                self._upload(path)
                backoff = c.retry_min
                self._upload_trouble = None
            except Exception as exc:  # the thread must outlive any one upload
                # The server away, a refusal that may pass, but also a full disk or memory
                # running out while packing: tried again after the backoff, never dropped.
                self._pending_uploads.put(path)
                self.last_error = f"upload: {type(exc).__name__}: {exc}"
                self._upload_trouble = (
                    f"upload: {self._pending_uploads.qsize()} episode(s) waiting in the "
                    f"outbox, retried: {type(exc).__name__}: {exc}")
                self._stop.wait(backoff)
                backoff = min(c.retry_max, backoff * 2)
            finally:
                self._pending_uploads.task_done()

    def _fetch_run(self) -> None:
        """Load-policy and replay commands, one at a time in the order they came."""
        while not self._stop.is_set():
            try:
                kind, ident = self._fetches.get(timeout=self.config.poll_period)
            except queue.Empty:
                continue
            handler = {"load_policy": self.on_load_policy,
                       "replay_episode": self.on_replay_episode}[kind]
            if handler is None:
                self.refuse(f"{kind} refused: this control process does not take it")
                continue
            try:
                handler(ident)
            except Exception as exc:  # a bad checkpoint or episode must not stop the link
                self.refuse(f"{kind} {ident} failed: {exc}")

    def refuse(self, message: str, mode: str | None = None) -> None:
        """A console command not carried out: an alert in the robot's state, which the
        console shows (a start that did nothing, said nowhere, gets clicked again)."""
        self.last_error = message
        print(message, file=sys.stderr)
        status = self.status
        self.status = replace(status, mode=mode or status.mode,
                              alerts=(*status.alerts, f"refused: {message}")[-20:])

    def _call(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            return self._api.request(method, path, **kwargs)
        except httpx.HTTPStatusError as e:
            status = e.response.status_code
            if status >= 500:
                raise ServerError(f"{method} {path}: {status}") from e
            raise RejectedError(f"{method} {path}: {status} {e.response.text}", status) from e

    def _register(self) -> None:
        out = self._call("POST", "/robots", json={"name": self.robot_name,
                                                  "backend": self.backend,
                                                  "task": self.task}).json()
        self.robot_id = out["id"]
        self.view_key = out.get("view_key")  # checks the 3D view's operator logins

    def view_credentials(self) -> tuple[str, str] | None:
        """The robot's id and view key, once registered (control.view.login)."""
        robot_id, key = self.robot_id, self.view_key
        return (robot_id, key) if robot_id is not None and key is not None else None

    def _take_commands(self, report: bool) -> None:
        """A command poll; with ``report``, the state report in its body."""
        uploads = [*self._refused_uploads[-5:], *filter(None, [self._upload_trouble])]
        body = {"json": state_report(self.status, uploads)} if report else {}
        for command in self._call("POST", f"/robots/{self.robot_id}/commands/next",
                                  **body).json():
            kind, payload = command["kind"], command.get("payload") or {}
            if kind == "start_episode":
                # The session starts the episode (and presses START) when it takes this.
                self.starts.put(StartRequest(str(payload.get("session_id", "")),
                                             payload.get("round_id"), payload.get("policy_id"),
                                             command.get("issued_by", "")))
            elif kind == "load_policy":
                self._fetches.put((kind, str(payload.get("policy_id", ""))))
            elif kind == "replay_episode":
                self._fetches.put((kind, str(payload.get("episode_id", ""))))
            elif kind in _BUTTONS:
                self.bus.press(_BUTTONS[kind], "server", command.get("issued_by", ""))

    def _upload(self, path: Path) -> None:
        try:
            data = pack(path)
        except EpisodeError as exc:  # a recording broken on disk: kept, marked, not retried
            (path / REJECTED_MARK).write_text(f"could not pack: {exc!r}")
            self.last_error = f"upload of {path.name}: could not pack: {exc!r}"
            self._refused_uploads.append(f"upload: episode {path.name} cannot be packed, "
                                         f"kept in the outbox: {exc}")
            return
        try:
            digest = hashlib.sha256(data).hexdigest()
            self._call("POST", "/episodes", params={"sha256": digest}, content=data,
                       headers={"Content-Type": "application/x-tar"},
                       timeout=self.config.upload_timeout)
        except RejectedError as exc:
            if exc.status in RETRIED_REFUSALS:
                raise ServerError(str(exc)) from exc  # may pass later: retried

            # The server refused it for good (bad reference, invalid archive): keep it on
            # disk, marked, so nothing is lost and the next run does not retry forever.
            (path / REJECTED_MARK).write_text(str(exc))
            self.last_error = str(exc)
            self._refused_uploads.append(f"upload: episode {path.name} refused by the server, "
                                         f"kept in the outbox: {exc}")
            return
        (path / UPLOADED_MARK).write_text(digest)
        self.uploaded.append(path.name)


class ServerError(RuntimeError):
    """The server answered 5xx: retried."""
