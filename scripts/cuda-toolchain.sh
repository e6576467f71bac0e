#!/usr/bin/env bash
# A CUDA compiler for `cargo build --features cuda` on a machine without the CUDA toolkit: nvcc,
# the runtime headers and CCCL from NVIDIA's PyPI wheels (CUDA 13), in .venv-cuda. Prints the
# environment to export. Linking the binary additionally needs the CUDA libraries (libcuda from
# the driver, cuBLAS, cuRAND, NVRTC), which a GPU machine with the toolkit has.
#
#   bash scripts/cuda-toolchain.sh && eval "$(bash scripts/cuda-toolchain.sh --env)"
#   cargo build --release --features cuda
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.venv-cuda
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
if [ "${1:-}" != "--env" ]; then
    "$venv/bin/pip" install -q "nvidia-cuda-nvcc==13.5.37" "nvidia-cuda-runtime==13.5.37" nvidia-cuda-cccl
fi
root=$(cd "$venv" && pwd)/lib/$("$venv/bin/python" -c 'import sys; print(f"python{sys.version_info[0]}.{sys.version_info[1]}")')/site-packages/nvidia/cu13
chmod +x "$root"/bin/* 2>/dev/null || true
# cudarc 0.19.10 knows CUDA up to 13.4 and refuses 13.5 when it asks nvcc, so the version is
# given; the PTX is built for the H100s (sm_90) of the device machines unless told otherwise.
cat <<ENV
export PATH="$root/bin:\$PATH" CUDA_HOME="$root" CUDA_PATH="$root" CUDA_ROOT="$root"
export CUDARC_CUDA_VERSION=13040 CUDA_COMPUTE_CAP=\${CUDA_COMPUTE_CAP:-90}
ENV
