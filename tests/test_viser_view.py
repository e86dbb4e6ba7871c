"""The Viser view draws the follower, the leader ghost and the proposal, and its buttons
reach the control process through the input bus."""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np
import pytest

from control.operators.inputs import Button, InputBus
from control.robot import models
from control.robot.dynamics import RobotModel
from control.tasks.base import ActionLayout
from control.view.viser import BUTTONS, RobotView


def test_view_poses_the_robots_and_buttons_press_the_handle() -> None:
    bus = InputBus()
    view = RobotView(bus, port=0)
    try:
        assert view.server.get_host() == "127.0.0.1"
        assert not view.proposal_ghost.show_visual  # nothing proposed yet
        robot = models.follower()
        layout = ActionLayout.for_robot(robot)
        q = np.zeros(len(layout.joint_names))
        q[layout.index("left_elbow")] = -1.0
        base = np.array([0.5, -0.2, 0.3])
        chunk = [np.concatenate([q + 0.01 * k, np.zeros(3)]) for k in range(8)]
        leader = np.full(14, -0.1)
        view.update(q, base, leader, chunk, "**POLICY** · policy drives",
                    {"left_wrist": np.zeros((8, 8, 3), np.uint8)})
        # The view's follower sits where our kinematics put it, base pose included.
        kin = RobotModel(robot)
        expected = kin.frame_pose(np.concatenate([q, base]), "left_tcp").translation
        urdf = view.follower._urdf
        got = urdf.get_transform("left_tcp", urdf.base_link)[:3, 3]
        np.testing.assert_allclose(got, expected, atol=1e-6)
        path = view.server.scene._handle_from_node_name.get("/proposal_path/left")
        assert path is not None and path.visible and view.proposal_ghost.show_visual
        # No proposal (a teleoperated episode, between episodes): no ghost standing where
        # the last one was, no stale paths; the next proposal shows them again.
        view.update(q, base, leader, None, "**TELEOP** · human drives")
        assert not path.visible and not view.proposal_ghost.show_visual
        view.update(q, base, leader, chunk, "**POLICY** · policy drives")
        path = view.server.scene._handle_from_node_name["/proposal_path/left"]
        assert path.visible and view.proposal_ghost.show_visual
        for _label, button in BUTTONS:
            for callback in view.buttons[button]._impl.update_cb:
                callback(None)
        pressed = [e.button for e in bus.drain()]
        assert pressed == [b for _l, b in BUTTONS]
        assert set(pressed) >= {Button.TAKE_OVER, Button.RELEASE, Button.ESTOP}
    finally:
        view.close()


def test_a_session_keeps_the_view_live_with_wrist_images() -> None:
    from control.session import ControlSession, SimRunConfig

    session = ControlSession(SimRunConfig(task="pick", image_size=(32, 32), episode_seconds=0.3))
    view = session.attach_view(port=0)
    try:
        assert session.viser_url == f"http://127.0.0.1:{view.port}"
        [summary] = session.run()
        assert summary.steps >= 5
        assert set(view._images) == {c.name for c in models.follower().cameras}
        assert "drives" in view.status.content
        # The task's scene: the floor, the table, the bars and the bin, and not the robot
        # (drawn from its URDF). The bars stand where the simulation has them now.
        nodes = view.server.scene._handle_from_node_name
        scene = {n.split("_", 1)[1] for n in nodes if n.startswith("/scene/")}
        assert {"floor", "table_top", "long_bar_geom", "short_bar_geom", "bin_floor"} <= scene
        assert not scene & view.robot_links
        moving = {g.name.split("_", 1)[1] for g in view.moving_geoms}
        assert {"long_bar_geom", "short_bar_geom"} <= moving and "table_top" not in moving
        data, model = session.plant.sim.data, session.plant.sim.model
        for geom in view.moving_geoms:
            handle = nodes[f"/scene/{geom.name}"]
            np.testing.assert_allclose(handle.position, data.geom_xpos[geom.geom_id],
                                       atol=1e-3)
        bar = model.geom("long_bar_geom").id
        [rest] = [g.position for g in view.moving_geoms if g.geom_id == bar]
        # Where the episode's reset placed it, not where the model left it.
        assert np.linalg.norm(data.geom_xpos[bar] - rest) > 0.01
        # The camera looks at the task's workspace, the table, and the robot beside it.
        table = data.geom_xpos[model.geom("table_top").id]
        base = session.env.observe().base_pose
        torso = np.array([base[0], base[1], 0.8])
        look_at = np.asarray(view.server.initial_camera.look_at)
        apart = np.linalg.norm(table - torso)
        assert np.linalg.norm(look_at - table) < apart and np.linalg.norm(look_at - torso) < apart
    finally:
        session.close()


