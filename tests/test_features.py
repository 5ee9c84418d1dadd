"""Tests of depthguided_torch.matching.features on the Middlebury Motorcycle pair (scikit-image)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.matching.features import (
    FEATURE_TYPES,
    ExtractMatchResult,
    Features,
    extract_and_match,
    extract_features,
    match_descriptors,
    matched_coordinates,
    matches_from_kornia,
    matches_from_lightglue,
)

kornia = pytest.importorskip("kornia")
skimage_data = pytest.importorskip("skimage.data")

KF = kornia.feature


# --------------------------------------------------------------------------------------------
# fixtures


def _to_tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255.0


@pytest.fixture(scope="module")
def motorcycle():
    left, right, disp = skimage_data.stereo_motorcycle()
    return _to_tensor(left), _to_tensor(right), disp


@pytest.fixture(scope="module")
def gray_left(motorcycle):
    return kornia.color.rgb_to_grayscale(motorcycle[0][None])  # (1, 1, 500, 741)


@pytest.fixture(scope="module")
def full_result(motorcycle):
    left, right, _ = motorcycle
    return extract_and_match(left, right)  # 4000 features, ratio 0.8, mutual


def _half(img: torch.Tensor) -> torch.Tensor:
    return kornia.geometry.resize(img, (img.shape[-2] // 2, img.shape[-1] // 2), antialias=True).clamp(0, 1)


def _exact_nearest(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance of each row of a (P, 2) to the nearest row of b (Q, 2), without the mm form."""
    d = torch.cdist(a[None].double(), b[None].double(), compute_mode="donot_use_mm_for_euclid_dist")
    return d[0].min(1).values


def _label(p0: np.ndarray, p1: np.ndarray, disp: np.ndarray):
    """(known, correct) per match from the left disparity map: x_right = x_left - d(x_left)."""
    h, w = disp.shape
    xi = np.clip(np.rint(p0[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.rint(p0[:, 1]).astype(int), 0, h - 1)
    d = disp[yi, xi].astype(np.float64)
    known = np.isfinite(d)
    correct = (np.abs((p0[:, 0] - p1[:, 0]) - d) < 2.0) & (np.abs(p0[:, 1] - p1[:, 1]) < 2.0)
    return known, correct & known


# --------------------------------------------------------------------------------------------
# features and matching on the real pair


def test_sift_matches_motorcycle_mostly_correct(full_result, motorcycle):
    _, _, disp = motorcycle
    res = full_result
    assert isinstance(res, ExtractMatchResult)
    f0, f1 = res.features0, res.features1
    assert isinstance(f0, Features)
    assert f0.keypoints.shape[0] == 1 and f0.keypoints.shape[2] == 2
    assert f0.descriptors.shape[:2] == f0.keypoints.shape[:2] and f0.descriptors.shape[2] == 128
    assert f0.scores.shape == f0.mask.shape == f0.keypoints.shape[:2]
    assert f0.keypoints.shape[1] <= 4000
    assert int(f0.mask.sum()) > 1000 and int(f1.mask.sum()) > 1000
    assert res.matches0.shape == f0.mask.shape and res.matches0.dtype == torch.long
    n = int(res.mask.sum())
    assert res.kpts0_m.shape == res.kpts1_m.shape == (1, n, 2)
    p0 = res.kpts0_m[0].numpy()
    p1 = res.kpts1_m[0].numpy()
    known, correct = _label(p0, p1, disp)
    ratio = correct.sum() / known.sum()
    print(
        f"\nMotorcycle SIFT: {int(f0.mask.sum())} / {int(f1.mask.sum())} keypoints, {n} putative matches, "
        f"{known.sum()} with known disparity, {correct.sum()} correct ({100 * ratio:.1f} %)"
    )
    assert n >= 300
    assert ratio > 0.8
    # scores: 1 - ratio, in [1 - 0.8, 1] for matches, 0 elsewhere
    s = res.matching_scores0[res.matches0 >= 0]
    assert bool((s >= 0.2 - 1e-6).all() and (s <= 1).all())
    assert bool((res.matching_scores0[res.matches0 < 0] == 0).all())
    assert torch.equal(res.scores_m[res.mask], s)


def test_keypoints_inside_image_and_padding_zero(full_result, motorcycle):
    left = motorcycle[0]
    f0 = full_result.features0
    k = f0.keypoints[f0.mask]
    h, w = left.shape[-2:]
    assert bool((k[:, 0] >= -0.5).all() and (k[:, 0] <= w - 0.5).all())
    assert bool((k[:, 1] >= -0.5).all() and (k[:, 1] <= h - 0.5).all())
    # scores strongest first
    sc = f0.scores[0][f0.mask[0]]
    assert bool((sc[:-1] >= sc[1:]).all())


# --------------------------------------------------------------------------------------------
# coordinate convention


def test_blob_centre_is_pixel_centre():
    h, w = 64, 80
    yy, xx = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    for x0, y0 in [(40.0, 30.0), (23.0, 41.0), (40.25, 30.4)]:
        img = 0.1 + 0.8 * (1 - torch.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 3.0**2)))
        f = extract_features(img[None], num_features=50)
        assert f.keypoints.shape[0] == 1
        d = (f.keypoints[0][f.mask[0]] - torch.tensor([x0, y0])).norm(dim=1)
        assert float(d.min()) < 0.05, (x0, y0, float(d.min()))
        # the blob is the strongest detection
        assert float(d[0]) < 0.05


