#!/usr/bin/env bash
# The expected error's coverage (issue 12: "bounds hold for 90-98 % of validation frames on every
# scenario family and on other_lab"), for the README: for every scenario of calib/scenarios (each
# writes a validation log) at seeds 1 and 2, and for the other lab (tests/python/other_lab.py,
# written apart) at seeds 7 and 3:
#   emcal simulate-log (or other_lab.py simulate) → emcal fit (auto) → emcal eval --json,
# and one markdown table of the fraction of validation frames under the 95 % bound, position and
# orientation, with the worst octant (at least 100 frames) beside it. distortion-event is the
# negative control (its validation field is not the calibrated one): its bound should fail.
#
# Usage: bash benches/coverage.sh          (release build; the other lab needs the test venv:
#                                           bash .ci/python-env makes it, or set EMCAL_PYTHON)
#        EMCAL=target/debug/emcal bash benches/coverage.sh     (another binary)
#        SCENARIOS="bump ripple" SEEDS="7" bash benches/coverage.sh     (a subset)
#        SOURCES=1 bash benches/coverage.sh    (and where the misses come from, docs/expected-error.md:
#            95th percentiles of the held-out residuals the bound is fitted on, overall and in the
#            box's outer tenth / inside it, of the chosen model's in-sample residuals (the fit's
#            debug line of crates/calib/src/fit/expected.rs) and of the validation's corrected
#            errors (`emcal eval`))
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

# The pairing flags of a scenario's EM sensors (docs/scenario.md, [[tools]]): none for a single
# 6DOF tool (the default pairing); otherwise `--em-tool` for the first tool with its kind, and for
# every further single-sensor tool that sets its own `f_b` (a sensor on the same calibration
# body, as multi-sensor.toml). Handles from 0A in order unless given; a dual-5dof port takes two.
pairing_of() { # scenario.toml
    python3 - "$1" <<'PY'
import sys, tomllib
tools = tomllib.load(open(sys.argv[1], "rb")).get("tools", [{"kind": "6dof"}])
flags, handle = [], 0x0A
for i, t in enumerate(tools):
    kind = t.get("kind", "6dof")
    h = int(t["handle"], 16) if "handle" in t else handle
    handle = h + (2 if kind == "dual-5dof" else 1)
    if kind != "dual-5dof" and (i == 0 or "f_b" in t):
        flags += ["--em-tool", f"{h:02X}:{kind}"]
if len(tools) > 1 or flags[1:2] != ["0A:6dof"]:
    print(" ".join(flags))
PY
}

row() { # name dir [pairing flags...]
    local name="$1" dir="$2"
    shift 2
    local pairing=("$@")
    if ! RUST_LOG=emcal_calib::fit::expected=debug "$EMCAL" fit "$dir/calibration.mcap" --registration "$dir/registration.mcap" \
        "${pairing[@]}" --out "$dir/calib.json" --json >"$dir/fit.json" 2>"$dir/fit.err"; then
        echo "| $name | fit refused: $(tail -1 "$dir/fit.err" | cut -c1-90) | | | | | |"
        return
    fi
    # eval pairs one sensor: each sensor of a several-sensor body gets its own row ("0B" after the
    # name), since the bound must hold for every tool the calibration corrects, not the first only.
    local i label
    for ((i = 0; i < ${#pairing[@]} || i == 0; i += 2)); do
        label="$name"
        if ((${#pairing[@]} > 2)); then label="$name ${pairing[i + 1]%%:*}"; fi
        "$EMCAL" eval "$dir/validation.mcap" --calib "$dir/calib.json" "${pairing[@]:i:2}" --json >"$dir/eval.json"
        coverage_row "$label" "$dir"
    done
}

coverage_row() { # label dir: one table row from the dir's fit.json, fit.err and eval.json
    python3 - "$1" "$2" <<'PY'
import json, os, sys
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
# distortion-event: the field changed after the calibration (a metal tray in the validation
# session only), the negative control: the bound should fail there (as `emcal check` does).
if name.startswith("distortion-event"):
    low = c["position"] < 0.90 or c["orientation"] < 0.90
    verdict = "fails, as it should (negative control)" if low else "**holds on a changed field**"
sources = ""
if os.environ.get("SOURCES"):
    import re
    line = [l for l in open(f"{d}/fit.err") if "where its residuals come from" in l][-1]
    kv = dict(re.findall(r"(\w+)=([0-9.eENa+-]+)", re.sub(r"\x1b\[[0-9;]*m", "", line)))
    e = json.load(open(f"{d}/eval.json"))
    two = lambda a, b: f"{float(kv[a]):.3f} / {float(kv[b]):.3f}"
    p95 = lambda k: e[k]["percentiles"]["corrected"]["p95"]
    sources = (f' {kv["outer"]} / {kv["samples"]} | {two("held_out_p95_mm", "held_out_p95_deg")} |'
               f' {two("held_out_outer_p95_mm", "held_out_inner_p95_mm")} |'
               f' {two("held_out_outer_p95_deg", "held_out_inner_p95_deg")} |'
               f' {two("in_sample_p95_mm", "in_sample_p95_deg")} |'
               f' {p95("position_error_mm"):.3f} / {p95("orientation_error_deg"):.3f} |')
print(f'| {name} | {model} | {c["frames"]} | {c["position"]:.3f} | {c["orientation"]:.3f} | {w} | {verdict} |{sources}')
PY
}

if [[ -n "${SOURCES:-}" ]]; then
    echo "| lab | model | frames | position coverage | orientation coverage | worst octant (pos / rot, frames) | in 90-98 % | outer / samples | held-out p95 (mm / deg) | held-out p95 mm (outer / inner) | held-out p95 deg (outer / inner) | in-sample p95 (mm / deg) | validation p95 (mm / deg) |"
    echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
else
    echo "| lab | model | frames | position coverage | orientation coverage | worst octant (pos / rot, frames) | in 90-98 % |"
    echo "|---|---|---|---|---|---|---|"
fi
for s in $scenarios; do
    for seed in $seeds; do
        d="$work/$s-$seed"
        "$EMCAL" simulate-log --scenario "calib/scenarios/$s.toml" --seed "$seed" --out "$d" >/dev/null
        # shellcheck disable=SC2046 # the flags are words without spaces
        row "$s seed $seed" "$d" $(pairing_of "calib/scenarios/$s.toml")
    done
done
for seed in $lab_seeds; do
    d="$work/other-lab-$seed"
    mkdir -p "$d"
    "$py" tests/python/other_lab.py simulate "$d" --seed "$seed" >/dev/null
    row "other_lab seed $seed" "$d"
done
