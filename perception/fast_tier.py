"""The fast tier: an int8 ResNet-18 student that answers and says how far it expects to be from the slow model.

The network (:class:`FastTierNet`) is torchvision's quantizable ResNet-18 trunk (``weights=None``) with two
float heads on its pooled features:

* ``head``: the regression ``(d / 10, theta / 30)``, distilled from the slow model;
* ``gap_head``: a score ``s`` trained to rank inputs by the loss gap ``L(y_fast, y_slow)`` (it approximates
  ``log E[L(y_fast, y_slow) | x]``; only its order matters, since the selector maps it to an expected gap with
  an isotonic table fitted on held-out pairs).

Its forward pass returns ``(n, 3)``: the two regression outputs and the score. The trunk is trained
quantization-aware (``torch.ao`` eager QAT, ``x86`` engine) and converted to int8; both heads stay in float
behind a ``DeQuantStub`` (a 512-wide linear layer costs nothing next to the convolutions, and keeping the
output layer in float removes the 0.0156 output grid an int8 ``fc`` imposes).

``torch.ao.quantization`` warns that it is deprecated in this torch;
:func:`perception.models.quantization_warnings_filtered` silences exactly those warnings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.ao.quantization import DeQuantStub, QuantStub
from torchvision.models import quantization as tvq

from perception.engines import QUANT_ENGINE, quant_engine
from perception.errors import ArtifactError
from perception.models import quantization_warnings_filtered

__all__ = [
    "FAST_TIER_OUTPUTS",
    "GAP_SCORE",
    "FastTierNet",
    "convert_fast_tier",
    "load_fast_tier",
    "prepare_qat",
]

#: Columns of the fast tier's output: the normalized regression, then the gap score.
FAST_TIER_OUTPUTS = ("d", "theta", "gap_score")
#: The name under which the selector sees the gap head's score.
GAP_SCORE = "gap_head"


class FastTierNet(nn.Module):
    """ResNet-18 trunk (quantizable) + float regression head + float gap head.

    With ``views=2`` every frame is also seen mirrored (one batch of two through the trunk): the answer is the
    mean of the two views' answers (mirroring negates ``d`` and ``theta``), and the gap head reads both views'
    features and answers, so their disagreement is among its inputs.
    """

    def __init__(self, hidden: int = 128, views: int = 1) -> None:
        super().__init__()
        if views not in (1, 2):
            raise ValueError("views must be 1 or 2")
        self.views = views
        with quantization_warnings_filtered():
            base = tvq.resnet18(weights=None, quantize=False, num_classes=2)
        self.quant = QuantStub()
        self.conv1, self.bn1, self.relu, self.maxpool = base.conv1, base.bn1, base.relu, base.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = base.layer1, base.layer2, base.layer3, base.layer4
        self.avgpool = base.avgpool
        self.dequant = DeQuantStub()
        self.head = nn.Linear(512, 2)
        self.gap_head = nn.Sequential(nn.Linear(views * (512 + 2), hidden), nn.ReLU(inplace=True),
                                      nn.Linear(hidden, 1))
        self.hidden = hidden

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The pooled 512-d trunk features, in float.

        The trunk's output is dequantized *before* the average pooling: a quantized average would be rounded
        back onto the int8 grid of its input, which quantization-aware training (averaging fake-quantized
        values in float) never sees, and the gap head reads fine differences between these features."""
        x = self.quant(x)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.dequant(self.layer4(self.layer3(self.layer2(self.layer1(x)))))
        return torch.flatten(self.avgpool(x), 1)

    def both(self, x: torch.Tensor, *, detach_gap: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """The answer ``(n, 2)`` and the gap score ``(n,)``; ``detach_gap`` keeps the score's gradient out of
        the trunk."""
        y, s = self.both_views(x, detach_gap=detach_gap)
        return y.mean(dim=0), s

    def both_views(self, x: torch.Tensor, *, detach_gap: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Every view's answer ``(views, n, 2)``, in the frame's orientation (the mirrored view's ``d`` and
        ``theta`` negated back), and the gap score ``(n,)``. The answer of :meth:`both` is their mean."""
        n = x.shape[0]
        if self.views == 2:
            x = torch.cat([x, torch.flip(x, dims=[3])])
        f = self.features(x)
        y = self.head(f)
        fg = f.detach() if detach_gap else f
        # the score also sees the answer: an extreme pose is itself a sign of a hard frame
        g = torch.cat([fg, y.detach()], dim=1)
        if self.views == 2:
            y = torch.stack([y[:n], -y[n:]])
            # the mirrored view's answer flipped back, so that the head compares like with like
            g = torch.cat([g[:n], torch.cat([g[n:, :512], -g[n:, 512:]], dim=1)], dim=1)
        else:
            y = y[None]
        return y, self.gap_head(g)[:, 0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y, s = self.both(x)
        return torch.cat([y, s[:, None]], dim=1)

    def fuse_model(self, is_qat: bool) -> None:
        from torch.ao.quantization import fuse_modules, fuse_modules_qat

        fuse = fuse_modules_qat if is_qat else fuse_modules
        fuse(self, [["conv1", "bn1", "relu"]], inplace=True)
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            for block in layer:
                block.fuse_model(is_qat)


def prepare_qat(model: FastTierNet, engine: str = QUANT_ENGINE) -> FastTierNet:
    """Fuse conv+bn+relu and insert fake quantization in the trunk (heads stay float); in place. The scheme
    is :data:`~perception.engines.QUANT_ENGINE`'s; ``engine`` is the one the weights will be packed for."""
    torch.backends.quantized.engine = engine
    model.train()
    with quantization_warnings_filtered():
        model.fuse_model(is_qat=True)
        model.qconfig = torch.ao.quantization.get_default_qat_qconfig(QUANT_ENGINE)
        # the heads stay float: no qconfig, no observers
        model.head.qconfig = None  # type: ignore[assignment]
        model.gap_head.qconfig = None  # type: ignore[assignment]
        torch.ao.quantization.prepare_qat(model, inplace=True)
    return model


def convert_fast_tier(model: FastTierNet) -> FastTierNet:
    """The int8 model from a QAT-prepared one (in eval mode); in place."""
    torch.backends.quantized.engine = QUANT_ENGINE
    model.eval()
    with quantization_warnings_filtered():
        torch.ao.quantization.convert(model, inplace=True)
    return model


def _empty_int8(hidden: int, views: int, engine: str = QUANT_ENGINE) -> FastTierNet:
    """The int8 structure with unfilled parameters, ready for a saved state dict packed for ``engine``."""
    m = prepare_qat(FastTierNet(hidden, views), engine)
    m.eval()
    with quantization_warnings_filtered(uncalibrated=True):
        torch.ao.quantization.convert(m, inplace=True)
    return m


def load_fast_tier(path: str | Path, *, hidden: int = 128, views: int = 1, engine: str = "auto") -> FastTierNet:
    """The shipped int8 fast tier from its state dict (the structure is rebuilt, then filled), packed for
    :func:`~perception.engines.quant_engine` ``(engine)``, which becomes the process's quantized engine."""
    from perception.models import _load_state

    state: dict[str, Any] = _load_state(path)
    m = _empty_int8(hidden, views, quant_engine(engine))
    try:
        with quantization_warnings_filtered():
            m.load_state_dict(state)
    except (RuntimeError, KeyError) as exc:
        raise ArtifactError(f"{path} is not a fast-tier state dict: {exc}") from exc
    return m.eval()
