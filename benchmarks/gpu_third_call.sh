#!/bin/bash
# Issue 30's third device call (needs $OUT; run from the repo root with .whl carried): the 1,024-env --profile runs
# of the SAC baseline on Sawyer Assembly and of MoPA-SAC on push2d, each for about half of MAXS seconds
# (compile included; the status line every minute; log, metrics.csv and config.json of each in $OUT).
#   MAXS=570 bash benchmarks/gpu_third_call.sh
set -u
T0=$(date +%s)
. benchmarks/device_setup.sh
nvidia-smi -L
run() {  # NAME ENV ALGO SECONDS
  local min; min=$(python3 -c "print(round(($4 - 25) / 60, 2))")
  echo "== $1: --max-minutes $min"
  timeout $(( $4 - 5 )) python3 -m mopa_jax.train --env "$2" --algo "$3" --num-envs 1024 --planner-workers 14 \
    --eval-interval 20000 --eval-episodes 64 --ckpt-interval 100000000 --max-minutes "$min" --profile --no-progress \
    --log-dir "/tmp/$1" > "$OUT/$1.log" 2>&1
  echo "$1 rc $?"; tail -n 12 "$OUT/$1.log"
  cp "/tmp/$1/metrics.csv" "$OUT/$1_metrics.csv" 2>/dev/null; cp "/tmp/$1/config.json" "$OUT/$1_config.json" 2>/dev/null
}
HALF=$(( (${MAXS:-570} - ($(date +%s) - T0)) / 2 ))
run sac_assembly sawyer_assembly sac "$HALF"
LEFT=$(( ${MAXS:-570} - ($(date +%s) - T0) ))
[ "$LEFT" -ge 120 ] && run mopa_push2d push2d mopa_sac "$LEFT"
echo "all done after $(( $(date +%s) - T0 )) s"
