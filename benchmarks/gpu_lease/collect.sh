# Wait up to $1 seconds for the runs, then pack every finished run folder (ParaView series left
# out) into $OUT/runs-N.tar.gz, at most 15 MB each.
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1
deadline=$(( $(date +%s) + ${1:-500} ))
while [ "$(date +%s)" -lt "$deadline" ] && pgrep -f "cablegrad run" > /dev/null; do sleep 10; done
for d in /tmp/runs/*/; do echo "$d: $(wc -l < $d/log.jsonl 2>/dev/null) iterations logged"; done
for f in /tmp/runs/*.log; do echo "--- $f"; tail -c 600 "$f"; echo; done
nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv
cd /tmp/runs || exit 0
for d in */; do d=${d%/}; echo "--- $d"; head -c 2500 "$d/summary.json" 2>/dev/null; echo; done
tar czf "$OUT/runs-summaries.tar.gz" --exclude='trajectory' --exclude='*.gif' --exclude='snapshots' */ *.log
tar czf /tmp/pictures.tar.gz --exclude='trajectory' */
split -b 15M -d /tmp/pictures.tar.gz "$OUT/runs-pictures.tar.gz.part"
cp /tmp/out/*.json "$OUT/" 2>/dev/null; tail -n 25 /tmp/out/peak.log 2>/dev/null
ls -la "$OUT"
