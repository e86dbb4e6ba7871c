"""`robocopilot autopilot`: the simulated operator teaches a whole session through the server,
pressing what a person presses at the console, in the same order (paper, Algorithm 1), on
the server's own machinery (server.rounds): a session with a training plan, and rounds
that run their episodes and train by themselves.

warm-up round of K demonstrations (runs and closes by itself) → its training from scratch
(enqueued by the server, from the plan's preset) → DAgger round of M episodes with that
policy, in which the simulated operator takes over where the policy goes wrong → closes
and fine-tunes (Continual) or trains from scratch (Batched) by itself → ask the stopping
rule → not yet: the next round with the new policy; stop (or the round limit): train once
more from scratch on all the data (Batched DAgger, the policy to deploy) and finish.

Everything it knows it reads back from the server, so a restarted autopilot picks up its
session where it was: an open round is waited for, a round's training is the job the round
names. The episodes themselves come from the control process (`robocopilot control
--server … --operator simulated`), which runs each start command, records, and uploads.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx

from contract.client import ApiClient
from contract.progress import pace, text_bar
from contract.training_presets import Preset, batched_job_name, round_job_name
from robocopilot.args import UsageError

PROGRESS_EVERY_S = 5.0  # a training job's live line, at most this often

log = logging.getLogger("robocopilot.autopilot")


@dataclass(frozen=True)
class AutopilotConfig:
    task: str = "pick"
    warmup: int = 10  # K
    episodes_per_round: int = 10  # M
    max_rounds: int = 5  # DAgger rounds at most; the stopping rule usually ends sooner
    session_name: str = "autopilot"
    robot: str = "sim-1"
    preset: str = "small"  # the server's training preset (GET /training/presets)
    method: str = "continual"  # after a DAgger round: fine-tune, or "batched" from scratch
    obs: str = "state"  # what the policies observe (learning.config.OBSERVATIONS)
    final_from_scratch: bool = True  # Batched DAgger at the end
    episode_timeout: float = 300.0  # s without the episode showing up: start it again
    poll: float = 0.5


@dataclass(frozen=True)
class RoundRow:
    """A round of the session as the statistics report it (the rows `teach` prints)."""

    index: int
    kind: str
    policy_id: str | None  # the policy that drove (None: demonstrations)
    episodes: int
    trajectories: int  # episodes in the session up to and including this round
    human_fraction: float | None
    interventions_per_episode: float | None
    success: float | None  # with the operator's help
    autonomous_success: float | None  # episodes the policy finished without a take-over
    autonomous_success_ci95: tuple[float, float]
    trained_policy_id: str | None  # the policy trained after this round


@dataclass
class AutopilotResult:
    session_id: str
    rows: list[RoundRow]
    final_policy_id: str | None
    stop_reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"session_id": self.session_id, "rows": [asdict(r) for r in self.rows],
                "final_policy_id": self.final_policy_id, "stop_reason": self.stop_reason}


class Autopilot:
    def __init__(self, client: ApiClient, config: AutopilotConfig,
                 say: Any = print) -> None:
        self.client, self.c, self.say = client, config, say

    # -- REST -------------------------------------------------------------------------------
    def _get(self, path: str, **params: Any) -> Any:
        return self.client.get(path, **params)

    def _post(self, path: str, body: dict[str, Any] | None = None) -> Any:
        return self.client.post(path, body)

    # -- the session --------------------------------------------------------------------------
    def session(self) -> dict[str, Any]:
        presets = {p["name"]: p for p in self._get("/training/presets")}
        if self.c.preset not in presets:
            raise UsageError(f"the server has no training preset {self.c.preset!r}: it has "
                             f"{sorted(presets)}")
        for s in self._get("/sessions"):
            if s["name"] == self.c.session_name and s["task"] == self.c.task:
                return s
        # Judge rounds of M episodes (the default ignores rounds under 5).
        rule = {"min_episodes_per_round": min(5, self.c.episodes_per_round)}
        return self._post("/sessions", {"name": self.c.session_name, "task": self.c.task,
                                        "settings": {"autopilot": asdict(self.c)},
                                        "stopping_rule": rule,
                                        "training": {"preset": self.c.preset,
                                                     "method": self.c.method,
                                                     "obs": self.c.obs}})

    def robot(self, timeout: float = 120.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for r in self._get("/robots"):
                if r["name"] == self.c.robot and r["last_heartbeat_at"] is not None:
                    return r
            time.sleep(self.c.poll)
        raise TimeoutError(f"robot {self.c.robot!r} has not reported to the server")

    def _episodes(self, round_id: str) -> int:
        return len(self._get("/episodes", round_id=round_id))

    def _round(self, round_: dict[str, Any]) -> dict[str, Any]:
        """``round_`` as the server has it now."""
        return next(r for r in self._get(f"/sessions/{round_['session_id']}/rounds")
                    if r["id"] == round_["id"])

    def wait_round(self, robot: dict[str, Any], round_: dict[str, Any]) -> dict[str, Any]:
        """The round, once it has run its episodes and closed (the server runs it)."""
        have, since = self._episodes(round_["id"]), time.monotonic()
        while round_["status"] == "open":
            time.sleep(self.c.poll)
            round_ = self._round(round_)
            now = self._episodes(round_["id"])
            if now > have:
                self.say(f"round {round_['index']} ({round_['kind']}): episode {now}/"
                         f"{round_['target_episodes']}")
                have, since = now, time.monotonic()
            elif time.monotonic() - since > self.c.episode_timeout and round_["status"] == "open":
                # A start the control process lost (it restarted, say): the round waits on an
                # episode that will never come, so its start is sent again.
                self.say(f"round {round_['index']}: no episode after "
                         f"{self.c.episode_timeout:.0f} s; starting it again")
                self._post(f"/robots/{robot['id']}/commands", {"kind": "start_episode",
                           "payload": {"session_id": round_["session_id"],
                                       "round_id": round_["id"],
                                       "policy_id": round_["policy_id"]}})
                since = time.monotonic()
        return round_

    def wait_job(self, job_id: str, name: str) -> str:
        """The policy the training job trains, once it has; its progress as a bar every few
        seconds on the way (it used to be every 25 %: a terminal sat on "queued, 0%" for 7
        minutes of training)."""
        job = self._get(f"/jobs/{job_id}")
        shown, shown_at = "", -math.inf
        while job["status"] not in ("succeeded", "failed", "cancelled"):
            line = (f"training {name}: {text_bar(job['progress'])} {job['progress']:.0%} "
                    f"{job['status']}")
            if (p := pace(job.get("curve") or [])) is not None:
                line += f" · {p.describe()}"
            if line != shown and time.monotonic() - shown_at >= PROGRESS_EVERY_S:
                self.say(line)
                shown, shown_at = line, time.monotonic()
            time.sleep(self.c.poll)
            job = self._get(f"/jobs/{job['id']}")
        if job["status"] != "succeeded":
            raise RuntimeError(f"training job {job['id']} {job['status']}: {job.get('error')}")
        policy_id = str(job["result"]["policy_id"])
        self.say(f"training {name}: done, policy {policy_id[:8]}")
        return policy_id

    def final_policy(self, session: dict[str, Any], last: dict[str, Any]) -> str | None:
        """The policy to deploy: Batched DAgger's, from scratch on everything (the last
        round's own training, on the same episodes, is cancelled: it would only keep the
        worker busy), or Continual DAgger's, the last round's fine-tune."""
        job_id = last["training_job_id"]
        if not self.c.final_from_scratch:
            return None if job_id is None else self.wait_job(
                job_id, round_job_name(session["name"], last["index"]))
        if job_id is not None and self._get(f"/jobs/{job_id}")["status"] in ("queued",
                                                                             "running"):
            self._post(f"/jobs/{job_id}/cancel")
        return self.final_training(session)

    def final_training(self, session: dict[str, Any]) -> str:
        """Batched DAgger's policy: from scratch on all the session's episodes, with the
        settings the session stored when it was planned (the lab may have edited the
        preset since; enqueued once: found by its name after a restart)."""
        name = batched_job_name(session["name"])
        job = next((j for j in self._get("/jobs") if j["session_id"] == session["id"]
                    and j["params"].get("name") == name
                    and j["status"] not in ("cancelled", "failed")), None)
        if job is None:
            plan = session["training"]
            preset = Preset.from_dict(plan["settings"])
            job = self._post("/jobs", {"kind": "from_scratch", "session_id": session["id"],
                                       "params": {**preset.job_params(name=name, finetune=False),
                                                  "obs": plan.get("obs", "state")}})
            self.say(f"training {name}: job {job['id'][:8]} queued")
        return self.wait_job(job["id"], name)

    def run(self) -> AutopilotResult:
        c = self.c
        session = self.session()
        robot = self.robot()
        self.say(f"session {session['name']!r} ({session['id'][:8]}) on robot {robot['name']}"
                 f", training preset {c.preset!r}")
        reason = ""
        while True:
            rounds = self._get(f"/sessions/{session['id']}/rounds")
            if not rounds:
                rounds = [self._post(f"/sessions/{session['id']}/rounds", {
                    "kind": "warmup", "episodes": c.warmup, "robot_id": robot["id"]})]
            current = self.wait_round(robot, rounds[-1])
            dagger_rounds = sum(r["kind"] == "dagger" for r in rounds)
            rec = self._get(f"/sessions/{session['id']}/statistics")["recommendation"]
            if current["kind"] == "dagger" and (rec["stop"] or dagger_rounds >= c.max_rounds):
                reason = rec["reason"] if rec["stop"] else f"{c.max_rounds} DAgger rounds done"
                self.say(f"stopping: {reason}")
                break
            self.say(f"statistics: {rec['reason']}")
            if current["training_job_id"] is None:
                raise RuntimeError(f"round {current['index']} closed without its training "
                                   "(its episodes were all discarded?)")
            policy_id = self.wait_job(current["training_job_id"],
                                      round_job_name(session["name"], current["index"]))
            self._post(f"/sessions/{session['id']}/rounds", {
                "kind": "dagger", "policy_id": policy_id, "episodes": c.episodes_per_round,
                "robot_id": robot["id"]})
        final = self.final_policy(session, current)
        return AutopilotResult(session["id"], self.rows(session, self._trained(session)),
                               final, reason)

    def _trained(self, session: dict[str, Any]) -> dict[int, str]:
        """Round index -> the policy its training trained, as the rounds record it."""
        trained = {}
        for r in self._get(f"/sessions/{session['id']}/rounds"):
            if r["training_job_id"] is not None:
                job = self._get(f"/jobs/{r['training_job_id']}")
                if job["status"] == "succeeded":
                    trained[r["index"]] = str(job["result"]["policy_id"])
        return trained

    def rows(self, session: dict[str, Any], trained: dict[int, str]) -> list[RoundRow]:
        stats = self._get(f"/sessions/{session['id']}/statistics")
        rounds = {r["id"]: r for r in self._get(f"/sessions/{session['id']}/rounds")}
        rows, total = [], 0
        for r in stats["rounds"]:
            s = r["stats"]
            total += s["episodes"]
            auto = s["autonomous_success"]
            demos = r["kind"] == "warmup"  # nobody to take over from
            rows.append(RoundRow(r["index"], r["kind"], rounds[r["round_id"]]["policy_id"],
                                 s["episodes"], total, s["human_step_fraction"],
                                 None if demos else s["interventions_per_episode"],
                                 s["success"]["value"], None if demos else auto["value"],
                                 (auto["low"], auto["high"]), trained.get(r["index"])))
        return rows


def table(result: AutopilotResult) -> Any:
    from rich.table import Table

    t = Table(title=f"autopilot session {result.session_id[:8]} · {result.stop_reason}")
    for col in ("round", "kind", "episodes", "traj.", "op. share", "take-overs/ep",
                "success w/ op.", "autonomous success [95 % CI]", "trained policy"):
        t.add_column(col, justify="right")

    def pct(v: float | None) -> str:
        return "–" if v is None else f"{v:.0%}"

    for r in result.rows:
        low, high = r.autonomous_success_ci95
        t.add_row(str(r.index), r.kind, str(r.episodes), str(r.trajectories),
                  pct(r.human_fraction),
                  "–" if r.interventions_per_episode is None else
                  f"{r.interventions_per_episode:.2f}", pct(r.success),
                  "–" if r.kind == "warmup" else f"{pct(r.autonomous_success)} "
                                                 f"[{low:.0%}–{high:.0%}]",
                  (r.trained_policy_id or "–")[:8])
    return t


def add_commands(sub: Any) -> None:
    from robocopilot.args import add_obs, positive_int

    p = sub.add_parser("autopilot", help="the simulated operator teaches a whole session "
                                         "through the server (as the console would)")
    p.add_argument("--server", required=True)
    p.add_argument("--token", default=os.environ.get("ROBOCOPILOT_OPERATOR_TOKEN"),
                   help="an operator token (default: ROBOCOPILOT_OPERATOR_TOKEN)")
    p.add_argument("--task", default="pick")
    p.add_argument("--warmup", type=positive_int, default=10)
    p.add_argument("--episodes-per-round", type=positive_int, default=10)
    p.add_argument("--max-rounds", type=positive_int, default=5)
    p.add_argument("--session-name", default="autopilot")
    p.add_argument("--robot", default="sim-1", help="the control process's robot name")
    p.add_argument("--preset", default="small",
                   help="the server's training preset after each round (GET /training/presets;"
                        " a lab adds its own with ROBOCOPILOT_TRAINING_PRESETS)")
    p.add_argument("--method", choices=("continual", "batched"), default="continual",
                   help="after a DAgger round: fine-tune its policy, or train from scratch")
    p.add_argument("--no-batched", action="store_true",
                   help="skip the final from-scratch training on all the data")
    add_obs(p)
    p.add_argument("--out", type=Path, help="write the results JSON here")
    p.add_argument("--quiet", action="store_true", help="no table at the end")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=_cmd_autopilot)


def _cmd_autopilot(args: argparse.Namespace) -> int:
    from rich.console import Console

    if not args.token:
        raise UsageError("an operator token is needed: --token or ROBOCOPILOT_OPERATOR_TOKEN")
    config = AutopilotConfig(task=args.task, warmup=args.warmup,
                             episodes_per_round=args.episodes_per_round,
                             max_rounds=args.max_rounds, session_name=args.session_name,
                             robot=args.robot, preset=args.preset, method=args.method,
                             obs=args.obs,
                             final_from_scratch=not args.no_batched)
    err = Console(stderr=True)
    with ApiClient(args.server, args.token) as client:
        try:
            result = Autopilot(client, config, lambda m: err.print(m, highlight=False)).run()
        except httpx.HTTPStatusError as e:
            raise UsageError(f"the server refused {e.request.method} {e.request.url.path}: "
                             f"{e.response.status_code} {e.response.text[:200]}") from None
    data = result.to_dict()
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(data, indent=1))
    if not args.quiet:
        (err if args.json else Console()).print(table(result))
    if args.json:
        sys.stdout.write(json.dumps(data) + "\n")
    return 0
