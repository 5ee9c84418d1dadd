"""Per-image depth latency: OnnxDepth vs the same network run directly in torch (CPU).

The network has Depth Anything v2 Small's size and shape -- a ViT-S/14 encoder (patch 14, dim 384,
12 layers, 6 heads, 37x37 tokens + cls at 518x518) and a DPT-like convolutional decoder (features
from layers 2, 5, 8, 11 projected to 48/96/192/384 channels, reassembled at 4x/2x/1x/0.5x, fused at
64 channels, a small head), about 24.8 M parameters -- with random weights built at run time (no
download). It is exported to ONNX in the common Depth Anything v2 convention (input ``image``
``[1, 3, 518, 518]``, output ``depth`` ``[1, 518, 518]``), which ``OnnxDepth`` detects as
``depth-anything-v2``.

Rows (median milliseconds per image over ``--repeats`` runs):

* ``torch network``: ``net(x)`` on the already normalised input (inference mode);
* ``TorchDepth``: the full torch path (checks, resize/normalise, network, resize back);
* ``onnxruntime session``: ``session.run`` on the prepared array only;
* ``OnnxDepth``: the full ONNX path (checks, preprocessing, session, postprocessing).

The rows run round-robin (one run of each per round) after the warm-up, so load from other
processes on a shared machine affects them alike; the load average is recorded in the JSON.

Usage::

    python benchmarks/bench_depth.py --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from depthguided_torch.depth.families import family_spec  # noqa: E402
from depthguided_torch.depth.processing import prepare_depth_input  # noqa: E402
from depthguided_torch.depth.sources import OnnxDepth, TorchDepth  # noqa: E402

# -- a Depth Anything v2 Small-sized network ------------------------------------------------


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.ls1 = nn.Parameter(torch.full((dim,), 1e-1))
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.fc1 = nn.Linear(dim, int(dim * mlp_ratio))
        self.fc2 = nn.Linear(int(dim * mlp_ratio), dim)
        self.ls2 = nn.Parameter(torch.full((dim,), 1e-1))

    def forward(self, x):
        b, n, c = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        attn = torch.softmax((q @ k.transpose(-2, -1)) * (c // self.heads) ** -0.5, dim=-1)
        y = (attn @ v).transpose(1, 2).reshape(b, n, c)
        x = x + self.ls1 * self.proj(y)
        return x + self.ls2 * self.fc2(F.gelu(self.fc1(self.norm2(x))))


class ResidualConvUnit(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class Fusion(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.res1 = ResidualConvUnit(ch)
        self.res2 = ResidualConvUnit(ch)
        self.out = nn.Conv2d(ch, ch, 1)

    def forward(self, x, skip=None, size=None):
        if skip is not None:
            x = x + self.res1(skip)
        x = self.res2(x)
        x = F.interpolate(x, size=size, scale_factor=None if size else 2.0, mode="bilinear", align_corners=True)
        return self.out(x)


class DepthAnythingSmallLike(nn.Module):
    """ViT-S/14 + DPT-like decoder, random weights; (B, 3, 518, 518) -> (B, 518, 518)."""

    def __init__(self, size: int = 518, dim: int = 384, depth: int = 12, heads: int = 6,
                 features: int = 64, out_channels=(48, 96, 192, 384), layers=(2, 5, 8, 11)):
        super().__init__()
        self.grid = size // 14
        self.layers = layers
        self.patch = nn.Conv2d(3, dim, 14, 14)
        self.cls = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.pos = nn.Parameter(torch.randn(1, 1 + self.grid ** 2, dim) * 0.02)
        self.blocks = nn.ModuleList([Block(dim, heads) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.project = nn.ModuleList([nn.Conv2d(dim, c, 1) for c in out_channels])
        self.resize = nn.ModuleList([
            nn.ConvTranspose2d(out_channels[0], out_channels[0], 4, 4),
            nn.ConvTranspose2d(out_channels[1], out_channels[1], 2, 2),
            nn.Identity(),
            nn.Conv2d(out_channels[3], out_channels[3], 3, 2, padding=1),
        ])
        self.layer_rn = nn.ModuleList([nn.Conv2d(c, features, 3, padding=1, bias=False) for c in out_channels])
        self.fuse = nn.ModuleList([Fusion(features) for _ in range(4)])
        self.head1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.head2 = nn.Conv2d(features // 2, 32, 3, padding=1)
        self.head3 = nn.Conv2d(32, 1, 1)
        nn.init.constant_(self.head3.bias, 1.0)  # random weights: keep the ReLU output off zero

    def forward(self, x):
        b, _, h, w = x.shape
        t = self.patch(x).flatten(2).transpose(1, 2)
        t = torch.cat([self.cls.expand(b, -1, -1), t], dim=1) + self.pos
        feats = []
        for i, blk in enumerate(self.blocks):
            t = blk(t)
            if i in self.layers:
                feats.append(self.norm(t)[:, 1:].transpose(1, 2).reshape(b, -1, self.grid, self.grid))
        l1, l2, l3, l4 = [rn(rs(pr(f))) for f, pr, rs, rn in zip(feats, self.project, self.resize, self.layer_rn)]
        p = self.fuse[3](l4, size=l3.shape[-2:])
        p = self.fuse[2](p, l3, size=l2.shape[-2:])
        p = self.fuse[1](p, l2, size=l1.shape[-2:])
        p = self.fuse[0](p, l1)
        p = F.interpolate(self.head1(p), size=(h, w), mode="bilinear", align_corners=True)
        d = F.relu(self.head3(F.relu(self.head2(p))))
        return d[:, 0]


# -- timing -----------------------------------------------------------------------------------


def time_interleaved(fns, repeats: int, warmup: int):
    """Run every path ``warmup`` times, then ``repeats`` rounds of each path once, round-robin,
    so load from other processes on a shared machine hits all rows alike. Returns ms samples."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    samples = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            samples[name].append((time.perf_counter() - t0) * 1e3)
    return samples


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per row (default 5)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed runs per row first (default 2)")
    ap.add_argument("--size", type=int, default=518, help="network input side, a multiple of 14 (default 518)")
    ap.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                    help="input image size (default: the network size, so no resize work)")
    ap.add_argument("--threads", type=int, default=None,
                    help="threads for torch and onnxruntime (default: torch.get_num_threads())")
    ap.add_argument("--opset", type=int, default=17)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "results" / "bench_depth.json")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0 or args.size % 14:
        ap.error("--repeats must be >= 1, --warmup >= 0 and --size a multiple of 14")

    threads = args.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.manual_seed(args.seed)
    net = DepthAnythingSmallLike(size=args.size).eval()
    params = sum(p.numel() for p in net.parameters())
    h, w = args.image_size or (args.size, args.size)
    image = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(args.seed))

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "depth_anything_v2_small_like.onnx"
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(net, (torch.rand(1, 3, args.size, args.size),), str(path), input_names=["image"],
                              output_names=["depth"], opset_version=args.opset, dynamo=False)
        export_s = time.perf_counter() - t0
        onnx_mb = path.stat().st_size / 2 ** 20
        est = OnnxDepth(path, family="auto", threads=threads)
        ref = TorchDepth.from_family(net, "depth-anything-v2", input_size=args.size)
        spec = family_spec("depth-anything-v2")
        x = prepare_depth_input(image, est.network_size(h, w), mean=spec.mean, std=spec.std)
        x_np = x.numpy()
        session = est._session

        def torch_net():
            with torch.inference_mode():
                net(x)

        load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
        samples = time_interleaved({
            "torch network": torch_net,
            "TorchDepth": lambda: ref(image),
            "onnxruntime session": lambda: session.run(None, {"image": x_np}),
            "OnnxDepth": lambda: est(image),
        }, args.repeats, args.warmup)
        load_after = os.getloadavg() if hasattr(os, "getloadavg") else None
        rows = list(samples.items())
        out_onnx, out_torch = est(image), ref(image)
        max_diff = float((out_onnx - out_torch).abs().max())
        out_range = [float(out_torch.min()), float(out_torch.max())]
        family = est.family

    base = statistics.median(rows[0][1])
    results = [{"name": n, "median_ms": statistics.median(s), "min_ms": min(s),
                "ratio_vs_torch_network": statistics.median(s) / base, "samples_ms": s} for n, s in rows]
    print(f"Depth Anything v2 Small-like network: {params / 1e6:.2f} M parameters, random weights, "
          f"detected family {family!r}")
    print(f"network input {args.size}x{args.size}, image {h}x{w}, batch 1, {threads} threads, CPU "
          f"({platform.processor() or platform.machine()}), {args.repeats} repeats after {args.warmup} warm-up")
    print(f"ONNX export {export_s:.1f} s, {onnx_mb:.1f} MiB; max |OnnxDepth - TorchDepth| = {max_diff:.2e} "
          f"(outputs in [{out_range[0]:.3g}, {out_range[1]:.3g}]); "
          f"load average before/after {load_before and round(load_before[0], 2)}/{load_after and round(load_after[0], 2)}\n")
    print(f"| {'path':<20} | {'median ms/image':>15} | {'min ms':>9} | {'ratio':>6} |")
    print(f"|{'-' * 22}|{'-' * 17}|{'-' * 11}|{'-' * 8}|")
    for r in results:
        print(f"| {r['name']:<20} | {r['median_ms']:>15.1f} | {r['min_ms']:>9.1f} | {r['ratio_vs_torch_network']:>6.2f} |")

    import onnxruntime

    record = {
        "benchmark": "bench_depth",
        "network": "Depth Anything v2 Small-like (ViT-S/14 + DPT-like decoder), random weights",
        "parameters": params,
        "family_detected": family,
        "network_size": [args.size, args.size],
        "image_size": [h, w],
        "batch": 1,
        "threads": threads,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "opset": args.opset,
        "export_seconds": export_s,
        "onnx_mib": onnx_mb,
        "max_abs_diff_onnx_vs_torch": max_diff,
        "output_range": out_range,
        "results": results,
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "onnxruntime": onnxruntime.__version__, "numpy": np.__version__},
        "load_average_1_5_15min": {"before": load_before, "after": load_after},
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "processor": platform.processor() or platform.machine()},
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(record, indent=2) + "\n")
    print(f"\nwrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
