"""Which signal should make the copilot ask for help? Candidates computed on recorded DAgger
rounds, each from the checkpoint that drove its round, and scored as help requests against
where the operator actually took over.

A request on a step the policy drove is right when the operator took over within
``window`` seconds after it; on any other step the policy drove it is a false alarm. A
take-over counts as foretold when a request came in its window. The candidates, each per
policy step, from what the robot has when it acts:

- ``spread``: of several chunks sampled for the step's observation (today's doubt,
  `policy_adapter.doubt`), and per arm, so that a request can say which arm;
- ``denoising``: how badly the network predicts the noise it is given on its own chunk,
  averaged over noise draws and levels (an ensemble of noise predictions; the diffusion
  loss, large where the observation is unlike the training data);
- ``consecutive``: how far the step's chunk departs from the one computed an action
  horizon earlier, over the actions both cover (the replanning's disagreement);
- ``classifier``: a logistic regression on the three and the arm's speed, trained on the
  calibration rounds' take-overs;
- each of the first three on its policy's own scale (``.../own``): over the median of the
  same checkpoint's recent values (`control.core.own_scale`), since a threshold in the
  signal's units does not carry over from one checkpoint to another.

Thresholds are chosen on calibration rounds and measured on held-out ones.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from contract.episode import Source, intervention_segments, load_episode
from control.core.own_scale import OwnScale
from control.robot.description import ARM_SIDES
from learning.checkpoint import Checkpoint
from learning.dataset import find_episode_dirs, history_rows

RAW_SIGNALS = ("spread", "denoising", "consecutive")
OWN_SCALE = "/own"  # suffix: the signal over its checkpoint's own recent median
SIGNALS = (*RAW_SIGNALS, "classifier", *(name + OWN_SCALE for name in RAW_SIGNALS))
# Noise levels (fractions of the training schedule) the denoising error is averaged over.
DENOISING_LEVELS = (0.2, 0.5, 0.8)


@dataclass
class EpisodeSignals:
    """One recorded episode: per step, who drove, the time, each candidate signal and the
    spread per arm; and where each take-over began."""

    episode_id: str
    t: np.ndarray  # (n,)
    policy: np.ndarray  # (n,) bool: the policy drove the step
    takeovers: list[int]  # first step of each take-over
    signals: dict[str, np.ndarray]  # name -> (n,) (NaN where there is none)
    arm_spread: np.ndarray  # (n, arms)
    arm_speed: np.ndarray  # (n,) largest arm-joint speed read (rad/s)
    checkpoint: str = ""  # the policy that drove it: whose own scale its signals are on

    def to_dict(self) -> dict[str, Any]:
        return {"episode_id": self.episode_id, "checkpoint": self.checkpoint,
                "t": self.t.tolist(),
                "policy": self.policy.tolist(), "takeovers": self.takeovers,
                "signals": {k: _nan_list(v) for k, v in self.signals.items()},
                "arm_spread": _nan_list(self.arm_spread), "arm_speed": self.arm_speed.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeSignals:
        def arr(v: Any) -> np.ndarray:
            return np.array(v, dtype=float)  # None becomes NaN

        return cls(d["episode_id"], arr(d["t"]), np.asarray(d["policy"], bool),
                   list(d["takeovers"]), {k: arr(v) for k, v in d["signals"].items()},
                   arr(d["arm_spread"]), arr(d["arm_speed"]), d.get("checkpoint", ""))


def _nan_list(a: np.ndarray) -> Any:
    """JSON has no NaN: a missing value is null."""
    if a.ndim > 1:
        return [_nan_list(row) for row in a]
    return [float(x) if np.isfinite(x) else None for x in a]


# -- computing the signals --------------------------------------------------------------


@dataclass(frozen=True)
class SignalConfig:
    samples: int = 4  # chunks sampled per observation for the spread (as `--doubt-samples 4`)
    noise_draws: int = 2  # per noise level, for the denoising error
    batch: int = 32  # observations per forward pass
    seed: int = 0


def episode_signals(checkpoint: Checkpoint, episode_dir: Path, config: SignalConfig,
                    device: str = "cpu") -> EpisodeSignals:
    """The candidates at every step of one episode, from the policy ``checkpoint`` (the
    one that drove it): each step's observation history as the policy saw it."""
    episode = load_episode(episode_dir)
    steps, meta = episode.steps, episode.meta
    policy_config = checkpoint.policy_config
    if policy_config.cameras:
        raise ValueError("help signals are computed for state policies here: a camera "
                         "policy's frames would be decoded for every step")
    n = meta.num_steps
    layout = checkpoint.layout
    raw = layout.rows(steps)
    obs = checkpoint.normalizer.obs.normalize(raw.astype(np.float64))
    rows = history_rows(np.arange(n), policy_config.obs_horizon, n)
    # Only where the policy drove: the steps a request is scored on.
    source = steps["source"]
    driven = np.flatnonzero(source == Source.POLICY)
    windows = torch.from_numpy(obs[rows[driven]]).float()  # (m, To, D)
    model = checkpoint.build_model(device)
    robot = checkpoint.robot
    arms = [robot.arm_indices_of(side) for side in ARM_SIDES]
    gen = torch.Generator(device=device)
    gen.manual_seed(config.seed)
    k, horizon = config.samples, policy_config.action_horizon
    m = len(driven)
    first = np.full((n, policy_config.pred_horizon, len(robot.action_names)), np.nan)
    spread = np.full((n, len(arms)), np.nan)
    overall = np.full(n, np.nan)
    denoising = np.full(n, np.nan)
    with torch.inference_mode():
        for start in range(0, m, config.batch):
            x = windows[start:start + config.batch].to(device)
            b = len(x)
            sample = model.sample(x.repeat_interleave(k, dim=0), {}, gen)  # (b*k, H, A)
            chunks = checkpoint.normalizer.action.denormalize(
                sample.double().cpu().numpy()).reshape(b, k, *sample.shape[1:])
            at = driven[start:start + b]
            first[at] = chunks[:, 0]
            std = chunks[:, :, :horizon].std(axis=1)  # (b, horizon, A)
            for a, idx in enumerate(arms):
                spread[at, a] = std[..., idx].max(axis=-1).mean(axis=-1)
            overall[at] = std[..., robot.arm_indices].max(axis=-1).mean(axis=-1)
            denoising[at] = _denoising_error(
                model, x, sample.reshape(b, k, *sample.shape[1:])[:, 0], gen, config)
    # NaN where the chunk a horizon before was not the policy's (the episode's start, or
    # just after the operator handed back).
    consecutive = np.full(n, np.nan)
    if n > horizon:
        overlap = policy_config.pred_horizon - horizon
        now = first[horizon:, :overlap][..., robot.arm_indices]
        before = first[:-horizon, horizon:horizon + overlap][..., robot.arm_indices]
        consecutive[horizon:] = np.abs(now - before).max(axis=-1).mean(axis=-1)
    velocity = steps["follower_velocity"].reshape(n, -1)[:, robot.arm_indices]
    return EpisodeSignals(
        meta.episode_id, steps["t"].astype(float), source == Source.POLICY,
        [s for s, _ in intervention_segments(source)],
        {"spread": overall, "denoising": denoising, "consecutive": consecutive},
        spread, np.abs(velocity).max(axis=1))