def test_the_scene_is_every_geom_of_the_task_each_drawable() -> None:
    from control.session import ControlSession, SimRunConfig
    from control.view.scene import SHAPES, geom_poses, mesh, task_geoms

    for task in ("pick", "transport", "kitchen"):
        session = ControlSession(SimRunConfig(task=task, episode_seconds=0.1))
        try:
            model = session.plant.sim.model
            links = frozenset(models.yourdfpy_urdf(session.env.robot).link_map)
            geoms = task_geoms(model, links)
            robot = {model.geom(g).name for g in range(model.ngeom)
                     if model.body(int(model.geom_bodyid[g])).name in links}
            assert robot and not robot & {g.name.split("_", 1)[1] for g in geoms}
            for geom in geoms:
                assert geom.shape in SHAPES.values()
                vertices, faces = mesh(geom)
                assert len(faces) and faces.max() < len(vertices)
                if geom.shape == "box":  # sized as MuJoCo sizes it: half extents
                    np.testing.assert_allclose(np.ptp(vertices, axis=0),
                                               2 * np.array(geom.size), rtol=1e-5)
            data = session.plant.sim.data
            mujoco.mj_forward(model, data)  # a fresh session has stepped nothing yet
            poses = geom_poses(data, geoms)
            for (position, wxyz), geom in zip(poses, geoms, strict=True):
                assert np.all(np.isfinite(position)) and abs(np.linalg.norm(wxyz) - 1) < 1e-6
                if not geom.moves:
                    np.testing.assert_allclose(position, geom.position, atol=1e-9)
        finally:
            session.close()


def test_dragging_a_hand_gizmo_takes_over_and_the_follower_follows() -> None:
    """A person at the console, no leader arm: the 3D view's gizmo teleoperates. Dragging the
    left hand 8 cm up takes over from the policy; IK on the leader and the bilateral law
    bring the follower's hand there; the right hand holds its place."""
    from control.policy.scripted import ExpertPolicy
    from control.robot.dynamics import RobotModel
    from control.session import ControlSession, SimRunConfig
    from control.tasks import make_task

    robot = models.follower()
    session = ControlSession(SimRunConfig(task="pick", operator="server", episode_seconds=3.0),
                         ExpertPolicy(make_task("pick"), robot))
    view = session.attach_view(port=0)
    kin = RobotModel(robot)
    start: dict[str, np.ndarray] = {}
    target: dict[str, np.ndarray] = {}

    def tcp(side: str) -> np.ndarray:
        sim = session.env.sim
        q = np.concatenate([sim.follower.read().position, sim.base.read().pose])
        return kin.frame_pose(q, robot.tcp_frame(side)).translation

    def person(core, t: float) -> None:  # at the policy rate, from the control loop
        if t >= 0.5 and not target:
            assert session.mouse is not None
            start.update(left=tcp("left"), right=tcp("right"))
            target["left"] = start["left"] + np.array([0.0, 0.0, 0.08])
            # Where the view put the gizmo: on the hand, with its orientation.
            gizmo = view.gizmos["left"]
            assert np.allclose(gizmo.position, start["left"], atol=0.03)
            session.mouse.drag("left", target["left"], np.asarray(gizmo.wxyz))

    session.on_status = person
    try:
        assert set(view.gizmos) == {"left", "right"}
        [summary] = session.run()
        assert session.mouse is not None and session.mouse.grabs == 1
        assert summary.interventions == 1 and summary.human_steps > 0
        assert np.linalg.norm(tcp("left") - target["left"]) < 0.02
        assert np.linalg.norm(tcp("right") - start["right"]) < 0.03
    finally:
        session.close()


