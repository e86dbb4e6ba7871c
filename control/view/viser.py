"""Viser 3D view of the robot: the follower live, the leader's command as a translucent
ghost, the policy's proposal as a second ghost with the hands' paths over its action chunk,
and the handle's buttons, which push into the same `InputBus` as every other input. In
simulation with a person at the console, a gizmo per hand teleoperates with the mouse
(`control.operators.mouse`).

Updated from the control process at the policy rate (never from the joint loop). Binds to
127.0.0.1 unless told otherwise; served beyond it, its actions need an operator's login
(control.view.login), all but the E-stop.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from control.operators.inputs import Button, InputBus
from control.robot import models
from control.robot.description import ARM_SIDES, RobotDescription
from control.robot.dynamics import RobotModel
from control.tasks.base import ActionLayout
from control.view.login import ViewGate, ViewLogin
from control.view.replay import EpisodeReplay
from control.view.replay_panel import ReplayPanel
from control.view.scene import SceneGeom
from control.view.scene_nodes import SceneNodes

if TYPE_CHECKING:
    from control.operators.mouse import MouseOperator
    from control.view.gizmos import HandGizmos

BUTTONS = (("Start", Button.START), ("Take over", Button.TAKE_OVER),
           ("Recovered", Button.MARK_CORRECTION), ("Release", Button.RELEASE),
           ("Save", Button.SAVE), ("Discard", Button.DISCARD), ("Reset", Button.RESET),
           ("E-STOP", Button.ESTOP))
_PATH_COLORS = {"left": (40, 120, 255), "right": (255, 120, 40)}
TORSO_HEIGHT = 0.8  # m: where the camera takes the robot to be, over its base


class PortTaken(OSError):
    """The port the 3D view was asked to serve on is in use."""


class RobotView:
    def __init__(self, bus: InputBus, robot: RobotDescription | None = None,
                 host: str = "127.0.0.1", port: int = 8080,
                 login: ViewLogin | None = None) -> None:
        """``login``: who may act (control.view.login); None, anyone who reaches the port,
        for a view on loopback alone."""
        import viser
        from viser.extras import ViserUrdf

        self.robot = robot or models.follower()
        self.layout = ActionLayout.for_robot(self.robot)
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if port and self.server.get_port() != port:
            # Viser moves to the next free port by itself: a console would then show another
            # process's view (a second stack's, say) under this robot's name.
            moved = self.server.get_port()
            self.server.stop()
            raise PortTaken(f"the 3D view's port {port} is taken (another control process, "
                            f"or a second `robocopilot up`?); viser would have moved to "
                            f"{moved}: choose a free --viser port")
        # The robot and its workspace from the front left, z up, left of the view's panel.
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.server.initial_camera.position = (2.8, 0.9, 1.7)
        self.server.initial_camera.look_at = (0.4, 0.9, 0.8)
        urdf = models.yourdfpy_urdf(self.robot)
        self.robot_links = frozenset(urdf.link_map)  # drawn from the URDF, not the scene
        self.follower = ViserUrdf(self.server, urdf, root_node_name="/follower")
        self.leader_ghost = ViserUrdf(self.server, models.yourdfpy_urdf(self.robot),
                                      root_node_name="/leader_ghost",
                                      mesh_color_override=(0.3, 0.8, 0.4, 0.35))
        self.proposal_ghost = ViserUrdf(self.server, models.yourdfpy_urdf(self.robot),
                                        root_node_name="/proposal_ghost",
                                        mesh_color_override=(0.3, 0.5, 1.0, 0.3))
        self._order = list(self.follower.get_actuated_joint_names())
        self._kin = RobotModel(self.robot)
        self.gate = ViewGate(login)
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(lambda client: self.gate.disconnect(client.client_id))
        self._live_status = "**mode** —"
        self.status = self.server.gui.add_markdown(self._live_status)
        self.buttons: dict[Button, Any] = {}
        for label, button in BUTTONS:
            handle = self.server.gui.add_button(label)
            handle.on_click(self._press_cb(bus, button))
            self.buttons[button] = handle
        self._images: dict[str, object] = {}
        self._path_handles: dict[str, Any] = {}  # the proposal's hand paths, per arm
        self._proposal_shown = True
        self.show_proposal(False)  # nothing proposed yet
        self.bus = bus
        self.hands: HandGizmos | None = None  # with a person at the view
        self.scene = SceneNodes(self.server)  # the task's floor, furniture and objects
        # Light from above and the front: the default, from the camera alone, washes the
        # robot's greys out to white.
        self.server.scene.add_light_directional("/lights/key", intensity=1.6,
                                                position=(2.0, -1.0, 3.0))
        self.server.scene.add_light_hemisphere("/lights/fill", intensity=0.6)
        # The live robot as last drawn, to go back to after a replay; the replay's thread
        # and the control thread draw under one lock.
        self._drawing = threading.RLock()
        self._live: tuple[np.ndarray, np.ndarray, np.ndarray | None,
                          list[np.ndarray] | None] | None = None
        self._replay: ReplayPanel | None = None

    def add_scene(self, geoms: list[SceneGeom]) -> None:
        """The task's floor, furniture and objects (control.view.scene.task_geoms), and the
        camera on its workspace; the moving ones follow each ``update``'s ``scene``."""
        self.scene.add(geoms)

    def _connected(self, client: Any) -> None:
        # Only a watcher is told (the console says who is logged in): a notice over the
        # scene on every login covered the view an operator opened it for.
        refused = self.gate.connect(client.client_id, self._websocket_path(client.client_id))
        if refused is not None:
            client.add_notification("3D view", refused, auto_close_seconds=8.0, color="yellow")

    def _websocket_path(self, client_id: int) -> str | None:
        """The path the browser's websocket asked for, where the console puts the login.
        Viser keeps it on the connection but has no public way to it: if that changes, no
        one logs in (refused, not let through), and tests/test_viser_view.py says so."""
        connection = getattr(self.server._websock_server, "_live_connections", {}).get(client_id)
        request = getattr(connection, "request", None)
        return getattr(request, "path", None)

    def _allowed(self, event: Any, estop: bool = False) -> bool:
        client_id = getattr(event, "client_id", None)
        if self.gate.may_act(client_id, estop):
            return True
        client = getattr(event, "client", None)
        if client is not None:
            client.add_notification("Not logged in", "Open the 3D view from the console as "
                                    "an operator to act; the E-stop works for anyone.",
                                    auto_close_seconds=6.0, color="red")
        return False

    def _press_cb(self, bus: InputBus, button: Button) -> Callable[[object], None]:
        def cb(event: object) -> None:
            if self._allowed(event, estop=button is Button.ESTOP):
                bus.press(button, "viser")

        return cb

    def add_gizmos(self, operator: MouseOperator) -> None:
        """A transform gizmo per hand and a trigger slider per gripper, for ``operator``
        (control.view.gizmos)."""
        from control.view.gizmos import HandGizmos

        self.hands = HandGizmos(self, operator)

    @property
    def gizmos(self) -> dict[str, Any]:
        """The hands' gizmos, by arm side (none without a person at the view)."""
        return self.hands.handles if self.hands is not None else {}

    @property
    def moving_geoms(self) -> list[SceneGeom]:
        """The scene's geoms whose poses ``update`` takes, in its order."""
        return self.scene.moving_geoms

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def _cfg(self, joints: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
        """Viser's joint order from our follower joints + base pose."""
        values = dict(zip(self.layout.joint_names, joints, strict=True))
        values.update(zip([b.name for b in self.robot.base or ()], base_pose, strict=True))
        return np.array([values[n] for n in self._order])

    def update(self, follower: np.ndarray, base_pose: np.ndarray, leader_arm: np.ndarray | None,
               proposal_chunk: Sequence[np.ndarray] | None, status: str,
               images: dict[str, np.ndarray] | None = None,
               scene: Sequence[tuple[np.ndarray, tuple[float, float, float, float]]] | None = None
               ) -> None:
        """``follower``: joint positions (action layout); ``leader_arm``: leader joints
        (both arms); ``proposal_chunk``: the policy's upcoming actions (action layout);
        ``scene``: where the scene's moving geoms are (``moving_geoms``' order). A replay
        ends here: the robot is live again."""
        if self._replay is not None:
            self.end_replay()
        with self._drawing:
            self._live = (follower, base_pose, leader_arm,
                          list(proposal_chunk) if proposal_chunk is not None else None)
            self._draw(follower, base_pose, leader_arm, proposal_chunk)
            self.scene.pose(scene, (float(base_pose[0]), float(base_pose[1]), TORSO_HEIGHT))
            if self.hands is not None:
                self.hands.follow(np.concatenate([follower, base_pose]))
            self.say(status)
            for name, image in (images or {}).items():
                handle = self._images.get(name)
                if handle is None:
                    self._images[name] = self.server.gui.add_image(image, label=name)
                else:
                    handle.image = image  # type: ignore[attr-defined]

    def say(self, status: str) -> None:
        """The live robot's status line (kept under a replay, and shown again after it)."""
        with self._drawing:
            self._live_status = status
            if self._replay is None:
                self.status.content = status

    def _draw(self, follower: np.ndarray, base_pose: np.ndarray, leader_arm: np.ndarray | None,
              proposal_chunk: Sequence[np.ndarray] | None) -> None:
        """The three robots: the follower, the leader's ghost, the proposal's ghost."""
        self.follower.update_cfg(self._cfg(follower, base_pose))
        if leader_arm is not None:
            ghost = follower.copy()
            arm = [self.layout.index(n) for s in ARM_SIDES for n in self.robot.arm_joint_names(s)]
            ghost[arm] = leader_arm
            self.leader_ghost.update_cfg(self._cfg(ghost, base_pose))
        proposed = proposal_chunk is not None and len(proposal_chunk) > 0 and bool(
            np.all(np.isfinite(proposal_chunk[-1])))
        if proposed:
            assert proposal_chunk is not None
            joints = len(self.layout.joint_names)
            end = np.asarray(proposal_chunk[-1])[:joints]
            self.proposal_ghost.update_cfg(self._cfg(end, base_pose))
            self._paths(proposal_chunk, base_pose)
        self.show_proposal(proposed)

    # -- replaying a stored episode -------------------------------------------------------
    @property
    def replaying(self) -> EpisodeReplay | None:
        # Under the drawing lock: a replay is there once its panel and first step are drawn
        # (a reader between the two saw a replay under the live status line).
        with self._drawing:
            return self._replay.replay if self._replay is not None else None

    def replay(self, replay: EpisodeReplay) -> None:
        """Play ``replay`` in place of the live robot, in a Replay panel (control.view.
        replay_panel); the scene's moving objects are hidden meanwhile (they are where the
        simulation has them now, not where the episode had them)."""
        self.end_replay()
        with self._drawing:
            self._replay = ReplayPanel(self, replay)
            self.scene.show_moving(False)
            self._replay.show(0)

    def end_replay(self) -> None:
        """Back to the live robot, as it was last drawn."""
        with self._drawing:
            panel, self._replay = self._replay, None
            if panel is None:
                return
            panel.close()
            self.scene.show_moving(True)
            if self._live is not None:
                self._draw(*self._live)
            self.status.content = self._live_status

    def _paths(self, chunk: Sequence[np.ndarray], base_pose: np.ndarray) -> None:
        joints = len(self.layout.joint_names)
        for side in ARM_SIDES:
            points = []
            for action in chunk:
                q = np.concatenate([np.asarray(action)[:joints], base_pose])
                points.append(self._kin.frame_pose(q, self.robot.tcp_frame(side)).translation)
            if len(points) >= 2:
                pts = np.array(points)
                self._path_handles[side] = self.server.scene.add_line_segments(
                    f"/proposal_path/{side}", np.stack([pts[:-1], pts[1:]], axis=1),
                    colors=_PATH_COLORS[side], thickness=0.006)

    def show_proposal(self, shown: bool) -> None:
        """The proposal ghost and paths only while a policy proposes: otherwise the ghost
        would stand at its last pose (at first the origin, where a robot that has driven off
        has left it) and the paths would show a proposal nobody makes any more."""
        if shown == self._proposal_shown:
            return
        self._proposal_shown = shown
        self.proposal_ghost.show_visual = shown
        for handle in self._path_handles.values():
            handle.visible = shown

    def close(self) -> None:
        self.server.stop()