@pytest.mark.parametrize("dx,dy", [(1, 0), (3, -2)])
def test_integer_shift_shifts_keypoints(gray_left, dx, dy):
    m = 8
    crop = gray_left[..., 40:440, 40:680]
    # the content at (x, y) in `crop` is at (x + dx, y + dy) in `shifted`
    shifted = gray_left[..., 40 - dy : 440 - dy, 40 - dx : 680 - dx]
    a = extract_features(crop, num_features=800)
    b = extract_features(shifted, num_features=800)
    ka = a.keypoints[0][a.mask[0]]
    kb = b.keypoints[0][b.mask[0]]
    # ignore keypoints near the border, where the two crops see different content
    inner = (ka[:, 0] > m) & (ka[:, 0] < 640 - m) & (ka[:, 1] > m) & (ka[:, 1] < 400 - m)
    res = _exact_nearest(ka[inner] + torch.tensor([dx, dy], dtype=ka.dtype), kb)
    frac = float((res < 0.1).double().mean())
    print(f"\nshift ({dx}, {dy}): {100 * frac:.1f} % of {int(inner.sum())} keypoints within 0.1 px")
    assert frac > 0.7
    assert float(res.median()) < 0.01


def test_horizontal_flip_maps_x_to_w_minus_1_minus_x(gray_left):
    img = _half(gray_left)
    w = img.shape[-1]
    a = extract_features(img, num_features=500)
    b = extract_features(img.flip(-1), num_features=500)
    ka = a.keypoints[0][a.mask[0]].clone()
    kb = b.keypoints[0][b.mask[0]]
    centre = ka.clone()
    centre[:, 0] = (w - 1) - ka[:, 0]
    edge = ka.clone()
    edge[:, 0] = w - ka[:, 0]
    res_centre = _exact_nearest(centre, kb)
    res_edge = _exact_nearest(edge, kb)
    assert float(res_centre.median()) < 0.01
    assert float((res_centre < 0.1).double().mean()) > 0.7
    assert float(res_edge.median()) > 0.5


# --------------------------------------------------------------------------------------------
# batching


@pytest.fixture(scope="module")
def half_pairs(motorcycle):
    left, right, _ = motorcycle
    l0, r0 = _half(left[None]), _half(right[None])
    size = l0.shape[-2:]
    # a cropped, horizontally flipped copy resized to the same size (the flipped right image is the new left)
    l1 = kornia.geometry.resize(right[None, :, 60:460, 80:700].flip(-1), size, antialias=True).clamp(0, 1)
    r1 = kornia.geometry.resize(left[None, :, 60:460, 80:700].flip(-1), size, antialias=True).clamp(0, 1)
    return torch.cat([l0, l1]), torch.cat([r0, r1])


def _row_set_agreement(a: torch.Tensor, b: torch.Tensor, tol: float) -> float:
    """Fraction of rows of a (P, K) with a row of b (Q, K) within tol (max-norm)."""
    if len(a) == 0:
        return 1.0
    if len(b) == 0:
        return 0.0
    d = torch.cdist(a[None].double(), b[None].double(), p=float("inf"))[0]
    return float((d.min(1).values < tol).double().mean())


