# libero-jepa tasks. Run `bash scripts/setup.sh` once first (it installs `just` into .venv/bin).

python := ".venv/bin/python"
ljepa := "target/release/ljepa"
# the demo predictor's pretraining schedule (docs/models.md §3.8)
pretrain_args := "--steps 4000 --batch 16 --lr 1.5e-3 --action-lr 1.5e-3 --warmup 200 --clip 1.0 --eval-every 250 --keep-every 500"

# build the release binary (the one profile used everywhere, tests included; test builds add the
# `crash-points` feature through Cargo.toml's dev-dependency, this one never has it)
build:
    cargo build --release

# full-size demo weights, made through our own export path: the seeded backbone plus the committed
# trained encoder parts, and the committed pretrained predictor (remade when older than those)
demo-weights:
    test weights/videosaur_demo.safetensors -nt weights/videosaur_demo_trained.safetensors -a weights/videosaur_demo.safetensors -nt demo/make_demo_weights.py -a weights/predictor_demo.safetensors -nt weights/predictor_demo_trained.safetensors || {{python}} demo/make_demo_weights.py --out weights

# the demo encoder's training (docs/models.md §2.6): 480 synthetic demos and 192 validation frames,
# every term of the objective from the first step, one run from PyTorch's default initialisation
encoder_args := "--work out/demo_encoder --train-demos 60 --val-tasks 8 --val-demos 3 --w-pos 5 --w-vpos 10 --dec-lr-mult 3 --lr 4e-4 --warmup 200 --bg-weight 0.25 --ema 0.995 --eval-every 500 --steps 6000 --threads 2"

# retrain the demo encoder's trainable parts on synthetic frames and their true masks (71 min on a
# 2-core host: 13 of data and cached backbone features, 54.5 of training at 0.45-0.67 s a step, the
# rest evaluations; a killed run resumes from its last saved step), then remake the demo weights
demo-encoder: build
    {{python}} demo/train_demo_encoder.py {{encoder_args}}
    # the pretrained demo predictor was trained on the old encoder's slots: `just demo-predictor` next
    {{python}} demo/make_demo_weights.py --out weights --untrained-predictor

# pretrain the demo predictor from its seeded start on synthetic slots of the demo encoder (other
# demos than `just demo`'s), score it against persistence, pack it for committing and remake the
# demo weights (docs/models.md §3.8; ≈ 45 min on a 2-core host, 39 of them training; resumable: extract and
# finetune pick up where they stopped)
demo-predictor: build
    # writes the seeded start (predictor_demo_untrained) and leaves predictor_demo the committed one
    {{python}} demo/make_demo_weights.py --out weights
    {{ljepa}} synth --out out/pretrain/libero --tasks 10 --demos 20 --min-steps 64 --max-steps 88 --seed 100
    {{ljepa}} extract --encoder weights/videosaur_demo.safetensors --data out/pretrain/libero --out out/pretrain/slots
    {{ljepa}} finetune --init weights/predictor_demo_untrained.safetensors --slots out/pretrain/slots --out out/pretrain/run --preset v6b {{pretrain_args}} --seed 0 --resume
    {{ljepa}} report --slots out/pretrain/slots --predictor out/pretrain/run/checkpoint.safetensors --horizons 1,3,5,10 --seed 0 --out out/pretrain/report --dump-rollouts
    {{python}} demo/analyse_persistence.py out/pretrain/report/rollouts.safetensors --checkpoint run --out out/pretrain/report/persistence_split.md
    {{python}} demo/pack_demo_predictor.py out/pretrain/run/checkpoint.safetensors --report out/pretrain/report/report.json --out weights/predictor_demo_trained.safetensors
    {{python}} demo/make_demo_weights.py --out weights

