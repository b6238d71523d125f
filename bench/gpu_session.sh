#!/usr/bin/env bash
# Prepared device commands (one part per `run` call, so each stays under the 10-minute limit).
# Usage on the device machine, after `source .whl/install.sh`:
#   bash bench/gpu_session.sh learner_brax $OUT   # issue 4 learner rates, issue 5 Brax side by side
#   bash bench/gpu_session.sh sweep_dmc $OUT      # issue 8 sweep vs single runs, issue 7 DMC raw rates
part=${1:?part: warp_thesis | warp_fast | warp_raw | warp_aqe | learner_brax | sweep_dmc | learner | brax | sweep | dmc | thesis | breakdown | graphs | graphs_train | ceilings | precision | firsteval | lsiters}
out=${2:?out dir}
cd /tmp
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$out/gpu.txt" 2>&1
BASE_XLA="${XLA_FLAGS:-}"  # whatever the device image sets stays
CMDBUF="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
stamp() { echo "$1 rc=$2 wall_ms=$(( ($(date +%s%N) - $3) / 1000000 ))" >> "$out/rc.txt"; }
# Issue 27 (MuJoCo Warp through MJX). Each part fits one 9-minute call; warp must be installed first
# (shared/device/warp.sh: call 1 stashes part 1, call 2 sources .wpb/install.sh). Every line records
# physics_impl; thesis mode = 1 env per seed, seeds vmapped.
thesis_mode() {  # $1 label, $2 algo, $3 seeds, $4 impl, $5 preset, $6 timeout, rest: extra --set
  local label=$1 a=$2 s=$3 impl=$4 p=$5 lim=$6; shift 6
  local t0=$(date +%s%N)
  timeout "$lim" python3 -m mjxrl bench --env "${ENV:-hopper}" --algo "$a" --seeds "$s" --raw-steps 50 --chunks 2 \
    --set env.physics.impl="$impl" --set env.physics_preset="$p" --set buffer.capacity=100000 \
    --set train.log_interval=200 "$@" 2>> "$out/${label}_err.txt" \
    | sed "s/^{/{\"label\": \"$label\", /" >> "$out/thesis_warp.jsonl"
  stamp "thesis $label ${ENV:-hopper} $a $s $impl $p" "${PIPESTATUS[0]}" "$t0"
}
raw_batches() {  # $1 env, $2 impl, $3 preset, $4 batches, $5 timeout
  local t0=$(date +%s%N)
  timeout "$5" python3 -m mjxrl bench --env "$1" --algo sac --batches "$4" --raw-steps 50 \
    --set env.physics.impl="$2" --set env.physics_preset="$3" >> "$out/raw_warp.jsonl" 2>> "$out/raw_err.txt"
  stamp "raw $1 $2 $3 $4" $? "$t0"
}
if [ "$part" = warp_thesis ]; then
  # (b) hopper SAC thesis mode, 16 seeds: warp faithful (the new auto on a GPU) vs the jax paths.
  thesis_mode w16 sac 16 warp faithful 190
  raw_batches hopper warp faithful 1,16,256,4096 100
  thesis_mode jf16 sac 16 jax fast 130
  thesis_mode w64 sac 64 warp faithful 100
fi
if [ "$part" = warp_min ]; then
  # The one ratio that matters most, for a short call: hopper SAC thesis mode, 16 seeds, warp vs jax fast.
  thesis_mode w16 sac 16 warp faithful 190
  thesis_mode jf16 sac 16 jax fast 130
fi
if [ "$part" = warp_fast ]; then
  # Warp with the fast preset (fewer solver iterations) against warp faithful, hopper SAC, 16 seeds.
  thesis_mode wf16 sac 16 warp fast 120
  thesis_mode w16 sac 16 warp faithful 120
fi
if [ "$part" = warp_raw ]; then
  # (a) raw physics per env step, batch 1..4096, warp vs jax, faithful (jax also fast).
  for e in humanoid ant; do raw_batches "$e" warp faithful 1,16,256,4096 100; done
  for e in hopper humanoid ant; do raw_batches "$e" jax faithful 16,4096 100; done
  raw_batches humanoid jax fast 16,4096 80
fi
if [ "$part" = warp_aqe ]; then
  # (b, c) AQE thesis mode: hopper 16 seeds warp vs jax fast; humanoid 16 seeds warp; precision.
  thesis_mode aqe_w16 aqe 16 warp faithful 150
  thesis_mode aqe_w16_high aqe 16 warp faithful 120 --set train.matmul_precision=high
  ENV=humanoid thesis_mode hum_aqe_w16 aqe 16 warp faithful 170
  thesis_mode aqe_jf16 aqe 16 jax fast 130
