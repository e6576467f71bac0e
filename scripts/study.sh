#!/usr/bin/env bash
# The embedded study (`just study`; docs/protocol.md §2.1, §3.6, docs/results.md): splits that
# cannot leak, the pretrained start (oc-jepa) and three recipes fine-tuned with three seeds each,
# Table 1 on every test trajectory with two-level paired intervals, Figure 2 on one test
# trajectory, and the Figure 3 sweep with a task-match head trained on its own family's demos.
#
# Every stage resumes: `study splits` keeps the sets already written, `extract`, `finetune
# --resume` and `aloe train --resume` pick up where they stopped, and a stage whose output is
# complete is skipped. The wall time of every stage goes to $OUT/timings.tsv.
#
# Settings come from the environment (the defaults are the study; tests/study_pipeline.rs runs a
# tiny one): OUT, ENCODER, INIT, TASKS, FT_DEMOS, ALOE_DEMOS, TEST_DEMOS, FIRST_DEMOS, SEEDS,
# RECIPES, STEPS, BATCH, EVAL_EVERY, HORIZONS, RESAMPLES, FAMILY_TEST_DEMOS, HEAD_ARGS,
# FAMILY_STEPS, HEAD_BATCH, FRACTIONS.
set -euo pipefail

LJEPA=${LJEPA:-target/release/ljepa}
OUT=${OUT:-out/study}
ENCODER=${ENCODER:-weights/videosaur_demo.safetensors}
INIT=${INIT:-weights/predictor_demo.safetensors}
TASKS=${TASKS:-10}
FT_DEMOS=${FT_DEMOS:-20}
ALOE_DEMOS=${ALOE_DEMOS:-60}
TEST_DEMOS=${TEST_DEMOS:-10}
FIRST_DEMOS=${FIRST_DEMOS:-}
SEEDS=${SEEDS:-0 1 2}
RECIPES=${RECIPES:-v6b v6e v6b-lr5}
STEPS=${STEPS:-300}
BATCH=${BATCH:-16}
EVAL_EVERY=${EVAL_EVERY:-100}
HORIZONS=${HORIZONS:-1,3,5,10}
RESAMPLES=${RESAMPLES:-2000}
FAMILY_TEST_DEMOS=${FAMILY_TEST_DEMOS:-15}
# the task-match head (docs/protocol.md §1.3, §2.2): small, no dropout, on L2-normalised slots, the
# settings of the family's measurement; FAMILY_STEPS optimiser steps at HEAD_BATCH trajectories
HEAD_ARGS=${HEAD_ARGS:---layers 2 --heads 4 --input-dim 16 --ffn-dim 128 --cls-mlp-dim 64 --frames 16 --dropout 0 --lr 2e-3}
HEAD_BATCH=${HEAD_BATCH:-16}
FAMILY_STEPS=${FAMILY_STEPS:-2500}
# observed fractions of Figure 3: from well past the family's divergence (0.55 of a demo) to before it
FRACTIONS=${FRACTIONS:-0.9,0.8,0.7,0.6,0.5,0.4,0.3}
THREADS=${THREADS:-}
PROGRESS=${PROGRESS:---no-progress}

mkdir -p "$OUT"
timings="$OUT/timings.tsv"
[ -f "$timings" ] || printf 'stage\tseconds\n' > "$timings"
# runs a stage and appends its wall time (a resumed stage records the time of its rerun)
stage() {
    local name=$1
    shift
    local t0 ms
    t0=$(date +%s%N)
    echo "== study: $name" >&2
    "$@"
    ms=$((($(date +%s%N) - t0) / 1000000))
    printf '%s\t%d.%01d\n' "$name" $((ms / 1000)) $((ms % 1000 / 100)) >> "$timings"
}

# 1. the sets: fine-tuning, ALOE and test, disjoint by construction, then the leak check on the
#    files (against the committed demo weights' data too); exit 1 names any leak
stage splits "$LJEPA" study splits --out "$OUT/splits" --tasks "$TASKS" \
    --finetune-demos "$FT_DEMOS" --aloe-demos "$ALOE_DEMOS" --test-demos "$TEST_DEMOS" \
    --family-test-demos "$FAMILY_TEST_DEMOS" \
    ${FIRST_DEMOS:+--first-demos "$FIRST_DEMOS"} --no-truth --no-progress

# 2. slots: the fine-tuning set with its per-task validation demos; the test set whole, normalised
#    with the fine-tuning set's statistics (what every model was trained with)
stage extract-finetune "$LJEPA" extract --encoder "$ENCODER" --data "$OUT/splits/finetune" \
    --out "$OUT/slots/finetune" $PROGRESS
stage extract-test "$LJEPA" extract --encoder "$ENCODER" --data "$OUT/splits/test" \
    --out "$OUT/slots/test" --split-role test --stats-from "$OUT/slots/finetune" $PROGRESS
