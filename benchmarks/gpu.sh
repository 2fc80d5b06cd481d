#!/bin/bash
# GPU measurements on the device machine (run from the repo root with the wheels in .whl/ carried; needs $OUT).
#   bash benchmarks/gpu.sh physics   # lean env step of the four tasks at 16,384 envs (Assembly also 32,768 and
#                                    # 65,536), the 16-process CPU peer (lean + full MJCF), the planner pool alone
#   bash benchmarks/gpu.sh eval      # MoPA-SAC Sawyer Assembly, 1,024 envs, --profile: without evaluation, then with
#                                    # --eval-interval 20000 --eval-episodes 64, each for about half the call
#   bash benchmarks/gpu.sh critic    # MoPA-SAC Sawyer Assembly (or TASK=...), 1,024 envs, the critics with --critic-layer-norm,
#                                    # the preset's 1.5M env steps or the call (TOTAL_S, default 560), 8-episode
#                                    # evaluations every 50k in batches of 8 (metrics rows): does Q stay bounded?
# Every step's output is tee'd into $OUT as it goes (a machine can be taken back mid-call); the JSON of each
# benchmark and each run's metrics.csv / config.json land in $OUT.
set -u
T0=$(date +%s)
since() { echo "$(( $(date +%s) - T0 )) s"; }
. benchmarks/device_setup.sh
nvidia-smi --query-gpu=name,memory.total --format=csv | tee -a "$OUT/gpu.log"
quiet() { grep -v -i "warp\|Source Location\|external/xla" ; }

physics() {
  # The CPU peer first: it needs no GPU (JAX kept on the CPU, or its 16 processes take the GPU's memory).
  JAX_PLATFORMS=cpu timeout 120 python3 -m benchmarks.run --only cpu_peer --peer-seconds 3 --out-dir "$OUT/peer" \
    2>&1 | quiet | tee -a "$OUT/gpu.log" | tail -40
  echo "peer done after $(since)" | tee -a "$OUT/gpu.log"
  JAX_PLATFORMS=cpu timeout 150 python3 -m benchmarks.planner_throughput --task sawyer_assembly --workers 4 16 \
    --stream 2000 --out "$OUT/planner_sawyer_assembly.json" 2>&1 | quiet | tee -a "$OUT/gpu.log" | tail -30
  echo "planner done after $(since)" | tee -a "$OUT/gpu.log"
  timeout 260 python3 -m benchmarks.run --only env_step --tasks sawyer_assembly --batch-sizes 16384 32768 65536 \
    --env-steps 8 --out-dir "$OUT/assembly" 2>&1 | quiet | tee -a "$OUT/gpu.log" | tail -30
  echo "assembly env_step done after $(since)" | tee -a "$OUT/gpu.log"
  timeout $(( 570 - ($(date +%s) - T0) )) python3 -m benchmarks.run --only env_step \
    --tasks sawyer_push sawyer_lift push2d --batch-sizes 16384 --env-steps 8 --out-dir "$OUT/others" 2>&1 | quiet \
    | tee -a "$OUT/gpu.log" | tail -30
  echo "all done after $(since)" | tee -a "$OUT/gpu.log"
}

train_run() {  # NAME SECONDS FLAGS...: one training run of at most SECONDS (compiles included)
  local name=$1 secs=$2; shift 2
  local min; min=$(python3 -c "print(round(($secs - 40) / 60, 2))")
  echo "== $name: --max-minutes $min $*" | tee -a "$OUT/gpu.log"
  # metrics.csv copied into $OUT every 20 s as well, in case the machine is taken back mid-run
  ( while sleep 20; do cp "/tmp/$name/metrics.csv" "$OUT/${name}_metrics.csv" 2>/dev/null; done ) &
  local copier=$!
  timeout $(( secs - 5 )) python3 -m mopa_jax.train --max-minutes "$min" --profile --no-progress \
    --ckpt-interval 100000000 --log-dir "/tmp/$name" "$@" 2>&1 | quiet | tee "$OUT/$name.log" | tail -n 6
  echo "$name rc $? after $(since)" | tee -a "$OUT/gpu.log"
  kill $copier 2>/dev/null
  cp "/tmp/$name/metrics.csv" "$OUT/${name}_metrics.csv" 2>/dev/null
  cp "/tmp/$name/config.json" "$OUT/${name}_config.json" 2>/dev/null
}

eval_cost() {  # TOTAL_S (default 575): the call's seconds, split between the two runs
  local common=(--env sawyer_assembly --num-envs 1024 --planner-workers 14) total=${TOTAL_S:-575}
  train_run noeval $(( (total - ($(date +%s) - T0)) / 2 )) "${common[@]}" --eval-interval 100000000
  train_run eval $(( total - ($(date +%s) - T0) )) "${common[@]}" --eval-interval 20000 --eval-episodes 64
  echo "all done after $(since)" | tee -a "$OUT/gpu.log"
}

critic_layer_norm() {  # TOTAL_S (default 560), TASK (default sawyer_assembly)
  train_run "critic_ln_${TASK:-sawyer_assembly}" $(( ${TOTAL_S:-560} - ($(date +%s) - T0) )) --env "${TASK:-sawyer_assembly}" --num-envs 1024 \
    --planner-workers 14 --eval-interval 50000 --eval-episodes 8 --eval-batch 8 --critic-layer-norm
  echo "all done after $(since)" | tee -a "$OUT/gpu.log"
}

case "${1:-}" in
  physics) physics ;;
  eval) eval_cost ;;
  critic) critic_layer_norm ;;
  *) echo "usage: bash benchmarks/gpu.sh physics|eval|critic" >&2; exit 2 ;;
esac
