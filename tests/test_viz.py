"""Every figure function returns a matplotlib figure and saves a PNG."""

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from scenes import two_plane_scene

import depthguided_torch as dg
from depthguided_torch import viz


@pytest.fixture(scope="module")
def result():
    s = two_plane_scene(seed=0, n_inliers=700)
    out = dg.depth_guided_filter(s["kpts0"], s["kpts1"], s["depth0"], s["depth1"], seed=0)
    image = np.repeat((s["depth0"].numpy() / 20.0)[..., None], 3, axis=-1)
    return s, out, image


def test_all_figures_save_pngs(result, tmp_path):
    import matplotlib.pyplot as plt

    s, out, image = result
    k0, k1 = s["kpts0"].numpy(), s["kpts1"].numpy()
    values, valid = dg.sample_depth(s["depth0"][None], s["kpts0"][None])
    dnorm = dg.normalize_depth(values, valid)[0]
    figures = {
        "pseudo3d": viz.plot_pseudo3d(k0, dnorm, image),
        "clusters": viz.plot_clusters(k0, k1, out.labels0, out.labels1, image, image),
        "local": viz.plot_local_inliers(k0, out.labels0, out.inliers0, image),
        "comparison": viz.plot_match_comparison(image, image, k0, k1, s["truth"], out.inliers0, out.inliers),
        "matches": viz.plot_matches(image, image, k0, k1, out.inliers),
    }
    for name, fig in figures.items():
        path = tmp_path / f"{name}.png"
        fig.savefig(path)
        assert path.stat().st_size > 5000, name
        plt.close(fig)
    saved = viz.plot_matches(image, image, k0, k1, out.inliers, save=str(tmp_path / "direct.png"))
    assert (tmp_path / "direct.png").exists()
    plt.close(saved)
