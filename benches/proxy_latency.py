#!/usr/bin/env python3
"""What `emcal proxy` adds to a client's round trip: ndicapi against `emcal sim` directly and
through the proxy (transparent, and with a calibration), on pseudo-terminals.

Usage (from the repository root):

    $(bash .ci/python-env) benches/proxy_latency.py [--frames-max 5000] [--frames-40hz 600]
        [--rounds 3] [--rates max,40] [--emcal target/release/emcal] [--json results.json]
        [--emcal-before OLD_EMCAL]

For each rate (`max`: `emcal sim --rate max` and the client polls back to back; `40`: the
simulator paced at 40 Hz and the client sends one BX every 25 ms) and each configuration

- `direct`:      ndicapi -> emcal sim
- `naive`:       ndicapi -> benches/peers/naive_passthrough.py (a select-loop byte copier) -> emcal sim
- `proxy`:       ndicapi -> emcal proxy (no calibration: transparent logger) -> emcal sim
- `proxy+calib`: ndicapi -> emcal proxy --calib (every ok tool corrected) -> emcal sim
- with `--emcal-before OLD`, also `proxy@old` and `proxy+calib@old`: the same through OLD's proxy
  (the simulator, the calibration and the client stay the same), for a before/after in one run

the same ndicapi client (probe, INIT, COMM 115200, PHSR/PINIT/PENA, TSTART) times each
`ndiCommand("BX:0801")` with a monotonic clock, client-side, over N frames after a warm-up, and
checks that every reply came back without an ndicapi error (a wrong CRC would be one). The proxy
logs to MCAP as in production (`--log`). Configurations alternate within each round so that load
from other processes on the machine falls on all of them alike; a fresh simulator (and proxy) is
started for each run. Printed per rate: round-trip p50/p99/max per configuration, the difference of
each configuration's quantiles from the direct ones (the added latency as the client sees it), the
proxy's p50 minus the naive pass-through's (`-naive`: negative means emcal adds less), and the
proxy's own summary (added latency per reply from the last device byte read to the last client byte
written, p50/p99/max; log records written/dropped).

A pty has no byte time: these are the host's costs only. On a real serial line the bytes take
~87 µs each at 115200 baud (docs/latency-budget.md); the proxy forwards cut-through, so it adds its
processing time, not a second transmission.

The calibration for `proxy+calib` is made by `emcal simulate-log` + `emcal fit` in a temporary
directory. The helpers here (`Child`, `start_sim`, `start_proxy`, `make_calibration`,
`NdiSession`) are also used by `benches/soak.sh`.
"""

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import ndicapy

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ("direct", "naive", "proxy", "proxy+calib")
NAIVE = ROOT / "benches" / "peers" / "naive_passthrough.py"


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def emcal_binary(path=None, build=True):
    """The emcal executable: `path`, or target/release/emcal (built first unless `build` is off)."""
    if path:
        return str(Path(path).resolve())
    if build:
        subprocess.run(["cargo", "build", "--release", "--quiet", "--bin", "emcal"], cwd=ROOT,
                       check=True)
    exe = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release" / "emcal"
    if not exe.exists():
        raise SystemExit(f"no emcal binary at {exe} (build it with cargo build --release)")
    return str(exe)


