"""Device-to-host synchronisations during a forward pass do not grow with the batch or the match count.

On a GPU every ``.item()``, ``bool(tensor)``, ``nonzero`` or boolean-mask indexing is a stall; on
the CPU this counter (a :class:`torch.overrides.TorchFunctionMode`) is how we see them. The count
for B = 1 and B = 64 pairs, and for N = 1k and N = 20k matches, must be the same.
"""

from collections import Counter

import pytest
import torch
from torch.overrides import TorchFunctionMode

import depthguided_torch as dg

#: calls whose result the host must wait for (output sizes that depend on values, or values on the host)
SYNCING = {"item", "tolist", "numpy", "nonzero", "argwhere", "unique", "unique_consecutive", "masked_select",
           "__bool__", "__int__", "__float__", "__index__", "bincount", "repeat_interleave"}


class HostSyncCounter(TorchFunctionMode):
    """Counts the calls that synchronise the device with the host, by name."""

    def __init__(self):
        super().__init__()
        self.calls = Counter()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", str(func))
        if name in SYNCING:
            self.calls[name] += 1
        elif name == "__getitem__" and _has_mask_index(args[1] if len(args) > 1 else None):
            self.calls["__getitem__[mask]"] += 1
        elif name in ("cpu", "to") and _moves_to_host(name, args, kwargs):
            self.calls[name] += 1
        elif name == "where" and len(args) + len(kwargs) == 1:
            self.calls["where(cond)"] += 1
        return func(*args, **kwargs)

    @property
    def total(self) -> int:
        return sum(self.calls.values())


def _has_mask_index(index) -> bool:
    items = index if isinstance(index, tuple) else (index,)
    return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)


def _moves_to_host(name, args, kwargs) -> bool:
    if name == "cpu":
        return True
    target = kwargs.get("device", args[1] if len(args) > 1 else None)
    return isinstance(target, (str, torch.device)) and torch.device(target).type == "cpu"


def test_the_counter_sees_syncs():
    t = torch.arange(6.0)
    with HostSyncCounter() as c:
        t.sum().item()
        bool(t[0] > 0)
        t[t > 2]
        t.nonzero()
        t.cpu()
        t.to("cpu")
        t[torch.tensor([0, 1])]  # integer indexing does not sync
        t + 1
    assert c.calls == Counter({"item": 1, "__bool__": 1, "__getitem__[mask]": 1, "nonzero": 1, "cpu": 1, "to": 1})


