# Call 2: Warp part 1 stashed; the PyTorch simulator timed and tested on CUDA.
. benchmarks/gpu_lease/common.sh
cp .warpwhl/1/* /tmp/w/
log torch simulator tests on cuda
timeout 150 python3 -m pytest -q -p no:cacheprovider tests/test_torch_sim.py -k cuda 2>&1 | tail -15
log torch simulator benchmarks on cuda, eager
timeout 180 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_torch_sim.py \
    -k "cuda and not compiled" --benchmark-only --benchmark-json="$OUT/gpu-torch-sim.json" 2>&1 | tail -25
log done
