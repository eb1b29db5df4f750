#!/usr/bin/env bash
# A local base image for the Dockerfile where no image registry is reachable: Debian bookworm
# (Python 3.11, its venv module, pip, CA certificates and the EGL libraries MuJoCo renders
# with) made from Debian's packages by mmdebstrap and imported into podman.
#   bash deploy/container_base.sh [IMAGE]      default localhost/gcrl-base:bookworm
# Elsewhere build from the public python:3.11-slim-bookworm instead (the Dockerfile's default).
set -euo pipefail
image="${1:-localhost/gcrl-base:bookworm}"
# Debian's archive, the one place this script names it (mmdebstrap needs a mirror).
DEBIAN_MIRROR="${GCRL_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
if podman image exists "$image"; then
    echo "base image $image: already there"
    exit 0
fi
command -v mmdebstrap >/dev/null || { echo "container_base.sh: needs mmdebstrap (apt-get install mmdebstrap)" >&2; exit 3; }
work="$(mktemp -d /var/tmp/gcrl-base.XXXXXX)"
trap 'rm -rf "$work"' EXIT
start=$(date +%s)
packages=python3,python3-venv,python3-pip,ca-certificates,libegl1,libegl-mesa0,libgl1,libopengl0,libgl1-mesa-dri
nice -n 19 timeout 900 mmdebstrap --variant=minbase --include="$packages" \
    --aptopt='APT::Install-Recommends "false"' \
    --customize-hook='rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/* "$1"/usr/share/doc/* "$1"/usr/share/man/*' \
    bookworm "$work/rootfs.tar" \
    "deb $DEBIAN_MIRROR bookworm main" "deb $DEBIAN_MIRROR-security bookworm-security main"
nice -n 19 podman import --change 'CMD ["/bin/bash"]' "$work/rootfs.tar" "$image" >/dev/null
echo "base image $image: made in $(( $(date +%s) - start )) s"
