#!/usr/bin/env bash
# The prepared GPU check: about 7 minutes on one H100/H200 through the device tool; never in CI.
# Not yet run on a GPU.
#
# Prepare once, here, in the repository root: the device machine has PyTorch (with Triton),
# Lightning and pytest but not Hydra or mlxtend, and reaches no registry.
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
  python3 -c "import torch, triton, lightning; print('torch', torch.__version__, '| triton', triton.__version__, \
'| lightning', lightning.__version__)"
  echo "== 1. correctness on the GPU against the CPU reference: the Triton step bit for bit (float32 and float64,"
  echo "   walls, NaNs), its noise = the CPU philox stream, kT and wall density, exact resume, fused forces = autograd;"
  echo "   CUDA graphs of the torch path bit for bit against eager steps; observables on CUDA"
  timeout 200 python3 -m pytest -q -p no:cacheprovider -rs -k "not interpreter" tests/test_triton_step.py
  timeout 100 python3 -m pytest -q -p no:cacheprovider -rs -k cuda tests/test_cuda_graph.py tests/test_observables.py
  echo "== 2. steps/s at M=2000 N=10 L=10 for 16, 160, 600 replicas, and N=40, 100, 1000 (16 replicas):"
  echo "   backend triton (fused) and torch (graphed, TF32); the Fig. 3 projection from the measured rate"
  timeout 220 python3 benchmarks/gpu_scaling.py --steps 300 --backends triton torch --tf32 --cuda-graph \
      --graph-steps 50 --out "$OUT/gpu_scaling.json"
} 2>&1 | tee "$OUT/gpu_check.log"