fi
if [ "$part" = learner_brax ] || [ "$part" = learner ]; then
  for s in 1 16; do for a in sac aqe redq tqc; do
    t0=$(date +%s%N)
    timeout 55 python3 -m mjxrl bench --env hopper --algo "$a" --learner --seeds "$s" >> "$out/learner.jsonl" 2>> "$out/learner_err.txt"
    stamp "learner $a $s" $? "$t0"
  done; done
fi
if [ "$part" = learner_min ]; then  # the learner part in the order that matters most, for a short call
  for sa in "aqe 16" "sac 16" "redq 16" "tqc 16" "aqe 1" "sac 1" "redq 1" "tqc 1"; do
    set -- $sa; t0=$(date +%s%N)
    timeout 55 python3 -m mjxrl bench --env hopper --algo "$1" --learner --seeds "$2" >> "$out/learner.jsonl" 2>> "$out/learner_err.txt"
    stamp "learner $1 $2" $? "$t0"
  done
fi
if [ "$part" = learner_brax ] || [ "$part" = brax ]; then
  t0=$(date +%s%N)
  timeout 300 python3 -m mjxrl bench --env hopper --algo sac --brax --num-envs 128 --steps 102400 \
    --set env.physics_preset=fast --set env.physics.impl=jax --set train.log_interval=1280 --set train.eval_interval=51200 \
    --set train.eval_episodes=5 --set algo.update_after=8192 --set algo.warmup_steps=8192 \
    > "$out/brax.json" 2> "$out/brax_err.txt"
  stamp "brax hopper 128 envs" $? "$t0"
fi
if [ "$part" = sweep_dmc ] || [ "$part" = sweep ]; then
  common=(--env hopper --algo sop-ere --steps 5000 --quiet --set algo.warmup_steps=1000 --set algo.update_after=1000
    --set train.log_interval=1000 --set train.eval_interval=5000 --set train.eval_episodes=5)
  t0=$(date +%s%N)
  timeout 200 python3 -m mjxrl sweep "${common[@]}" --seeds 8 --grid buffer.ere_eta0=0.99,0.994,0.996,0.998 \
    --out "$out/sweep" > /dev/null 2>> "$out/sweep_err.txt"
  stamp "sweep 4x8" $? "$t0"
  for eta in 0.99 0.994; do
    t0=$(date +%s%N)
    timeout 60 python3 -m mjxrl train "${common[@]}" --seeds 1 --set buffer.ere_eta0=$eta --out "$out/single_$eta" \
      > /dev/null 2>> "$out/single_err.txt"
    stamp "single eta0=$eta" $? "$t0"
  done
fi
if [ "$part" = sweep_dmc ] || [ "$part" = dmc ]; then
  for e in fish-swim walker-run hopper-hop quadruped-run humanoid-run cheetah-run; do
    t0=$(date +%s%N)
    timeout 40 python3 -m mjxrl bench --env "$e" --algo sac --no-train --raw-steps 50 --seeds 1 --num-envs 256 \
      >> "$out/dmc.jsonl" 2>> "$out/dmc_err.txt"
    stamp "dmc $e 256" $? "$t0"
  done
fi
if [ "$part" = breakdown ]; then
  # Issue 5 item 3: where a loop iteration's time goes (hopper, SAC, 16 seeds, fast physics).
  t0=$(date +%s%N)
  timeout 120 python3 -m mjxrl bench --env hopper --algo sac --seeds 16 --breakdown --set env.physics.impl=jax --raw-steps 50 --chunks 2 \
    --set env.physics_preset=fast --set buffer.capacity=100000 --set train.log_interval=200 \
    >> "$out/breakdown.jsonl" 2>> "$out/breakdown_err.txt"
  stamp "breakdown sac 16" $? "$t0"
fi
if [ "$part" = thesis ]; then
  # Issue 5 item 2: thesis mode (1 env per seed, seeds vmapped), hopper, fast physics, train chunks timed.
  for a in sac aqe; do for s in 16 64; do
    t0=$(date +%s%N)
    timeout 150 python3 -m mjxrl bench --env hopper --algo "$a" --seeds "$s" --raw-steps 50 --chunks 2 \
      --set env.physics_preset=fast --set buffer.capacity=100000 --set train.log_interval=200 \
      >> "$out/thesis.jsonl" 2>> "$out/thesis_err.txt"
    stamp "thesis $a $s" $? "$t0"
  done; done
