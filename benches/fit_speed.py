#!/usr/bin/env python3
"""How long `emcal fit` takes against a numpy peer on the same logs (issue 10), whole process.

Usage (from the repository root):

    $(bash .ci/python-env) benches/fit_speed.py [--emcal target/release/emcal] [--no-build]
        [--seed 1] [--rounds 3] [--scenario FILE] [--calibration-s S] [--only-emcal]
        [--emcal-before OLD] [--json out.json]

Writes one session with `emcal simulate-log` (registration + calibration logs), then runs, in
alternating order per round, each a fresh process timed by wall clock with its peak RSS
(`os.wait4`):
- `emcal fit --model bernstein:4` and `emcal fit` (auto: cross-validated model choice);
- `benches/peers/fit_numpy.py` (parse, latency search, registration, degree-4 lstsq fit) and the
  same with `--no-latency`.
`--calibration-s S` replaces the scenario's `[calibration]` table by a sweep of S seconds (40 EM
frames a second: `--calibration-s 2500` is the 100 000-frame row of docs/performance.md);
`--only-emcal` leaves the numpy peer out (and its ratios); `--emcal-before OLD` adds the two emcal
commands run with another binary (`@before`), interleaved in the same rounds on the same logs.
Prints the median per command and the ratios emcal / numpy. Nothing is asserted: this is a
measurement; docs/performance.md quotes its output with the commit and the machine.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PEER = ROOT / "benches" / "peers" / "fit_numpy.py"


def run(argv):
    """(wall seconds, peak RSS MiB) of one process; its stdout is discarded, failure raises."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(argv)} failed: {err}")
    return wall, usage.ru_maxrss / 1024.0


def with_calibration_sweep(scenario, seconds):
    """The scenario text with its `[calibration]` table replaced by a sweep of `seconds`."""
    out, skipping = [], False
    for line in scenario.splitlines():
        if line.startswith("["):
            skipping = line.strip() == "[calibration]"
        if not skipping:
            out.append(line)
    out += ["", "[calibration]", 'kind = "sweep"', f"duration_s = {seconds}"]
    return "\n".join(out) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--emcal", help="emcal binary (default: build and use target/release/emcal)")
    ap.add_argument("--no-build", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scenario")
    ap.add_argument("--calibration-s", type=float,
                    help="replace the [calibration] table by a sweep of this many seconds")
    ap.add_argument("--only-emcal", action="store_true", help="leave the numpy peer out")
    ap.add_argument("--emcal-before", help="another emcal binary to run beside (@before)")
    ap.add_argument("--json")
    args = ap.parse_args()
    emcal = args.emcal or str(ROOT / "target" / "release" / "emcal")
    if not args.emcal and not args.no_build:
        subprocess.run(["cargo", "build", "--release", "--locked", "--bin", "emcal"], cwd=ROOT,
                       check=True)
    with tempfile.TemporaryDirectory(prefix="emcal-fit-speed-") as d:
        sim = [emcal, "simulate-log", "--out", d, "--seed", str(args.seed)]
        scenario = args.scenario
        if args.calibration_s:
            base = Path(scenario or ROOT / "calib" / "scenarios" / "default.toml").read_text()
            scenario = f"{d}/scenario.toml"
            Path(scenario).write_text(with_calibration_sweep(base, args.calibration_s))
        if scenario:
            sim += ["--scenario", scenario]
        subprocess.run(sim, check=True, stdout=subprocess.DEVNULL)
        cal, reg = f"{d}/calibration.mcap", f"{d}/registration.mcap"
        commands = {
            "emcal fit bernstein:4": [emcal, "fit", cal, "--registration", reg, "--model",
                                      "bernstein:4", "--out", f"{d}/a.json"],
            "emcal fit auto": [emcal, "fit", cal, "--registration", reg, "--out", f"{d}/b.json"],
            "numpy deg 4": [sys.executable, str(PEER), cal, "--registration", reg],
            "numpy deg 4, no latency": [sys.executable, str(PEER), cal, "--registration", reg,
                                        "--no-latency"],
        }
        if args.emcal_before:
            for n in [n for n in commands if n.startswith("emcal")]:
                commands[f"{n} @before"] = [args.emcal_before] + commands[n][1:]
        if args.only_emcal:
            commands = {n: c for n, c in commands.items() if n.startswith("emcal")}
        names = list(commands)
        results = {n: [] for n in names}
        for r in range(args.rounds):
            order = names[r % len(names):] + names[:r % len(names)]
            for n in order:
                results[n].append(run(commands[n]))
        fit = json.loads(subprocess.run(commands["emcal fit auto"] + ["--json"], check=True,
                                        capture_output=True, text=True).stdout)
        frames = {"registration": fit["frames_used"]["registration"],
                  "calibration": fit["frames_used"]["fit"]}
    table = {n: {"wall_s": statistics.median(w for w, _ in v),
                 "rss_mib": max(m for _, m in v), "runs": v} for n, v in results.items()}
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()
    cpu = next((l.split(":", 1)[1].strip() for l in Path("/proc/cpuinfo").read_text().splitlines()
                if l.startswith("model name")), "?")
    print(f"fit speed at {commit}, {cpu}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; "
          f"{frames['registration']} registration pairs + {frames['calibration']} calibration samples "
          f"(seed {args.seed}), median of {args.rounds}")
    for n, t in table.items():
        print(f"  {n:<26} {t['wall_s']:7.2f} s  {t['rss_mib']:7.0f} MiB")
    for e, p in [("emcal fit bernstein:4", "numpy deg 4"), ("emcal fit auto", "numpy deg 4")]:
        if p not in table:
            continue
        print(f"  ratio {e} / {p}: {table[e]['wall_s'] / table[p]['wall_s']:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"commit": commit, "cpu": cpu, "frames": frames,
                                               "table": table}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
