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

import os
from pathlib import Path
from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from ..core.check import InvalidInputError, check_choice, check_positive, describe
from .errors import DepthModelError
from .families import DEPTH_FAMILIES, family_spec
from .onnx_models import (
    ORT_TYPES,
    check_io,
    check_model_file,
    detect_family,
    is_fov_output,
    load_session,
    resolve_providers,
    static_dim,
    undetectable_message,
    warn_once,
)
from .processing import (
    SizeArg,
    as_b1hw,
    channel_vector,
    check_depth_images,
    check_size_arg,
    constrain_to_multiple,
    depth_input_size,
    depth_pro_metric_depth,
    mark_invalid,
    resize_and_normalise,
    resize_depth_prediction,
)

__all__ = ["OnnxDepth", "TorchDepth", "build_depth_estimator"]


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
        input_size = check_size_arg("input_size", input_size)
        if threads is not None:
            check_positive("threads", threads, integer=True)
        ort_providers, run_device = resolve_providers(device, providers)
        self.path = check_model_file(path)
        self._session = load_session(self.path, ort_providers, threads)
        self.providers = list(self._session.get_providers())
        if run_device.type == "cuda" and "CUDAExecutionProvider" not in self.providers:
            warn_once(
                "cuda-ep-failed",
                "onnxruntime could not start the CUDAExecutionProvider (check the CUDA/cuDNN "
                "libraries onnxruntime-gpu needs); running the depth model on CPU.",
            )
        check_io(self.path, self._session)

        if family == "auto":
            detected, why = detect_family(self.path, self._session)
            if detected is None:
                raise DepthModelError(undetectable_message(self.path, self._session, why))
            family, self.detection = detected, why
        else:
            self.detection = "given by the caller"
        self.family = family
        self.spec = family_spec(family)
        self.output_kind = self.spec.output_kind

        inp = self._session.get_inputs()[0]
        self.input_name = inp.name
        self._input_dtype = ORT_TYPES[inp.type]
        shape = list(inp.shape)
        self.fixed_batch = static_dim(shape[0])
        fixed_h, fixed_w = static_dim(shape[2]), static_dim(shape[3])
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
            fov = [o for o in outputs if is_fov_output(o.name, o.shape)]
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
        pred = as_b1hw(pred, c, f"output {self._depth_name!r} of {str(self.path)!r}")[:n]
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
        batch, unbatched = check_depth_images(images)
        if focal_px is not None and self.family != "depth-pro":
            raise InvalidInputError(f"focal_px is only used by the depth-pro family, not {self.family}")
        b, _, height, width = batch.shape
        size = self.network_size(height, width)
        x = resize_and_normalise(batch, size, self.spec.mean, self.spec.std, self.spec.interpolation)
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
        depth = mark_invalid(depth, self.output_kind)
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
        self.mean = channel_vector("mean", mean)
        self.std = channel_vector("std", std)
        if any(s == 0 for s in self.std):
            raise InvalidInputError(f"std must be non-zero, got {std!r}")
        self.input_size = check_size_arg("input_size", input_size)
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
            return constrain_to_multiple(height, m, m), constrain_to_multiple(width, m, m)
        return depth_input_size(height, width, size=size, multiple_of=m,
                                resize="lower_bound" if self.keep_aspect else "square")

    @torch.no_grad()
    def forward(self, images: torch.Tensor, focal_px: Union[None, float, torch.Tensor] = None) -> torch.Tensor:
        """Depth of each image; see the class docstring for shapes."""
        batch, unbatched = check_depth_images(images)
        if focal_px is not None and self.output != "depth-pro":
            raise InvalidInputError("focal_px is only used with output='depth-pro'")
        b, _, height, width = batch.shape
        x = resize_and_normalise(batch, self.network_size(height, width), self.mean, self.std, self.interpolation)
        pred, fov = _split_module_output(self.module(x))
        pred = as_b1hw(pred.float(), b, "module output")
        if self.output == "depth-pro":
            depth = depth_pro_metric_depth(pred, (height, width), fov_deg=fov, focal_px=focal_px,
                                           mode=self.output_interpolation)
        else:
            depth = resize_depth_prediction(pred, (height, width), mode=self.output_interpolation,
                                            align_corners=self.output_align_corners)
        depth = mark_invalid(depth, self.output_kind)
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