def test_batched_pairs_equal_single_calls(half_pairs):
    """B = 2 equals two single calls.

    kornia's batched SIFT is not bitwise equal to per-image calls (float differences below 1e-3 px,
    and rarely one borderline detection more or less, which shifts the order of the weaker ones),
    so keypoints and matches are compared as sets; the matching stage itself is compared exactly in
    test_batched_matching_is_exact_with_padding.
    """
    image0, image1 = half_pairs
    nf = 1500
    batched = extract_and_match(image0, image1, num_features=nf)
    singles = [extract_and_match(image0[i], image1[i], num_features=nf) for i in range(2)]
    counts = []
    for i, single in enumerate(singles):
        for fb, fs in ((batched.features0, single.features0), (batched.features1, single.features1)):
            n, nb = int(fs.mask.sum()), int(fb.mask[i].sum())
            assert abs(nb - n) <= max(2, n // 200)
            assert bool(fb.mask[i, :nb].all()) and not bool(fb.mask[i, nb:].any())
            assert bool((fb.keypoints[i, nb:] == 0).all() and (fb.descriptors[i, nb:] == 0).all())
            assert _row_set_agreement(fs.keypoints[0, :n], fb.keypoints[i, :nb], 1e-2) > 0.99
            # the strongest keypoints come in the same order
            k = min(n, nb, 200)
            torch.testing.assert_close(fb.keypoints[i, :k], fs.keypoints[0, :k], atol=1e-2, rtol=0)
        nm, nb = int(single.mask.sum()), int(batched.mask[i].sum())
        counts.append((nm, nb))
        assert abs(nb - nm) <= max(3, nm // 50)
        rows_s = torch.cat([single.kpts0_m[0, :nm], single.kpts1_m[0, :nm]], 1)
        rows_b = torch.cat([batched.kpts0_m[i, :nb], batched.kpts1_m[i, :nb]], 1)
        assert _row_set_agreement(rows_s, rows_b, 1e-2) > 0.98
        # padded rows after the matches: mask False, zeros
        assert bool(batched.mask[i, :nb].all()) and not bool(batched.mask[i, nb:].any())
        assert bool((batched.kpts0_m[i, nb:] == 0).all() and (batched.kpts1_m[i, nb:] == 0).all())
        assert bool((batched.matches0[i, int(batched.features0.mask[i].sum()) :] == -1).all())
    print(f"\nbatched pairs: matches per pair (single, batched) {counts}")
    assert min(c[0] for c in counts) > 100


def test_batched_matching_is_exact_with_padding(half_pairs):
    """The descriptor matcher on a padded batch equals its single-pair calls exactly."""
    image0, image1 = half_pairs
    f0 = [extract_features(image0[i], num_features=600) for i in range(2)]
    f1 = [extract_features(image1[i], num_features=700) for i in range(2)]

    def pad(fs):
        m = max(f.descriptors.shape[1] for f in fs) + 5  # extra padding rows
        d = torch.zeros(len(fs), m, 128)
        k = torch.zeros(len(fs), m, 2)
        mask = torch.zeros(len(fs), m, dtype=torch.bool)
        for i, f in enumerate(fs):
            n = f.descriptors.shape[1]
            d[i, :n], k[i, :n], mask[i, :n] = f.descriptors[0], f.keypoints[0], f.mask[0]
        return d, k, mask

    d0, k0, m0 = pad(f0)
    d1, k1, m1 = pad(f1)
    for mutual in (True, False):
        mb = match_descriptors(d0, d1, m0, m1, ratio=0.8, mutual=mutual)
        pts = matched_coordinates(k0, k1, mb.matches0)
        for i in range(2):
            ms = match_descriptors(f0[i].descriptors, f1[i].descriptors, f0[i].mask, f1[i].mask, mutual=mutual)
            n = ms.matches0.shape[1]
            assert torch.equal(mb.matches0[i, :n], ms.matches0[0])
            assert bool((mb.matches0[i, n:] == -1).all())
            torch.testing.assert_close(mb.scores[i, :n], ms.scores[0])
            ps = matched_coordinates(f0[i].keypoints, f1[i].keypoints, ms.matches0)
            c = ps.mask.shape[1]
            assert torch.equal(pts.kpts0[i, :c], ps.kpts0[0]) and torch.equal(pts.kpts1[i, :c], ps.kpts1[0])
            assert torch.equal(pts.mask[i, :c], ps.mask[0]) and not bool(pts.mask[i, c:].any())


def test_pair_without_matches_is_all_padding(half_pairs):
    image0, image1 = half_pairs
    img0 = _half(image0[:1]).expand(2, -1, -1, -1)
    img1 = torch.cat([_half(image1[:1]), torch.full_like(_half(image1[:1]), 0.5)])  # flat: no keypoints
    res = extract_and_match(img0, img1, num_features=500)
    assert int(res.features1.mask[1].sum()) == 0
    assert bool((res.matches0[1] == -1).all())
    assert int(res.mask[0].sum()) > 20
    assert not bool(res.mask[1].any())
    assert bool((res.kpts0_m[1] == 0).all() and (res.kpts1_m[1] == 0).all() and (res.scores_m[1] == 0).all())


# --------------------------------------------------------------------------------------------
# agreement with kornia


@pytest.mark.parametrize("mutual", [True, False])
def test_matching_agrees_with_kornia(full_result, mutual):
    f0, f1 = full_result.features0, full_result.features1
    d0 = f0.descriptors[0][f0.mask[0]]
    d1 = f1.descriptors[0][f1.mask[0]]
    ours = match_descriptors(d0[None], d1[None], ratio=0.8, mutual=mutual)
    fn = KF.match_smnn if mutual else KF.match_snn
    dists, idxs = fn(d0, d1, 0.8)
    i0 = torch.nonzero(ours.matches0[0] >= 0)[:, 0]
    mine = torch.stack([i0, ours.matches0[0, i0]], 1)
    print(f"\nmutual={mutual}: {len(mine)} matches (kornia {len(idxs)})")
    assert len(mine) > 300
    assert torch.equal(mine, idxs)
    torch.testing.assert_close(ours.scores[0, i0], 1 - dists[:, 0])
    # padding rows never match
    pad = torch.zeros(1, 7, d0.shape[1])
    dp0 = torch.cat([d0[None], pad], 1)
    dp1 = torch.cat([pad, d1[None]], 1)
    mp0 = torch.cat([torch.ones(1, len(d0), dtype=torch.bool), torch.zeros(1, 7, dtype=torch.bool)], 1)
    mp1 = torch.cat([torch.zeros(1, 7, dtype=torch.bool), torch.ones(1, len(d1), dtype=torch.bool)], 1)
    padded = match_descriptors(dp0, dp1, mp0, mp1, ratio=0.8, mutual=mutual)
    expected = torch.where(ours.matches0 >= 0, ours.matches0 + 7, -1)
    assert torch.equal(padded.matches0[:, : len(d0)], expected)
    assert bool((padded.matches0[:, len(d0) :] == -1).all())


def test_match_descriptors_small_cases():
    # identical sets: every row matches itself (ratio 0 for duplicates is impossible here)
    torch.manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(2, 50, 16), dim=-1)
    m = match_descriptors(d, d)
    assert torch.equal(m.matches0, torch.arange(50).expand(2, 50))
    # distances use the matrix-multiplication form (as kornia), so a zero distance is ~1e-3
    torch.testing.assert_close(m.scores, torch.ones(2, 50), atol=1e-2, rtol=0)
    # ratio equal to 1: kornia's inclusive test; ratio 0.8 rejects ambiguous rows
    amb = torch.tensor([[[0.0, 0.0]], [[0.0, 0.0]]]).reshape(1, 2, 2)
    tgt = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]])
    assert bool((match_descriptors(amb, tgt, mutual=False).matches0 == -1).all())
    # fewer than two valid rows in desc1: nothing matches
    one_valid = torch.tensor([[True, False]])
    assert bool((match_descriptors(tgt, tgt, mask1=one_valid).matches0 == -1).all())
    # float64 stays float64
    assert match_descriptors(d.double(), d.double()).scores.dtype == torch.float64


