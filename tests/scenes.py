"""Small analytic 3D scenes: a background plane and a foreground patch seen by two cameras, points in a volume, and UAV pairs over a ground plane."""

import numpy as np
import torch

W, H = 640, 480
F = 500.0
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])
Z_BACK, Z_FRONT = 20.0, 8.0
FRONT_BOX = (360.0, 80.0, 620.0, 400.0)  # x0, y0, x1, y1 of the foreground patch in image 0


def _rot_y(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


R1 = _rot_y(3.0)
T1 = np.array([-1.5, 0.1, 0.0])  # camera 1: x1 = R1 X + T1 (X in camera-0 frame)


def _in_front_box(u, v):
    x0, y0, x1, y1 = FRONT_BOX
    return (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)


def _project1(X):
    x = X @ R1.T + T1
    uv = x @ K.T
    return uv[:, :2] / uv[:, 2:], x[:, 2]


def _backproject0(uv, z):
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T
    return rays * z[:, None]


def depth_maps():
    """Exact depth maps (H, W) of both images (z along each camera's optical axis)."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    uv = np.c_[u.ravel(), v.ravel()]
    front = _in_front_box(uv[:, 0], uv[:, 1])
    d0 = np.where(front, Z_FRONT, Z_BACK).reshape(H, W)
    # image 1: intersect each ray with both planes (camera-0 frame z = const), nearest visible wins
    Rt = R1.T
    c1 = -Rt @ T1  # camera-1 centre in camera-0 frame
    rays = (np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T) @ Rt.T  # directions in camera-0 frame
    d1 = np.empty(len(uv))
    s_front = (Z_FRONT - c1[2]) / rays[:, 2]
    Xf = c1 + rays * s_front[:, None]
    uvf = Xf @ K.T
    hit_front = _in_front_box(uvf[:, 0] / uvf[:, 2], uvf[:, 1] / uvf[:, 2])
    s_back = (Z_BACK - c1[2]) / rays[:, 2]
    Xb = c1 + rays * s_back[:, None]
    X = np.where(hit_front[:, None], Xf, Xb)
    d1 = (X @ R1.T + T1)[:, 2]
    return d0.astype(np.float32), d1.reshape(H, W).astype(np.float32)


def two_plane_scene(n_inliers=1400, front_fraction=0.3, outlier_fraction=0.3, noise=0.5, seed=0):
    """Matches on two planes plus uniform outliers.

    Returns a dict of float32 tensors ``kpts0, kpts1 (N, 2)``, ``truth (N,)`` bool,
    ``plane (N,)`` (0 background, 1 foreground, -1 outlier) and depth maps ``depth0, depth1``.
    """
    rng = np.random.default_rng(seed)
    n_front = int(round(n_inliers * front_fraction))
    n_back = n_inliers - n_front
    x0, y0, x1, y1 = FRONT_BOX
    uv_f = np.c_[rng.uniform(x0, x1, n_front), rng.uniform(y0, y1, n_front)]
    uv_b = []
    while sum(len(b) for b in uv_b) < n_back:
        cand = np.c_[rng.uniform(0, W - 1, 4 * n_back), rng.uniform(0, H - 1, 4 * n_back)]
        cand = cand[~_in_front_box(cand[:, 0], cand[:, 1])]
        uv1, _ = _project1(_backproject0(cand, np.full(len(cand), Z_BACK)))
        # visible in image 1: on the image (occlusion by the foreground patch is checked below)
        inside = (uv1[:, 0] >= 0) & (uv1[:, 0] <= W - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] <= H - 1)
        uv_b.append(cand[inside])
    uv_b = np.concatenate(uv_b)[:n_back]
    d0, d1 = depth_maps()
    uv0 = np.r_[uv_b, uv_f]
    z0 = np.r_[np.full(n_back, Z_BACK), np.full(n_front, Z_FRONT)]
    uv1, _ = _project1(_backproject0(uv0, z0))
    # drop background points occluded in image 1 (their depth there is the foreground's)
    iu = np.clip(np.round(uv1[:, 0]).astype(int), 0, W - 1)
    iv = np.clip(np.round(uv1[:, 1]).astype(int), 0, H - 1)
    _, z1 = _project1(_backproject0(uv0, z0))
    visible = (np.abs(d1[iv, iu] - z1) < 0.5) & (uv1[:, 0] >= 0) & (uv1[:, 0] <= W - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] <= H - 1)
    plane = np.r_[np.zeros(n_back), np.ones(n_front)][visible]
    uv0, uv1 = uv0[visible], uv1[visible] + noise * rng.standard_normal((visible.sum(), 2))
    uv1 = np.clip(uv1, [0, 0], [W - 1, H - 1])
    n_in = len(uv0)
    n_out = int(round(n_in * outlier_fraction / (1 - outlier_fraction)))
    out0 = np.c_[rng.uniform(0, W - 1, n_out), rng.uniform(0, H - 1, n_out)]
    out1 = np.c_[rng.uniform(0, W - 1, n_out), rng.uniform(0, H - 1, n_out)]
    k0, k1 = np.r_[uv0, out0], np.r_[uv1, out1]
    plane = np.r_[plane, -np.ones(n_out)]
    perm = rng.permutation(len(k0))
    as_t = lambda a, dt=torch.float32: torch.from_numpy(np.ascontiguousarray(a)).to(dt)
    return {
        "kpts0": as_t(k0[perm]),
        "kpts1": as_t(k1[perm]),
        "truth": as_t(plane[perm] >= 0, torch.bool),
        "plane": as_t(plane[perm], torch.long),
        "depth0": as_t(d0),
        "depth1": as_t(d1),
    }


def scattered_depth_scene(n_inliers=500, n_outliers=25, depth_noise=0.3, seed=0):
    """Points at random depths (8 to 16) in one 300 px patch plus 3 isolated true matches far from
    it, seen by a camera translated by (0.5, 0.05, 0.1); outliers slide 60 to 120 px along their
    epipolar lines, so they pass an epipolar check.

    Returns a dict of float32 tensors: kpts0, kpts1 ``(N, 2)``; depth (exact, per match),
    noisy0, noisy1 (depth times ``exp(depth_noise * n)``, drawn per image); truth ``(N,)`` bool
    (outliers first, the isolated matches last).
    """
    g = torch.Generator().manual_seed(seed)
    f64 = dict(generator=g, dtype=torch.float64)
    uv = torch.cat([torch.rand(n_inliers, 2, **f64) * 300 + 100, torch.tensor([[700.0, 520], [730, 90], [640, 560]], dtype=torch.float64)])
    z = torch.cat([8 + 8 * torch.rand(n_inliers, **f64), torch.tensor([9.0, 10, 11], dtype=torch.float64)])
    Kt = torch.tensor([[F, 0, 400], [0, F, 300], [0, 0, 1]], dtype=torch.float64)
    X = torch.cat([uv, torch.ones(len(uv), 1, dtype=torch.float64)], 1) @ torch.linalg.inv(Kt).T * z[:, None]
    p = (X + torch.tensor([0.5, 0.05, 0.1], dtype=torch.float64)) @ Kt.T
    uv1 = p[:, :2] / p[:, 2:]
    kpts0 = uv + 0.3 * torch.randn(uv.shape, **f64)
    kpts1 = uv1 + 0.3 * torch.randn(uv.shape, **f64)
    along = (uv1 - uv)[:n_outliers]
    along = along / along.norm(dim=1, keepdim=True)
    sign = torch.where(torch.rand(n_outliers, 1, **f64) < 0.5, -1.0, 1.0)
    kpts1[:n_outliers] += along * (60 + 60 * torch.rand(n_outliers, 1, **f64)) * sign
    truth = torch.arange(len(uv)) >= n_outliers
    noisy = lambda: (z * torch.exp(depth_noise * torch.randn(len(z), **f64))).float()
    return {"kpts0": kpts0.float(), "kpts1": kpts1.float(), "depth": z.float(), "noisy0": noisy(), "noisy1": noisy(), "truth": truth}


def volume_scene(n_points=1500, outlier_fraction=0.3, noise=0.7, seed=0):
    """Points scattered in a volume (depth 6 to 14, as pycolmap's synthetic scenes, foliage or
    clutter): neighbouring matches do not share one local motion. Camera 1 as in
    :func:`two_plane_scene`; outliers are uniform in image 1; keypoint noise ``noise`` px per axis.

    Returns a dict of float32 tensors: kpts0, kpts1 ``(N, 2)``; depth (exact, per match, image 0),
    depth1 (image 1); truth ``(N,)`` bool.
    """
    rng = np.random.default_rng(seed)
    uv = rng.uniform([20, 20], [W - 20, H - 20], size=(4 * n_points, 2))
    z = rng.uniform(6.0, 14.0, size=len(uv))
    X = _backproject0(uv, z)
    uv1, z1 = _project1(X)
    inside = (uv1[:, 0] > 0) & (uv1[:, 0] < W - 1) & (uv1[:, 1] > 0) & (uv1[:, 1] < H - 1)
    uv, uv1, z, z1 = uv[inside][:n_points], uv1[inside][:n_points], z[inside][:n_points], z1[inside][:n_points]
    n_out = int(round(outlier_fraction * len(uv)))
    truth = np.arange(len(uv)) >= n_out
    uv1 = uv1.copy()
    uv1[:n_out] = rng.uniform([0, 0], [W - 1, H - 1], size=(n_out, 2))
    k0 = uv + noise * rng.standard_normal(uv.shape)
    k1 = uv1 + noise * rng.standard_normal(uv.shape)
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)
    return {"kpts0": t(k0), "kpts1": t(k1), "depth": t(z), "depth1": t(z1), "truth": torch.as_tensor(truth)}


def deep_volume_scene(n=2000, outlier_fraction=0.3, noise=0.5, seed=0, size=(4000, 3000)):
    """Points scattered through a deep volume (depth 10 to 40: a neighbourhood spans depths in a
    ratio of up to 4, as trees, poles and clutter under a UAV do), a sideways baseline of 2 with 3
    degrees of yaw, uniform outliers in image 1, ``noise`` px per axis. The plane-plus-parallax
    local model is exact in inverse depth there and clearly wrong in depth.

    Returns a dict of float32 tensors: kpts0, kpts1 ``(N, 2)``, depth0, depth1 (exact ``Z`` per
    match; the outliers get a random depth in image 1), truth ``(N,)`` bool.
    """
    rng = np.random.default_rng(seed)
    Wd, Hd = size
    f = 0.9 * Wd
    K = np.array([[f, 0, Wd / 2], [0, f, Hd / 2], [0, 0, 1.0]])
    a = np.deg2rad(3.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([-2.0, 0.0, 0.2])
    m = 4 * n
    u, v = rng.uniform(0, Wd, m), rng.uniform(0, Hd, m)
    z = rng.uniform(10.0, 40.0, m)
    X = (np.linalg.inv(K) @ np.stack([u, v, np.ones(m)])) * z
    X1 = R @ X + t[:, None]
    p1 = K @ X1
    u1, v1 = p1[0] / p1[2], p1[1] / p1[2]
    ok = np.flatnonzero((X1[2] > 0.1) & (u1 >= 0) & (u1 < Wd) & (v1 >= 0) & (v1 < Hd))[:n]
    n = len(ok)
    n_true = int(round(n * (1 - outlier_fraction)))
    k0 = np.stack([u[ok], v[ok]], 1) + rng.normal(0, noise, (n, 2))
    k1 = np.stack([u1[ok], v1[ok]], 1) + rng.normal(0, noise, (n, 2))
    k1[n_true:] = np.stack([rng.uniform(0, Wd, n - n_true), rng.uniform(0, Hd, n - n_true)], 1)
    d0, d1 = z[ok].copy(), X1[2, ok].copy()
    d1[n_true:] = rng.uniform(10.0, 40.0, n - n_true)
    t_ = lambda arr: torch.as_tensor(arr, dtype=torch.float32)
    return {"kpts0": t_(k0), "kpts1": t_(k1), "depth0": t_(d0), "depth1": t_(d1), "truth": torch.as_tensor(np.arange(n) < n_true)}


def aerial_pair(seed=0, n=600, size=(1600, 1200), outliers=0.4, noise=1.0):
    """A calibrated UAV pair over a ground plane with box buildings (nadir to 25 degrees of tilt,
    a baseline of 15-35 % of the altitude): ``kpts0, kpts1 (M, 2)`` float64 (pixel centres),
    ``truth (M,)`` and the intrinsics ``K (3, 3)`` of both cameras; uniform outliers in image 1.
    The ground plane holds most matches, so a fundamental matrix fitted on them is nearly
    degenerate, as over real surveys."""
    rng = np.random.default_rng(seed)
    W, H = size
    f = rng.uniform(1.0, 1.4) * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    altitude = rng.uniform(80, 150)
    X = np.stack([rng.uniform(-100, 100, 6 * n), rng.uniform(-75, 75, 6 * n), np.zeros(6 * n)], 1)
    for _ in range(rng.integers(3, 9)):  # buildings: their roofs
        cx, cy = rng.uniform(-70, 70, 2)
        w, d = rng.uniform(8, 30, 2)
        X[(abs(X[:, 0] - cx) < w / 2) & (abs(X[:, 1] - cy) < d / 2), 2] = rng.uniform(5, 35)
    tilt = np.deg2rad(rng.uniform(0, 25))

    def rot(axis, a):
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        R = np.eye(3)
        R[i, i] = R[j, j] = np.cos(a)
        R[i, j], R[j, i] = -np.sin(a), np.sin(a)
        return R

    def view(centre, yaw):
        R = rot(0, np.pi) @ rot(0, tilt) @ rot(2, yaw)  # looking down
        Xc = (X - centre) @ R.T
        uvw = Xc @ K.T
        return uvw[:, :2] / uvw[:, 2:], Xc[:, 2]

    baseline, heading = rng.uniform(0.15, 0.35) * altitude, rng.uniform(0, 2 * np.pi)
    u0, z0 = view(np.array([0.0, 0.0, altitude]), 0.0)
    u1, z1 = view(np.array([baseline * np.cos(heading), baseline * np.sin(heading), altitude]), np.deg2rad(rng.uniform(-15, 15)))
    inside = lambda u: (u[:, 0] >= 0) & (u[:, 0] < W) & (u[:, 1] >= 0) & (u[:, 1] < H)
    seen = rng.permutation(np.flatnonzero((z0 > 1) & (z1 > 1) & inside(u0) & inside(u1)))[:n]
    m = len(seen)
    true_count = round(m * (1 - outliers))
    kpts0 = u0[seen] + rng.normal(0, noise, (m, 2))
    kpts1 = u1[seen] + rng.normal(0, noise, (m, 2))
    kpts1[true_count:] = rng.uniform([0, 0], [W, H], (m - true_count, 2))
    return kpts0, kpts1, np.arange(m) < true_count, K
