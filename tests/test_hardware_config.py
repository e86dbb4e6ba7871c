"""Robot config: every validation error names its key; calibration writes back in place."""

from __future__ import annotations

import tomllib
import uuid
from pathlib import Path

import pytest
import tomlkit

from control.hardware.backend import start_emulators
from control.hardware.bus import BusFault
from control.hardware.calibrate import calibrate
from control.hardware.config import (
    ConfigError,
    as_virtual,
    load_config,
    parse_config,
    write_calibration,
)
from robocopilot.args import UsageError
from robocopilot.hardware_commands import _cmd_calibrate

EXAMPLE = Path(__file__).parent.parent / "config" / "robocopilot.example.toml"


def example() -> dict:
    return tomllib.loads(EXAMPLE.read_text())


def bus(values: dict, name: str) -> dict:
    return next(b for b in values["bus"] if b["name"] == name)


def test_example_config_is_the_papers_robot():
    config = load_config(EXAMPLE)
    assert [(b.name, b.role, len(b.motors)) for b in config.buses] == [
        ("left_arm", "follower", 8), ("right_arm", "follower", 8),
        ("left_leader", "leader", 7), ("right_leader", "leader", 7), ("torso", "follower", 1)]
    # Pipelined, so that the joint loop's 500 Hz fits four buses of eight motors.
    assert all(b.pipelined for b in config.buses)
    assert config.base is not None and config.base.bitrate == 500_000
    assert [c.name for c in config.cameras] == ["left_wrist", "right_wrist"]
    assert config.cameras[0].size == (480, 640)


def edit(change) -> dict:
    values = example()
    change(values)
    return values


def set_motor(bus_name: str, motor_id: int, **values):
    def change(v: dict) -> None:
        motor = next(m for m in bus(v, bus_name)["motor"] if m["id"] == motor_id)
        motor.update(values)
    return change


CASES = [
    (set_motor("left_arm", 2, id=1), r"bus\[left_arm\]\.motor\[1\]\.id: duplicate motor id"),
    (set_motor("left_arm", 3, model="ak99-1"), r"bus\[left_arm\]\.motor\[3\]\.model: unknown"),
    (set_motor("left_arm", 1, limits=[-13.0, 1.0]), r"bus\[left_arm\]\.motor\[1\]\.limits:.*"
                                                    r"outside qdd_20nm_9to1's range"),
    (set_motor("torso", 1, ratio=0.01), r"bus\[torso\]\.motor\[1\]\.ratio"),
    (lambda v: bus(v, "right_arm").update(name="left_arm"),
     r"bus\[left_arm\]\.name: bus 'left_arm' is named twice"),
    (set_motor("right_arm", 1, joint="left_shoulder_pitch"),
     r"bus\[right_arm\]\.motor\[1\]\.joint: joint 'left_shoulder_pitch' is named twice"),
    (set_motor("left_arm", 1, joint="left_knee"),
     r"bus\[left_arm\]\.motor\[1\]\.joint: 'left_knee' is not a follower joint"),
    (set_motor("left_leader", 1, joint="left_gripper"),
     r"bus\[left_leader\]\.motor\[1\]\.joint: 'left_gripper' is not a leader joint"),
    (lambda v: bus(v, "torso")["motor"].clear(), r"bus\[torso\]\.motor: a bus needs"),
    (lambda v: v["bus"].remove(bus(v, "torso")), r"the follower lacks motors for torso_lift"),
    (lambda v: bus(v, "right_leader")["motor"].pop(),
     r"the leader lacks motors for right_wrist_pitch"),
    (set_motor("left_arm", 1, direction=0), r"motor\[1\]\.direction: must be 1 or -1"),
    (set_motor("left_arm", 1, zero_offset=20.0), r"motor\[1\]\.zero_offset: 20.0 is outside"),
    (set_motor("left_arm", 1, id=0), r"motor\[0\]\.id: the master id"),
    (set_motor("left_arm", 1, colour="red"), r"motor\[1\]\.colour: unknown key"),
    (set_motor("left_arm", 1, model={"name": "x", "velocity": [-1, 1]}),
     r"motor\[1\]\.model: motor model 'x' lacks position, torque"),
    (set_motor("left_arm", 1, limits=[1.0, -1.0]), r"motor\[1\]\.limits: expected"),
    (lambda v: bus(v, "right_arm").update(channel="can0"),
     r"bus\[right_arm\]\.channel: socketcan:can0 is already bus 'left_arm'"),
    (lambda v: bus(v, "left_arm").update(role="spare"), r"bus\[left_arm\]\.role"),
    (lambda v: bus(v, "left_arm").update(bitrate=True), r"bus\[left_arm\]\.bitrate: expected"),
    (lambda v: bus(v, "left_arm").update(pipelined=1),
     r"bus\[left_arm\]\.pipelined: expected true or false, got 1"),
    (lambda v: v["base"].update(rate=20.0), r"base\.rate: the base needs 0x111 at 50 Hz"),
    (lambda v: v["base"].update(max_speed=3.0), r"base\.max_speed"),
    (lambda v: v["camera"][0].update(kind="kinect"), r"camera\[left_wrist\]\.kind"),
    (lambda v: v["camera"][0].pop("serial"), r"camera\[left_wrist\]\.serial"),
    (lambda v: v["camera"][1].update(name="left_wrist"), r"camera\[left_wrist\]\.name"),
    (lambda v: v["camera"][0].update(size=[480]), r"camera\[left_wrist\]\.size"),
    (lambda v: v.update(robot={}), r"^robot: unknown key"),
]


