#!/usr/bin/env bash
# Installs the system packages the workspace builds against (Debian 12 / bookworm):
# OpenCV 4.6 with the contrib modules (aruco) and clang/libclang for the opencv crate's binding
# generator. (OpenBLAS as the system BLAS/LAPACK makes calibrateCamera about 5x faster, but its
# dbdsqr hung once in a calibration test here, so Debian's reference BLAS/LAPACK stay.)
# Used by README.md and .ci/run; safe to run again (apt skips what is installed).
set -euo pipefail

packages=(
  clang
  libclang-dev
  python3-pip
  libopencv-dev
  libopencv-contrib-dev
  pkg-config
)

missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install-system-deps: Debian packages present"
else
  echo "install-system-deps: installing ${missing[*]}"
  sudo_cmd=()
  if [ "$(id -u)" -ne 0 ]; then sudo_cmd=(sudo); fi
  export DEBIAN_FRONTEND=noninteractive
  "${sudo_cmd[@]}" apt-get update -qq
  "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# Python packages of the tests (the official MCAP reader, numpy, safetensors), for the user running the tests.
if ! python3 -c "import mcap, mcap_protobuf, numpy, safetensors" 2>/dev/null; then
  echo "install-system-deps: installing Python test packages"
  requirements="$(dirname "$0")/../tests/python/requirements.txt"
  # Debian's own Python refuses user installs without the flag (PEP 668); others take them.
  python3 -m pip install --quiet --user -r "$requirements" \
    || python3 -m pip install --quiet --user --break-system-packages -r "$requirements"
fi