def _stereo_pairs(batch: int, n: int, seed: int = 0, outliers: float = 0.3):
    """Random rigid scenes seen by two cameras: ``(B, N, 2)`` matches, per-point depths, 30 % outliers."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    X = torch.rand(batch, n, 3, generator=g) * torch.tensor([8.0, 6.0, 6.0]) - torch.tensor([4.0, 3.0, -6.0])
    angle = 0.05
    R = torch.tensor([[1, 0, 0], [0, torch.cos(torch.tensor(angle)), -torch.sin(torch.tensor(angle))],
                      [0, torch.sin(torch.tensor(angle)), torch.cos(torch.tensor(angle))]])
    t = torch.tensor([0.6, 0.05, 0.1])
    x0 = X @ K.T
    X1 = X @ R.T + t
    x1 = X1 @ K.T
    k0, k1 = x0[..., :2] / x0[..., 2:], x1[..., :2] / x1[..., 2:]
    wrong = torch.rand(batch, n, generator=g) < outliers
    k1 = torch.where(wrong[..., None], torch.rand(batch, n, 2, generator=g) * torch.tensor([640.0, 480.0]), k1)
    k0 = k0 + 0.3 * torch.randn(k0.shape, generator=g)
    k1 = k1 + 0.3 * torch.randn(k1.shape, generator=g)
    return k0, k1, X[..., 2], X1[..., 2], wrong


def _count(fn) -> Counter:
    with HostSyncCounter() as c:
        fn()
    return c.calls


SIZES = ((1, 1000), (64, 1000), (1, 20000))


@pytest.fixture(scope="module")
def epipolar_local_counts():
    counts = {}
    for batch, n in SIZES:
        k0, k1, d0, d1, _ = _stereo_pairs(batch, n)
        flt = dg.DepthGuidedFilter(strategy="epipolar_local", method="magsac++", seed=0)
        counts[(batch, n)] = _count(lambda flt=flt, k0=k0, k1=k1, d0=d0, d1=d1: flt(k0, k1, point_depth0=d0, point_depth1=d1))
    return counts


@pytest.fixture(scope="module")
def engine_counts():
    from homography_cases import make_problems

    counts = {}
    for method in dg.METHODS:
        for problems, rows in SIZES:
            src, dst, _, _ = make_problems(problems, rows, seed=0)
            counts[(method, problems, rows)] = _count(
                lambda src=src, dst=dst, method=method: dg.fit_homographies(src.float(), dst.float(), method=method, seed=0))
    return counts


def _totals(counts, prefix=()):
    return {key[len(prefix):]: sum(c.values()) for key, c in counts.items() if key[: len(prefix)] == prefix}


@pytest.mark.slow
def test_epipolar_local_syncs_do_not_scale_with_batch_or_matches(epipolar_local_counts):
    """64x the pairs or 20x the matches: fewer than twice the syncs (one per pair or per match would be 64x / 20x)."""
    totals = _totals(epipolar_local_counts)
    base = totals[(1, 1000)]
    assert base > 0  # the counter sees the filter's syncs
    for key, total in totals.items():
        assert total < 2 * base, f"host syncs for B, N = {key}: {dict(epipolar_local_counts[key])}; B = 1, N = 1000: {base}"


@pytest.mark.slow
@pytest.mark.parametrize("method", dg.METHODS)
def test_fit_homographies_syncs_do_not_scale_with_batch_or_rows(engine_counts, method):
    totals = _totals(engine_counts, (method,))
    base = totals[(1, 1000)]
    assert base > 0
    for key, total in totals.items():
        assert total < 2 * base, f"{method}: host syncs for P, K = {key}: {dict(engine_counts[(method, *key)])}; P = 1, K = 1000: {base}"


# The goal is stricter: the same count whatever B and N. The engine meets it (its search
# runs a number of rounds set by max_iters, each with a fixed number of reads); the filter not
# yet: the fundamental-matrix search reads the host once per chunk, and the kNN grid plans one
# group per size class and retries the queries whose neighbours may lie outside their block.
@pytest.mark.slow
def test_epipolar_local_syncs_are_constant(epipolar_local_counts):
    """The same host syncs for one pair of 1k matches, 64 such pairs and one of 20k: the two
    robust searches run in rounds fixed by their settings, the kNN reads the host a fixed number
    of times (DBSCAN, the one documented CPU hop, does not run in epipolar_local)."""
    base = epipolar_local_counts[(1, 1000)]
    assert all(c == base for c in epipolar_local_counts.values()), {k: sum(c.values()) for k, c in epipolar_local_counts.items()}


@pytest.mark.slow
def test_fit_homographies_syncs_are_constant(engine_counts):
    for method in dg.METHODS:
        base = engine_counts[(method, 1, 1000)]
        assert all(engine_counts[(method, *key)] == base for key in SIZES), {
            key: dict(engine_counts[(method, *key)]) for key in SIZES}


@pytest.mark.parametrize("method", dg.METHODS)
def test_fit_homographies_sync_count_does_not_depend_on_the_data(method):
    """Easy and hard problems, one or many, few rows or many, padded or not: the same count of
    host syncs (the search's rounds are set by max_iters, not by the hardest problem)."""
    from homography_cases import make_problems

    def count(P, K, outliers, padded):
        src, dst, _, _ = make_problems(P, K, outliers=outliers, seed=3)
        mask = torch.rand(P, K, generator=torch.Generator().manual_seed(4)) < 0.9 if padded else None
        return sum(_count(lambda: dg.fit_homographies(src.float(), dst.float(), mask, method=method, seed=0)).values())

    counts = {(P, K, out, padded): count(P, K, out, padded)
              for P, K, out, padded in ((1, 300, 0.2, False), (1, 300, 0.8, False), (24, 300, 0.5, False),
                                        (24, 300, 0.5, True), (1, 3000, 0.5, False))}
    assert len(set(counts.values())) == 1, counts
