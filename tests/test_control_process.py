"""The control process built in one place (`control.process`), and `robocopilot control`'s
flags generated from its config: every documented flag still works, and each bad
combination is refused with one clear line."""

from __future__ import annotations

from pathlib import Path

import pytest

from contract.episode import read_meta
from control.process import (
    BuildError,
    ControlProcessConfig,
    build_control_process,
    check,
)
from robocopilot.control_report import ControlCommand, parse

# Every flag `robocopilot control` has documented, with a value and the field it sets.
DOCUMENTED = [
    (["--backend", "can"], "backend", "can"),
    (["--config", "robot.toml"], "config", Path("robot.toml")),
    (["--log-can", "bus.log"], "log_can", Path("bus.log")),
    (["--emulate"], "emulate", True),
    (["--emulator-timing"], "emulator_timing", True),
    (["--operator", "keyboard"], "operator", "keyboard"),
    (["--operator", "server"], "operator", "server"),
    (["--policy", "scripted-degraded"], "policy", "scripted-degraded"),
    (["--doubt-samples", "4"], "doubt_samples", 4),
    (["--chunking", "rtc"], "chunking", "rtc"),
    (["--help-threshold", "0.2"], "help_threshold", 0.2),
    (["--answer-help"], "answer_help", True),
    (["--operator-epsilon", "0.5"], "operator_epsilon", 0.5),
    (["--operator-patience", "7"], "operator_patience", 7.0),
    (["--episodes", "3"], "episodes", 3),
    (["--seed", "11"], "seed", 11),
    (["--split", "test"], "split", "test"),
    (["--rate", "250"], "rate", 250.0),
    (["--realtime"], "realtime", True),
    (["--out", "data/outbox"], "out", Path("data/outbox")),
    (["--cameras", "96x128"], "cameras", (96, 128)),
    (["--server", "http://127.0.0.1:8420"], "server", "http://127.0.0.1:8420"),
    (["--token", "secret"], "token", "secret"),
    (["--robot-name", "arm-2"], "robot_name", "arm-2"),
    (["--viser", "8081"], "viser", 8081),
    (["--viser-host", "0.0.0.0"], "viser_host", "0.0.0.0"),
    (["--viser-url", "https://lab.example:8443"], "viser_url", "https://lab.example:8443"),
    (["--json"], "json", True),
]


@pytest.mark.parametrize(("flag", "field", "value"), DOCUMENTED)
def test_every_documented_flag_sets_its_field(flag: list[str], field: str, value: object
                                              ) -> None:
    parsed = parse(["--task", "pick", *flag])
    assert getattr(parsed, field) == value
    defaults = ControlCommand(task="pick")
    others = {k for k in vars(defaults) if k != field}
    assert {k: getattr(parsed, k) for k in others} == {k: getattr(defaults, k) for k in others}


def test_the_flags_are_the_configs_fields() -> None:
    documented = {field for _, field, _ in DOCUMENTED} | {"task"}
    assert documented == set(vars(ControlCommand(task="pick")))


def test_a_bad_value_is_refused_while_parsing(capsys: pytest.CaptureFixture[str]) -> None:
    for flag in (["--cameras", "96"], ["--cameras", "4x4"], ["--episodes", "many"],
                 ["--backend", "ros"]):
        with pytest.raises(SystemExit) as exc:
            parse(["--task", "pick", *flag])
        assert exc.value.code == 2
        assert flag[0] in capsys.readouterr().err


