#!/usr/bin/env bash
# The prepared GPU check (about 5 minutes on one H100/H200 through the device tool; never in CI).
#
# Prepare once, here, in the repository root: the device machine has PyTorch, Lightning and
# pytest but not Hydra or mlxtend, and reaches no registry.
#   echo /.whl/ >> .git/info/exclude
#   python3 -m pip wheel -q --no-deps -w .whl hydra-core==1.3.8 omegaconf==2.3.1 \
#       antlr4-python3-runtime==4.9.3 mlxtend==0.25.0
# Then one device call:  command "bash benchmarks/gpu_check.sh", carry [".whl"], timeout_s 540.
# Everything printed is also in $OUT/gpu_check.log; the scaling rows in $OUT/gpu_scaling.json.
set -uo pipefail
OUT=${OUT:-gpu_check_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [ -d .whl ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
  export PYTHONPATH="$PYTHONPATH:/tmp/site"
fi
{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python3 -c "import torch, lightning; print('torch', torch.__version__, '| lightning', lightning.__version__)"
  echo "== 1. CUDA tests: graphed blocks against eager steps bit for bit; observables on CUDA"
  timeout 150 python3 -m pytest -q -p no:cacheprovider -rs -k cuda tests/test_cuda_graph.py tests/test_observables.py
  echo "== 2. steps/s at M=2000 N=10 L=10 for 1, 16, 160, 600 replicas and N=1000: eager and graphed, TF32"
  timeout 240 python3 benchmarks/gpu_scaling.py --steps 1000 --graph-steps 100 --tf32 --cuda-graph \
      --out "$OUT/gpu_scaling.json"
  echo "== 3. the benchmark on the GPU (float32 products): (a) naive, (b) and (c) with graphs"
  timeout 120 python3 benchmarks/bench.py --device cuda --cuda-graph-steps 100 --steps 3000 --naive-steps 5
} 2>&1 | tee "$OUT/gpu_check.log"
