#!/usr/bin/env bash
# Whether two emcal binaries calibrate alike (issue 10: a faster fit must give the same results):
# one simulated session, `emcal fit` and `emcal correct` of its validation log with each binary,
# then the latency, the chosen model, the CV error and the largest difference between the two
# corrected logs' positions, frame by frame. Nothing is asserted; docs/performance.md quotes it.
#
# Usage (from the repository root):
#   benches/fit_ab.sh OLD_EMCAL NEW_EMCAL [SCENARIO.toml|""] [SEED]
#   benches/fit_ab.sh OLD_EMCAL NEW_EMCAL "other_lab:--seed 3 --latency-ms 150" (other_lab.py's lab)
# Needs the test Python (`bash .ci/python-env`: numpy, mcap).
set -euo pipefail
old=$1 new=$2 scenario=${3:-} seed=${4:-1}
py=${EMCAL_PYTHON:-$(bash "$(dirname "$0")/../.ci/python-env")}
d=$(mktemp -d -t emcal-fit-ab-XXXXXX)
trap 'rm -rf "$d"' EXIT
if [[ $scenario == other_lab:* ]]; then
    # shellcheck disable=SC2086
    "$py" "$(dirname "$0")/../tests/python/other_lab.py" simulate "$d" ${scenario#other_lab:} >/dev/null
else
    sim=("$old" simulate-log --out "$d" --seed "$seed")
    [[ -n "$scenario" ]] && sim+=(--scenario "$scenario")
    "${sim[@]}" >/dev/null
fi
for which in old new; do
    bin=$old
    [[ $which == new ]] && bin=$new
    "$bin" fit "$d/calibration.mcap" --registration "$d/registration.mcap" --out "$d/$which.json" \
        --json >"$d/$which.fit.json"
    "$bin" correct "$d/validation.mcap" --calib "$d/$which.json" --out "$d/$which.mcap" >/dev/null
done
"$py" - "$d" "${scenario:-default}" "$seed" <<'PY'
import json, sys
import numpy as np
from mcap.reader import make_reader

d, scenario, seed = sys.argv[1:]

def corrected(path):
    out = {}
    with open(path, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/aurora/corrected"]):
            for t in json.loads(m.data)["tools"]:
                if t.get("status") == "ok" and t.get("corrected"):
                    out[(m.log_time, t["handle"])] = np.array(t["t"])
    return out

a, b = corrected(f"{d}/old.mcap"), corrected(f"{d}/new.mcap")
common = sorted(set(a) & set(b))
dp = max((np.linalg.norm(a[k] - b[k]) for k in common), default=float("nan"))
fa, fb = (json.load(open(f"{d}/{w}.fit.json")) for w in ("old", "new"))
print(f"{scenario} seed {seed}: latency {fa['latency_ms']:.4f} -> {fb['latency_ms']:.4f} ms "
      f"({fb['latency_ms'] - fa['latency_ms']:+.4f}), model {fa['model']} -> {fb['model']}, "
      f"cv {fa['cv_position_error_mm']:.5f} -> {fb['cv_position_error_mm']:.5f} mm, corrected "
      f"frames {len(a)} / {len(b)}, largest position difference {dp:.5f} mm")
PY
