"""Benchmark the networks: training throughput and 16-rotation inference against a plain forward.

For each preset: samples/s of a full SGD training step (forward, loss, backward, step) at the
preset's input size, and the latency of ``mgmodel.infer.predict`` (rotate ×16, one forward,
softmax, rotate back, argmax) against one batched forward of the same 16 already-rotated images.
The target is predict ≤ 1.2× the plain forward. The variants are timed interleaved, repetition
by repetition, and medians reported (and the ratio of the fastest runs, the steadiest figure on a
loaded machine), because a shared machine's speed drifts between runs. On a shared 2-core box try
``--threads 1`` too: two OpenMP threads competing with other processes can be 10× slower.
Also times the 16 rotations themselves: torch ``grid_sample`` on the batch vs a cv2 loop.

    .venv/bin/python tools/bench_model.py                      # small and full on the CPU
    .venv/bin/python tools/bench_model.py --presets small --threads 1
    python tools/bench_model.py --device cuda --full-batch 8
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from mgdata.episode.labels import TABLE_GREY  # noqa: E402
from mgdata.episode.synthetic import synthetic_episode  # noqa: E402
from mgmodel.infer import predict, rotated_batch  # noqa: E402
from mgmodel.loss import model_loss  # noqa: E402
from mgmodel.nets import ModelConfig, count_parameters  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device) -> float:
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t0


def interleaved(fns: dict, reps: int, device: torch.device) -> dict[str, list[float]]:
    """Seconds of each run of each callable, run A, B, C, A, B, C, … after one warm-up round."""
    for fn in fns.values():
        fn()
    runs = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            runs[k].append(timed(fn, device))
    return runs


def train_rate(cfg: ModelConfig, batch: int, size: int, reps: int, device: torch.device) -> float:
    torch.manual_seed(0)
    model = cfg.build().to(device).train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    x = torch.rand(batch, 3, size, size, device=device)
    target = torch.randint(0, 3, (batch, size, size), device=device)
    weight = torch.tensor([120.0, 120.0, 0.1], device=device)[target]

    def step():
        loss = model_loss(model, model(x), target, weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return batch / statistics.median(interleaved({"train": step}, reps, device)["train"])


def infer_times(cfg: ModelConfig, size: int, reps: int, device: torch.device) -> dict[str, list[float]]:
    torch.manual_seed(0)
    model = cfg.build().to(device).eval()
    image = synthetic_episode(0, size=size).pre_rgb
    x16 = rotated_batch(image, 16, device)

    def plain():
        with torch.inference_mode():
            model(x16)

    return interleaved({"predict": lambda: predict(model, image),
                        "predict_nomaps": lambda: predict(model, image, return_maps=False),
                        "forward16": plain}, reps, device)


def rotation_times(size: int, reps: int, device: torch.device) -> dict[str, list[float]]:
    image = synthetic_episode(0, size=size).pre_rgb
    c = ((size - 1) / 2, (size - 1) / 2)
    mats = [cv2.getRotationMatrix2D(c, 22.5 * k, 1.0) for k in range(16)]

    def with_cv2():
        batch = np.stack([cv2.warpAffine(image, m, (size, size), flags=cv2.INTER_LINEAR,
                                         borderValue=TABLE_GREY) for m in mats])
        torch.from_numpy(batch).to(device).permute(0, 3, 1, 2).float().div_(255)

    return interleaved({"grid_sample": lambda: rotated_batch(image, 16, device), "cv2": with_cv2}, reps, device)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["small", "full"], choices=["small", "full"])
    p.add_argument("--arch", nargs="+", default=["metagrasp"], choices=["metagrasp", "mag", "mag-bg"])
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    p.add_argument("--size", type=int, default=None, help="input side in pixels (default: each preset's own)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's own)")
    p.add_argument("--small-batch", type=int, default=8, help="training batch of the small preset (default 8)")
    p.add_argument("--full-batch", type=int, default=None,
                   help="training batch of the full preset (default 8 on cuda, 2 on cpu to stay quick)")
    p.add_argument("--reps", type=int, default=None, help="timed repetitions per variant (default 5 small, 3 full)")
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--skip-infer", action="store_true")
    args = p.parse_args(argv)

    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: torch sees no CUDA device here")
    if args.threads:
        torch.set_num_threads(args.threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu, {torch.get_num_threads()} threads"
    print(f"# torch {torch.__version__} on {where}; load average {os.getloadavg()[0]:.2f} at start")

    rows = []
    for preset in args.presets:
        for arch in args.arch:
            cfg = ModelConfig.from_preset(preset, arch, **({"input_size": args.size} if args.size else {}))
            size = cfg.input_size
            reps = args.reps or (5 if preset == "small" else 3)
            batch = args.small_batch if preset == "small" else (args.full_batch or (8 if device.type == "cuda" else 2))
            row = dict(preset=preset, arch=arch, params=count_parameters(cfg.build()), size=size, batch=batch)
            if not args.skip_train:
                row["train"] = train_rate(cfg, batch, size, reps, device)
            if not args.skip_infer:
                row["times"] = infer_times(cfg, size, reps, device)
                row["rot"] = rotation_times(size, max(reps, 5), device)
            rows.append(row)
            print(f"# done {preset}/{arch}", flush=True)

    print(f"{'preset':6} {'arch':9} {'params':>11} {'size':>4} {'batch':>5} {'train samp/s':>12} "
          f"{'fwd16 ms':>9} {'predict ms':>10} {'ratio':>6} {'min-ratio':>9} {'nomaps ms':>9} {'ratio':>6} "
          f"{'rot16 torch ms':>14} {'rot16 cv2 ms':>12}")
    for r in rows:
        med = {k: 1000 * statistics.median(v) for k, v in r.get("times", {}).items()}
        low = {k: 1000 * min(v) for k, v in r.get("times", {}).items()}
        rot = {k: 1000 * statistics.median(v) for k, v in r.get("rot", {}).items()}

        def f(d, key, spec=".1f"):
            return format(d[key], spec) if key in d else "-"

        ratio = {"r": med["predict"] / med["forward16"], "m": low["predict"] / low["forward16"],
                 "n": med["predict_nomaps"] / med["forward16"]} if med else {}
        train = f"{r['train']:.2f}" if "train" in r else "-"
        print(f"{r['preset']:6} {r['arch']:9} {r['params']:>11,} {r['size']:>4} {r['batch']:>5} {train:>12} "
              f"{f(med, 'forward16'):>9} {f(med, 'predict'):>10} {f(ratio, 'r', '.3f'):>6} {f(ratio, 'm', '.3f'):>9} "
              f"{f(med, 'predict_nomaps'):>9} {f(ratio, 'n', '.3f'):>6} "
              f"{f(rot, 'grid_sample', '.2f'):>14} {f(rot, 'cv2', '.2f'):>12}")
    print(f"# load average {os.getloadavg()[0]:.2f} at end. Medians over interleaved repetitions; "
          "min-ratio: fastest predict / fastest fwd16. Target: predict ≤ 1.2× fwd16")
    return 0


if __name__ == "__main__":
    sys.exit(main())
