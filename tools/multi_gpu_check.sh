#!/usr/bin/env bash
# The multi-GPU checks (docs/contributing.md §4) on a machine with 2 or more GPUs and no package
# index (torch with CUDA, nvcc, ninja, pytest already there): builds livip3d for sm_90, runs every
# op on a non-current GPU (tests/test_multi_device.py), then DDP training of the tiny model with
# torchrun over NCCL on 2 GPUs and the same on 1 GPU (the scaling baseline), and last the CPU gloo
# DDP test. Logs, JSON, the loss curves (CSV) and a Markdown table for benchmarks/RESULTS.md go to $OUT (default ./multi-gpu-out);
# summary.txt holds one line per check: CHECK <name>: PASS|FAIL|SKIP (...).
#
#   tools/multi_gpu_check.sh                 everything (300 DDP steps; about 5-8 min on 2 H100s)
#   tools/multi_gpu_check.sh --steps 50      fewer DDP steps (also: MULTI_GPU_STEPS=50)
#   tools/multi_gpu_check.sh --smoke         a tiny run (4 steps, 1-frame clips) to check the script
#   tools/multi_gpu_check.sh --no-build      use the extension already built in place
#   env: OUT, MULTI_GPU_STEPS, DDP_TIMEOUT / TEST_TIMEOUT (s per torchrun / pytest, default 240), DDP_THREADS (CPU threads
#   per process, default 4), TORCH_CUDA_ARCH_LIST (default 9.0), MAX_JOBS (default nproc)
#
# Without 2 GPUs the GPU parts are skipped with a message (SKIP lines); the DDP entry point then
# runs on the CPU over gloo with torchrun (2 processes and 1), so the script itself can be
# smoke-tested anywhere. NVLink multicast stays off (NCCL_NVLS_ENABLE=0 and friends, as the GPU
# machines' notes require). Exit status: non-zero when a step failed.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-$PWD/multi-gpu-out}
mkdir -p "$out"
steps=${MULTI_GPU_STEPS:-300} frames=3 clips=4 build=1 smoke=0
while [ $# -gt 0 ]; do
  case $1 in
    --steps) steps=$2; shift ;;
    --smoke) smoke=1 ;;
    --no-build) build=0 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
  shift
done
[ "$smoke" = 1 ] && { steps=${MULTI_GPU_STEPS:-4}; frames=1; clips=2; }
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
export NCCL_DEBUG=${NCCL_DEBUG:-WARN}
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
export MAX_JOBS=${MAX_JOBS:-$(nproc)}
summary=$out/summary.txt
: > "$summary"
status=0
step() { echo "== $(date -u +%H:%M:%S) $*"; }
record() {  # record PASS|FAIL|SKIP name detail
  echo "CHECK $2: $1 ($3)" | tee -a "$summary"
  [ "$1" = FAIL ] && status=1
  return 0
}

gpus=$(python -c 'import torch; print(torch.cuda.device_count() if torch.cuda.is_available() else 0)' 2>/dev/null || echo 0)
{
  date -u; echo "gpus visible to torch: $gpus"; echo "NCCL_NVLS_ENABLE=$NCCL_NVLS_ENABLE"
  nvidia-smi 2>&1 || echo "no nvidia-smi"
  nvidia-smi topo -m 2>&1 || true
  nvcc --version 2>&1 | tail -1
  python -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda,
  "nccl", torch.cuda.nccl.version() if torch.cuda.is_available() else None)'
} > "$out/env.txt" 2>&1
multi=0
if [ "$gpus" -ge 2 ]; then
  multi=1
  step "$gpus GPUs: the GPU parts run"
else
  step "only $gpus GPU(s) visible: the GPU parts are SKIPPED; the DDP entry point runs on the CPU (gloo) as a smoke test"
fi

