#!/usr/bin/env bash
# Installs the system packages the workspace builds against (Debian 12 / bookworm):
# OpenCV 4.6 with the contrib modules (aruco) and clang/libclang for the opencv crate's binding
# generator.
# Used by README.md and .ci/run; safe to run again (apt skips what is installed).
set -euo pipefail

packages=(
  clang
  libclang-dev
  libopencv-dev
  libopencv-contrib-dev
  pkg-config
)

missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install-system-deps: all packages present"
  exit 0
fi

echo "install-system-deps: installing ${missing[*]}"
sudo_cmd=()
if [ "$(id -u)" -ne 0 ]; then sudo_cmd=(sudo); fi
export DEBIAN_FRONTEND=noninteractive
"${sudo_cmd[@]}" apt-get update -qq
"${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
