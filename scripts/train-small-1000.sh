#!/usr/bin/env bash
# Trains the small PokeNet on a 1,000-clip virtual-lab corpus (samples/model/small-1000).
#
# Disk is the limit (a take is about 38 MB), so the takes are made and packed in shards of
# PER_SHARD takes: simulate, make truth labels, pack into `WORK/shards/K`, delete the takes, next
# shard. Shard K simulates exactly takes K*PER_SHARD .. (K+1)*PER_SHARD-1 of the single batch
# `pokenet sim --count 1000 --takes-per-object 2 --seed 1000` (same take seeds, object seeds and
# categories), so object ids never collide across shards and the first 240 takes are the
# small-240 corpus's. Then: merge the shards, verify, train, evaluate.
#
# Resumable: run it again after a kill. A finished shard has `WORK/shards/K/DONE`; a half-done
# shard resumes (sim and pack skip what they finished); training resumes from its last epoch
# (as it did in samples/model/small-1000 after the disk filled up in epoch 36). Once the corpus
# is merged (`WORK/corpus/VERIFIED`), the shards' `clips/` may be deleted to free disk: keep their
# `DONE` files.
#
#   nice -n 19 nohup scripts/train-small-1000.sh > /work/run1000/log.txt 2>&1 &
#
# Environment: WORK (default /work/run1000), POKENET (default WORK/pokenet: copy the binary there
# first, so rebuilds of target/ during the run do not change it), SHARDS (10), PER_SHARD (100,
# even), SEED (1000), EPOCHS (default: as many as fit in TRAIN_BUDGET_S, measured by a 2-epoch
# trial, at most 100), TRAIN_BUDGET_S (1800), LR (1e-3).
set -euo pipefail
WORK=${WORK:-/work/run1000}
POKENET=${POKENET:-$WORK/pokenet}
SHARDS=${SHARDS:-10}
PER_SHARD=${PER_SHARD:-100}
SEED=${SEED:-1000}
TRAIN_BUDGET_S=${TRAIN_BUDGET_S:-1800}
LR=${LR:-1e-3}
TIMES=$WORK/times.txt
# `pokenet sim --list`, in order: a batch cycles through them by object index.
CATEGORIES=(microwave fridge drawer_cabinet dishwasher laptop washing_machine trash_can box
  storage_furniture toilet sliding_window)

if (( PER_SHARD % 2 != 0 )); then
  echo "PER_SHARD must be even (two takes per object)" >&2
  exit 2
fi
[[ -x $POKENET ]] || { echo "no pokenet binary at $POKENET (copy target/release/pokenet there)" >&2; exit 2; }
mkdir -p "$WORK/shards"
stamp() { echo "$(date -u +%FT%TZ) $*" | tee -a "$TIMES"; }
stamp "start: $("$POKENET" --version), $SHARDS shards × $PER_SHARD takes, seed $SEED"

objects_per_shard=$(( PER_SHARD / 2 ))
shard_dirs=()
for (( k = 0; k < SHARDS; k++ )); do
  out=$WORK/shards/$k
  shard_dirs+=("$out")
  if [[ -e $out/DONE ]]; then
    continue
  fi
  takes=$WORK/takes-$k
  labels=$WORK/labels-$k
  # The categories rotated so that object j of this shard gets the category of object
  # k*objects_per_shard + j of the single batch.
  off=$(( (k * objects_per_shard) % ${#CATEGORIES[@]} ))
  cats=("${CATEGORIES[@]:off}" "${CATEGORIES[@]:0:off}")
  cats_csv=$(IFS=,; echo "${cats[*]}")
  t0=$SECONDS
  # A failed take is reported by sim (exit 1) and left out; the others go on.
  "$POKENET" sim --out-dir "$takes" --count "$PER_SHARD" --takes-per-object 2 --fps 5 \
    --color-size 320x180 --seed $(( SEED + k * PER_SHARD )) \
    --object-seed $(( SEED + k * objects_per_shard )) --categories "$cats_csv" \
    || stamp "shard $k: sim reported failed takes"
  t1=$SECONDS
  "$POKENET" corpus truth-labels --takes "$takes" --out "$labels"
  t2=$SECONDS
  # A take that fails to pack is reported and left out (exit 1); the shard manifest still lists
  # the rest.
  "$POKENET" corpus pack --takes "$takes" --labels "$labels" --out "$out" --points 512 \
    --frames 12 --hold-out-category toilet --hold-out-category laptop --shard 0/1 \
    || stamp "shard $k: pack reported failed takes"
  t3=$SECONDS
  [[ -e $out/manifest.shard-0-of-1.json ]] || { stamp "shard $k: no shard manifest"; exit 1; }
  clips=$(find "$out/clips" -name '*.safetensors' | wc -l)
  stamp "shard $k: $clips clips; sim $(( t1 - t0 )) s, truth labels $(( t2 - t1 )) s, pack $(( t3 - t2 )) s"
  touch "$out/DONE"
  rm -rf "$takes" "$labels"
done

corpus=$WORK/corpus
if [[ ! -e $corpus/VERIFIED ]]; then
  t0=$SECONDS
  "$POKENET" corpus merge --out "$corpus" "${shard_dirs[@]}"
  "$POKENET" corpus verify "$corpus"
  "$POKENET" corpus stats "$corpus" > "$WORK/stats.txt" || true
  touch "$corpus/VERIFIED"
  stamp "merged and verified in $(( SECONDS - t0 )) s"
fi

run=$WORK/run-small
if [[ ! -e $run/DONE ]]; then
  if [[ -e $run/state.json ]]; then
    stamp "resuming training in $run"
    t0=$SECONDS
    "$POKENET" train --corpus "$corpus" --out "$run" --resume
  else
    if [[ -z ${EPOCHS:-} ]]; then
      trial=$WORK/trial-2-epochs
      rm -rf "$trial"
      t0=$SECONDS
      "$POKENET" train --corpus "$corpus" --out "$trial" --config small --epochs 2 --lr "$LR"
      per_epoch=$(( (SECONDS - t0 + 1) / 2 ))
      EPOCHS=$(( TRAIN_BUDGET_S / (per_epoch > 0 ? per_epoch : 1) ))
      (( EPOCHS > 100 )) && EPOCHS=100
      (( EPOCHS < 1 )) && EPOCHS=1
      stamp "trial: 2 epochs in $(( SECONDS - t0 )) s (${per_epoch} s/epoch): training $EPOCHS epochs"
      rm -rf "$trial"
    fi
    t0=$SECONDS
    "$POKENET" train --corpus "$corpus" --out "$run" --config small --epochs "$EPOCHS" --lr "$LR"
  fi
  stamp "training finished in $(( SECONDS - t0 )) s"
  touch "$run/DONE"
fi

t0=$SECONDS
"$POKENET" eval --checkpoint "$run" --corpus "$corpus" --split all --out "$WORK/eval.json" \
  > "$WORK/eval.txt"
stamp "evaluated in $(( SECONDS - t0 )) s"
cat "$WORK/eval.txt"
