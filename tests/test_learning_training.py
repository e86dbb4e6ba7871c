"""Datasets, training, checkpoints and the policy adapter on real recorded episodes."""

from __future__ import annotations

import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from test_learning_helpers import TINY_POLICY, record_demos, tiny

from contract.episode import read_meta, write_meta
from control.tasks import make_task
from control.tasks.env import EnvConfig, TaskEnv
from learning.checkpoint import CheckpointError, load_checkpoint
from learning.dataset import (
    DatasetError,
    WindowDataset,
    fit_normalizer,
    load_episodes,
    split_episodes,
)
from learning.policy_adapter import load_policy
from learning.train import snapshot_path, state_path, train


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four recorded demonstrations (one with wrist cameras), and one discarded."""
    root = tmp_path_factory.mktemp("demos")
    dirs = record_demos(root, 4, seconds=1.5)
    meta = read_meta(dirs[-1])
    meta.labels.discarded = True
    write_meta(dirs[-1], meta)
    return root


def test_dataset_excludes_discarded_and_builds_padded_windows(demos: Path) -> None:
    episodes, layout = load_episodes([demos])
    assert len(episodes) == 3
    names = [n for n, _ in layout.obs_keys]
    assert names[:2] == ["follower_position", "base_pose"]
    assert all(n.startswith("object_") for n in names[2:]) and len(names) > 2
    assert layout.action_size == 20 and layout.fps == 20
    ep = episodes[0]
    assert ep.obs.shape == (len(ep), layout.obs_dim) and ep.human.all()
    norm = fit_normalizer(episodes)
    data = WindowDataset(episodes, norm, obs_horizon=2, pred_horizon=16)
    assert len(data) == sum(len(e) for e in episodes)
    b = data.batch([0, len(episodes[0]) - 1])
    assert b.obs.shape == (2, 2, layout.obs_dim) and b.action.shape == (2, 16, 20)
    # First window: the first observation repeated; actions from step 0 on.
    torch.testing.assert_close(b.obs[0, 0], b.obs[0, 1])
    np.testing.assert_allclose(norm.action.denormalize(b.action[0].numpy()),
                               ep.action[:16], atol=1e-4)
    # Last window: the last action repeated past the episode's end.
    assert torch.equal(b.action[1, 0], b.action[1, -1])
    assert b.obs.abs().max() <= 1 + 1e-5 and b.action.abs().max() <= 1 + 1e-5


def test_the_same_episodes_collected_again_load_in_the_same_order(demos: Path,
                                                                  tmp_path: Path) -> None:
    """Simulated rollouts are deterministic, but every recording gets a new random id:
    ordered by id, a teach round collected again (identical steps) trained in another
    order, and its seeded fine-tune came out different (38 % against 40 % success).
    Ordered by seed, the order is the same."""
    again = tmp_path / "again"
    dirs = record_demos(again, 4, seconds=1.5)
    # New ids whose order runs against the seeds', so that an order by id shows.
    by_seed = sorted(dirs, key=lambda d: read_meta(d).seed or 0)
    ids = sorted((str(uuid.uuid4()) for _ in dirs), reverse=True)
    for d, new_id in zip(by_seed, ids, strict=True):
        meta = read_meta(d)
        meta.episode_id = new_id
        write_meta(d, meta)
    first, _ = load_episodes([demos])
    second, _ = load_episodes([again])
    assert [e.episode_id for e in second] == sorted(ids, reverse=True)
    # The fixture discarded one of its four; the second recording keeps all four.
    by_content = {e.obs.tobytes(): i for i, e in enumerate(second)}
    order = [by_content[e.obs.tobytes()] for e in first]
    assert order == sorted(order)


def test_intervention_weighting_and_split_by_episode(demos: Path) -> None:
    episodes, _ = load_episodes([demos])
    norm = fit_normalizer(episodes)
    assert WindowDataset(episodes, norm, 2, 16).batch([0]).weight.item() == 1.0
    assert WindowDataset(episodes, norm, 2, 16, intervention_weight=3.0).batch([0]).weight.item(
        ) == 3.0  # every step of a teleop demonstration is a person's
    train_eps, val_eps = split_episodes(episodes, 0.34, seed=0)
    assert len(val_eps) == 1 and len(train_eps) == 2
    assert {e.episode_id for e in train_eps}.isdisjoint(e.episode_id for e in val_eps)
    assert split_episodes(episodes, 0.34, seed=0)[1][0].episode_id == val_eps[0].episode_id
    assert split_episodes(episodes[:1], 0.5, seed=0)[1] == []


def test_dataset_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no episodes"):
        load_episodes([tmp_path])
    with pytest.raises(DatasetError, match="neither"):
        load_episodes([tmp_path / "missing"])


def test_tiny_training_reduces_loss_and_is_reproducible(demos: Path, tmp_path: Path) -> None:
    config = tiny(steps=60, lr=1e-2, batch_size=16, val_every=30)
    a = train([demos], config, tmp_path / "a.pt", seed=3)
    b = train([demos], config, tmp_path / "b.pt", seed=3)
    assert a.losses == b.losses  # bit-identical on CPU
    assert np.mean(a.losses[-10:]) < 0.95 * np.mean(a.losses[:5])
    assert a.val_losses and len(a.val_episode_ids) == 1 and len(a.episode_ids) == 2
    c = train([demos], replace(config, steps=5), tmp_path / "c.pt", seed=4)
    assert c.losses != a.losses[:5]
    ck = load_checkpoint(a.checkpoint)
    assert ck.training["episode_ids"] == a.episode_ids and ck.training["seed"] == 3
    assert ck.policy_config == TINY_POLICY and not state_path(a.checkpoint).exists()


def test_snapshots_along_one_run_hold_the_ema_weights_of_their_step(demos: Path,
                                                                     tmp_path: Path) -> None:
    config = tiny(steps=12)
    full = train([demos], config, tmp_path / "run.pt", seed=5, snapshots=(4, 8))
    early = load_checkpoint(snapshot_path(full.checkpoint, 4))
    assert snapshot_path(full.checkpoint, 8).is_file()
    assert not snapshot_path(full.checkpoint, 12).exists()  # the run's own checkpoint is that
    assert (early.training["steps"], early.training["of_steps"]) == (4, 12)
    assert early.training["losses"] == full.losses[:4]
    # The EMA after 4 steps: its curve is the run's first 4 steps, its weights not the end's.
    last = load_checkpoint(full.checkpoint)
    assert any(not torch.equal(early.state_dict[k], last.state_dict[k])
               for k in last.state_dict)
    assert load_policy(snapshot_path(full.checkpoint, 4), device="cpu").obs_horizon == 2


def test_resume_after_interruption_continues_the_same_curve(demos: Path, tmp_path: Path) -> None:
    config = tiny(steps=20, checkpoint_every=10)
    full = train([demos], config, tmp_path / "full.pt", seed=5)

    class Interrupt(Exception):
        pass

    def stop_at_15(p: object) -> None:
        if getattr(p, "step", 0) == 15:
            raise Interrupt

    out = tmp_path / "resumed.pt"
    with pytest.raises(Interrupt):
        train([demos], config, out, seed=5, progress_callback=stop_at_15)
    assert state_path(out).exists() and not out.exists()
    resumed = train([demos], config, out, seed=5)
    assert resumed.resumed_from == 10
    assert resumed.losses == full.losses
    a, b = load_checkpoint(full.checkpoint), load_checkpoint(out)
    for key, value in a.state_dict.items():
        assert torch.equal(value, b.state_dict[key]), key


def test_checkpoint_round_trip_policy_on_a_task_env(demos: Path, tmp_path: Path) -> None:
    result = train([demos], tiny(steps=10), tmp_path / "p.pt", seed=0)
    env = TaskEnv(make_task("pick"), EnvConfig())
    obs = env.reset(7, "test")
    first = load_policy(result.checkpoint, num_inference_steps=5, seed=1)
    second = load_policy(result.checkpoint, num_inference_steps=5, seed=1)
    chunk = first.infer([obs])
    assert chunk.shape == (16, 20) and np.isfinite(chunk).all()
    np.testing.assert_array_equal(chunk, second.infer([obs]))  # identical actions
    lower, upper = env.joint_limits
    assert np.all(chunk[:, :17] >= lower) and np.all(chunk[:, :17] <= upper)
    assert first.obs_horizon == 2
    assert first.action_dt == pytest.approx(env.config.timing.policy_period)
    # The chunk drives the simulated robot.
    step = env.step(chunk[0])
    assert first.infer([obs, step.observation]).shape == (16, 20)
    env.sim.close()
    # Fine-tune from it: same architecture and normaliser, new weights.
    tuned = train([demos], tiny(steps=5), tmp_path / "tuned.pt", init_checkpoint=result.checkpoint)
    base, new = load_checkpoint(result.checkpoint), load_checkpoint(tuned.checkpoint)
    np.testing.assert_array_equal(new.normalizer.obs.low, base.normalizer.obs.low)
    np.testing.assert_array_equal(new.normalizer.action.high, base.normalizer.action.high)
    assert new.training["init_checkpoint"]["episode_ids"] == base.training["episode_ids"]


def test_a_corrupt_checkpoint_gets_a_clear_error(demos: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="is not a"):
        load_checkpoint(tmp_path / "other.pt")
    good = train([demos], tiny(steps=2), tmp_path / "good.pt").checkpoint
    data = good.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "cut.pt")


def test_images_from_episode_videos(tmp_path: Path) -> None:
    record_demos(tmp_path, 1, seconds=0.5, cameras=(48, 64))
    policy = replace(TINY_POLICY, cameras=("left_wrist", "right_wrist"), image_size=(32, 32),
                     image_channels=(4, 8, 8, 8), image_keypoints=4, image_feature_dim=8)
    episodes, _ = load_episodes([tmp_path], policy.cameras, policy.image_size)
    frames = episodes[0].images["left_wrist"]
    assert frames.shape == (len(episodes[0]), 3, 32, 32) and frames.dtype == np.uint8
    assert frames.flags.c_contiguous
    result = train([tmp_path], tiny(steps=2, policy=policy, val_fraction=0.0),
                   tmp_path / "img.pt")
    env = TaskEnv(make_task("pick"), EnvConfig(image_size=(48, 64)))
    chunk = load_policy(result.checkpoint, num_inference_steps=2).infer([env.reset(0)])
    env.sim.close()
    assert chunk.shape == (16, 20) and np.isfinite(chunk).all()


def test_policy_step_weight_zero_trains_on_the_persons_labels_alone() -> None:
    from learning.dataset import EpisodeArrays
    from learning.normalize import MinMax, Normalizer

    n = 40
    human = np.zeros(n, bool)
    human[25:] = True  # the policy drove 25 steps, then the person took over
    ep = EpisodeArrays("e", np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32),
                       np.random.default_rng(1).normal(size=(n, 2)).astype(np.float32),
                       human, {})
    norm = Normalizer(MinMax.fit(ep.obs), MinMax.fit(ep.action))
    every = WindowDataset([ep], norm, obs_horizon=2, pred_horizon=4)
    assert len(every) == n and torch.all(every.batch(range(n)).weight == 1.0)
    hg = WindowDataset([ep], norm, obs_horizon=2, pred_horizon=4, policy_step_weight=0.0)
    # Windows whose actions were all the policy's are gone; the rest weigh by the human share.
    starts = [int(t) for _, t in hg.index]
    assert starts == list(range(22, n))
    w = hg.batch(range(len(hg))).weight
    assert w[0] == pytest.approx(0.25) and torch.all(w[3:] == 1.0)
    with pytest.raises(DatasetError, match="negative"):
        WindowDataset([ep], norm, 2, 4, policy_step_weight=-1.0)
    all_policy = EpisodeArrays("p", ep.obs, ep.action, np.zeros(n, bool), {})
    with pytest.raises(DatasetError, match="no window carries weight"):
        WindowDataset([all_policy], norm, 2, 4, policy_step_weight=0.0)


def test_a_hand_overs_blend_steps_weigh_by_the_declared_rule() -> None:
    """The policy drove 20 steps, the hand-over blended two (the person's share 0.4, 0.9),
    then the person drove. "drop" leaves the blend's actions out of every window's loss,
    "weight" counts them by the person's share, "human" as the person's (as before blends
    had a label of their own)."""
    from learning.dataset import EpisodeArrays
    from learning.normalize import MinMax, Normalizer

    n = 40
    human = np.zeros(n, np.float32)
    human[20:22] = [0.4, 0.9]
    human[22:] = 1.0
    blend = np.zeros(n, bool)
    blend[20:22] = True
    rng = np.random.default_rng(0)
    ep = EpisodeArrays("e", rng.normal(size=(n, 3)).astype(np.float32),
                       rng.normal(size=(n, 2)).astype(np.float32), human, {}, blend)
    norm = Normalizer(MinMax.fit(ep.obs), MinMax.fit(ep.action))

    def weights(rule: str) -> dict[int, float]:
        data = WindowDataset([ep], norm, 2, 4, policy_step_weight=0.0, blend_rule=rule)
        w = data.batch(range(len(data))).weight
        return {int(t): float(v) for (_, t), v in zip(data.index, w, strict=True)}

    drop, weight, as_human = weights("drop"), weights("weight"), weights("human")
    # The window of steps 18-21: two policy actions and the blend's two.
    assert 18 not in drop and weight[18] == pytest.approx(1.3 / 4) and as_human[18] == 0.5
    # Steps 19-22: one policy action, one of the person's; the blend's do not count.
    assert drop[19] == 0.5 and weight[19] == pytest.approx(2.3 / 4) and as_human[19] == 0.75
    assert drop[20] == 1.0 and weight[20] == pytest.approx(3.3 / 4) and as_human[20] == 1.0
    dropped = WindowDataset([ep], norm, 2, 4, policy_step_weight=0.0, blend_rule="drop")
    k = [int(t) for _, t in dropped.index].index(19)
    mask = dropped.batch([k]).action_mask
    assert mask is not None and mask[0].tolist() == [1.0, 0.0, 0.0, 1.0]
    # Recordings from before blends were labelled read as the "human" rule does.
    unlabelled = EpisodeArrays("e", ep.obs, ep.action, np.where(blend, 1.0, human), {})
    old = WindowDataset([unlabelled], norm, 2, 4, policy_step_weight=0.0)
    assert old.batch(range(len(old))).action_mask is None
    assert {int(t): float(v) for (_, t), v in zip(old.index, old.batch(range(len(old))).weight,
                                                  strict=True)} == as_human
    with pytest.raises(DatasetError, match="unknown blend rule 'mix'"):
        WindowDataset([ep], norm, 2, 4, blend_rule="mix")


def test_a_take_overs_recovery_steps_weigh_as_the_recovery_weight_says() -> None:
    """The person recovered for 4 steps (20-23), then corrected: at weight 1 as any of their
    steps, at 0 left out (correction steps only), between weighed down in the windows."""
    from learning.dataset import EpisodeArrays
    from learning.normalize import MinMax, Normalizer

    n = 40
    human = np.zeros(n, np.float32)
    human[20:] = 1.0
    recovery = np.zeros(n, bool)
    recovery[20:24] = True
    rng = np.random.default_rng(0)
    ep = EpisodeArrays("e", rng.normal(size=(n, 3)).astype(np.float32),
                       rng.normal(size=(n, 2)).astype(np.float32), human, {}, None, recovery)
    norm = Normalizer(MinMax.fit(ep.obs), MinMax.fit(ep.action))

    def windows(weight: float) -> tuple[dict[int, float], dict[int, list[float]]]:
        data = WindowDataset([ep], norm, 2, 4, policy_step_weight=0.0, recovery_weight=weight)
        b = data.batch(range(len(data)))
        starts = [int(t) for _, t in data.index]
        masks = b.action_mask.tolist() if b.action_mask is not None else [[1.0] * 4] * len(starts)
        return (dict(zip(starts, b.weight.tolist(), strict=True)),
                dict(zip(starts, masks, strict=True)))

    full, _ = windows(1.0)
    none, none_mask = windows(0.0)
    half, half_mask = windows(0.5)
    assert full[20] == 1.0 and full[17] == 0.25
    # Correction only: the windows of recovery steps alone are gone.
    assert 17 not in none and 20 not in none and none[21] == 1.0 and none_mask[21] == [0, 0, 0, 1]
    assert 18 not in none  # policy steps and recovery: nothing to learn from
    assert half[20] == 0.5 and half_mask[22] == [0.5, 0.5, 1.0, 1.0]
    assert half[22] == pytest.approx(0.75) and half[24] == 1.0
    with pytest.raises(DatasetError, match="recovery weight must be in"):
        WindowDataset([ep], norm, 2, 4, recovery_weight=1.5)


def test_the_action_mask_splits_the_loss_by_action_step() -> None:
    """A dropped step's action is no regression target: the loss is the mean over the
    chunk's counted steps, so the losses over a mask and over its complement add up to the
    whole chunk's. (Its noised value still enters the network beside the others, as
    LeRobot's diffusion policy treats padded actions.)"""
    from learning.diffusion import DiffusionPolicyModel

    torch.manual_seed(0)
    model = DiffusionPolicyModel(TINY_POLICY, obs_dim=3, action_dim=2)
    tp = TINY_POLICY.pred_horizon
    obs = torch.randn(4, TINY_POLICY.obs_horizon, 3)
    actions = torch.randn(4, tp, 2)
    dropped = torch.ones(4, tp)
    dropped[:, 3:5] = 0.0

    @torch.no_grad()
    def loss(m: torch.Tensor | None) -> float:
        gen = torch.Generator().manual_seed(1)
        return float(model.loss(obs, {}, actions, torch.ones(4), gen, m))

    whole, kept, blend = loss(None), loss(dropped), loss(1.0 - dropped)
    assert kept * (tp - 2) + blend * 2 == pytest.approx(whole * tp, rel=1e-5)
    assert kept != pytest.approx(whole, rel=1e-4)
    assert loss(torch.ones(4, tp)) == pytest.approx(whole, rel=1e-6)


def test_data_parallel_training_under_torchrun_matches_one_process(demos: Path,
                                                                   tmp_path: Path) -> None:
    """`robocopilot train` started by torchrun on two CPU processes (gloo): each rank takes
    half of every step's global batch, the gradients are averaged, rank 0 alone writes."""
    import json
    import os
    import shutil
    import subprocess
    import sys

    torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
    args = ["-m", "robocopilot.cli", "train", "--episodes", str(demos), "--steps", "30",
            "--batch-size", "8", "--device", "cpu", "--seed", "2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    two = subprocess.run([torchrun, "--standalone", "--nproc-per-node", "2", *args,
                          "--out", str(tmp_path / "two.pt")],
                         capture_output=True, text=True, timeout=600, env=env)
    assert two.returncode == 0, two.stderr[-3000:]
    reports = [json.loads(line) for line in two.stdout.splitlines() if line.startswith("{")]
    assert len(reports) == 1 and reports[0]["world_size"] == 2  # rank 0 speaks alone
    one = subprocess.run([sys.executable, *args, "--out", str(tmp_path / "one.pt")],
                         capture_output=True, text=True, timeout=600, env=env)
    assert one.returncode == 0, one.stderr[-3000:]
    single = json.loads(one.stdout.strip().splitlines()[-1])
    assert single["world_size"] == 1
    a, b = load_checkpoint(tmp_path / "one.pt"), load_checkpoint(tmp_path / "two.pt")
    assert b.training["distributed"] == {"world_size": 2, "global_batch": 8}
    assert "distributed" not in a.training
    assert not state_path(tmp_path / "two.pt").exists()
    # The same global batches, other noise: the two curves fall alike.
    la, lb = np.array(a.training["losses"]), np.array(b.training["losses"])
    assert len(la) == len(lb) == 30
    assert lb[-10:].mean() < lb[:5].mean()
    assert abs(lb[-10:].mean() - la[-10:].mean()) < 0.35 * la[-10:].mean()