class Child:
    """A child process with stdout and stderr in files; `wait_ready` waits for its `ready` line."""

    def __init__(self, name, argv, workdir):
        self.name = name
        self.out_path = Path(workdir) / f"{name}.out"
        self.err_path = Path(workdir) / f"{name}.err"
        self._out = open(self.out_path, "wb")
        self._err = open(self.err_path, "wb")
        self.proc = subprocess.Popen(argv, stdout=self._out, stderr=self._err,
                                     stdin=subprocess.DEVNULL)
        self.pid = self.proc.pid

    def stdout(self):
        return self.out_path.read_text(errors="replace")

    def stderr(self):
        return self.err_path.read_text(errors="replace")

    def wait_ready(self, link, timeout=20.0):
        want = f"ready {link}"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if want in self.stdout().splitlines():
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited ({self.proc.returncode}): {self.stderr()}")
            time.sleep(0.02)
        self.kill()
        raise RuntimeError(f"{self.name}: no '{want}' within {timeout} s: {self.stderr()}")

    def stop(self, timeout=60.0):
        """SIGINT, then wait; returns the exit code (SIGKILL after `timeout`)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        self._out.close()
        self._err.close()
        return self.proc.returncode

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def start_sim(emcal, workdir, rate_max, scenario=None, name="sim"):
    link = str(Path(workdir) / f"{name}.link")
    argv = [emcal, "sim", "--link", link]
    if rate_max:
        argv += ["--rate", "max"]
    if scenario:
        argv += ["--scenario", str(scenario)]
    child = Child(name, argv, workdir)
    child.wait_ready(link)
    return child, link


def start_proxy(emcal, workdir, device, calib=None, mcap=None, name="proxy", extra=()):
    link = str(Path(workdir) / f"{name}.link")
    argv = [emcal, "proxy", "--device", device, "--link", link]
    if calib:
        # The calibration comes from simulate-log, whose logs name no device serial number: the
        # proxy refuses such a calibration unless told to apply it anyway.
        argv += ["--calib", str(calib), "--force-device"]
    if mcap:
        argv += ["--log", str(mcap)]
    argv += list(extra)
    child = Child(name, argv, workdir)
    child.wait_ready(link)
    return child, link


def make_calibration(emcal, workdir, seed=1):
    """`emcal simulate-log` + `emcal fit` in `workdir`; returns the calibration's path."""
    d = Path(workdir) / "calibration"
    d.mkdir(parents=True, exist_ok=True)
    subprocess.run([emcal, "simulate-log", "--out", str(d), "--seed", str(seed)], check=True,
                   stdout=subprocess.DEVNULL)
    calib = d / "calib.json"
    subprocess.run([emcal, "fit", str(d / "calibration.mcap"), "--registration",
                    str(d / "registration.mcap"), "--out", str(calib)], check=True,
                   stdout=subprocess.DEVNULL)
    return calib


SUMMARY_LATENCY = re.compile(
    r"added latency per reply \(µs\): p50 (\S+) p99 (\S+) max (\S+) over (\d+) replies")
SUMMARY_LOG = re.compile(r"log records: (\d+) written, (\d+) dropped")
SUMMARY_FRAMES = re.compile(
    r"frames seen: (\d+); tool samples corrected: (\d+); passed raw: (\d+) outside_box, (\d+) "
    r"bound_exceeded, (\d+) not_ok, (\d+) not_selected")
SUMMARY_REPLIES = re.compile(r"replies: (\d+) \((\d+) BX/TX with a bad CRC")


def parse_proxy_summary(text):
    """The proxy's end-of-run summary (stdout) as a dict; missing parts are absent."""
    out = {}
    m = SUMMARY_LATENCY.search(text)
    if m:
        num = lambda s: None if s == "-" else int(s)  # noqa: E731
        out["added_us"] = {"p50": num(m[1]), "p99": num(m[2]), "max": num(m[3]),
                           "replies": int(m[4])}
    m = SUMMARY_LOG.search(text)
    if m:
        out["log_written"], out["log_dropped"] = int(m[1]), int(m[2])
    m = SUMMARY_FRAMES.search(text)
    if m:
        keys = ("frames", "corrected", "outside_box", "bound_exceeded", "not_ok", "not_selected")
        out.update({k: int(v) for k, v in zip(keys, m.groups())})
    m = SUMMARY_REPLIES.search(text)
    if m:
        out["replies"], out["bad_crc_replies"] = int(m[1]), int(m[2])
    return out


class NdiError(RuntimeError):
    pass


