#!/usr/bin/env bash
# The whole GPU job in one go: build the extension, run the GPU tests and the sanitizers, run every
# benchmark, print a short table last. Logs and result files go to $SUITE_DIR (default ./gpu_out) and,
# when $OUT is set, are packed into $OUT/suite.tgz (one file carries them all).
#
#   bash benchmarks/gpu_suite.sh              # everything
#   SUITE_STEPS="build test" bash benchmarks/gpu_suite.sh
#   SUITE_STEPS="bench" BENCH_ARGS="--quick" bash benchmarks/gpu_suite.sh
#
# Steps: build, test (TEST_PATHS, default tests; TEST_SPLIT=1 makes each path its own step with its own
# LIMIT_TEST), sanitize, bench (dispatch, na2d, block_tail, nad_block, pgm, decoder; BENCHES picks a subset, NAME@LABEL
# runs one again with other arguments), and on request probe (tests/surge_ops/probe_tail_tiles.py: which
# block-tail tile faults, one process a tile; LIMIT_PROBE, PROBE_ARGS) and ablate (the full-scale
# `surge ablate` into $ABLATE_OUT, default ./ablation_out, stopping by ABLATE_MINUTES, default 8.5, with
# $ABLATE_ARGS; rerun until its summary line says all runs are done; the results without checkpoints come
# back as ablation.tgz, docs/ablation.md). Each step's status is recorded; a failed
# step does not stop the others. Each has a time limit (LIMIT_BUILD, LIMIT_TEST, LIMIT_SANITIZE,
# LIMIT_BENCH seconds) so that one hung step cannot eat the whole run; rc=124 means it hit the limit.
# SUITE_DEADLINE (seconds from the start) caps them all: a step gets at most what is left of it, and
# the steps after it are recorded as skipped.
#
# SUITE_PRESET names a whole run whose variables it fills where unset (`SUITE_PRESET=tma bash ...`):
#   tma       the Hopper main loop (triton-tma): the cuda tests of the fused core's and nad_block's TMA
#             forms, then na2d's; the decoder on it under CUDA graphs and eager; nad_block with TMA
#             key/values; na2d forward and forward + backward per stage against the gather and CUDA
#             kernels (every autotuning tile), the fused core, the TF32 rows (~10 min on an H100; the
#             deadline drops what does not fit)
#   general   na1d / na2d / na3d beyond the plain case (stride, additional keys, ranks 1 and 3) on the
#             general Triton kernels and na2d's stride on the CUDA kernels (built first): their cuda
#             tests, bench_na against natten, the plain CUDA kernels again (the stride rule must not slow
#             them: bench_na2d_stages_tma_*_2026-12-24 has them before) (~8 min and the build)
#   (SUITE_DRY_RUN=1 prints the variables a preset resolves to and runs nothing)
#   captured  the decoder under CUDA graphs with backends chosen by device time (surge_ops.device_time_only,
#             as SurGe.infer captures: the TMA main loop on Hopper) against the eager choice captured, with
#             DINOv2-L; ConvStack-L at its best (torch.compile reduce-overhead) in the same run; the GPU
#             tests of graph replay; host time per call of each na2d backend with cProfile;
#             torch.compile's graph breaks in the NAD on the GPU paths (~8 min and the build)
#   host      host time: the GPU tests of the one-GEMM fc1 + ReLU, the cached weight casts, the cached
#             Triton launcher, graph replay and the precision policies; an eager decoder forward with
#             the weight casts cached and recast each call,
#             interleaved, with its census (ops, casts, kernels); the captured decoder, and bf16 again
#             with autocast's per-call casts; eager and training rows with the by-part table; each na2d
#             backend's launch per path with cProfile, last (~8 min and the build)
#   train     the GPU tests of the fused backward's column sums (and the block tail's backward at the
#             stage shapes, which takes them); where a training step's time goes: its host time, op
#             census and cProfile for both
#             decoders (bench_dispatch --decoder-pass train); the eager bf16 step and forward with the top
#             kernels and host operations (summed kernel time beside host time); the bias gradients'
#             column sums each way (bench_bias_grads); nad_block forward + backward at the fused stages
#             against the module chain (~8 min and the build)
#   trainstep the whole bf16 training step captured as one CUDA graph (surge.train.captured_step) for
#             both decoders, beside the captured forward; both captured steps again with autograd's
#             parameter gradients (--param-grads autograd: the Linears' and the convs' bias GEMMs off);
#             the kernels of each captured step and forward (--profile); the eager rows (fused AdamW),
#             with and without the GEMM gradients (their Python Functions cost host time a call, which
#             an eager, host-bound step pays);
#             the GPU tests of the fp32-result parameter-gradient GEMMs and the convs' bias sums
#             (surge.models.gemm_grads, surge_ops._reductions), of the captured step (NAD's fused blocks
#             in bf16 and fp32 against eager steps), of the fused core's Triton backends (the LayerNorm +
#             RoPE row kernels) at the stage shapes, of the fused blocks' backward at the stage shapes
#             under bf16 autocast and of the tail's at 256^2 and 128^2 in bf16 (~9 min and the build)
#   baseline  the decoder's reference rows (DESIGN section 7): CUDA graphs and compiled, bf16 / tf32 /
#             fp32-strict, with DINOv2-L; bf16 training with 128- and 256-wide fused blocks; tf32 nad_block;
#             the per-part table (~9.5 min)
set -u
cd "$(dirname "$0")/.."
case "${SUITE_PRESET:-}" in
  tma)
    : "${SUITE_DEADLINE:=570}" "${SUITE_STEPS:=build test bench}" "${LIMIT_TEST:=150}"
    : "${TEST_PATHS:=tests/surge_ops/test_qknorm_rope_triton.py::test_nad_stage_shapes_tma_main_loop_cuda tests/surge_ops/test_nad_block.py::test_triton_tma_at_the_nad_stage_shapes tests/surge_ops/test_na2d_tma.py}"
    : "${BENCHES:=decoder@graphstma decoder@tma nad_block@blocktma na2d@bf16 na2d@fused na2d@tf32}"
    : "${BENCH_ARGS_GRAPHSTMA:=--policies bf16 tf32 --backends block cuda+tail triton-tma+tail --compile all --compile-mode cuda-graphs --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_GRAPHSTMA:=90}"
    : "${BENCH_ARGS_BF16:=--stages 32 64 128 256 512 --dtypes bf16 --impls triton-tma-kernels triton-tma-packed-kernels triton-gather-kernels cuda-kernels cuda-packed-kernels --passes fwd fwd+bwd --no-fused --tma-tiles --iters 20}"
    : "${LIMIT_BENCH_BF16:=200}"
    : "${BENCH_ARGS_FUSED:=--stages 128 512 --dtypes bf16 --impls fused-triton-tma-kernels fused-triton-kernels fused-cuda-kernels --fused-passes fwd fwd+bwd --iters 20}"
    : "${LIMIT_BENCH_FUSED:=50}"
    : "${BENCH_ARGS_TMA:=--policies bf16 --backends block cuda+tail triton-tma+tail --compile none --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2 --by-part}"
    : "${LIMIT_BENCH_TMA:=90}"
    : "${BENCH_ARGS_BLOCKTMA:=--stages 512x64 256x128 --variants split triton triton-tma --passes fwd --iters 20}"
    : "${LIMIT_BENCH_BLOCKTMA:=60}"
    : "${BENCH_ARGS_TF32:=--stages 64 256 512 --dtypes fp32 --tf32 --impls triton-tma-kernels triton-gather-kernels cuda-kernels --passes fwd fwd+bwd --no-fused --iters 20}"
    : "${LIMIT_BENCH_TF32:=60}" ;;
  general)
    : "${SUITE_DEADLINE:=570}" "${SUITE_STEPS:=build test bench}" "${LIMIT_TEST:=200}"
    : "${TEST_PATHS:=tests/surge_ops/test_na2d_cuda.py::TestStride tests/surge_ops/test_na_triton.py}"
    : "${BENCHES:=na@general na2d@plain}"
    : "${BENCH_ARGS_PLAIN:=--stages 32 128 512 --dtypes bf16 --impls cuda-kernels triton-gather-kernels --passes fwd fwd+bwd --no-fused --iters 20}"
    : "${LIMIT_BENCH_PLAIN:=60}"
    : "${BENCH_ARGS_GENERAL:=--dtypes bf16 --passes fwd fwd+bwd --variants triton cuda natten}"
    : "${LIMIT_BENCH_GENERAL:=200}" ;;
  captured)
    : "${SUITE_DEADLINE:=570}" "${SUITE_STEPS:=build test bench}" "${LIMIT_TEST:=150}"
    : "${TEST_PATHS:=tests/surge_ops/test_na2d_tma.py::test_device_time_only_takes_it_on_hopper_cuda tests/surge/test_cuda_graphs.py tests/surge_ops/test_launch.py}"
    : "${BENCHES:=decoder@graphs decoder@convbest dispatch@host decoder@eagercached decoder@eagertriton decoder@graphseager decoder@breaks}"
    : "${BENCH_ARGS_EAGERCACHED:=--triton-launch cached --policies bf16 --backends block triton+tail triton-tma+tail --compile none --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_EAGERCACHED:=60}"
    : "${BENCH_ARGS_EAGERTRITON:=--triton-launch triton --policies bf16 --backends block triton+tail triton-tma+tail --compile none --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_EAGERTRITON:=60}"
    : "${BENCH_ARGS_CONVBEST:=--decoders convstack-l --policies bf16 tf32 --compile all --compile-mode reduce-overhead --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_CONVBEST:=120}"
    : "${BENCH_ARGS_GRAPHS:=--policies bf16 tf32 --backends block cuda+tail triton-tma+tail --compile all --compile-mode cuda-graphs --no-train --sizes 512 --batches 1 --encoders none dinov2-l --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_GRAPHS:=200}"
    : "${BENCH_ARGS_GRAPHSEAGER:=--graphs-dispatch eager --policies bf16 tf32 --backends block --compile all --compile-mode cuda-graphs --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_GRAPHSEAGER:=80}"
    : "${BENCH_ARGS_HOST:=--backends cuda triton triton-tma --triton-launch cached triton --dtype bf16 --head-dim 64 --side 32 --iters 1000 --profile 20}"
    : "${LIMIT_BENCH_HOST:=90}"
    : "${BENCH_ARGS_BREAKS:=--graph-breaks --policies bf16 --backends block triton-tma+tail --sizes 512}"
    : "${LIMIT_BENCH_BREAKS:=100}" ;;
  host)
    : "${SUITE_DEADLINE:=570}" "${SUITE_STEPS:=build test bench}" "${LIMIT_TEST:=150}"
    : "${TEST_PATHS:=tests/surge/test_layers.py tests/surge/test_weight_casts.py tests/surge_ops/test_launch.py tests/surge/test_cuda_graphs.py tests/surge/test_decoder_precision.py}"
    : "${BENCHES:=dispatch@decoderhost decoder@graphshost decoder@graphsautocast decoder@eagerhost dispatch@launch}"
    : "${BENCH_ARGS_DECODERHOST:=--decoder --triton-launch cached --weight-casts cached autocast --decoder-blocks 12 --decoder-calls 5}"
    : "${LIMIT_BENCH_DECODERHOST:=90}"
    : "${BENCH_ARGS_GRAPHSHOST:=--policies bf16 tf32 --backends block triton-tma+tail --compile all --compile-mode cuda-graphs --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_GRAPHSHOST:=130}"
    : "${BENCH_ARGS_GRAPHSAUTOCAST:=--policies bf16 --backends block --compile all --compile-mode cuda-graphs --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2 --weight-casts autocast}"
    : "${LIMIT_BENCH_GRAPHSAUTOCAST:=60}"
    : "${BENCH_ARGS_EAGERHOST:=--policies bf16 --backends block --sizes 512 --batches 1 --encoders none --compile none --scenes 0 --iters 20 --warmup 5 --row-budget-s 3 --by-part}"
    : "${LIMIT_BENCH_EAGERHOST:=100}"
    : "${BENCH_ARGS_LAUNCH:=--backends triton triton-tma cuda --triton-launch triton cached --dtype bf16 --head-dim 64 --side 32 --iters 300 --profile 15}"
    : "${LIMIT_BENCH_LAUNCH:=150}" ;;
  train)
    : "${SUITE_DEADLINE:=570}" "${SUITE_STEPS:=build test bench}" "${LIMIT_TEST:=120}"
    : "${TEST_PATHS:=tests/surge_ops/test_reductions.py tests/surge_ops/test_proj_residual_mlp.py::test_triton_at_the_nad_stage_shapes}"
    : "${BENCHES:=dispatch@trainhost decoder@train bias_grads nad_block@blocktrain}"
    : "${BENCH_ARGS_TRAINHOST:=--decoder --decoder-pass train --decoder-blocks 5 --decoder-calls 3 --profile 45}"
    : "${LIMIT_BENCH_TRAINHOST:=150}"
    : "${BENCH_ARGS_TRAIN:=--policies bf16 --backends block --sizes 512 --batches 1 --encoders none --compile none --scenes 0 --iters 20 --warmup 5 --row-budget-s 3 --profile}"
    : "${LIMIT_BENCH_TRAIN:=150}"
    : "${BENCH_ARGS_BIAS_GRADS:=--iters 20}" "${LIMIT_BENCH_BIAS_GRADS:=60}"
    : "${BENCH_ARGS_BLOCKTRAIN:=--stages 512x64 256x128 --variants split chain --passes fwd+bwd --iters 20}"
    : "${LIMIT_BENCH_BLOCKTRAIN:=90}" ;;
  trainstep)
    : "${SUITE_DEADLINE:=570}" "${SUITE_STEPS:=build test bench}" "${LIMIT_TEST:=200}"
    : "${TEST_PATHS:=tests/surge/test_gemm_grads.py tests/surge_ops/test_reductions.py tests/surge/test_captured_step.py tests/surge_ops/test_qknorm_rope_triton.py::test_nad_stage_shapes_tma_main_loop_cuda tests/surge_ops/test_nad_block.py::test_backward_at_the_nad_stage_shapes_under_autocast tests/surge_ops/test_proj_residual_mlp.py::test_triton_at_the_nad_stage_shapes[256-128-bf16] tests/surge_ops/test_proj_residual_mlp.py::test_triton_at_the_nad_stage_shapes[128-256-bf16]}"
    : "${BENCHES:=decoder@trainstep decoder@trainstepautograd decoder@trainstepprofile decoder@traineager decoder@traineagerautograd}"
    : "${BENCH_ARGS_TRAINSTEP:=--policies bf16 --backends block --compile all --compile-mode cuda-graphs --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_TRAINSTEP:=200}"
    : "${BENCH_ARGS_TRAINSTEPAUTOGRAD:=--param-grads autograd --policies bf16 --backends block --compile all --compile-mode cuda-graphs --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_TRAINSTEPAUTOGRAD:=180}"
    : "${BENCH_ARGS_TRAINEAGER:=--policies bf16 --backends block --compile none --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_TRAINEAGER:=100}"
    : "${BENCH_ARGS_TRAINEAGERAUTOGRAD:=--param-grads autograd --policies bf16 --backends block --compile none --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_TRAINEAGERAUTOGRAD:=100}"
    : "${BENCH_ARGS_TRAINEAGERFOREACH:=--adamw foreach --policies bf16 --backends block --compile none --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_TRAINEAGERFOREACH:=90}"
    : "${BENCH_ARGS_TRAINSTEPPROFILE:=--policies bf16 --backends block --compile all --compile-mode cuda-graphs --sizes 512 --batches 1 --encoders none --scenes 0 --iters 5 --warmup 2 --row-budget-s 1 --profile}"
    : "${LIMIT_BENCH_TRAINSTEPPROFILE:=150}" ;;
  baseline)
    : "${SUITE_DEADLINE:=570}" "${SUITE_STEPS:=build bench}"
    : "${BENCHES:=decoder@graphs decoder@compiled decoder@train nad_block@tf32}"
    : "${BENCH_ARGS_GRAPHS:=--policies bf16 fp32-strict tf32 --backends block --compile all --compile-mode cuda-graphs --no-train --sizes 512 --batches 1 --encoders none dinov2-l --scenes 0 --iters 20 --warmup 5 --row-budget-s 2}"
    : "${LIMIT_BENCH_GRAPHS:=110}"
    : "${BENCH_ARGS_COMPILED:=--policies bf16 tf32 fp32-strict --backends block --compile all --no-train --sizes 512 --batches 1 --encoders none --scenes 0 --iters 20 --warmup 5 --row-budget-s 3 --compile-budget-s 210}"
    : "${LIMIT_BENCH_COMPILED:=230}"
    : "${BENCH_ARGS_TRAIN:=--policies bf16 --sizes 512 --batches 1 --backends block block-256 --encoders none --compile none --scenes 0 --by-part}"
    : "${LIMIT_BENCH_TRAIN:=100}"
    : "${BENCH_ARGS_TF32:=--stages 512x64 256x128 --variants split triton --dtypes fp32 --tf32 --passes fwd --iters 20}"
    : "${LIMIT_BENCH_TF32:=60}" ;;
  "") ;;
  *) echo "gpu_suite.sh: unknown SUITE_PRESET '${SUITE_PRESET}' (tma, general, captured, host, train, trainstep, baseline)" >&2; exit 2 ;;
