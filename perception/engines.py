"""torch's quantized engines: which one an int8 model runs with.

The int8 models here are quantized with the ``x86`` engine's scheme (:data:`QUANT_ENGINE`), and every figure of
the model card and the selector's table was measured under it. A torch build without ``x86`` (aarch64 has
``qnnpack``) runs the same weights with another engine, whose kernels round differently: the answers differ in
their last digits, so the tier's figures there are that engine's to measure (``edgecloud-perception evaluate
--engine``, ``bench --engines``). This module imports torch only when an engine is resolved.
"""

from __future__ import annotations

from perception.errors import ArtifactError

__all__ = ["ENGINES", "QUANT_ENGINE", "quant_engine"]

#: the engine the int8 models are quantized with, and under which the shipped figures were measured
QUANT_ENGINE = "x86"
#: torch's quantized engines, in the order ``auto`` takes the first that this build supports
ENGINES = ("x86", "fbgemm", "onednn", "qnnpack")


def quant_engine(requested: str = "auto") -> str:
    """The quantized engine to run an int8 model with: ``requested``, or with ``"auto"`` the first of
    :data:`ENGINES` that this torch supports (``x86`` on x86-64, ``qnnpack`` on aarch64).

    Raises :class:`~perception.errors.ArtifactError` for an engine this torch build does not have.
    """
    import torch

    supported = [e for e in torch.backends.quantized.supported_engines if e != "none"]
    if requested == "auto":
        for e in ENGINES:
            if e in supported:
                return e
        raise ArtifactError(f"this torch build has no quantized engine to run an int8 model (it has {supported})")
    if requested not in ENGINES:
        raise ArtifactError(f"unknown quantized engine {requested!r} (auto, {', '.join(ENGINES)})")
    if requested not in supported:
        raise ArtifactError(f"this torch build has no {requested!r} quantized engine (it has {', '.join(supported)})")
    return requested