class NdiSession:
    """One ndicapi session as PLUS-style clients run it: probe, open, INIT, COMM 115200, every
    tool initialised (PHSR 02 loop + PINIT) and enabled (PHSR 03 + PENA D), TSTART."""

    def __init__(self, link):
        if ndicapy.ndiProbe(link) != ndicapy.NDI_OKAY:
            raise NdiError(f"probe of {link} failed")
        self.dev = ndicapy.ndiOpen(link)
        if not self.dev:
            raise NdiError(f"ndiOpen({link}) failed")
        self.do("INIT:")
        self.do(f"COMM:{ndicapy.NDI_115200:d}{ndicapy.NDI_8N1:03d}{ndicapy.NDI_NOHANDSHAKE:d}")
        self.handles = []
        self.do("PHSR:02")
        rounds = 0
        while ndicapy.ndiGetPHSRNumberOfHandles(self.dev) > 0 and rounds < 10:
            for i in range(ndicapy.ndiGetPHSRNumberOfHandles(self.dev)):
                h = ndicapy.ndiGetPHSRHandle(self.dev, i)
                self.handles.append(h)
                self.do(f"PINIT:{h:02X}")
            self.do("PHSR:02")
            rounds += 1
        self.do("PHSR:03")
        for i in range(ndicapy.ndiGetPHSRNumberOfHandles(self.dev)):
            h = ndicapy.ndiGetPHSRHandle(self.dev, i)
            if h not in self.handles:
                self.handles.append(h)
            self.do(f"PENA:{h:02X}D")
        self.do("TSTART:")

    def command(self, cmd):
        """Sends `cmd`; returns ndicapi's error code (NDI_OKAY, NDI_BAD_CRC, ...)."""
        try:
            ndicapy.ndiCommand(self.dev, cmd)
        except UnicodeDecodeError:
            # The binding decodes the binary BX reply as text; the C library has parsed it
            # already and the getters read it (docs/virtual-aurora.md).
            pass
        return ndicapy.ndiGetError(self.dev)

    def do(self, cmd):
        err = self.command(cmd)
        if err != ndicapy.NDI_OKAY:
            raise NdiError(f"{cmd}: {ndicapy.ndiErrorString(err)} (0x{err:04x})")

    def close(self):
        try:
            self.do("TSTOP:")
            # Back to 9600 so that the next session needs no reset.
            self.do("COMM:00000")
        finally:
            ndicapy.ndiClose(self.dev)


def time_bx(link, frames, period, warmup):
    """Round-trip times (ns) of `frames` BX:0801 commands after `warmup` untimed ones; one every
    `period` s (0: back to back). Returns (times, errors by code, handles)."""
    session = NdiSession(link)
    times = []
    errors = {}
    try:
        next_t = time.monotonic()
        for k in range(warmup + frames):
            t0 = time.perf_counter_ns()
            err = session.command("BX:0801")
            t1 = time.perf_counter_ns()
            if err != ndicapy.NDI_OKAY:
                errors[err] = errors.get(err, 0) + 1
            elif k >= warmup:
                times.append(t1 - t0)
            if period > 0:
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
    finally:
        session.close()
    return times, errors, session.handles


def quantile(sorted_values, p):
    """Nearest-rank quantile of a sorted list."""
    if not sorted_values:
        return None
    k = max(0, min(len(sorted_values) - 1, math.ceil(p * len(sorted_values)) - 1))
    return sorted_values[k]