# ------------------------------------------------------------------------------------ build
if [ "$multi" = 1 ] && [ "$build" = 1 ]; then
  export FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
  step "build (sm ${TORCH_CUDA_ARCH_LIST}, ${MAX_JOBS} jobs)"
  start=$SECONDS
  if ! python setup.py build_ext --inplace -j "$MAX_JOBS" > "$out/build.log" 2>&1; then
    tail -40 "$out/build.log"; record FAIL build "see build.log"; exit 1
  fi
  record PASS build "sm ${TORCH_CUDA_ARCH_LIST} in $((SECONDS - start)) s"
elif ! python -c 'import livip3d; livip3d._extension.assert_has_ops()' > /dev/null 2>&1; then
  step "build (CPU only: $([ "$multi" = 1 ] && echo "--no-build but nothing built" || echo "no GPUs"))"
  if ! python setup.py build_ext --inplace -j "$MAX_JOBS" > "$out/build.log" 2>&1; then
    tail -40 "$out/build.log"; record FAIL build "see build.log"; exit 1
  fi
  record PASS build "CPU only"
else
  record SKIP build "$([ "$multi" = 1 ] && echo "--no-build: the extension in place" || echo "no GPUs: the extension already built in place")"
fi
if [ "$multi" = 1 ] && ! python -c 'import livip3d; assert livip3d.ops.cuda_available(), "CUDA kernels missing"'; then
  record FAIL cuda_kernels "livip3d has no CUDA kernels"; exit 1
fi

# ------------------------------------------------------------------------------------ tests
pytest_check() {  # pytest_check name file...: runs pytest, records PASS/FAIL/SKIP from its result line
  local name=$1; shift
  timeout "${TEST_TIMEOUT:-240}" python -m pytest -m "" "$@" -q -rs -p no:cacheprovider --junitxml="$out/$name.xml" \
    > "$out/$name.log" 2>&1
  local rc=$? line
  line=$(grep -E '^(=+ )?[0-9]+ (passed|failed|skipped|error)|no tests ran' "$out/$name.log" | tail -1 | sed 's/=//g; s/^ *//; s/ *$//')
  tail -15 "$out/$name.log"
  if [ "$rc" = 0 ] && echo "$line" | grep -q passed; then record PASS "$name" "$line"
  elif [ "$rc" = 0 ] || [ "$rc" = 5 ]; then
    if [ "${MUST_RUN:-0}" = 1 ]; then record FAIL "$name" "nothing passed: ${line:-nothing ran}"
    else record SKIP "$name" "${line:-nothing ran}: ${SKIP_WHY:-}"; fi
  else record FAIL "$name" "pytest exit $rc: $line"
  fi
}

step "tests/test_multi_device.py (every op with its tensors on the GPU that is not current)"
MUST_RUN=$multi SKIP_WHY="needs 2 GPUs, $gpus visible" pytest_check multi_device tests/test_multi_device.py

# ------------------------------------------------------------------------------------ DDP training
ddp_run() {  # ddp_run nprocs tag extra-args...: torchrun of the training entry point, report in $out/<tag>.json
  local n=$1 tag=$2; shift 2
  step "torchrun --nproc_per_node=$n: $tag, $steps steps"
  # The same CPU threads per process in both runs (torchrun sets 1 only for several processes).
  OMP_NUM_THREADS=${DDP_THREADS:-4} timeout "${DDP_TIMEOUT:-240}" python -m torch.distributed.run --standalone --nproc_per_node="$n" \
    -m livip3d.training.distributed --steps "$steps" --frames "$frames" --clips-per-rank "$clips" \
    --json "$out/$tag.json" --tag "$tag" "$@" > "$out/$tag.log" 2>&1
  local rc=$?
  grep -E '^(CHECK|INFO) ' "$out/$tag.log" | tee -a "$summary"
  if [ "$rc" = 0 ]; then record PASS "$tag run" "exit 0, log $tag.log"
  else
    tail -25 "$out/$tag.log"
    record FAIL "$tag run" "exit $rc$([ "$rc" = 124 ] && echo ': timed out'), see $tag.log"
  fi
  grep -q '^CHECK .*: FAIL' "$out/$tag.log" && status=1
  return 0
}

