#!/bin/bash
# Issue 16's full-speed figure: `hqm publish --synthetic 2000 --duration 60` (120,000 obs) at
# full speed into `hqm twin` + `hqm record` on a private loopback port, direct (peers) or
# through `hqm router` (everyone a client). Prints what each verb delivered/answered/recorded.
#   benchmarks/flow_2000.sh direct|router [OUTDIR]
set -u
MODE=${1:-direct}
OUT=${2:-/tmp/hqm-flow-2000}
HERE=$(cd "$(dirname "$0")/.." && pwd)
H=$HERE/.venv/bin/hqm
export CI=1
mkdir -p "$OUT" && cd "$OUT" && rm -f "$MODE".mcap
P=$("$HERE"/.venv/bin/python -c "from hqm_twin.bus.session import free_port; print(free_port())")
EP=tcp/127.0.0.1:$P
if [ "$MODE" = router ]; then
  $H router --listen "$EP" > router.txt 2>&1 & RP=$!
  sleep 1  # a benchmark script, not a test: start-up order by time is good enough here
  Z=(--mode client --connect "$EP"); TW=(--mode client --connect "$EP")
else
  Z=(--connect "$EP"); TW=(--listen "$EP")
fi
$H twin "${TW[@]}" > twin.txt 2>&1 & TP=$!
sleep 2
$H record --out "$MODE".mcap "${Z[@]}" > rec.txt 2>&1 & RCP=$!
sleep 2
$H publish --synthetic 2000 --duration 60 "${Z[@]}" > pub.txt 2>&1; echo "publish exit $?" >> pub.txt
kill -INT $TP; wait $TP; echo "twin exit $?" >> twin.txt
kill -INT $RCP; wait $RCP; echo "record exit $?" >> rec.txt
if [ "$MODE" = router ]; then kill -INT $RP; wait $RP; fi
tail -3 pub.txt; tail -2 twin.txt; grep -E "total|wrote|NOT|exit|problems" rec.txt
