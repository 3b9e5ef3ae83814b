#!/usr/bin/env bash
# Set up sb3-mwm from a clone, on Debian/Ubuntu: the GL packages for headless MuJoCo, a venv in .venv,
# torch, then the package with the extras named (default: metaworld).
#
#   bash scripts/setup.sh                 # the package and Meta-World
#   bash scripts/setup.sh test            # what the tests need (Meta-World, DMC, pytest, ruff)
#   TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu bash scripts/setup.sh   # torch's CPU-only wheel
#
# As root it runs apt-get itself; as a user it uses sudo, and only when a GL package is missing.
# TORCH_SPEC (default torch==2.13.0, the version CI tests) picks torch; TORCH_INDEX_URL the index it
# comes from. PyPI's default Linux wheel carries CUDA (~3 GB of nvidia-* wheels); torch's own CPU index
# serves a ~200 MB CPU-only build of the same version.
set -euo pipefail
cd "$(dirname "$0")/.."

extras="${*:-metaworld}"
extras="${extras// /,}"

# 1. System packages for headless MuJoCo rendering through EGL (Mesa's software renderer).
GL_PACKAGES="libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri"
missing=""
for pkg in $GL_PACKAGES; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing="$missing $pkg"
done
if [ -n "$missing" ]; then
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "setup.sh: install the EGL / Mesa GL libraries ($missing ) with your system's package manager" >&2
    exit 1
  fi
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null 2>&1 || { echo "setup.sh: not root and no sudo: install$missing as root" >&2; exit 1; }
    SUDO="sudo"
  fi
  echo "setup.sh: installing$missing"
  $SUDO apt-get update -q
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $missing
fi

# 2. A venv with torch first (pip then keeps it for the package's torch>=2.3 range), then the package.
python3 -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
torch_spec="${TORCH_SPEC:-torch==2.13.0}"
if [ -n "${TORCH_INDEX_URL:-}" ]; then
  pip install -q "$torch_spec" --index-url "$TORCH_INDEX_URL"
else
  pip install -q "$torch_spec"
fi
pip install -q -e ".[$extras]"
python -c "import torch, sb3_mwm; print(f'setup.sh: sb3-mwm {sb3_mwm.__version__}, torch {torch.__version__} in .venv')"
