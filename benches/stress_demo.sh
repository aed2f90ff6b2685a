#!/usr/bin/env bash
# The live demo on an idle host and under a busy loop per core (issue 8: "the demo under
# `stress --cpu 2` stays within 0.02 mm of its idle figure"): `emcal demo --json --seed S` twice,
# the second with one `while :; do :; done` shell loop per core running beside it. Prints both
# runs' corrected errors against the simulator's truth and PASS when the loaded run's position
# error is within 0.02 mm of the idle one's.
#
# Usage: bash benches/stress_demo.sh            (release build)
#        EMCAL=target/debug/emcal bash benches/stress_demo.sh
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
if [[ -z "${EMCAL:-}" ]]; then
    cargo build --release --quiet --bin emcal
    EMCAL="$root/target/release/emcal"
fi
seed="${SEED:-1}"
cores="${CORES:-$(nproc)}"
work="$(mktemp -d)"
loops=()
cleanup() {
    for p in "${loops[@]}"; do kill "$p" 2>/dev/null || true; done
    rm -rf "$work"
}
trap cleanup EXIT
run() {
    "$EMCAL" demo --json --seed "$seed" --out "$work/$1" >"$work/$1.json" 2>"$work/$1.err"
    python3 - "$work/$1.json" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
t = d["table2_truth"]
print(f'{t["position_error_mm"]["corrected"]:.4f} {t["orientation_error_deg"]["corrected"]:.4f} '
      f'{d["latency"]["estimated_ms"]:.2f}')
PY
}
read -r idle_mm idle_deg idle_lat < <(run idle)
for _ in $(seq "$cores"); do
    (while :; do :; done) &
    loops+=("$!")
done
read -r busy_mm busy_deg busy_lat < <(run busy)
for p in "${loops[@]}"; do kill "$p" 2>/dev/null || true; done
loops=()
echo "| host | position vs truth (mm) | orientation vs truth (°) | latency (ms) |"
echo "|---|---|---|---|"
echo "| idle | $idle_mm | $idle_deg | $idle_lat |"
echo "| $cores busy loops | $busy_mm | $busy_deg | $busy_lat |"
python3 -c "import sys; d=abs($busy_mm-$idle_mm); print(('PASS' if d <= 0.02 else 'FAIL') + f': |busy - idle| = {d:.4f} mm (bound 0.02)')"
