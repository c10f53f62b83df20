# The full-fidelity runs, each detached from the call (setsid) so later calls only collect them.
mkdir -p /tmp/runs
start() {  # start NAME ARGS...: `cablegrad run ARGS` into /tmp/runs/NAME, log /tmp/runs/NAME.log
    local name=$1; shift
    setsid nohup python3 -m cablegrad run "$@" --device cuda:0 --no-progress \
        --out "/tmp/runs/$name" > "/tmp/runs/$name.log" 2>&1 < /dev/null &
}
start avoid avoid --iterations 25
start cylinder cylinder --iterations 20
start cylinder-starts8 cylinder --starts 8 --iterations 10
start reach-gd reach --variant gd --iterations 15
start avoid-gd avoid --variant gd --iterations 15
start cylinder-gd cylinder --variant gd --iterations 15
start egg-gd egg --variant gd --iterations 15
