"""Which renderer draws the synthetic frames: a *scene*, recorded in the model card of the models it trained.

* ``taxinet-v1``: :class:`perception.runway.RunwayRenderer`, this project's first look (a 2.5 m camera with
  a 60 degree field, grass, no aircraft at the left edge). Its ``d`` is positive **right** of the
  centerline, the opposite of TaxiNet's.
* ``xplane``: :class:`perception.xplane.XPlaneRenderer`, the NASA ULI X-Plane frames' camera, runway and
  light, with TaxiNet's sign of ``d`` (positive left).
* ``xplane-v2``: ``xplane`` with weather (``XPlaneRenderer(weather=True)``): the aircraft's shadow under a
  low afternoon sun, cloud shadows, rain under an overcast. Every other draw is ``xplane``'s: the same
  pose, seed and index give the same frame but for the weather.

Synthetic frames must look like what the shipped models were trained on, so the default scene is the one
the shipped model card names (``scene``; a card without one predates the field: ``taxinet-v1``), unless
``EDGECLOUD_SCENE`` names another (``edgecloud-train --scene`` sets it for its own processes and records it).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from perception.errors import DatasetError
from perception.runway import RunwayRenderer

__all__ = ["ENV", "SCENES", "TAXINET_D_SIGN", "default_scene", "make_renderer", "scene_env", "scene_of_card"]

SCENES = ("taxinet-v1", "xplane", "xplane-v2")
#: The factor that turns a scene's ``d`` into TaxiNet's (positive left of the centerline).
TAXINET_D_SIGN = {"taxinet-v1": -1.0, "xplane": 1.0, "xplane-v2": 1.0}
ENV = "EDGECLOUD_SCENE"


def scene_of_card(path: str | Path) -> str:
    """The scene a model card records (``taxinet-v1`` for a card written before scenes were recorded)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return "taxinet-v1"
    scene = data.get("scene", "taxinet-v1") if isinstance(data, dict) else "taxinet-v1"
    return str(scene)


def default_scene() -> str:
    scene = os.environ.get(ENV)
    if scene:
        if scene not in SCENES:
            raise DatasetError(f"{ENV}={scene!r} is not a scene; known: {', '.join(SCENES)}")
        return scene
    from perception.models import MODEL_CARD

    return scene_of_card(MODEL_CARD)


def make_renderer(scene: str | None = None) -> RunwayRenderer:
    """The renderer of ``scene`` (default: :func:`default_scene`)."""
    scene = scene or default_scene()
    if scene == "taxinet-v1":
        return RunwayRenderer()
    if scene in ("xplane", "xplane-v2"):
        from perception.xplane import XPlaneRenderer

        return XPlaneRenderer(weather=scene == "xplane-v2")
    raise DatasetError(f"unknown scene {scene!r}; known: {', '.join(SCENES)}")


@contextmanager
def scene_env(scene: str | None) -> Iterator[None]:
    """Draw every frame of this process (and of the workers it starts) with ``scene`` while the block runs
    (``None``: leave the default as it is); the environment is restored after it."""
    if scene is None:
        yield
        return
    before = os.environ.get(ENV)
    os.environ[ENV] = scene
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = before
