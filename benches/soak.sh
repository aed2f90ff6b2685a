#!/usr/bin/env bash
# Soak run of the correcting proxy: `emcal sim --rate max` (benches/soak-eight-tools.toml: four
# dual-5DOF ports, eight handles; or SOAK_PACE_HZ, below) behind `emcal proxy --calib --log`, with an
# ndicapi client polling through the proxy back to back (BX:0801, every 10th a TX:0801) for
# SOAK_SECONDS (default 600). Then it checks:
#   - every ndicapi command came back without an error (ndicapi verifies every reply's CRC, the
#     header and body CRC of a BX, so a wrong CRC is an error NDI_BAD_CRC), and the proxy saw no
#     reply with a bad CRC;
#   - every pose the client read equals the proxy's /aurora/corrected for that frame (same
#     handles, status and frame number; float32 rounding for BX, the TX text's rounding for TX),
#     the proxy saw one frame per reply the client read, and no logged frame is one the client
#     did not read;
#   - log records dropped by the proxy's bounded log queue: reported (count and share), not
#     failed. The queue is designed to drop rather than block forwarding, and at --rate max the
#     client polls ~50 times faster than a real Aurora's 40 Hz. Replies whose frame was dropped
#     from the log are counted and skipped (an ordered merge by frame number); every other reply
#     is compared. A reply missing from the log while nothing was dropped fails;
#   - offline `emcal correct` of the proxy's log gives its /aurora/corrected byte for byte
#     (benches/cmp_corrected.py; messages of dropped records are left out);
#   - the proxy's resident memory stays flat: sampled every SOAK_RSS_PERIOD s (default 5), its
#     largest value after the warm-up (the first 10 % of the run) exceeds the value at the end of
#     the warm-up by at most SOAK_RSS_SLACK_KB (default 4096 kB); the slope is printed;
# and prints a summary (also written to $SOAK_DIR/summary.json). Exit status 0 only if every check
# passed.
#
# Usage (from anywhere):  SOAK_SECONDS=600 bash benches/soak.sh
# Environment: SOAK_SECONDS; SOAK_COMMIT (the commit reported; default: HEAD at the start);
# SOAK_DIR (keep everything there; default: a temporary directory removed at the end; the proxy's
# log grows by ~3 MB/s); EMCAL (binary; default: cargo build --release, target/release/emcal);
# SOAK_SCENARIO (default benches/soak-eight-tools.toml); SOAK_RSS_PERIOD; SOAK_RSS_SLACK_KB;
# SOAK_TX_EVERY (default 10; 0 = BX only); SOAK_REPLIES (stop after this many replies, even before
# SOAK_SECONDS); SOAK_PACE_HZ (poll at this rate, sleeping between commands as navigation software
# does, with the simulator at the Aurora's own 40 Hz instead of --rate max; e.g. 40 for the 2-hour
# run: SOAK_PACE_HZ=40 SOAK_SECONDS=7200).
# Everything runs on pseudo-terminals of this host; nothing touches a real serial port.
set -euo pipefail

root="$(cd "$(dirname "$0")/.." && pwd)"
seconds="${SOAK_SECONDS:-600}"
scenario="${SOAK_SCENARIO:-$root/benches/soak-eight-tools.toml}"
rss_period="${SOAK_RSS_PERIOD:-5}"
rss_slack="${SOAK_RSS_SLACK_KB:-4096}"
tx_every="${SOAK_TX_EVERY:-10}"
max_replies="${SOAK_REPLIES:-0}"
pace_hz="${SOAK_PACE_HZ:-0}"
sim_rate=(--rate max)
if [[ "$pace_hz" != 0 ]]; then sim_rate=(); fi
py="$(bash "$root/.ci/python-env")"

if [[ -n "${EMCAL:-}" ]]; then
    emcal="$(realpath "$EMCAL")"
else
    (cd "$root" && cargo build --release --quiet --bin emcal)
    emcal="${CARGO_TARGET_DIR:-$root/target}/release/emcal"
fi
if [[ -n "${SOAK_DIR:-}" ]]; then
    dir="$SOAK_DIR"
    mkdir -p "$dir"
    keep=1
else
    dir="$(mktemp -d /tmp/emcal-soak.XXXXXX)"
    keep=0
