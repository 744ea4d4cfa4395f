#!/usr/bin/env bash
# The one-call GPU check on an H100/H200 machine (docs/benchmarks.md, "GPU check").
#   here, once:   make gpu-prep                  (renders the benchmark frame into gpu_cache/)
#   device run:   bash scripts/gpu_check.sh      with carry=["gpu_cache"]  (writes under $OUT, or gpu_out/)
# It builds the CUDA voting kernel, runs the GPU tests, runs the GPU benchmarks (networks, voting,
# training, and the per-frame pipeline with each inference option) and prints a short table last.
# The device image has torch, pytest, hypothesis, numpy, opencv, yaml and tqdm; nothing here needs
# rclpy or pybullet (the pipeline bench leaves out decode/publish without rclpy), so no wheels
# travel. Budget: under 8 minutes; the CUDA-graph variant compiles, so it runs last.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 RGBD_POSE_CACHE="$PWD/gpu_cache"
[ -f gpu_cache/bench_stream_8obj/synth_stats.json ] || echo "WARNING: no gpu_cache (run make gpu-prep here and carry it): pipeline tests and bench will fail"
PY=${PYTHON:-python3}
status=0
step() { echo; echo "== $1 ($(date +%T))"; }

step "GPU"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
$PY -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))"

step "build the voting kernel (nvcc)"
timeout 240 $PY - <<'PY' 2>&1 | tee "$OUT/build.txt" || status=1
import time
from voting_cuda import cuda_backend
t = time.perf_counter()
path = cuda_backend.build(force=True)
print(f"built {path} in {time.perf_counter() - t:.1f} s; available: {cuda_backend.available()}")
PY

step "GPU tests"
timeout 240 $PY -m pytest -q -p no:cacheprovider -rs test/test_voting.py test/test_networks.py \
    test/test_inference_options.py 2>&1 \
    | tee "$OUT/tests.txt" | tail -15 || status=1

step "GPU benchmarks (voting torch vs CUDA, networks, training, per-frame pipeline and its options)"
timeout 300 $PY -m rgbd_pose.cli bench --only voting networks training pipeline --out "$OUT/bench" \
    > "$OUT/bench.txt" 2>&1 || { status=1; tail -20 "$OUT/bench.txt"; }

step "summary"
if [ -f "$OUT/bench/bench.md" ]; then
    grep -E "^Machine|Training throughput" "$OUT/bench/bench.md"
    grep -E "cuda" "$OUT/bench/bench.md" | grep -E "total|cuda_(torch|cuda)|posenet_lite|segnet" | head -40
fi
grep -E "passed|failed|error" "$OUT/tests.txt" | tail -1
exit $status
