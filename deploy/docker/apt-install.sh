#!/bin/sh
# apt-install.sh LIST: installs the Debian packages LIST names (one per line; `#` starts a
# comment) without their recommends, for the Dockerfile's run-time stages. Leaves no package
# lists or .deb files in the layer: the local debian:12 base has no docker-clean apt hook.
set -eu
apt-get update
sed 's/#.*//' "$1" | DEBIAN_FRONTEND=noninteractive xargs apt-get install -y --no-install-recommends
apt-get clean
rm -rf /var/lib/apt/lists/*
