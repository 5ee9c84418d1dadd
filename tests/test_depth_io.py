"""load_depth / save_depth: every format round-trips, invalid pixels become NaN, bad files are clear."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.depth.files import DepthFileError, DepthFileNotFoundError, load_depth, save_depth

FLOAT_FORMATS = [".npy", ".npz", ".pfm", ".tif", ".tiff", ".h5"]


def sample_depth(h=7, w=11, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.5, 80.0, size=(h, w)).astype(np.float32)
    d[0, 0] = np.nan  # invalid
    d[1, 2] = 0.0  # invalid
    d[3, 4] = -2.0  # invalid
    d[5, 6] = np.inf  # invalid
    return d


def expected(d):
    e = d.copy()
    e[~np.isfinite(e) | (e <= 0)] = np.nan
    return torch.from_numpy(e)


@pytest.mark.parametrize("ext", FLOAT_FORMATS)
def test_float_round_trip(tmp_path, ext):
    d = sample_depth()
    path = save_depth(tmp_path / f"d{ext}", torch.from_numpy(d))
    assert path.exists()
    out = load_depth(path)
    assert out.shape == (7, 11) and out.dtype == torch.float32 and out.device.type == "cpu"
    torch.testing.assert_close(out, expected(d), equal_nan=True, atol=0, rtol=0)


def test_png_16bit_scaling_and_zero_invalid(tmp_path):
    from PIL import Image

    raw = np.array([[0, 256, 512], [2560, 65535, 1]], dtype=np.uint16)
    Image.fromarray(raw).save(tmp_path / "kitti.png")
    out = load_depth(tmp_path / "kitti.png")  # default scale 1/256 (KITTI)
    exp = torch.tensor([[float("nan"), 1.0, 2.0], [10.0, 65535 / 256, 1 / 256]])
    torch.testing.assert_close(out, exp, equal_nan=True)
    mm = load_depth(tmp_path / "kitti.png", scale=1e-3)  # millimetres -> metres
    torch.testing.assert_close(mm, torch.from_numpy(raw.astype(np.float32)) * 1e-3 * torch.where(
        torch.from_numpy(raw) == 0, float("nan"), 1.0), equal_nan=True)

    # save -> load round trip, to within the 1/256 quantisation; NaN / <= 0 stored as 0
    d = sample_depth()  # finite values in [0.5, 80], below the 255.996 limit
    save_depth(tmp_path / "d.png", d)
    stored = np.array(Image.open(tmp_path / "d.png"))
    assert stored.dtype == np.uint16 and stored[0, 0] == 0 and stored[1, 2] == 0 and stored[5, 6] == 0
    back = load_depth(tmp_path / "d.png")
    exp = expected(d)
    assert torch.equal(torch.isnan(back), torch.isnan(exp))
    ok = ~torch.isnan(exp)
    assert (back[ok] - exp[ok]).abs().max() <= 0.5 / 256 + 1e-6
    # a custom scale round-trips too, and depth beyond 65535 * scale is refused
    save_depth(tmp_path / "fine.png", d, scale=1 / 500)
    assert (load_depth(tmp_path / "fine.png", scale=1 / 500)[ok] - exp[ok]).abs().max() <= 0.5 / 500 + 1e-5
    with pytest.raises(InvalidInputError, match="16-bit PNG"):
        save_depth(tmp_path / "big.png", np.full((2, 2), 300.0, np.float32))


def test_png_rejects_8bit_and_colour(tmp_path):
    from PIL import Image

    Image.fromarray(np.full((4, 5), 7, np.uint8)).save(tmp_path / "vis.png")
    with pytest.raises(DepthFileError, match="16-bit") as info:
        load_depth(tmp_path / "vis.png")
    assert "vis.png" in str(info.value)
    Image.fromarray(np.zeros((4, 5, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(DepthFileError, match="RGB"):
        load_depth(tmp_path / "rgb.png")


def _pfm(header: bytes, rows_bottom_to_top: np.ndarray, dtype: str) -> bytes:
    return header + np.ascontiguousarray(rows_bottom_to_top.astype(dtype)).tobytes()


def test_pfm_byte_orders_and_row_order(tmp_path):
    top_down = np.arange(12, dtype=np.float32).reshape(3, 4) + 1.0  # row 0 is the image's top row
    stored = top_down[::-1]  # PFM stores the bottom row first
    (tmp_path / "le.pfm").write_bytes(_pfm(b"Pf\n4 3\n-1.0\n", stored, "<f4"))
    (tmp_path / "be.pfm").write_bytes(_pfm(b"Pf\n4 3\n1.0\n", stored, ">f4"))
    (tmp_path / "be_scaled.pfm").write_bytes(_pfm(b"Pf 4 3 2.5\n", stored, ">f4"))  # one-line header
    for name in ("le.pfm", "be.pfm", "be_scaled.pfm"):
        torch.testing.assert_close(load_depth(tmp_path / name), torch.from_numpy(top_down))
    # inf (Middlebury's invalid marker) -> NaN; save_depth writes inf for NaN
    with_inf = top_down.copy()
    with_inf[0, 1] = np.inf
    (tmp_path / "inf.pfm").write_bytes(_pfm(b"Pf\n4 3\n-1.0\n", with_inf[::-1], "<f4"))
    assert torch.isnan(load_depth(tmp_path / "inf.pfm")[0, 1])
    save_depth(tmp_path / "nan.pfm", np.where(with_inf == np.inf, np.nan, with_inf))
    assert np.isinf(np.frombuffer((tmp_path / "nan.pfm").read_bytes()[-48:], "<f4")).sum() == 1


def test_pfm_errors(tmp_path):
    (tmp_path / "colour.pfm").write_bytes(_pfm(b"PF\n2 2\n-1.0\n", np.ones((2, 2, 3)), "<f4"))
    with pytest.raises(DepthFileError, match=r"shape \(2, 2, 3\)"):
        load_depth(tmp_path / "colour.pfm")
    (tmp_path / "short.pfm").write_bytes(_pfm(b"Pf\n4 3\n-1.0\n", np.ones((2, 4)), "<f4"))
    with pytest.raises(DepthFileError, match="truncated"):
        load_depth(tmp_path / "short.pfm")
    (tmp_path / "junk.pfm").write_bytes(b"P6\n4 3\n255\n" + bytes(36))
    with pytest.raises(DepthFileError, match="not a PFM"):
        load_depth(tmp_path / "junk.pfm")


def test_npz_key_selection(tmp_path):
    a, b = np.full((3, 3), 1.0), np.full((3, 3), 2.0)
    np.savez(tmp_path / "disp.npz", mask=a, disparity=b)
    assert load_depth(tmp_path / "disp.npz")[0, 0] == 2.0  # 'disparity' before the first array
    np.savez(tmp_path / "both.npz", disparity=b, depth=a)
    assert load_depth(tmp_path / "both.npz")[0, 0] == 1.0  # 'depth' first
    np.savez(tmp_path / "anon.npz", b, a)
    assert load_depth(tmp_path / "anon.npz")[0, 0] == 2.0  # first array
    assert load_depth(tmp_path / "anon.npz", key="arr_1")[0, 0] == 1.0
    with pytest.raises(DepthFileError, match="no array 'zzz'"):
        load_depth(tmp_path / "anon.npz", key="zzz")
    save_depth(tmp_path / "custom.npz", a, key="pred")
    assert list(np.load(tmp_path / "custom.npz").files) == ["pred"]


def test_h5_dataset_selection(tmp_path):
    import h5py

    with h5py.File(tmp_path / "nested.h5", "w") as f:
        f.create_dataset("group/inner", data=np.full((2, 3), 4.0))
    assert load_depth(tmp_path / "nested.h5")[1, 2] == 4.0  # the only dataset
    with h5py.File(tmp_path / "many.h5", "w") as f:
        f.create_dataset("a", data=np.ones((2, 2)))
        f.create_dataset("b", data=np.ones((2, 2)))
    with pytest.raises(DepthFileError, match="key="):
        load_depth(tmp_path / "many.h5")
    assert load_depth(tmp_path / "many.h5", key="b").shape == (2, 2)
    with h5py.File(tmp_path / "named.h5", "w") as f:
        f.create_dataset("depth", data=np.full((2, 2), 3.0))
        f.create_dataset("rgb", data=np.ones((2, 2, 3)))
    assert load_depth(tmp_path / "named.h5")[0, 0] == 3.0


def test_squeeze_and_shape_errors(tmp_path):
    np.save(tmp_path / "chw.npy", np.ones((1, 4, 5), np.float32))
    np.save(tmp_path / "hwc.npy", np.ones((4, 5, 1), np.float64))
    assert load_depth(tmp_path / "chw.npy").shape == (4, 5)
    out = load_depth(tmp_path / "hwc.npy")
    assert out.shape == (4, 5) and out.dtype == torch.float32
    np.save(tmp_path / "two.npy", np.ones((2, 4, 5), np.float32))
    with pytest.raises(DepthFileError, match=r"two\.npy.*\(2, 4, 5\)"):
        load_depth(tmp_path / "two.npy")
    np.save(tmp_path / "vec.npy", np.ones(5))
    with pytest.raises(DepthFileError, match=r"\(5,\)"):
        load_depth(tmp_path / "vec.npy")
    np.save(tmp_path / "bool.npy", np.ones((2, 2), bool))
    with pytest.raises(DepthFileError, match="dtype bool"):
        load_depth(tmp_path / "bool.npy")
    import tifffile

    tifffile.imwrite(tmp_path / "stack.tif", np.ones((3, 4, 5), np.float32), photometric="minisblack")
    with pytest.raises(DepthFileError, match=r"\(3, 4, 5\)"):
        load_depth(tmp_path / "stack.tif")
    with pytest.raises(InvalidInputError, match="depth"):
        save_depth(tmp_path / "x.npy", np.ones((2, 3, 4)))
    with pytest.raises(InvalidInputError, match="depth"):
        save_depth(tmp_path / "x.npy", [[1.0]])


def test_integer_tiff_uses_scale(tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "mm.tif", np.array([[0, 1000], [2500, 7]], np.uint16))
    out = load_depth(tmp_path / "mm.tif", scale=1e-3)
    torch.testing.assert_close(out, torch.tensor([[float("nan"), 1.0], [2.5, 0.007]]), equal_nan=True)


def test_missing_corrupt_and_unknown_files(tmp_path):
    with pytest.raises(DepthFileNotFoundError, match="nope.npy") as info:
        load_depth(tmp_path / "nope.npy")
    assert isinstance(info.value, FileNotFoundError)
    with pytest.raises(InvalidInputError, match=r"unsupported extension '\.jpg'"):
        load_depth(tmp_path / "photo.jpg")
    for name in ("bad.npy", "bad.npz", "bad.png", "bad.tif", "bad.h5"):
        (tmp_path / name).write_bytes(b"definitely not a depth map" * 4)
        with pytest.raises(DepthFileError, match=name.replace(".", r"\.")):
            load_depth(tmp_path / name)
    (tmp_path / "empty.npy").write_bytes(b"")
    with pytest.raises(DepthFileError, match="empty"):
        load_depth(tmp_path / "empty.npy")
    np.save(tmp_path / "ok.npy", np.ones((50, 50), np.float32))
    (tmp_path / "cut.npy").write_bytes((tmp_path / "ok.npy").read_bytes()[:500])
    with pytest.raises(DepthFileError, match="cut.npy"):
        load_depth(tmp_path / "cut.npy")
    with pytest.raises(InvalidInputError, match="scale"):
        load_depth(tmp_path / "ok.npy", scale=0)
    with pytest.raises(InvalidInputError, match="key"):
        load_depth(tmp_path / "ok.npy", key="depth")
    with pytest.raises(TypeError):
        load_depth(tmp_path / "ok.npy", flip=True)  # unknown options are errors


def test_missing_optional_dependency_names_the_extra(tmp_path, monkeypatch):
    (tmp_path / "d.png").write_bytes(b"\x89PNG")
    monkeypatch.setitem(sys.modules, "PIL", None)
    monkeypatch.setitem(sys.modules, "PIL.Image", None)
    with pytest.raises(ImportError, match=r"depthguided_torch\[io\]"):
        load_depth(tmp_path / "d.png")
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(ImportError, match=r"depthguided_torch\[io\]"):
        save_depth(tmp_path / "d.h5", np.ones((2, 2)))