# the main job on the embedded demo data: synthetic LIBERO files (seed 500: streams that no committed
# weight trained on, tests/study_splits.rs) -> slots -> fine-tune the demo
# predictor with v6b and v6e -> Table 1 and Figure 1 (the start and both runs), Figure 2 (one
# trajectory's masks), a small task-match head on the ground-truth slots and the Figure 3 sweep
# (6 min on a quiet 2-core host, 10 min CPU; a killed run picks up where it stopped: extract, finetune and
# aloe train resume)
demo: build demo-weights
    {{ljepa}} synth --out out/demo/libero --tasks 5 --demos 14 --min-steps 64 --max-steps 88 --seed 500
    {{ljepa}} extract --encoder weights/videosaur_demo.safetensors --data out/demo/libero --out out/demo/slots
    {{ljepa}} finetune --init weights/predictor_demo.safetensors --slots out/demo/slots --out out/demo/v6b --preset v6b --steps 200 --batch 8 --eval-every 50 --keep-every 50 --seed 0 --resume
    {{ljepa}} finetune --init weights/predictor_demo.safetensors --slots out/demo/slots --out out/demo/v6e --preset v6e --steps 200 --batch 8 --eval-every 50 --keep-every 50 --seed 0 --resume
    {{ljepa}} report --slots out/demo/slots --predictor weights/predictor_demo.safetensors --predictor out/demo/v6b --predictor out/demo/v6e --horizons 1,3,5,10 --seed 0 --out out/demo/report
    {{ljepa}} figures --slots out/demo/slots --data out/demo/libero --encoder weights/videosaur_demo.safetensors --predictor weights/predictor_demo.safetensors --predictor out/demo/v6b/checkpoint.safetensors --predictor out/demo/v6e/checkpoint.safetensors --trajectory 0 --seed 0 --out out/demo/figures
    {{ljepa}} aloe train --slots out/demo/slots --out out/demo/aloe --steps 600 --batch 16 --layers 2 --frames 8 --input-dim 8 --heads 4 --ffn-dim 64 --cls-mlp-dim 32 --dropout 0 --eval-every 100 --seed 0 --resume
    {{ljepa}} sweep --slots out/demo/slots --aloe out/demo/aloe/head.safetensors --predictor weights/predictor_demo.safetensors --predictor out/demo/v6b/checkpoint.safetensors --predictor out/demo/v6e/checkpoint.safetensors --seed 0 --out out/demo/sweep

# the embedded study (docs/protocol.md §2.1, §3.6; docs/results.md): splits that cannot leak (checked on
# the files), the pretrained start and v6b, v6e and v6b-lr5 fine-tuned with three seeds each, Table 1
# on 100 test trajectories with two-level paired intervals, Figure 1 against horizon, Figure 2, and the
# Figure 3 sweep on the late-divergence family; writes out/study (stage wall times in
# out/study/timings.tsv); every stage resumes if killed. Settings: scripts/study.sh's variables
study: build demo-weights
    bash scripts/study.sh

# planning with the demo's v6b and v6e checkpoints (after `just demo`): offline on its test slots, and the closed-loop ladder in the
# synthetic world under the public evaluate-from-dataset protocol (docs/planning.md §4): one seed, 50 episodes of expert replay, random
# actions, rung (a) at the public CEM 300 × 30 × 30 and the pretrained predictor, v6b and v6e (rung c) at 64 × 8 × 8 (the public size costs
# ≈ 50 s per plan on a 2-core AVX-512 host) into out/demo/closed_loop; then rung (b), whose every candidate is rendered and encoded by the full
# encoder (≈ 1.1 min per episode on 2 cores in f32), at the same 64 × 8 × 8 on the first 10 of those episodes into out/demo/closed_loop_b.
# Wall time on a 2-core host: docs/planning.md §4.4. Resumes if killed
demo-plan: build
    {{ljepa}} plan eval --slots out/demo/slots --predictor out/demo/v6b/checkpoint.safetensors --predictor out/demo/v6e/checkpoint.safetensors --samples 64 --iterations 8 --elites 8 --seed 0 --out out/demo/plan_eval
    {{ljepa}} plan closed-loop --encoder weights/videosaur_demo.safetensors --slots out/demo/slots --predictor weights/predictor_demo.safetensors --predictor out/demo/v6b/checkpoint.safetensors --predictor out/demo/v6e/checkpoint.safetensors --episodes 50 --seeds 0 --samples 64 --iterations 8 --elites 8 --sim-samples 300 --sim-iterations 30 --sim-elites 30 --out out/demo/closed_loop
    {{ljepa}} plan closed-loop --encoder weights/videosaur_demo.safetensors --slots out/demo/slots --episodes 10 --seeds 0 --no-true-state --slot-sim --slot-sim-samples 64 --slot-sim-iterations 8 --slot-sim-elites 8 --out out/demo/closed_loop_b