@pytest.mark.parametrize(("change", "message"), [
    ({"task": "pik"}, "unknown task 'pik'; choose one of pick, transport, kitchen"),
    ({"operator": "server"}, "--operator server needs --server URL"),
    ({"server": "http://127.0.0.1:1"}, "--server needs a control token"),
    ({"episodes": 0}, "--episodes and --doubt-samples must be at least 1"),
    ({"seed": -1}, "--seed not negative"),
    ({"help_threshold": 0.1}, "--help-threshold needs --doubt-samples 2 or more"),
    ({"rate": 20.0}, "--rate 20 Hz is outside 50..2000 Hz"),
    ({"backend": "can"}, "--backend can needs --config FILE"),
    ({"emulate": True}, "are for --backend can"),
    ({"operator": "keyboard", "operator_patience": 3.0}, "are for the simulated operator"),
    ({"operator_epsilon": float("nan")}, "--operator-epsilon must be a positive number"),
    ({"cameras": (4, 4)}, "--cameras 4x4: out of range 8..2048"),
    ({"viser": 70000}, "--viser 70000: not a TCP port"),
    ({"viser_url": "https://lab.example:8443"}, "--viser-url 'https://lab.example:8443'"),
    ({"viser": 8080, "viser_url": "lab.example:8443"}, "the http(s) address the console"),
    ({"viser": 8080, "viser_url": "https://lab example"}, "the http(s) address the console"),
    ({"log_can": Path("no/such/dir/bus.log"), "backend": "can", "config": Path("x.toml")},
     "no such directory"),
])
def test_what_no_process_could_run_is_refused(change: dict[str, object], message: str,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROBOCOPILOT_CONTROL_TOKEN", raising=False)
    with pytest.raises(BuildError) as exc:
        check(ControlProcessConfig(**{"task": "pick", **change}))  # type: ignore[arg-type]
    assert message in str(exc.value)


def test_the_token_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROBOCOPILOT_CONTROL_TOKEN", "from-env")
    checked = check(ControlProcessConfig(task="pick", server="http://127.0.0.1:1"))
    assert checked.token == "from-env"
    assert "from-env" not in repr(checked)


def test_a_policy_alone_needs_a_policy() -> None:
    with pytest.raises(BuildError, match="episodes without a policy need an operator"):
        build_control_process(ControlProcessConfig(task="pick", operator="none"))


def test_a_checkpoint_that_is_not_there_is_named(tmp_path: Path) -> None:
    missing = tmp_path / "policy.pt"
    with pytest.raises(BuildError, match="no such checkpoint"):
        build_control_process(ControlProcessConfig(task="pick", policy=str(missing)))


def test_the_built_process_runs_and_records_its_episodes(tmp_path: Path) -> None:
    config = ControlProcessConfig(task="pick", policy="scripted", operator="none", rate=250.0,
                                  episodes=2, seed=3, out=tmp_path)
    process = build_control_process(config)
    results = []
    try:
        assert process.link is None and process.recovered == []
        process.run(results.append)
    finally:
        process.close()
    assert [e.seed for e in results] == [3, 4]
    assert all(e.success and e.human_steps == 0 for e in results)
    saved = sorted(p for p in tmp_path.iterdir() if p.is_dir())
    assert len(saved) == 2
    metas = [read_meta(d) for d in saved]
    assert {m.task for m in metas} == {"pick"} and {m.num_steps for m in metas} == {
        e.steps for e in results}


def test_who_may_act_in_the_3d_view_follows_where_it_is_served(tmp_path: Path) -> None:
    """On loopback alone, the person at the machine; beyond it with no server, nobody but
    the E-stop (no one can issue a login); with a server, the operators it logs in."""
    from contract.view_token import ViewTokenError
    from control.process import ControlProcess, _view_login

    local = ControlProcessConfig(task="pick", viser=0)
    assert _view_login(local, ControlProcess(local, None)) is None  # type: ignore[arg-type]
    exposed = ControlProcessConfig(task="pick", viser=0, viser_host="0.0.0.0")
    login = _view_login(exposed, ControlProcess(exposed, None))  # type: ignore[arg-type]
    assert login is not None
    with pytest.raises(ViewTokenError, match="no server to log operators in"):
        login.check("/login/rcv1.anything.at-all")
    proxied = ControlProcessConfig(task="pick", viser=0, viser_url="https://lab.example:8443")
    login = _view_login(proxied, ControlProcess(proxied, None))  # type: ignore[arg-type]
    assert login is not None  # the proxy brings the world to the loopback view
    with pytest.raises(ViewTokenError, match=r"served at https://lab\.example:8443 with no"):
        login.check("/login/rcv1.anything.at-all")
    linked = ControlProcessConfig(task="pick", viser=0, viser_host="0.0.0.0",
                                  server="http://127.0.0.1:1", token="t")
    process = ControlProcess(linked, None)  # type: ignore[arg-type]
    login = _view_login(linked, process)
    assert login is not None
    with pytest.raises(ViewTokenError, match="not registered"):
        login.check("/login/rcv1.anything.at-all")  # the link has not registered yet


def test_the_console_is_told_the_views_address_behind_a_proxy() -> None:
    for url in (None, "https://lab.example:8443"):
        process = build_control_process(ControlProcessConfig(
            task="pick", policy="scripted", operator="none", viser=0, viser_url=url))
        try:
            view = process.session.view
            assert view is not None
            assert process.session.viser_url == (url or f"http://127.0.0.1:{view.port}")
        finally:
            process.close()


def test_in_real_time_the_policy_infers_beside_the_loop_and_chunking_is_chosen() -> None:
    """On the wall clock the loop never waits for a chunk: the policy runs on its thread
    (before, it computed inside the loop's cycle, and the robot waited for it). Simulated
    time keeps its deterministic lockstep. --chunking reaches the runner."""
    for realtime, chunking in ((True, "rtc"), (False, "async")):
        process = build_control_process(ControlProcessConfig(
            task="pick", policy="scripted", operator="none", realtime=realtime,
            chunking=chunking))  # type: ignore[arg-type]
        try:
            runner = process.session.runner
            assert runner is not None
            assert (runner.config.lockstep, runner.config.mode) == (not realtime, chunking)
        finally:
            process.close()
