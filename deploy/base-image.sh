#!/usr/bin/env bash
# A Debian base image with Python 3.11, made from Debian's packages alone (no image registry needed):
#   deploy/base-image.sh [NAME]        # default localhost/edgecloud-base:bookworm; skipped if it exists
# debootstrap builds a minimal bookworm root file system with python3 and venv, and podman imports it.
# Build the images on it with BASE_IMAGE=NAME (see deploy/Dockerfile).
set -euo pipefail
name=${1:-localhost/edgecloud-base:bookworm}
suite=${SUITE:-bookworm}
mirror=${MIRROR:-http://deb.debian.org/debian}
if podman image exists "$name"; then
    echo "$name exists"
    exit 0
fi
for tool in debootstrap podman; do
    command -v "$tool" >/dev/null || { echo "base-image.sh: $tool is not installed" >&2; exit 1; }
done
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$suite" "$root" "$mirror"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | podman import --change 'CMD ["/bin/bash"]' - "$name"
echo "built $name"