def test_a_camera_policy_sees_the_wrist_frames_and_the_robot_never_the_objects(
        tmp_path: Path) -> None:
    """`--obs cameras`: the layout drops the object poses, the frames are cropped at random
    in training and at the centre when acting, and the checkpoint says what it observes.
    Episodes recorded without cameras are refused with words."""
    from learning.config import observing

    record_demos(tmp_path / "with", 2, seconds=0.5, cameras=(48, 64))
    record_demos(tmp_path / "without", 1, seconds=0.5)
    config = observing(tiny(steps=2, val_fraction=0.0), "cameras")
    policy = replace(config.policy, image_size=(48, 64), image_crop=(40, 56),
                     image_channels=(4, 8, 8), image_keypoints=4, image_feature_dim=8)
    assert (policy.obs, policy.cameras) == ("cameras", ("left_wrist", "right_wrist"))
    config = replace(config, policy=policy)
    episodes, layout = load_episodes([tmp_path / "with"], policy.cameras, policy.image_size,
                                     policy.obs)
    assert [n for n, _ in layout.obs_keys] == ["follower_position", "base_pose"]
    assert episodes[0].images["left_wrist"].shape[1:] == (3, 48, 64)  # cropped in the net
    result = train([tmp_path / "with"], config, tmp_path / "cam.pt")
    checkpoint = load_checkpoint(result.checkpoint)
    assert checkpoint.policy_config.obs == "cameras"
    assert checkpoint.policy_config.image_crop == (40, 56)
    env = TaskEnv(make_task("pick"), EnvConfig(image_size=(48, 64)))
    loaded = load_policy(result.checkpoint, num_inference_steps=2)
    assert loaded.observation == "cameras"
    first = env.reset(0)
    objects_gone = replace(first, objects={})  # a camera policy needs none of them
    chunk = loaded.infer([objects_gone])
    env.sim.close()
    assert chunk.shape == (16, 20) and np.isfinite(chunk).all()
    with pytest.raises(DatasetError, match="recorded with their wrist cameras"):
        train([tmp_path / "without"], config, tmp_path / "none.pt")
    state = load_episodes([tmp_path / "with"])[1]
    assert len(state.obs_keys) > len(layout.obs_keys)  # the state layout has the objects