fi
if [ "$part" = graphs ]; then
  # Issue 5 item 4: MJX's solver is a while loop whose predicate XLA copies to the host every iteration.
  # With WHILE/CONDITIONAL command buffers (CUDA graph conditional nodes) the loop stays on the device.
  for v in default cmdbuf; do
    flags="$BASE_XLA"; [ "$v" = cmdbuf ] && flags="$BASE_XLA $CMDBUF"
    t0=$(date +%s%N)
    XLA_FLAGS="$flags" MJXRL_NO_COMPILE_CACHE=1 timeout 90 python3 -m mjxrl bench --env hopper --algo sac --no-train \
      --raw-steps 50 --seeds 16 --set env.physics_preset=fast 2>> "$out/graphs_err.txt" \
      | sed "s/^{/{\"xla_variant\": \"$v\", /" >> "$out/graphs.jsonl"
    stamp "graphs raw $v" "${PIPESTATUS[0]}" "$t0"
  done
fi
if [ "$part" = graphs_train ]; then
  # The same flags on the whole thesis-mode loop, plus GEMM autotuning off (compile time).
  for v in default cmdbuf cmdbuf_noautotune; do
    case $v in default) flags="$BASE_XLA";; cmdbuf) flags="$BASE_XLA $CMDBUF";; *) flags="$BASE_XLA $CMDBUF --xla_gpu_autotune_level=0";; esac
    t0=$(date +%s%N)
    XLA_FLAGS="$flags" MJXRL_NO_COMPILE_CACHE=1 timeout 170 python3 -m mjxrl bench --env hopper --algo sac --seeds 16 \
      --raw-steps 50 --chunks 2 --set env.physics_preset=fast --set buffer.capacity=100000 \
      --set train.log_interval=200 2>> "$out/graphs_train_err.txt" \
      | sed "s/^{/{\"xla_variant\": \"$v\", /" >> "$out/graphs_train.jsonl"
    stamp "graphs train $v" "${PIPESTATUS[0]}" "$t0"
  done
fi
if [ "$part" = ceilings ]; then
  # Issue 5 item 3: raw env ceilings at batch 1, 16, 256, 4096 (ENVS, default hopper; fast then faithful).
  for e in ${ENVS:-hopper}; do for p in fast faithful; do
    t0=$(date +%s%N)
    timeout 280 python3 -m mjxrl bench --env "$e" --algo sac --batches 1,16,256,4096 --raw-steps 50 \
      --set env.physics_preset=$p >> "$out/ceilings.jsonl" 2>> "$out/ceilings_err.txt"
    stamp "ceilings $e $p" $? "$t0"
  done; done
fi
if [ "$part" = firsteval ]; then
  # The evaluation program compiled in a background thread (train.background_compile) against at the
  # first evaluation: wall-clock and the progress lines' elapsed time of the first evaluation.
  for bg in on off; do
    t0=$(date +%s%N)
    MJXRL_NO_COMPILE_CACHE=1 timeout 280 python3 -m mjxrl train --env hopper --algo sac --seeds 16 --steps 800 \
      --set env.physics_preset=fast --set buffer.capacity=100000 --set train.log_interval=200 \
      --set train.eval_interval=400 --set train.eval_episodes=5 --set algo.warmup_steps=100 \
      --set algo.update_after=100 --set train.background_compile=$bg --out "$out/firsteval_$bg" \
      > /dev/null 2> "$out/firsteval_$bg.txt"
    stamp "firsteval background=$bg" $? "$t0"
  done
fi
if [ "$part" = lsiters ]; then
  # Issue 5 item 4 (MJX solver settings): under vmap the line search runs all its ls_iterations in every
  # Newton iteration, while ~80% of line searches need <= 4 (CPU counts and fidelity: docs/envs.md). Raw
  # thesis-mode stepping (16 envs, fast preset) at ls_iterations 12 (the old preset) / 8 / 6 (the preset) / 4.
  for e in hopper ant; do for ls in 12 8 6 4; do
    t0=$(date +%s%N)
    timeout 90 python3 -m mjxrl bench --env "$e" --algo sac --no-train --raw-steps 50 --seeds 16 \
      --set env.physics_preset=fast --set env.physics.ls_iterations=$ls 2>> "$out/lsiters_err.txt" \
      | sed "s/^{/{\"ls_iterations\": $ls, /" >> "$out/lsiters.jsonl"
    stamp "lsiters $e $ls" "${PIPESTATUS[0]}" "$t0"
  done; done
fi
if [ "$part" = precision ]; then
  # Issue 5 item 4: the AQE learner (16 seeds) at each matmul precision (train.matmul_precision).
  for p in highest tensorfloat32 bfloat16; do
    t0=$(date +%s%N)
    timeout 60 python3 -m mjxrl bench --env hopper --algo aqe --learner --seeds 16 \
      --set train.matmul_precision=$p >> "$out/precision.jsonl" 2>> "$out/precision_err.txt"
    stamp "precision aqe 16 $p" $? "$t0"
  done
fi
cat "$out"/gpu.txt "$out"/*.json* "$out/rc.txt" 2>/dev/null