# --------------------------------------------------------------------------------------------
# converters


def test_converters_agree_on_synthetic_matches():
    g = torch.Generator().manual_seed(1)
    b, m0, m1 = 3, 40, 30
    kpts0 = torch.rand(b, m0, 2, generator=g) * 100
    kpts1 = torch.rand(b, m1, 2, generator=g) * 100
    matches0 = torch.full((b, m0), -1, dtype=torch.long)
    for i, k in enumerate([12, 0, 25]):  # pair 1 has no matches
        rows = torch.randperm(m0, generator=g)[:k]
        matches0[i, rows] = torch.randperm(m1, generator=g)[:k]
    lg = matches_from_lightglue(kpts0, kpts1, matches0)
    bi, i0 = torch.nonzero(matches0 >= 0, as_tuple=True)
    idxs = torch.stack([i0, matches0[bi, i0]], 1)
    shuffle = torch.randperm(len(idxs), generator=g)
    ko = matches_from_kornia(kpts0, kpts1, idxs[shuffle], bi[shuffle])
    ko3 = matches_from_kornia(kpts0, kpts1, torch.cat([bi[:, None], idxs], 1)[shuffle])
    ours = matched_coordinates(kpts0, kpts1, matches0)
    for other in (ko, ko3, ours):
        for x, y in zip(lg, other):
            assert torch.equal(x, y)
    kpts0_m, kpts1_m, mask = lg
    assert kpts0_m.shape == (3, 25, 2) and mask.shape == (3, 25)
    assert mask.sum(1).tolist() == [12, 0, 25]
    # rows ordered by index into kpts0
    for i in range(3):
        rows = torch.nonzero(matches0[i] >= 0)[:, 0]
        assert torch.equal(kpts0_m[i, : len(rows)], kpts0[i, rows])
        assert torch.equal(kpts1_m[i, : len(rows)], kpts1[i, matches0[i, rows]])
        assert bool((kpts0_m[i, len(rows) :] == 0).all())


