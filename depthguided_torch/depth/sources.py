"""Monocular depth sources: ONNX exports of public depth networks and wrapped torch modules.

Stage 1 of the depth-guided outlier rejection pipeline (Lee, Youn, Choi, Drones 2025) needs one
depth map per image. This module turns an RGB image batch into a depth map at the image's own
resolution with one of

* :class:`OnnxDepth` -- an ONNX export of Depth Anything v2, MiDaS v2.1 or Depth Pro, run with
  onnxruntime. The family (and so the pre- and post-processing) is read from the graph
  (``family="auto"``) or given by the caller.
* :class:`TorchDepth` -- any ``nn.Module`` with the normalisation, resize and output convention
  given explicitly (or taken from a family with :meth:`TorchDepth.from_family`).

Both return relative depth and say what it is in ``output_kind``:

* ``"inverse"``: relative inverse depth (disparity-like, larger = nearer, known only up to an
  unknown scale and shift), as Depth Anything v2 and MiDaS predict it;
* ``"depth"``: depth (larger = farther), e.g. Depth Pro's metric depth in metres.

Invalid pixels are NaN: non-finite predictions for both kinds and, for ``"depth"``, values
``<= 0``.

Conventions: images are float RGB in ``[0, 1]`` with shape ``(B, 3, H, W)`` or ``(3, H, W)``;
pixel coordinates are ``(x, y)`` with integer coordinates at pixel centres, which is why every
resize here uses ``align_corners=False`` (except Depth Anything v2's own output upsampling,
which its reference code does with ``align_corners=True``).

Model weights are never downloaded by this module; see ``docs/depth_models.md`` for where each
family's ONNX export comes from.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..core.check import InvalidInputError, check_choice, check_positive, describe

__all__ = [
    "DEPTH_FAMILIES",
    "DEPTH_OUTPUT_KINDS",
    "DepthModelError",
    "DepthModelNotFoundError",
    "FamilySpec",
    "family_spec",
    "detect_depth_family",
    "depth_input_size",
    "prepare_depth_input",
    "resize_depth_prediction",
    "depth_pro_metric_depth",
    "OnnxDepth",
    "TorchDepth",
    "build_depth_estimator",
]

DEPTH_FAMILIES: Tuple[str, ...] = ("depth-anything-v2", "midas", "depth-pro")
DEPTH_OUTPUT_KINDS: Tuple[str, ...] = ("inverse", "depth")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Depth Pro's clamp of the (metric) inverse depth before taking the reciprocal.
_DEPTH_PRO_MIN_INVERSE = 1e-4
_DEPTH_PRO_MAX_INVERSE = 1e4

SizeArg = Union[None, int, Tuple[int, int], Sequence[int]]


class DepthModelError(InvalidInputError):
    """A depth model file is missing, unreadable, corrupt, or not a depth network we understand."""


class DepthModelNotFoundError(DepthModelError, FileNotFoundError):
    """The depth model file does not exist (also a ``FileNotFoundError``)."""


# --------------------------------------------------------------------------------------------
# Family presets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FamilySpec:
    """Pre- and post-processing of one depth network family, as its public exports expect.

    Attributes:
        name: family name, one of :data:`DEPTH_FAMILIES`.
        mean, std: per-channel normalisation applied *outside* the graph to RGB in ``[0, 1]``
            (``(0, 0, 0)`` / ``(1, 1, 1)`` when the graph normalises itself).
        interpolation: resize mode of the image to the network size (``"bicubic"`` or
            ``"bilinear"``, ``align_corners=False``, no antialiasing, as OpenCV's resize).
        resize: ``"lower_bound"`` (keep the aspect ratio, both sides at least ``default_size``,
            each a multiple of ``multiple_of``) or ``"square"`` (``default_size`` squared).
            Used only when the graph's spatial size is dynamic.
        default_size: network side used for dynamic graphs when ``input_size`` is not given.
        multiple_of: network input sides must be multiples of this (14 for ViT/14 backbones).
        output_kind: ``"inverse"`` or ``"depth"``, what the estimator returns.
        output_interpolation, output_align_corners: how the prediction is resized back.
    """

    name: str
    mean: Tuple[float, float, float]
    std: Tuple[float, float, float]
    interpolation: str
    resize: str
    default_size: int
    multiple_of: int
    output_kind: str
    output_interpolation: str
    output_align_corners: bool


_SPECS: Dict[str, FamilySpec] = {
    # Depth Anything v2: RGB / 255, ImageNet mean/std, bicubic resize so the short side is 518 and
    # both sides are multiples of 14 (its ``Resize(..., "lower_bound", ensure_multiple_of=14)``);
    # prediction upsampled with bilinear, align_corners=True as in ``infer_image``.
    "depth-anything-v2": FamilySpec(
        "depth-anything-v2", IMAGENET_MEAN, IMAGENET_STD, "bicubic", "lower_bound", 518, 14,
        "inverse", "bilinear", True,
    ),
    # MiDaS v2.1 ONNX releases normalise inside the graph (``MidasNet_preprocessing``); the
    # images go in as RGB in [0, 1], square 256 (small) or 384 (large), bicubic both ways.
    "midas": FamilySpec(
        "midas", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), "bicubic", "square", 256, 32,
        "inverse", "bicubic", False,
    ),
    # Depth Pro: mean = std = 0.5, bilinear to 1536 x 1536 and back; canonical inverse depth and
    # field of view (degrees) -> metric depth.
    "depth-pro": FamilySpec(
        "depth-pro", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), "bilinear", "square", 1536, 1,
        "depth", "bilinear", False,
    ),
}


def family_spec(family: str) -> FamilySpec:
    """The :class:`FamilySpec` of ``family`` (one of :data:`DEPTH_FAMILIES`)."""
    check_choice("family", family, DEPTH_FAMILIES)
    return _SPECS[family]


# --------------------------------------------------------------------------------------------
# Functional core
# --------------------------------------------------------------------------------------------


def _check_images(images: Any, name: str = "images") -> Tuple[torch.Tensor, bool]:
    """Validate an RGB batch; returns ``(B, 3, H, W)`` and whether a batch axis was added."""
    if not isinstance(images, torch.Tensor):
        raise InvalidInputError(
            f"{name} must be a float torch.Tensor of shape (B, 3, H, W) or (3, H, W) with values in "
            f"[0, 1], got {describe(images)}"
        )
    unbatched = images.ndim == 3
    if images.ndim not in (3, 4) or images.shape[-3] != 3:
        raise InvalidInputError(
            f"{name} must have shape (B, 3, H, W) or (3, H, W) (RGB), got {describe(images)}"
        )
    if not images.is_floating_point():
        raise InvalidInputError(
            f"{name} must be a floating-point tensor with values in [0, 1] (divide uint8 images by "
            f"255), got {describe(images)}"
        )
    if images.numel() == 0:
        raise InvalidInputError(f"{name} must be non-empty, got {describe(images)}")
    if not bool(torch.isfinite(images).all()):
        raise InvalidInputError(f"{name} must be finite, got NaN or inf in {describe(images)}")
    lo, hi = float(images.min()), float(images.max())
    if lo < 0.0 or hi > 1.0:
        raise InvalidInputError(
            f"{name} must have values in [0, 1] (float RGB; divide uint8 images by 255), got values "
            f"in [{lo:g}, {hi:g}] in {describe(images)}"
        )
    return (images[None] if unbatched else images), unbatched


def _check_size_arg(name: str, value: SizeArg) -> Union[None, int, Tuple[int, int]]:
    if value is None:
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        check_positive(name, int(value), integer=True)
        return int(value)
    if isinstance(value, (tuple, list)) and len(value) == 2:
        h, w = value
        for v in (h, w):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise InvalidInputError(
                    f"{name} must be None, a positive int or a (height, width) pair of positive ints, "
                    f"got {value!r}"
                )
        return int(h), int(w)
    raise InvalidInputError(
        f"{name} must be None, a positive int or a (height, width) pair of positive ints, got "
        f"{describe(value)}"
    )


def _constrain_to_multiple(x: float, multiple: int, min_value: int) -> int:
    y = int(round(x / multiple)) * multiple
    if y < min_value:
        y = int(math.ceil(x / multiple)) * multiple
    return max(y, multiple)


def depth_input_size(
    height: int,
    width: int,
    *,
    size: Union[int, Tuple[int, int]] = 518,
    resize: str = "lower_bound",
    multiple_of: int = 1,
) -> Tuple[int, int]:
    """Network input size ``(h, w)`` for an image of ``height x width``.

    Args:
        height, width: image size in pixels.
        size: an int bound (see ``resize``) or an exact ``(h, w)``.
        resize: ``"lower_bound"``: keep the aspect ratio and scale so both sides are at least
            ``size`` (the short side becomes ``size``), then round each to a multiple of
            ``multiple_of`` (rounding up where rounding to nearest would drop below ``size``), as
            Depth Anything v2's ``Resize(..., resize_method="lower_bound")``. ``"square"``:
            ``(size, size)``.
        multiple_of: both sides must be multiples of this.

    Returns:
        ``(h, w)`` ints. An exact ``(h, w)`` must already be multiples of ``multiple_of``.
    """
    check_positive("height", height, integer=True)
    check_positive("width", width, integer=True)
    check_positive("multiple_of", multiple_of, integer=True)
    check_choice("resize", resize, ("lower_bound", "square"))
    size = _check_size_arg("size", size)
    if size is None:
        raise InvalidInputError("size must be a positive int or a (height, width) pair, got None")
    if isinstance(size, tuple):
        if size[0] % multiple_of or size[1] % multiple_of:
            raise InvalidInputError(
                f"size must be multiples of {multiple_of} for this network, got {size!r}"
            )
        return size
    if resize == "square":
        side = _constrain_to_multiple(size, multiple_of, size)
        return side, side
    scale = max(size / height, size / width)
    return (
        _constrain_to_multiple(scale * height, multiple_of, size),
        _constrain_to_multiple(scale * width, multiple_of, size),
    )


def _channel_vector(name: str, value: Any) -> Tuple[float, float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (value, value, value)
    try:
        vals = tuple(float(v) for v in value)
    except TypeError:
        raise InvalidInputError(f"{name} must be 3 numbers (one per RGB channel), got {describe(value)}")
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise InvalidInputError(f"{name} must be 3 finite numbers (one per RGB channel), got {value!r}")
    return vals  # type: ignore[return-value]


def prepare_depth_input(
    images: torch.Tensor,
    size: Tuple[int, int],
    *,
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
    interpolation: str = "bicubic",
) -> torch.Tensor:
    """Resize and normalise an RGB batch for a depth network.

    Args:
        images: ``(B, 3, H, W)`` float RGB in ``[0, 1]``.
        size: network input ``(h, w)``.
        mean, std: per-channel normalisation, ``(x - mean) / std``.
        interpolation: ``"bicubic"`` or ``"bilinear"`` (``align_corners=False``, no antialias).

    Returns:
        ``(B, 3, h, w)`` float32 tensor on ``images``' device.
    """
    images, _ = _check_images(images)
    check_choice("interpolation", interpolation, ("bicubic", "bilinear"))
    mean = _channel_vector("mean", mean)
    std = _channel_vector("std", std)
    if any(s == 0 for s in std):
        raise InvalidInputError(f"std must be non-zero, got {std!r}")
    size = _check_size_arg("size", size)
    if not isinstance(size, tuple):
        raise InvalidInputError(f"size must be a (height, width) pair, got {size!r}")
    return _prepare(images, size, mean, std, interpolation)


def _prepare(images: torch.Tensor, size: Tuple[int, int], mean: Tuple[float, float, float],
             std: Tuple[float, float, float], interpolation: str) -> torch.Tensor:
    x = images.float()
    if tuple(x.shape[-2:]) != size:
        x = F.interpolate(x, size=size, mode=interpolation, align_corners=False)
    if mean != (0.0, 0.0, 0.0) or std != (1.0, 1.0, 1.0):
        m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        x = (x - m) / s
    return x


def resize_depth_prediction(
    prediction: torch.Tensor,
    size: Tuple[int, int],
    *,
    mode: str = "bilinear",
    align_corners: bool = False,
) -> torch.Tensor:
    """Resize a ``(B, 1, h, w)`` prediction to ``size = (H, W)`` (no-op when equal)."""
    if not isinstance(prediction, torch.Tensor) or prediction.ndim != 4 or prediction.shape[1] != 1:
        raise InvalidInputError(f"prediction must have shape (B, 1, h, w), got {describe(prediction)}")
    check_choice("mode", mode, ("bicubic", "bilinear", "nearest"))
    pred = prediction.float()
    if tuple(pred.shape[-2:]) == tuple(size):
        return pred
    kwargs = {} if mode == "nearest" else {"align_corners": align_corners}
    return F.interpolate(pred, size=tuple(size), mode=mode, **kwargs)


def depth_pro_metric_depth(
    canonical_inverse_depth: torch.Tensor,
    image_size: Tuple[int, int],
    *,
    fov_deg: Optional[torch.Tensor] = None,
    focal_px: Union[None, float, torch.Tensor] = None,
    mode: str = "bilinear",
) -> torch.Tensor:
    """Depth Pro's metric depth from its canonical inverse depth, as ``DepthPro.infer`` does.

    ``f = 0.5 W / tan(fov / 2)`` (unless ``focal_px`` is given), ``inverse = canonical * W / f``,
    resized back to the image with bilinear interpolation, then
    ``depth = 1 / clamp(inverse, 1e-4, 1e4)`` (metres).

    Args:
        canonical_inverse_depth: ``(B, 1, h, w)`` network output.
        image_size: ``(H, W)`` of the original image (``W`` enters the formula).
        fov_deg: ``(B,)`` horizontal field of view in degrees, from the network's FOV head.
        focal_px: known focal length in pixels of the original image (float or ``(B,)``); wins
            over ``fov_deg``.

    Returns:
        ``(B, 1, H, W)`` float32 metric depth.
    """
    can = canonical_inverse_depth
    if not isinstance(can, torch.Tensor) or can.ndim != 4 or can.shape[1] != 1:
        raise InvalidInputError(
            f"canonical_inverse_depth must have shape (B, 1, h, w), got {describe(can)}"
        )
    b = can.shape[0]
    width = float(image_size[1])
    can = can.float()
    if focal_px is not None:
        if isinstance(focal_px, torch.Tensor):
            f = focal_px.to(device=can.device, dtype=torch.float32).reshape(-1)
            if f.numel() not in (1, b) or not bool(torch.isfinite(f).all()) or bool((f <= 0).any()):
                raise InvalidInputError(
                    f"focal_px must hold 1 or B={b} finite positive values, got {describe(focal_px)}"
                )
        else:
            check_positive("focal_px", focal_px)
            f = torch.tensor([float(focal_px)], device=can.device)
    elif fov_deg is not None:
        fov = fov_deg.to(device=can.device, dtype=torch.float32).reshape(-1)
        if fov.numel() == 1:
            fov = fov.expand(b)
        if fov.numel() != b:
            raise InvalidInputError(f"fov_deg must hold B={b} values, got {describe(fov_deg)}")
        f = 0.5 * width / torch.tan(0.5 * torch.deg2rad(fov))
    else:
        raise InvalidInputError(
            "Depth Pro needs the field of view or the focal length: this graph has no FOV output, "
            "so pass focal_px= (pixels)"
        )
    f = f.expand(b) if f.numel() == 1 else f
    inverse = can * (width / f).view(b, 1, 1, 1)
    inverse = resize_depth_prediction(inverse, image_size, mode=mode, align_corners=False)
    return 1.0 / inverse.clamp(min=_DEPTH_PRO_MIN_INVERSE, max=_DEPTH_PRO_MAX_INVERSE)


def _mark_invalid(depth: torch.Tensor, output_kind: str) -> torch.Tensor:
    bad = ~torch.isfinite(depth)
    if output_kind == "depth":
        bad |= depth <= 0
    if bool(bad.any()):
        depth = depth.masked_fill(bad, float("nan"))
    return depth


def _as_b1hw(pred: torch.Tensor, batch: int, what: str) -> torch.Tensor:
    """Bring a prediction of shape (B, 1, h, w), (B, h, w) or (h, w) (B = 1) to (B, 1, h, w)."""
    if pred.ndim >= 2 and (pred.shape[-1] == 0 or pred.shape[-2] == 0):
        raise DepthModelError(f"{what} is empty: shape {tuple(pred.shape)}")
    if pred.ndim == 4 and pred.shape[0] == batch and pred.shape[1] == 1:
        return pred
    if pred.ndim == 3 and pred.shape[0] == batch:
        return pred[:, None]
    if pred.ndim == 2 and batch == 1:
        return pred[None, None]
    raise DepthModelError(
        f"{what} has shape {tuple(pred.shape)} for a batch of {batch}; expected (B, 1, h, w) or "
        f"(B, h, w)"
    )


# --------------------------------------------------------------------------------------------
# ONNX model inspection
# --------------------------------------------------------------------------------------------

_WARNED: set = set()


def _warn_once(key: str, message: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def _check_model_file(path: Any) -> Path:
    if isinstance(path, bytes) or not isinstance(path, (str, os.PathLike)):
        raise InvalidInputError(f"path must be a str or os.PathLike to an .onnx file, got {describe(path)}")
    p = Path(path)
    if not p.exists():
        raise DepthModelNotFoundError(f"depth model file not found: {str(p)!r}")
    if p.is_dir():
        raise DepthModelError(f"depth model path {str(p)!r} is a directory, expected an .onnx file")
    try:
        with open(p, "rb") as fh:
            head = fh.read(512)
    except OSError as exc:
        raise DepthModelError(f"cannot read depth model file {str(p)!r}: {exc}") from exc
    if not head:
        raise DepthModelError(f"depth model file {str(p)!r} is empty (0 bytes)")
    if head.startswith(b"version https://git-lfs"):
        raise DepthModelError(
            f"depth model file {str(p)!r} is a Git LFS pointer, not the model; fetch it with "
            f"`git lfs pull` or download the real file"
        )
    return p


def _looks_like_text(head: bytes) -> bool:
    if not head:
        return False
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(ch.isprintable() or ch in "\r\n\t" for ch in text)


def _ort():
    try:
        import onnxruntime as ort
    except ImportError as exc:  # pragma: no cover - a core dependency
        raise ImportError(
            "OnnxDepth needs onnxruntime (pip install onnxruntime, or onnxruntime-gpu for CUDA)"
        ) from exc
    return ort


def _load_session(path: Path, providers: List[Any], threads: Optional[int]):
    ort = _ort()
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = threads
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=providers)
    except Exception as exc:  # onnxruntime raises its own pybind exception types
        with open(path, "rb") as fh:
            head = fh.read(512)
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if _looks_like_text(head):
            hint = "the file is text, not an ONNX model"
        elif "protobuf" in str(exc).lower():
            hint = "the file is truncated or not an ONNX model (protobuf parsing failed)"
        else:
            hint = "the file is corrupt, truncated, or uses operators this onnxruntime cannot run"
        raise DepthModelError(
            f"could not load ONNX depth model {str(path)!r} ({path.stat().st_size} bytes): {hint}. "
            f"onnxruntime said: {reason}"
        ) from exc


def _static(dim: Any) -> Optional[int]:
    return int(dim) if isinstance(dim, (int, np.integer)) and dim > 0 else None


def _fmt_shape(shape: Sequence[Any]) -> str:
    return "[" + ", ".join(str(d) if d is not None else "?" for d in shape) + "]"


def _is_fov_output(name: str, shape: Sequence[Any]) -> bool:
    low = name.lower()
    return "fov" in low or "field_of_view" in low or len(shape) <= 2


def _inspect_graph(path: Path, input_name: str) -> Optional[Dict[str, bool]]:
    """Look at the graph's leading ops (needs the ``onnx`` package; None if it is missing)."""
    try:
        import onnx
    except ImportError:
        return None
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception:
        return None
    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    # size of constant tensors, and of tensors computed from constants only (e.g. the mean vector
    # Unsqueezed to (1, 3, 1, 1) by an old exporter): the largest constant they derive from
    const_size: Dict[str, int] = {
        name: int(np.prod(t.dims)) if len(t.dims) else 1 for name, t in inits.items()
    }
    for node in graph.node:
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    const_size[node.output[0]] = int(np.prod(attr.t.dims)) if len(attr.t.dims) else 1
        elif node.input and all(i in const_size for i in node.input if i):
            size = max(const_size[i] for i in node.input if i)
            for out in node.output:
                const_size[out] = size

    def numel(name: str) -> Optional[int]:
        return const_size.get(name)

    patch14 = False
    for node in graph.node:
        if node.op_type != "Conv":
            continue
        attrs = {a.name: list(a.ints) for a in node.attribute}
        kernel = attrs.get("kernel_shape")
        if kernel is None and len(node.input) > 1 and node.input[1] in inits:
            kernel = list(inits[node.input[1]].dims[2:])
        strides = attrs.get("strides", [1, 1])
        if kernel == [14, 14] and strides == [14, 14]:
            patch14 = True
            break

    # follow the image input through pass-through ops to its first real consumers
    frontier, seen, leading_norm = {input_name}, set(), False
    for _ in range(4):
        nxt = set()
        for node in graph.node:
            if not frontier.intersection(node.input) or id(node) in seen:
                continue
            seen.add(id(node))
            if node.op_type in ("Identity", "Cast"):
                nxt.update(node.output)
            elif node.op_type in ("Sub", "Div", "Mul", "Add"):
                other = [i for i in node.input if i not in frontier]
                if other and all(numel(o) in (1, 3) for o in other):
                    leading_norm = True
        if not nxt:
            break
        frontier = nxt
    return {"patch14": patch14, "leading_norm": leading_norm}


def _detect(path: Path, session) -> Tuple[Optional[str], str]:
    """(family or None, explanation)."""
    inp = session.get_inputs()[0]
    outs = session.get_outputs()
    meta = {}
    try:
        meta = dict(session.get_modelmeta().custom_metadata_map)
    except Exception:  # pragma: no cover - very old onnxruntime
        pass
    for key in ("depth_family", "depthguided.family", "family"):
        if meta.get(key) in DEPTH_FAMILIES:
            return meta[key], f"metadata {key}={meta[key]!r}"

    shape = list(inp.shape)
    hw = (_static(shape[2]), _static(shape[3])) if len(shape) == 4 else (None, None)
    out_names = [o.name for o in outs]
    evidence: Dict[str, List[str]] = {f: [] for f in DEPTH_FAMILIES}
    if len(outs) == 2 and any(_is_fov_output(o.name, o.shape) for o in outs):
        evidence["depth-pro"].append(f"two outputs {out_names} with a field-of-view output")
    if hw == (1536, 1536):
        evidence["depth-pro"].append("fixed input size 1536x1536")
    if evidence["depth-pro"]:
        return "depth-pro", "; ".join(evidence["depth-pro"])
    if inp.name == "pixel_values":
        evidence["depth-anything-v2"].append("input named 'pixel_values'")
    if "predicted_depth" in out_names:
        evidence["depth-anything-v2"].append("output named 'predicted_depth'")
    if hw[0] and hw[1] and hw[0] % 14 == 0 and hw[1] % 14 == 0:
        evidence["depth-anything-v2"].append(f"fixed input size {hw[0]}x{hw[1]}, multiples of 14")
    if hw in ((256, 256), (384, 384)):
        evidence["midas"].append(f"fixed input size {hw[0]}x{hw[1]}")
    found = [f for f in DEPTH_FAMILIES if evidence[f]]
    if len(found) == 1:
        return found[0], "; ".join(evidence[found[0]])
    graph = _inspect_graph(path, inp.name)
    if graph is not None:
        if graph["patch14"] and not graph["leading_norm"]:
            evidence["depth-anything-v2"].append("a 14x14/stride-14 patch-embedding convolution")
        if graph["leading_norm"] and not graph["patch14"]:
            evidence["midas"].append("normalisation ops on the input inside the graph")
        found = [f for f in DEPTH_FAMILIES if evidence[f]]
        if len(found) == 1:
            return found[0], "; ".join(evidence[found[0]])
    why = "; ".join(f"{f}: {', '.join(e)}" for f, e in evidence.items() if e) or "no family's signature"
    if graph is None:
        why += " (install onnx to let detection inspect the graph's operators)"
    return None, why


def _describe_io(session) -> str:
    inputs = ", ".join(f"{i.name!r} {_fmt_shape(i.shape)}" for i in session.get_inputs())
    outputs = ", ".join(f"{o.name!r} {_fmt_shape(o.shape)}" for o in session.get_outputs())
    return f"inputs {inputs}; outputs {outputs}"


def detect_depth_family(path: Union[str, os.PathLike]) -> str:
    """Detect the family of an ONNX depth export from its graph.

    Evidence, in order: a ``depth_family`` metadata entry; two outputs with a field-of-view
    output or a fixed 1536x1536 input (Depth Pro); an input named ``pixel_values``, an output named
    ``predicted_depth`` or a fixed input size in multiples of 14 (Depth Anything v2); a fixed
    256x256 or 384x384 input (MiDaS v2.1); then, with the ``onnx`` package, the leading operators:
    a 14x14 stride-14 patch convolution (Depth Anything v2) or normalisation of the input inside
    the graph (MiDaS).

    Raises:
        DepthModelError: if the file is unreadable or the family cannot be told (the message asks
            for ``family=``).
    """
    p = _check_model_file(path)
    session = _load_session(p, ["CPUExecutionProvider"], None)
    _check_io(p, session)
    family, why = _detect(p, session)
    if family is None:
        raise DepthModelError(_undetectable_message(p, session, why))
    return family


def _undetectable_message(path: Path, session, why: str) -> str:
    return (
        f"cannot tell which depth network family {str(path)!r} is ({_describe_io(session)}; found "
        f"{why}); pass family= one of {DEPTH_FAMILIES} (or --depth-family on the command line)"
    )


_ORT_TYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(double)": np.float64}


def _check_io(path: Path, session) -> None:
    inputs = session.get_inputs()
    if len(inputs) != 1:
        raise DepthModelError(
            f"ONNX depth model {str(path)!r} must have exactly one image input, got {len(inputs)} "
            f"({_describe_io(session)})"
        )
    inp = inputs[0]
    shape = list(inp.shape)
    if len(shape) != 4 or (_static(shape[1]) not in (None, 3)):
        raise DepthModelError(
            f"ONNX depth model {str(path)!r} input {inp.name!r} must be an image batch (B, 3, H, W), "
            f"got shape {_fmt_shape(shape)}"
        )
    if inp.type not in _ORT_TYPES:
        raise DepthModelError(
            f"ONNX depth model {str(path)!r} input {inp.name!r} must be a float tensor, got {inp.type}"
        )
    if not session.get_outputs():
        raise DepthModelError(f"ONNX depth model {str(path)!r} has no outputs")


def _resolve_providers(device: Any, providers: Optional[Sequence[Any]]) -> Tuple[List[Any], torch.device]:
    ort = _ort()
    try:
        dev = torch.device(device)
    except (TypeError, RuntimeError, ValueError):
        raise InvalidInputError(f"device must be 'cpu' or 'cuda[:N]', got {device!r}")
    if dev.type not in ("cpu", "cuda"):
        raise InvalidInputError(f"device must be 'cpu' or 'cuda[:N]', got {device!r}")
    available = list(ort.get_available_providers())
    if providers is not None:
        if isinstance(providers, (str, bytes)) or not isinstance(providers, (list, tuple)) or not providers:
            raise InvalidInputError(
                f"providers must be a non-empty list of onnxruntime provider names (or (name, options) "
                f"pairs), got {providers!r}"
            )
        names = []
        for p in providers:
            name = p[0] if isinstance(p, (tuple, list)) and len(p) == 2 and isinstance(p[1], dict) else p
            if not isinstance(name, str):
                raise InvalidInputError(f"providers entries must be names or (name, options) pairs, got {p!r}")
            names.append(name)
        missing = [n for n in names if n not in available]
        if missing:
            extra = " (install onnxruntime-gpu for CUDAExecutionProvider)" if "CUDAExecutionProvider" in missing else ""
            raise InvalidInputError(
                f"providers {missing} are not available in this onnxruntime; available: {available}{extra}"
            )
        return list(providers), dev
    if dev.type == "cpu":
        return ["CPUExecutionProvider"], dev
    if "CUDAExecutionProvider" in available:
        return [("CUDAExecutionProvider", {"device_id": dev.index or 0}), "CPUExecutionProvider"], dev
    _warn_once(
        "no-cuda-ep",
        f"device={str(device)!r} asks for CUDA, but this onnxruntime has no CUDAExecutionProvider "
        f"(available: {available}); install onnxruntime-gpu. Running the depth model on CPU.",
    )
    return ["CPUExecutionProvider"], torch.device("cpu")


# --------------------------------------------------------------------------------------------
# Estimators
# --------------------------------------------------------------------------------------------


class OnnxDepth(nn.Module):
    """Monocular depth from an ONNX export of Depth Anything v2, MiDaS v2.1 or Depth Pro.

    Args:
        path: the ``.onnx`` file (never downloaded; see ``docs/depth_models.md``).
        family: ``"auto"`` (detect from the graph, see :func:`detect_depth_family`),
            ``"depth-anything-v2"``, ``"midas"`` or ``"depth-pro"``.
        device: ``"cpu"`` or ``"cuda[:N]"``; CUDA uses onnxruntime-gpu's CUDAExecutionProvider,
            or warns once and falls back to CPU when it is not installed.
        input_size: network input size for graphs with a dynamic spatial size: an int (the
            family's bound: the short side for Depth Anything v2, the side for the square
            families) or an exact ``(h, w)``. ``None`` uses the family default (518, 256, 1536).
            A graph exported at a fixed size always runs at that size; a different
            ``input_size`` is an error.
        providers: explicit onnxruntime providers (overrides ``device``); missing ones are an
            error.
        threads: onnxruntime intra-op threads (``None``: onnxruntime's default).

    Attributes:
        family, output_kind (``"inverse"`` or ``"depth"``), detection (why the family was
        chosen), input_name, output_names, fixed_size (``(h, w)`` or None), fixed_batch (int or
        None: a graph with a fixed batch runs in chunks of that size), providers (those the
        session uses).

    Shape:
        - images: ``(B, 3, H, W)`` or ``(3, H, W)``, float RGB in ``[0, 1]``, any device.
        - output: ``(B, 1, H, W)`` (``(1, H, W)`` for an unbatched image) float32 on the images'
          device; NaN where invalid.

    Example:
        >>> est = OnnxDepth("depth_anything_v2_vits.onnx")          # doctest: +SKIP
        >>> depth = est(images)             # (B, 1, H, W) relative inverse depth
        >>> est.output_kind
        'inverse'
    """

    def __init__(
        self,
        path: Union[str, os.PathLike],
        family: str = "auto",
        device: Union[str, torch.device] = "cpu",
        input_size: SizeArg = None,
        providers: Optional[Sequence[Any]] = None,
        *,
        threads: Optional[int] = None,
    ) -> None:
        super().__init__()
        check_choice("family", family, DEPTH_FAMILIES + ("auto",))
        input_size = _check_size_arg("input_size", input_size)
        if threads is not None:
            check_positive("threads", threads, integer=True)
        ort_providers, run_device = _resolve_providers(device, providers)
        self.path = _check_model_file(path)
        self._session = _load_session(self.path, ort_providers, threads)
        self.providers = list(self._session.get_providers())
        if run_device.type == "cuda" and "CUDAExecutionProvider" not in self.providers:
            _warn_once(
                "cuda-ep-failed",
                "onnxruntime could not start the CUDAExecutionProvider (check the CUDA/cuDNN "
                "libraries onnxruntime-gpu needs); running the depth model on CPU.",
            )
        _check_io(self.path, self._session)

        if family == "auto":
            detected, why = _detect(self.path, self._session)
            if detected is None:
                raise DepthModelError(_undetectable_message(self.path, self._session, why))
            family, self.detection = detected, why
        else:
            self.detection = "given by the caller"
        self.family = family
        self.spec = family_spec(family)
        self.output_kind = self.spec.output_kind

        inp = self._session.get_inputs()[0]
        self.input_name = inp.name
        self._input_dtype = _ORT_TYPES[inp.type]
        shape = list(inp.shape)
        self.fixed_batch = _static(shape[0])
        fixed_h, fixed_w = _static(shape[2]), _static(shape[3])
        self.fixed_size = (fixed_h, fixed_w) if fixed_h and fixed_w else None
        self._partial = (fixed_h, fixed_w) if (fixed_h or fixed_w) and not self.fixed_size else None
        if self.fixed_size is not None and input_size is not None:
            want = input_size if isinstance(input_size, tuple) else (input_size, input_size)
            if want != self.fixed_size:
                raise InvalidInputError(
                    f"input_size={input_size!r} cannot be used: {str(self.path)!r} was exported with a "
                    f"fixed input size {self.fixed_size[0]}x{self.fixed_size[1]}; export the model with "
                    f"dynamic height/width to choose the size"
                )
        if isinstance(input_size, tuple) and (
            input_size[0] % self.spec.multiple_of or input_size[1] % self.spec.multiple_of
        ):
            raise InvalidInputError(
                f"input_size must be multiples of {self.spec.multiple_of} for {family}, got {input_size!r}"
            )
        self.input_size = input_size

        outputs = self._session.get_outputs()
        self.output_names = [o.name for o in outputs]
        self._fov_name: Optional[str] = None
        if family == "depth-pro" and len(outputs) >= 2:
            fov = [o for o in outputs if _is_fov_output(o.name, o.shape)]
            fov_out = fov[0] if len(fov) == 1 else outputs[1]  # ml-depth-pro order: depth, fov
            self._fov_name = fov_out.name
            self._depth_name = next(o.name for o in outputs if o.name != fov_out.name)
        else:
            self._depth_name = outputs[0].name

    # -- sizes -------------------------------------------------------------------------------
    def network_size(self, height: int, width: int) -> Tuple[int, int]:
        """The ``(h, w)`` the graph is run at for an image of ``height x width``."""
        if self.fixed_size is not None:
            return self.fixed_size
        size = self.input_size if self.input_size is not None else self.spec.default_size
        h, w = depth_input_size(
            height, width, size=size, resize=self.spec.resize, multiple_of=self.spec.multiple_of
        )
        if self._partial is not None:
            h, w = self._partial[0] or h, self._partial[1] or w
        return h, w

    def _run_chunk(self, x: np.ndarray, n: int) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """One session call on ``x`` (``c`` images, the first ``n`` real) -> (pred, fov) for n."""
        names = [self._depth_name] + ([self._fov_name] if self._fov_name else [])
        results = self._session.run(names, {self.input_name: x})
        c = x.shape[0]
        pred = torch.from_numpy(np.asarray(results[0], dtype=np.float32))
        pred = _as_b1hw(pred, c, f"output {self._depth_name!r} of {str(self.path)!r}")[:n]
        fov = None
        if self._fov_name is not None:
            f = np.asarray(results[1], dtype=np.float32)
            if f.size == 1:
                f = np.repeat(f.reshape(1), c)
            elif f.size % c == 0:
                f = f.reshape(c, -1)[:, 0]
            else:
                raise DepthModelError(
                    f"output {self._fov_name!r} of {str(self.path)!r} has shape {f.shape} for a batch of "
                    f"{c}; expected one field of view per image"
                )
            fov = torch.from_numpy(np.ascontiguousarray(f[:n]))
        return pred, fov

    def _run(self, x: np.ndarray) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """Run the batch as one call, or in chunks of the graph's fixed batch size."""
        chunk = self.fixed_batch
        if chunk is None:
            return self._run_chunk(x, x.shape[0])
        preds, fovs = [], []
        for start in range(0, x.shape[0], chunk):
            part = x[start:start + chunk]
            n = part.shape[0]
            if n < chunk:  # pad a short last chunk by repeating its last image
                part = np.concatenate([part, np.repeat(part[-1:], chunk - n, axis=0)], axis=0)
            pred, fov = self._run_chunk(part, n)
            preds.append(pred)
            fovs.append(fov)
        return torch.cat(preds), (torch.cat(fovs) if fovs[0] is not None else None)

    @torch.no_grad()
    def forward(self, images: torch.Tensor, focal_px: Union[None, float, torch.Tensor] = None) -> torch.Tensor:
        """Depth of each image.

        Args:
            images: ``(B, 3, H, W)`` or ``(3, H, W)`` float RGB in ``[0, 1]``.
            focal_px: Depth Pro only: known focal length in pixels (float or ``(B,)``), used
                instead of the network's field-of-view estimate.

        Returns:
            ``(B, 1, H, W)`` (or ``(1, H, W)``) float32, ``output_kind`` units, NaN = invalid.
        """
        batch, unbatched = _check_images(images)
        if focal_px is not None and self.family != "depth-pro":
            raise InvalidInputError(f"focal_px is only used by the depth-pro family, not {self.family}")
        b, _, height, width = batch.shape
        size = self.network_size(height, width)
        x = _prepare(batch, size, self.spec.mean, self.spec.std, self.spec.interpolation)
        x_np = np.ascontiguousarray(x.cpu().numpy().astype(self._input_dtype, copy=False))
        pred, fov = self._run(x_np)
        pred = pred.to(batch.device)
        if self.family == "depth-pro":
            fov = fov.to(batch.device) if fov is not None else None
            depth = depth_pro_metric_depth(pred, (height, width), fov_deg=fov, focal_px=focal_px,
                                           mode=self.spec.output_interpolation)
        else:
            depth = resize_depth_prediction(pred, (height, width), mode=self.spec.output_interpolation,
                                            align_corners=self.spec.output_align_corners)
        depth = _mark_invalid(depth, self.output_kind)
        return depth[0] if unbatched else depth

    def extra_repr(self) -> str:
        return (f"path={str(self.path)!r}, family={self.family!r}, output_kind={self.output_kind!r}, "
                f"fixed_size={self.fixed_size}, fixed_batch={self.fixed_batch}, providers={self.providers}")


def _split_module_output(out: Any) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """(prediction, optional field of view) from a module's return value."""
    if isinstance(out, torch.Tensor):
        return out, None
    if isinstance(out, dict) or hasattr(out, "keys"):
        keys = list(out.keys())
        pred = next((out[k] for k in ("predicted_depth", "depth", "canonical_inverse_depth", "inverse_depth")
                     if k in keys), None)
        fov = next((out[k] for k in ("fov_deg", "field_of_view", "fov") if k in keys), None)
        if pred is None and keys:
            pred = out[keys[0]]
        if isinstance(pred, torch.Tensor):
            return pred, fov
    if isinstance(out, (tuple, list)) and out and isinstance(out[0], torch.Tensor):
        return out[0], (out[1] if len(out) > 1 and isinstance(out[1], torch.Tensor) else None)
    raise InvalidInputError(
        f"module must return a depth tensor, a (depth, fov) tuple or a dict with 'predicted_depth' or "
        f"'depth', got {describe(out)}"
    )


class TorchDepth(nn.Module):
    """Monocular depth from any ``nn.Module`` with an explicit pre/post-processing convention.

    The module receives ``(B, 3, h, w)`` float32 images, resized with ``interpolation`` and
    normalised as ``(x - mean) / std``, and returns ``(B, 1, h, w)`` or ``(B, h, w)`` (or a tuple /
    dict whose first / ``"predicted_depth"`` / ``"depth"`` entry is that). The prediction is
    resized back to the image size.

    Args:
        module: the network (registered as a submodule, so ``.to(device)`` moves it).
        mean, std: per-channel normalisation of RGB in ``[0, 1]`` (3 numbers or one).
        input_size: ``None`` (run at the image size rounded to ``multiple_of``), an int (the
            short side, keeping the aspect ratio, when ``keep_aspect``; else the square side) or an
            exact ``(h, w)``.
        output: ``"inverse"`` (relative inverse depth), ``"depth"``, or ``"depth-pro"`` (the module
            returns ``(canonical_inverse_depth, fov_deg)`` as ml-depth-pro's ``DepthPro.forward``;
            the estimator returns metric depth, ``output_kind == "depth"``).
        interpolation: image resize, ``"bicubic"`` or ``"bilinear"``.
        output_interpolation: prediction resize, ``"bilinear"`` or ``"bicubic"``.
        output_align_corners: ``align_corners`` of the prediction resize.
        multiple_of: network sides must be multiples of this.
        keep_aspect: how an int ``input_size`` is read (see above).

    Shape:
        - images: ``(B, 3, H, W)`` or ``(3, H, W)``, float RGB in ``[0, 1]``, on the module's device.
        - output: ``(B, 1, H, W)`` (or ``(1, H, W)``) float32, NaN = invalid.
    """

    def __init__(
        self,
        module: nn.Module,
        *,
        mean: Union[float, Sequence[float]] = (0.0, 0.0, 0.0),
        std: Union[float, Sequence[float]] = (1.0, 1.0, 1.0),
        input_size: SizeArg = None,
        output: str = "inverse",
        interpolation: str = "bicubic",
        output_interpolation: str = "bilinear",
        output_align_corners: bool = False,
        multiple_of: int = 1,
        keep_aspect: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(module, nn.Module):
            raise InvalidInputError(f"module must be a torch.nn.Module, got {describe(module)}")
        self.module = module
        self.mean = _channel_vector("mean", mean)
        self.std = _channel_vector("std", std)
        if any(s == 0 for s in self.std):
            raise InvalidInputError(f"std must be non-zero, got {std!r}")
        self.input_size = _check_size_arg("input_size", input_size)
        self.output = check_choice("output", output, ("inverse", "depth", "depth-pro"))
        self.output_kind = "inverse" if output == "inverse" else "depth"
        self.interpolation = check_choice("interpolation", interpolation, ("bicubic", "bilinear"))
        self.output_interpolation = check_choice(
            "output_interpolation", output_interpolation, ("bilinear", "bicubic"))
        if not isinstance(output_align_corners, bool):
            raise InvalidInputError(f"output_align_corners must be a bool, got {describe(output_align_corners)}")
        self.output_align_corners = output_align_corners
        self.multiple_of = check_positive("multiple_of", multiple_of, integer=True)
        if not isinstance(keep_aspect, bool):
            raise InvalidInputError(f"keep_aspect must be a bool, got {describe(keep_aspect)}")
        self.keep_aspect = keep_aspect
        if isinstance(self.input_size, tuple) and (
            self.input_size[0] % multiple_of or self.input_size[1] % multiple_of
        ):
            raise InvalidInputError(f"input_size must be multiples of {multiple_of}, got {input_size!r}")

    @classmethod
    def from_family(cls, module: nn.Module, family: str, *, input_size: SizeArg = None) -> "TorchDepth":
        """A :class:`TorchDepth` with ``family``'s preprocessing (e.g. the PyTorch Depth Anything v2).

        ``input_size=None`` uses the family default (518 short side, 256 or 1536 square).
        """
        spec = family_spec(family)
        return cls(
            module, mean=spec.mean, std=spec.std,
            input_size=spec.default_size if input_size is None else input_size,
            output="depth-pro" if family == "depth-pro" else spec.output_kind,
            interpolation=spec.interpolation, output_interpolation=spec.output_interpolation,
            output_align_corners=spec.output_align_corners, multiple_of=spec.multiple_of,
            keep_aspect=spec.resize == "lower_bound",
        )

    def network_size(self, height: int, width: int) -> Tuple[int, int]:
        """The ``(h, w)`` the module is run at for an image of ``height x width``."""
        size = self.input_size
        m = self.multiple_of
        if size is None:
            return _constrain_to_multiple(height, m, m), _constrain_to_multiple(width, m, m)
        return depth_input_size(height, width, size=size, multiple_of=m,
                                resize="lower_bound" if self.keep_aspect else "square")

    @torch.no_grad()
    def forward(self, images: torch.Tensor, focal_px: Union[None, float, torch.Tensor] = None) -> torch.Tensor:
        """Depth of each image; see the class docstring for shapes."""
        batch, unbatched = _check_images(images)
        if focal_px is not None and self.output != "depth-pro":
            raise InvalidInputError("focal_px is only used with output='depth-pro'")
        b, _, height, width = batch.shape
        x = _prepare(batch, self.network_size(height, width), self.mean, self.std, self.interpolation)
        pred, fov = _split_module_output(self.module(x))
        pred = _as_b1hw(pred.float(), b, "module output")
        if self.output == "depth-pro":
            depth = depth_pro_metric_depth(pred, (height, width), fov_deg=fov, focal_px=focal_px,
                                           mode=self.output_interpolation)
        else:
            depth = resize_depth_prediction(pred, (height, width), mode=self.output_interpolation,
                                            align_corners=self.output_align_corners)
        depth = _mark_invalid(depth, self.output_kind)
        return depth[0] if unbatched else depth


def build_depth_estimator(
    path: Union[str, os.PathLike],
    family: str = "auto",
    device: Union[str, torch.device] = "cpu",
    **kwargs: Any,
) -> OnnxDepth:
    """The depth estimator for ``--depth-model PATH [--depth-family F]`` on the command line.

    Args:
        path: an ``.onnx`` export (PyTorch checkpoints are not loaded here: wrap the module with
            :class:`TorchDepth` instead).
        family: ``"auto"`` or one of :data:`DEPTH_FAMILIES`.
        device: ``"cpu"`` or ``"cuda[:N]"``.
        **kwargs: passed to :class:`OnnxDepth` (``input_size``, ``providers``, ``threads``).
    """
    if isinstance(path, (str, os.PathLike)) and not isinstance(path, bytes):
        suffix = Path(path).suffix.lower()
        if suffix in (".pt", ".pth", ".ckpt", ".safetensors", ".bin"):
            raise InvalidInputError(
                f"depth model {str(path)!r} is a PyTorch/weights file; --depth-model takes an ONNX "
                f"export (.onnx). Export it (see docs/depth_models.md) or wrap the module with TorchDepth"
            )
    return OnnxDepth(path, family=family, device=device, **kwargs)
