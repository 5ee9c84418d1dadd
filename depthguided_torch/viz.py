"""The paper's figures (matplotlib, an optional extra: ``pip install 'depthguided_torch[plots]'``).

- :func:`plot_pseudo3d` — pseudo-3D points coloured by normalised depth (Figure 5);
- :func:`plot_clusters` — clusters per image, a colour and marker per cluster (Figure 6);
- :func:`plot_local_inliers` — local inliers per cluster (Figure 7);
- :func:`plot_match_comparison` — TP / FN / FP / TN of one or more methods, a panel each (Figure 8);
- :func:`plot_matches` — kept and rejected matches across the two images.

Every function returns a ``matplotlib.figure.Figure`` and saves a PNG when ``save`` is given.
Arrays may be numpy arrays or tensors; images are ``(H, W, 3)`` uint8 or float in [0, 1].
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from .core.check import InvalidInputError

__all__ = ["plot_pseudo3d", "plot_clusters", "plot_local_inliers", "plot_match_comparison", "plot_matches"]

_MARKERS = "o^sDvP*Xh<>p"
_OUTCOME_COLOURS = {"TP": "#1a9850", "FN": "#fdae61", "FP": "#d73027", "TN": "#9e9e9e"}


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("figures need matplotlib: pip install 'depthguided_torch[plots]'") from exc
    return plt


def _np(a):
    if a is None:
        return None
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a)


def _finish(fig, save: Optional[str]):
    fig.tight_layout()
    if save:
        fig.savefig(save, dpi=110)
    return fig


def _side_by_side(ax, image0, image1):
    """Draw the two images next to each other; returns the x offset of image 1."""
    im0, im1 = _np(image0), _np(image1)
    h = max(im0.shape[0], im1.shape[0])
    pad = lambda im: np.pad(im, ((0, h - im.shape[0]), (0, 0)) + ((0, 0),) * (im.ndim - 2))
    canvas = np.concatenate([pad(im0), pad(im1)], axis=1)
    ax.imshow(canvas, cmap="gray" if canvas.ndim == 2 else None)
    ax.set_axis_off()
    return im0.shape[1]


def plot_pseudo3d(kpts, depth_norm, image=None, title="Pseudo-3D points", save=None):
    """Keypoints coloured by normalised depth, on the image (Figure 5)."""
    plt = _plt()
    k, d = _np(kpts), _np(depth_norm)
    fig, ax = plt.subplots(figsize=(7, 5))
    if image is not None:
        ax.imshow(_np(image))
    sc = ax.scatter(k[:, 0], k[:, 1], c=d, cmap="viridis", s=8)
    fig.colorbar(sc, ax=ax, label="normalised depth")
    ax.set_title(title)
    ax.set_axis_off()
    return _finish(fig, save)


def plot_clusters(kpts0, kpts1, labels0, labels1, image0=None, image1=None, save=None):
    """Clusters per image, one colour and marker per cluster (Figure 6); the last id is the
    unassigned cluster, drawn in grey crosses."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    cmap = plt.get_cmap("tab20")
    for ax, k, lab, im, title in ((axes[0], kpts0, labels0, image0, "image 0"), (axes[1], kpts1, labels1, image1, "image 1")):
        k, lab = _np(k), _np(lab)
        if im is not None:
            ax.imshow(_np(im))
        top = lab.max() if lab.size else -1
        for c in range(top + 1):
            sel = lab == c
            if c == top:
                ax.scatter(k[sel, 0], k[sel, 1], c="grey", marker="x", s=10, label=f"{c} (unassigned)")
            else:
                ax.scatter(k[sel, 0], k[sel, 1], color=cmap(c % 20), marker=_MARKERS[c % len(_MARKERS)], s=10, label=str(c))
        ax.set_title(f"clusters, {title}")
        ax.set_axis_off()
    axes[1].legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7, title="cluster")
    return _finish(fig, save)


