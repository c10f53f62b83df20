# Call 2: Warp part 1 stashed; the rasterizers timed on CUDA at 256 px and across sizes (the
# scaling rows), and their CUDA tests.
. benchmarks/gpu_lease/common.sh
cp .warpwhl/1/* /tmp/w/
log raster benchmarks
timeout 200 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_torch_raster.py \
    benchmarks/bench_jax_raster.py -k "cuda and not 1024" --benchmark-only \
    --benchmark-json="$OUT/gpu-raster.json" 2>&1 | tail -30
log raster tests on cuda
timeout 100 python3 -m pytest -q -p no:cacheprovider tests/test_torch_raster.py \
    tests/test_jax_raster.py tests/test_renderer_agreement.py -k cuda 2>&1 | tail -8
log done
