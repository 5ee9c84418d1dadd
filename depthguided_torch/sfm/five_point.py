"""Nister's five-point solver, batched, with the real roots found without an eigenvalue decomposition.

``five_point_essentials(y0, y1)`` takes minimal samples of five correspondences in camera
coordinates ``(B, 5, 2)`` (``y1^T E y0 = 0``) and returns up to ten essential matrices a sample
``(B, 10, 3, 3)``, unit Frobenius norm, NaN in the slots without a real solution: the contract of
:func:`kornia.geometry.epipolar.essential.run_5point`, which it replaces in the five-point search
of verification (:func:`~.essential.search_essentials`). No autograd.

The algebra is Nister's (*An efficient solution to the five-point relative pose problem*, PAMI
2004): the four-dimensional null space ``E = x X + y Y + z Z + W`` of the sample's epipolar
constraints (a complete QR decomposition of the design rows), the ten cubic constraints ``det E
= 0`` and ``2 E E^T E - tr(E E^T) E = 0`` in the twenty monomials of ``x, y, z``, Gauss-Jordan
elimination of the first ten (one batched solve), the ``3 x 3`` matrix of polynomials in ``z``
whose determinant is a polynomial of degree ten, its real roots, and ``x, y`` from the null
vector of that matrix at each root.

Where the two solvers differ is the roots. kornia takes the eigenvalues of the polynomial's
companion matrix (LAPACK, one ``10 x 10`` nonsymmetric eigenproblem a sample: about half of its
time on the CPU, and the largest share of verification's on pairs with few true matches, where
the search draws up to 10,000 samples). Here only the real roots are sought, with a fixed number
of batched steps: the polynomial ``p(z)`` on ``[-1, 1]`` and its reversal ``q(w) = w^10 p(1/w)``
on ``[-1, 1]`` (``|z| >= 1``) are evaluated on a grid of ``_GRID`` cells each (one matrix
product); every cell where the sign changes brackets a root, which ``_NEWTON_STEPS`` safeguarded
Newton steps (bisection where a step leaves the bracket) take to machine precision. A cell can
hold two or three roots (a cluster: common on rigid samples, whose roots often crowd together far
from zero) where the grid sees one sign change or none; the polynomial's Sturm sequence, evaluated
at -inf, -1, 1 and +inf, counts the distinct real roots of both halves exactly, and a polynomial
whose cells do not number them (about 3 % of random samples, 10 % of exact rigid ones, 3.3-3.6 %
of the search's samples on the rendered hard sets) takes the companion matrix's eigenvalues instead. ``tests/test_five_point.py`` checks the solutions against
kornia's (the same number, the same matrices for all but a few ill-conditioned roots in 1,000)
and the true motion found as often. On this 2-core CPU (``benchmarks/bench_five_point.py``) it
takes kornia's time at 64 samples a call, 0.8x at 256 and 0.55-0.6x at 1,024-4,096.
"""

from __future__ import annotations

from functools import cache
from itertools import product

import torch

__all__ = ["five_point_essentials"]

#: cells of the grid on which each of ``p`` (``|z| <= 1``) and ``q`` (``|z| >= 1``) is scanned for sign changes
_GRID = 128
#: safeguarded Newton steps from a cell's bracket (1/64 wide) to its root
_NEWTON_STEPS = 6
#: a design whose smallest diagonal entry of R is below this share of its largest has more than
#: a four-dimensional null space (a repeated correspondence, collinear points): no unique solution
_RANK_TOL = 1e-12
#: a Sturm remainder whose leading coefficient is below this share of its largest is taken as
#: one that lost a degree (a multiple root, or rounding): its counts are not trusted
_STURM_TOL = 1e-9

# Monomials of x, y, z up to degree three as exponent triples, in Nister's order: the ten
# eliminated first, then ``x z^2, x z, x, y z^2, y z, y, z^3, z^2, z, 1``, the ten the
# elimination leaves (the column order of the polynomial matrix below depends on it).
_CUBIC = ((3, 0, 0), (0, 3, 0), (2, 1, 0), (1, 2, 0), (2, 0, 1), (2, 0, 0), (0, 2, 1), (0, 2, 0), (1, 1, 1), (1, 1, 0),
          (1, 0, 2), (1, 0, 1), (1, 0, 0), (0, 1, 2), (0, 1, 1), (0, 1, 0), (0, 0, 3), (0, 0, 2), (0, 0, 1), (0, 0, 0))
