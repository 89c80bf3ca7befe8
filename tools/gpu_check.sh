#!/usr/bin/env bash
# On a GPU machine without a package index (torch with CUDA, nvcc, ninja, pytest already there):
# builds livip3d with its CUDA kernels, runs the whole test suite (CUDA tests included) and the
# benchmarks, and writes logs and JSON to $OUT (default ./gpu-out). A few minutes on an H100.
#
#   tools/gpu_check.sh              build, tests, benchmarks (eager, then the differentiable ops as
#                                   CUDA-graph replays: their GPU time without the host's overhead)
#   tools/gpu_check.sh --sanitize   also the CUDA tests under compute-sanitizer (memcheck, racecheck):
#                                   every kernel on small shapes (SANITIZE_K, a pytest -k pattern,
#                                   picks them; SANITIZE_TIMEOUT caps each tool, default 400 s)
#   tools/gpu_check.sh --no-bench   skip the benchmarks
#   tools/gpu_check.sh --quick      only the CUDA tests, and the quick benchmarks
#   tools/gpu_check.sh --tests PAT  only the tests matching the pytest -k pattern PAT
#   tools/gpu_check.sh --model      also the paper model's per-frame latency (benchmarks --ops model)
#
# With the benchmarks, tools/profile_ops.py writes the per-kernel GPU times to profile.txt.
#
# Peers for the benchmarks (spconv) are used when .peers/activate.sh exists (the peer wheels come
# from it: see docs/contributing.md §4). PEER_WHEELS=DIR installs the wheels in DIR (mmengine,
# mmdet3d --no-deps and their pure-Python requirements) into a temporary folder on PYTHONPATH first, for the
# tests held against upstream OpenMMLab code on a machine without a package index.
# Exit status: non-zero when the build or a test step failed.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-$PWD/gpu-out}
mkdir -p "$out"
sanitize=0 bench=1 model=0 tests=() bench_args=(--full)  # --full: every shape (the default run is the short one)
while [ $# -gt 0 ]; do
  case $1 in
    --sanitize) sanitize=1 ;;
    --no-bench) bench=0 ;;
    --quick) tests=(-k cuda); bench_args=(--quick) ;;
    --tests) shift; tests=(-k "$1") ;;
    --model) model=1 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
  shift
done
export FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0} MAX_JOBS=${MAX_JOBS:-$(nproc)}
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
if [ -n "${PEER_WHEELS:-}" ]; then
  site=$(mktemp -d)  # not under $OUT, which PACK archives
  python -m pip install --no-index --no-deps --target "$site" "$PEER_WHEELS"/*.whl > "$out/peer-wheels.log" 2>&1 \
    || echo "PEER_WHEELS: install failed (see peer-wheels.log)"
  export PYTHONPATH=$PYTHONPATH:$site
fi
status=0
# With PACK=FILE.tgz, $OUT is packed into FILE at every step, so that a run stopped at its time limit
# still returns what the finished steps wrote (the device tool returns at most 8 files).
step() {
  echo "== $(date -u +%H:%M:%S) $*"
  if [ -n "${PACK:-}" ]; then tar czf "$PACK" -C "$out" .; fi
}

{
  date -u; nvidia-smi; nvcc --version | tail -1
  python -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda, torch.cuda.get_device_name())'
} > "$out/env.txt" 2>&1

step "build (sm ${TORCH_CUDA_ARCH_LIST}, ${MAX_JOBS} jobs)"
start=$SECONDS
if ! python setup.py build_ext --inplace -j "$MAX_JOBS" > "$out/build.log" 2>&1; then
  tail -40 "$out/build.log"; echo "BUILD FAILED"; exit 1
fi
echo "built in $((SECONDS - start)) s"
python -c 'import livip3d; assert livip3d.ops.cuda_available(), "CUDA kernels missing"; print("cuda kernels: ok")' || exit 1

step "tests"
python -m pytest tests -q -rs -p no:cacheprovider -m "" --continue-on-collection-errors "${tests[@]}" --junitxml="$out/tests.xml" 2>&1 | tee "$out/tests.log" | tail -25
[ "${PIPESTATUS[0]}" = 0 ] || status=1

if [ "$bench" = 1 ]; then
  step "benchmarks"
  [ -f .peers/activate.sh ] && source .peers/activate.sh
  python -m benchmarks "${bench_args[@]}" --json "$out/bench.json" 2>&1 | tee "$out/bench.log"
  [ "${PIPESTATUS[0]}" = 0 ] || status=1
  step "benchmarks of the differentiable ops as CUDA-graph replays (GPU time without host overhead)"
  python -m benchmarks "${bench_args[@]}" --ops multi_camera,bev --cuda-graphs --json "$out/bench-graphs.json" \
    2>&1 | tee "$out/bench-graphs.log" | grep -v '^\['
  [ "${PIPESTATUS[0]}" = 0 ] || status=1
  step "per-kernel GPU time (torch.profiler)"
  python tools/profile_ops.py > "$out/profile.txt" 2>&1 || status=1
  grep '^##' "$out/profile.txt"
  # Nsight Compute, where the machine allows it: one launch of each fused kernel, its limiters and
  # warp stall reasons (not an error when the counters are off limits).
  if command -v ncu > /dev/null; then
    step "Nsight Compute (one launch per fused kernel)"
    timeout 90 ncu --launch-count 24 --kernel-name-base function \
      --kernel-name 'regex:bev_attention|forward_kernel|backward_kernel|encode_pillars|gather_voxels|insert_points|gather_canvas' \
      --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \
      --section MemoryWorkloadAnalysis python tools/profile_ops.py --iters 1 --warmup 0 --ops bev,multi_camera,pillars \
      > "$out/ncu.txt" 2>&1
    echo "ncu exit $? ($(grep -c 'Section: GPU Speed Of Light' "$out/ncu.txt") kernels profiled)"
  fi
fi

if [ "$model" = 1 ]; then
  step "model benchmark (paper model per-frame latency)"
  python -m benchmarks "${bench_args[@]}" --ops model --json "$out/bench-model.json" 2>&1 | tee "$out/bench-model.log" \
    | grep -v '^\['
  [ "${PIPESTATUS[0]}" = 0 ] || status=1
fi

if [ "$sanitize" = 1 ]; then
  # The paper-shaped, sweep, multi-device, model and repeat tests run the same kernels as the small
  # ones, 10-100 times slower under the sanitizer.
  sanitize_k=${SANITIZE_K:-"not paper_shape and not random_sweep and not test_multi_device and not model and not repeatable and not graph"}
  for tool in memcheck racecheck; do
    step "compute-sanitizer $tool"
    timeout "${SANITIZE_TIMEOUT:-400}" compute-sanitizer --tool "$tool" --error-exitcode 99 --target-processes all \
      python -m pytest tests -q -p no:cacheprovider -m "cuda and not slow" -k "$sanitize_k" \
      > "$out/sanitizer-$tool.log" 2>&1
    rc=$?
    tail -5 "$out/sanitizer-$tool.log"
    [ "$rc" = 0 ] || { echo "compute-sanitizer $tool: exit $rc"; status=1; }
  done
fi
step "done (status $status)"
exit $status
