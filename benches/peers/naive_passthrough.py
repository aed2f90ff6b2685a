#!/usr/bin/env python3
"""A naive serial pass-through, the yardstick for what `emcal proxy` adds to a round trip.

Usage: naive_passthrough.py DEVICE LINK

Opens DEVICE (a tty, e.g. `emcal sim --link`'s pty) raw, makes a pseudo-terminal whose slave is
published at LINK (a symlink), prints `ready LINK` and then copies bytes both ways with one
`select` loop: whatever one side gives is written to the other at once, unparsed, unlogged. It
knows nothing of the protocol (no break, no CRC), which is the point: it is the least work a
process in the middle of the line can do. The one thing it must do for a client to work at all:
when the client changes its line speed (after `COMM`), the device side follows, checked once per
wake-up (the virtual Aurora, like a cable, drops bytes sent at the wrong rate). SIGINT or SIGTERM ends it. Used by
benches/proxy_latency.py (configuration `naive`).
"""

import os
import select
import signal
import sys
import termios
import tty


def raw(fd):
    tty.setraw(fd, termios.TCSANOW)


def follow_speed(client, device, last):
    """Sets the device side to the client side's speed when it changed; returns the speed."""
    speed = termios.tcgetattr(client)[4]
    if speed != last:
        attrs = termios.tcgetattr(device)
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(device, termios.TCSANOW, attrs)
    return speed


def write_all(fd, data):
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def main():
    if len(sys.argv) != 3:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    device_path, link = sys.argv[1], sys.argv[2]
    dev = os.open(device_path, os.O_RDWR | os.O_NOCTTY)
    raw(dev)
    master, slave = os.openpty()
    raw(slave)
    # Keep the slave open here too, so that a client closing it does not end the master.
    name = os.ttyname(slave)
    tmp = link + ".tmp"
    if os.path.lexists(tmp):
        os.unlink(tmp)
    os.symlink(name, tmp)
    os.replace(tmp, link)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(True))
    print(f"ready {link}", flush=True)
    speed = None
    try:
        while not stop:
            try:
                ready, _, _ = select.select([dev, master], [], [], 0.5)
            except InterruptedError:
                continue
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    data = b""
                if data and fd == master:
                    speed = follow_speed(slave, dev, speed)
                if data:
                    write_all(master if fd == dev else dev, data)
    finally:
        if os.path.islink(link) and os.readlink(link) == name:
            os.unlink(link)
    return 0


if __name__ == "__main__":
    sys.exit(main())
