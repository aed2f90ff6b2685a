#!/usr/bin/env bash
# Accuracy of the offline pipeline on simulated labs: for each scenario and seed,
#   emcal simulate-log → emcal fit (auto model, estimated latency) → emcal eval (validation log),
# and one markdown table row with the true and estimated latency, the registration residual
# (Table 1), the chosen model and the validation error before/after (Table 2, through eval, i.e.
# against the reference tracker with the calibration's own registration and latency).
#
# Usage: bash benches/accuracy.sh [SCENARIO.toml ...]   (default: calib/scenarios/*.toml)
#        SEEDS="1 2 3" bash benches/accuracy.sh
#        MODELS="auto bernstein:4" bash benches/accuracy.sh   (one row per model, same logs; with
#        more than one, auto's rows read "auto → CHOSEN"; default: auto alone)
#        EMCAL=target/debug/emcal bash benches/accuracy.sh    (another binary, no build)
#        ACCURACY_DIR=/tmp/acc bash benches/accuracy.sh       (keep the logs, fits and evals there)
# The README's accuracy table is this script's output.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
if [[ -z "${EMCAL:-}" ]]; then
    cargo build --release --quiet
    EMCAL="$root/target/release/emcal"
fi
emcal="$EMCAL"
seeds="${SEEDS:-1 2}"
read -r -a models <<<"${MODELS:-auto}"
scenarios=("$@")
if [[ ${#scenarios[@]} -eq 0 ]]; then
    scenarios=(calib/scenarios/*.toml)
fi
if [[ -n "${ACCURACY_DIR:-}" ]]; then
    work="$ACCURACY_DIR"
    mkdir -p "$work"
else
    work="$(mktemp -d)"
    trap 'rm -rf "$work"' EXIT
fi
echo "| scenario | seed | latency true / est. (ms) | registration residual x/y/z (mm) | model | position (mm) before → after | orientation (°) before → after | frames (outside box) |"
echo "|---|---|---|---|---|---|---|---|"
for scn in "${scenarios[@]}"; do
    name="$(basename "$scn" .toml)"
    for seed in $seeds; do
        d="$work/$name-$seed"
        "$emcal" simulate-log --out "$d" --scenario "$scn" --seed "$seed" >/dev/null
        # Scenarios with several EM sensors (dynamic.toml) cannot be paired automatically: the
        # calibration is then made for the first sensor, 0A, as a user would choose it. 5DOF
        # sensors are named as such: 5dof.toml's calibration object carries 5DOF sensor 0A (its
        # dual-5DOF port rides along, not calibrated here), multi-sensor.toml's body the three
        # 5DOF sensors 0A, 0B, 0C; eval scores the first.
        case "$name" in
            5dof) fit_pairing=(--em-tool 0A:5dof) ;;
            multi-sensor) fit_pairing=(--em-tool 0A:5dof --em-tool 0B:5dof --em-tool 0C:5dof) ;;
            *) fit_pairing=() ;;
        esac
        for model in "${models[@]}"; do
            tag="${model//[:+]/-}"
            pairing=()
            [[ ${#fit_pairing[@]} -gt 0 ]] && pairing=(--em-tool 0A)
            if ! "$emcal" fit "$d/calibration.mcap" --registration "$d/registration.mcap" \
                "${fit_pairing[@]}" --model "$model" --out "$d/calib-$tag.json" --json >"$d/fit-$tag.json" 2>"$d/fit-$tag.err"; then
                grep -q -- "--em-tool" "$d/fit-$tag.err" || { cat "$d/fit-$tag.err" >&2; exit 1; }
                [[ ${#fit_pairing[@]} -eq 0 ]] || { cat "$d/fit-$tag.err" >&2; exit 1; }
                pairing=(--em-tool 0A)
                "$emcal" fit "$d/calibration.mcap" --registration "$d/registration.mcap" \
                    "${pairing[@]}" --model "$model" --out "$d/calib-$tag.json" --json >"$d/fit-$tag.json"
            fi
            "$emcal" eval "$d/validation.mcap" --calib "$d/calib-$tag.json" "${pairing[@]}" --json >"$d/eval-$tag.json"
            python3 - "$name" "$seed" "$d" "$tag" "$model" "${#models[@]}" <<'PY'
import json, sys
name, seed, d, tag, model, n_models = sys.argv[1:7]
truth = json.load(open(f"{d}/truth.json"))
fit = json.load(open(f"{d}/fit-{tag}.json"))
ev = json.load(open(f"{d}/eval-{tag}.json"))
chosen = f"auto → {fit['model']}" if model == "auto" and int(n_models) > 1 else fit["model"]
p, o = ev["position_error_mm"], ev["orientation_error_deg"]
res = "/".join(f"{v:.3f}" for v in fit["registration_residual_mm"])
print(f"| {name} | {seed} | {truth['latency_ms']:.2f} / {fit['latency_ms']:.2f} | {res} | {chosen} "
      f"| {p['original']:.3f} → {p['corrected']:.3f} ({p['improvement_pct']:.0f} %) "
      f"| {o['original']:.3f} → {o['corrected']:.3f} ({o['improvement_pct']:.0f} %) "
      f"| {ev['frames']} ({ev['frames_outside']}) |")
PY
        done
    done
done