def test_converters_agree_on_real_matches(full_result):
    f0, f1 = full_result.features0, full_result.features1
    _, idxs = KF.match_smnn(f0.descriptors[0][f0.mask[0]], f1.descriptors[0][f1.mask[0]], 0.8)
    ko = matches_from_kornia(f0.keypoints, f1.keypoints, idxs.flip(0))  # B = 1, any row order
    lg = matches_from_lightglue(f0.keypoints, f1.keypoints, full_result.matches0)
    for x, y in zip(ko, lg):
        assert torch.equal(x, y)
    assert torch.equal(lg.kpts0, full_result.kpts0_m) and torch.equal(lg.mask, full_result.mask)


def test_kornia_converter_keeps_duplicate_rows_sorted():
    kpts0 = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    kpts1 = torch.tensor([[[5.0, 5.0], [6.0, 6.0], [7.0, 7.0]]])
    idxs = torch.tensor([[1, 2], [0, 1], [1, 0]])
    k0, k1, mask = matches_from_kornia(kpts0, kpts1, idxs)
    assert k0.tolist() == [[[0.0, 0.0], [1.0, 1.0], [1.0, 1.0]]]
    assert k1.tolist() == [[[6.0, 6.0], [5.0, 5.0], [7.0, 7.0]]]
    assert mask.all()


# --------------------------------------------------------------------------------------------
# bad input and empty input


@pytest.mark.parametrize(
    "bad,needle",
    [
        (torch.rand(1, 1, 1, 8, 8), "images must have shape"),
        (torch.rand(8, 8), "images must have shape"),
        (torch.rand(1, 2, 8, 8), "channels"),
        (torch.randint(0, 255, (1, 3, 8, 8), dtype=torch.uint8), "floating-point"),
        (torch.rand(1, 1, 8, 8) * 2, "values in [0, 1]"),
        (torch.rand(1, 1, 8, 8) - 0.5, "values in [0, 1]"),
        (torch.full((1, 1, 8, 8), float("nan")), "finite"),
        (np.zeros((1, 1, 8, 8), dtype=np.float32), "torch.Tensor"),
    ],
)
def test_bad_images(bad, needle):
    with pytest.raises(InvalidInputError) as err:
        extract_features(bad)
    assert needle in str(err.value)
    assert "images" in str(err.value)


def test_bad_options_and_batches():
    img = torch.rand(2, 1, 16, 16)
    with pytest.raises(InvalidInputError, match="image1 must have the batch size"):
        extract_and_match(img, img[:1])
    with pytest.raises(InvalidInputError, match="features must be one of"):
        extract_features(img, features="orb")
    with pytest.raises(InvalidInputError, match="num_features"):
        extract_features(img, num_features=0)
    with pytest.raises(InvalidInputError, match="num_features"):
        extract_features(img, num_features=10.5)
    with pytest.raises(InvalidInputError, match="ratio"):
        extract_and_match(img, img, ratio=1.5)
    with pytest.raises(InvalidInputError, match="mutual"):
        match_descriptors(torch.rand(1, 3, 4), torch.rand(1, 3, 4), mutual="yes")
    with pytest.raises(InvalidInputError, match="image0 must have 1 .* channels"):
        extract_and_match(torch.rand(2, 4, 16, 16), img)
    with pytest.raises(TypeError):
        extract_features(img, nfeatures=10)  # unknown option
    assert set(FEATURE_TYPES) == {"sift", "sift_patch"}


