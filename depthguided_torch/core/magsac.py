"""MAGSAC++'s marginalised loss and sigma-consensus++ weights (Barath et al. 2020) for residuals of
4 degrees of freedom, in closed form and as the fixed-point look-up table the homography search
scores with (as OpenCV's USAC)."""

from __future__ import annotations

import math

import torch

__all__ = ["MAGSAC_SIGMA_QUANTILE", "magsac_loss", "magsac_weight"]


#: MAGSAC++ constants as in OpenCV's USAC for homographies: 4 degrees of freedom of the residual
#: and the 0.99 chi quantile ``k = 3.64`` (the loss is cut at ``k * sigma_max``).
MAGSAC_SIGMA_QUANTILE = 3.64
_SQRT_PI_2 = math.sqrt(math.pi) / 2.0


def _upper_gamma_1_5(x: torch.Tensor) -> torch.Tensor:
    """Upper incomplete gamma ``Gamma(3/2, x)`` (closed form)."""
    s = x.sqrt()
    return s * torch.exp(-x) + _SQRT_PI_2 * torch.erfc(s)


def _lower_gamma_2_5(x: torch.Tensor) -> torch.Tensor:
    """Lower incomplete gamma ``gamma(5/2, x)`` (closed form)."""
    s = x.sqrt()
    lower_1_5 = _SQRT_PI_2 * torch.erf(s) - s * torch.exp(-x)
    return 1.5 * lower_1_5 - x * s * torch.exp(-x)


_K2_HALF = MAGSAC_SIGMA_QUANTILE**2 / 2.0
_UPPER_K = float(_upper_gamma_1_5(torch.tensor(_K2_HALF, dtype=torch.float64)))
_LOWER_K = float(_lower_gamma_2_5(torch.tensor(_K2_HALF, dtype=torch.float64)))
_WEIGHT_MAX = _SQRT_PI_2 - _UPPER_K


def magsac_loss(err2: torch.Tensor, sigma_max: torch.Tensor) -> torch.Tensor:
    """MAGSAC++ marginalised loss of squared residuals (Barath et al. 2020, 4 DoF), divided by
    ``2 ** 2.5 / sigma_max``. ``sigma_max`` broadcasts against ``err2``."""
    s2 = sigma_max * sigma_max
    x = (err2 / (2.0 * s2)).clamp_min(1e-12)
    # outliers take the constant: clamping keeps exp/erfc off their slow paths (huge arguments)
    x = torch.where(x < _K2_HALF, x, torch.full_like(x, _K2_HALF))
    # _lower_gamma_2_5(x) and _upper_gamma_1_5(x) written out: one sqrt and one exp for both
    r = x.sqrt()
    ex = torch.exp(-x)
    re = r * ex
    lower = 1.5 * (_SQRT_PI_2 * torch.erf(r) - re) - x * r * ex
    upper = re + _SQRT_PI_2 * torch.erfc(r)
    inlier = s2 / 2.0 * lower + err2 / 4.0 * (upper - _UPPER_K)
    outlier = s2 / 2.0 * _LOWER_K + torch.zeros_like(err2)
    return torch.where(x < _K2_HALF, inlier, outlier)


def magsac_weight(err2: torch.Tensor, sigma_max: torch.Tensor) -> torch.Tensor:
    """Sigma-consensus++ weight in ``[0, 1]`` of squared residuals (0 beyond ``k * sigma_max``)."""
    x = (err2 / (2.0 * sigma_max * sigma_max)).clamp_min(1e-12)
    x = torch.where(x < _K2_HALF, x, torch.full_like(x, _K2_HALF))  # 0 beyond (and no slow paths)
    w = (_upper_gamma_1_5(x) - _UPPER_K) / _WEIGHT_MAX
    return torch.where(x < _K2_HALF, w.clamp(0.0, 1.0), torch.zeros_like(w))


LOSS_TABLE_SIZE = 4096


#: the look-up table's losses are integers in units of ``2**-_LOSS_FIXED_BITS`` sigma_max^2
_LOSS_FIXED_BITS = 20
#: bound of the table's entries (the loss grows up to the outlier loss)
_LOSS_FIXED_MAX = int(round(0.5 * _LOWER_K * 2.0**_LOSS_FIXED_BITS)) + 1


