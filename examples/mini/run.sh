#!/usr/bin/env bash
# The paper's pipeline end to end, in miniature (CPU, no GPU needed: wgpu runs on lavapipe):
#
#   bash examples/mini/run.sh OUT
#
# dataset (label maps, close-ups by class folder, a travpro pairs spec per split) → travpro pairs (P_sem, P_cond,
# non-ground masks) → features (the fixed filter bank of travpro-train features, in the tokens format) → travpro
# teacher-norm → bank → fit-teacher → teacher → manifest → travpro-train student (a tiny random DINOv3, frozen;
# LoRA + heads trained) → export → travpro convert → travpro eval (pairs + --nonground) on the held-out domain;
# the teacher maps and the SemLk lookup scored with travpro eval --maps; the untrained student; PyTorch's
# evaluation of the trained student. Writes OUT/report.json and OUT/report.md. Creates its environment when
# needed (the pinned venv through .ci/venv.sh, cargo build --release); OUT/timings.txt times each stage.
#
# Knobs (environment): STEPS (student steps, default 4000), SEED (the student's --seed, 0; the dataset is
# fixed), K (prototypes, 48), HIDDEN/LAYERS/HEADS (the tiny DINOv3: 96/3/3), LR_LORA/LR_HEADS (1e-3/3e-3),
# SCENES/CLOSEUPS (training split: 120/60), AUGMENT (1: the student trains with --augment, 0: without),
# AUG_STRENGTH/AUG_HUE (its --augment-strength/--augment-hue: 1/60), WD/WR (its --wd/--wr, the weights of
# L_dist and L_rank: 3/3), TRAVPRO_BIN (the travpro binary,
# default target/release/travpro).
set -euo pipefail
OUT=${1:?usage: bash examples/mini/run.sh OUT}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
cd "$ROOT"
source .ci/venv.sh
BIN=${TRAVPRO_BIN:-$ROOT/target/release/travpro}
[ -x "$BIN" ] || cargo build --release
PY="env PYTHONPATH=$ROOT/train${PYTHONPATH:+:$PYTHONPATH} $VENV/bin/python"
TT="$PY -m travpro_train"
export WGPU_BACKEND=${WGPU_BACKEND:-vulkan}
# one PyTorch thread: on a shared 2-core machine two threads spin against each other (20 steps: 2.0 s vs 75 s)
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
STEPS=${STEPS:-4000}
K=${K:-48}
SIZE=128x224
GRID=8x14
DS=$OUT/data
SEED=${SEED:-0}
# per stage: wall seconds and the CPU seconds (user + sys) of the commands it ran (bash's `times`, run in this
# shell so it sees its children); on a shared machine wall time is inflated, CPU time is not
cpu_now() {  # sets CPU (not through $(...): a subshell's `times` does not see this shell's children)
  times > "$OUT/.times"
  { read -r _; read -r u s; } < "$OUT/.times"
  CPU=$(echo "$u $s" | awk '{ t = 0; for (i = 1; i <= 2; i++) { split($i, a, /[ms]/); t += a[1] * 60 + a[2] } printf "%.2f", t }')
}
cpu_now; T0=$(date +%s.%N); TS=$T0; C0=$CPU; CS=$CPU
: > "$OUT/timings.txt"
stage() {
  local t c; t=$(date +%s.%N); cpu_now; c=$CPU
  awk -v n="$1" -v t="$t" -v ts="$TS" -v t0="$T0" -v c="$c" -v cs="$CS" 'BEGIN {
    printf "%-8s wall %6.1f s  cpu %6.1f s  (since start: wall %6.1f s)\n", n, t - ts, c - cs, t - t0 }' \
    | tee -a "$OUT/timings.txt"
  TS=$t; CS=$c
}

# 1. the procedural dataset (train domain + held-out domain): annotations, then travpro pairs builds each split's
# pairs (pairs.jsonl, pairs.sem.jsonl, pairs.cond.jsonl) and non-ground masks (pairs.nonground.jsonl,
# pairs/nonground/scenes/*.png) from its spec (pairs.toml: 40 pairs per class pair)
rm -rf "$DS"
$PY -m travpro_train.mini.dataset "$DS" --scenes ${SCENES:-120} --closeups ${CLOSEUPS:-60} \
    --heldout-scenes 60 --heldout-closeups 36 --size $SIZE --pairs 40 >/dev/null
for s in train heldout; do $BIN pairs -q "$DS/$s/pairs.toml"; done
stage dataset