esac
if [ -n "${SUITE_DRY_RUN:-}" ]; then  # what would run, and with which arguments; nothing runs
  for name in SUITE_STEPS SUITE_DEADLINE TEST_PATHS BENCHES $(compgen -v BENCH_ARGS_) $(compgen -v LIMIT_); do
    echo "$name=${!name:-}"
  done
  exit 0
fi
PACK=${OUT:-}
OUT=${SUITE_DIR:-$PWD/gpu_out}
mkdir -p "$OUT"
STEPS=${SUITE_STEPS:-"build test sanitize bench"}
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0} MAX_JOBS=${MAX_JOBS:-16}
# Triton's autotuning results on disk: the tests and the benchmarks tune the same kernels and shapes,
# and each step is its own process (compiled kernels are cached on disk already).
export TRITON_CACHE_AUTOTUNING=${TRITON_CACHE_AUTOTUNING:-1}
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
SUMMARY=$OUT/summary.txt
: > "$SUMMARY"

step() {  # step NAME SECONDS COMMAND...: runs with a time limit, logs to $OUT/NAME.log, records status
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  if [ -n "${SUITE_DEADLINE:-}" ]; then  # the whole run's seconds: a step gets at most what is left
    local left=$((SUITE_DEADLINE - SECONDS - 5))
    if [ "$left" -lt 10 ]; then
      printf '%-22s skipped: SUITE_DEADLINE=%ss reached\n' "$name" "$SUITE_DEADLINE" | tee -a "$SUMMARY"
      return 124
    fi
    [ "$left" -lt "$limit" ] && limit=$left
  fi
  echo "=== $name (limit ${limit}s): $*" | tee -a "$OUT/suite.log"
  # SIGINT first: pytest then prints its summary of what ran, and the benchmarks write the rows they
  # have (KeyboardInterrupt); SIGKILL 15 s later if the step is still there.
  timeout -s INT -k 15 "$limit" "$@" > "$OUT/$name.log" 2>&1
  local rc=$?
  printf '%-22s rc=%-3s %5ss\n' "$name" "$rc" "$((SECONDS - t0))" | tee -a "$SUMMARY"
  tail -n 5 "$OUT/$name.log" | sed 's/^/    /'
  pack  # after every step, so a run cut short still brings back what it did
  return $rc
}

