"""The slow model (the full ResNet-18, fp32), the model card, and the PTQ twin kept for comparison.

* :func:`build_slow` is ``torchvision.models.resnet18(weights=None)`` with a 2-output regression head
  (``d / 10``, ``theta / 30``); :func:`load_slow` loads the shipped weights.
* :func:`build_ptq_twin` turns the same weights into torchvision's quantizable ResNet-18, fuses
  conv+bn+relu, calibrates activation ranges on given images and converts it to int8 (static post-training
  quantization, the ``x86`` engine); :func:`load_fast` loads such a saved state dict. This was the fast tier
  before it had a network of its own (:mod:`perception.fast_tier`): its error is input-independent
  quantization noise, which ``edgecloud-perception gap-analysis --fast ptq`` shows.
* :class:`ModelCard` reads ``model_card.json``: which weights, preprocessing and outputs each tier has.
* An int8 model runs with the quantized engine that :func:`perception.engines.quant_engine` names.

``torch.ao.quantization`` still works in this torch but warns that it is deprecated in favour of torchao;
:func:`quantization_warnings_filtered` silences exactly those warnings around the calls that raise them.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torchvision
from numpy.typing import NDArray
from torch import nn
from torchvision.models import quantization as tvq

from perception.engines import QUANT_ENGINE, quant_engine
from perception.errors import ArtifactError

__all__ = [
    "ASSETS",
    "ModelCard",
    "build_ptq_twin",
    "build_slow",
    "load_fast",
    "load_slow",
    "quantization_warnings_filtered",
    "weights_identity",
]

ASSETS = Path(__file__).parent / "assets"
SLOW_WEIGHTS = ASSETS / "resnet18_taxinet_fp32.pt"
MODEL_CARD = ASSETS / "model_card.json"
NUM_OUTPUTS = 2


# The deprecation notices that eager-mode quantization raises in this torch, matched by message.
_QUANT_DEPRECATIONS = (
    r"torch\.ao\.quantization is deprecated",
    r"torch\.quantize_per_tensor, torch\.quantize_per_channel and other quantized tensor creation functions",
    r"Please use quant_min and quant_max to specify the range for observers",
    r"TypedStorage is deprecated",
)


@contextlib.contextmanager
def quantization_warnings_filtered(*, uncalibrated: bool = False) -> Iterator[None]:
    """Silence the deprecation warnings of ``torch.ao.quantization`` (and only those).

    ``uncalibrated=True`` also silences "must run observer before calling calculate_qparams", raised when
    a model is converted without calibration only to receive a saved int8 state dict.
    """
    with warnings.catch_warnings():
        for pattern in _QUANT_DEPRECATIONS:
            warnings.filterwarnings("ignore", message=pattern)
        if uncalibrated:
            warnings.filterwarnings("ignore", message=r"must run observer before calling calculate_qparams")
        yield


def build_slow() -> nn.Module:
    """ResNet-18 with random weights and a 2-output regression head."""
    return torchvision.models.resnet18(weights=None, num_classes=NUM_OUTPUTS)


def _quantizable(state_dict: dict[str, torch.Tensor]) -> nn.Module:
    with quantization_warnings_filtered():
        m = tvq.resnet18(weights=None, quantize=False, num_classes=NUM_OUTPUTS)
    missing, unexpected = m.load_state_dict(state_dict, strict=False)
    if missing or unexpected:
        raise ArtifactError(f"weights do not fit the quantizable ResNet-18 (missing {missing[:3]}, "
                            f"unexpected {unexpected[:3]})")
    m.eval()
    with quantization_warnings_filtered():
        m.fuse_model(is_qat=False)
    return m


def _prepare(m: nn.Module, engine: str = QUANT_ENGINE) -> nn.Module:
    """Observers for :data:`QUANT_ENGINE`'s scheme; the weights will be packed for ``engine``."""
    torch.backends.quantized.engine = engine
    with quantization_warnings_filtered():
        m.qconfig = torch.ao.quantization.get_default_qconfig(QUANT_ENGINE)
        torch.ao.quantization.prepare(m, inplace=True)
    return m