def _denoising_error(model: Any, obs: torch.Tensor, chunk: torch.Tensor,
                     gen: torch.Generator, config: SignalConfig) -> np.ndarray:
    """Mean squared error of the network's noise prediction on its own (normalised) chunk,
    over ``noise_draws`` draws at each of `DENOISING_LEVELS`: (b,)."""
    cond = model.encoder(obs, {})
    total = torch.zeros(len(obs))
    count = 0
    steps = model.config.num_train_timesteps
    for level in DENOISING_LEVELS:
        t = torch.full((len(obs),), int(level * (steps - 1)), dtype=torch.long)
        for _ in range(config.noise_draws):
            noise = torch.randn(chunk.shape, generator=gen)
            pred = model.unet(model.noise_scheduler.add_noise(chunk, noise, t), t, cond)
            total += ((pred - noise) ** 2).mean(dim=(1, 2)).cpu()
            count += 1
    return (total / count).double().numpy()


def round_signals(checkpoint: Checkpoint, round_dir: Path, config: SignalConfig,
                  device: str = "cpu",
                  on_episode: Callable[[EpisodeSignals], None] | None = None
                  ) -> list[EpisodeSignals]:
    out = []
    for path in find_episode_dirs([round_dir]):
        e = episode_signals(checkpoint, path, config, device)
        out.append(e)
        if on_episode is not None:
            on_episode(e)
    return out