pack() {
  [ -n "$PACK" ] || return 0
  tar czf "$PACK/suite.tgz" -C "$OUT" . && cp "$SUMMARY" "$PACK/summary.txt"
}

has() { [[ " $STEPS " == *" $1 "* ]]; }

nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/card.txt"
python3 -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)" | tee -a "$OUT/card.txt"

if has build; then
  step build "${LIMIT_BUILD:-400}" python3 setup.py build_ext --inplace
  python3 -c "import surge_ops; print(surge_ops.backends())" > "$OUT/backends.txt" 2>&1
  cat "$OUT/backends.txt"
fi

cuda_tests() {  # cuda_tests NAME PATHS...: one pytest -m cuda step
  local name=$1; shift
  step "$name" "${LIMIT_TEST:-300}" python3 -m pytest -m cuda -v -p no:cacheprovider -rfEs --tb=short --durations=15 --junitxml="$OUT/$name.xml" "$@"
}

if has test; then
  if [ -n "${TEST_SPLIT:-}" ]; then  # one step (and one time limit) per path: a slow file cannot starve the rest
    for path in ${TEST_PATHS:-tests}; do
      name=$(basename "${path%%::*}" .py); cuda_tests "pytest_${name//[^A-Za-z0-9_]/_}" "$path"
    done
  else
    cuda_tests pytest_cuda ${TEST_PATHS:-tests}
  fi