def loss_table(device) -> torch.Tensor:
    """MAGSAC++ loss per unit ``sigma_max^2`` at ``x = err^2 / (2 sigma_max^2)`` on a grid of
    ``[0, k^2 / 2]``, plus the outlier loss as the last entry (scoring by look-up, as OpenCV).

    In fixed point (int32): an integer sum is exact in any order, so it can use the vectorised
    ``sum`` (a float sum would need a running sum, ten times slower, to be independent of
    padding) and it is the same on every device. Built once per device (one transfer, not one
    per fit)."""
    got = _LOSS_TABLES.get(device)
    if got is None:
        with torch.inference_mode(False):
            x = torch.linspace(0.0, _K2_HALF, LOSS_TABLE_SIZE, dtype=torch.float64)
            table = magsac_loss(2.0 * x, torch.tensor(1.0, dtype=torch.float64))
            table = torch.cat([table, torch.tensor([0.5 * _LOWER_K], dtype=torch.float64)])
            table = torch.round(table * 2.0**_LOSS_FIXED_BITS).to(torch.int32)
            got = _LOSS_TABLES[device] = torch.empty_like(table, device=device).copy_(table)
    return got


_LOSS_TABLES = {}


#: table position of an error of sigma (``x = 1 / 2``)
SIGMA_POSITION = 0.5 * (LOSS_TABLE_SIZE - 1) / _K2_HALF


def table_position_scale(sigma: torch.Tensor) -> torch.Tensor:
    """Per-problem scale of the transfer error's ``w`` such that ``num / den`` is the loss
    table's position ``err^2 / (2 sigma^2) * (size - 1) / (k^2 / 2)`` (one multiply fewer per
    scored element than scaling ``num``)."""
    return sigma * math.sqrt(2.0 * _K2_HALF / (LOSS_TABLE_SIZE - 1))


def table_loss(pos, rows, table):
    """Summed MAGSAC++ loss ``(Pa, C)`` (float64, in table units) at table positions ``pos``
    (in ``[0, size]``) by look-up."""
    index = pos.to(torch.int32)  # truncation, as .long() (which is ten times slower)
    loss = torch.index_select(table, 0, index.view(-1)).view_as(index)
    if rows is not None:
        loss.masked_fill_(~rows, 0)
    # int32 sums are vectorised (int64 ones are not: 15x slower); both are exact
    fits_int32 = loss.shape[-1] * _LOSS_FIXED_MAX < 2**31
    return loss.sum(-1, dtype=torch.int32 if fits_int32 else torch.int64).to(torch.float64)


def magsac_terms(err2: torch.Tensor, sigma: torch.Tensor):
    """MAGSAC++'s loss (detached: it only decides which refinement steps are kept) and weights of
    squared errors ``err2 (P, K)`` at ``sigma (P, 1)``, element-wise: :func:`magsac_loss` and
    :func:`magsac_weight` sharing one ``sqrt``, ``exp`` and ``erfc``, and without element-wise
    selections (``torch.where`` on a bool mask costs ten float ops on CPU): beyond ``k sigma``
    the clamped ``x`` gives ``Gamma(3/2, x) = Gamma(3/2, k^2 / 2)`` exactly, so the weight is 0
    there and the loss the outlier loss (up to rounding). The same weights; the loss uses
    ``erf = 1 - erfc``."""
    s2 = sigma * sigma
    x = (err2 / (2.0 * sigma * sigma)).clamp(1e-12, _K2_HALF)  # as magsac_weight: the same weights
    r = x.sqrt()
    re = r * torch.exp(-x)
    erfc = torch.erfc(r)
    upper = re + _SQRT_PI_2 * erfc  # Gamma(3/2, x)
    weight = ((upper - _UPPER_K) / _WEIGHT_MAX).clamp(0.0, 1.0)
    with torch.no_grad():
        lower = 1.5 * (_SQRT_PI_2 * (1.0 - erfc) - re) - x * re  # gamma(5/2, x)
        loss = s2 / 2.0 * lower + err2 / 4.0 * (upper - _UPPER_K).clamp_min(0.0)
    return loss, weight
