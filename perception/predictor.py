"""Serving a perception model in three timed stages: ``preprocess -> infer -> postprocess``.

The same :class:`Predictor` runs the int8 model on the edge and the fp32 model in the cloud; both use the
shared :class:`perception.preprocess.Preprocessor`, so an image gives the same tensor on either side.
Inference runs under ``torch.inference_mode()``; callers that serve requests run :meth:`Predictor.predict`
off the event loop (it holds the GIL only between torch kernels).
"""

from __future__ import annotations

import threading
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray
from PIL import Image
from torch import nn

from perception.engines import quant_engine
from perception.errors import ArtifactError
from perception.models import MODEL_CARD, ModelCard, load_fast, load_slow, weights_identity
from perception.preprocess import Preprocessor
from perception.runway import D_NORM, LABEL_BOX, THETA_NORM

__all__ = ["Prediction", "Predictor", "StageTimings", "load_model", "trace_for_serving"]

ModelKind = Literal["fast", "slow"]
ImageInput = bytes | Image.Image | NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class StageTimings:
    """Milliseconds spent per stage for one batch (shared by every image of it)."""

    preprocess_ms: float
    inference_ms: float
    postprocess_ms: float
    batch_size: int

    def to_dict(self) -> dict[str, float | int]:
        return {"preprocess_ms": self.preprocess_ms, "inference_ms": self.inference_ms,
                "postprocess_ms": self.postprocess_ms, "batch_size": self.batch_size}


@dataclass(frozen=True, slots=True)
class Prediction:
    """One model's answer for one image, in physical units and normalized (``d / 10``, ``theta / 30``).

    ``scores`` are the scalars a fast tier emits beside its answer (``{"gap_head": s}``), empty for the slow
    model; the selector reads them by name.
    """

    model: ModelKind
    d_m: float
    theta_deg: float
    timings: StageTimings
    scores: dict[str, float] = field(default_factory=dict)

    @property
    def normalized(self) -> tuple[float, float]:
        return (self.d_m / D_NORM, self.theta_deg / THETA_NORM)

    @property
    def vector(self) -> NDArray[np.float64]:
        """The normalized output as the selector sees it."""
        return np.array(self.normalized)

    def to_dict(self) -> dict[str, Any]:
        d, th = self.normalized
        return {"model": self.model, "d_m": self.d_m, "theta_deg": self.theta_deg,
                "normalized": {"d": d, "theta": th}, "scores": dict(self.scores), "timings": self.timings.to_dict()}


# torch.jit still works in this torch but warns that it is deprecated; the int8 model's quantization scale and
# zero point become constants of the trace, which is what they are. Exactly these warnings are silenced.
_TRACE_WARNINGS = (
    (FutureWarning, r"`torch\.jit\.(trace|trace_method|freeze)` is deprecated"),
    (torch.jit.TracerWarning, r"Converting a tensor to a Python (float|integer) might cause the trace"),
)


def trace_for_serving(model: nn.Module, example: torch.Tensor) -> torch.jit.ScriptModule:
    """The model traced and frozen with TorchScript: the same kernels without Python between them, which at
    the fast tier's small inputs is most of its latency. Exact for every batch size (checked in the tests)."""
    with warnings.catch_warnings(), torch.inference_mode():
        for category, pattern in _TRACE_WARNINGS:
            warnings.filterwarnings("ignore", message=pattern, category=category)
        return torch.jit.freeze(torch.jit.trace(model.eval(), example))


def load_model(kind: str, folder: Path, card: ModelCard, *,
               engine: str = "auto") -> tuple[nn.Module, Preprocessor, tuple[str, ...], str]:
    """The model of tier ``kind`` described by the card: module, preprocessing, score names, identity. An int8
    model is packed for :func:`perception.engines.quant_engine` ``(engine)``."""
    entry = card.model(kind)
    pre = Preprocessor.from_dict(entry["preprocess"])
    path = folder / str(entry["weights"])
    arch = entry["architecture"]
    if arch == "resnet18":
        model = load_slow(path)
    elif arch == "fast_tier":
        from perception.fast_tier import load_fast_tier

        model = load_fast_tier(path, hidden=int(entry.get("hidden", 128)), views=entry.get("views", 1),
                               engine=engine)
    elif arch == "ptq_twin":
        model = load_fast(path, engine=engine)
    else:
        raise ArtifactError(f"unknown architecture {arch!r} for the {kind} model (resnet18, fast_tier or ptq_twin)")
    outputs = tuple(entry.get("outputs", ("d", "theta")))
    if outputs[:2] != ("d", "theta"):
        raise ArtifactError(f"the {kind} model's outputs must start with d, theta (card says {outputs})")
    return model, pre, outputs[2:], weights_identity(path)