def test_hand_features_are_the_robots_kinematics_and_the_same_when_acting(
        demos: Path, tmp_path: Path) -> None:
    """`hand_features`: the layout adds each hand's pose, the gap between the hands and each
    object relative to each hand, derived from the recorded joints; they are the poses the
    experts steer by (the arm driver's own forward kinematics), and a trained policy derives
    the same row from a live observation as training derived from the recorded step."""
    from contract.episode import load_episode
    from control.robot import models
    from control.tasks.base import Observation
    from control.tasks.motion import ArmDriver
    from learning.dataset import find_episode_dirs

    layout = load_episodes([demos], hands=True)[1]
    plain = load_episodes([demos])[1]
    names = [n for n, _ in layout.obs_keys]
    objects = [n.removeprefix("object_") for n in names if n.startswith("object_")]
    # Only the objects recorded as places: pick's bar and bin, not its bar's length or
    # its task's one-hot.
    places = [o for o in objects if o.endswith(("_pose", "_position"))]
    assert places == ["bar_pose", "bin_position"]
    assert names == [n for n, _ in plain.obs_keys] + ["hand_poses", "hand_gap"] + [
        f"hand_to_{o}" for o in places]
    assert layout.obs_dim == plain.obs_dim + 18 + 3 + 6 * len(places)

    config = replace(tiny(steps=2, val_fraction=0.0),
                     policy=replace(TINY_POLICY, hand_features=True))
    checkpoint = train([demos], config, tmp_path / "hands.pt").checkpoint
    assert load_checkpoint(checkpoint).layout == layout
    policy = load_policy(checkpoint, num_inference_steps=2)

    driver = ArmDriver(models.follower())
    path = next(d for d in find_episode_dirs([demos]) if not read_meta(d).labels.discarded)
    steps = load_episode(path).steps
    row = layout.rows(steps)
    for i in (0, len(row) // 2, len(row) - 1):
        obs = Observation(float(i), steps["follower_position"][i], steps["follower_velocity"][i],
                          steps["base_pose"][i], steps["base_velocity"][i],
                          {o: steps[f"object_{o}"][i] for o in objects})
        tcp = {s: driver.tcp(obs, s) for s in ("left", "right")}
        hands = row[i, plain.obs_dim:]
        np.testing.assert_allclose(hands[0:3], tcp["left"].translation, atol=1e-6)
        np.testing.assert_allclose(hands[3:9], tcp["left"].rotation[:, :2].T.ravel(), atol=1e-6)
        np.testing.assert_allclose(hands[9:12], tcp["right"].translation, atol=1e-6)
        np.testing.assert_allclose(hands[18:21],
                                   tcp["right"].translation - tcp["left"].translation, atol=1e-6)
        for k, place in enumerate(places):
            point = np.asarray(obs.objects[place][:3])
            np.testing.assert_allclose(hands[21 + 6 * k:27 + 6 * k], np.concatenate(
                [point - tcp["left"].translation, point - tcp["right"].translation]),
                atol=1e-6)
        np.testing.assert_allclose(policy._low_dim(obs), row[i], atol=1e-6)
    chunk = policy.infer([obs])
    assert chunk.shape == (16, 20) and np.isfinite(chunk).all()
    # A checkpoint made when every object column was taken as a place still gets its rows.
    from learning.hand_features import HandKinematics, hand_columns
    old = hand_columns(["hand_to_bar_length"], steps, HandKinematics())["hand_to_bar_length"]
    assert old.shape == (len(row), 6) and np.isfinite(old).all()
    # An observation without the object its features are taken to: refused, with its name.
    with pytest.raises(ValueError, match=f"object_{places[0]}"):
        policy.infer([replace(obs, objects={})])


def test_a_policy_config_refuses_what_it_cannot_observe() -> None:
    from learning.config import PolicyConfig, observing, paper_config, small_config

    # A CPU's encoder for the small network, the paper's ResNet-18 for the paper's.
    assert small_config().policy.image_encoder == "small"
    assert paper_config().policy.image_encoder == "resnet18"
    with pytest.raises(ValueError, match="obs must be one of"):
        PolicyConfig(obs="pixels")
    with pytest.raises(ValueError, match="needs its cameras"):
        PolicyConfig(obs="cameras")
    with pytest.raises(ValueError, match="must fit"):
        PolicyConfig(cameras=("left_wrist",), image_size=(32, 32), image_crop=(40, 20))
    with pytest.raises(ValueError, match="image_encoder"):
        PolicyConfig(image_encoder="vit")
    with pytest.raises(ValueError, match="obs must be one of"):
        observing(tiny(), "lidar")
    # What an older checkpoint stored reads as it was: the state, the ResNet layout.
    old = {k: v for k, v in TINY_POLICY.to_dict().items()
           if k not in ("obs", "image_crop", "image_encoder")}
    again = PolicyConfig.from_dict(old)
    assert (again.obs, again.image_encoder, again.image_crop) == ("state", "resnet18", None)


def test_the_train_command_trains_what_obs_says_and_says_what_is_missing(
        demos: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from robocopilot.cli import main

    assert main(["train", "--episodes", str(demos), "--steps", "1", "--batch-size", "4",
                 "--obs", "cameras", "--out", str(tmp_path / "c.pt")]) == 2
    assert "recorded with their wrist cameras" in capsys.readouterr().err
    assert not (tmp_path / "c.pt").exists()
    # --hand-features: the checkpoint's layout has the hands after the recorded columns.
    assert main(["train", "--episodes", str(demos), "--steps", "1", "--batch-size", "4",
                 "--hand-features", "--out", str(tmp_path / "h.pt")]) == 0
    checkpoint = load_checkpoint(tmp_path / "h.pt")
    assert checkpoint.policy_config.hand_features
    names = [n for n, _ in checkpoint.layout.obs_keys]
    places = [n.removeprefix("object_") for n in names
              if n.startswith("object_") and n.endswith(("_pose", "_position"))]
    assert names[-2 - len(places):] == ["hand_poses", "hand_gap"] + [
        f"hand_to_{o}" for o in places]
