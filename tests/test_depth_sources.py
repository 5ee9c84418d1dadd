"""Depth sources: tiny random-weight networks exported to ONNX in each family's convention.

Every reference below is computed by hand (resize + normalise + the torch network + resize back)
rather than with the library's helpers, so the tests check the preprocessing, not only its
self-consistency.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.depth import onnx_models, processing
from depthguided_torch.depth.errors import DepthModelError, DepthModelNotFoundError
from depthguided_torch.depth.onnx_models import detect_depth_family
from depthguided_torch.depth.sources import OnnxDepth, TorchDepth, build_depth_estimator

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
TOL = dict(atol=1e-4, rtol=1e-4)


# -- tiny networks ---------------------------------------------------------------------------


class TinyDA(nn.Module):
    """ViT/14-like: a 14x14 stride-14 patch conv, a mixing conv, upsampling back by 14."""

    def __init__(self, channel_axis: bool = False):
        super().__init__()
        self.channel_axis = channel_axis
        self.patch = nn.Conv2d(3, 8, 14, 14)
        self.mix = nn.Conv2d(8, 8, 3, padding=1)
        self.head = nn.Conv2d(8, 1, 1)

    def forward(self, x):
        f = F.relu(self.mix(F.gelu(self.patch(x))))
        d = F.interpolate(self.head(f), scale_factor=14.0, mode="bilinear", align_corners=False)
        d = F.softplus(d)
        return d if self.channel_axis else d[:, 0]


class TinyMidas(nn.Module):
    """MiDaS v2.1 ONNX-like: ImageNet normalisation *inside* the graph, output (B, H, W)."""

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", MEAN.clone())
        self.register_buffer("std", STD.clone())
        self.enc = nn.Conv2d(3, 6, 4, 4)
        self.head = nn.Conv2d(6, 1, 3, padding=1)

    def forward(self, x):
        x = (x - self.mean) / self.std
        d = self.head(torch.tanh(self.enc(x)))
        return F.interpolate(d, scale_factor=4.0, mode="bilinear", align_corners=False)[:, 0]


class TinyDepthPro(nn.Module):
    """Depth Pro-like: (canonical inverse depth (B, 1, H, W), fov in degrees (B, 1))."""

    def __init__(self):
        super().__init__()
        self.enc = nn.Conv2d(3, 4, 16, 16)
        self.head = nn.Conv2d(4, 1, 1)
        self.fov = nn.Linear(4, 1)

    def forward(self, x):
        f = torch.tanh(self.enc(x))
        can = F.softplus(F.interpolate(self.head(f), scale_factor=16.0, mode="bilinear", align_corners=False)) + 0.1
        fov = 40.0 + 30.0 * torch.sigmoid(self.fov(f.mean(dim=(2, 3))))
        return can, fov


class TinyPlain(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 1, 3, padding=1)

    def forward(self, x):
        return self.conv(x)


def export(module, path, *, size, input_name, output_names, dynamic_batch=False, dynamic_hw=False):
    torch.manual_seed(0)
    module.eval()
    axes = {}
    if dynamic_batch or dynamic_hw:
        ax = {}
        if dynamic_batch:
            ax[0] = "batch"
        if dynamic_hw:
            ax.update({2: "height", 3: "width"})
        axes = {input_name: ax}
    x = torch.rand(1, 3, *size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (x,), str(path), input_names=[input_name], output_names=list(output_names),
                          dynamic_axes=axes or None, opset_version=17, dynamo=False)
    return path


def make_net(cls, *args):
    torch.manual_seed(1)
    return cls(*args).eval()


def images(b=2, h=45, w=61, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g)


class CountingSession:
    """Wraps an onnxruntime session and counts run() calls and their batch sizes."""

    def __init__(self, session):
        self.session, self.calls = session, []

    def run(self, names, feeds):
        self.calls.append(next(iter(feeds.values())).shape[0])
        return self.session.run(names, feeds)


def check_batch_equals_singles(est, imgs, atol=1e-5):
    batch = est(imgs)
    singles = torch.cat([est(im[None]) for im in imgs])
    torch.testing.assert_close(batch, singles, atol=atol, rtol=1e-5)
    return batch


# -- Depth Anything v2 -----------------------------------------------------------------------


def test_depth_anything_v2_static_image_518(tmp_path):
    """fabio-sim style: input 'image' [1, 3, 518, 518], output 'depth' [1, 518, 518]."""
    net = make_net(TinyDA)
    path = export(net, tmp_path / "da.onnx", size=(518, 518), input_name="image", output_names=["depth"])
    est = OnnxDepth(path)
    assert est.family == "depth-anything-v2" and est.output_kind == "inverse"
    assert est.fixed_size == (518, 518) and est.fixed_batch == 1
    imgs = images()
    est._session = CountingSession(est._session)
    out = est(imgs)
    assert est._session.calls == [1, 1]  # fixed batch 1: image by image
    assert out.shape == (2, 1, 45, 61) and out.dtype == torch.float32 and torch.isfinite(out).all()

    x = F.interpolate(imgs, size=(518, 518), mode="bicubic", align_corners=False)
    with torch.no_grad():
        ref = net((x - MEAN) / STD)[:, None]
    ref = F.interpolate(ref, size=(45, 61), mode="bilinear", align_corners=True)
    torch.testing.assert_close(out, ref, **TOL)
    check_batch_equals_singles(est, imgs)


def test_depth_anything_v2_dynamic_pixel_values(tmp_path):
    """HF onnx-community style: 'pixel_values' [B, 3, H, W] -> 'predicted_depth' [B, H, W]."""
    net = make_net(TinyDA)
    path = export(net, tmp_path / "model.onnx", size=(70, 98), input_name="pixel_values",
                  output_names=["predicted_depth"], dynamic_batch=True, dynamic_hw=True)
    est = OnnxDepth(path, family="auto")
    assert est.family == "depth-anything-v2" and est.fixed_size is None and est.fixed_batch is None
    # short side 518, multiples of 14: 45x61 -> 518 x round(702.2 / 14) * 14 = 518 x 700
    assert est.network_size(45, 61) == (518, 700)
    imgs = images()
    est._session = CountingSession(est._session)
    out = est(imgs)
    assert est._session.calls == [2]  # one session call for the batch
    assert out.shape == (2, 1, 45, 61) and torch.isfinite(out).all()

    x = F.interpolate(imgs, size=(518, 700), mode="bicubic", align_corners=False)
    with torch.no_grad():
        ref = net((x - MEAN) / STD)[:, None]
    ref = F.interpolate(ref, size=(45, 61), mode="bilinear", align_corners=True)
    torch.testing.assert_close(out, ref, **TOL)
    check_batch_equals_singles(est, imgs)

    # a custom size: int = short-side bound, tuple = exact
    small = OnnxDepth(path, input_size=140)
    assert small.network_size(45, 61) == (140, 196)
    assert OnnxDepth(path, input_size=(112, 154)).network_size(45, 61) == (112, 154)
    with pytest.raises(InvalidInputError, match="multiples of 14"):
        OnnxDepth(path, input_size=(100, 154))
    # unbatched (3, H, W) -> (1, H, W)
    single = small(imgs[0])
    assert single.shape == (1, 45, 61)


def test_depth_anything_v2_detected_from_patch_conv(tmp_path):
    """Dynamic 'image' graph with a channel axis: detected from the 14x14 stride-14 conv."""
    net = make_net(TinyDA, True)
    path = export(net, tmp_path / "vits.onnx", size=(140, 140), input_name="image",
                  output_names=["depth"], dynamic_batch=True, dynamic_hw=True)
    est = OnnxDepth(path, input_size=140)
    assert est.family == "depth-anything-v2" and "patch" in est.detection
    imgs = images(3, 40, 30, seed=3)
    out = check_batch_equals_singles(est, imgs)
    assert out.shape == (3, 1, 40, 30)
    size = est.network_size(40, 30)
    assert size == (182, 140)  # short side (width) 140; 40 * 140 / 30 = 186.7 -> 182
    x = F.interpolate(imgs, size=size, mode="bicubic", align_corners=False)
    with torch.no_grad():
        ref = F.interpolate(net((x - MEAN) / STD), size=(40, 30), mode="bilinear", align_corners=True)
    torch.testing.assert_close(out, ref, **TOL)


# -- MiDaS -----------------------------------------------------------------------------------


def test_midas_static_256_normalisation_inside(tmp_path):
    net = make_net(TinyMidas)
    path = export(net, tmp_path / "model-small.onnx", size=(256, 256), input_name="input", output_names=["output"])
    est = OnnxDepth(path)
    assert est.family == "midas" and est.output_kind == "inverse" and est.fixed_size == (256, 256)
    imgs = images(2, 50, 37, seed=1)
    out = check_batch_equals_singles(est, imgs)
    assert out.shape == (2, 1, 50, 37) and torch.isfinite(out).all()
    x = F.interpolate(imgs, size=(256, 256), mode="bicubic", align_corners=False)  # RGB in [0, 1]
    with torch.no_grad():
        ref = net(x)[:, None]
    ref = F.interpolate(ref, size=(50, 37), mode="bicubic", align_corners=False)
    torch.testing.assert_close(out, ref, **TOL)
    with pytest.raises(InvalidInputError, match="fixed input size 256x256"):
        OnnxDepth(path, input_size=384)


def test_midas_dynamic_detected_from_leading_normalisation(tmp_path):
    net = make_net(TinyMidas)
    path = export(net, tmp_path / "midas_dyn.onnx", size=(64, 64), input_name="x", output_names=["y"],
                  dynamic_batch=True, dynamic_hw=True)
    est = OnnxDepth(path, input_size=64)
    assert est.family == "midas" and "normalisation" in est.detection
    est._session = CountingSession(est._session)
    imgs = images(2, 33, 48, seed=2)
    out = est(imgs)
    assert est._session.calls == [2]
    x = F.interpolate(imgs, size=(64, 64), mode="bicubic", align_corners=False)
    with torch.no_grad():
        ref = F.interpolate(net(x)[:, None], size=(33, 48), mode="bicubic", align_corners=False)
    torch.testing.assert_close(out, ref, **TOL)


# -- Depth Pro -------------------------------------------------------------------------------


def _depth_pro_reference(net, imgs, focal_px=None):
    h, w = imgs.shape[-2:]
    x = F.interpolate(imgs, size=(1536, 1536), mode="bilinear", align_corners=False)
    with torch.no_grad():
        can, fov = net((x - 0.5) / 0.5)
    f = 0.5 * w / torch.tan(0.5 * torch.deg2rad(fov.reshape(-1))) if focal_px is None else torch.full((len(imgs),), focal_px)
    inverse = can * (w / f).view(-1, 1, 1, 1)
    inverse = F.interpolate(inverse, size=(h, w), mode="bilinear", align_corners=False)
    return 1.0 / inverse.clamp(1e-4, 1e4)


def test_depth_pro_two_outputs_metric_depth(tmp_path):
    net = make_net(TinyDepthPro)
    path = export(net, tmp_path / "depth_pro.onnx", size=(1536, 1536), input_name="pixel_values",
                  output_names=["canonical_inverse_depth", "fov_deg"])
    est = OnnxDepth(path)
    assert est.family == "depth-pro" and est.output_kind == "depth"
    imgs = images(2, 48, 64, seed=4)
    out = check_batch_equals_singles(est, imgs)
    assert out.shape == (2, 1, 48, 64) and torch.isfinite(out).all() and (out > 0).all()
    torch.testing.assert_close(out, _depth_pro_reference(net, imgs), **TOL)
    # a known focal length overrides the FOV head
    torch.testing.assert_close(est(imgs, focal_px=80.0), _depth_pro_reference(net, imgs, 80.0), **TOL)
    with pytest.raises(InvalidInputError, match="focal_px"):
        est(imgs, focal_px=-1.0)


# -- detection, factory, metadata ------------------------------------------------------------


def test_undetectable_family_asks_for_family(tmp_path):
    path = export(make_net(TinyPlain), tmp_path / "plain.onnx", size=(32, 32), input_name="input",
                  output_names=["out"], dynamic_batch=True, dynamic_hw=True)
    with pytest.raises(DepthModelError, match="pass family=") as info:
        OnnxDepth(path)
    assert "plain.onnx" in str(info.value) and "'input'" in str(info.value)
    with pytest.raises(DepthModelError, match="pass family="):
        detect_depth_family(path)
    est = OnnxDepth(path, family="midas", input_size=32)  # explicit family works
    assert est.family == "midas" and est.detection == "given by the caller"
    assert est(images(1, 20, 24)).shape == (1, 1, 20, 24)


def test_family_from_metadata_and_factory(tmp_path):
    path = export(make_net(TinyPlain), tmp_path / "plain.onnx", size=(32, 32), input_name="input",
                  output_names=["out"], dynamic_batch=True, dynamic_hw=True)
    model = onnx.load(str(path))
    entry = model.metadata_props.add()
    entry.key, entry.value = "depth_family", "depth-anything-v2"
    onnx.save(model, str(tmp_path / "tagged.onnx"))
    assert detect_depth_family(tmp_path / "tagged.onnx") == "depth-anything-v2"
    est = build_depth_estimator(tmp_path / "tagged.onnx", family="auto", device="cpu", input_size=28)
    assert isinstance(est, OnnxDepth) and est.family == "depth-anything-v2"
    with pytest.raises(InvalidInputError, match="PyTorch"):
        build_depth_estimator(tmp_path / "weights.pth")


# -- TorchDepth ------------------------------------------------------------------------------


def test_torch_depth_wraps_module():
    net = make_net(TinyPlain)
    est = TorchDepth(net, mean=(0.5, 0.4, 0.3), std=0.25, input_size=(32, 40), output="inverse")
    assert est.output_kind == "inverse"
    imgs = images(2, 21, 27)
    out = est(imgs)
    x = F.interpolate(imgs, size=(32, 40), mode="bicubic", align_corners=False)
    with torch.no_grad():
        ref = net((x - torch.tensor([0.5, 0.4, 0.3]).view(1, 3, 1, 1)) / 0.25)
    ref = F.interpolate(ref, size=(21, 27), mode="bilinear", align_corners=False)
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=1e-6)
    assert est(imgs[0]).shape == (1, 21, 27)

    # output="depth": values <= 0 are invalid -> NaN; no input_size = the image's own size
    dep = TorchDepth(net, output="depth")
    d = dep(imgs)
    with torch.no_grad():
        raw = net(imgs)
    assert d.shape == (2, 1, 21, 27)
    assert torch.equal(torch.isnan(d), raw <= 0)
    torch.testing.assert_close(d[raw > 0], raw[raw > 0])


def test_torch_depth_from_family_and_dict_outputs():
    net = make_net(TinyDA)
    est = TorchDepth.from_family(net, "depth-anything-v2", input_size=70)
    imgs = images(1, 30, 50)
    assert est.network_size(30, 50) == (70, 112)  # 50 * 70 / 30 = 116.7 -> 112
    x = F.interpolate(imgs, size=(70, 112), mode="bicubic", align_corners=False)
    with torch.no_grad():
        ref = F.interpolate(net((x - MEAN) / STD)[:, None], size=(30, 50), mode="bilinear", align_corners=True)
    torch.testing.assert_close(est(imgs), ref, atol=1e-6, rtol=1e-6)

    class DictNet(nn.Module):
        def forward(self, x):
            return {"predicted_depth": x.mean(1), "other": x}

    assert TorchDepth(DictNet())(imgs).shape == (1, 1, 30, 50)
    with pytest.raises(InvalidInputError, match="output"):
        TorchDepth(net, output="disparity")
    with pytest.raises(InvalidInputError, match="module"):
        TorchDepth("not a module")
    with pytest.raises(TypeError):
        TorchDepth(net, colour="rgb")  # unknown options are errors


# -- errors ----------------------------------------------------------------------------------


@pytest.fixture
def good_model(tmp_path):
    return export(make_net(TinyDA), tmp_path / "good.onnx", size=(28, 28), input_name="image",
                  output_names=["depth"])


def test_missing_model_file(tmp_path):
    missing = tmp_path / "nope.onnx"
    with pytest.raises(DepthModelNotFoundError, match="nope.onnx") as info:
        OnnxDepth(missing)
    assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, InvalidInputError)
    with pytest.raises(DepthModelError, match="directory"):
        OnnxDepth(tmp_path)
    with pytest.raises(InvalidInputError, match="path"):
        OnnxDepth(123)


def test_corrupt_model_files(tmp_path, good_model):
    data = good_model.read_bytes()
    cases = {
        "truncated.onnx": (data[: len(data) // 2], "truncated"),
        "random.onnx": (np.random.default_rng(0).bytes(4096), "not an ONNX model"),
        "notes.onnx": (b"this is a readme, not a network\n" * 10, "text"),
        "lfs.onnx": (b"version https://git-lfs.github.com/spec/v1\noid sha256:abc\nsize 99\n", "Git LFS"),
        "empty.onnx": (b"", "empty"),
    }
    for name, (content, words) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(DepthModelError, match=words) as info:
            OnnxDepth(tmp_path / name, family="depth-anything-v2")
        assert name in str(info.value)


def test_foreign_onnx_graph(tmp_path):
    class TwoInputs(nn.Module):
        def forward(self, a, b):
            return a + b

    path = tmp_path / "two.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(TwoInputs(), (torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8)), str(path),
                          input_names=["a", "b"], output_names=["c"], dynamo=False)
    with pytest.raises(DepthModelError, match="exactly one image input"):
        OnnxDepth(path)

    class Vector(nn.Module):
        def forward(self, a):
            return a * 2

    path = tmp_path / "vec.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Vector(), (torch.rand(4, 10),), str(path), input_names=["a"], output_names=["b"],
                          dynamo=False)
    with pytest.raises(DepthModelError, match=r"\(B, 3, H, W\)"):
        OnnxDepth(path)


def test_unknown_family_and_options(good_model):
    with pytest.raises(InvalidInputError, match="family"):
        OnnxDepth(good_model, family="zoedepth")
    with pytest.raises(InvalidInputError, match="device"):
        OnnxDepth(good_model, device="mps")
    with pytest.raises(InvalidInputError, match="input_size"):
        OnnxDepth(good_model, input_size=-3)
    with pytest.raises(TypeError):
        OnnxDepth(good_model, mean=(0, 0, 0))


@pytest.mark.parametrize(
    "bad, words",
    [
        (torch.rand(2, 1, 28, 28), r"\(B, 3, H, W\)"),
        (torch.rand(28, 28), r"\(B, 3, H, W\)"),
        (torch.rand(1, 2, 3, 28, 28), r"\(B, 3, H, W\)"),
        ((torch.rand(1, 3, 28, 28) * 255).to(torch.uint8), "floating-point"),
        (torch.rand(1, 3, 28, 28) * 255, r"\[0, 1\]"),
        (torch.rand(1, 3, 28, 28) - 0.5, r"\[0, 1\]"),
        (torch.full((1, 3, 28, 28), float("nan")), "finite"),
        (np.random.rand(1, 3, 28, 28).astype(np.float32), "torch.Tensor"),
    ],
)
def test_bad_images(good_model, bad, words):
    est = OnnxDepth(good_model)
    with pytest.raises(InvalidInputError, match=words):
        est(bad)


def test_cuda_fallback_and_providers(good_model, monkeypatch):
    monkeypatch.setattr(onnx_models, "_WARNED", set())
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with pytest.warns(RuntimeWarning, match="onnxruntime-gpu"):
        est = OnnxDepth(good_model, device="cuda")
    assert est.providers == ["CPUExecutionProvider"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        OnnxDepth(good_model, device="cuda")
    with pytest.raises(InvalidInputError, match="CUDAExecutionProvider"):
        OnnxDepth(good_model, providers=["CUDAExecutionProvider"])
    # with onnxruntime-gpu, device='cuda:1' asks for the CUDA provider on device 1, then CPU
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    providers, _ = onnx_models.resolve_providers("cuda:1", None)
    assert providers == [("CUDAExecutionProvider", {"device_id": 1}), "CPUExecutionProvider"]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.gpu
def test_output_on_images_device(good_model):
    est = OnnxDepth(good_model, device="cpu")
    out = est(images(1, 28, 28).cuda())
    assert out.device.type == "cuda"


def test_depth_input_size_rules():
    assert processing.depth_input_size(480, 640, size=518, multiple_of=14) == (518, 686)
    assert processing.depth_input_size(640, 480, size=518, multiple_of=14) == (686, 518)
    assert processing.depth_input_size(100, 100, size=256, resize="square", multiple_of=32) == (256, 256)
    h, w = processing.depth_input_size(1000, 3000, size=518, multiple_of=14)
    assert h >= 518 and h % 14 == 0 and w % 14 == 0 and math.isclose(w / h, 3, rel_tol=0.02)
    with pytest.raises(InvalidInputError, match="resize"):
        processing.depth_input_size(10, 10, size=14, resize="crop")


def test_float16_graph_input(tmp_path):
    """fp16 exports: the input is fed as float16, the output comes back float32."""
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Cast", ["pixel_values"], ["x32"], to=TensorProto.FLOAT),
         helper.make_node("ReduceMean", ["x32"], ["predicted_depth"], axes=[1], keepdims=0)],
        "fp16", [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT16, ["b", 3, "h", "w"])],
        [helper.make_tensor_value_info("predicted_depth", TensorProto.FLOAT, ["b", "h", "w"])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    onnx.save(model, str(tmp_path / "fp16.onnx"))
    est = OnnxDepth(tmp_path / "fp16.onnx", input_size=(28, 42))
    assert est.family == "depth-anything-v2"
    imgs = images(2, 28, 42)
    x = ((imgs - MEAN) / STD).half().float()
    torch.testing.assert_close(est(imgs), x.mean(1, keepdim=True), atol=1e-6, rtol=0)


def test_fixed_batch_two_is_chunked_and_padded(tmp_path):
    net = make_net(TinyPlain)
    path = tmp_path / "b2.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (torch.rand(2, 3, 32, 32),), str(path), input_names=["input"],
                          output_names=["out"], opset_version=17, dynamo=False)
    est = OnnxDepth(path, family="midas")
    assert est.fixed_batch == 2 and est.fixed_size == (32, 32)
    est._session = CountingSession(est._session)
    imgs = images(3, 32, 32)
    out = est(imgs)
    assert est._session.calls == [2, 2]  # 3 images -> two calls, the last padded
    with torch.no_grad():
        torch.testing.assert_close(out, net(imgs), **TOL)


def test_depth_pro_without_fov_output_needs_focal(tmp_path):
    path = export(make_net(TinyPlain), tmp_path / "dp1.onnx", size=(32, 32), input_name="image",
                  output_names=["inverse"], dynamic_batch=True, dynamic_hw=True)
    est = OnnxDepth(path, family="depth-pro", input_size=32)
    imgs = images(2, 20, 30)
    with pytest.raises(InvalidInputError, match="focal_px"):
        est(imgs)
    out = est(imgs, focal_px=torch.tensor([25.0, 50.0]))
    x = F.interpolate(imgs, size=(32, 32), mode="bilinear", align_corners=False)
    with torch.no_grad():
        can = make_net(TinyPlain)((x - 0.5) / 0.5)
    inv = F.interpolate(can * (30 / torch.tensor([25.0, 50.0])).view(2, 1, 1, 1), size=(20, 30),
                        mode="bilinear", align_corners=False)
    torch.testing.assert_close(out, 1.0 / inv.clamp(1e-4, 1e4), **TOL)


def test_detection_without_onnx_package(tmp_path, monkeypatch):
    import sys

    path = export(make_net(TinyDA, True), tmp_path / "vits.onnx", size=(28, 28), input_name="image",
                  output_names=["depth"], dynamic_batch=True, dynamic_hw=True)
    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(DepthModelError, match="install onnx"):
        OnnxDepth(path)
    assert OnnxDepth(path, family="depth-anything-v2", input_size=28).family == "depth-anything-v2"
