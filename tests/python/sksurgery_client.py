#!/usr/bin/env python3
"""scikit-surgerynditracker as its users run it, twice in a row on the same link.

Usage: sksurgery_client.py LINK [N]

Each session: NDITracker({"tracker type": "aurora", "serial port": LINK, "use quaternions": True}),
start_tracking, get_frame() N times, stop_tracking, close. The library leaves the device at 115200
(it never sends COMM 00000), so the second session's probe at 9600 fails and goes through the
reset path (break, RESETBE6F). Prints one JSON object: per session the tool descriptions and every
frame (port handles, frame numbers, quaternion + position rows, quality), and the session's time.
"""

import json
import math
import sys
import time

from sksurgerynditracker.nditracker import NDITracker


def clean(x):
    x = float(x)
    return None if math.isnan(x) else x


def session(link, n):
    t0 = time.time()
    tracker = NDITracker({"tracker type": "aurora", "serial port": link, "use quaternions": True})
    connect_s = time.time() - t0
    handles, descriptions = tracker.get_tool_descriptions()
    tracker.start_tracking()
    frames = []
    for _ in range(n):
        port_handles, time_stamps, frame_numbers, tracking, quality = tracker.get_frame()
        frames.append({
            "port_handles": [int(h) for h in port_handles],
            "time_stamps": [float(t) for t in time_stamps],
            "frame_numbers": [int(f) for f in frame_numbers],
            "tracking": [[clean(v) for v in row.reshape(-1)] for row in tracking],
            "shapes": [list(row.shape) for row in tracking],
            "quality": [clean(q) for q in quality],
        })
        time.sleep(0.02)
    tracker.stop_tracking()
    tracker.close()
    return {
        "handles": [int(h) for h in handles],
        "descriptions": [str(d) for d in descriptions],
        "connect_s": connect_s,
        "frames": frames,
    }


def main():
    link = sys.argv[1]
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    out = {"sessions": [session(link, n), session(link, n)]}
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
