#!/usr/bin/env bash
# The expected error's coverage (issue 12: "bounds hold for 90-98 % of validation frames on every
# scenario family and on other_lab"), for the README: for every scenario of calib/scenarios (each
# writes a validation log) at seeds 1 and 2, and for the other lab (tests/python/other_lab.py,
# written apart) at seeds 7 and 3:
#   emcal simulate-log (or other_lab.py simulate) → emcal fit (auto) → emcal eval --json,
# and one markdown table of the fraction of validation frames under the 95 % bound, position and
# orientation, with the worst octant (at least 100 frames) beside it.
#
# Usage: bash benches/coverage.sh          (release build; the other lab needs the test venv:
#                                           bash .ci/python-env makes it, or set EMCAL_PYTHON)
#        EMCAL=target/debug/emcal bash benches/coverage.sh     (another binary)
#        SCENARIOS="bump ripple" SEEDS="7" bash benches/coverage.sh     (a subset)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
if [[ -z "${EMCAL:-}" ]]; then
    cargo build --release --quiet --bin emcal
    EMCAL="$root/target/release/emcal"
fi
py="${EMCAL_PYTHON:-}"
if [[ -z "$py" ]]; then
    py="$(bash .ci/python-env)"
fi
scenarios="${SCENARIOS:-$(cd calib/scenarios && ls -- *.toml | sed 's/\.toml$//' | tr '\n' ' ')}"
seeds="${SEEDS-1 2}"
lab_seeds="${LAB_SEEDS-7 3}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

row() { # name dir
    # Scenarios with several EM sensors cannot be paired automatically: the calibration is then
    # made for the first sensor, 0A, as benches/accuracy.sh does.
    local pairing=()
    if ! "$EMCAL" fit "$2/calibration.mcap" --registration "$2/registration.mcap" \
        --out "$2/calib.json" --json >"$2/fit.json" 2>"$2/fit.err"; then
        if grep -q -- "--em-tool" "$2/fit.err"; then
            pairing=(--em-tool 0A)
        fi
        if [[ ${#pairing[@]} -eq 0 ]] || ! "$EMCAL" fit "$2/calibration.mcap" \
            --registration "$2/registration.mcap" "${pairing[@]}" --out "$2/calib.json" \
            --json >"$2/fit.json" 2>"$2/fit.err"; then
            echo "| $1 | fit refused: $(tail -1 "$2/fit.err" | cut -c1-90) | | | | | |"
            return
        fi
    fi
    "$EMCAL" eval "$2/validation.mcap" --calib "$2/calib.json" "${pairing[@]}" --json >"$2/eval.json"
    python3 - "$1" "$2" <<'PY'
import json, sys
name, d = sys.argv[1], sys.argv[2]
fit = json.load(open(f"{d}/fit.json"))
c = json.load(open(f"{d}/eval.json")).get("expected_error_coverage")
model = fit.get("model", "?")
if not c:
    print(f"| {name} | {model} | no expected error | | | |")
    sys.exit()
ok = lambda v: v is not None and 0.90 <= v <= 0.98
regions = [r for r in c["regions"] if r["frames"] >= 100]
worst = min(regions, key=lambda r: min(r["position"], r["orientation"]), default=None)
w = (f'{worst["region"]}: {worst["position"]:.3f} / {worst["orientation"]:.3f} ({worst["frames"]})'
     if worst else "-")
verdict = "yes" if ok(c["position"]) and ok(c["orientation"]) else "**no**"
print(f'| {name} | {model} | {c["frames"]} | {c["position"]:.3f} | {c["orientation"]:.3f} | {w} | {verdict} |')
PY
}

echo "| lab | model | frames | position coverage | orientation coverage | worst octant (pos / rot, frames) | in 90-98 % |"
echo "|---|---|---|---|---|---|---|"
for s in $scenarios; do
    for seed in $seeds; do
        d="$work/$s-$seed"
        "$EMCAL" simulate-log --scenario "calib/scenarios/$s.toml" --seed "$seed" --out "$d" >/dev/null
        row "$s seed $seed" "$d"
    done
done
for seed in $lab_seeds; do
    d="$work/other-lab-$seed"
    mkdir -p "$d"
    "$py" tests/python/other_lab.py simulate "$d" --seed "$seed" >/dev/null
    row "other_lab seed $seed" "$d"
done