# the same ladder on seeds 1 and 2 (after `just demo-plan`), then joined with demo-plan's seed 0 into one three-seed report,
# every row and pair over the 150 episodes, as one run over seeds 0,1,2 writes it (`plan combine`): out/demo/closed_loop_3seeds; resumes if killed
demo-plan-seeds: build
    {{ljepa}} plan closed-loop --encoder weights/videosaur_demo.safetensors --slots out/demo/slots --predictor weights/predictor_demo.safetensors --predictor out/demo/v6b/checkpoint.safetensors --predictor out/demo/v6e/checkpoint.safetensors --episodes 50 --seeds 1,2 --samples 64 --iterations 8 --elites 8 --sim-samples 300 --sim-iterations 30 --sim-elites 30 --out out/demo/closed_loop_s12
    {{ljepa}} plan combine --report out/demo/closed_loop --report out/demo/closed_loop_s12 --out out/demo/closed_loop_3seeds

# rung (b) on the same three seeds × 50 episodes (encoder products in bf16: ≈ 40 s an episode on an AVX-512-BF16 host,
# ≈ 1.7 h), then joined with demo-plan-seeds' three-seed ladder into one report of every rung, paired over the same 150
# episodes (`plan join`): out/demo/closed_loop_ladder; resumes if killed
demo-plan-ladder: build
    {{ljepa}} plan closed-loop --encoder weights/videosaur_demo.safetensors --slots out/demo/slots --episodes 50 --seeds 0,1,2 --no-true-state --slot-sim --slot-sim-samples 64 --slot-sim-iterations 8 --slot-sim-elites 8 --dtype bf16 --out out/demo/closed_loop_b3
    {{ljepa}} plan join --report out/demo/closed_loop_3seeds --report out/demo/closed_loop_b3 --out out/demo/closed_loop_ladder

# the ladder at the public size (after `just demo`): three seeds × 50 episodes, every CEM 300 × 30 × 30 but rung (b)'s (64 × 8 × 8);
# on a 2-core AVX-512 host one episode of every row took 580 s (each world model ≈ 50 s per plan, 3 plans), ≈ 24 h for the 150:
# meant for a CUDA host (--device cuda:0); resumes if killed
plan-study device="cpu": build
    {{ljepa}} plan closed-loop --encoder weights/videosaur_demo.safetensors --slots out/demo/slots --predictor weights/predictor_demo.safetensors --predictor out/demo/v6b/checkpoint.safetensors --predictor out/demo/v6e/checkpoint.safetensors --slot-sim --slot-sim-samples 64 --slot-sim-iterations 8 --slot-sim-elites 8 --device {{device}} --out out/demo/plan_study

# fine-tuning on the demo data, small: the tiny encoder's slots, a tiny predictor, v6b and v6e for
# 300 steps each, then both in one report with the untrained start (about a minute)
demo-finetune: build
    {{ljepa}} synth --out out/ft/libero --tasks 5 --demos 14 --min-steps 64 --max-steps 88 --seed 0
    {{ljepa}} extract --encoder fixtures/encoder/tiny/encoder_hf.safetensors --data out/ft/libero --out out/ft/slots
    rm -rf out/ft/v6b out/ft/v6e
    {{ljepa}} finetune --init fixtures/finetune/tiny/predictor.safetensors --slots out/ft/slots --out out/ft/v6b --preset v6b --mask 1 --steps 300 --batch 16 --eval-every 50 --seed 0
    {{ljepa}} finetune --init fixtures/finetune/tiny/predictor.safetensors --slots out/ft/slots --out out/ft/v6e --preset v6e --mask 1 --steps 300 --batch 16 --eval-every 50 --seed 0
    {{ljepa}} report --slots out/ft/slots --predictor fixtures/finetune/tiny/predictor.safetensors --predictor out/ft/v6b/checkpoint.safetensors --predictor out/ft/v6e/checkpoint.safetensors --horizons 1,3,5,10 --seed 0 --out out/ft/report

