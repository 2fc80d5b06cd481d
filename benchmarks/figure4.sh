#!/bin/bash
# One device call for Figure 4 of the paper: SEEDS seeds of ALGO on TASK trained side by side on one GPU, each its
# own process (the GPU time-shared, each process a slice of its memory and (16 - SEEDS) / SEEDS planner workers),
# to the task preset's budget or MINUTES of wall clock (compiles included), whichever comes first; evaluation every
# EVAL_INTERVAL env steps with 64 episodes (MoPA-SAC stochastic, SAC deterministic, as the original scripts).
# The run folders (metrics.csv, config.json, stdout; no checkpoints) are packed into $OUT/figure4_TASK_ALGO.tgz
# every minute, so a cut-off call still returns what was written; the status of each seed goes to $OUT/figure4.log.
#   bash benchmarks/figure4.sh TASK ALGO [SEEDS] [NUM_ENVS] [MINUTES] [EXTRA FLAGS...]
# Needs $OUT; run from the repo root with the wheels in .whl/ carried (benchmarks/device_setup.sh installs them).
set -u
TASK=${1:?task}; ALGO=${2:?algo}; SEEDS=${3:-3}; NUM_ENVS=${4:-256}; MINUTES=${5:-8.5}
shift $(( $# < 5 ? $# : 5 ))
EVAL_INTERVAL=${EVAL_INTERVAL:-50000}
. benchmarks/device_setup.sh
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.85 / $SEEDS, 3))")
WORKERS=$(( (16 - SEEDS) / SEEDS )); [ "$WORKERS" -ge 1 ] || WORKERS=1
ROOT=/tmp/figure4/${TASK}_${ALGO}
mkdir -p "$ROOT"
LOG=$OUT/figure4.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$LOG"
echo "$TASK $ALGO: $SEEDS seeds x $NUM_ENVS envs, $WORKERS planner workers each, --max-minutes $MINUTES $*" | tee -a "$LOG"
pids=()
for s in $(seq 0 $(( SEEDS - 1 ))); do
  python3 -m mopa_jax.train --env "$TASK" --algo "$ALGO" --seed "$s" --num-envs "$NUM_ENVS" \
    --planner-workers "$WORKERS" --eval-interval "$EVAL_INTERVAL" --eval-episodes 64 --ckpt-interval 100000000 \
    --max-minutes "$MINUTES" --no-progress --log-dir "$ROOT/seed$s" "$@" > "$ROOT/seed$s.log" 2>&1 &
  pids+=($!)
done
pack() { tar czf "$OUT/pack.tmp" --exclude=checkpoint --exclude=best -C /tmp/figure4 . \
           && mv "$OUT/pack.tmp" "$OUT/figure4_${TASK}_${ALGO}.tgz"; }
alive() { for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && return 0; done; return 1; }
while alive; do
  sleep 60; pack
  for s in $(seq 0 $(( SEEDS - 1 ))); do
    echo "seed $s: $(grep '^\[' "$ROOT/seed$s.log" | tail -n 1)" | tee -a "$LOG"
  done
done
wait
pack
for s in $(seq 0 $(( SEEDS - 1 ))); do
  echo "== seed $s" | tee -a "$LOG"; tail -n 3 "$ROOT/seed$s.log" | tee -a "$LOG"
done
