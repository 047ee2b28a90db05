"""Training and inference speed of the demo's policy, against this machine's own limit.

Prints, in one run:
- the measured matrix-multiply rate (fp32 and bf16, GFLOP/s) of this CPU with torch;
- the FLOPs per sample of the trainable part (trunk and heads; training ~ 3x forward) and of the
  frozen stem (run once per sample, when features are cached), counted by torch's FlopCounterMode;
- measured samples/s for caching, for training and for pretraining the stem (``crowdpilot
  pretrain``), and their ratio to the limit the matmul rate sets (the goal is at least half);
- batch-1 inference latency on one centre frame (p50, p99, and the first call, which compiles for
  torch-compile) for each runtime of :mod:`crowdpilot.policy.runtime`: eager float32, eager
  bfloat16 (folded batch norm, prepacked oneDNN convolutions), TorchInductor, ONNX Runtime;
- peak resident memory of the process.

    python benchmarks/train_speed.py [--samples 4096] [--threads 2] [--freeze-until layer3]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import statistics
import tempfile
import time
import warnings

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode


def matmul_gflops(dtype: torch.dtype, n: int = 1024, reps: int = 20) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(3):
        a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def timed(fn, n: int) -> list[float]:
    """Seconds per call of ``fn`` over ``n`` calls, after 10 warm-up calls."""
    for _ in range(10):
        fn()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return times


def flops(fn, *args) -> int:
    with FlopCounterMode(display=False) as counter:
        fn(*args)
    return counter.get_total_flops()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=4096, help="cached samples to train one epoch on")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pretrain-steps", type=int, default=40, help="steps of batch 64 of the stem's pretraining")
    ap.add_argument("--freeze-until", default=None,
                    help="last frozen stage (default: the demo's, from crowdpilot.experiment)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")

    from crowdpilot.experiment import ExperimentConfig
    from crowdpilot.learning.bc import TrainConfig, new_policy, train_bc
    from crowdpilot.learning.dataset import CachedSamples
    from crowdpilot.policy.export import export_onnx, onnx_session
    from crowdpilot.policy.runtime import TorchPolicy, cpu_has_bf16, prepacked_stem

    cfg = ExperimentConfig().policy  # the demo's policy
    if args.freeze_until:
        cfg = dataclasses.replace(cfg, freeze_until=args.freeze_until)
    print(f"policy: {cfg.backbone} frozen to {cfg.freeze_until}, {cfg.image_width}x{cfg.image_height} "
          f"cropped by {cfg.crop_top} rows")
    model = new_policy(cfg)
    # one sample's input: with motion_gap the current image and an earlier one (6 channels)
    frames = torch.randint(0, 256, (256, cfg.image_height, cfg.image_width, cfg.input_channels), dtype=torch.uint8)
    feats = model.stem_features(frames[:1])
    stem_flops = flops(model.stem_features, frames[:1])
    head_flops = flops(model.heads, feats)
    fp32, bf16 = matmul_gflops(torch.float32), matmul_gflops(torch.bfloat16)

    prepacked = prepacked_stem(model)
    native = cpu_has_bf16()
    if not native:
        print("this CPU has no bfloat16 units: training and caching run in float32 (bf16 rows not run)")
    with torch.no_grad():
        for name, enabled, stem in (("bf16 prepacked (what training uses)", True, prepacked),
                                    ("bf16 autocast", True, None), ("fp32", False, None)):
            if enabled and not native:
                continue
            if name.startswith("bf16 prepacked") and stem is None:
                print("caching: no prepacked bf16 stem on this CPU")
                continue
            for rep in range(3):  # the first call creates oneDNN's primitives
                if rep == 1:
                    t = time.perf_counter()
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled and stem is None):
                    (stem or model.stem_features)(frames)
            rate = 2 * len(frames) / (time.perf_counter() - t)
            limit = (bf16 if enabled else fp32) * 1e9 / stem_flops
            print(f"caching (frozen stem fwd), {name}: {rate:7.0f} samples/s, limit {limit:7.0f}, "
                  f"ratio {rate / limit:.2f}")

    rng = np.random.default_rng(0)
    n = args.samples
    samples = CachedSamples(
        features=torch.randn(n, *feats.shape[1:]).to(torch.float16),
        subtask=torch.from_numpy(rng.integers(0, 4, n)),
        steer_deg=torch.from_numpy(rng.uniform(-30, 30, n).astype(np.float32)),
        speed_mps=torch.from_numpy(rng.uniform(0, 1.5, n).astype(np.float32)),
        weight=torch.ones(n), meta_weight=torch.ones(n))
    for name, enabled, matmul_grad in (("bf16", True, True), ("bf16, oneDNN convolutions", True, False),
                                       ("fp32", False, True), ("fp32, oneDNN convolutions", False, False)):
        if enabled and not native:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            rows = train_bc(new_policy(cfg), samples, f"{tmp}/p.pt",
                            TrainConfig(epochs=1, bf16=enabled, matmul_weight_grad=matmul_grad))
        rate = rows[0]["samples_per_s"]
        limit = (bf16 if enabled else fp32) * 1e9 / (3 * head_flops)
        print(f"training (trunk + heads), {name}: {rate:7.0f} samples/s, limit {limit:7.0f}, ratio {rate / limit:.2f}")

    # pretraining the stem on part labels (crowdpilot pretrain; float32, NCHW), random frames and labels
    from crowdpilot.learning.pretrain import PretrainConfig, pretrain_stem
    from crowdpilot.sim.scene import PARTS

    parts = rng.integers(0, len(PARTS), frames.shape[:3]).astype(np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        record = pretrain_stem(cfg, [(frames[..., :3].numpy(), parts)], PretrainConfig(episodes=1, held_out=0,
                                                                               steps=args.pretrain_steps),
                               f"{tmp}/stem.pth")
    limit = fp32 * 1e9 / (3 * stem_flops)
    print(f"pretraining (stem + parts head), fp32: {record['samples_per_s']:7.0f} samples/s, limit {limit:7.0f} "
          f"(the stem's FLOPs alone), ratio {record['samples_per_s'] / limit:.2f}")

    model.eval()
    frame = frames[0].numpy()
    latency = {}
    for runtime in ("torch", *(("torch-bf16",) if native else ()), "torch-compile"):
        policy = TorchPolicy(model, runtime)
        x = torch.from_numpy(frame)[None]
        t = time.perf_counter()
        policy.probabilities(x)  # torch-compile compiles here
        first = time.perf_counter() - t
        latency[runtime] = (first, timed(lambda p=policy, x=x: p.probabilities(x), 300))
    with tempfile.TemporaryDirectory() as tmp:
        session = onnx_session(export_onnx(model, f"{tmp}/p.onnx"), threads=args.threads)
        latency["onnx"] = (0.0, timed(lambda: session.run(None, {"frames": frame[None]}), 500))

    def pct(ts, q):
        return 1e3 * float(np.percentile(ts, q))

    print(f"matmul: fp32 {fp32:.0f} GFLOP/s, bf16 {bf16:.0f} GFLOP/s ({args.threads} threads)")
    print(f"FLOPs per sample: stem {stem_flops / 1e6:.0f} M (once, cached), trunk+heads {head_flops / 1e6:.0f} M fwd; "
          f"cache {feats[0].numel() * 2 / 1024:.0f} KiB per sample (float16)")
    reference = statistics.median(latency["torch"][1])
    for runtime, (first, ts) in latency.items():
        print(f"inference batch 1, {cfg.image_width}x{cfg.image_height}, {runtime:13s}: p50 {pct(ts, 50):5.2f} ms, "
              f"p99 {pct(ts, 99):5.2f} ms, first call {first:5.1f} s "
              f"({reference / statistics.median(ts):.1f}x eager float32)")
    print(f"peak resident memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB "
          f"({n} cached samples)")


if __name__ == "__main__":
    main()