def _connect(port: int, path: str):
    """A browser's websocket to the view, as Viser's page opens it (its protocol named)."""
    import msgspec
    import viser
    from viser._messages import ViewerCameraMessage
    from websockets.sync.client import connect

    socket = connect(f"ws://127.0.0.1:{port}{path}", open_timeout=30, max_size=None,
                     subprotocols=[f"viser-v{viser.__version__}"])  # type: ignore[list-item]
    # Viser counts a browser as connected once it reports its camera.
    camera = ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(2.0, 0.0, 1.0),
                                 fov=1.0, near=0.01, far=100.0, image_height=480,
                                 image_width=640, look_at=(0.0, 0.0, 0.0),
                                 up_direction=(0.0, 0.0, 1.0))
    socket.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
    return socket


def _click(view: RobotView, button: Button, client_id: int) -> None:
    """What Viser does when that browser clicks the button."""
    from viser._gui_handles import GuiEvent

    handle = view.buttons[button]
    client = view.server.get_clients()[client_id]
    for callback in handle._impl.update_cb:
        callback(GuiEvent(client, client_id, handle))


def _wait_for(predicate, what: str) -> None:
    import time

    end = time.monotonic() + 60
    while not predicate():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_off_loopback_only_a_logged_in_operator_acts_and_anyone_may_stop() -> None:
    """The console opens the view with a login from the server; a browser that reaches the
    port without one watches: its Start and Take over are refused, its E-stop is not."""
    import time

    from contract.view_token import ViewGrant, issue, new_key
    from control.view.login import ViewLogin

    key, robot_id = new_key(), "robot-1"
    bus = InputBus()
    view = RobotView(bus, port=0, login=ViewLogin(lambda: (robot_id, key)))
    try:
        token = issue(key, ViewGrant(robot_id, "ada", time.time() + 300))
        with _connect(view.port, f"/login/{token}"), _connect(view.port, "/"), \
                _connect(view.port, f"/login/{issue(new_key(), ViewGrant(robot_id, 'eve', 9e9))}"):
            _wait_for(lambda: len(view.server.get_clients()) == 3, "three browsers")
            operator = next(i for i, who in view.gate.operators.items() if who == "ada")
            assert list(view.gate.operators.values()) == ["ada"]  # eve's was forged
            strangers = [i for i in view.server.get_clients() if i != operator]
            for stranger in strangers:
                _click(view, Button.START, stranger)
                _click(view, Button.TAKE_OVER, stranger)
            assert bus.drain() == []
            _click(view, Button.ESTOP, strangers[0])
            _click(view, Button.START, operator)
            assert [e.button for e in bus.drain()] == [Button.ESTOP, Button.START]
        _wait_for(lambda: not view.gate.operators, "the login to end with its connection")
    finally:
        view.close()


def test_the_login_path_is_read_from_viser_connections() -> None:
    """The view reads the websocket's path from Viser's connection object, which Viser has
    no public way to: if a Viser release moves it, this says so (nobody could log in)."""
    view = RobotView(InputBus(), port=0)
    try:
        with _connect(view.port, "/login/some-token"):
            _wait_for(lambda: len(view.server.get_clients()) == 1, "the browser")
            [client_id] = view.server.get_clients()
            assert view._websocket_path(client_id) == "/login/some-token"
    finally:
        view.close()


