"""`robocopilot help-signals`: the help-request candidates computed on recorded DAgger
rounds (`learning.help_signals`), a threshold for each chosen on calibration rounds and
measured on held-out ones; a table, results JSON and the ROC curves."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from rich import progress
from rich.console import Console
from rich.table import Table

from learning.help_signals import (
    OWN_SCALE,
    EpisodeSignals,
    SignalConfig,
    SignalResult,
    compare,
)


def _cache_name(folder: Path, checkpoint: Path) -> str:
    return f"{folder.parent.name}-{folder.name}-{checkpoint.stem}.json"


def signals(rounds: list[tuple[Path, Path]], out: Path, config: SignalConfig, what: str
            ) -> list[EpisodeSignals]:
    """Each round's signals, computed once and kept in ``out`` (a stopped run goes on)."""
    from contract.episode import read_meta
    from learning.checkpoint import load_checkpoint
    from learning.dataset import find_episode_dirs
    from learning.help_signals import episode_signals

    cache = out / "signals"
    cache.mkdir(parents=True, exist_ok=True)
    found: list[EpisodeSignals] = []
    todo = []
    for folder, checkpoint in rounds:
        file = cache / _cache_name(folder, checkpoint)
        if file.is_file():
            found += [replace(EpisodeSignals.from_dict(d), checkpoint=str(checkpoint))
                      for d in json.loads(file.read_text())]
        else:
            todo.append((folder, checkpoint, file))
    total = sum(len(find_episode_dirs([f])) for f, _, _ in todo)
    bar = progress.Progress(progress.TextColumn("{task.description}"), progress.BarColumn(),
                            progress.MofNCompleteColumn(), progress.TimeRemainingColumn(),
                            console=Console(stderr=True))
    with bar:
        task = bar.add_task(f"help signals ({what})", total=total)
        for folder, checkpoint, file in todo:
            policy = load_checkpoint(checkpoint)
            done = []
            # In the order they were recorded: a signal's own scale is the median of what
            # its policy showed before it (learning.help_signals.own_scale_scores).
            paths = sorted(find_episode_dirs([folder]), key=lambda p: read_meta(p).created_at)
            for path in paths:
                done.append(replace(episode_signals(policy, path, config),
                                    checkpoint=str(checkpoint)))
                bar.advance(task)
            file.write_text(json.dumps([e.to_dict() for e in done]))
            found += done
    return found


def table(results: list[SignalResult], window: float, max_false_alarms: float) -> Table:
    t = Table(title=f"help requests: a take-over foretold within {window:g} s, at most "
                    f"{max_false_alarms:.0%} false alarms on the calibration rounds")
    for col in ("signal", "threshold", "calibration: foretold", "false alarms",
                "held out: foretold", "false alarms", "held-out AUC"):
        t.add_column(col, justify="left" if col == "signal" else "right")
    for r in results:
        t.add_row(r.signal, f"{r.threshold:.4g}", f"{r.calibration[0]:.0%}",
                  f"{r.calibration[1]:.1%}", f"{r.held_out[0]:.0%}", f"{r.held_out[1]:.1%}",
                  f"{r.held_out_auc:.2f}")
    return t


def plot(results: list[SignalResult], path: Path, max_false_alarms: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    for r in results:
        roc = r.held_out_roc
        ax.step(roc.false_alarms, roc.recall, where="post",
                ls="--" if r.signal.endswith(OWN_SCALE) else "-",
                label=f"{r.signal} (AUC {r.held_out_auc:.2f})")
        ax.plot([r.held_out[1]], [r.held_out[0]], "o", color=ax.lines[-1].get_color())
    ax.axvline(max_false_alarms, color="grey", ls=":", lw=1)
    ax.axhline(0.8, color="grey", ls=":", lw=1)
    ax.set(xlabel="false alarms (share of quiet policy steps)",
           ylabel="take-overs foretold within the window", xlim=(0, 1), ylim=(0, 1.02),
           title="help requests on held-out rounds (dots: calibrated thresholds)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    config = SignalConfig(samples=args.samples, seed=args.seed)
    calibration = signals(args.calibration, out, config, "calibration rounds")
    held_out = signals(args.held_out, out, config, "held-out rounds")
    results = compare(calibration, held_out, args.window, args.max_false_alarms)
    record = {"window": args.window, "max_false_alarms": args.max_false_alarms,
              "samples": args.samples,
              "calibration": {"rounds": [f"{f}={c}" for f, c in args.calibration],
                              "episodes": len(calibration),
                              "takeovers": sum(len(e.takeovers) for e in calibration)},
              "held_out": {"rounds": [f"{f}={c}" for f, c in args.held_out],
                           "episodes": len(held_out),
                           "takeovers": sum(len(e.takeovers) for e in held_out)},
              "results": [r.to_dict() for r in results]}
    (out / "results.json").write_text(json.dumps(record, indent=1))
    plot(results, out / "roc.png", args.max_false_alarms)
    if args.json:
        print(json.dumps(record))
    else:
        Console().print(table(results, args.window, args.max_false_alarms))
    return 0
