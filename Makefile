# Set-up and everyday commands. Every target creates the virtual environment it needs.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# Extras installed by `make install`: everything (the edge extra includes the cloud and the models).
EXTRAS ?= loadtest,rover,ray,test
PYTEST_ARGS ?=
# podman's settings for a host without systemd (see deploy/containers.conf)
export CONTAINERS_CONF ?= $(CURDIR)/deploy/containers.conf

# Extra arguments of edgecloud-train for `make models` (for example --slow-from perception/assets).
TRAIN_ARGS ?=
# Where `make certs` writes the certificates (Zenoh TLS and the services' HTTPS), and its extra arguments (for
# example CERT_ARGS='--client edge --client cloud --client robot1 --client robot2 --san zenoh.site-a.example').
CERTS_DIR ?= certs
CERT_ARGS ?=

.PHONY: install demo models linreg taxinet rover certs test fleet-test compose-test images lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed-$(EXTRAS): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[$(EXTRAS)]'
	touch $@

install: $(VENV)/.installed-$(EXTRAS)

## demo: the main job on its embedded default: cloud and edge as local processes, a robot stream through them
demo: install
	$(BIN)/edgecloud-demo --json runs/demo/summary.json

## models: the whole training protocol (slow model, fast tier, selector calibration, evaluation), resumable:
## run it again after an interruption; then the result becomes the shipped models
models: install
	$(BIN)/edgecloud-train --out runs/models $(TRAIN_ARGS)
	$(BIN)/edgecloud-perception install --from runs/models/assets

## linreg: the paper's linear-regression scenario (Sections 4.1 and 5.1)
linreg: install
	$(BIN)/edgecloud-linreg --out runs/linreg

## taxinet: the paper's DNN scenario on the shipped models (Sections 4.2 and 5.2)
taxinet: install
	$(BIN)/edgecloud-taxinet --out runs/taxinet

## rover: the paper's reachable-set scenario on generated Mars-like terrain (Sections 4.3 and 5.3)
rover: install
	$(BIN)/edgecloud-rover --out runs/rover

## certs: a site CA, the Zenoh router's certificate (SANs localhost, 127.0.0.1, zenoh, edge, cloud), client
## certificates (edge, cloud, robot1 unless CERT_ARGS names others), the HTTPS certificates of the edge and the
## cloud (edge-https.pem, cloud-https.pem), the robots' HTTP tokens (robot-tokens.txt), the Zenoh users'
## passwords (zenoh-users.txt, zenoh-<user>.password) and the router's access control (zenoh-acl.json5) in
## $(CERTS_DIR)/, the keys readable by your group (docker-compose.yml's containers get it: EDGECLOUD_GID); run
## again, it keeps what is valid
certs:
	$(PYTHON) -m serving.certs --out $(CERTS_DIR) --group-readable $(CERT_ARGS)

## test: lint and type-check, then the default test suite (everything but the container stack)
test: lint
	$(BIN)/python -m pytest -m 'not compose and not fleet' --durations=15 $(PYTEST_ARGS)

## fleet-test: 20 robots, two linked Zenoh routers, two edges, a Ray Serve cloud of two replicas, and three faults
fleet-test: install
	$(BIN)/python -m pytest -m fleet -p no:cacheprovider tests/loadtest/test_fleet.py $(PYTEST_ARGS)

## images: the base image (debootstrap) and the five images, built with podman and this host's pip config
images: install
	$(BIN)/python -m loadtest.containers build

## compose-test: build the images, run docker-compose.yml on podman end to end, tear it down (as root)
compose-test: install
	$(BIN)/python -m pytest -m compose -s -p no:cacheprovider tests/compose $(PYTEST_ARGS)

lint: install
	$(BIN)/ruff check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache .hypothesis