@pytest.mark.parametrize(("change", "message"), CASES)
def test_validation_errors_name_the_key(change, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(edit(change))


def test_custom_model_ranges_are_accepted():
    values = edit(set_motor("left_arm", 1, model={"name": "ak80-9-v2", "base": "ak80-9",
                                                  "velocity": [-65, 65]}))
    motor = parse_config(values).buses[0].motors[0]
    assert motor.model.velocity.high == 65 and motor.model.torque.high == 18


def test_a_motor_names_its_firmware_variant():
    motor = parse_config(edit(set_motor("left_arm", 1, model="ak80-9@v1.1"))).buses[0].motors[0]
    assert (motor.model.name, motor.model.velocity.high) == ("ak80-9@v1.1", 22.5)
    with pytest.raises(ConfigError, match=r"motor\[1\]\.model: unknown motor model "
                                          r"'ak80-9@v9'"):
        parse_config(edit(set_motor("left_arm", 1, model="ak80-9@v9")))


def test_unreadable_files_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[[bus]\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(tmp_path / "bad.toml")


def test_write_calibration_keeps_comments_and_layout(tmp_path):
    path = tmp_path / "robot.toml"
    original = EXAMPLE.read_text()
    path.write_text(original)
    write_calibration(path, {("left_arm", 3): (0.25, -1), ("torso", 1): (-1.5, 1)})
    text = path.read_text()
    config = load_config(path)
    motor = config.buses[0].motors[2]
    assert (motor.zero_offset, motor.direction) == (0.25, -1)
    assert config.buses[4].motors[0].zero_offset == -1.5
    # Only those two values changed: every comment and every other line is as it was.
    changed = [(a, b) for a, b in zip(original.splitlines(), text.splitlines(), strict=True)
               if a != b]
    assert changed == [("direction = 1", "direction = -1"),
                       ("zero_offset = 0.0", "zero_offset = 0.25"),
                       ("zero_offset = 0.0", "zero_offset = -1.5")]
    with pytest.raises(ConfigError, match="no motor"):
        write_calibration(path, {("left_arm", 42): (0.0, 1)})


def virtual_file(tmp_path: Path) -> tuple[Path, str]:
    """The example with every bus virtual, as a file (calibration edits the file)."""
    tag = uuid.uuid4().hex
    doc = tomlkit.parse(EXAMPLE.read_text())
    for table in [*doc["bus"], doc["base"]]:
        table["interface"] = "virtual"
        table["channel"] = f"{table['channel']}-{tag}"
    path = tmp_path / "robot.toml"
    path.write_text(tomlkit.dumps(doc))
    return path, tag


def test_calibrate_against_emulators_writes_offsets_and_directions(tmp_path):
    path, _ = virtual_file(tmp_path)
    config = load_config(path)
    truth = {1: (0.4, 1), 2: (-0.7, -1), 3: (1.2, 1)}  # motor id -> (zero reading, direction)
    left = next(b for b in config.buses if b.name == "left_arm")
    by_joint = {m.joint: m.id for m in left.motors}
    with start_emulators(config) as emulators:
        emu = emulators.motors["left_arm"]

        def ask(prompt: str) -> str:
            joint = prompt.split()[1]
            motor_id = by_joint[joint]
            zero, direction = truth.get(motor_id, (0.0, 1))
            emu.move(motor_id, zero if "zero pose" in prompt else zero + 0.3 * direction)
            return ""

        said: list[str] = []
        result = calibrate(path, ask=ask, say=said.append, buses=["left_arm"])
    assert len(result) == 8
    calibrated = {m.id: m for m in load_config(path).buses[0].motors}
    for motor_id, (zero, direction) in truth.items():
        assert calibrated[motor_id].zero_offset == pytest.approx(zero, abs=1e-3)
        assert calibrated[motor_id].direction == direction
    assert "# RoboCopilot hardware configuration" in path.read_text()
    assert said[-1].startswith("wrote 8 zero offsets")
    # The ranges each reading assumed, said before the first joint is moved (a wrong
    # firmware variant mis-scales silently).
    left = next(b for b in load_config(path).buses if b.name == "left_arm")
    assumed = [line for line in said if " read as " in line]
    assert [line.split()[1] for line in assumed] == [str(m.id) for m in left.motors]
    assert all(f"read as {m.model.name}: position" in line
               for m, line in zip(left.motors, assumed, strict=True))


def test_calibrate_asks_again_when_the_joint_did_not_move(tmp_path):
    path, _ = virtual_file(tmp_path)
    config = load_config(path)
    prompts: list[str] = []
    with start_emulators(config):
        args = type("Args", (), {"config": str(path), "bus": ["torso"]})()
        with pytest.raises(UsageError, match="torso_lift did not move"):
            _cmd_calibrate(args, ask=lambda p: prompts.append(p) or "")
    assert len(prompts) == 1 + 3
    with pytest.raises(ConfigError, match="no bus named nope"):
        calibrate(path, buses=["nope"])


def test_virtual_copy_renames_channels():
    config = as_virtual(load_config(EXAMPLE), "t1")
    assert {b.interface for b in config.buses} == {"virtual"}
    assert config.buses[0].channel == "can0-t1"


def test_calibrate_refuses_a_zero_read_while_the_whole_bus_is_silent(tmp_path):
    """Every motor silent for the cycle that reads a zero pose: the stamps all stay where
    they were, and the previous reading must not be recorded as the new zero."""
    path, _ = virtual_file(tmp_path)
    config = load_config(path)
    original = path.read_text()
    left = next(b for b in config.buses if b.name == "left_arm")
    by_joint = {m.joint: m.id for m in left.motors}
    with start_emulators(config) as emulators:
        emu = emulators.motors["left_arm"]

        def ask(prompt: str) -> str:
            motor_id = by_joint[prompt.split()[1]]
            if "zero pose" in prompt and motor_id == 2:
                emu.move(motor_id, -0.7)
                for other in emu.motors:
                    emu.inject(other, drop=1)
            else:
                emu.move(motor_id, 0.3 if "zero pose" not in prompt else 0.0)
            return ""

        with pytest.raises(BusFault, match="no reply from"):
            calibrate(path, ask=ask, say=lambda _: None, buses=["left_arm"])
    assert path.read_text() == original