# the family's: the head's training set with its per-task split (the head's validation), and the
# family's test set whole, normalised as the test set (the predictors roll it out)
stage extract-aloe "$LJEPA" extract --encoder "$ENCODER" --data "$OUT/splits/aloe" \
    --out "$OUT/slots/aloe" $PROGRESS
stage extract-family-test "$LJEPA" extract --encoder "$ENCODER" --data "$OUT/splits/family-test" \
    --out "$OUT/slots/family-test" --split-role test --stats-from "$OUT/slots/finetune" $PROGRESS

# 3. every recipe from the same start, one run per seed (the seed drives the batches, the masks
#    and the dropout)
runs=()
for recipe in $RECIPES; do
    for seed in $SEEDS; do
        run="$OUT/runs/$recipe-s$seed"
        stage "finetune-$recipe-s$seed" "$LJEPA" finetune --init "$INIT" --slots "$OUT/slots/finetune" \
            --out "$run" --preset "$recipe" --steps "$STEPS" --batch "$BATCH" \
            --eval-every "$EVAL_EVERY" --seed "$seed" --resume ${THREADS:+--threads "$THREADS"} $PROGRESS
        runs+=("$run/checkpoint.safetensors")
    done
done

# 4. Table 1: every run and the start on every test trajectory (one window per test demo)
trajectories=$((TASKS * ${FIRST_DEMOS:-$TEST_DEMOS}))
predictor_args=(--predictor "$INIT")
for r in "${runs[@]}"; do predictor_args+=(--predictor "$r"); done
stage report "$LJEPA" report --slots "$OUT/slots/test" "${predictor_args[@]}" --horizons "$HORIZONS" \
    --trajectories "$trajectories" --seed 0 --out "$OUT/report" $PROGRESS

# 5. the recipes over their seeds, and the paired differences the study asks about (with Figure 3's
#    sweep, below)
start=$(basename "$INIT" .safetensors)
recipe_args=(--recipe "oc-jepa=$start")
for recipe in $RECIPES; do
    names=""
    for seed in $SEEDS; do names="${names:+$names,}$recipe-s$seed"; done
    recipe_args+=(--recipe "$recipe=$names")
done
compare_args=()
has() { [[ " $RECIPES " == *" $1 "* ]]; }
has v6e && has v6b && compare_args+=(--compare v6e:v6b)
has v6e && has v6b-lr5 && compare_args+=(--compare v6e:v6b-lr5)
has v6b-lr5 && has v6b && compare_args+=(--compare v6b-lr5:v6b)
for recipe in $RECIPES; do compare_args+=(--compare "$recipe:oc-jepa"); done
# 6. Figure 3: the task-match head on the family's ground-truth training slots, then the sweep of
#    the start and every run over the family's test trajectories
# shellcheck disable=SC2086
stage aloe-train "$LJEPA" aloe train --slots "$OUT/slots/aloe" --out "$OUT/aloe" $HEAD_ARGS \
    --steps "$FAMILY_STEPS" --batch "$HEAD_BATCH" --eval-every 250 --seed 0 --resume ${THREADS:+--threads "$THREADS"} $PROGRESS
family_trajectories=$((4 * ${FIRST_DEMOS:-$FAMILY_TEST_DEMOS}))
stage sweep "$LJEPA" sweep --slots "$OUT/slots/family-test" --aloe "$OUT/aloe/head.safetensors" \
    "${predictor_args[@]}" --fractions "$FRACTIONS" --trajectories "$family_trajectories" --seed 0 \
    --out "$OUT/sweep" $PROGRESS

stage compare "$LJEPA" study compare --report "$OUT/report/report.json" --sweep "$OUT/sweep/sweep.json" \
    "${recipe_args[@]}" "${compare_args[@]}" --resamples "$RESAMPLES" --seed 0 --out "$OUT/compare"

# 7. Figure 2: the first test trajectory's masks, GT and predicted, for the start and each
#    recipe's first seed
first_seed=${SEEDS%% *}
fig_args=(--predictor "$INIT")
for recipe in $RECIPES; do fig_args+=(--predictor "$OUT/runs/$recipe-s$first_seed/checkpoint.safetensors"); done
stage figure2 "$LJEPA" figures --slots "$OUT/slots/test" --data "$OUT/splits/test" --encoder "$ENCODER" \
    "${fig_args[@]}" --trajectory 0 --seed 0 --out "$OUT/figures"

echo "study: done; $OUT/compare/study.md (Table 1, the paired differences, Figure 3's data), $OUT/compare/figure1_delta_vs_horizon.png, $OUT/compare/figure3_task_match.png, $OUT/figures/figure2.png; timings in $timings" >&2
