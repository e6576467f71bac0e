#!/usr/bin/env bash
# The device check, for a machine with one NVIDIA GPU and no network, compiler or cargo: runs the
# prebuilt `device_check` example (examples/device_check.rs) of a `--features cuda` build that
# travels with the tree, and leaves its JSON summary (plus the GPU's description and the log) in
# $OUT (default: ./device-check-out). Nothing is built or downloaded here; the fixtures it reads
# are the committed tiny ones (fixtures/encoder/tiny, fixtures/predictor/tiny and, for the
# fine-tuning gradients, fixtures/finetune/tiny), and the full-size models are made from seeds
# inside the program; besides parity it measures whether a sample's numbers depend on its batch
# on the device (the summary's "batching"), and, where the packed `ljepa` travelled too
# (target/cuda/ljepa.xz), runs the CLI there: synth, then extract on the device against the CPU
# (the summary's "cli_extract"). It stops itself after 7 minutes.
#
# Build the binary on a machine with cargo (README.md, "CUDA"): `just device-check-build`, which
# leaves target/cuda/release/examples/device_check and its stripped, xz-packed copy
# target/cuda/device_check.xz (7.8 MB: carry that path, and target/cuda/ljepa.xz, 9.5 MB, for the
# CLI section; the 64 MB binaries and the tree would not fit the 64 MiB a device call carries).
# This script unpacks them to a temporary folder (xz, or Python's lzma). At run time the
# binaries need, from the GPU machine: libcuda.so.1 (the driver, CUDA 13.0 or newer),
# libcudart.so.13, libcublas.so.13 and libcurand.so.10; the script adds the library folders of
# NVIDIA's pip packages (as the device image has them, beside its PyTorch) to LD_LIBRARY_PATH.
#
#   bash scripts/device-check.sh            # cuda:0, f32 and bf16
#   DEVICE=cpu bash scripts/device-check.sh # the same checks on the CPU (how it is tested here)
#   SKIP_THROUGHPUT=1, REPS=N, DEVICE_CHECK_BIN=path, LJEPA_BIN=path, OUT=dir: leave out the speed
#   runs, best of N, another device check or ljepa binary, another output folder
#   (tests/device_check_script.rs uses them)
set -uo pipefail
cd "$(dirname "$0")/.."
# the unpacked binaries and the CLI section's files
work=$(mktemp -d /tmp/device_check.XXXXXX)
trap 'rm -rf "$work"' EXIT
# unpack PACK DEST: an xz-packed binary (xz, or Python's lzma where no xz is), made executable
unpack() {
    if command -v xz > /dev/null; then
        xz -dc "$1" > "$2"
    else
        python3 -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$1" "$2"
    fi || { echo "error: cannot unpack $1" >&2; exit 1; }
    chmod +x "$2"
}
out="${OUT:-device-check-out}"
mkdir -p "$out"
device="${DEVICE:-cuda:0}"
bin="${DEVICE_CHECK_BIN:-}"
# the CUDA build as built, else its packed copy, else a CPU build (DEVICE=cpu checks)
if [ -z "$bin" ] && [ -x target/cuda/release/examples/device_check ]; then
    bin=target/cuda/release/examples/device_check
fi
if [ -z "$bin" ] && [ -f target/cuda/device_check.xz ]; then
    bin="$work/device_check"
    unpack target/cuda/device_check.xz "$bin"
fi
if [ -z "$bin" ] && [ -x target/release/examples/device_check ]; then
    bin=target/release/examples/device_check
fi
if [ -z "$bin" ]; then
    echo "error: no prebuilt device_check binary (target/cuda/device_check.xz or target/cuda/release/examples/device_check); build it with 'just device-check-build'" >&2
    exit 1
fi
if [ "$device" != cpu ]; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.csv" 2>&1 || true
    # the CUDA libraries of NVIDIA's wheels, where the device image keeps them
    libs=$(python3 - <<'PY' 2>/dev/null
import glob, os, site
dirs = set()
for sp in site.getsitepackages():
    for so in glob.glob(os.path.join(sp, "nvidia", "**", "lib*.so*"), recursive=True):
        dirs.add(os.path.dirname(so))
print(":".join(sorted(dirs)))
PY
)
    export LD_LIBRARY_PATH="${libs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
echo "device check: $bin on $device -> $out/device_check.json"
extra=()
if [ -n "${SKIP_THROUGHPUT:-}" ]; then extra+=(--skip-throughput); fi
# the CLI on the device (the summary's "cli_extract"): the carried ljepa (LJEPA_BIN, else the
# CUDA build as built, else its packed copy target/cuda/ljepa.xz) synthesises one task of 2
# demos and extracts its slots with the tiny fixture encoder on the device in f32 and bf16 and
# on the CPU; the device check compares them. Left out, with a note, where no ljepa travelled.
cli="${LJEPA_BIN:-}"
if [ -z "$cli" ] && [ -x target/cuda/release/ljepa ]; then
    cli=target/cuda/release/ljepa
fi
if [ -z "$cli" ] && [ -f target/cuda/ljepa.xz ]; then
    cli="$work/ljepa"
    unpack target/cuda/ljepa.xz "$cli"
fi
cli_rc=0
if [ -n "$cli" ]; then
    enc=fixtures/encoder/tiny/encoder_hf.safetensors
    {
        "$cli" synth --out "$work/libero" --tasks 1 --demos 2 --min-steps 16 --max-steps 20 --seed 0 &&
        "$cli" extract --device "$device" --dtype f32 --encoder "$enc" --data "$work/libero" --out "$work/slots_f32" &&
        "$cli" extract --device "$device" --dtype bf16 --encoder "$enc" --data "$work/libero" --out "$work/slots_bf16" &&
        "$cli" extract --device cpu --encoder "$enc" --data "$work/libero" --out "$work/slots_cpu"
    } > "$out/cli.log" 2>&1 || cli_rc=$?
    if [ "$cli_rc" -eq 0 ]; then
        extra+=(--cli-slots "$work")
    else
        echo "error: ljepa on $device failed (exit $cli_rc; $out/cli.log):" >&2
        tail -n 5 "$out/cli.log" >&2
    fi
else
    echo "note: no ljepa binary travelled (target/cuda/ljepa.xz): the CLI section is left out" >&2
fi
timeout 420 "$bin" --device "$device" --out "$out/device_check.json" --reps "${REPS:-5}" --root "$PWD" "${extra[@]}" 2>&1 | tee "$out/device_check.log"
rc=${PIPESTATUS[0]}
if [ "$rc" -eq 124 ]; then
    echo "error: the device check ran past 7 minutes" >&2
fi
if [ "$rc" -eq 0 ] && [ "$cli_rc" -ne 0 ]; then
    rc=1
fi
exit "$rc"