fi

if has probe; then  # not in the default steps: one process per Triton block-tail tile (PROBE_ARGS: see its --help)
  step probe_tail "${LIMIT_PROBE:-400}" python3 tests/surge_ops/probe_tail_tiles.py --out "$OUT/probe_tail.md" ${PROBE_ARGS:-}
fi

if has ablate; then  # not in the default steps: resumable, each call trains what fits in ABLATE_MINUTES
  ABLATE_OUT=${ABLATE_OUT:-ablation_out}  # relative: the report records the command as typed
  step ablate "${LIMIT_ABLATE:-590}" python3 -m surge.train ablate --out "$ABLATE_OUT" --time-limit "${ABLATE_MINUTES:-8.5}" ${ABLATE_ARGS:-}
  grep -a "report:" "$OUT/ablate.log" | tail -n 1 | tee -a "$SUMMARY"
  # results, curves and logs, not checkpoints: what a fresh machine needs (carried back) to skip finished runs
  tar czf "$OUT/ablation.tgz" --exclude=checkpoints --exclude=tensorboard -C "$ABLATE_OUT" . && pack
fi

if has sanitize && [ -f tests/surge_ops/sanitize_na2d.py ]; then
  step memcheck "${LIMIT_SANITIZE:-120}" compute-sanitizer --tool memcheck --error-exitcode 9 python3 tests/surge_ops/sanitize_na2d.py
  step racecheck "${LIMIT_SANITIZE:-120}" compute-sanitizer --tool racecheck --error-exitcode 9 python3 tests/surge_ops/sanitize_na2d.py