fi
# A private copy of the binary: a rebuild during the run cannot change what runs.
cp "$emcal" "$dir/emcal"
emcal="$dir/emcal"

# The commit this run is reported against: SOAK_COMMIT, or the repository's HEAD at the start.
commit="${SOAK_COMMIT:-$(git -C "$root" rev-parse HEAD 2>/dev/null || echo '?')}"
echo "soak: ${seconds} s in $dir (emcal $("$emcal" --version), commit $commit)" >&2

sim_pid=""
proxy_pid=""
cleanup() {
    # Only the processes this script started, by pid.
    [[ -n "$proxy_pid" ]] && kill -INT "$proxy_pid" 2>/dev/null || true
    [[ -n "$sim_pid" ]] && kill -INT "$sim_pid" 2>/dev/null || true
    wait 2>/dev/null || true
    if [[ "$keep" == 0 ]]; then rm -rf "$dir"; fi
}
trap cleanup EXIT

wait_ready() { # file link pid
    for _ in $(seq 1 1000); do
        grep -qxF "ready $2" "$1" 2>/dev/null && return 0
        kill -0 "$3" 2>/dev/null || { echo "soak: process $3 exited before '$2' was ready" >&2; return 1; }
        sleep 0.02
    done
    echo "soak: no 'ready $2' after 20 s" >&2
    return 1
}

# The calibration: synthetic sessions, fitted as a user would.
mkdir -p "$dir/calibration"
"$emcal" simulate-log --out "$dir/calibration" --seed 1 > /dev/null
"$emcal" fit "$dir/calibration/calibration.mcap" --registration "$dir/calibration/registration.mcap" \
    --out "$dir/calib.json" > /dev/null

"$emcal" sim --link "$dir/aurora" "${sim_rate[@]}" --scenario "$scenario" > "$dir/sim.out" 2> "$dir/sim.err" &
sim_pid=$!
wait_ready "$dir/sim.out" "$dir/aurora" "$sim_pid"
# --force-device: the calibration comes from simulate-log, whose logs name no device serial number
# (the proxy refuses an unverifiable calibration otherwise).
"$emcal" proxy --device "$dir/aurora" --link "$dir/corrected" --calib "$dir/calib.json" \
    --force-device --log "$dir/proxy.mcap" > "$dir/proxy.out" 2> "$dir/proxy.err" &
proxy_pid=$!
wait_ready "$dir/proxy.out" "$dir/corrected" "$proxy_pid"

# The client: polls for the duration, writes every reply it read to records.bin, samples RSS.
client_status=0
PYTHONPATH="$root/benches" "$py" - "$dir/corrected" "$seconds" "$proxy_pid" "$sim_pid" "$dir" \
    "$rss_period" "$tx_every" "$max_replies" "$pace_hz" <<'EOF' || client_status=$?
import json, struct, sys, time
import ndicapy
from proxy_latency import NdiSession

