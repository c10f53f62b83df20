# Call 1: Warp part 0 stashed; the rasterizers timed and tested on CUDA.
. benchmarks/gpu_lease/common.sh
cp .warpwhl/0/* /tmp/w/
log gpu; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import cablegrad, torch, jax; print('torch', torch.__version__, 'jax', jax.__version__, jax.devices())"
log raster benchmarks
timeout 240 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_torch_raster.py \
    benchmarks/bench_jax_raster.py -k "cuda and 256 and not scaling" --benchmark-only \
    --benchmark-json="$OUT/gpu-raster.json" 2>&1 | tail -30
log raster tests on cuda
timeout 150 python3 -m pytest -q -p no:cacheprovider tests/test_torch_raster.py \
    tests/test_jax_raster.py tests/test_renderer_agreement.py -k cuda 2>&1 | tail -15
log renderer conformance on cuda
CABLEGRAD_TEST_DEVICE=cuda:0 timeout 120 python3 -m pytest -q -p no:cacheprovider \
    tests/conformance/test_renderers.py 2>&1 | tail -15
log done
