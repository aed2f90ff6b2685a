#!/usr/bin/env bash
# Accuracy on a second, independent simulated lab (tests/python/other_lab.py: its own rig, box,
# distortion, trajectories, rates, delays, handles and MCAP writer), for the README:
#   other_lab.py simulate → emcal fit (auto model, estimated latency) → emcal correct → other_lab.py
#   score (corrected vs true poses after rigid alignment) and emcal eval (against the reference),
# with the default refinement (--refine-on all) and with --refine-on registration beside it.
#
# Usage: bash benches/other_lab.sh          (needs the test venv: bash .ci/python-env makes it)
#        EMCAL=target/debug/emcal bash benches/other_lab.sh     (another binary)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
py="$(bash .ci/python-env)"
if [[ -z "${EMCAL:-}" ]]; then
    cargo build --release --quiet
    EMCAL="$root/target/release/emcal"
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

# One lab's pipeline under the tag TAG: fit (FIT_FLAGS) → correct → the lab's score → eval
# (EVAL_FLAGS), into DIR/{fit,score,eval}-TAG.json.
run() { # DIR TAG FIT_FLAGS EVAL_FLAGS
    local d="$1" tag="$2"
    # shellcheck disable=SC2086
    "$EMCAL" fit "$d/calibration.mcap" --registration "$d/registration.mcap" $3 \
        --out "$d/calib-$tag.json" --json >"$d/fit-$tag.json" 2>/dev/null
    "$EMCAL" correct "$d/validation.mcap" --calib "$d/calib-$tag.json" --out "$d/corr-$tag.mcap" >/dev/null 2>&1
    "$py" tests/python/other_lab.py score "$d/corr-$tag.mcap" >"$d/score-$tag.json"
    # shellcheck disable=SC2086
    "$EMCAL" eval "$d/validation.mcap" --calib "$d/calib-$tag.json" $4 --json >"$d/eval-$tag.json"
}
labs=(
    "--seed 7"
    "--seed 3 --latency-ms 150 --ref-hz 20 --scale 6"
    "--seed 11 --latency-ms -60 --ref-hz 60 --scale 4"
)
echo "| lab | refine on | latency true / est. (ms) | model | vs truth: position (mm) before → after | orientation (°) before → after | eval: position (mm) | eval: orientation (°) | noise floor (mm / °) |"
echo "|---|---|---|---|---|---|---|---|---|"
i=0
for lab in "${labs[@]}"; do
    i=$((i + 1))
    d="$work/lab$i"
    mkdir -p "$d"
    # shellcheck disable=SC2086
    "$py" tests/python/other_lab.py simulate "$d" $lab >/dev/null
    for on in all registration; do
        run "$d" "$on" "--refine-on $on" ""
        "$py" - "$lab" "$on" "$d" <<'PY'
import json, sys
lab, on, d = sys.argv[1], sys.argv[2], sys.argv[3]
truth = json.load(open(f"{d}/truth.json"))
fit = json.load(open(f"{d}/fit-{on}.json"))
sc = json.load(open(f"{d}/score-{on}.json"))
ev = json.load(open(f"{d}/eval-{on}.json"))
o, c = sc["original"], sc["corrected"]
p, r = ev["position_error_mm"], ev["orientation_error_deg"]
print(f"| `{lab}` | {on} | {truth['latency_ms']:.2f} / {fit['latency_ms']:.2f} | {fit['model']} "
      f"| {o['position_mm']:.3f} → {c['position_mm']:.3f} | {o['orientation_deg']:.3f} → {c['orientation_deg']:.4f} "
      f"| {p['original']:.3f} → {p['corrected']:.3f} ({p['improvement_pct']:.0f} %) "
      f"| {r['original']:.3f} → {r['corrected']:.3f} ({r['improvement_pct']:.0f} %) "
      f"| {truth['noise_floor_mm']:.3f} / {truth['noise_floor_deg']:.3f} |")
PY
    done
done

# 5DOF sensors (issue 9): the lab's orientation-dependent field (--orient 1: the error changes by
# about 1 mm as the axis turns through ±35°) seen by 5DOF sensors (--five-dof: the axis and an
# arbitrary roll), one sensor or three on one body (--sensors 3, handles 0B, 0C, 0D), all named as
# 5DOF to the fit; auto model. The orientation column is the coil axis alone (`axis_raw_deg`).
# Each lab also runs without --orient (its clean twin: same rig and F_B, no orientation term),
# and the orientation field is fitted twice: as it is, and with `--f-b-from` the twin's
# calibration, as tests/orientation.rs registers a 6DOF sensor in such a field (no data of it
# determine F_B's offset along the coil, and the lab's truth is not where the field's mean
# isotropic axis term puts it).
echo
echo "| lab | EM sensors | F_B along the coil | model | vs truth: position (mm) before → after | axis (°) before → after | eval 0B: position (mm) | eval 0B: axis (°) | noise floor (mm / axis °) |"
echo "|---|---|---|---|---|---|---|---|---|"
labs5=(
    "--seed 7 --five-dof|--em-tool 0B:5dof"
    "--seed 5 --five-dof --sensors 3|--em-tool 0B:5dof --em-tool 0C:5dof --em-tool 0D:5dof"
)
row5() { # DIR TAG LAB TOOLS PRIOR
    "$py" - "$1" "$2" "$3" "$4" "$5" <<'PY'
import json, sys
d, tag, lab, tools, prior = sys.argv[1:6]
truth = json.load(open(f"{d}/truth.json"))
fit = json.load(open(f"{d}/fit-{tag}.json"))
sc = json.load(open(f"{d}/score-{tag}.json"))
ev = json.load(open(f"{d}/eval-{tag}.json"))
o, c = sc["original"], sc["corrected"]
p, r = ev["position_error_mm"], ev["orientation_error_deg"]
print(f"| `{lab}` | `{tools}` | {prior} | {fit['model']} "
      f"| {o['position_mm']:.3f} → {c['position_mm']:.3f} | {o['axis_raw_deg']:.3f} → {c['axis_raw_deg']:.4f} "
      f"| {p['original']:.3f} → {p['corrected']:.3f} ({p['improvement_pct']:.0f} %) "
      f"| {r['original']:.3f} → {r['corrected']:.3f} ({r['improvement_pct']:.0f} %) "
      f"| {truth['noise_floor_mm']:.3f} / {truth['noise_floor_axis_deg']:.3f} |")
PY
}
for entry in "${labs5[@]}"; do
    i=$((i + 1))
    lab="${entry%%|*}"
    tools="${entry#*|}"
    clean="$work/lab$i-clean"
    d="$work/lab$i"
    mkdir -p "$clean" "$d"
    # shellcheck disable=SC2086
    "$py" tests/python/other_lab.py simulate "$clean" $lab >/dev/null
    # shellcheck disable=SC2086
    "$py" tests/python/other_lab.py simulate "$d" $lab --orient 1.0 >/dev/null
    run "$clean" 5dof "$tools" "--em-tool 0B"
    row5 "$clean" 5dof "$lab" "$tools" "fitted"
    run "$d" 5dof "$tools" "--em-tool 0B"
    row5 "$d" 5dof "$lab --orient 1.0" "$tools" "fitted"
    run "$d" prior "$tools --f-b-from $clean/calib-5dof.json" "--em-tool 0B"
    row5 "$d" prior "$lab --orient 1.0" "$tools" "\`--f-b-from\` the twin"
done
