# Call 1: Warp part 0 stashed; the PyTorch simulator timed on CUDA (eager, its per-step and batch
# rows in two pytest runs, so one that runs long loses only its own JSON), and its 40,000-step
# peak-memory case started detached (it takes minutes; collect.sh brings its JSON back).
. benchmarks/gpu_lease/common.sh
cp .warpwhl/0/* /tmp/w/
log gpu; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import cablegrad, torch, jax; print('torch', torch.__version__, 'jax', jax.__version__, jax.devices())"
mkdir -p /tmp/out
setsid nohup timeout 1500 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_torch_sim.py \
    -k "peak_memory and cuda" --benchmark-only --benchmark-json=/tmp/out/gpu-torch-sim-peak.json \
    > /tmp/out/peak.log 2>&1 < /dev/null &
log torch simulator per step on cuda, eager
timeout 200 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_torch_sim.py --durations=0 \
    -k "cuda and eager and 1thread and per_step and not batch" --benchmark-only \
    --benchmark-json="$OUT/gpu-torch-sim-step.json" 2>&1 | tail -25
log torch simulator batches on cuda, eager
timeout 250 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_torch_sim.py --durations=0 \
    -k "cuda and eager and 1thread and batch" --benchmark-only \
    --benchmark-json="$OUT/gpu-torch-sim-batch.json" 2>&1 | tail -25
log done
