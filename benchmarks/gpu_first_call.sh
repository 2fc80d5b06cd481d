#!/bin/bash
# The first GPU figures in one device call (needs $OUT; run from the repo root with .whl carried):
# issue 16's env step against the 16-core CPU peer on Sawyer Assembly (benchmarks.run, JSON in $OUT), then a
# 1,024-env MoPA-SAC Sawyer Assembly run with --profile for what is left of MAXS seconds (issue 18's per-phase
# split: the status line every minute, metrics.csv at each eval; log, metrics.csv and config.json in $OUT).
#   MAXS=585 BENCH_S=170 bash benchmarks/gpu_first_call.sh
set -u
T0=$(date +%s)
. benchmarks/device_setup.sh
nvidia-smi -L
echo "setup done after $(( $(date +%s) - T0 )) s"
timeout "${BENCH_S:-170}" python3 -m benchmarks.run --only cpu_peer env_step --tasks sawyer_assembly \
  --peer-physics lean full --peer-seconds 3 --batch-sizes 4096 16384 --env-steps 8 --out-dir "$OUT" 2>&1 \
  | grep -v -i warp | tail -40
echo "benchmarks done after $(( $(date +%s) - T0 )) s"
LEFT=$(( ${MAXS:-585} - ($(date +%s) - T0) ))
if [ "$LEFT" -lt 120 ]; then echo "no time left for the training run ($LEFT s)"; exit 0; fi
MIN=$(python3 -c "print(round(($LEFT - 25) / 60, 2))")
echo "training budget $LEFT s, --max-minutes $MIN"
timeout $(( LEFT - 5 )) python3 -m mopa_jax.train --env sawyer_assembly --num-envs 1024 --planner-workers 14 \
  --eval-interval 20000 --eval-episodes 64 --ckpt-interval 100000000 --max-minutes "$MIN" --profile --no-progress \
  --log-dir /tmp/r1 > "$OUT/train.log" 2>&1
echo "train rc $?"
tail -n 40 "$OUT/train.log"
cp /tmp/r1/metrics.csv /tmp/r1/config.json "$OUT/" 2>/dev/null
echo "all done after $(( $(date +%s) - T0 )) s"
