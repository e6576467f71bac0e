#!/usr/bin/env bash
# Installs what libero-jepa needs on a fresh Debian machine of this project's kind, then builds it:
# the HDF5 C library, a Python virtual environment at .venv (torch + the export/ packages + `just`,
# the Python package `ljepa` built from python/,
# and, without their dependencies, LIBERO's loader robomimic 0.2.0 and the Bochs emulator library),
# and the release build of the `ljepa` binary. Safe to run again: finished steps are skipped quickly.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
for pkg in libhdf5-dev pkg-config; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi

# torch's Linux wheels from PyPI bring the CUDA libraries (≈ 5 GB installed, ≈ 3 GB downloaded), so
# the wheels are not kept in pip's cache (a second copy of them once filled a CI machine's disk),
# and scripts/install_python_deps.py installs them a group at a time, without triton (see there):
# its peak is 5.0 GB where `pip install -r` took 8.85.
export PIP_NO_CACHE_DIR=1
df -h . | tail -1 | awk '{print "setup: " $4 " free on the disk holding the project"}'

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
if ! .venv/bin/python -c "import torch, torchvision, safetensors, numpy, scipy, h5py, transformers, sklearn, six, tqdm, maturin, pytest, gymnasium" 2>/dev/null || [ ! -x .venv/bin/just ] || [ ! -x .venv/bin/patchelf ]; then
  .venv/bin/python scripts/install_python_deps.py export/requirements.txt
fi
# LIBERO's data loader without its training-time dependencies, and the Bochs emulator library
# (see the file; bochscpu is looked up, not imported: it needs a shim on glibc < 2.38)
if ! .venv/bin/python -c "import importlib.util as u, robomimic.utils.dataset; assert u.find_spec('bochscpu')" 2>/dev/null; then
  .venv/bin/pip install --quiet --disable-pip-version-check --no-deps -r export/requirements-nodeps.txt
fi

cargo build --release --quiet
# the Python package `ljepa` into .venv, built from this checkout (editable: python/ljepa is the
# package; maturin builds python/Cargo.toml into the same target/ as the binary)
PATH="$PWD/.venv/bin:$PATH" VIRTUAL_ENV="$PWD/.venv" .venv/bin/maturin develop --release --quiet
echo "setup done: .venv ready, target/release/ljepa built, \`import ljepa\` installed"
