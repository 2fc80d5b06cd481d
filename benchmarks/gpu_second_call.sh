#!/bin/bash
# Issue 30's second device call (needs $OUT; run from the repo root with .whl carried): issue 19's 16-core planner
# figures on the Sawyer Assembly query mix (pool sizes 1 4 16, a 2,000-query stream, the
# range/budget sweep), then the lean env step of push2d, Sawyer Push and Sawyer Lift at one large batch against
# the 16-core CPU peer on the lean and the full MJCF (benchmarks.run, JSON in $OUT).
#   PLAN_S=230 BENCH_S=330 bash benchmarks/gpu_second_call.sh
set -u
T0=$(date +%s)
. benchmarks/device_setup.sh
nvidia-smi -L
echo "setup done after $(( $(date +%s) - T0 )) s"
timeout "${PLAN_S:-230}" python3 -m benchmarks.planner_throughput --task sawyer_assembly --workers 1 4 16 \
  --stream 2000 --sweep --out "$OUT/planner_throughput_sawyer_assembly.json" 2>&1 | tail -40
echo "planner done after $(( $(date +%s) - T0 )) s"
timeout "${BENCH_S:-330}" python3 -m benchmarks.run --only cpu_peer env_step --tasks push2d sawyer_push sawyer_lift \
  --peer-physics lean full --peer-seconds 3 --batch-sizes 8192 --env-steps 8 --out-dir "$OUT" 2>&1 | tail -40
echo "all done after $(( $(date +%s) - T0 )) s"