if [ "$multi" = 1 ]; then
  ddp_run 2 ddp-nccl-2gpu --device cuda
  ddp_run 1 ddp-nccl-1gpu --device cuda
  two=ddp-nccl-2gpu one=ddp-nccl-1gpu kind="GPU, NCCL"
else
  record SKIP ddp-nccl "no GPUs ($gpus visible): torchrun over NCCL on 2 GPUs and the 1-GPU baseline not run"
  ddp_run 2 ddp-gloo-cpu-2proc --device cpu --threads 1
  ddp_run 1 ddp-gloo-cpu-1proc --device cpu --threads 1
  two=ddp-gloo-cpu-2proc one=ddp-gloo-cpu-1proc kind="CPU smoke test, gloo: not a GPU result"
fi

# ------------------------------------------------------------------------------------ scaling, curves
step "loss curves, scaling"
python - "$out" "$two" "$one" "$kind" <<'EOF' 2>&1 | tee -a "$summary"
import json, os, sys
out, two, one, kind = sys.argv[1:]
runs = {}
for tag in (two, one):
    path = os.path.join(out, tag + ".json")
    if not os.path.exists(path):
        print(f"CHECK scaling: FAIL (no {tag}.json)")
        sys.exit(0)
    runs[tag] = r = json.load(open(path))
    with open(os.path.join(out, tag + "-curve.csv"), "w") as f:
        ranks = len(r["loss_per_rank"])
        f.write("step,loss_mean," + ",".join(f"loss_rank{i}" for i in range(ranks)) + ",step_time_ms\n")
        for s in range(r["steps"]):
            f.write(f"{s},{r['loss_mean'][s]:.6f}," + ",".join(f"{r['loss_per_rank'][i][s]:.6f}" for i in range(ranks))
                    + f",{1e3 * r['step_time_s'][s]:.3f}\n")
t2, t1 = runs[two]["step_time_median_s"], runs[one]["step_time_median_s"]
w2 = runs[two]["world_size"]
eff = t1 / t2  # weak scaling: each rank runs one clip a step in both runs
print(f"INFO scaling ({kind}): median step {1e3 * t1:.2f} ms on 1, {1e3 * t2:.2f} ms on {w2}; "
      f"efficiency t1/t{w2} = {eff:.3f}; throughput {w2 * eff:.2f}x of one")
r2, r1 = runs[two], runs[one]
md = [f"### DDP training of the tiny model, {kind}", "",
      f"{r2['device_name']}, torch {r2['torch']}, backend {r2['backend']}, {r2['steps']} steps, "
      f"{r2['clips_per_rank']} synthetic clips of {r2['frames']} frames per rank (one clip a step per rank), "
      f"AdamW lr {r2['lr']}; step time = median after {r2['warmup_steps']} warm-up steps, slowest rank; "
      "NCCL_NVLS_ENABLE=0.", "",
      "| processes | median step (ms) | mean step (ms) | clips/s | loss first 10% -> last 10% | params identical |",
      "| --- | --- | --- | --- | --- | --- |"]
for r in (r1, r2):
    md.append(f"| {r['world_size']} | {1e3 * r['step_time_median_s']:.2f} | {1e3 * r['step_time_mean_s']:.2f} | "
              f"{r['world_size'] / r['step_time_median_s']:.1f} | {r['loss_first_window']:.3f} -> "
              f"{r['loss_last_window']:.3f} | {'yes' if r['params']['identical'] else 'NO'} |")
md += ["", f"Scaling efficiency (weak, t1 / t{w2}): {eff:.3f}; throughput {w2 * eff:.2f}x one process.", ""]
open(os.path.join(out, "results_snippet.md"), "w").write("\n".join(md))
EOF

# Last: it needs no GPU and was seen passing on the CPU machines.
step "tests/test_ddp_gloo.py (DDP on the CPU over gloo, 2 processes)"
pytest_check ddp_gloo tests/test_ddp_gloo.py

step "done (status $status); summary in $summary"
echo "----- summary"; cat "$summary"
exit $status
