from __future__ import annotations

import pytest


@pytest.fixture
def first_scene(monkeypatch):
    """Draw with ``taxinet-v1``, six times faster to render than the shipped ``xplane``, for the tests of
    training mechanics: every chunk of 256 images is rendered whole, however few of them a tiny run asks for.
    Spawned render workers inherit it."""
    from perception.scenes import ENV

    monkeypatch.setenv(ENV, "taxinet-v1")


@pytest.fixture
def x86_twin():
    """The engine whose kernels torch's ``x86`` engine packs the int8 convolutions for on this CPU (its
    dispatch rule): onednn's on Linux where the CPU has AVX-512 VNNI, fbgemm's elsewhere. Under that engine the
    fast tier's answers are x86's to the bit."""
    import sys

    import torch

    return "onednn" if sys.platform == "linux" and torch.cpu._is_vnni_supported() else "fbgemm"