# encode the shipped 16-frame clip (the encoder alone)
demo-clip: build demo-weights
    mkdir -p out/demo
    {{ljepa}} encode --encoder weights/videosaur_demo.safetensors --input demo/clip_rgb.safetensors --out out/demo/clip_slots.safetensors --seed 0 --decoder
    {{ljepa}} inspect out/demo/clip_slots.safetensors

# full-size parity fixtures (too large for git), remade when the scripts that make them change
fixtures: demo-weights
    #!/usr/bin/env bash
    set -euo pipefail
    # over the exporters, the references and fixture makers, and the maker of the demo predictor's
    # seeded start (the full finetune fixtures copy it); the ALOE scripts make their own fixtures
    # (fixtures-aloe), so they do not remake these (nor the planning scripts, fixtures-plan)
    stamp=$(ls export/*.py tests/reference/*.py demo/make_demo_weights.py | grep -v '/[a-z_]*\(aloe\|plan\)[a-z_]*\.py$' | xargs cat | sha256sum | cut -c1-16)
    if [ "$(cat fixtures/full/.stamp 2>/dev/null)" != "$stamp" ]; then
        rm -rf fixtures/full
        {{python}} tests/reference/make_encoder_fixtures.py --size full --out fixtures/full/encoder
        {{python}} tests/reference/make_predictor_fixtures.py --size full --out fixtures/full/predictor
        {{python}} tests/reference/make_finetune_fixtures.py --size full --out fixtures/full/finetune --predictor weights/predictor_demo_untrained.safetensors
        echo "$stamp" > fixtures/full/.stamp
    fi

# the planning cost's fixtures (gitignored, fixtures/full_plan), from the full-size predictor
# fixtures, remade when their scripts change
fixtures-plan: fixtures
    #!/usr/bin/env bash
    set -euo pipefail
    stamp=$(cat tests/reference/cjepa_ref.py export/import_finetuned.py tests/reference/plan_ref.py tests/reference/make_plan_fixtures.py | sha256sum | cut -c1-16)
    if [ "$(cat fixtures/full_plan/.stamp 2>/dev/null)" != "$stamp" ]; then
        rm -rf fixtures/full_plan
        {{python}} tests/reference/make_plan_fixtures.py --out fixtures/full_plan
        echo "$stamp" > fixtures/full_plan/.stamp
    fi

# the paper-size ALOE head fixtures (gitignored, fixtures/full_aloe), remade when their scripts change
fixtures-aloe:
    #!/usr/bin/env bash
    set -euo pipefail
    stamp=$(cat export/ljepa_format.py tests/reference/aloe_ref.py export/export_aloe.py tests/reference/make_aloe_fixtures.py | sha256sum | cut -c1-16)
    if [ "$(cat fixtures/full_aloe/.stamp 2>/dev/null)" != "$stamp" ]; then
        rm -rf fixtures/full_aloe
        {{python}} tests/reference/make_aloe_fixtures.py --size full --out fixtures/full_aloe
        echo "$stamp" > fixtures/full_aloe/.stamp
    fi

# the committed tiny fixtures (rerun after changing a reference module or exporter; commit the result)
fixtures-tiny:
    {{python}} tests/reference/make_encoder_fixtures.py --size tiny --out fixtures/encoder/tiny
    {{python}} tests/reference/make_predictor_fixtures.py --size tiny --out fixtures/predictor/tiny
    {{python}} tests/reference/make_hungarian_fixtures.py --out fixtures/hungarian/cases.json
    {{python}} tests/reference/make_ari_fixtures.py --out fixtures/ari/cases.json
    {{python}} tests/reference/make_optim_fixtures.py --out fixtures/train/tiny
    {{python}} tests/reference/make_report_fixtures.py --out fixtures/report/tiny
    {{python}} tests/reference/make_finetune_fixtures.py --size tiny --out fixtures/finetune/tiny
    {{python}} tests/reference/make_aloe_fixtures.py --size tiny --out fixtures/aloe/tiny

# the whole test suite. Its builds have the `crash-points` feature (the resume tests crash the
# binary at them), so the library is compiled once more than for `build`; the last step puts the
# product's binary back in target/release and checks that it has no crash points.
test: build fixtures fixtures-aloe fixtures-plan
    cargo test --release --workspace
    {{just_executable()}} test-python
    {{just_executable()}} test-gpu-route
    {{just_executable()}} test-gemm-crate
    {{just_executable()}} isa-emulation
    {{just_executable()}} test-no-crash-points

# the product's binary (`cargo build --release`, put back in target/release after `cargo test` left
# its own there) holds no crash point: not even the name of the variable that arms them
test-no-crash-points: build
    if grep -q LJEPA_CRASH_AT {{ljepa}}; then echo "{{ljepa}} has crash points: the crash-points feature reached the product build" >&2; exit 1; fi

# the tests that hold numbers to be the same for every --batch and thread count, again through
# candle's ops (LJEPA_KERNELS=candle: the route a GPU takes, its products in blocks of one shape,
# docs/kernels.md §5); ~2.5 min. The device check runs that way inside the suite above.
test-gpu-route: build fixtures fixtures-aloe fixtures-plan
    LJEPA_KERNELS=candle cargo test --release --test eval_invariants --test figures_cli --test plan_cli --test task_match -- batch thread reports
    LJEPA_KERNELS=candle cargo test --release --test aloe_parity -- inference_logits_do_not_depend_on_batch_or_threads
    LJEPA_KERNELS=candle cargo test --release --test plan -- public_cost_matches_pytorch_full_size_f32

# the same tests with the `gemm` crate for the inference Linears (LJEPA_GEMM=crate: what a CPU
# without AVX2 runs), whose calls run in blocks of one row count (docs/kernels.md §5); ~1 min
test-gemm-crate: build fixtures fixtures-aloe fixtures-plan
    LJEPA_GEMM=crate cargo test --release --test eval_invariants --test figures_cli --test plan_cli --test task_match -- batch thread reports
    LJEPA_GEMM=crate cargo test --release --test aloe_parity -- inference_logits_do_not_depend_on_batch_or_threads

# the Python package: rebuilt into .venv from this checkout, then its pytest suite (python/tests:
# parity with the CLI, the boundary's errors, the GIL, the caller's float state; ~1 min)
test-python: build
    VIRTUAL_ENV="$PWD/.venv" .venv/bin/maturin develop --release --quiet
    cd python/tests && ../../.venv/bin/python -m pytest -q -p no:cacheprovider

# a wheel of the Python package (abi3: one wheel for CPython ≥ 3.9) in target/wheels, the
# system's libhdf5 and its dependencies copied in by maturin's auditwheel repair (patchelf, from
# .venv/bin, which must be on PATH for it)
wheel *args:
    PATH="$PWD/.venv/bin:$PATH" .venv/bin/maturin build --release --out target/wheels {{args}}

# the CUDA wheel (`--features cuda`) in target/wheels-cuda, built with the CUDA 13.0 toolchain of
# scripts/cuda-toolchain.sh in target/cuda (23 min cold on 2 cores, at low priority beside other
# work). No repair: the CUDA libraries it links (libcuda.so.1, libcudart.so.13, libcublas.so.13,
# libcurand.so.10) must be the GPU machine's own — repairing would copy in the driver stand-in
# that this build links against, which answers every call with CUDA_ERROR_STUB_LIBRARY — so the
# wheel needs a CUDA 13 runtime and cuBLAS there (the toolkit, or pip's nvidia-cuda-runtime and
# nvidia-cublas), and libhdf5.
wheel-cuda:
    bash scripts/cuda-toolchain.sh > /dev/null
    eval "$(bash scripts/cuda-toolchain.sh --env)" && CARGO_TARGET_DIR=target/cuda .venv/bin/maturin build --release --features cuda --auditwheel warn --out target/wheels-cuda

# the kernels' AVX-512 and AVX512-BF16 code run inside an emulated CPU (Bochs, as a Sapphire
# Rapids) and compared, case by case, with this CPU's own; then the bf16 cases again with the
# AMX tiles emulated by the script; then the models, fine-tuning and batching on an emulated
# Sandy Bridge, where none of the SIMD variants runs (docs/kernels.md §9). ~1.2 + 0.5 + 4 min
# (--all adds the full-size encoder and predictor batching); summaries in
# out/isa_emulation.json, out/isa_emulation_amx.json and out/isa_emulation_baseline.json
isa-emulation:
    cargo build --release -p ljepa-isa-check
    mkdir -p out
    timeout 900 {{python}} scripts/isa_emulation.py --json out/isa_emulation.json
    timeout 900 {{python}} scripts/isa_emulation.py --amx --json out/isa_emulation_amx.json
    # the baseline pass skips itself, saying so, where the emulator stops inside the host's libc (scripts/isa_emulation.py)
    timeout 900 {{python}} scripts/isa_emulation.py --baseline --json out/isa_emulation_baseline.json

# throughput benchmarks (criterion; needs the demo weights)
bench: build demo-weights
    cargo bench

# same-run speed comparison with PyTorch as its users run it (transformers' Dinov2Model with sdpa,
# the predictor from torch modules), f32 and bf16 autocast against ours in f32 and bf16,
# interleaved over 3 rounds (see benches/README.md)
bench-compare threads="2": build demo-weights
    {{python}} benches/bench_compare.py --threads {{threads}} --reps 3 --rounds 3

# the same against our PyTorch reference modules (rollouts, CEM, the whole encoder, fine-tuning)
bench-compare-reference threads="2": build demo-weights
    {{python}} benches/bench_compare.py --threads {{threads}} --reps 3 --baseline reference

# the CUDA build of the device check and of ljepa, for a GPU machine with no cargo (README.md,
# "CUDA"): CUDA 13.0 from NVIDIA's wheels (scripts/cuda-toolchain.sh), PTX for sm_90 (the H100
# and H200), HDF5 built in (`hdf5-static`: the GPU machine has no libhdf5), then both binaries
# stripped and xz-packed so that they travel with the tree (carry target/cuda/device_check.xz
# and target/cuda/ljepa.xz). 45 min cold on 2 cores, most of it nvcc.
device-check-build:
    bash scripts/cuda-toolchain.sh > /dev/null
    # two builds: with the example in the same one, the binary would get the example's
    # `crash-points` feature (Cargo.toml's dev-dependency)
    eval "$(bash scripts/cuda-toolchain.sh --env)" && CARGO_TARGET_DIR=target/cuda cargo build --release --features cuda,hdf5-static --example device_check
    eval "$(bash scripts/cuda-toolchain.sh --env)" && CARGO_TARGET_DIR=target/cuda cargo build --release --features cuda,hdf5-static --bin ljepa
    strip -o target/cuda/device_check.tmp target/cuda/release/examples/device_check
    xz -T0 -6 -f target/cuda/device_check.tmp && mv target/cuda/device_check.tmp.xz target/cuda/device_check.xz
    strip -o target/cuda/ljepa.tmp target/cuda/release/ljepa
    xz -T0 -6 -f target/cuda/ljepa.tmp && mv target/cuda/ljepa.tmp.xz target/cuda/ljepa.xz
