#!/usr/bin/env bash
# The GPU check, for anyone with an NVIDIA GPU: the Triton kernels compiled, checked against the
# CPU's numbers and timed kernel by kernel and step by step against the model
# (benchmarks/step_traffic.py). From the repository root, after `pip install -e ".[test]"` with
# a CUDA build of torch (which brings Triton):
#
#   bash benchmarks/gpu_check.sh                 # on the GPU
#   bash benchmarks/gpu_check.sh --cpu-dry-run   # the same flow on CPU at tiny sizes (Triton's interpreter)
#
# GPU_CHECK_SECONDS (default 470) bounds the whole run and each section has a cap of its own;
# PYTHON (default python3) is the interpreter. No C++ compiler is needed: the CPU's numbers come
# from benchmarks/gpu_reference.pt (made by benchmarks/make_gpu_reference.py). A missing package
# or a failed section is reported, and the next section runs.
#
# Output (OUT, default gpu_check_out/): gpu_check.log (all that is printed), sections.jsonl (how
# each section ended), compile.json, kernel_timings.json, gpu_scaling.json, train_path.json; the
# JSON files are rewritten after every row, so a run cut short keeps what it measured.
set -uo pipefail

DRY=0
if [ "${1:-}" = "--cpu-dry-run" ]; then
  DRY=1
elif [ $# -gt 0 ]; then
  echo "usage: bash benchmarks/gpu_check.sh [--cpu-dry-run]" >&2
  exit 2
fi
PYTHON=${PYTHON:-python3}
OUT=${OUT:-gpu_check_out}
TOTAL=${GPU_CHECK_SECONDS:-470}
DEADLINE=$((SECONDS + TOTAL))
mkdir -p "$OUT"
: > "$OUT/sections.jsonl"
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [ "$DRY" = 1 ]; then
  export TRITON_INTERPRET=1 CUDA_VISIBLE_DEVICES=""
  DRY_FLAG=(--cpu-dry-run)
else
  DRY_FLAG=()
fi

# section NAME CAP COMMAND...: run COMMAND for at most CAP seconds and what is left of the run.
section() {
  local name=$1 cap=$2 left status rc start
  shift 2
  left=$((DEADLINE - SECONDS))
  if [ "$left" -lt 10 ]; then
    echo "== $name: skipped, the run's $TOTAL s are spent"
    printf '{"section": "%s", "status": "skipped: no time left", "seconds": 0}\n' "$name" >> "$OUT/sections.jsonl"
    return
  fi
  [ "$cap" -gt "$left" ] && cap=$left
  echo "== $name (at most $cap s)"
  start=$SECONDS
  # timeout's signal must reach the Python process itself (a run's SIGTERM handler outlives a
  # parent shell): commands run directly, the functions below in a child bash that execs at the end.
  if declare -F "$1" > /dev/null; then
    timeout --kill-after=5 "$cap" bash -c '"$@"' "$name" "$@"
  else
    timeout --kill-after=5 "$cap" "$@"
  fi
  rc=$?
  case $rc in
    0) status=ok ;;
    124 | 137) status="cut at $cap s" ;;
    *) status="failed (exit $rc)" ;;
  esac
  echo "== $name: $status after $((SECONDS - start)) s"
  printf '{"section": "%s", "status": "%s", "seconds": %d}\n' "$name" "$status" $((SECONDS - start)) \
    >> "$OUT/sections.jsonl"
}

versions() {
  command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm \
    --format=csv || echo "nvidia-smi: not found"
  exec "$PYTHON" - <<'EOF'
import importlib, platform
print("python", platform.python_version(), platform.machine())
for name in ("torch", "triton", "lightning", "pytest", "hydra", "omegaconf", "mlxtend", "numpy"):
    try:
        print(f"{name:10s} {getattr(importlib.import_module(name), '__version__', '?')}")
    except Exception as error:  # a missing package is reported, not fatal
        print(f"{name:10s} MISSING ({type(error).__name__}: {error})")
import torch
if torch.cuda.is_available():
    p = torch.cuda.get_device_properties(0)
    print(f"GPU: {p.name}, {p.total_memory / 2**30:.1f} GiB, sm_{p.major}{p.minor}, {p.multi_processor_count} SMs, "
          f"CUDA {torch.version.cuda}")
else:
    print("GPU: none visible to torch")
EOF
}