link, seconds, proxy_pid, sim_pid, out = sys.argv[1], float(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
rss_period, tx_every = float(sys.argv[6]), int(sys.argv[7])
max_replies, pace_hz = int(sys.argv[8]), float(sys.argv[9])

def rss_kb(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None

STATUS = {"MISSING": 1, "DISABLED": 2}
nan7 = (float("nan"),) * 7
session = NdiSession(link)
handles = session.handles
keys = [bytes([h]) for h in handles]
getters = {k: (getattr(ndicapy, f"ndiGet{k}Transform"), getattr(ndicapy, f"ndiGet{k}Frame"))
           for k in ("BX", "TX")}
errors, counts = {}, {"BX": 0, "TX": 0}
rss = []
t0 = time.monotonic()
next_rss, next_note = t0, t0 + 60
replies = 0
with open(f"{out}/records.bin", "wb", buffering=1 << 20) as rec:
    while True:
        now = time.monotonic()
        if now >= next_rss:
            rss.append([round(now - t0, 3), rss_kb(proxy_pid), rss_kb(sim_pid), replies])
            next_rss += rss_period
        if now >= next_note:
            print(f"soak: {now - t0:.0f} s, {replies} replies, proxy RSS {rss[-1][1]} kB",
                  file=sys.stderr, flush=True)
            next_note += 60
        if now - t0 >= seconds or (max_replies and replies >= max_replies):
            break
        if pace_hz:
            # Paced as a navigation program polls: one command per period, asleep in between.
            due = t0 + replies / pace_hz
            if due > now:
                time.sleep(due - now)
        kind = "TX" if tx_every and replies % tx_every == tx_every - 1 else "BX"
        err = session.command(f"{kind}:0801")
        replies += 1
        counts[kind] += 1
        if err != ndicapy.NDI_OKAY:
            errors[err] = errors.get(err, 0) + 1
        get_transform, get_frame = getters[kind]
        rec.write(struct.pack("<BBI", 0 if kind == "BX" else 1, len(keys), err))
        for h, k in zip(handles, keys):
            tr = get_transform(session.dev, k)
            if isinstance(tr, str):
                rec.write(struct.pack("<BBI7d", h, STATUS.get(tr, 3), get_frame(session.dev, k), *nan7))
            else:
                rec.write(struct.pack("<BBI7d", h, 0, get_frame(session.dev, k), *tr[:7]))
elapsed = time.monotonic() - t0
rss.append([round(elapsed, 3), rss_kb(proxy_pid), rss_kb(sim_pid), replies])
session.close()
json.dump({"seconds": elapsed, "replies": replies, "bx": counts["BX"], "tx": counts["TX"],
           "handles": handles, "errors": {f"0x{k:04x}": v for k, v in errors.items()}, "rss": rss},
          open(f"{out}/client.json", "w"))
EOF

kill -INT "$proxy_pid" 2>/dev/null || echo "soak: the proxy had exited before the end" >&2
proxy_status=0
wait "$proxy_pid" || proxy_status=$?
proxy_pid=""
kill -INT "$sim_pid" 2>/dev/null || echo "soak: the simulator had exited before the end" >&2
wait "$sim_pid" || true
sim_pid=""

# The checks.
check_status=0
PYTHONPATH="$root/benches" "$py" - "$dir" "$rss_slack" "$client_status" "$proxy_status" "$commit" <<'EOF' || check_status=$?
import json, os, struct, sys, time
from mcap.reader import make_reader
from proxy_latency import parse_proxy_summary

out, rss_slack, client_status, proxy_status, commit = (
    sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5])
failures = []
if proxy_status != 0:
    failures.append(f"the proxy exited with status {proxy_status}; see {out}/proxy.err")
if client_status != 0:
    failures.append(f"the client failed (exit {client_status}); see above")
client = json.load(open(f"{out}/client.json")) if os.path.exists(f"{out}/client.json") else {}
proxy = parse_proxy_summary(open(f"{out}/proxy.out").read())

TOOL = struct.Struct("<BBI7d")

def records(path):
    with open(path, "rb") as f:
        while True:
            head = f.read(6)
            if len(head) < 6:
                return
            kind, n, err = struct.unpack("<BBI", head)
            tools = [TOOL.unpack(f.read(TOOL.size)) for _ in range(n)]
            yield kind, err, tools

raw_seen = [0]

def logged(path):
    """(raw messages so far, corrected message) for every /aurora/corrected message, in order;
    raw_seen[0] counts the /aurora/frames messages read."""
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(
                topics=["/aurora/frames", "/aurora/corrected"]):
            if channel.topic == "/aurora/frames":
                raw_seen[0] += 1
            else:
                yield raw_seen[0], json.loads(message.data)

def key(frames):
    """A reply's place in the stream: its largest frame number (every BX/TX at --rate max reports
    the next frame, so this increases from reply to reply)."""
    frames = [f for f in frames if f is not None]
    return max(frames) if frames else None

STATUS = {0: "ok", 1: "missing", 2: "disabled", 3: "unknown"}
compared_replies = compared = corrected = mismatches = not_logged = unmatched_log = 0
reasons = {}
examples = []
log_iter = logged(f"{out}/proxy.mcap")
raw_count = logged_count = 0
pending = None  # a logged message read ahead of the client's replies
started = time.monotonic()

def note(what):
    global mismatches
    mismatches += 1
    if len(examples) < 5:
        examples.append(what)

for k, (kind, err, tools) in enumerate(records(f"{out}/records.bin")):
    if err != 0:
        continue
    want = key(t[2] for t in tools if t[1] != 2)
    # Ordered merge: records the logger dropped leave gaps on either side.
    msg = None
    while True:
        if pending is None:
            entry = next(log_iter, None)
            if entry is None:
                break
            raw_count, pending = entry
            logged_count += 1
        have = key(t.get("frame") for t in pending["tools"])
        if want is None or have is None or have == want:
            msg, pending = pending, None
            break
        if have > want:
            break  # this reply's frame was not logged
        unmatched_log += 1  # a logged frame the client did not read: checked below by count
        pending = None
    if msg is None:
        not_logged += 1
        continue
    compared_replies += 1
    by_handle = {int(t["handle"], 16): t for t in msg["tools"]}
    q_tol, t_tol = (0.6e-4, 0.0051) if kind == 1 else (1e-6, 1e-4)
    what = f"reply {k} ({'TX' if kind else 'BX'})"
    if len(by_handle) != len(tools):
        note(f"{what}: {len(tools)} tools read, {len(by_handle)} logged")
    for h, status, frame, *v in tools:
        t = by_handle.get(h)
        if t is None:
            note(f"{what} handle {h:02X}: not in the logged frame")
        elif t.get("status") != STATUS[status]:
            note(f"{what} handle {h:02X}: status {STATUS[status]} vs logged {t.get('status')}")
        elif t.get("frame") is not None and t.get("frame") != frame:
            note(f"{what} handle {h:02X}: frame {frame} vs logged {t.get('frame')}")
        elif status == 0:
            dq = max(abs(a - b) for a, b in zip(v[:4], t["q"]))
            dt = max(abs(a - b) for a, b in zip(v[4:7], t["t"]))
            if not (dq <= q_tol and dt <= t_tol):
                note(f"{what} handle {h:02X}: |dq| {dq:.2e}, |dt| {dt:.2e} mm")
            compared += 1
            if t.get("corrected"):
                corrected += 1
            else:
                reasons[t.get("reason")] = reasons.get(t.get("reason"), 0) + 1
for entry in log_iter:
    raw_count = entry[0]
    logged_count += 1
    unmatched_log += 1
if pending is not None:
    unmatched_log += 1
raw_count = raw_seen[0]
check_s = time.monotonic() - started
chunks = None
try:
    with open(f"{out}/proxy.mcap", "rb") as f:
        chunks = len(make_reader(f).get_summary().chunk_indexes)
except Exception as e:  # a log without its summary section: reported, not fatal here
    print(f"soak: no MCAP summary in the log ({e})", file=sys.stderr)

errors = client.get("errors", {})
if errors:
    failures.append(f"ndicapi errors: {errors}")
if mismatches:
    failures.append(f"{mismatches} tool samples differ from /aurora/corrected: {examples}")
dropped = proxy.get("log_dropped")
if unmatched_log:
    failures.append(f"{unmatched_log} logged frames match no reply the client read")
if not_logged and not dropped:
    failures.append(f"{not_logged} replies the client read are not in the log, yet no record was dropped")
if dropped == 0 and raw_count != logged_count:
    failures.append(f"{raw_count} /aurora/frames messages but {logged_count} /aurora/corrected")
if compared_replies == 0:
    failures.append("no reply compared")
if proxy.get("bad_crc_replies"):
    failures.append(f"the proxy saw {proxy['bad_crc_replies']} replies with a bad CRC")
if proxy.get("log_dropped") is None:
    failures.append("no proxy summary (did it exit cleanly?)")

rss = [r for r in client.get("rss", []) if r[1] is not None]
rss_report = {}
if len(rss) >= 3:
    duration = rss[-1][0]
    warm = [r for r in rss if r[0] <= 0.1 * duration] or rss[:1]
    after = [r for r in rss if r[0] > 0.1 * duration] or rss[-1:]
    base = warm[-1][1]
    peak = max(r[1] for r in after)
    # Least-squares slope over the samples after the warm-up (kB per minute).
    n = len(after)
    mt = sum(r[0] for r in after) / n
    mr = sum(r[1] for r in after) / n
    var = sum((r[0] - mt) ** 2 for r in after)
    slope = 60 * sum((r[0] - mt) * (r[1] - mr) for r in after) / var if var > 0 else 0.0
    rss_report = {"start_kb": rss[0][1], "after_warmup_kb": base, "max_after_warmup_kb": peak,
                  "end_kb": rss[-1][1], "growth_kb": peak - base, "slope_kb_per_min": round(slope, 1),
                  "samples": len(rss), "sim_end_kb": rss[-1][2]}
    if peak - base > rss_slack:
        failures.append(f"proxy RSS grew by {peak - base} kB after the warm-up (slack {rss_slack} kB)")
else:
    failures.append("too few RSS samples")

summary = {
    "commit": commit,
    "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    "cpus": os.cpu_count(), "loadavg": os.getloadavg(),
    "seconds": round(client.get("seconds", 0), 1), "replies": client.get("replies"),
    "bx": client.get("bx"), "tx": client.get("tx"),
    "replies_per_s": round(client.get("replies", 0) / max(client.get("seconds", 1), 1e-9), 1),
    "handles": [f"{h:02X}" for h in client.get("handles", [])],
    "ndicapi_errors": errors, "logged_raw": raw_count, "logged_corrected": logged_count,
    "replies_compared": compared_replies, "replies_not_logged": not_logged,
    "tool_samples_compared": compared, "corrected": corrected, "passed_raw": reasons,
    "mismatches": mismatches, "proxy": proxy, "rss": rss_report,
    "log_bytes": os.path.getsize(f"{out}/proxy.mcap"), "log_chunks": chunks,
    "check_seconds": round(check_s, 1),
    "failures": failures,
}
json.dump(summary, open(f"{out}/summary.json", "w"), indent=1)
a = proxy.get("added_us", {})
print(f"soak {summary['seconds']} s at commit {commit[:12]}: {summary['replies']} replies "
      f"({summary['bx']} BX, {summary['tx']} TX; {summary['replies_per_s']}/s), handles "
      f"{' '.join(summary['handles'])}")
print(f"  ndicapi errors (bad CRC included): {sum(errors.values()) if errors else 0}; proxy bad-CRC replies: "
      f"{proxy.get('bad_crc_replies')}")
print(f"  logged: {raw_count} /aurora/frames, {logged_count} /aurora/corrected; replies compared "
      f"with their logged frame: {compared_replies}, not in the log (records dropped): {not_logged}")
print(f"  ok tool samples compared with /aurora/corrected: {compared}, mismatches: {mismatches}; "
      f"corrected {corrected}, passed raw {reasons}")
written = proxy.get("log_written") or 0
share = f" = {100 * dropped / (written + dropped):.1f} %" if dropped and written + dropped else ""
print(f"  log records: {written} written, {dropped} dropped{share}"
      f"{' (the logger could not keep up; counted, forwarding never waited)' if dropped else ''}; "
      f"log {summary['log_bytes'] / 1e6:.0f} MB in {chunks} chunks")
print(f"  proxy added latency per reply (µs): p50 {a.get('p50')} p99 {a.get('p99')} max {a.get('max')}")
if rss_report:
    print(f"  proxy RSS (kB): start {rss_report['start_kb']}, after warm-up {rss_report['after_warmup_kb']}, "
          f"max after {rss_report['max_after_warmup_kb']}, end {rss_report['end_kb']} "
          f"(growth {rss_report['growth_kb']} kB, slope {rss_report['slope_kb_per_min']} kB/min)")
print("  PASS" if not failures else "  FAIL: " + "; ".join(failures))
sys.exit(1 if failures else 0)
EOF
# Offline: `emcal correct` of the proxy's own log gives its /aurora/corrected byte for byte
# (unpaired messages allowed only where the log queue dropped records).
allow=()
if grep -qE "^log records: [0-9]+ written, [1-9][0-9]* dropped" "$dir/proxy.out" 2>/dev/null; then
    allow=(--allow-unpaired)
fi
offline_status=0
"$emcal" correct "$dir/proxy.mcap" --calib "$dir/calib.json" --out "$dir/offline.mcap" > /dev/null \
    && "$py" "$root/benches/cmp_corrected.py" "$dir/proxy.mcap" "$dir/offline.mcap" "${allow[@]}" \
    || offline_status=$?
rm -f "$dir/offline.mcap"
if [[ "$offline_status" != 0 ]]; then
    echo "  FAIL: the proxy's corrections differ from offline emcal correct of its log" >&2
    check_status=1
fi
if [[ "$keep" == 1 ]]; then echo "soak: files kept in $dir (summary.json)" >&2; fi
exit "$check_status"
