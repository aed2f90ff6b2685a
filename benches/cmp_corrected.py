"""Compares the proxy's /aurora/corrected with offline `emcal correct` of the same log.

Usage: python benches/cmp_corrected.py PROXY.mcap OFFLINE.mcap [--allow-unpaired]

Walks both logs' /aurora/corrected messages in log_time order and compares every pair with the
same log_time byte for byte (the JSON the proxy wrote against the JSON `emcal correct` wrote from
the raw frames of the proxy's own log). A message in one log only is "unpaired": the proxy's log
queue drops records rather than slow the wire when its writer is starved (`--rate max`), and a
dropped raw frame has no offline correction, a dropped corrected one no proxy record. Exit 1 if any
pair differs, or if any message is unpaired without --allow-unpaired.
"""
import sys
from mcap.reader import make_reader


def corrected(path):
    with open(path, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/aurora/corrected"]):
            yield m.log_time, bytes(m.data)


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    allow_unpaired = "--allow-unpaired" in sys.argv
    a, b = corrected(args[0]), corrected(args[1])
    x, y = next(a, None), next(b, None)
    pairs = differ = unpaired = 0
    while x is not None or y is not None:
        if y is None or (x is not None and x[0] < y[0]):
            unpaired += 1
            x = next(a, None)
        elif x is None or y[0] < x[0]:
            unpaired += 1
            y = next(b, None)
        else:
            pairs += 1
            if x[1] != y[1]:
                differ += 1
                if differ <= 3:
                    print(f"log_time {x[0]}: proxy {x[1][:160]!r} offline {y[1][:160]!r}")
            x, y = next(a, None), next(b, None)
    print(f"offline correction: {pairs} /aurora/corrected pairs compared, {differ} differ, "
          f"{unpaired} unpaired")
    sys.exit(1 if differ or (unpaired and not allow_unpaired) else 0)


if __name__ == "__main__":
    main()
