"""Recording throughput: two 480x640 cameras at 30 fps plus the joint stream, fed in real time.

Budget (DESIGN.md §10): no dropped frame, and `append` cheap enough never to stall the
control loop. Baseline, measured in the same run on the same frames: raw PyAV encoding with
the recorder's encoder settings and no recorder at all — the frames/s this machine can encode.

Usage: python benchmarks/recording.py [--seconds 30] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from rich.console import Console
from rich.table import Table

from contract.episode import EpisodeSchema, Mode, Source, load_episode, validate_episode
from contract.recorder import MUXER_OPTIONS, EpisodeRecorder, x264_options

FPS = 30
HEIGHT, WIDTH = 480, 640
CAMERAS = {"wrist_left": (HEIGHT, WIDTH), "wrist_right": (HEIGHT, WIDTH)}
# ~100 float32 per step, as the control process records them.
SCHEMA = EpisodeSchema.of(**{name: ("float32", (17,)) for name in (
    "follower_position", "follower_velocity", "follower_torque", "leader_position", "action",
    "proposal")}, base_pose=("float32", (3,)), base_velocity=("float32", (3,)))


def synthetic_frames(n: int, seed: int) -> list[np.ndarray]:
    """Smooth gradients with a moving block and mild noise: compresses like a camera image,
    unlike pure noise (incompressible) or flat colour (free)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    frames = []
    for i in range(n):
        img = np.stack([(xx // 3 + 2 * i) % 256, (yy // 2 + i) % 256, (xx + yy) // 5 % 256], -1)
        img[200:280, (10 * i) % 560:(10 * i) % 560 + 80] = (240, 30, 30)
        img = img + rng.integers(0, 8, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames


def baseline_fps(frames: dict[str, list[np.ndarray]], count: int, out: Path) -> float:
    """Frames/s of bare PyAV encoding, both cameras in turn, as fast as possible."""
    outputs = {}
    for cam in frames:
        container = av.open(str(out / f"{cam}.mp4"), "w", format="mp4", options=MUXER_OPTIONS)
        stream = container.add_stream("libx264", rate=FPS, options=x264_options(FPS))
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        stream.codec_context.time_base = Fraction(1, FPS)
        outputs[cam] = (container, stream)
    start = time.perf_counter()
    for i in range(count):
        for cam, (container, stream) in outputs.items():
            frame = av.VideoFrame.from_ndarray(frames[cam][i % len(frames[cam])], format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
    for container, stream in outputs.values():
        for packet in stream.encode():
            container.mux(packet)
        container.close()
    return count * len(outputs) / (time.perf_counter() - start)


def record_paced(frames: dict[str, list[np.ndarray]], seconds: float, root: Path,
                 ) -> dict[str, float]:
    recorder = EpisodeRecorder(root, SCHEMA, task="bench", session_id="bench", operator="bench",
                               fps=FPS, cameras=CAMERAS)
    rng = np.random.default_rng(0)
    joints = {c.name: rng.normal(size=c.shape).astype(np.float32) for c in SCHEMA.fields}
    steps = int(seconds * FPS)
    latencies = np.empty(steps)
    recorder.start()
    wall0, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
    for i in range(steps):
        # Real time: the control process offers one step per 1/fps whatever the recorder does.
        time.sleep(max(0.0, wall0 + i / FPS - time.perf_counter()))
        fields = joints | {"t": i / FPS, "source": Source.POLICY, "mode": Mode.POLICY}
        images = {cam: f[i % len(f)] for cam, f in frames.items()}
        t0 = time.perf_counter()
        recorder.append(fields, images)
        latencies[i] = time.perf_counter() - t0
    path = recorder.finish()
    wall = time.perf_counter() - wall0
    # Everything but the feeding thread is the recorder's writers (and finish).
    writer_cpu = (time.process_time() - cpu0) - (time.thread_time() - main0)
    meta = load_episode(path).meta
    problems = validate_episode(path)
    if problems:
        raise SystemExit(f"recorded episode invalid: {problems}")
    return {
        "frames_offered": steps * len(CAMERAS),
        "frames_written": meta.num_steps * len(CAMERAS) - sum(meta.dropped_frames.values()),
        "frames_dropped": sum(meta.dropped_frames.values()),
        "append_mean_ms": float(latencies.mean() * 1e3),
        "append_p99_ms": float(np.percentile(latencies, 99) * 1e3),
        "append_max_ms": float(latencies.max() * 1e3),
        "writer_cpu_share": writer_cpu / wall,
        "output_mb_per_s": meta.total_bytes / 1e6 / wall,
        "wall_s": wall,
        "episode_mb": meta.total_bytes / 1e6,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    frames = {cam: synthetic_frames(2 * FPS, seed) for seed, cam in enumerate(CAMERAS)}
    scratch = Path(tempfile.mkdtemp(prefix="recording-bench-"))
    try:
        baseline = baseline_fps(frames, 10 * FPS, scratch)
        result = record_paced(frames, args.seconds, scratch)
    finally:
        shutil.rmtree(scratch)

    floats = sum(c.size for c in SCHEMA.fields)
    table = Table(title=f"Recording: 2 x {HEIGHT}x{WIDTH} @ {FPS} fps + {floats} float32/step,"
                  f" {args.seconds:.0f} s paced")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in result.items():
        table.add_row(key, f"{value:.3f}" if isinstance(value, float) else str(value))
    table.add_row("baseline: raw PyAV encode (frames/s)", f"{baseline:.1f}")
    table.add_row("needed (frames/s)", str(FPS * len(CAMERAS)))
    Console().print(table)

    args.out.mkdir(parents=True, exist_ok=True)
    report = {"machine": platform.processor() or platform.machine(), "fps": FPS,
              "frame_size": [HEIGHT, WIDTH], "cameras": len(CAMERAS),
              "floats_per_step": floats, "seconds": args.seconds,
              "recorder": result, "baseline_encode_fps": baseline}
    (args.out / "recording.json").write_text(json.dumps(report, indent=2) + "\n")
    if result["frames_dropped"]:
        raise SystemExit(f"{result['frames_dropped']} frames dropped")


if __name__ == "__main__":
    main()