def test_a_stored_episode_replays_in_the_view_under_a_scrubber_and_live_comes_back(
        tmp_path) -> None:
    """A recorded episode (the expert as the policy, a simulated operator beside it) plays
    in the view: at each step the scrubber goes to, the follower stands where it was
    recorded, the proposal's ghost shows what was proposed, and the status says who drove.
    Play runs it to its end; the next episode's first update brings the live robot back."""
    from contract.episode import load_episode
    from control.policy.scripted import ExpertPolicy
    from control.session import ControlSession, SimRunConfig
    from control.session.config import ReplayRefused
    from control.tasks import make_task
    from control.view.replay import EpisodeReplay, ReplayError

    robot = models.follower()
    session = ControlSession(SimRunConfig(task="pick", episode_seconds=1.0),
                             ExpertPolicy(make_task("pick"), robot))
    session.record_to(tmp_path, operator="simulated")
    view = session.attach_view(port=0)
    try:
        [first] = session.run()
        episode = load_episode(first.saved)
        replay = EpisodeReplay.from_episode("ep-1", episode, robot, models.leader())
        assert replay.num_steps == episode.meta.num_steps >= 10
        view.replay(replay)
        nodes = view.server.scene._handle_from_node_name
        bars = [nodes[f"/scene/{g.name}"] for g in view.moving_geoms]
        assert bars and not any(b.visible for b in bars)  # where the sim has them now
        panel = view._replay.slider  # the panel's scrubber
        kin = RobotModel(robot)
        steps = episode.steps
        for step in (0, replay.num_steps // 2, replay.num_steps - 1):
            panel.value = step
            q = np.concatenate([steps["follower_position"][step], steps["base_pose"][step]])
            np.testing.assert_allclose(_tcp(view), kin.frame_pose(q, "left_tcp").translation,
                                       atol=1e-5)
            assert f"step {step + 1} of {replay.num_steps}" in view.status.content
            drove = {1: "the policy", 2: "the human"}.get(int(steps["source"][step]), "nobody")
            assert f"{drove} drove" in view.status.content
            assert view.proposal_ghost.show_visual == bool(
                np.isfinite(steps["proposal"][step]).all())
        panel.value = 0
        view._replay.toggle()  # Play, as the panel's button does
        _wait_for(lambda: f"step {replay.num_steps} of" in view.status.content,
                  "the replay to play to its end")
        assert not view._replay.clock.playing and view._replay.play.label == "Play"
        # A robot of another build cannot replay it.
        with pytest.raises(ReplayError, match="another robot"):
            EpisodeReplay.from_episode("ep-1", episode, models.leader(), models.leader())
        # The next episode: the live robot, the Replay panel gone, the objects back; a
        # replay asked for while it runs is refused.
        refusals: list[str] = []

        def replay_now(core, t: float) -> None:
            if not refusals:
                with pytest.raises(ReplayRefused, match="an episode is running") as refused:
                    session.replay(replay)
                refusals.append(str(refused.value))

        session.on_status = replay_now
        session.config = replace(session.config, seed=1)
        session.run()
        assert refusals
        assert view.replaying is None and all(b.visible for b in bars)
        assert "REPLAY" not in view.status.content
        sim = session.env.sim
        now = np.concatenate([sim.follower.read().position, sim.base.read().pose])
        np.testing.assert_allclose(_tcp(view), kin.frame_pose(now, "left_tcp").translation,
                                   atol=0.02)
    finally:
        session.close()


def _tcp(view: RobotView) -> np.ndarray:
    urdf = view.follower._urdf
    return urdf.get_transform("left_tcp", urdf.base_link)[:3, 3]


def test_a_replayed_step_shows_the_proposals_ahead_up_to_the_first_gap() -> None:
    """The hands' paths at step k are the proposals of steps k.. (the chunk the policy was
    executing), cut at the first step with nothing proposed, none where k has none."""
    from control.view.replay import PATH_STEPS, EpisodeReplay

    n, joints, size = 30, 3, 6
    proposal = np.tile(np.arange(n, dtype=np.float64)[:, None], (1, size))
    proposal[12:15] = np.nan  # a take-over: nothing proposed
    source = np.where(np.isnan(proposal[:, 0]), 2, 1)
    replay = EpisodeReplay("e", 10, np.zeros((n, joints)), np.zeros((n, 3)),
                           np.zeros((n, 2)), proposal, source)
    assert [a[0] for a in replay.frame(0).chunk] == list(range(PATH_STEPS))
    assert [a[0] for a in replay.frame(9).chunk] == [9, 10, 11]
    assert replay.frame(12).chunk is None and replay.frame(12).drove == "the human"
    assert len(replay.frame(n - 2).chunk) == 2
    assert np.array_equal(replay.frame(99).follower, replay.follower[n - 1])
    assert "step 30 of 30" in replay.describe(99) and "step 1 of 30" in replay.describe(-5)