_LINEAR = ((1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0))  # x, y, z, 1
_QUADRATIC = tuple(sorted({tuple(a + b for a, b in zip(u, v)) for u in _LINEAR for v in _LINEAR}, reverse=True))


@cache
def _tables(device: torch.device):
    """One-hot product tables (float64): linear x linear -> quadratic ``(16, 10)``, quadratic x
    linear -> cubic ``(40, 20)``; the grid ``(_GRID + 1,)`` and its Vandermonde matrix for a
    polynomial of degree ten ``(11, _GRID + 1)``."""
    def table(left, right, out):
        t = torch.zeros(len(left) * len(right), len(out), dtype=torch.float64)
        for i, (u, v) in enumerate(product(left, right)):
            t[i, out.index(tuple(a + b for a, b in zip(u, v)))] = 1.0
        return t.to(device)

    grid = torch.linspace(-1.0, 1.0, _GRID + 1, dtype=torch.float64)
    vandermonde = grid[None, :] ** torch.arange(11, dtype=torch.float64)[:, None]
    return table(_LINEAR, _LINEAR, _QUADRATIC), table(_QUADRATIC, _LINEAR, _CUBIC), grid.to(device), vandermonde.to(device)


def _outer_sum(a: torch.Tensor, b: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """``sum_k a[:, i, k] * b[:, k, j]`` for polynomials in x, y, z: ``a (B, I, K, m)`` and ``b (B,
    K, J, n)`` (coefficients over their monomial lists) -> ``(B, I, J, k)`` through a one-hot
    ``(m n, k)`` product table. The sum over ``K`` is one batched matrix product."""
    B, I, K, m = a.shape
    J, n = b.shape[2], b.shape[3]
    left = a.permute(0, 1, 3, 2).reshape(B, I * m, K)
    right = b.reshape(B, K, J * n)
    prod = (left @ right).view(B, I, m, J, n).permute(0, 1, 3, 2, 4).reshape(B * I * J, m * n)
    return (prod @ table).view(B, I, J, -1)


def _polymul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Products of polynomials in one variable ``(..., m)`` and ``(..., n)`` (ascending powers)
    -> ``(..., m + n - 1)``."""
    m, n = a.shape[-1], b.shape[-1]
    out = a.new_zeros(a.shape[:-1] + (m + n - 1,))
    for i in range(m):  # m <= 4 terms: a few ops, whatever the batch
        out[..., i:i + n] += a[..., i:i + 1] * b
    return out


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.cross(a, b, dim=-1)


def _constraints(N: torch.Tensor) -> torch.Tensor:
    """The ten cubic constraints ``(B, 10, 20)`` (coefficients over ``_CUBIC``) on ``(x, y, z)``
    of ``E = x X + y Y + z Z + W``, from the null space ``N (B, 9, 4)`` (row-major entries of E
    as linear forms over ``_LINEAR``)."""
    LL, QL, _, _ = _tables(N.device)
    B = N.shape[0]
    E = N.reshape(B, 3, 3, 4)
    # E E^T (entry (i, k) = sum_j E_ij E_kj, quadratic), then M = 2 E E^T - tr(E E^T) I
    EEt = _outer_sum(E, E.transpose(1, 2), LL)  # (B, 3, 3, 10)
    trace = EEt.diagonal(dim1=1, dim2=2).sum(-1)  # (B, 10)
    M = 2 * EEt - torch.eye(3, dtype=N.dtype, device=N.device)[None, :, :, None] * trace[:, None, None, :]
    trace_constraints = _outer_sum(M, E, QL).reshape(B, 9, 20)  # M E, cubic
    # det E along the third row: its cofactors are the cross product of the first two rows
    r0, r1 = E[:, 0], E[:, 1]  # (B, 3, 4)
    pair = lambda u, v: (u[..., :, None] * v[..., None, :]).flatten(-2) @ LL  # products of linear forms, quadratic
    cofactors = pair(r0.roll(-1, 1), r1.roll(-2, 1)) - pair(r0.roll(-2, 1), r1.roll(-1, 1))  # (B, 3, 10)
    determinant = _outer_sum(cofactors[:, None], E[:, 2][:, :, None], QL)[:, 0, 0]  # (B, 20)
    return torch.cat([trace_constraints, determinant[:, None]], 1)


def _polynomial_matrix(X: torch.Tensor):
    """The ``3 x 3`` matrix of polynomials in ``z`` whose null vector is ``(x, y, 1)``: from the
    eliminated system ``X (B, 10, 10)`` (row ``r``: ``_CUBIC[r] + X[r] . (xz^2, xz, x, yz^2, yz,
    y, z^3, z^2, z, 1) = 0``), the rows ``<e> - z <f>`` of the pairs (x^2 z, x^2), (y^2 z, y^2),
    (xyz, xy). Returns the columns for ``x`` and ``y`` ``(B, 3, 4)`` and for 1 ``(B, 3, 5)``,
    ascending powers of ``z``."""
    e, f = X[:, [4, 6, 8]], X[:, [5, 7, 9]]

    def column(hi: int, degree: int):  # X's entries hi .. hi + degree hold z^degree .. z^0 of one variable
        ce, cf = e[..., hi:hi + degree + 1].flip(-1), f[..., hi:hi + degree + 1].flip(-1)  # ascending powers
        zero = torch.zeros_like(ce[..., :1])
        return torch.cat([ce, zero], -1) - torch.cat([zero, cf], -1)

    return column(0, 2), column(3, 2), column(6, 3)


def _evaluate_with_slope(coeffs: torch.Tensor, t: torch.Tensor):
    """Polynomials ``coeffs (d + 1, ...)`` (ascending powers first, each power's coefficients
    contiguous) and their derivatives at ``t (...)``: Horner's rule, one fused multiply-add a
    power for each."""
    out, slope = coeffs[-1], torch.zeros_like(t)
    for k in range(coeffs.shape[0] - 2, -1, -1):
        slope = torch.addcmul(out, slope, t)
        out = torch.addcmul(coeffs[k], out, t)
    return out, slope


def _companion_roots(c: torch.Tensor):
    """Real roots of the polynomials ``c (B, 11)`` from the eigenvalues of their companion
    matrices (the exact fallback of :func:`_real_roots`): ``(z (B, 10), valid (B, 10))``."""
    B = c.shape[0]
    lead = c[:, 10:]
    companion = torch.zeros(B, 10, 10, dtype=c.dtype, device=c.device)
    companion[:, 1:, :9] = torch.eye(9, dtype=c.dtype, device=c.device)
    companion[:, :, 9] = -c[:, :10] / torch.where(lead != 0, lead, 1.0)
    usable = (lead[:, 0] != 0) & torch.isfinite(companion).flatten(1).all(-1)
    lam = torch.linalg.eigvals(torch.where(usable[:, None, None], companion, torch.eye(10, dtype=c.dtype, device=c.device)))
    real = (lam.imag.abs() <= 1e-10 * lam.abs().clamp_min(1.0)) & usable[:, None]
    return torch.where(real, lam.real, torch.zeros_like(lam.real)), real


def _sturm_counts(c: torch.Tensor):
    """Distinct real roots of the polynomials ``c (B, 11)`` (ascending, degree ten) in ``[-1, 1]``
    and beyond, from their Sturm sequences evaluated at -inf, -1, 1 and +inf: ``(inside (B,),
    outside (B,), generic (B,))``; ``generic`` False where a remainder loses a degree (or is
    nearly that: its leading coefficient below ``_STURM_TOL`` of its largest), where the counts
    cannot be trusted."""
    degrees = torch.arange(11, dtype=c.dtype, device=c.device)
    seq = [c, torch.cat([c[:, 1:] * degrees[1:], torch.zeros_like(c[:, :1])], 1)]
    generic = torch.ones(c.shape[0], dtype=torch.bool, device=c.device)
    for n in range(10, 1, -1):  # -rem(s_{k-1}, s_k), degrees n and n - 1 -> n - 2
        a, b = seq[-2], seq[-1]
        alpha = a[:, n] / b[:, n - 1]
        beta = (a[:, n - 1] - alpha * b[:, n - 2]) / b[:, n - 1]
        r = beta[:, None] * b - a
        r[:, 1:] += alpha[:, None] * b[:, :-1]
        r[:, n - 1:] = 0
        scale = r.abs().amax(-1, keepdim=True)
        generic &= r[:, n - 2].abs() > _STURM_TOL * scale[:, 0]
        seq.append(r / scale.clamp_min(1e-300))
    S = torch.stack(seq, 1)  # (B, 11, 11): s_0 .. s_10, s_k of degree 10 - k
    lead = S.gather(2, (10 - torch.arange(11, device=c.device)).expand(c.shape[0], -1)[..., None])[..., 0]  # (B, 11)
    odd = (10 - torch.arange(11, device=c.device)) % 2 == 1
    at_pinf, at_minf = lead, torch.where(odd, -lead, lead)
    at_one, at_mone = S.sum(-1), (S * (1 - 2 * (torch.arange(11, device=c.device) % 2))).sum(-1)
    changes = lambda v: ((v[:, 1:] * v[:, :-1]) < 0).sum(-1)
    inside = changes(at_mone) - changes(at_one)
    outside = changes(at_minf) - changes(at_mone) + changes(at_one) - changes(at_pinf)
    return inside, outside, generic & torch.isfinite(S).flatten(1).all(-1)


def _real_roots(c: torch.Tensor):
    """Real roots of the polynomials ``c (B, 11)`` (ascending powers of ``z``), at most ten a
    polynomial: ``(row (M,), slot (M,), z (M,))``, the polynomial, its slot (0-9, in grid order)
    and the root (see module doc). Where the bracketing cells of ``[-1, 1]`` or of the
    reversal's do not number the distinct real roots that the Sturm sequence counts there (two
    or three roots in one cell, a multiple root), the polynomial's roots come from
    :func:`_companion_roots` instead. A fixed number of host reads (the compactions' sizes),
    whatever ``B``."""
    _, _, grid, vandermonde = _tables(c.device)
    B, dev = c.shape[0], c.device
    c = c / c.abs().amax(-1, keepdim=True).clamp_min(1e-300)
    both = torch.stack([c, c.flip(-1)], 1)  # (B, 2, 11): p on |z| <= 1, q(w) = w^10 p(1/w) on |z| >= 1
    values = both @ vandermonde  # (B, 2, _GRID + 1)
    positive = values >= 0
    change = positive[..., 1:] != positive[..., :-1]  # (B, 2, _GRID): a cell that brackets a root
    inside, outside, generic = _sturm_counts(c)
    found = change.sum(-1)
    doubtful = ~generic | (found[:, 0] != inside) | (found[:, 1] != outside)
    change &= ~doubtful[:, None, None]
    # every bracketing cell, row-major: its polynomial, domain and slot (its rank in its row)
    hits = torch.nonzero(change.view(B, -1))  # (M, 2)
    row, cell = hits[:, 0], hits[:, 1]
    per_row = change.view(B, -1).sum(-1)
    slot = torch.arange(row.numel(), device=dev) - (per_row.cumsum(0) - per_row)[row]
    in_q = cell >= _GRID
    k = cell % _GRID
    coeffs = both[row, in_q.long()].T.contiguous()  # (11, M)
    lo, hi = grid[k], grid[k + 1]
    f_lo, f_hi = values[row, in_q.long(), k], values[row, in_q.long(), k + 1]
    # safeguarded Newton: from the secant point of the cell, a Newton step where it stays inside
    # the bracket (which every step narrows by the sign of p), else the bracket's midpoint
    t = torch.where(f_hi != f_lo, (lo * f_hi - hi * f_lo) / torch.where(f_hi != f_lo, f_hi - f_lo, 1.0), 0.5 * (lo + hi))
    t = torch.minimum(torch.maximum(t, lo), hi)
    low_positive = f_lo >= 0
    for _ in range(_NEWTON_STEPS):
        f_t, slope_t = _evaluate_with_slope(coeffs, t)
        below = (f_t >= 0) == low_positive  # the root lies above t
        lo, hi = torch.where(below, t, lo), torch.where(below, hi, t)
        step = t - f_t / torch.where(slope_t != 0, slope_t, 1.0)
        inside = (slope_t != 0) & (step >= lo) & (step <= hi)
        t = torch.where(inside, step, 0.5 * (lo + hi))
    root = t
    ok = ~(in_q & (root == 0)) & (slot < 10)
    z = torch.where(in_q, 1.0 / torch.where(root != 0, root, 1.0), root)
    row, slot, z = row[ok], slot[ok], z[ok]
    redo = torch.nonzero(doubtful).flatten()
    if redo.numel():
        z_c, valid_c = _companion_roots(c[redo])
        at = torch.nonzero(valid_c)  # (m, 2): sample among redo, slot
        row, slot, z = torch.cat([row, redo[at[:, 0]]]), torch.cat([slot, at[:, 1]]), torch.cat([z, z_c[at[:, 0], at[:, 1]]])
    finite = torch.isfinite(z)
    return row[finite], slot[finite], z[finite]


def five_point_essentials(y0: torch.Tensor, y1: torch.Tensor) -> torch.Tensor:
    """Essential matrices of minimal samples ``y0, y1 (B, 5, 2)`` in camera coordinates
    (``y1^T E y0 = 0``): ``(B, 10, 3, 3)``, unit Frobenius norm, NaN in the slots without a real
    solution and in all ten of a sample whose design is rank deficient (see module doc). Solved
    in float64, returned in the input's dtype."""
    B = y0.shape[0]
    dtype = y0.dtype
    if B == 0:
        return y0.new_zeros(0, 10, 3, 3)
    with torch.no_grad():
        a, b = y0.double(), y1.double()
        one = torch.ones_like(a[..., :1])
        h0, h1 = torch.cat([a, one], -1), torch.cat([b, one], -1)  # (B, 5, 3)
        design = (h1[..., :, None] * h0[..., None, :]).flatten(-2)  # (B, 5, 9): rows vec(y1 y0^T)
        Q, R = torch.linalg.qr(design.mT, mode="complete")  # design^T = Q R: the last four columns of Q span the null space
        diag = R[:, :5].diagonal(dim1=-2, dim2=-1).abs()
        full_rank = diag.amin(-1) > _RANK_TOL * diag.amax(-1).clamp_min(1e-300)
        N = Q[..., 5:]  # (B, 9, 4): E's entries as linear forms in (x, y, z, 1)
        coeffs = _constraints(N)
        X, info = torch.linalg.solve_ex(coeffs[..., :10], coeffs[..., 10:])
        solvable = full_rank & (info == 0) & torch.isfinite(X).flatten(1).all(-1)
        X = torch.where(solvable[:, None, None], X, torch.zeros_like(X))
        px, py, p1 = _polynomial_matrix(X)
        # det of [px py p1] by the first column: px_0 (py_1 p1_2 - p1_1 py_2) - px_1 (...) + px_2 (...)
        minors = _polymul(py.roll(-1, 1), p1.roll(-2, 1)) - _polymul(py.roll(-2, 1), p1.roll(-1, 1))  # (B, 3, 8)
        determinant = _polymul(px, minors).sum(1)  # (B, 11), z^0 first
        row, slot, z = _real_roots(determinant)
        keep = solvable[row]
        row, slot, z = row[keep], slot[keep], z[keep]
        # x, y: the null vector of the matrix at each root, the largest cross product of two of its rows
        powers = z[:, None] ** torch.arange(5, dtype=z.dtype, device=z.device)  # (M, 5)
        at = lambda p: (p[row] * powers[:, None, :p.shape[-1]]).sum(-1)  # (M, 3)
        rows = torch.stack([at(px), at(py), at(p1)], -1)  # (M, 3 rows, 3)
        rows = rows / rows.abs().amax(-1, keepdim=True).clamp_min(1e-300)
        crosses = torch.stack([_cross(rows[:, 0], rows[:, 1]), _cross(rows[:, 0], rows[:, 2]), _cross(rows[:, 1], rows[:, 2])], 1)
        v = crosses.gather(1, crosses.norm(dim=-1).argmax(-1)[:, None, None].expand(-1, 1, 3))[:, 0]  # (M, 3)
        coefficients = torch.cat([v[:, :2] / v[:, 2:], z[:, None], torch.ones_like(z[:, None])], -1)  # (M, 4): x, y, z, 1
        E = (N[row] @ coefficients[:, :, None])[..., 0]  # (M, 9)
        E = E / E.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        good = torch.isfinite(E).all(-1)
        out = torch.full((B * 10, 9), float("nan"), dtype=E.dtype, device=E.device)
        out[(row * 10 + slot)[good]] = E[good]
        return out.view(B, 10, 3, 3).to(dtype)
