"""Digests of what the library and the evaluation compute, to show that a refactor changes nothing.

    python benchmarks/output_digest.py [--parts engine,filter,verify,evaluation] [--data ../shared/data] [--out JSON]

Run it on two checkouts (each from its own root, or with ``PYTHONPATH`` set to it) and compare:
every part must print the same digest. The parts:

- ``engine``: ``fit_homographies`` on 1x1000, 64x200, 7x30 and 3x5 problems, RANSAC / LMedS /
  MAGSAC++, float32 and float64 (models, inliers, weights, counts), and a gradient through
  MAGSAC++'s weights;
- ``filter``: ``depth_guided_filter``, both strategies, RANSAC and MAGSAC++, with and without
  depth, on stereo pairs of 300 and 1,500 matches (inliers and weights);
- ``verify``: ``verify_pairs`` (2D and exact depth, with intrinsics) and ``search_essentials``;
- ``evaluation``: the renders (``render_pair``, ``render_hard_pair``), keypoint depth, labels,
  simulated monocular depth, every dataset loader (SUIRD, AdelaideRMF and Oxford graf where
  ``--data`` holds them), and ``evaluate`` on each with the recommended strategy, the paper's
  recipe, the verification and OpenCV's F check: its JSON and Markdown without timings.

Prints one row per part and writes them as JSON.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys

for path in (os.path.join(os.path.dirname(__file__), ".."), os.path.dirname(__file__),
             os.path.join(os.path.dirname(__file__), "..", "tests")):  # this checkout's package, the benchmarks, the test cases
    if path not in sys.path:
        sys.path.insert(0, path)

import numpy as np
import torch
from bench_strategies import stereo_pair

import depthguided_torch as dg


class Digest:
    """A running SHA-256 of tensors, arrays and plain values, keyed by where they came from."""

    def __init__(self):
        self.h = hashlib.sha256()

    def add(self, key: str, value) -> None:
        self.h.update(key.encode())
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            self.h.update(str(t.dtype).encode())
            self.h.update(t.numpy().tobytes())
        elif isinstance(value, np.ndarray):
            self.h.update(str(value.dtype).encode())
            self.h.update(np.ascontiguousarray(value).tobytes())
        elif isinstance(value, dict):
            for k in sorted(value, key=str):
                self.add(f"{key}.{k}", value[k])
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                self.add(f"{key}[{i}]", v)
        elif hasattr(value, "__dataclass_fields__"):
            for k in value.__dataclass_fields__:
                self.add(f"{key}.{k}", getattr(value, k))
        else:
            self.h.update(repr(value).encode())

    def hexdigest(self) -> str:
        return self.h.hexdigest()[:16]


def engine() -> str:
    from homography_cases import make_problems

    d = Digest()
    for P, K in ((1, 1000), (64, 200), (7, 30), (3, 5)):
        src, dst, _, _ = make_problems(P, K, outliers=0.4, noise=1.0, seed=P + K)
        for method in ("ransac", "lmeds", "magsac++"):
            for dtype in (torch.float32, torch.float64):
                f = dg.fit_homographies(src.to(dtype), dst.to(dtype), method=method, seed=3)
                d.add(f"{P}x{K} {method} {dtype}", [f.H, f.inliers, f.weights, f.num_inliers, f.success, f.num_iterations])
    src, dst, _, _ = make_problems(4, 100, outliers=0.3, noise=0.5, seed=9)
    s = src.double().requires_grad_()
    dg.fit_homographies(s, dst.double(), method="magsac++", seed=0).weights.sum().backward()
    d.add("gradient", s.grad)
    return d.hexdigest()


def _torch(a) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a))


def filter_results() -> str:
    d = Digest()
    for n in (300, 1500):
        p = stereo_pair(n, seed=n)
        for strategy in ("paper", "epipolar_local"):
            for method in ("ransac", "magsac++"):
                for depth in (True, False):
                    kw = {"point_depth0": _torch(p["depth0"]), "point_depth1": _torch(p["depth1"])} if depth else {}
                    r = dg.depth_guided_filter(_torch(p["kpts0"]), _torch(p["kpts1"]), strategy=strategy, method=method, seed=1, **kw)
                    d.add(f"{n} {strategy} {method} {depth}", [r.inliers, r.weights])
    return d.hexdigest()


def verify() -> str:
    from depthguided_torch.sfm.essential import search_essentials
    from depthguided_torch.sfm.verify import PairInput, verify_pairs

    d = Digest()
    K = np.array([[720.0, 0, 400], [0, 720, 300], [0, 0, 1]])
    inputs = []
    for n in (300, 1500):
        p = stereo_pair(n, seed=n + 1)
        rows = np.stack([np.arange(n)] * 2, -1)
        inputs.append(PairInput(p["kpts0"], p["kpts1"], rows, name=f"a{n}", K0=K, K1=K))
        inputs.append(PairInput(p["kpts0"], p["kpts1"], rows, name=f"b{n}", K0=K, K1=K, depth0=p["depth0"], depth1=p["depth1"]))
    for r in verify_pairs(inputs, device="cpu"):
        d.add(r.name if hasattr(r, "name") else "pair", [r.inlier_mask, r.config] + [np.asarray(M) for M in (r.F, r.E, r.H) if M is not None])
    p = stereo_pair(800, seed=5)
    x0, x1 = _torch(p["kpts0"])[None].double(), _torch(p["kpts1"])[None].double()
    Kt = torch.tensor(K)[None]
    d.add("essentials", list(search_essentials(x0, x1, torch.ones(1, 800, dtype=torch.bool), Kt, Kt, threshold=2.0, seed=0)))
    return d.hexdigest()


def evaluation(data: str) -> dict:
    from depthguided_torch.evaluation import harness
    from depthguided_torch.evaluation.datasets import (
        load_adelaide,
        load_dataset,
        load_suird,
    )
    from depthguided_torch.evaluation.synthetic import (
        keypoint_depth,
        label_matches,
        render_pair,
        simulate_monocular_depth,
    )
    from depthguided_torch.evaluation.synthetic_hard import render_hard_pair

    out = {}
    d = Digest()
    p0 = render_pair(0)
    pts = np.array([[10.0, 20.0], [400.5, 300.25], [700.0, 500.0]])
    d.add("render", [p0, render_hard_pair(1000)])
    d.add("depth", [simulate_monocular_depth(p0.depth0, 0.5, seed=1), keypoint_depth(p0, pts), keypoint_depth(p0, pts, method="map"),
                    label_matches(p0, pts, pts + 3)])
    out["renders"] = d.hexdigest()
    specs = ["middlebury", "synthetic:2", "synthetic-hard:2@8000"]
    for name, folder in (("oxford", "oxford_graf"), ("suird", "suird_uav"), ("adelaide", "adelaidermf")):
        if os.path.isdir(os.path.join(data, folder)):
            specs.append(f"{name}:{os.path.join(data, folder)}")
    strip = lambda o: ({k: strip(v) for k, v in o.items() if "time" not in k and "seconds" not in k and k != "ms"} if isinstance(o, dict)
                       else [strip(v) for v in o] if isinstance(o, list) else o)
    for spec in specs:
        d = Digest()
        supplied = spec.startswith(("suird", "adelaide"))
        pairs = load_dataset(spec, **({} if supplied else {"num_features": 1000}))[:3]
        d.add("pairs", pairs)
        if supplied:
            loader = load_suird if spec.startswith("suird") else load_adelaide
            d.add("images", list(loader(spec.split(":", 1)[1], with_images=True))[:2])
        res = harness.evaluate(pairs, ["el-magsac++", "dg-magsac++", "verify", "cv2-f-magsac@1.5"], threshold=3.0, seed=0,
                               progress=lambda line: None)
        d.add("json", json.dumps(strip(json.loads(harness.to_json(res))), sort_keys=True))
        md = [re.sub(r"\| [0-9.]+ \|$", "|", line) for line in harness.to_markdown(res).split("\n") if " ms" not in line and "time" not in line.lower()]
        d.add("markdown", "\n".join(md))
        out[spec.split(":")[0] if ":" not in spec or spec.startswith(("oxford", "suird", "adelaide")) else spec] = d.hexdigest()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default="engine,filter,verify,evaluation")
    ap.add_argument("--data", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))
    ap.add_argument("--out", default=None, help="JSON of the digests (default: none written)")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    parts = [p for p in args.parts.split(",") if p]
    unknown = set(parts) - {"engine", "filter", "verify", "evaluation"}
    if unknown:
        ap.error(f"--parts: unknown {', '.join(sorted(unknown))}")
    result = {"package": os.path.dirname(dg.__file__)}
    for part in parts:
        value = {"engine": engine, "filter": filter_results, "verify": verify}[part]() if part != "evaluation" else evaluation(args.data)
        for key, digest in (value.items() if isinstance(value, dict) else [(part, value)]):
            name = key if part != "evaluation" else f"evaluation {key}"
            result[name] = digest
            print(f"{name:>40} | {digest}", flush=True)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
