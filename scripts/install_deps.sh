#!/usr/bin/env bash
# Installs the Debian 12 packages the project builds, tests and runs with. Idempotent: when
# everything is present it changes nothing and does not touch the network.
set -euo pipefail

packages=(
  build-essential cmake ninja-build pkg-config git clang-format openssl
  libeigen3-dev libdnnl-dev libabsl-dev libopencv-dev nlohmann-json3-dev zlib1g-dev
  libjpeg62-turbo-dev libpng-dev
  libgtest-dev libgmock-dev libbenchmark-dev
  libssl-dev libgrpc++-dev libprotobuf-dev protobuf-compiler protobuf-compiler-grpc
  prometheus-cpp-dev libcpp-httplib-dev
  libmujoco-dev libqhull-dev libegl-dev libegl-mesa0 libosmesa6-dev libgl1-mesa-dri
  python3-torch python3-torchvision python3-pil python3-numpy python3-yaml python3-matplotlib
  python3-grpcio python3-protobuf python3-setuptools python3-wheel python3-venv
  libopenblas0-pthread
)

missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
# npm, for buf (proto/check.sh): any install will do. A machine with another vendor's nodejs has
# its npm already, and Debian's npm package would conflict with it.
command -v npm >/dev/null || missing+=(npm)
if ((${#missing[@]} == 0)); then
  exit 0
fi
echo "Installing: ${missing[*]}"
sudo_cmd=()
if [[ $(id -u) -ne 0 ]]; then sudo_cmd=(sudo); fi
"${sudo_cmd[@]}" apt-get update -qq
DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq "${missing[@]}"
