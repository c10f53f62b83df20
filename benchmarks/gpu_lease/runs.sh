# The full-fidelity runs, each detached from the call (setsid) so later calls only collect them.
# Iterations: the scene's own count where the lease's time allows it (avoid 40, cylinder 30,
# egg 30), fewer for the 8-start batch and the 40-iteration gd variants.
mkdir -p /tmp/runs
start() {  # start NAME ARGS...: `cablegrad run ARGS` into /tmp/runs/NAME, log /tmp/runs/NAME.log
    local name=$1; shift
    setsid nohup python3 -m cablegrad run "$@" --device cuda:0 --no-progress \
        --out "/tmp/runs/$name" > "/tmp/runs/$name.log" 2>&1 < /dev/null &
}
start avoid avoid
start cylinder cylinder
start cylinder-starts8 cylinder --starts 8 --iterations 16
start reach-gd reach --variant gd --iterations 30
start avoid-gd avoid --variant gd --iterations 30
start cylinder-gd cylinder --variant gd
start egg-gd egg --variant gd
