"""Warm start from an exported ONNX model: its initializers → a torch state dict.

``export_onnx`` (torch's TorchScript exporter, BatchNorm kept as ``BatchNormalization``
nodes, no folding) names every initializer after the parameter or buffer it came from
(``b0.conv.weight``, ``b0.bn.running_var``, ...), so a model exported from
``lsc.models.yolov8_seg`` maps back onto an architecturally identical torch model by name
and shape. The activation is not stored in the weights: the checked-in HardSwish model's
weights load into a SiLU model of the same layout (what the SiLU fine-tune starts from).

Only ``num_batches_tracked`` buffers are absent from an export (BN momentum is set, so
they are unused); they keep the target model's values. Any other missing parameter, a
shape mismatch or a parameter-named initializer (``*.weight``, ``*.bias``, BN statistics)
the model lacks is an ``LscInputError``: the ONNX does not come from this layout.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnx.numpy_helper
import torch
from torch import nn

from lsc.errors import LscInputError

UNEXPORTED_SUFFIX = ".num_batches_tracked"
PARAMETER_SUFFIXES = (".weight", ".bias", ".running_mean", ".running_var")


def read_initializers(path: str | Path, flag: str = "--init-onnx") -> dict[str, np.ndarray]:
    """name → array of every initializer of the ONNX file at ``path``, or LscInputError."""
    path = Path(path)
    if not path.is_file():
        raise LscInputError(f"{flag}: no ONNX file {path}")
    try:
        graph = onnx.load(str(path)).graph
    except Exception as e:  # protobuf raises DecodeError and others for a non-ONNX file
        raise LscInputError(f"{flag}: {path} is not a readable ONNX model ({type(e).__name__})") from None
    return {t.name: onnx.numpy_helper.to_array(t) for t in graph.initializer}


def state_dict_from_initializers(inits: dict[str, np.ndarray], model: nn.Module,
                                 source: str = "the ONNX model", flag: str = "--init-onnx") -> dict:
    """``model``'s state dict with every entry replaced by the initializer of the same name
    (``num_batches_tracked`` kept); LscInputError names the first mismatch."""
    out = {}
    for name, tensor in model.state_dict().items():
        if name.endswith(UNEXPORTED_SUFFIX):
            out[name] = tensor
            continue
        if name not in inits:
            raise LscInputError(f"{flag}: {source} has no initializer {name!r}; not an export of this model")
        value = torch.from_numpy(np.array(inits[name], copy=True))
        if tuple(value.shape) != tuple(tensor.shape):
            raise LscInputError(f"{flag}: {name} is {tuple(value.shape)} in {source}, "
                                f"the model expects {tuple(tensor.shape)}")
        out[name] = value.to(tensor.dtype)
    unused = sorted(k for k in inits if k not in out and k.endswith(PARAMETER_SUFFIXES))
    if unused:
        raise LscInputError(f"{flag}: {source} has {len(unused)} parameters this model lacks "
                            f"(first {unused[0]!r}); not an export of this model")
    return out


def state_dict_from_onnx(path: str | Path, model: nn.Module, flag: str = "--init-onnx") -> dict:
    """``state_dict_from_initializers(read_initializers(path), model)``."""
    return state_dict_from_initializers(read_initializers(path, flag), model, str(path), flag)