def build_ptq_twin(slow_state: dict[str, torch.Tensor], calibration_inputs: torch.Tensor, *,
               batch_size: int = 32) -> nn.Module:
    """Static int8 PTQ of the slow model's weights, calibrated on ``calibration_inputs`` (N, 3, H, W)."""
    m = _prepare(_quantizable(copy.deepcopy(slow_state)))
    with torch.inference_mode():
        for i in range(0, calibration_inputs.shape[0], batch_size):
            m(calibration_inputs[i:i + batch_size])
    with quantization_warnings_filtered():
        torch.ao.quantization.convert(m, inplace=True)
    return m.eval()


def load_slow(path: str | Path = SLOW_WEIGHTS) -> nn.Module:
    """The trained fp32 model, in eval mode."""
    m = build_slow()
    m.load_state_dict(_load_state(path))
    return m.eval()


def load_fast(path: str | Path, *, engine: str = "auto") -> nn.Module:
    """The int8 model from a saved quantized state dict (the structure is rebuilt, then filled), packed for
    :func:`quant_engine` ``(engine)``, which becomes the process's quantized engine."""
    state = _load_state(path)
    m = _prepare(_quantizable(build_slow().state_dict()), quant_engine(engine))
    with quantization_warnings_filtered(uncalibrated=True):
        torch.ao.quantization.convert(m, inplace=True)
        m.load_state_dict(state)
    return m.eval()


def _load_state(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ArtifactError(f"model weights not found: {p}")
    try:
        with quantization_warnings_filtered():
            return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        raise ArtifactError(f"cannot load weights from {p}: {exc}") from exc


def weights_identity(path: str | Path) -> str:
    """``<file name>@sha256:<first 16 hex digits>``: which weights produced a score (see the calibration)."""
    p = Path(path)
    h = hashlib.sha256()
    with p.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return f"{p.name}@sha256:{h.hexdigest()[:16]}"


@dataclass(frozen=True)
class ModelCard:
    """How the shipped weights were made, and what they measured (``model_card.json``).

    ``models`` has one entry per tier (``slow``, ``fast``): its ``architecture`` (``resnet18``, ``fast_tier``
    or ``ptq_twin``), ``weights`` (a file name beside the card), ``preprocess`` (the input contract) and
    ``outputs`` (column names: the regression, then any scores). ``data`` lists which images went where.
    """

    data: dict[str, Any]

    @classmethod
    def load(cls, path: str | Path = MODEL_CARD) -> ModelCard:
        p = Path(path)
        if not p.is_file():
            raise ArtifactError(f"model card not found: {p}")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise ArtifactError(f"model card {p} is not valid JSON: {exc}") from exc
        if not isinstance(data, dict) or not isinstance(data.get("models"), dict):
            raise ArtifactError(f"model card {p} has no 'models' section (written by an older edgecloud?)")
        return cls(data)

    def model(self, kind: str) -> dict[str, Any]:
        try:
            entry = self.data["models"][kind]
        except KeyError:
            raise ArtifactError(f"the model card has no {kind!r} model (it has: "
                                f"{', '.join(sorted(self.data['models']))})") from None
        for key in ("architecture", "weights", "preprocess"):
            if key not in entry:
                raise ArtifactError(f"the model card's {kind!r} entry lacks {key!r}")
        return dict(entry)

    def input_size(self, kind: str) -> tuple[int, int]:
        pre = self.model(kind)["preprocess"]
        return int(pre["height"]), int(pre["width"])


def predict_numpy(model: nn.Module, x: NDArray[np.float32], *, batch_size: int = 64) -> NDArray[np.float32]:
    """Forward a standardized batch ``(n, 3, H, W)`` in chunks; returns ``(n, 2)`` normalized outputs."""
    out = []
    with torch.inference_mode():
        for i in range(0, x.shape[0], batch_size):
            out.append(model(torch.from_numpy(x[i:i + batch_size])).numpy())
    return np.concatenate(out) if out else np.zeros((0, NUM_OUTPUTS), np.float32)
