"""``edgecloud-edge`` / ``python -m edge_client``: run the edge service with uvicorn."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def main(argv: Sequence[str] | None = None) -> int:
    from edge_client.settings import EdgeSettings
    from serving.service_main import serve

    def create(settings: Any) -> Any:
        from edge_client.app import create_app

        return create_app(settings)

    return serve("edgecloud-edge", "Run the edge service (int8 ResNet-18 and the selector).", EdgeSettings, create,
                 argv)


if __name__ == "__main__":
    raise SystemExit(main())
