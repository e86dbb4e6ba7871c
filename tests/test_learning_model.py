"""The diffusion policy's parts without data: schedulers, U-Net, encoders, normaliser."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from learning.config import PolicyConfig, paper_config
from learning.diffusion import EMA, DiffusionPolicyModel
from learning.encoders import ResNetImageEncoder, SpatialSoftmax
from learning.normalize import MinMax
from learning.schedulers import DDIMScheduler, DDPMScheduler, squaredcos_cap_v2
from learning.unet import ConditionalUnet1D


def test_squaredcos_schedule_is_a_valid_monotone_noise_schedule() -> None:
    betas = squaredcos_cap_v2(100)
    assert betas.shape == (100,) and torch.all(betas > 0) and torch.all(betas <= 0.999)
    ac = DDPMScheduler(100).alphas_cumprod
    assert torch.all(ac[1:] < ac[:-1])  # signal only ever decays
    assert ac[0] > 0.99 and ac[-1] < 1e-3


def test_ddim_with_every_step_and_eta_one_is_the_ddpm_posterior() -> None:
    ddpm, ddim = DDPMScheduler(100), DDIMScheduler(100, eta=1.0)
    g = torch.Generator().manual_seed(0)
    steps = ddim.timesteps(100)
    assert steps == ddpm.timesteps()
    for t in (99, 50, 10, 1):
        x = torch.randn(4, 16, 3, generator=g)
        eps = torch.randn(4, 16, 3, generator=g)
        z = torch.randn(4, 16, 3, generator=g)
        torch.testing.assert_close(ddim.step(eps, t, x), ddpm.step(eps, t, x), atol=1e-5,
                                   rtol=1e-5)
        torch.testing.assert_close(ddim.step(eps, t, x, z), ddpm.step(eps, t, x, z), atol=1e-5,
                                   rtol=1e-5)


def test_ddim_spacing_and_bad_step_counts() -> None:
    ddim = DDIMScheduler(100)
    assert ddim.timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert ddim.timesteps(1) == [0]
    with pytest.raises(ValueError):
        ddim.timesteps(101)


def test_add_noise_recovers_x0_when_the_noise_is_known() -> None:
    s = DDPMScheduler(100, clip_sample=False)
    x0 = torch.rand(2, 16, 5, dtype=torch.float64) * 2 - 1
    eps = torch.randn(2, 16, 5, dtype=torch.float64)
    for t in (0, 40, 99):
        xt = s.add_noise(x0, eps, torch.tensor([t, t]))
        torch.testing.assert_close(s.predict_x0(eps, t, xt), x0, atol=1e-4, rtol=1e-4)


def test_unet_shapes_and_film_conditioning() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(20, 12, (16, 32, 64), kernel_size=3, n_groups=4, step_embed_dim=16)
    x, t = torch.randn(3, 16, 20), torch.tensor([0, 5, 99])
    cond = torch.randn(3, 12)
    out = net(x, t, cond)
    assert out.shape == (3, 16, 20)
    # The condition reaches the output (FiLM), and so does the diffusion step.
    assert not torch.allclose(out, net(x, t, cond + 1.0))
    assert not torch.allclose(out, net(x, t + 1, cond))
    # Samples are independent: one's condition does not leak into another's output.
    changed = cond.clone()
    changed[1] += 1.0
    torch.testing.assert_close(net(x, t, changed)[0], out[0])


def test_image_encoder_and_spatial_softmax() -> None:
    enc = ResNetImageEncoder((8, 16, 16, 32), keypoints=4, out_dim=10)
    assert enc(torch.rand(2, 3, 96, 96)).shape == (2, 10)
    pool = SpatialSoftmax(1, 1)
    with torch.no_grad():
        pool.project.weight.fill_(1.0)
        pool.project.bias.zero_()
    peak = torch.zeros(1, 1, 5, 5)
    peak[0, 0, 4, 0] = 50.0  # bottom-left corner
    torch.testing.assert_close(pool(peak), torch.tensor([[-1.0, 1.0]]), atol=1e-3, rtol=0)


def test_a_channels_last_image_batch_trains_like_a_c_order_one() -> None:
    """Frames resized through `interpolate` come out channels-last. On an AVX2 CPU the
    backward pass over such a batch corrupted the heap ("corrupted double-linked list")
    and aborted the process, every time; the image encoder now takes any strides."""
    policy = PolicyConfig(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16,
                          lowdim_feature_dim=16, cameras=("left_wrist", "right_wrist"),
                          image_size=(32, 32), image_channels=(4, 8, 8, 8), image_keypoints=4,
                          image_feature_dim=8)
    torch.manual_seed(0)
    model = DiffusionPolicyModel(policy, obs_dim=35, action_dim=20)
    obs, actions, weights = torch.rand(8, 2, 35), torch.rand(8, 16, 20), torch.ones(8)
    # (B, To, H, W, 3) frames seen as (B, To, 3, H, W): channels-last strides.
    images = {cam: torch.rand(8, 2, 32, 32, 3).permute(0, 1, 4, 2, 3) for cam in policy.cameras}
    grads = []
    for batch in (images, {cam: v.contiguous() for cam, v in images.items()}):
        model.zero_grad()
        model.loss(obs, batch, actions, weights, torch.Generator().manual_seed(0)).backward()
        grads.append([p.grad.clone() for p in model.parameters() if p.grad is not None])
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b)


def test_paper_config_is_the_66m_network() -> None:
    model = DiffusionPolicyModel(paper_config().policy, 42, 20)
    params = sum(p.numel() for p in model.unet.parameters())
    assert 60e6 < params < 70e6


def test_sampling_is_deterministic_for_a_seed_and_in_range() -> None:
    torch.manual_seed(0)
    model = DiffusionPolicyModel(PolicyConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16,
                                              lowdim_feature_dim=8), 7, 3).eval()
    obs = torch.randn(2, 2, 7)
    a = model.sample(obs, {}, torch.Generator().manual_seed(3), 5)
    b = model.sample(obs, {}, torch.Generator().manual_seed(3), 5)
    assert a.shape == (2, 16, 3) and torch.equal(a, b)
    assert a.abs().max() <= 1.0 + 1e-6


def test_ema_follows_with_warmup() -> None:
    wrapped = DiffusionPolicyModel(PolicyConfig(down_dims=(8, 16), n_groups=4, step_embed_dim=8,
                                                lowdim_feature_dim=4), 2, 2)
    ema = EMA(wrapped, max_decay=0.99)
    assert ema.decay() == 0.0  # the first update copies the weights
    for p in wrapped.parameters():
        p.data.add_(1.0)
    ema.update(wrapped)
    for e, p in zip(ema.model.parameters(), wrapped.parameters(), strict=True):
        torch.testing.assert_close(e, p)
    ema.updates = 10**6
    assert ema.decay() == 0.99


def test_minmax_maps_to_unit_range_and_back() -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(size=(100, 4)) * [1, 10, 0, 3] + [0, 5, 2, -1]
    mm = MinMax.fit(data)
    y = mm.normalize(data)
    assert y.min() >= -1 - 1e-6 and y.max() <= 1 + 1e-6
    assert np.allclose(y[:, [0, 1, 3]].min(axis=0), -1) and np.allclose(y[:, 2], 0)
    np.testing.assert_allclose(mm.denormalize(y), data, atol=1e-4)
    back = MinMax.from_dict(mm.to_dict())
    np.testing.assert_array_equal(back.low, mm.low)


@settings(max_examples=60, deadline=None)
@given(st.floats(-5, 5), st.floats(0, 0.009), st.floats(-0.05, 0.05))
def test_flat_observations_pass_deviations_through_and_flat_actions_stay_constant(
        centre: float, spread: float, deviation: float) -> None:
    # A dimension that barely moved in the data (the torso, a task flag never drawn).
    data = np.array([[centre - spread / 2, 0.0], [centre + spread / 2, 1.0]])
    obs = MinMax.fit(data, min_range=0.01, flat="pass")
    y = obs.normalize(np.array([[centre + deviation, 0.5]]))
    # The deviation reaches the network at its physical size, never amplified.
    assert abs(float(y[0, 0]) - deviation) < 1e-5
    assert abs(float(y[0, 1])) < 1e-6  # a varying dimension still maps into [-1, 1]
    action = MinMax.fit(data[:, :1] * 0 + centre)  # truly constant: squashed
    out = action.denormalize(np.array([[1.0], [-1.0]]))
    np.testing.assert_allclose(out, centre, atol=1e-4)
    for mm in (obs, action):
        back = MinMax.from_dict(mm.to_dict())
        assert (back.min_range, back.flat) == (mm.min_range, mm.flat)
        np.testing.assert_array_equal(back.normalize(data), mm.normalize(data))


def test_a_checkpoint_normaliser_from_before_the_flat_rule_loads_as_it_was() -> None:
    old = MinMax.from_dict({"low": [0.0, 1.0], "high": [0.0, 3.0]})
    assert (old.min_range, old.flat) == (1e-4, "squash")
    with pytest.raises(ValueError, match="flat-dimension rule"):
        MinMax.from_dict({"low": [0.0], "high": [1.0], "flat": "stretch"})


@settings(deadline=None, max_examples=60)  # no wall-clock limit: the first call warms torch
@given(st.integers(1, 4), st.integers(8, 20), st.integers(8, 20), st.data())
def test_a_crop_is_a_window_of_each_frame_random_in_training_central_when_acting(
        n: int, h: int, w: int, data: st.DataObject) -> None:
    from learning.encoders import crop

    ch, cw = data.draw(st.integers(1, h)), data.draw(st.integers(1, w))
    frames = torch.arange(n * 3 * h * w, dtype=torch.float32).reshape(n, 3, h, w)
    for at_random in (True, False):
        out = crop(frames, (ch, cw), at_random, torch.Generator().manual_seed(0))
        assert out.shape == (n, 3, ch, cw)
        for i in range(n):
            # Each output is the frame's window at the place its top-left value comes from.
            top, left = divmod(int(out[i, 0, 0, 0].item()) - i * 3 * h * w, w)
            torch.testing.assert_close(out[i], frames[i, :, top:top + ch, left:left + cw])
            if not at_random:
                assert (top, left) == ((h - ch) // 2, (w - cw) // 2)


def test_the_small_image_encoder_costs_a_fraction_of_the_resnet() -> None:
    from learning.encoders import ResNetImageEncoder, SmallImageEncoder

    images = torch.rand(2, 3, 84, 112)
    small, resnet = (cls((16, 32, 64, 128), 32, 64) for cls in (SmallImageEncoder,
                                                               ResNetImageEncoder))
    assert small(images).shape == resnet(images).shape == (2, 64)
    params = [sum(p.numel() for p in m.parameters()) for m in (small, resnet)]
    assert params[0] < params[1] / 5, params


def test_a_chunk_inpainted_on_a_committed_prefix_starts_with_it_and_joins_it() -> None:
    """Real-time chunking's inpainting: where the prefix weighs 1 the sampled chunk is the
    prefix; weight 0 everywhere samples what no prefix would; in between, the chunk leaves
    the prefix from where it was committed, not from wherever its own noise started."""
    torch.manual_seed(0)
    policy = PolicyConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16,
                          lowdim_feature_dim=16, num_inference_steps=5)
    model = DiffusionPolicyModel(policy, 6, 3).eval()
    obs = torch.rand(2, policy.obs_horizon, 6)
    horizon = policy.pred_horizon
    prefix = torch.linspace(-0.5, 0.5, horizon)[None, :, None].expand(2, horizon, 3).clone()

    def sample(weight: torch.Tensor | None) -> torch.Tensor:
        return model.sample(obs, {}, torch.Generator().manual_seed(3),
                            prefix=None if weight is None else prefix, prefix_weight=weight)

    free = sample(None)
    torch.testing.assert_close(sample(torch.zeros(horizon)), free)
    committed = 5
    weight = torch.zeros(horizon)
    weight[:committed] = 1.0
    weight[committed:committed + 4] = torch.linspace(0.8, 0.2, 4)
    guided = sample(weight)
    torch.testing.assert_close(guided[:, :committed], prefix[:, :committed])
    # The first free action is near the last committed one (the switch is smooth), closer
    # than the unguided chunk's.
    gap = (guided[:, committed] - prefix[:, committed - 1]).abs().max()
    assert gap < (free[:, committed] - prefix[:, committed - 1]).abs().max()
    with pytest.raises(ValueError, match="needs a weight per step"):
        model.sample(obs, {}, torch.Generator(), prefix=prefix, prefix_weight=weight[:3])
