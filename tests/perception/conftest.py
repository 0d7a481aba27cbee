from __future__ import annotations

import pytest


@pytest.fixture
def first_scene(monkeypatch):
    """Draw with ``taxinet-v1``, six times faster to render than the shipped ``xplane``, for the tests of
    training mechanics: every chunk of 256 images is rendered whole, however few of them a tiny run asks for.
    Spawned render workers inherit it."""
    from perception.scenes import ENV

    monkeypatch.setenv(ENV, "taxinet-v1")
