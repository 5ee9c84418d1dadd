"""Verifying a run's batches in this process or in a pool of local CPU processes.

The verification of a pair spends most of its time in small torch ops and in their Python
overhead, which one process's intra-op threads barely share: on this project's 2-core CPU,
``verify_colmap_database`` with 2 torch threads took 0.66-0.75x the time of one thread, 2
processes of one thread each 0.50-0.55x (docs/sfm.md).

:func:`verified_batches` is the one loop of the drivers: the caller reads each batch's
:class:`~.verify.PairInput` list (``build``, in this process: only it touches the database or the
HDF5 files) and writes the results; the workers only run :func:`~.verify.verify_pairs`, the pure
per-batch function, so a batch's results are the in-process run's, bit for bit (a pair's
verification does not depend on the torch thread count). Batches come back in order; a few are
read ahead so that the workers never wait for the reader. An error in a worker is raised here,
for its batch, after the batches before it were yielded (so they are written); a worker that
dies (killed, out of memory, or a spawned worker that cannot import the caller's main module)
raises ``BrokenProcessPool`` the same way, never a wait.

Workers are forked on Linux (they start in milliseconds: no re-import of torch; they leave with
``os._exit``, so the parent's open database and HDF5 files are never touched by them), spawned
elsewhere, and run on the CPU only: CUDA cannot be used in a forked process, and one GPU is fed
better by one process's batches.

``processes=None`` (the drivers' default, :func:`auto_processes`) is a pool of one worker per
torch thread (``torch.get_num_threads()``: the cores one process would use, so the run takes no
more of the machine than the in-process one) where the run verifies on the CPU and the workers
fork, at most one per batch; 1 on a GPU, where workers would be spawned, in a daemonic process (a
``multiprocessing.Pool`` worker may not start processes), or for a single batch.
"""

from __future__ import annotations

import multiprocessing
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor

import torch

from .errors import SfmInputError
from .verify import PairInput, PairVerification, resolve_device, verify_pairs

__all__ = ["auto_processes", "planning_workers", "processes_device", "verified_batches"]

#: batches read ahead per worker (each is read while the workers verify the ones before)
_AHEAD = 2


def auto_processes(processes: int | None, device, batches: int) -> int:
    """The workers of a run of ``batches`` batches: ``processes`` where given; for None one per
    torch thread where the run verifies on the CPU (``device`` None without CUDA, or a CPU
    device) and workers fork (:func:`start_method`), at most ``batches``; else 1 (also in a
    daemonic process, which may not start any)."""
    if processes is not None:
        return processes
    if start_method() != "fork" or resolve_device(device).type != "cpu" or multiprocessing.current_process().daemon:
        return 1  # (a daemonic process, e.g. a multiprocessing.Pool worker, may not start workers)
    return max(1, min(torch.get_num_threads(), batches))


def planning_workers(device) -> int:
    """The workers a run's batches are planned for (the drivers' ``_batches``): this machine's
    default pool for ``device`` (:func:`auto_processes` with ``processes=None``), whatever
    ``processes`` the run uses, so that ``processes=1``, ``N`` and Ray verify the same batches and
    write the same results bit for bit. A ``device`` that is not one counts as 1 (the run's own
    check names it)."""
    try:
        kind = ("cuda" if torch.cuda.is_available() else "cpu") if device is None else torch.device(device).type
    except (RuntimeError, TypeError):
        return 1
    return auto_processes(None, "cpu", 2**31) if kind == "cpu" else 1


def processes_device(processes: int | None, device) -> torch.device:
    """Where a run of ``processes`` verifies (None, the default, as 1: the pool it may start runs
    where the run does): ``device`` (None: CUDA when available) with one process; the CPU with
    more (None then means the CPU; another device is an error)."""
    processes = 1 if processes is None else processes
    if processes > 1 and device is None:
        return torch.device("cpu")
    if processes > 1 and str(device).split(":")[0] != "cpu":
        raise SfmInputError(f"processes > 1 verifies on the CPU (one process per core); got processes={processes} "
                            f"with device {str(device)!r}: pass device='cpu', or processes=1 to use the GPU")
    return resolve_device(device)


def verified_batches(batches: Iterable, build: Callable[[object], Sequence[PairInput]], *, device, processes: int = 1,
                     **verify_kwargs) -> Iterator[tuple[object, list]]:
    """``(batch, results)`` for every batch, in order: ``results`` is
    ``verify_pairs(build(batch), device=device, **verify_kwargs)``, computed here
    (``processes=1``) or in a pool of ``processes`` CPU workers of one torch thread each (as
    PyTorch's DataLoader workers: OpenMP thread pools after a fork are not safe in general, and
    one thread per process is what uses the cores best here)."""
    if processes == 1:
        for batch in batches:
            yield batch, verify_pairs(build(batch), device=device, **verify_kwargs)
        return
    pending: deque = deque()
    todo = iter(batches)
    _END = object()
    # a worker that dies (or cannot start: a spawned worker re-imports the caller's main module)
    # fails its batches with BrokenProcessPool instead of leaving the run waiting
    pool = ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context(start_method()), initializer=_start_worker)
    try:

        def submit() -> None:
            batch = next(todo, _END)
            if batch is not _END:
                pending.append((batch, pool.submit(_verify, build(batch), verify_kwargs)))

        for _ in range(_AHEAD * processes):
            submit()
        while pending:
            batch, job = pending.popleft()
            results = job.result()
            submit()  # keep the workers busy while the caller writes
            yield batch, results
    finally:
        # done, an error, or the caller stopped early: batches not started are dropped, the
        # running ones (one per worker at most) finish, and the workers exit
        pool.shutdown(wait=True, cancel_futures=True)


def start_method() -> str:
    """How the workers start: forked on Linux, spawned elsewhere (macOS, Windows)."""
    return "fork" if sys.platform.startswith("linux") else "spawn"


def _start_worker() -> None:
    torch.set_num_threads(1)


def _verify(inputs: Sequence[PairInput], verify_kwargs: dict) -> list[PairVerification]:
    return verify_pairs(inputs, device="cpu", **verify_kwargs)
