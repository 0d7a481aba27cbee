# One build, five images: `--target cloud` (fp32 ResNet-18), `--target cloud-ray` (the same on Ray Serve),
# `--target edge` (int8 ResNet-18 + selector; the robot simulator too), `--target loadtest` (the load
# generator and its plots) and `--target zenoh` (a Zenoh router from the zenoh library, for hosts that
# cannot pull eclipse/zenoh).
#
# BASE_IMAGE is any image with Python 3.11 and its venv module: the public python image by default, or a
# base made without a registry (deploy/base-image.sh: Debian's own python3). torch comes from
# TORCH_INDEX_URL, PyTorch's CPU wheel index by default, so the images carry no CUDA libraries; a build with
# a pip configuration of its own (local wheel folders) sets it to that configuration's index.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS python
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
RUN python3 -m venv /opt/venv \
 && useradd --system --uid 10001 --user-group --home-dir /app --no-create-home edgecloud \
 && mkdir -p /app /runs && chown edgecloud:edgecloud /app /runs
WORKDIR /app

# The router needs the zenoh library and pydantic (SecretStr, for its password), nothing else of the project:
# three modules of serving, and the help formatter alone in selector/ (no __init__.py, so a namespace package
# that does not import the selector and NumPy).
FROM python AS zenoh
RUN pip install eclipse-zenoh==1.10.2 "pydantic>=2.7"
COPY serving/__init__.py serving/zenoh_util.py serving/router.py serving/
COPY selector/help_format.py selector/
USER edgecloud
EXPOSE 7447
ENTRYPOINT ["python", "-m", "serving.router"]
CMD ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

FROM python AS base
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN pip install --index-url "${TORCH_INDEX_URL}" torch==2.14.1 torchvision==0.29.1
COPY pyproject.toml README.md ./
COPY selector selector
COPY perception perception
COPY serving serving
COPY scenarios scenarios
COPY cloud_server cloud_server
COPY edge_client edge_client
COPY loadtest loadtest
COPY reach reach
RUN pip install '.[edge]'
USER edgecloud

FROM base AS cloud
ENV EDGECLOUD_CLOUD_HOST=0.0.0.0 EDGECLOUD_CLOUD_PORT=8001
EXPOSE 8001
HEALTHCHECK --interval=5s --timeout=3s --start-period=60s --retries=5 \
  CMD ["python", "-m", "serving.healthcheck", "--service", "cloud"]
CMD ["edgecloud-cloud"]

FROM base AS edge
ENV EDGECLOUD_EDGE_HOST=0.0.0.0 EDGECLOUD_EDGE_PORT=8000
EXPOSE 8000
HEALTHCHECK --interval=5s --timeout=3s --start-period=60s --retries=5 \
  CMD ["python", "-m", "serving.healthcheck", "--service", "edge"]
CMD ["edgecloud-edge"]

# The cloud tier on Ray Serve (edgecloud-cloud --engine ray; the image of the Kubernetes RayService's head
# and worker pods, whose ray start commands KubeRay supplies).
FROM base AS cloud-ray
USER root
RUN pip install '.[ray]'
USER edgecloud
ENV EDGECLOUD_CLOUD_HOST=0.0.0.0 EDGECLOUD_CLOUD_PORT=8001
EXPOSE 8001
CMD ["edgecloud-cloud", "--engine", "ray", "--replicas", "auto"]

# The load generator (docker compose --profile loadtest): the same code plus plots. It runs as the
# edgecloud user like the services; the compose file runs it with the host user's uid (EDGECLOUD_UID) so
# that its report in the bind-mounted ./runs belongs to whoever started it.
FROM base AS loadtest
USER root
RUN pip install '.[loadtest]'
USER edgecloud
CMD ["edgecloud-loadtest", "--help"]