class Predictor:
    """A loaded model with its preprocessing.

    Example::

        >>> slow = Predictor.load("slow")                       # doctest: +SKIP
        >>> [p] = slow.predict([open("frame.png", "rb").read()])  # doctest: +SKIP
        >>> p.d_m, p.theta_deg, p.timings.inference_ms            # doctest: +SKIP
    """

    def __init__(self, model: nn.Module, preprocessor: Preprocessor, kind: ModelKind, *, threads: int | None = None,
                 score_names: Sequence[str] = (), identity: str | None = None, clip: bool = True,
                 trace: bool = False, engine: str | None = None):
        #: the module as built (attributes, submodules); ``model`` is what runs, traced when ``trace``
        self.eager = model.eval()
        example = torch.zeros(1, 3, preprocessor.height, preprocessor.width)
        self.model: nn.Module = trace_for_serving(self.eager, example) if trace else self.eager
        #: the names of the views of a frame the model takes (the frame first; see
        #: :func:`perception.fast_tier.view_kinds`)
        self.view_kinds: tuple[str, ...] = tuple(getattr(model, "view_kinds", ("frame",)))
        #: answers are clipped to the label box (no pose outside it is ever generated), which is what makes
        #: the selector's M a physical bound on the loss gap
        self.clip = clip
        self.preprocessor = preprocessor
        self.kind = kind
        #: names of the output columns after ``d`` and ``theta``: the scores a fast tier emits
        self.score_names = tuple(score_names)
        #: which weights these are (file name and hash), for checking a calibration against them
        self.identity = identity
        #: the quantized engine an int8 model's weights are packed for (``None``: a float model); some int8
        #: kernels follow the process's engine setting, so every forward runs with this one
        self.engine = engine
        if threads is not None:
            torch.set_num_threads(threads)
        # Eager quantized modules are not re-entrant across threads; one forward at a time per model.
        self._lock = threading.Lock()

    @classmethod
    def load(cls, kind: ModelKind, *, assets: str | Path | None = None, threads: int | None = None,
             trace: bool = True, engine: str = "auto") -> Predictor:
        """The shipped model ``kind`` with the preprocessing recorded in its model card, traced for serving
        (``trace=False`` keeps the eager module); an int8 model runs with the quantized engine ``engine``
        (:func:`perception.engines.quant_engine`: ``auto`` is ``x86``, the card's, where torch has it)."""
        if kind not in ("fast", "slow"):
            raise ArtifactError(f"unknown model kind {kind!r} (fast or slow)")
        folder = Path(assets) if assets is not None else MODEL_CARD.parent
        card = ModelCard.load(folder / MODEL_CARD.name)
        packed = None if card.model(kind)["architecture"] == "resnet18" else quant_engine(engine)
        model, pre, scores, identity = load_model(kind, folder, card, engine=engine)
        if threads is not None:
            torch.set_num_threads(threads)
        return cls(model, pre, kind, score_names=scores, identity=identity, trace=trace, engine=packed)

    @property
    def views(self) -> int:
        """How many views of a frame the model takes (one per name in :attr:`view_kinds`)."""
        return len(self.view_kinds)

    def warmup(self, n: int = 3) -> None:
        x = np.zeros((self.preprocessor.height, self.preprocessor.width, 3), dtype=np.uint8)
        for _ in range(n):
            self.predict([x])

    def infer_tensor(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        """The raw model on a standardized batch ``(n, 3, H, W)``: ``(n, 2 + len(score_names))`` outputs, the
        normalized regression first."""
        with self._lock, torch.inference_mode():
            if self.engine is not None and torch.backends.quantized.engine != self.engine:
                torch.backends.quantized.engine = self.engine
            y = self.model(torch.from_numpy(x)).numpy()
        if self.clip:
            np.clip(y[:, :2], LABEL_BOX[0], LABEL_BOX[1], out=y[:, :2])
        return y

    def outputs(self, x: NDArray[np.float32], *,
                batch_size: int = 64) -> tuple[NDArray[np.float64], dict[str, NDArray[np.float64]]]:
        """A standardized batch in chunks: the normalized answers ``(n, 2)`` and each score ``(n,)``."""
        parts = [self.infer_tensor(x[i:i + batch_size]) for i in range(0, x.shape[0], batch_size)]
        y = np.concatenate(parts).astype(np.float64) if parts else np.zeros((0, 2 + len(self.score_names)))
        return y[:, :2], {name: y[:, 2 + k] for k, name in enumerate(self.score_names)}

    def prediction(self, row: NDArray[np.float32], timings: StageTimings) -> Prediction:
        """One output row of :meth:`infer_tensor` as a :class:`Prediction` (for callers that batch)."""
        scores = {n: float(row[2 + k]) for k, n in enumerate(self.score_names)}
        return Prediction(self.kind, float(row[0] * D_NORM), float(row[1] * THETA_NORM), timings, scores)

    def predict(self, images: Sequence[ImageInput]) -> list[Prediction]:
        """Predict a batch; raises :class:`perception.errors.InputError` on an unusable image."""
        if not images:
            return []
        t0 = time.perf_counter()
        x = np.stack([self.preprocessor(im) for im in images])
        t1 = time.perf_counter()
        y = self.infer_tensor(x)
        t2 = time.perf_counter()
        d = (y[:, 0] * D_NORM).astype(float).tolist()
        th = (y[:, 1] * THETA_NORM).astype(float).tolist()
        names = self.score_names
        scores = [{n: float(row[2 + k]) for k, n in enumerate(names)} for row in y] if names else [{}] * len(d)
        t3 = time.perf_counter()
        timings = StageTimings(1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t3 - t2), len(images))
        return [Prediction(self.kind, di, ti, timings, sc) for di, ti, sc in zip(d, th, scores, strict=True)]