fi

if has bench; then
  # BENCHES entries: NAME runs benchmarks/bench_NAME.py into $OUT with $BENCH_ARGS_NAME; NAME@LABEL runs
  # it again with $BENCH_ARGS_LABEL into $OUT/LABEL (e.g. BENCHES="na2d na2d@flex" with
  # BENCH_ARGS_FLEX="--impls cuda flex --no-fused"), so one suite can run a script several ways.
  for bench in ${BENCHES:-dispatch na2d block_tail nad_block pgm decoder}; do
    name=${bench%@*}; label=${bench#*@}
    script=benchmarks/bench_$name.py
    args_var="BENCH_ARGS_${label^^}"  # e.g. BENCH_ARGS_NA2D="--stages 32 512"
    limit_var="LIMIT_BENCH_${label^^}"
    out=$OUT; [ "$label" != "$name" ] && out=$OUT/$label && mkdir -p "$out"
    [ -f "$script" ] && step "bench_$label" "${!limit_var:-${LIMIT_BENCH:-300}}" python3 "$script" --out "$out" ${!args_var:-${BENCH_ARGS:-}}
  done
fi

echo "=== summary"
cat "$SUMMARY"
for md in "$OUT"/*.md; do [ -f "$md" ] && { echo "--- $(basename "$md")"; head -n 40 "$md"; }; done
pack
