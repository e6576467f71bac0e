# libero-jepa tasks. Run `bash scripts/setup.sh` once first (it installs `just` into .venv/bin).

python := ".venv/bin/python"
ljepa := "target/release/ljepa"

# build the release binary (the one profile used everywhere, tests included)
build:
    cargo build --release

# untrained full-size demo weights, made through our own export path (skipped when present)
demo-weights:
    test -f weights/videosaur_demo.safetensors || {{python}} export/make_demo_weights.py --out weights

# the main job on the embedded demo data
demo: build demo-weights
    mkdir -p out/demo
    {{ljepa}} encode --encoder weights/videosaur_demo.safetensors --frames demo/clip_rgb.safetensors --out out/demo/clip_slots.safetensors --seed 0 --decoder
    {{ljepa}} inspect out/demo/clip_slots.safetensors

# full-size parity fixtures (too large for git), remade when the scripts that make them change
fixtures:
    #!/usr/bin/env bash
    set -euo pipefail
    stamp=$(cat export/*.py | sha256sum | cut -c1-16)
    if [ "$(cat fixtures/full/.stamp 2>/dev/null)" != "$stamp" ]; then
        rm -rf fixtures/full
        {{python}} export/make_encoder_fixtures.py --size full --out fixtures/full/encoder
        echo "$stamp" > fixtures/full/.stamp
    fi

# the whole test suite
test: build fixtures
    cargo test --release

# throughput benchmarks
bench: build
    cargo bench
