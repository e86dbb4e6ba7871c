"""The robot description loads in MuJoCo, Pinocchio and Viser, and the three agree."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from control.robot import description, models
from control.robot.description import ARM_SIDES, RobotDescription

ROBOTS = {"follower": models.follower(), "leader": models.leader()}


def _random_config(robot: RobotDescription, rng: np.random.Generator) -> dict[str, float]:
    return {
        name: rng.uniform(max(lim.lower, -3.0), min(lim.upper, 3.0))
        for name, lim in robot.joint_limits().items()
    }


def _mujoco_at(robot: RobotDescription, q: dict[str, float]) -> tuple[mujoco.MjModel,
                                                                      mujoco.MjData]:
    model = models.mujoco_spec(robot).compile()
    data = mujoco.MjData(model)
    for name, value in q.items():
        data.qpos[model.joint(name).qposadr[0]] = value
        if name.endswith("_gripper"):
            data.qpos[model.joint(f"{name}_mimic").qposadr[0]] = value
    mujoco.mj_forward(model, data)
    return model, data


def _pinocchio_q(model: pin.Model, q: dict[str, float]) -> np.ndarray:
    out = pin.neutral(model)
    for jid in range(1, model.njoints):
        name = model.names[jid]
        out[model.joints[jid].idx_q] = q[name.removesuffix("_mimic")]
    return out


def test_follower_has_the_papers_numbers() -> None:
    robot = models.follower()
    assert len(robot.actuated_joint_names) == 20  # 2×7 arm + 2 grippers + torso + 3 base
    assert robot.arm.reach == pytest.approx(0.572)
    assert robot.arm.mass == pytest.approx(4.6)
    upper = sum(j.offset for j in robot.arm.joints[1:4])
    lower = sum(j.offset for j in robot.arm.joints[4:])
    assert (upper, lower) == (pytest.approx(0.279), pytest.approx(0.252))
    torques = [j.actuator.peak_torque for j in robot.arm.joints]
    assert torques == [20, 20, 12, 12, 3, 3, 3]
    assert robot.mount_roll == pytest.approx(math.radians(45))
    assert robot.arm.gripper is not None and robot.arm.gripper.grip_force == 25.0
    assert [c.side for c in robot.cameras] == ["left", "right"]


def test_leader_is_a_70_percent_replica_with_unscaled_wrist() -> None:
    robot, follower = models.leader(), models.follower()
    upper = sum(j.offset for j in robot.arm.joints[1:4])
    lower = sum(j.offset for j in robot.arm.joints[4:])
    assert (upper, lower) == (pytest.approx(0.195), pytest.approx(0.191))
    assert robot.arm.joints[-1].offset == pytest.approx(description.WRIST_SPACING)
    assert robot.arm.mass == pytest.approx(2.6)
    assert robot.arm_joint_names("left") == follower.arm_joint_names("left")
    assert [j.actuator for j in robot.arm.joints] == [j.actuator for j in follower.arm.joints]


@pytest.mark.parametrize("which", ROBOTS)
def test_joint_names_order_and_limits_agree(which: str) -> None:
    robot = ROBOTS[which]
    limits = robot.joint_limits()
    model = models.mujoco_spec(robot).compile()
    mj_names = [model.joint(i).name for i in range(model.njnt)]
    pm = models.pinocchio_model(robot)
    pin_names = [n for n in list(pm.names)[1:] if not n.endswith("_mimic")]
    assert pm.nq == len(limits)  # the mimic finger is no coordinate
    urdf = models.yourdfpy_urdf(robot)
    # One kinematic order for all three (depth first), mimic fingers aside.
    assert [n for n in mj_names if not n.endswith("_mimic")] == pin_names
    assert list(urdf.actuated_joint_names) == pin_names
    assert sorted(pin_names) == sorted(limits)
    for name, lim in limits.items():
        jid = pm.getJointId(name)
        idx = pm.joints[jid].idx_q
        assert (pm.lowerPositionLimit[idx], pm.upperPositionLimit[idx]) == pytest.approx(
            (lim.lower, lim.upper))
        assert pm.effortLimit[pm.joints[jid].idx_v] == pytest.approx(lim.effort)
        assert tuple(model.joint(name).range) == pytest.approx((lim.lower, lim.upper))
        ujoint = urdf.joint_map[name]
        assert (ujoint.limit.lower, ujoint.limit.upper) == pytest.approx((lim.lower, lim.upper))
        assert ujoint.limit.effort == pytest.approx(lim.effort)


@pytest.mark.parametrize("which", ROBOTS)
def test_frame_poses_agree_for_random_configurations(which: str) -> None:
    robot = ROBOTS[which]
    rng = np.random.default_rng(7)
    pm = models.pinocchio_model(robot)
    pd = pm.createData()
    urdf = models.yourdfpy_urdf(robot)
    frames = [robot.tcp_frame(s) for s in ARM_SIDES] + [f"{c.name}_camera" for c in robot.cameras]
    root = urdf.base_link
    for _ in range(20):
        q = _random_config(robot, rng)
        _, data = _mujoco_at(robot, q)
        pin.framesForwardKinematics(pm, pd, _pinocchio_q(pm, q))
        urdf.update_cfg(np.array([q[n] for n in urdf.actuated_joint_names]))
        for frame in frames:
            mj = data.body(frame)
            pose = pd.oMf[pm.getFrameId(frame)]
            viser_pose = urdf.get_transform(frame, root)
            np.testing.assert_allclose(mj.xpos, pose.translation, atol=1e-6)
            np.testing.assert_allclose(viser_pose[:3, 3], pose.translation, atol=1e-6)
            np.testing.assert_allclose(mj.xmat.reshape(3, 3), pose.rotation, atol=1e-6)
            np.testing.assert_allclose(viser_pose[:3, :3], pose.rotation, atol=1e-6)


@pytest.mark.parametrize("which", ROBOTS)
def test_pinocchio_gravity_matches_mujoco_bias_at_rest(which: str) -> None:
    robot = ROBOTS[which]
    rng = np.random.default_rng(3)
    pm = models.pinocchio_model(robot, mimic=False)  # every MuJoCo dof is a coordinate
    pd = pm.createData()
    for _ in range(10):
        q = _random_config(robot, rng)
        model, data = _mujoco_at(robot, q)
        g = pin.computeGeneralizedGravity(pm, pd, _pinocchio_q(pm, q))
        for jid in range(1, pm.njoints):
            dof = model.joint(pm.names[jid]).dofadr[0]
            assert g[pm.joints[jid].idx_v] == pytest.approx(data.qfrc_bias[dof], abs=1e-9)


def test_continuous_payload_at_full_reach_stays_within_the_shoulder_rating() -> None:
    robot = models.follower()
    pm = models.pinocchio_model(robot)
    payload = 1.5
    for side in ARM_SIDES:
        # 1.5 kg at the flange (full reach is measured to the flange).
        flange = pm.frames[pm.getFrameId(f"{side}_gripper_base")]
        pm.appendBodyToJoint(flange.parentJoint, pin.Inertia.FromSphere(payload, 0.01),
                             flange.placement)
    pd = pm.createData()
    names = robot.arm_joint_names("left")
    worst: dict[str, float] = dict.fromkeys(names, 0.0)
    # Straight arm held horizontal in every direction the shoulder can point it.
    for pitch in np.linspace(-math.pi, 1.0, 25):
        for roll in np.linspace(-1.8, 1.8, 25):
            q = pin.neutral(pm)
            for side in ARM_SIDES:
                q[pm.joints[pm.getJointId(f"{side}_shoulder_pitch")].idx_q] = pitch
                q[pm.joints[pm.getJointId(f"{side}_shoulder_roll")].idx_q] = roll
            pin.framesForwardKinematics(pm, pd, q)
            tcp = pd.oMf[pm.getFrameId("left_gripper_base")].translation
            shoulder = pd.oMf[pm.getFrameId("left_mount")].translation
            if abs(tcp[2] - shoulder[2]) > 0.05:  # keep near-horizontal poses only
                continue
            g = pin.computeGeneralizedGravity(pm, pd, q)
            for name in names:
                worst[name] = max(worst[name], abs(g[pm.joints[pm.getJointId(name)].idx_v]))
    assert worst["left_shoulder_pitch"] > 10.0  # the check really loads the shoulder
    for name, joint in zip(names, robot.arm.joints, strict=True):
        assert worst[name] <= joint.actuator.peak_torque, (name, worst[name])


def test_viser_draws_the_robot() -> None:
    import viser
    from viser.extras import ViserUrdf

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        robot = models.follower()
        view = ViserUrdf(server, models.yourdfpy_urdf(robot), root_node_name="/follower")
        assert list(view.get_actuated_joint_names()) == [
            n for n in list(models.pinocchio_model(robot).names)[1:] if not n.endswith("_mimic")]
        limits = view.get_actuated_joint_limits()
        assert limits["left_elbow"] == pytest.approx((-2.6, 0.0))
        view.update_cfg(np.zeros(len(limits)))
    finally:
        server.stop()
