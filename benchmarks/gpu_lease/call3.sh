# Call 3: Warp and Newton installed; the full-fidelity runs started detached (collect.sh gathers
# them), then the simulator conformance kit on CUDA beside them.
. benchmarks/gpu_lease/common.sh
cp .warpwhl/2/* /tmp/w/
cat /tmp/w/part.* > "/tmp/w/$(cat .warpwhl/NAME)" && rm /tmp/w/part.*
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/w/*.whl \
    .whl2/*.whl 2>&1 | grep -v -i warning | tail -3
python3 -c "import warp, newton; warp.init(); print('warp', warp.__version__, 'newton', newton.__version__)"
log starting the full-fidelity runs
bash benchmarks/gpu_lease/runs.sh
log simulator conformance kit on cuda
CABLEGRAD_TEST_DEVICE=cuda:0 timeout 120 python3 -m pytest -q -p no:cacheprovider \
    tests/conformance/test_simulators.py 2>&1 | tail -8
tail -n 2 /tmp/runs/*.log
log done
