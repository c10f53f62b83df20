# One call (carry .whl): on a GPU, the smooth renderers copy no image to the host (JAX transfer
# guard, torch .cpu()/.numpy() refused), and the 256 px rasterizer rows, hard and smooth.
. benchmarks/gpu_lease/common.sh
log gpu; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import cablegrad, torch, jax; print('torch', torch.__version__, 'jax', jax.__version__, jax.devices())"
log host-copy tests
timeout 150 python3 -m pytest -q -p no:cacheprovider tests/test_jax_coverage.py tests/test_smooth_coverage.py -k "host or copies_nothing" -v 2>&1 | grep -E "PASS|FAIL|ERROR|passed|failed|Error" | tail -12
log raster benchmarks cuda 256
timeout 200 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_torch_raster.py benchmarks/bench_jax_raster.py -k "cuda and 256 and not scaling" --benchmark-only --benchmark-json="$OUT/gpu-raster-2026-12-22b.json" --benchmark-columns=median,mean,min,rounds 2>&1 | tail -22
log raster cuda tests
timeout 120 python3 -m pytest -q -p no:cacheprovider tests/test_torch_raster.py tests/test_jax_raster.py tests/test_renderer_agreement.py tests/test_jax_coverage.py -k "cuda or gpu or records" 2>&1 | tail -4
log done