def run_one(emcal, workdir, config, rate, frames, calib, scenario, before=None):
    rate_max = rate == "max"
    proxy_emcal = before if config.endswith("@old") else emcal
    config = config.removesuffix("@old")
    period = 0.0 if rate_max else 1.0 / float(rate)
    sim, device = start_sim(emcal, workdir, rate_max, scenario)
    proxy = None
    try:
        link = device
        if config == "naive":
            link = str(Path(workdir) / "naive.link")
            proxy = Child("naive", [sys.executable, str(NAIVE), device, link], workdir)
            proxy.wait_ready(link)
        elif config != "direct":
            mcap = Path(workdir) / f"{config.replace('+', '_')}.mcap"
            proxy, link = start_proxy(proxy_emcal, workdir, device,
                                      calib if config == "proxy+calib" else None, mcap)
        times, errors, handles = time_bx(link, frames, period, warmup=min(100, frames // 10))
    finally:
        summary = None
        if proxy is not None and config == "naive":
            proxy.stop()
        elif proxy is not None:
            rc = proxy.stop()
            summary = parse_proxy_summary(proxy.stdout())
            summary["exit"] = rc
        sim.stop()
    return times, errors, handles, summary


def us(ns):
    return None if ns is None else ns / 1000.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames-max", type=int, default=5000, help="timed BX per run at --rate max")
    ap.add_argument("--frames-40hz", type=int, default=600, help="timed BX per run at a paced rate (40 Hz)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds over the four configurations")
    ap.add_argument("--rates", default="max,40", help="comma-separated: max and/or 40")
    ap.add_argument("--emcal", help="emcal binary (default: build and use target/release/emcal)")
    ap.add_argument("--no-build", action="store_true", help="do not run cargo build first")
    ap.add_argument("--emcal-before", help="also run the proxy of this (older) emcal binary, "
                    "interleaved: configurations proxy@old and proxy+calib@old")
    ap.add_argument("--scenario", help="scenario for emcal sim (default: the built-in one)")
    ap.add_argument("--json", help="also write the results to this file")
    ap.add_argument("--commit", help="the commit to report (default: the repository's HEAD)")
    args = ap.parse_args()

    emcal = emcal_binary(args.emcal, build=not args.no_build)
    before = str(Path(args.emcal_before).resolve()) if args.emcal_before else None
    configs = CONFIGS + (("proxy@old", "proxy+calib@old") if before else ())
    rates = [r.strip() for r in args.rates.split(",") if r.strip()]
    for r in rates:
        if r != "max" and not (r.replace(".", "", 1).isdigit() and float(r) > 0):
            raise SystemExit(f"bad rate {r!r}: max or a positive number of Hz")
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "?"
    results = {"emcal": emcal, "emcal_before": before, "commit": args.commit or commit, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               "loadavg_start": os.getloadavg(), "cpus": os.cpu_count(), "rates": {}}
    failed = False
    with tempfile.TemporaryDirectory(prefix="emcal-latency-") as workdir:
        calib = make_calibration(emcal, workdir)
        for rate in rates:
            frames = args.frames_max if rate == "max" else args.frames_40hz
            pooled = {c: [] for c in configs}
            per_run = {c: [] for c in configs}
            for rnd in range(args.rounds):
                k = rnd % len(configs)
                order = configs[k:] + configs[:k]
                for config in order:
                    log(f"rate {rate}, round {rnd + 1}/{args.rounds}: {config} ({frames} BX)")
                    times, errors, handles, summary = run_one(
                        emcal, workdir, config, rate, frames, calib, args.scenario, before)
                    pooled[config] += times
                    s = sorted(times)
                    per_run[config].append({
                        "round": rnd + 1, "n": len(times), "handles": len(handles),
                        "errors": {f"0x{k:04x}": v for k, v in errors.items()},
                        "p50_us": us(quantile(s, 0.5)), "p99_us": us(quantile(s, 0.99)),
                        "max_us": us(s[-1] if s else None), "proxy_summary": summary})
                    if errors or len(times) != frames:
                        failed = True
                        log(f"  ndicapi errors: {errors}; {len(times)} of {frames} timed")
                    if summary is not None and (summary.get("exit") != 0
                                                or summary.get("bad_crc_replies", 0) != 0):
                        failed = True
                        log(f"  proxy: {summary}")
            table = {}
            for config in configs:
                s = sorted(pooled[config])
                table[config] = {"n": len(s), "p50_us": us(quantile(s, 0.5)),
                                 "p99_us": us(quantile(s, 0.99)),
                                 "max_us": us(s[-1] if s else None), "runs": per_run[config]}
            d = table["direct"]
            naive = table["naive"]
            for config in [c for c in configs if c != "direct"]:
                t = table[config]
                if d["n"] and t["n"]:
                    t["added_p50_us"] = t["p50_us"] - d["p50_us"]
                    t["added_p99_us"] = t["p99_us"] - d["p99_us"]
                if config != "naive" and naive["n"] and t["n"]:
                    t["vs_naive_p50_us"] = t["p50_us"] - naive["p50_us"]
            results["rates"][rate] = table
    results["loadavg_end"] = os.getloadavg()
    results["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

    def f(x):
        return "-" if x is None else f"{x:.0f}"

    print(f"emcal proxy latency at commit {results['commit'][:12]}, {results['started']}: "
          f"client-side ndicapi BX:0801 round trip (µs); "
          f"{results['cpus']} CPUs, load {results['loadavg_start'][0]:.1f} at start, "
          f"{results['loadavg_end'][0]:.1f} at end")
    for rate, table in results["rates"].items():
        print(f"\nrate {rate}{' Hz' if rate != 'max' else ''}:")
        print(f"  {'config':<16} {'n':>6} {'p50':>7} {'p99':>7} {'max':>7} {'+p50':>6} {'+p99':>6}"
              f" {'-naive':>6}   proxy's own added p50/p99/max (µs), log records dropped")
        for config, t in table.items():
            own = ""
            for r in t["runs"]:
                s = r["proxy_summary"]
                if s and "added_us" in s:
                    a = s["added_us"]
                    own += f" [{f(a['p50'])}/{f(a['p99'])}/{f(a['max'])}, {s.get('log_dropped')}]"
            print(f"  {config:<16} {t['n']:>6} {f(t['p50_us']):>7} {f(t['p99_us']):>7} "
                  f"{f(t['max_us']):>7} {f(t.get('added_p50_us')):>6} "
                  f"{f(t.get('added_p99_us')):>6} {f(t.get('vs_naive_p50_us')):>6}  {own}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    if failed:
        print("FAILED: ndicapi errors, missing frames or a proxy failure (see stderr)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
