#!/usr/bin/env bash
# Sets up everything cloudstudio needs on a fresh Debian machine (as root or with sudo):
# system libraries, the virtual environment .venv/ in the repository root, and the package.
set -euo pipefail
cd "$(dirname "$0")"
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
need=()
# g++ builds the hash-grid kernel (nerf/csrc) on first use; iproute2, iptables, coturn,
# util-linux and procps run the session tests' NAT lab; the rest is for rendering and Open3D.
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglu1-mesa libusb-1.0-0 libgomp1 xvfb g++ \
           iproute2 iptables coturn util-linux procps; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "Installing system packages: ${need[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"
fi
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# Every Python package at the exact version CI tested (requirements.lock): a fresh machine gets
# what passed, not whatever is newest today. CLOUDSTUDIO_UNLOCKED=1 skips the lock (the drift
# check in .ci/run does, in a scratch venv).
LOCK=(-c requirements.lock)
[ "${CLOUDSTUDIO_UNLOCKED:-0}" = "1" ] && LOCK=()
PIP=(.venv/bin/python -m pip install -q "${LOCK[@]}")
"${PIP[@]}" --upgrade pip setuptools wheel
# torch pinned to the CPU build that is on this kind of machine (an unpinned torch pulls CUDA).
"${PIP[@]}" "torch==2.13.0"
"${PIP[@]}" -e ".[test]"
# pyrender first, then PyOpenGL in a separate call (one resolver run falls back to pyrender 0.1.18);
# neither is in the lock (pyrender declares PyOpenGL==3.1.0, which 3.1.10 then replaces).
"${PIP[@]}" "pyrender==0.1.45"
"${PIP[@]}" "PyOpenGL==3.1.10"
echo "cloudstudio is set up: $(.venv/bin/cloudstudio --version)"