# -- scoring them as help requests ------------------------------------------------------


def _labels(e: EpisodeSignals, window: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """The policy steps far from any take-over (where a request is a false alarm), and
    each take-over's window of policy steps before it (where one is right)."""
    near = np.zeros(len(e.t), bool)
    windows = []
    for start in e.takeovers:
        span = e.policy & (e.t >= e.t[start] - window) & (e.t < e.t[start])
        near |= span
        windows.append(span)
    return e.policy & ~near, windows


def features(e: EpisodeSignals) -> np.ndarray:
    """The classifier's inputs per step: the three signals (a missing consecutive one as
    0, with an indicator) and the arm's speed."""
    consecutive = e.signals["consecutive"]
    return np.column_stack([e.signals["spread"], e.signals["denoising"],
                            np.nan_to_num(consecutive), np.isnan(consecutive),
                            e.arm_speed])


@dataclass
class Classifier:
    """A logistic regression on `features`, standardised; its output is the probability
    that the operator takes over within the window."""

    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float

    def __call__(self, x: np.ndarray) -> np.ndarray:
        z = ((x - self.mean) / self.scale) @ self.weights + self.bias
        return np.asarray(1.0 / (1.0 + np.exp(-z)))

    @classmethod
    def fit(cls, episodes: Sequence[EpisodeSignals], window: float, steps: int = 2000,
            seed: int = 0) -> Classifier:
        xs, ys = [], []
        for e in episodes:
            quiet, windows = _labels(e, window)
            near = np.zeros(len(e.t), bool)
            for span in windows:
                near |= span
            x = features(e)
            xs += [x[quiet], x[near]]
            ys += [np.zeros(int(quiet.sum())), np.ones(int(near.sum()))]
        x, y = np.concatenate(xs), np.concatenate(ys)
        if y.sum() == 0 or y.sum() == len(y):
            raise ValueError("the calibration rounds need policy steps both before take-overs "
                             "and far from them")
        mean, scale = x.mean(axis=0), x.std(axis=0) + 1e-9
        torch.manual_seed(seed)
        xt = torch.from_numpy((x - mean) / scale).float()
        yt = torch.from_numpy(y).float()
        w = torch.zeros(x.shape[1], requires_grad=True)
        b = torch.zeros(1, requires_grad=True)
        # Classes weighed equally: take-over windows are a few percent of the steps.
        pos = float(y.mean())
        sample_weight = torch.where(yt > 0, 0.5 / pos, 0.5 / (1 - pos))
        opt = torch.optim.LBFGS([w, b], max_iter=steps, line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = (torch.nn.functional.binary_cross_entropy_with_logits(
                xt @ w + b, yt, reduction="none") * sample_weight).mean() + 1e-3 * (w ** 2).sum()
            loss.backward()
            return loss

        opt.step(closure)
        return cls(mean, scale, w.detach().numpy().astype(float), float(b.item()))


@dataclass
class Roc:
    """Help requests above each threshold: the take-overs they foretold, the policy steps
    they bothered the operator on."""

    thresholds: list[float]
    recall: list[float]
    false_alarms: list[float]
    takeovers: int
    quiet_steps: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _scored(scores: Sequence[tuple[EpisodeSignals, np.ndarray]], window: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Each take-over's highest score in its window (-inf: no policy step there), and the
    score of every quiet policy step, both sorted."""
    hits, quiet = [], []
    for e, s in scores:
        q, windows = _labels(e, window)
        quiet.append(s[q & np.isfinite(s)])
        for w in windows:
            ok = w & np.isfinite(s)
            hits.append(float(s[ok].max()) if ok.any() else -np.inf)
    return np.sort(np.asarray(hits, float)), np.sort(np.concatenate(quiet) if quiet
                                                     else np.zeros(0))


def roc(scores: Sequence[tuple[EpisodeSignals, np.ndarray]], window: float) -> Roc:
    """``scores``: each episode with its per-step score (higher: ask sooner). A request is
    raised strictly above the threshold."""
    h, z = _scored(scores, window)
    thresholds = np.concatenate([[-np.inf], np.unique(np.concatenate([h[np.isfinite(h)], z]))])
    # No take-over (or no quiet step) scored, as when every score is still undefined: none
    # foretold (or none raised in vain) at any threshold, not all of them.
    recall = (1.0 - np.searchsorted(h, thresholds, side="right") / len(h) if len(h)
              else np.zeros(len(thresholds)))
    alarms = (1.0 - np.searchsorted(z, thresholds, side="right") / len(z) if len(z)
              else np.zeros(len(thresholds)))
    return Roc(thresholds.tolist(), recall.tolist(), alarms.tolist(), len(h), len(z))


def at_threshold(scores: Sequence[tuple[EpisodeSignals, np.ndarray]], window: float,
                 threshold: float) -> tuple[float, float]:
    """(recall, false-alarm rate) of requests above ``threshold``."""
    h, z = _scored(scores, window)
    return (float(np.mean(h > threshold)) if len(h) else 0.0,
            float(np.mean(z > threshold)) if len(z) else 0.0)


def operating_point(curve: Roc, max_false_alarms: float) -> tuple[float, float, float]:
    """(threshold, recall, false alarms): the most take-overs foretold at no more than
    ``max_false_alarms`` of the quiet policy steps."""
    ok = [i for i, fa in enumerate(curve.false_alarms) if fa <= max_false_alarms + 1e-12]
    best = max(ok, key=lambda i: (curve.recall[i], -curve.false_alarms[i]))
    return curve.thresholds[best], curve.recall[best], curve.false_alarms[best]


@dataclass
class SignalResult:
    signal: str
    threshold: float  # chosen on the calibration rounds
    calibration: tuple[float, float]  # (recall, false alarms) there
    held_out: tuple[float, float]  # and on the held-out rounds, at the same threshold
    held_out_auc: float
    held_out_roc: Roc = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["held_out_roc"] = self.held_out_roc.to_dict()
        return d


def auc(curve: Roc) -> float:
    """Area under recall against false alarms."""
    fa, rec = np.asarray(curve.false_alarms)[::-1], np.asarray(curve.recall)[::-1]
    return float(np.sum(np.diff(fa) * (rec[1:] + rec[:-1]) / 2))


def own_scale_scores(episodes: Sequence[EpisodeSignals], name: str) -> list[np.ndarray]:
    """Each episode's ``name`` signal over the median of its checkpoint's values before it,
    the episodes of one checkpoint taken in the order given (as they were recorded): what
    the copilot would have seen live, scale and all."""
    scales: dict[str, OwnScale] = {}
    return [scales.setdefault(e.checkpoint, OwnScale()).ratios(
        np.where(e.policy, e.signals[name], np.nan)) for e in episodes]


def compare(calibration: Sequence[EpisodeSignals], held_out: Sequence[EpisodeSignals],
            window: float = 2.0, max_false_alarms: float = 0.10) -> list[SignalResult]:
    """Each candidate: a threshold chosen on ``calibration`` at no more than
    ``max_false_alarms``, then measured on ``held_out``."""
    classifier = Classifier.fit(calibration, window)

    def scores(episodes: Sequence[EpisodeSignals], name: str) -> list[np.ndarray]:
        if name == "classifier":
            return [classifier(features(e)) for e in episodes]
        if name.endswith(OWN_SCALE):
            return own_scale_scores(episodes, name.removesuffix(OWN_SCALE))
        return [e.signals[name] for e in episodes]

    results = []
    for name in SIGNALS:
        cal = roc(list(zip(calibration, scores(calibration, name), strict=True)), window)
        threshold, recall, alarms = operating_point(cal, max_false_alarms)
        scored = list(zip(held_out, scores(held_out, name), strict=True))
        test = roc(scored, window)
        results.append(SignalResult(name, threshold, (recall, alarms),
                                    at_threshold(scored, window, threshold), auc(test), test))
    return results
