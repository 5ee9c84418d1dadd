"""``depthguided eval``: the evaluation harness on a labelled dataset, as a command.

Every (pair, method) result goes to the work folder as it is computed; ``--resume`` reads them
back; ``--keep-going`` leaves failing pairs out (see :mod:`depthguided_torch.evaluation.harness.harness`).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import Optional

from ..batch import BatchSummary, PartStore, atomic_write_text
from ..core.check import InvalidInputError
from ..evaluation.harness import (
    METHODS,
    SWEEP_RANGES,
    EvalBatch,
    assemble_result,
    evaluate_cells,
    print_stderr,
    resolve_methods,
    save_figures,
    sweep_cells,
    sweep_rows,
    to_json,
    to_markdown,
)

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``eval`` on an argparse sub-parsers object; ``args.func(args)`` runs it."""
    p = subparsers.add_parser(
        "eval", help="evaluate the methods on a labelled dataset (the paper's Tables 1-5)",
        description="Run the project's filters and the peers on a labelled dataset; print and write Table 2 "
                    "(macro averages, paired t-tests on F1) and the per-pair Tables 3-6.")
    p.add_argument("--dataset", required=True,
                   help="middlebury | synthetic[:N] | synthetic-hard[:N[@SEED]] | suird:DIR | adelaide:DIR | oxford:DIR | pairs:FILE.json")
    p.add_argument("--methods", nargs="+", default=None,
                   help=f"names (space or comma separated), or all / project / peers (default all): {', '.join(METHODS)}")
    p.add_argument("--threshold", type=float, default=3.0, help="inlier threshold in pixels for every method (default 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the robust fits (default 0)")
    p.add_argument("--depth-noise", type=float, default=None, metavar="S",
                   help="replace the depth by simulated monocular depth of strength S (synthetic.simulate_monocular_depth)")
    p.add_argument("--depth-error", default=None, choices=["monocular"],
                   help="replace the depth by the monocular depth error model (evaluation.depth_errors: affine "
                        "ambiguity, low-frequency distortion, blurred edges, lost thin structures; calibrated to "
                        "Depth Anything V2); not with --depth-noise")
    p.add_argument("--depth-dir", default=None, metavar="DIR",
                   help="depth maps for suird/adelaide: DIR/<pair>_0.<ext> and DIR/<pair>_1.<ext>")
    p.add_argument("--sweep-depth-range", action="store_true",
                   help="also run Table 1: depth ranges 0-10, 0-50, 0-100, 0-200, 0-1000 with eps = range / 3")
    p.add_argument("--num-features", type=int, default=4000, help="SIFT keypoints per image where the project matches")
    p.add_argument("--sift", choices=["kornia", "opencv"], default="kornia",
                   help="SIFT for the datasets the project matches itself (default kornia, the project's)")
    p.add_argument("--out", default=None, metavar="FILE.json", help="write the results as JSON")
    p.add_argument("--table", default=None, metavar="FILE.md", help="write the tables as Markdown")
    p.add_argument("--figures", default=None, metavar="DIR", help="write the Figure 8 comparison per pair with images")
    p.add_argument("--work-dir", default=None, metavar="DIR",
                   help="folder of the per-(pair, method) results, each written atomically as soon as it is computed "
                        "(default: OUT.json.d next to --out, else TABLE.md.d next to --table; none without either)")
    p.add_argument("--resume", action="store_true",
                   help="reuse the finished results in the work folder instead of recomputing them; refused if they "
                        "were computed with other options (dataset, threshold, seed, depth noise, ...)")
    p.add_argument("--keep-going", action="store_true",
                   help="report a pair that fails (loading or a method) and leave it out of the tables (exit code 1); "
                        "default: stop with its name (exit code 2)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)
    return p


def _command_line(args) -> str:
    parts = ["depthguided eval", f"--dataset {args.dataset}"]
    if args.methods:
        parts.append("--methods " + " ".join(args.methods))
    for flag, value, default in (("--threshold", args.threshold, 3.0), ("--seed", args.seed, 0),
                                 ("--depth-noise", args.depth_noise, None), ("--depth-error", args.depth_error, None),
                                 ("--depth-dir", args.depth_dir, None),
                                 ("--num-features", args.num_features, 4000), ("--sift", args.sift, "kornia")):
        if value != default:
            parts.append(f"{flag} {value:g}" if isinstance(value, float) else f"{flag} {value}")
    if args.sweep_depth_range:
        parts.append("--sweep-depth-range")
    return " ".join(parts)


def _check_args(args) -> None:
    from ..evaluation.datasets import parse_dataset_spec

    kind, arg = parse_dataset_spec(args.dataset)
    if kind in ("suird", "adelaide", "oxford") and not os.path.isdir(arg):
        raise InvalidInputError(f"--dataset {args.dataset!r}: folder {arg!r} does not exist")
    if kind == "pairs" and not os.path.isfile(arg):
        raise InvalidInputError(f"--dataset {args.dataset!r}: file {arg!r} does not exist")
    if not (isinstance(args.threshold, float) and math.isfinite(args.threshold) and args.threshold > 0):
        raise InvalidInputError(f"--threshold must be a finite number > 0, got {args.threshold!r}")
    if args.depth_noise is not None and not (math.isfinite(args.depth_noise) and args.depth_noise >= 0):
        raise InvalidInputError(f"--depth-noise must be a finite number >= 0, got {args.depth_noise!r}")
    if args.depth_error is not None and args.depth_noise is not None:
        raise InvalidInputError(f"--depth-error {args.depth_error} and --depth-noise {args.depth_noise:g} are two depth "
                                "degradations; give one of them")
    if args.depth_dir is not None and not os.path.isdir(args.depth_dir):
        raise InvalidInputError(f"--depth-dir {args.depth_dir!r} is not an existing folder")
    if args.num_features < 1:
        raise InvalidInputError(f"--num-features must be >= 1, got {args.num_features!r}")
    resolve_methods(args.methods)


def _write(path: str, text: str, option: str) -> None:
    """Write ``text`` atomically (temporary file, then rename); OS errors name the option."""
    try:
        atomic_write_text(path, text)
    except OSError as exc:
        raise InvalidInputError(f"cannot write {option} {path!r}: {exc.strerror or exc}") from exc


def _loader_kwargs(args) -> dict:
    """The dataset loader's options for this command line."""
    from ..evaluation.datasets import parse_dataset_spec

    kind, _ = parse_dataset_spec(args.dataset)
    kwargs = {}
    if kind in ("middlebury", "synthetic", "synthetic-hard", "oxford", "pairs"):
        kwargs.update(num_features=args.num_features)
        if kind != "middlebury":
            kwargs["sift"] = args.sift
    if kind in ("suird", "adelaide"):
        kwargs["with_images"] = args.figures is not None
    return kwargs


def _run_options(args, kwargs: dict) -> dict:
    """What every stored result depends on besides its pair: checked when resuming."""
    from .. import __version__
    from ..evaluation.datasets import parse_dataset_spec

    kind, arg = parse_dataset_spec(args.dataset)
    if kind == "synthetic-hard":
        dataset = f"{kind}:{arg[0]}@{arg[1]}"
    else:
        dataset = kind if arg is None else f"{kind}:{arg if kind == 'synthetic' else os.path.abspath(arg)}"
    options = {"dataset": dataset, "threshold": float(args.threshold), "seed": int(args.seed),
               "depth_noise": None if args.depth_noise is None else float(args.depth_noise),
               "depth_error": args.depth_error,
               "depth_dir": None if args.depth_dir is None else os.path.abspath(args.depth_dir),
               "version": __version__}
    options.update({k: v for k, v in kwargs.items() if k != "with_images"})
    return options


def _work_dir(args) -> Optional[str]:
    """``--work-dir``, else ``OUT.d`` (``--out``), else ``TABLE.d`` (``--table``), else None."""
    if args.work_dir:
        return args.work_dir
    base = args.out or args.table
    return base + ".d" if base else None


def _make_batch(args, kwargs: dict) -> EvalBatch:
    folder = _work_dir(args)
    if args.resume and folder is None:
        raise InvalidInputError("--resume needs the work folder of the earlier run: give --work-dir DIR, or the same "
                                "--out / --table (their OUT.d folder is the default)")
    store = None
    if folder is not None:
        store = PartStore(folder, _run_options(args, kwargs), warn=lambda msg: print_stderr(f"depthguided: warning: {msg}"))
        if args.resume:
            store.check_manifest()
        try:
            store.write_manifest()
        except OSError as exc:
            raise InvalidInputError(f"cannot write to the work folder {folder!r}: {exc.strerror or exc}") from exc
    return EvalBatch(store=store, resume=args.resume, keep_going=args.keep_going)


def _report(summary: BatchSummary, args, batch: EvalBatch) -> None:
    """The closing line (as ``depthguided match --pairs``) and the failures, on stderr."""
    where = args.out or args.table or "stdout"
    if batch.store is not None:
        where += f" (results per pair in {batch.store.folder})"
    print_stderr(summary.line(where))
    for name, err in summary.errors.items():
        print_stderr(f"  failed {name}: {err}")


def run(args) -> int:
    """The ``eval`` command: load, evaluate, print the tables, write JSON / Markdown / figures.

    Every (pair, method) result goes to the work folder as it is computed (see
    :func:`_work_dir`); ``--resume`` reads them back; ``--keep-going`` leaves failing pairs out.
    Ends with the line ``N succeeded, M failed, K skipped -> OUT`` on stderr.

    Returns:
        0, or 1 when a pair failed (``--keep-going``).

    Raises:
        InvalidInputError: bad options (dataset spec, missing folder or file, unknown method, ...);
            ``--resume`` with results of other options; a failing pair without ``--keep-going``.
    """
    _check_args(args)
    kwargs = _loader_kwargs(args)
    batch = _make_batch(args, kwargs)
    try:
        return _run_eval(args, kwargs, batch)
    except KeyboardInterrupt:
        if batch.store is not None:
            print_stderr(f"depthguided: interrupted; the finished results are in {batch.store.folder}: "
                    "rerun the same command with --resume to go on")
        raise


def _run_eval(args, kwargs: dict, batch: EvalBatch) -> int:
    from ..evaluation.datasets import load_dataset

    log = (lambda msg: None) if args.quiet else (lambda msg: print_stderr(f"[eval] {msg}"))
    t0 = time.perf_counter()
    pairs = load_dataset(args.dataset, depth_noise=args.depth_noise, depth_error=args.depth_error, depth_dir=args.depth_dir,
                         on_error=lambda name, exc: batch.fail(None, name, "loading", exc), **kwargs)
    log(f"loaded {len(pairs)} pair(s) of {args.dataset} in {time.perf_counter() - t0:.1f} s")
    if not pairs and not batch.failures:
        raise InvalidInputError(f"--dataset {args.dataset!r} holds no pairs")
    if pairs:
        chosen, cells = evaluate_cells(pairs, args.methods, args.threshold, args.seed, log, batch)
        sweep = sweep_cells(pairs, args.methods, args.threshold, args.seed, SWEEP_RANGES, log, batch) \
            if args.sweep_depth_range else None
    keep = batch.kept_indices(pairs)
    summary = batch.summary(pairs)
    if not keep:
        print_stderr("depthguided: error: every pair failed; no tables written")
        _report(summary, args, batch)
        return 1
    result = {"dataset": args.dataset, "command": _command_line(args), "config": _run_options(args, kwargs)}
    result.update(assemble_result(chosen, cells, pairs, args.threshold, args.seed, args.figures is not None, batch))
    if sweep is not None:
        result["sweep"] = sweep_rows(sweep, pairs, keep)
    if args.figures:
        result["figures"] = save_figures(result, [pairs[i] for i in keep], args.figures)
        if not result["figures"]:
            print("depthguided: warning: no figures written (they need images and a global method with its "
                  "depth-guided variant in --methods, e.g. ransac dg-ransac)", file=sys.stderr)
    text = to_markdown(result)
    print(text)
    if args.out:
        _write(args.out, to_json(result) + "\n", "--out")
    if args.table:
        _write(args.table, text, "--table")
    _report(summary, args, batch)
    return 0 if summary.failed == 0 else 1
