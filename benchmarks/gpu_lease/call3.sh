# Call 3: Warp and Newton installed; CUDA tests, Warp/Newton and batched benchmarks, then the
# full-fidelity runs started detached (collect.sh gathers them).
. benchmarks/gpu_lease/common.sh
cp .warpwhl/2/* /tmp/w/
cat /tmp/w/part.* > "/tmp/w/$(cat .warpwhl/NAME)" && rm /tmp/w/part.*
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/w/*.whl \
    .whl2/*.whl 2>&1 | grep -v -i warning | tail -3
python3 -c "import warp, newton; warp.init(); print('warp', warp.__version__, 'newton', newton.__version__)"
log cuda tests: warp simulator, pipeline pairs, simulator conformance
timeout 200 python3 -m pytest -q -p no:cacheprovider tests/test_warp_sim.py tests/test_newton_sim.py \
    tests/test_simulator_agreement.py -k cuda 2>&1 | tail -12
timeout 200 python3 -m pytest -q -p no:cacheprovider tests/test_cuda.py 2>&1 | tail -12
CABLEGRAD_TEST_DEVICE=cuda:0 timeout 150 python3 -m pytest -q -p no:cacheprovider \
    tests/conformance/test_simulators.py 2>&1 | tail -12
log warp vs newton
timeout 150 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_simulators.py --benchmark-only \
    -k "cuda and (warp or newton)" --benchmark-json="$OUT/gpu-sim.json" 2>&1 | tail -12
log batched warp and the batched full-Reach iteration
timeout 200 python3 -m pytest -q -p no:cacheprovider benchmarks/bench_warp_sim.py \
    benchmarks/bench_batched_iteration.py -k "cuda" --benchmark-only \
    --benchmark-json="$OUT/gpu-batched.json" 2>&1 | tail -20
log starting the full-fidelity runs
bash benchmarks/gpu_lease/runs.sh
sleep 5; tail -n 3 /tmp/runs/*.log
log done
