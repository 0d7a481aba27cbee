"""The fast tier: an int8 ResNet-18 student that answers and says how far it expects to be from the slow model.

The network (:class:`FastTierNet`) is torchvision's quantizable ResNet-18 trunk (``weights=None``) with two
float heads on its pooled features:

* ``head``: the regression ``(d / 10, theta / 30)``, distilled from the slow model;
* ``gap_head``: a score ``s`` trained to rank inputs by the loss gap ``L(y_fast, y_slow)`` (it approximates
  ``log E[L(y_fast, y_slow) | x]``; only its order matters, since the selector maps it to an expected gap with
  an isotonic table fitted on held-out pairs).

Its forward pass returns ``(n, 3)``: the two regression outputs and the score.

A tier may see every frame in several *views* (:data:`VIEW_KINDS`), all as one batch through the trunk: the
frame itself, its mirror image (``"mirror"``; its answer is negated back, since mirroring negates ``d`` and
``theta``) and photometric copies (``"gamma"``: the pixels in [0, 1] raised to :data:`GAMMA`, which darkens the
mid-tones as dusk does; ``"bright"``: raised to ``1 / GAMMA``, which lifts the shadows, and a night frame's
near-black ground most; the pose, so the answer, is unchanged). The answer is the views' mean; the gap head
reads every view's features and answer, so their disagreement is among its inputs. The trunk is trained
quantization-aware (``torch.ao`` eager QAT, ``x86`` engine) and converted to int8; both heads stay in float
behind a ``DeQuantStub`` (a 512-wide linear layer costs nothing next to the convolutions, and keeping the
output layer in float removes the 0.0156 output grid an int8 ``fc`` imposes).

``torch.ao.quantization`` warns that it is deprecated in this torch;
:func:`perception.models.quantization_warnings_filtered` silences exactly those warnings.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.ao.quantization import DeQuantStub, QuantStub
from torchvision.models import quantization as tvq

from perception.engines import QUANT_ENGINE, quant_engine
from perception.errors import ArtifactError
from perception.models import quantization_warnings_filtered
from perception.preprocess import DEFAULT_MEAN, DEFAULT_STD

__all__ = [
    "FAST_TIER_OUTPUTS",
    "GAMMA",
    "GAP_SCORE",
    "PHOTOMETRIC_VIEWS",
    "VIEW_KINDS",
    "FastTierNet",
    "convert_fast_tier",
    "load_fast_tier",
    "prepare_qat",
    "view_kinds",
]

#: Columns of the fast tier's output: the normalized regression, then the gap score.
FAST_TIER_OUTPUTS = ("d", "theta", "gap_score")
#: The name under which the selector sees the gap head's score.
GAP_SCORE = "gap_head"


#: The views a tier can see of a frame: the frame, its mirror image, a gamma-darkened and a brightened copy.
VIEW_KINDS = ("frame", "mirror", "gamma", "bright")
#: The exponent of the ``"gamma"`` view, on pixels in [0, 1]; the ``"bright"`` view's is its inverse.
GAMMA = 1.4
#: The views that raise the pixels in [0, 1] to a power, and their exponents.
PHOTOMETRIC_VIEWS = {"gamma": GAMMA, "bright": 1.0 / GAMMA}


def view_kinds(spec: int | str | Sequence[str]) -> tuple[str, ...]:
    """The views named by ``spec``: ``1`` (the frame), ``2`` (the frame and its mirror image, as model cards and
    training records before named views say), ``"frame,mirror,gamma"`` or a sequence of names.

    Raises:
        ValueError: an unknown or repeated name, or a first view that is not ``"frame"``.
    """
    if isinstance(spec, bool):
        raise ValueError(f"views: not a view count or names: {spec!r}")
    if isinstance(spec, int):
        if spec not in (1, 2):
            raise ValueError(f"views: a count must be 1 or 2 (the frame, and its mirror), got {spec}; "
                             f"name the views for more ({', '.join(VIEW_KINDS)})")
        return VIEW_KINDS[:spec]
    if isinstance(spec, str):
        spec = spec.strip()
        if spec.isdigit():
            return view_kinds(int(spec))
        spec = [v.strip() for v in spec.split(",")]
    kinds = tuple(str(v) for v in spec)
    unknown = [v for v in kinds if v not in VIEW_KINDS]
    if unknown:
        raise ValueError(f"views: unknown view(s) {unknown}; known: {', '.join(VIEW_KINDS)}")
    if len(set(kinds)) != len(kinds):
        raise ValueError(f"views: a view is named twice in {list(kinds)}")
    if not kinds or kinds[0] != "frame":
        raise ValueError(f"views: the first view must be 'frame' (the frame as it is), got {list(kinds)}")
    return kinds


class FastTierNet(nn.Module):
    """ResNet-18 trunk (quantizable) + float regression head + float gap head.

    ``views`` (see :func:`view_kinds`): with more than the frame, every frame is also seen in the other views
    (one batch through the trunk): the answer is the mean of the views' answers in the frame's orientation,
    and the gap head reads all the views' features and answers. A photometric view (:data:`PHOTOMETRIC_VIEWS`)
    works on pixels, so the network holds the input normalization ``mean`` and ``std`` (the preprocessor's, per
    channel) as buffers of its state dict.
    """

    def __init__(self, hidden: int = 128, views: int | str | Sequence[str] = 1, *,
                 mean: Sequence[float] = DEFAULT_MEAN, std: Sequence[float] = DEFAULT_STD) -> None:
        super().__init__()
        #: the views' names, the frame first
        self.view_kinds = view_kinds(views)
        with quantization_warnings_filtered():
            base = tvq.resnet18(weights=None, quantize=False, num_classes=2)
        self.quant = QuantStub()
        self.conv1, self.bn1, self.relu, self.maxpool = base.conv1, base.bn1, base.relu, base.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = base.layer1, base.layer2, base.layer3, base.layer4
        self.avgpool = base.avgpool
        self.dequant = DeQuantStub()
        self.head = nn.Linear(512, 2)
        self.gap_head = nn.Sequential(nn.Linear(self.views * (512 + 2), hidden), nn.ReLU(inplace=True),
                                      nn.Linear(hidden, 1))
        self.hidden = hidden
        self.pixel_mean: torch.Tensor | None
        self.pixel_std: torch.Tensor | None
        if any(v in PHOTOMETRIC_VIEWS for v in self.view_kinds):
            if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
                raise ValueError(f"mean and std must be 3 per-channel values, std > 0; got {mean}, {std}")
            self.register_buffer("pixel_mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
            self.register_buffer("pixel_std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))
        else:
            self.pixel_mean = self.pixel_std = None

    @property
    def views(self) -> int:
        """How many views of a frame go through the trunk."""
        return len(self.view_kinds)

    def view(self, x: torch.Tensor, kind: str) -> torch.Tensor:
        """The normalized input ``x`` ``(n, 3, H, W)`` as view ``kind`` sees it."""
        if kind == "frame":
            return x
        if kind == "mirror":
            return torch.flip(x, dims=[3])
        if kind in PHOTOMETRIC_VIEWS:
            assert self.pixel_mean is not None and self.pixel_std is not None
            pixels = (x * self.pixel_std + self.pixel_mean).clamp(0.0, 1.0)
            return (pixels ** PHOTOMETRIC_VIEWS[kind] - self.pixel_mean) / self.pixel_std
        raise ValueError(f"unknown view {kind!r}")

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
        if self.views > 1:
            x = torch.cat([self.view(x, kind) for kind in self.view_kinds])
        f = self.features(x)
        y = self.head(f)
        fg = f.detach() if detach_gap else f
        # the score also sees the answer: an extreme pose is itself a sign of a hard frame
        g = torch.cat([fg, y.detach()], dim=1)
        if self.views == 1:
            return y[None], self.gap_head(g)[:, 0]
        answers, inputs = [], []
        for k, kind in enumerate(self.view_kinds):
            yk, gk = y[k * n:(k + 1) * n], g[k * n:(k + 1) * n]
            if kind == "mirror":
                # the mirrored view's answer flipped back, so that the head compares like with like
                yk, gk = -yk, torch.cat([gk[:, :512], -gk[:, 512:]], dim=1)
            answers.append(yk)
            inputs.append(gk)
        return torch.stack(answers), self.gap_head(torch.cat(inputs, dim=1))[:, 0]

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


def _empty_int8(hidden: int, views: int | str | Sequence[str], engine: str = QUANT_ENGINE) -> FastTierNet:
    """The int8 structure with unfilled parameters, ready for a saved state dict packed for ``engine``."""
    m = prepare_qat(FastTierNet(hidden, views), engine)
    m.eval()
    with quantization_warnings_filtered(uncalibrated=True):
        torch.ao.quantization.convert(m, inplace=True)
    return m


def load_fast_tier(path: str | Path, *, hidden: int = 128, views: int | str | Sequence[str] = 1,
                   engine: str = "auto") -> FastTierNet:
    """The shipped int8 fast tier from its state dict (the structure is rebuilt, then filled), packed for
    :func:`~perception.engines.quant_engine` ``(engine)``, which becomes the process's quantized engine.
    ``views`` are the tier's, as its model card names them (:func:`view_kinds`)."""
    from perception.models import _load_state

    state: dict[str, Any] = _load_state(path)
    m = _empty_int8(hidden, views, quant_engine(engine))
    try:
        with quantization_warnings_filtered():
            m.load_state_dict(state)
    except (RuntimeError, KeyError) as exc:
        raise ArtifactError(f"{path} is not a fast-tier state dict: {exc}") from exc
    return m.eval()
