#!/usr/bin/env python3
"""Instructions per call of functions in a callgrind profile of the frame bench (issue 10,
docs/performance.md quotes it).

Usage: benches/callgrind_percall.py OUT NAME...

OUT is from `valgrind --tool=callgrind --callgrind-out-file=OUT BENCH --bench --profile-time 1
'^GROUP/NAME$'` (BENCH the executable `cargo bench --profile release --bench frame --no-run`
names). For each NAME (a substring of a function's `file:function`, e.g.
`Relay::on_device_bytes`, `Corrector::correct_ndi`) it prints the function's inclusive
instructions over all its calls divided by the calls: the sum over the calling lines
`> NAME (Nx)` of `callgrind_annotate --tree=calling --inclusive=yes OUT`."""
import re
import subprocess
import sys

if len(sys.argv) < 3:
    sys.exit(__doc__)
text = subprocess.run(
    ["callgrind_annotate", "--threshold=100", "--tree=calling", "--inclusive=yes", sys.argv[1]],
    capture_output=True, text=True, check=True,
).stdout
call = re.compile(r"^\s*([\d,]+) \([ \d.]+%\)\s+>\s+(.+?) \(([\d,]+)x\)")
for name in sys.argv[2:]:
    total = calls = 0
    for line in text.splitlines():
        m = call.match(line)
        if m and name in m.group(2):
            total += int(m.group(1).replace(",", ""))
            calls += int(m.group(3).replace(",", ""))
    per = f"{total / calls:.1f}" if calls else "-"
    print(f"{name}: {total} instructions / {calls} calls = {per} per call")
