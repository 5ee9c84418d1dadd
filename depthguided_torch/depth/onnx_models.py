"""ONNX depth models through onnxruntime: the model file checked, the session loaded, the graph read to
tell the family (:func:`detect_depth_family`), the inputs and outputs checked, the execution
providers for a device."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ..core.check import InvalidInputError, describe
from .errors import DepthModelError, DepthModelNotFoundError
from .families import DEPTH_FAMILIES

__all__ = ["detect_depth_family"]


_WARNED: set = set()


def warn_once(key: str, message: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def check_model_file(path: Any) -> Path:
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


def load_session(path: Path, providers: List[Any], threads: Optional[int]):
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


def static_dim(dim: Any) -> Optional[int]:
    return int(dim) if isinstance(dim, (int, np.integer)) and dim > 0 else None


def _fmt_shape(shape: Sequence[Any]) -> str:
    return "[" + ", ".join(str(d) if d is not None else "?" for d in shape) + "]"


def is_fov_output(name: str, shape: Sequence[Any]) -> bool:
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


def detect_family(path: Path, session) -> Tuple[Optional[str], str]:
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
    hw = (static_dim(shape[2]), static_dim(shape[3])) if len(shape) == 4 else (None, None)
    out_names = [o.name for o in outs]
    evidence: Dict[str, List[str]] = {f: [] for f in DEPTH_FAMILIES}
    if len(outs) == 2 and any(is_fov_output(o.name, o.shape) for o in outs):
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
    p = check_model_file(path)
    session = load_session(p, ["CPUExecutionProvider"], None)
    check_io(p, session)
    family, why = detect_family(p, session)
    if family is None:
        raise DepthModelError(undetectable_message(p, session, why))
    return family


def undetectable_message(path: Path, session, why: str) -> str:
    return (
        f"cannot tell which depth network family {str(path)!r} is ({_describe_io(session)}; found "
        f"{why}); pass family= one of {DEPTH_FAMILIES} (or --depth-family on the command line)"
    )


ORT_TYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(double)": np.float64}


def check_io(path: Path, session) -> None:
    inputs = session.get_inputs()
    if len(inputs) != 1:
        raise DepthModelError(
            f"ONNX depth model {str(path)!r} must have exactly one image input, got {len(inputs)} "
            f"({_describe_io(session)})"
        )
    inp = inputs[0]
    shape = list(inp.shape)
    if len(shape) != 4 or (static_dim(shape[1]) not in (None, 3)):
        raise DepthModelError(
            f"ONNX depth model {str(path)!r} input {inp.name!r} must be an image batch (B, 3, H, W), "
            f"got shape {_fmt_shape(shape)}"
        )
    if inp.type not in ORT_TYPES:
        raise DepthModelError(
            f"ONNX depth model {str(path)!r} input {inp.name!r} must be a float tensor, got {inp.type}"
        )
    if not session.get_outputs():
        raise DepthModelError(f"ONNX depth model {str(path)!r} has no outputs")


def resolve_providers(device: Any, providers: Optional[Sequence[Any]]) -> Tuple[List[Any], torch.device]:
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
    warn_once(
        "no-cuda-ep",
        f"device={str(device)!r} asks for CUDA, but this onnxruntime has no CUDAExecutionProvider "
        f"(available: {available}); install onnxruntime-gpu. Running the depth model on CPU.",
    )
    return ["CPUExecutionProvider"], torch.device("cpu")
