"""Policy and training configuration: plain dataclasses, so a checkpoint stores them as
dicts and rebuilds them without the training code's state."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

# What a policy observes (`PolicyConfig.obs`), stored in its checkpoint:
#   state    the simulator's privileged state: the robot's joints and base pose and the
#            task's object poses. Simulation only: the real robot measures no object poses.
#   cameras  the wrist cameras and the robot's own joints and base pose: what the real robot
#            has.
OBSERVATIONS = ("state", "cameras")
WRIST_CAMERAS = ("left_wrist", "right_wrist")  # control.robot.models' camera names
# The wrist frames a camera policy sees: what `robocopilot up` records and the hardware path
# delivers (its cameras' configured size), cropped at random in training (Chi et al.) and at
# the centre when acting.
CAMERA_IMAGE_SIZE = (96, 128)
CAMERA_CROP = (84, 112)
IMAGE_ENCODERS = ("resnet18", "small")


@dataclass(frozen=True)
class PolicyConfig:
    obs: str = "state"  # one of OBSERVATIONS
    obs_horizon: int = 2  # observations the policy conditions on (DESIGN §8)
    # Also the hands' poses, from the joints by forward kinematics, and each object's
    # position relative to each hand (learning.hand_features): what a two-handed grasp and
    # hold are judged by.
    hand_features: bool = False
    pred_horizon: int = 16  # actions predicted per chunk
    action_horizon: int = 8  # actions executed before replanning (the runner's replan_every)
    down_dims: tuple[int, ...] = (64, 128, 256)  # U-Net channels per level
    kernel_size: int = 5
    n_groups: int = 8  # GroupNorm groups in the U-Net blocks
    step_embed_dim: int = 128  # sinusoidal diffusion-step embedding width
    lowdim_feature_dim: int = 64  # per-step width of the low-dim encoder's output
    image_size: tuple[int, int] | None = None  # (h, w) the wrist frames are resized to
    cameras: tuple[str, ...] = ()  # cameras used (empty: low-dim only)
    # Random crop of this (h, w) in training, the centre crop when acting; None: the whole
    # frame.
    image_crop: tuple[int, int] | None = None
    # "resnet18": the paper's (ResNet-18 layout at `image_channels`' widths), for GPUs;
    # "small": a four-layer CNN at those widths, what trains on a CPU.
    image_encoder: str = "resnet18"
    image_channels: tuple[int, ...] = (16, 32, 64, 128)  # the encoder's stage widths
    image_keypoints: int = 32  # spatial-softmax keypoints per camera
    image_feature_dim: int = 64  # per-camera feature width
    num_train_timesteps: int = 100  # DDPM steps
    num_inference_steps: int = 10  # DDIM steps at inference (configurable at load time)

    def __post_init__(self) -> None:
        if self.obs not in OBSERVATIONS:
            raise ValueError(f"obs must be one of {', '.join(OBSERVATIONS)}, got {self.obs!r}")
        if self.image_encoder not in IMAGE_ENCODERS:
            raise ValueError(f"image_encoder must be one of {', '.join(IMAGE_ENCODERS)}, "
                             f"got {self.image_encoder!r}")
        if self.obs == "cameras" and not (self.cameras and self.image_size):
            raise ValueError("a cameras policy needs its cameras and image_size")
        if self.cameras and self.image_size is None:
            raise ValueError("cameras given without an image_size")
        crop, size = self.image_crop, self.image_size
        if crop is not None and (size is None or not all(
                0 < c <= s for c, s in zip(crop, size, strict=True))):
            raise ValueError(f"image_crop {crop} must fit in image_size {size}")

    @property
    def image_input(self) -> tuple[int, int] | None:
        """(h, w) of the frames the image encoder takes: the crop, else the frame."""
        return self.image_crop or self.image_size

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in fields(cls)}
        if unknown := set(data) - known:
            raise ValueError(f"unknown policy config keys {sorted(unknown)}")
        tuples = {"down_dims", "image_channels", "cameras"}
        sizes = {"image_size", "image_crop"}
        values: dict[str, Any] = {
            k: tuple(v) if k in tuples or (k in sizes and v is not None) else v
            for k, v in data.items()}
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# What training makes of a hand-over's blend steps (Source.BLEND), whose actions mix the
# person's with the policy's or a hold's: "drop" leaves their actions out of every window's
# loss (nobody gave them); "weight" counts them by the person's share of the mix; "human"
# counts them as the person's, as recordings labelled them before they had a label of their
# own (kept to measure the rule against).
BLEND_RULES = ("drop", "weight", "human")


@dataclass(frozen=True)
class TrainConfig:
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    steps: int = 3000  # gradient steps
    batch_size: int = 64
    lr: float = 1e-4  # AdamW, as in Chi et al. (DESIGN §8)
    weight_decay: float = 1e-6
    warmup_steps: int = 100  # linear learning-rate warm-up, then cosine decay
    ema_max_decay: float = 0.9999
    val_fraction: float = 0.1  # episodes held out for the validation loss
    val_every: int = 250  # steps between validation losses
    checkpoint_every: int = 250  # steps between resumable training-state saves
    intervention_weight: float = 1.0  # loss weight of windows whose action was a human's
    # Loss weight of windows whose actions the policy gave (and the operator let pass).
    # 0 (the default) trains on the person's labels alone, as HG-DAgger aggregates: on
    # `pick` (small config, 10 + 2 × 10 trajectories) weight 1 let the rounds reinforce the
    # policy's own slow habits (success 35 → 25 → 20 %), weight 0 gave 28 → 42 → 52 %.
    policy_step_weight: float = 0.0
    # What a hand-over's blend steps weigh (BLEND_RULES): "drop" (the default) leaves their
    # mixed actions out of the loss.
    blend_rule: str = "drop"
    # What a take-over's recovery steps weigh against its correction steps (the episode's
    # `takeover_segment`, RaC): 1 as any step of the person's, 0 leaves their actions out
    # of the loss (correction steps only), between weighs them down.
    recovery_weight: float = 1.0
    device: str = "auto"  # auto: cuda if present, else cpu

    def __post_init__(self) -> None:
        if self.blend_rule not in BLEND_RULES:
            raise ValueError(f"unknown blend rule {self.blend_rule!r}; choose one of "
                             f"{', '.join(BLEND_RULES)}")
        if not 0.0 <= self.recovery_weight <= 1.0:
            raise ValueError(f"recovery_weight must be in [0, 1], got {self.recovery_weight}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        data = dict(data)
        policy = PolicyConfig.from_dict(data.pop("policy", {}))
        known = {f.name for f in fields(cls)}
        if unknown := set(data) - known:
            raise ValueError(f"unknown training config keys {sorted(unknown)}")
        return cls(policy=policy, **data)


@dataclass(frozen=True)
class StepRule:
    """A training's gradient steps from the size of its training set: ``epochs`` passes
    over the labelled windows (those that carry loss weight), within [least, most]. A
    fixed count at every budget overtrains the smallest sets and undertrains the largest."""

    epochs: float
    least: int
    most: int

    def __post_init__(self) -> None:
        if not self.epochs > 0 or not 1 <= self.least <= self.most:
            raise ValueError(f"a step rule needs epochs > 0 and 1 <= least <= most: {self}")

    @classmethod
    def at_least(cls, steps: int, epochs: float) -> StepRule:
        """``steps``, or ``epochs`` over the set where that is more: a floor that leaves the
        small sets' recipe as it was and gives the long-episode tasks' sets (``transport``'s
        demonstrations are 3.4 times ``pick``'s) the passes they need. Capped at ten times
        ``steps``, so that a mistaken rule cannot run for days."""
        return cls(epochs=epochs, least=steps, most=10 * steps)

    def steps(self, windows: int, batch_size: int) -> int:
        if windows < 0 or batch_size < 1:
            raise ValueError(f"windows {windows} and batch size {batch_size}")
        return min(self.most, max(self.least, math.ceil(self.epochs * windows / batch_size)))


def observing(config: TrainConfig, obs: str, hand_features: bool = False) -> TrainConfig:
    """``config`` for a policy that observes ``obs`` (OBSERVATIONS): for ``cameras``, the
    wrist cameras at the size the robot delivers, cropped at random in training; the
    network is the config's own. ``hand_features``: the hands' poses too (a config that has
    them keeps them)."""
    if obs not in OBSERVATIONS:
        raise ValueError(f"obs must be one of {', '.join(OBSERVATIONS)}, got {obs!r}")
    if hand_features:
        config = replace(config, policy=replace(config.policy, hand_features=True))
    if obs == "state":
        return replace(config, policy=replace(config.policy, obs="state"))
    return replace(config, policy=replace(
        config.policy, obs="cameras", cameras=config.policy.cameras or WRIST_CAMERAS,
        image_size=config.policy.image_size or CAMERA_IMAGE_SIZE,
        image_crop=config.policy.image_crop or CAMERA_CROP))


def small_config(**overrides: Any) -> TrainConfig:
    """Trains in minutes on a 2-core CPU. A higher learning rate than the paper-size run's:
    on 10 pick demonstrations, 1500 steps at 1e-4 left the noise-prediction loss at 0.34,
    at 1e-3 it reached 0.02 (and the paper-size run has 50 000 steps to get there)."""
    return replace(TrainConfig(lr=1e-3, policy=PolicyConfig(image_encoder="small")),
                   **overrides)


def paper_config(**overrides: Any) -> TrainConfig:
    """The paper-size U-Net (~66 M parameters) and a full ResNet-18 image encoder: GPUs."""
    policy = PolicyConfig(down_dims=(256, 512, 1024), image_channels=(64, 128, 256, 512),
                          lowdim_feature_dim=128, image_feature_dim=128, step_embed_dim=256)
    return replace(TrainConfig(policy=policy, steps=50_000, batch_size=256), **overrides)


CONFIGS = {"small": small_config, "paper": paper_config}


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name