# 2. tokens: the fixed filter bank (tokens [8, 14, 20] per image) and ground masks at the token grid
for s in train heldout; do
  for k in scenes closeup; do $TT features -q --size $SIZE -o "$OUT/tokens/$s/$k" "$DS/$s/$k" >/dev/null; done
  $BIN grid-masks --grid $GRID -o "$OUT/ground/$s" "$DS/$s/pairs/nonground" >/dev/null
done
stage features

# 3. the teacher: statistics, prototypes, readout fitted to the training pairs, maps for both domains
mkdir -p "$OUT/teacher"
$BIN teacher-norm -o "$OUT/teacher/stats.safetensors" "$OUT/tokens/train" >/dev/null
$BIN bank --stats "$OUT/teacher/stats.safetensors" --k $K --ground-masks "$OUT/ground/train" --missing-mask ground \
    -o "$OUT/teacher/bank0.safetensors" "$OUT/tokens/train" >/dev/null
$BIN fit-teacher --bank "$OUT/teacher/bank0.safetensors" --tokens "$OUT/tokens/train" --pairs "$DS/train/pairs.jsonl" \
    --ground-masks "$OUT/ground/train" --missing-mask ground --weight-decay 1 \
    -o "$OUT/teacher/teacher.safetensors" | tail -1
for s in train heldout; do
  $BIN teacher --bank "$OUT/teacher/teacher.safetensors" -o "$OUT/maps/$s" "$OUT/tokens/$s" >/dev/null
done
$BIN eval --maps "$OUT/maps/heldout" --suffix .teacher.npy --pairs "$DS/heldout/pairs.jsonl" --json > "$OUT/teacher.json"
stage teacher

# 4. SemLk: one value per class fitted to the training pairs, painted on the held-out class maps
$PY -m travpro_train.mini.report lookup "$DS" "$OUT/lookup"
$BIN eval --maps "$OUT/lookup" --pairs "$DS/heldout/pairs.jsonl" --json > "$OUT/lookup.json"
stage lookup

# 5. the student: a tiny random DINOv3 (frozen), LoRA + heads trained on the teacher maps and P_cond
$PY -c "from travpro_train.mini.dataset import write_manifest as w; w('$DS/train', '$OUT/maps/train', '$OUT/manifest.jsonl')"
rm -rf "$OUT/backbone" "$OUT/run" "$OUT/run_untrained"
$PY -m travpro_train.mini.report backbone "$OUT/backbone" --hidden ${HIDDEN:-96} --layers ${LAYERS:-3} --heads ${HEADS:-3}
$TT student -q --data "$OUT/manifest.jsonl" --backbone "$OUT/backbone" -o "$OUT/run" --steps $STEPS --batch 8 \
    --lr-lora ${LR_LORA:-1e-3} --lr-heads ${LR_HEADS:-3e-3} --cdim 64 --grid $GRID --size $SIZE \
    --seed $SEED --save-every $STEPS --log-every 50 --wd ${WD:-3} --wr ${WR:-3} \
    $( [ "${AUGMENT:-1}" = 1 ] && echo --augment --augment-strength ${AUG_STRENGTH:-1} --augment-hue ${AUG_HUE:-60} )
stage student

# 6. export → convert → travpro eval, for the trained and the untrained student; PyTorch's eval of the trained one
$PY -m travpro_train.mini.report untrained "$OUT/run" "$OUT/run_untrained"
for r in run run_untrained; do
  $TT export --force "$OUT/$r" -o "$OUT/export_$r" >/dev/null
  $BIN convert --backbone "$OUT/export_$r/backbone" --lora "$OUT/export_$r/lora" \
      --heads "$OUT/export_$r/heads.safetensors" -o "$OUT/$r.safetensors" >/dev/null
done
$BIN eval --model "$OUT/run.safetensors" --pairs "$DS/heldout/pairs.jsonl" \
    --nonground "$DS/heldout/pairs.nonground.jsonl" --json > "$OUT/student.json"
$BIN eval --model "$OUT/run_untrained.safetensors" --pairs "$DS/heldout/pairs.jsonl" \
    --nonground "$DS/heldout/pairs.nonground.jsonl" --json > "$OUT/untrained.json"
$PY -m travpro_train.mini.report torch-eval "$OUT/run" "$DS/heldout" -o "$OUT/student_torch.json"
stage eval

$PY -m travpro_train.mini.report assemble "$OUT"
cat "$OUT/report.md"
stage report
t=$(date +%s.%N); cpu_now
awk -v t="$t" -v t0="$T0" -v c="$CPU" -v c0="$C0" 'BEGIN { printf "total    wall %6.1f s  cpu %6.1f s\n", t - t0, c - c0 }' \
  | tee -a "$OUT/timings.txt"
rm -f "$OUT/.times"
