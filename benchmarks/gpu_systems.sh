#!/bin/bash
# One device call: every system of the paper trained side by side on one GPU, each for MINUTES of wall
# clock (compile included), on TASK. Each run is its own process (the GPU is time-shared; each process
# gets a slice of its memory and two planner workers). Logs (metrics.csv, config.json, stdout) are packed
# into $OUT/runs.tgz every minute, so a cut-off call still returns what was written.
#   bash benchmarks/gpu_systems.sh [TASK] [MINUTES] [NUM_ENVS] [ALGO ...]
# Needs $OUT; run from the repo root after `. benchmarks/device_setup.sh`.
set -u
TASK=${1:-sawyer_assembly}
MINUTES=${2:-6}
NUM_ENVS=${3:-256}
shift 3 2>/dev/null || shift $#
ALGOS=${*:-mopa_sac sac_large sac_ik mopa_sac_ik mopa_sac_discrete mopa_td3 rrt_star}
N=$(echo $ALGOS | wc -w)
FRACTION=$(python3 -c "print(round(0.85 / $N, 3))")
export XLA_PYTHON_CLIENT_MEM_FRACTION=$FRACTION
ROOT=/tmp/runs/$TASK
mkdir -p "$ROOT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$ROOT/gpu.txt"
git rev-parse HEAD > "$ROOT/commit.txt" 2>/dev/null || true
pids=()
for a in $ALGOS; do
  algo=$a; extra=()
  if [ "$a" = rrt_star ]; then algo=mopa_sac; extra=(--planner-algorithm rrt_star); fi
  python3 -m mopa_jax.train --env "$TASK" --algo "$algo" "${extra[@]}" --num-envs "$NUM_ENVS" \
    --planner-workers 2 --replay-capacity 300000 --eval-interval 25000 --eval-episodes 64 \
    --ckpt-interval 100000000 --max-minutes "$MINUTES" --log-dir "$ROOT/$a-seed0" --no-progress \
    > "$ROOT/$a.log" 2>&1 &
  pids+=($!)
done
pack() { tar czf "$OUT/runs.tgz.tmp" --exclude=checkpoint -C /tmp/runs . && mv "$OUT/runs.tgz.tmp" "$OUT/runs.tgz"; }
alive() { for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && return 0; done; return 1; }
while alive; do
  sleep 60; pack
  for a in $ALGOS; do printf '%s: %s\n' "$a" "$(tail -c 300 "$ROOT/$a.log" | tr '\n' ' ' | tail -c 160)"; done
done
wait
pack
for a in $ALGOS; do echo "== $a"; tail -n 3 "$ROOT/$a.log"; f="$ROOT/$a-seed0/metrics.csv"; [ -f "$f" ] && cut -d, -f1-12 "$f"; done
