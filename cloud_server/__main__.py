"""``edgecloud-cloud`` / ``python -m cloud_server``: run the cloud service with uvicorn."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def main(argv: Sequence[str] | None = None) -> int:
    from cloud_server.settings import CloudSettings
    from serving.service_main import serve

    def create(settings: Any) -> Any:
        from cloud_server.app import create_app

        return create_app(settings)

    return serve("edgecloud-cloud", "Run the cloud service (full ResNet-18).", CloudSettings, create, argv)


if __name__ == "__main__":
    raise SystemExit(main())