compile_report() {
  local archs=() local_arch arch
  local_arch=$("$PYTHON" -c "import torch; c = torch.cuda.get_device_capability() if torch.cuda.is_available() \
else None; print('' if c is None else c[0] * 10 + c[1])" 2> /dev/null)
  [ -n "$local_arch" ] && archs=("$local_arch")  # the local GPU's first: the section may be cut
  for arch in 90 80; do [ "$arch" = "$local_arch" ] || archs+=("$arch"); done
  # The compiler, not the interpreter: it runs on CPU for any target.
  exec env -u TRITON_INTERPRET "$PYTHON" -m tdlm_lightning.kernels.triton_compile --arch "${archs[@]}" \
    --json "$OUT/compile.json"
}

correctness() {
  local pytest=("$PYTHON" -m pytest -v --tb=short -p no:cacheprovider -rs -o addopts=)
  # One line per test (-v), so that a section cut short still shows what passed.
  if [ "${TRITON_INTERPRET:-0}" = 1 ]; then
    # A dry run: the reference file through its own rerun in the interpreter, the graph tests as on
    # a CPU (the step tests run in the suite).
    exec env -u TRITON_INTERPRET "${pytest[@]}" tests/test_gpu_reference.py tests/test_cuda_graph.py
  fi
  # On a GPU the tests run the compiled kernels; their reruns in the interpreter are left out.
  exec "${pytest[@]}" -k "not interpreter" tests/test_gpu_reference.py tests/test_triton_step.py \
    tests/test_triton_first_layer.py tests/test_cuda_graph.py
}

export PYTHON OUT
export -f versions compile_report correctness
{
  echo "GPU check: $(date -u +%FT%TZ), at most $TOTAL s$([ "$DRY" = 1 ] && echo ', CPU dry run')"
  section "versions" 30 versions
  section "compile report (registers, spills, shared memory, compile time)" 90 compile_report
  section "correctness (reference file, step, noise, first layer, forces, kT and walls, CUDA graphs)" 125 \
    correctness
  if [ "$DRY" = 1 ]; then
    section "kernel timings" 60 "$PYTHON" benchmarks/kernel_timings.py "${DRY_FLAG[@]}" --replicas 2 --steps 1 \
      --out "$OUT/kernel_timings.json"
    section "steps/s, eager and graphed, both backends" 120 "$PYTHON" benchmarks/gpu_scaling.py "${DRY_FLAG[@]}" \
      --steps 2 --cuda-graph --out "$OUT/gpu_scaling.json"
    section "train.py path" 45 "$PYTHON" benchmarks/gpu_scaling.py "${DRY_FLAG[@]}" --train-path --replicas 2 \
      --steps 2 --backends torch --out "$OUT/train_path.json"
  else
    section "kernel timings at 160 replicas (4 vs 8 warps)" 60 "$PYTHON" benchmarks/kernel_timings.py \
      --replicas 160 --steps 50 --out "$OUT/kernel_timings.json"
    section "steps/s at 16, 40, 80, 160, 600 replicas, eager and graphed, both backends" 120 \
      "$PYTHON" benchmarks/gpu_scaling.py --steps 300 --cuda-graph --out "$OUT/gpu_scaling.json"
    section "train.py path at 160 replicas" 45 "$PYTHON" benchmarks/gpu_scaling.py --train-path --replicas 160 \
      --steps 300 --cuda-graph --backends triton --out "$OUT/train_path.json"
  fi
  echo "GPU check done in $SECONDS s; sections:"
  cat "$OUT/sections.jsonl"
} 2>&1 | tee "$OUT/gpu_check.log"
