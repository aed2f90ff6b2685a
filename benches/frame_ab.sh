#!/usr/bin/env bash
# A/B of two builds of the per-frame criterion bench (`benches/frame.rs`, issue 10): the two bench
# binaries alternated (before, after, before, after, ...), ROUNDS rounds each, the load average
# printed before and after each run, criterion's estimate per benchmark. docs/performance.md
# quotes it. Build each binary in its tree with `cargo bench --profile release --bench frame
# --no-run` and copy the executable it names (target/release/deps/frame-*) aside.
#
# Usage: benches/frame_ab.sh BEFORE_BIN AFTER_BIN [REGEX] [ROUNDS]
set -euo pipefail
before=$1 after=$2
re=${3:-'^frame/correct/(bernstein-deg4|kdtree|bernstein-deg8|bernstein-deg4-axis2)$|^frame/rewrite/bx-8tools$|^relay/bx-(1|8)$'}
rounds=${4:-2}
d=$(mktemp -d -t emcal-frame-ab-XXXXXX)
trap 'rm -rf "$d"' EXIT
cd "$d"
for round in $(seq "$rounds"); do
    for which in before after; do
        bin=$before
        [[ $which == after ]] && bin=$after
        echo "== $which, round $round, load $(cut -d' ' -f1-3 /proc/loadavg)"
        # A filtered-out relay group fails the bench's closing assertions after the timed ones:
        # only the estimates are kept.
        "$bin" --bench --warm-up-time 1 --measurement-time 3 --noplot "$re" 2>&1 |
            grep -E '^[a-z]+/|time:' | grep -v '%' | grep -v '^Benchmarking' || true
        echo "   load after: $(cut -d' ' -f1-3 /proc/loadavg)"
    done
done