def plot_local_inliers(kpts0, labels0, inliers0, image0=None, max_clusters=6, save=None):
    """Inliers and outliers of the local model of each cluster of one image (Figure 7)."""
    plt = _plt()
    k, lab, inl = _np(kpts0), _np(labels0), _np(inliers0).astype(bool)
    ids = [c for c in np.unique(lab) if c >= 0][:max_clusters]
    cols = min(3, max(len(ids), 1))
    rows = int(np.ceil(max(len(ids), 1) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.6 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, c in zip(axes.ravel(), ids):
        if image0 is not None:
            ax.imshow(_np(image0), alpha=0.6)
        sel = lab == c
        ax.scatter(k[sel & inl, 0], k[sel & inl, 1], c=_OUTCOME_COLOURS["TP"], s=8, label="inlier")
        ax.scatter(k[sel & ~inl, 0], k[sel & ~inl, 1], c=_OUTCOME_COLOURS["FP"], s=8, marker="x", label="outlier")
        ax.set_title(f"cluster {c}: {int((sel & inl).sum())}/{int(sel.sum())} inliers", fontsize=9)
    axes.ravel()[0].legend(fontsize=7)
    return _finish(fig, save)


def _outcomes(kept, truth):
    kept, truth = _np(kept).astype(bool), _np(truth).astype(bool)
    return {"TP": kept & truth, "FN": ~kept & truth, "FP": kept & ~truth, "TN": ~kept & ~truth}


def plot_match_comparison(
    image0,
    image1,
    kpts0,
    kpts1,
    truth,
    *kept,
    names: Optional[Sequence[str]] = None,
    save=None,
):
    """TP / FN / FP / TN of one or more methods, one panel each (the paper's Figure 8): lines across the pair.

    ``kept``: one ``(N,)`` bool mask per method; ``names``: their titles (default ``global``,
    ``depth-guided``, ``method 3``, ...).
    """
    if not kept:
        raise InvalidInputError("plot_match_comparison needs at least one kept mask, got none")
    if names is None:
        names = ("global", "depth-guided", *(f"method {i + 1}" for i in range(2, len(kept))))[: len(kept)]
    if len(names) != len(kept):
        raise InvalidInputError(f"names must give one title per kept mask ({len(kept)}), got {len(names)}")
    plt = _plt()
    k0, k1 = _np(kpts0), _np(kpts1)
    fig, axes = plt.subplots(len(kept), 1, figsize=(12, 4.5 * len(kept)), squeeze=False)
    for ax, mask, name in zip(axes[:, 0], kept, names):
        off = _side_by_side(ax, image0, image1)
        outcome = _outcomes(mask, truth)
        for key in ("TN", "FN", "FP", "TP"):
            sel = outcome[key]
            if not sel.any():
                continue
            xs = np.stack([k0[sel, 0], k1[sel, 0] + off])
            ys = np.stack([k0[sel, 1], k1[sel, 1]])
            ax.plot(xs, ys, color=_OUTCOME_COLOURS[key], lw=0.5, alpha=0.35 if key == "TN" else 0.7)
            ax.plot([], [], color=_OUTCOME_COLOURS[key], label=f"{key} ({int(sel.sum())})")
        ax.set_title(name)
        ax.legend(loc="lower right", fontsize=8)
    return _finish(fig, save)


def plot_matches(image0, image1, kpts0, kpts1, inliers, title="kept (green) and rejected (red) matches", save=None):
    """Kept and rejected matches across the two images."""
    plt = _plt()
    k0, k1, inl = _np(kpts0), _np(kpts1), _np(inliers).astype(bool)
    fig, ax = plt.subplots(figsize=(12, 5))
    off = _side_by_side(ax, image0, image1)
    for sel, colour in ((~inl, _OUTCOME_COLOURS["FP"]), (inl, _OUTCOME_COLOURS["TP"])):
        if sel.any():
            ax.plot(np.stack([k0[sel, 0], k1[sel, 0] + off]), np.stack([k0[sel, 1], k1[sel, 1]]), color=colour, lw=0.5, alpha=0.6)
    ax.set_title(f"{title}: {int(inl.sum())} / {len(inl)}")
    return _finish(fig, save)