def test_bad_descriptors_and_matches():
    d = torch.rand(2, 5, 8)
    with pytest.raises(InvalidInputError, match="desc1 must have the batch size"):
        match_descriptors(d, d[:1])
    with pytest.raises(InvalidInputError, match="descriptor size"):
        match_descriptors(d, d[..., :4])
    with pytest.raises(InvalidInputError, match=r"desc0 must have shape \(B, M, D\)"):
        match_descriptors(d[0], d[0])
    with pytest.raises(InvalidInputError, match="desc0 must be a floating-point"):
        match_descriptors(d.long(), d.long())
    # a Features passed for its descriptors: named by its type, not by a repr of every tensor in it
    features = extract_features(torch.rand(1, 1, 64, 64), num_features=32)
    with pytest.raises(InvalidInputError, match=r"desc0 must be a torch.Tensor of shape \(B, M, D\), got a Features object$"):
        match_descriptors(features, features)
    with pytest.raises(InvalidInputError, match="mask0"):
        match_descriptors(d, d, mask0=torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(InvalidInputError, match="finite"):
        match_descriptors(d.masked_fill(d > 0.9, float("nan")), d)
    k0, k1 = torch.rand(2, 5, 2), torch.rand(2, 4, 2)
    with pytest.raises(InvalidInputError, match="matches0 must hold"):
        matches_from_lightglue(k0, k1, torch.full((2, 5), 4))
    with pytest.raises(InvalidInputError, match="matches0 must have shape"):
        matches_from_lightglue(k0, k1, torch.full((2, 4), -1))
    with pytest.raises(InvalidInputError, match="matches0 must be an integer"):
        matched_coordinates(k0, k1, torch.full((2, 5), -1.0))
    with pytest.raises(InvalidInputError, match="kpts1 must have the batch size"):
        matched_coordinates(k0, k1[:1], torch.full((2, 5), -1))
    with pytest.raises(InvalidInputError, match="batch_indexes is required"):
        matches_from_kornia(k0, k1, torch.tensor([[0, 0]]))
    with pytest.raises(InvalidInputError, match="batch_indexes must be None"):
        matches_from_kornia(k0, k1, torch.tensor([[0, 0, 0]]), torch.tensor([0]))
    with pytest.raises(InvalidInputError, match="batch_indexes must hold pair indices"):
        matches_from_kornia(k0, k1, torch.tensor([[0, 0]]), torch.tensor([2]))
    with pytest.raises(InvalidInputError, match="index into kpts1"):
        matches_from_kornia(k0, k1, torch.tensor([[0, 4]]), torch.tensor([1]))
    with pytest.raises(InvalidInputError, match="idxs must have shape"):
        matches_from_kornia(k0, k1, torch.tensor([0, 1]), torch.tensor([1]))


def test_empty_inputs_give_shaped_empty_outputs():
    f = extract_features(torch.rand(0, 3, 32, 32))
    assert f.keypoints.shape == (0, 0, 2) and f.descriptors.shape == (0, 0, 128) and f.mask.shape == (0, 0)
    f = extract_features(torch.rand(2, 1, 0, 32))
    assert f.keypoints.shape == (2, 0, 2) and f.scores.shape == (2, 0)
    f = extract_features(torch.full((2, 1, 40, 40), 0.3))  # flat: nothing detected
    assert f.keypoints.shape == (2, 0, 2) and f.descriptors.shape == (2, 0, 128)

    for m0, m1 in [(0, 5), (5, 0), (0, 0), (5, 1)]:
        m = match_descriptors(torch.rand(2, m0, 8), torch.rand(2, m1, 8))
        assert m.matches0.shape == (2, m0) and m.matches0.dtype == torch.long and bool((m.matches0 == -1).all())
        assert m.scores.shape == (2, m0)
    m = match_descriptors(torch.rand(0, 5, 8), torch.rand(0, 6, 8))
    assert m.matches0.shape == (0, 5)

    pts = matched_coordinates(torch.rand(2, 0, 2), torch.rand(2, 3, 2), torch.zeros(2, 0, dtype=torch.long))
    assert pts.kpts0.shape == (2, 0, 2) and pts.kpts1.shape == (2, 0, 2) and pts.mask.shape == (2, 0)
    pts = matches_from_kornia(torch.rand(2, 4, 2), torch.rand(2, 3, 2), torch.zeros(0, 2, dtype=torch.long),
                              torch.zeros(0, dtype=torch.long))
    assert pts.kpts0.shape == (2, 0, 2) and pts.mask.dtype == torch.bool

    res = extract_and_match(torch.full((1, 40, 40), 0.5), torch.full((3, 30, 50), 0.5))
    assert res.kpts0_m.shape == (1, 0, 2) and res.mask.shape == (1, 0) and res.matches0.shape == (1, 0)


def test_single_image_rgb_and_gray_agree(motorcycle):
    left = _half(motorcycle[0][None])[0]  # (3, H, W)
    f_rgb = extract_features(left, num_features=300)
    f_gray = extract_features(kornia.color.rgb_to_grayscale(left), num_features=300)
    assert f_rgb.keypoints.shape[0] == 1
    for x, y in zip(f_rgb, f_gray):
        assert torch.equal(x, y)


# --------------------------------------------------------------------------------------------
# timing and device


def test_sift_patch_backend_runs(gray_left):
    img = _half(_half(gray_left))
    f = extract_features(img, num_features=200, features="sift_patch", upright=True, rootsift=False)
    assert f.descriptors.shape[2] == 128 and int(f.mask.sum()) > 50
    assert bool(torch.isfinite(f.keypoints).all())


@pytest.mark.slow
@pytest.mark.parametrize("features", ["sift"])
def test_sift_timing_motorcycle(motorcycle, features):
    left, right, _ = motorcycle
    extract_features(left, num_features=4000, features=features)  # warm-up
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        f0 = extract_features(left, num_features=4000, features=features)
        f1 = extract_features(right, num_features=4000, features=features)
        t1 = time.perf_counter()
        match_descriptors(f0.descriptors, f1.descriptors, f0.mask, f1.mask)
        t2 = time.perf_counter()
        times.append((t1 - t0, t2 - t1))
    ext, mat = np.median(np.array(times), axis=0)
    print(
        f"\n{features}: SIFT on the 741x500 pair (4000 features, {torch.get_num_threads()} threads): "
        f"{ext:.2f} s for both images, matching {mat:.3f} s (median of 3)"
    )


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_stays_on_device(motorcycle):
    left, right, _ = motorcycle
    l, r = _half(left[None]).cuda(), _half(right[None]).cuda()
    res = extract_and_match(l, r, num_features=1000)
    for t in (res.features0.keypoints, res.matches0, res.kpts0_m, res.kpts1_m, res.mask, res.scores_m):
        assert t.device.type == "cuda"
    cpu = extract_and_match(l.cpu(), r.cpu(), num_features=1000)
    assert abs(int(res.mask.sum()) - int(cpu.mask.sum())) <= max(5, int(cpu.mask.sum()) // 20)


# ----------------------------------------------------------------------------- the way back
def _lightglue_case(seed=0, batch=3, m0=40, m1=30):
    g = torch.Generator().manual_seed(seed)
    kpts0 = torch.rand(batch, m0, 2, generator=g) * 100
    kpts1 = torch.rand(batch, m1, 2, generator=g) * 100
    matches0 = torch.randint(0, m1, (batch, m0), generator=g)
    matches0[torch.rand(batch, m0, generator=g) < 0.4] = -1
    matches0[2] = -1  # a pair without matches
    scores = torch.where(matches0 >= 0, torch.rand(batch, m0, generator=g) + 0.1, 0.0)
    return g, kpts0, kpts1, matches0, scores


def test_filtered_lightglue_matches_round_trip():
    from depthguided_torch import filtered_lightglue_matches, matches_from_lightglue

    g, kpts0, kpts1, matches0, scores = _lightglue_case()
    pts = matches_from_lightglue(kpts0, kpts1, matches0)
    inliers = pts.mask & (torch.rand(pts.mask.shape, generator=g) < 0.6)
    back = filtered_lightglue_matches(matches0, inliers, scores)
    assert back.matches0.dtype == torch.int64 and back.matches0.shape == matches0.shape
    # kept matches unchanged, rejected ones -1 with score 0
    assert ((back.matches0 == matches0) | (back.matches0 == -1)).all()
    assert ((back.matches0 >= 0) == (back.scores > 0)).all()
    assert torch.equal(back.scores[back.matches0 >= 0], scores[back.matches0 >= 0])
    assert int((back.matches0 >= 0).sum()) == int(inliers.sum())
    # converting the filtered matches0 again gives exactly the kept rows, pair by pair
    again = matches_from_lightglue(kpts0, kpts1, back.matches0)
    for b in range(3):
        assert torch.equal(again.kpts0[b][again.mask[b]], pts.kpts0[b][inliers[b]])
        assert torch.equal(again.kpts1[b][again.mask[b]], pts.kpts1[b][inliers[b]])
    # no scores: 1 for kept matches; wider inliers (padding columns) are ignored
    wide = torch.cat([inliers, torch.ones(3, 5, dtype=torch.bool)], 1)
    plain = filtered_lightglue_matches(matches0, wide)
    assert torch.equal(plain.matches0, back.matches0) and set(plain.scores.unique().tolist()) <= {0.0, 1.0}


def test_filtered_kornia_matches_round_trip():
    from depthguided_torch import filtered_kornia_matches, matches_from_kornia

    g = torch.Generator().manual_seed(3)
    kpts0, kpts1 = torch.rand(2, 25, 2, generator=g) * 50, torch.rand(2, 20, 2, generator=g) * 50
    idxs = torch.stack([torch.randint(0, 25, (60,), generator=g), torch.randint(0, 20, (60,), generator=g)], 1)
    idxs[5] = idxs[4]  # a duplicated row
    batch_indexes = torch.randint(0, 2, (60,), generator=g)
    batch_indexes[5] = batch_indexes[4]
    pts = matches_from_kornia(kpts0, kpts1, idxs, batch_indexes)
    inliers = pts.mask & (torch.rand(pts.mask.shape, generator=g) < 0.5)
    back = filtered_kornia_matches(idxs, inliers, batch_indexes)
    assert back.keep.shape == (60,) and int(back.keep.sum()) == int(inliers.sum())
    assert torch.equal(back.idxs, idxs[back.keep]) and torch.equal(back.batch_indexes, batch_indexes[back.keep])
    again = matches_from_kornia(kpts0, kpts1, back.idxs, back.batch_indexes)
    for b in range(2):
        assert torch.equal(again.kpts0[b][again.mask[b]], pts.kpts0[b][inliers[b]])
        assert torch.equal(again.kpts1[b][again.mask[b]], pts.kpts1[b][inliers[b]])
    # (K, 3) rows of match_smnn_batched give the same verdict
    rows3 = torch.cat([batch_indexes[:, None], idxs], 1)
    back3 = filtered_kornia_matches(rows3, inliers)
    assert torch.equal(back3.keep, back.keep) and back3.batch_indexes is None and torch.equal(back3.idxs, rows3[back.keep])


def test_round_trip_through_the_filter():
    """LightGlue-style matches of a two-plane scene with outliers: the filter's verdict in matches0 form."""
    from depthguided_torch import (
        depth_guided_filter,
        filtered_lightglue_matches,
        matches_from_lightglue,
    )

    g = torch.Generator().manual_seed(0)
    n_true, n_false = 300, 100
    kpts0 = torch.rand(1, n_true + n_false, 2, generator=g) * torch.tensor([600.0, 400.0])
    kpts1 = kpts0 + torch.tensor([12.0, -3.0])
    kpts1[0, n_true:] = torch.rand(n_false, 2, generator=g) * torch.tensor([600.0, 400.0])
    perm = torch.randperm(n_true + n_false, generator=g)
    matches0 = torch.full((1, 500), -1, dtype=torch.long)
    keys1 = torch.zeros(1, n_true + n_false, 2)
    keys1[0, perm] = kpts1[0]
    matches0[0, : n_true + n_false] = perm
    pts = matches_from_lightglue(torch.cat([kpts0, torch.zeros(1, 100, 2)], 1), keys1, matches0)
    out = depth_guided_filter(pts.kpts0, pts.kpts1, mask=pts.mask, local=False, seed=0)
    back = filtered_lightglue_matches(matches0, out.inliers)
    kept = back.matches0[0] >= 0
    assert kept[:n_true].float().mean() > 0.95 and kept[n_true:].float().mean() < 0.05
    assert not kept[n_true + n_false:].any()


@pytest.mark.parametrize("call, message", [
    (lambda f, m: f(m, torch.ones(3, 40)), "inliers must be a .* bool"),
    (lambda f, m: f(m, torch.ones(2, 40, dtype=torch.bool)), r"inliers must be a \(B, N\) = \(3, N\)"),
    (lambda f, m: f(m, torch.ones(3, 2, dtype=torch.bool)), "at least"),
    (lambda f, m: f(m.float(), torch.ones(3, 40, dtype=torch.bool)), "matches0"),
    (lambda f, m: f(m, torch.ones(3, 40, dtype=torch.bool), torch.ones(3, 7)), "scores must be"),
])
def test_filtered_lightglue_matches_bad_input(call, message):
    from depthguided_torch import InvalidInputError, filtered_lightglue_matches

    _, _, _, matches0, _ = _lightglue_case()
    with pytest.raises(InvalidInputError, match=message):
        call(filtered_lightglue_matches, matches0)
