#!/usr/bin/env python3
"""A plain ndicapi (ndicapy) client, as PLUS Toolkit and other C/Python users drive an Aurora.

Usage: ndicapi_client.py LINK [N]

Probes LINK, opens it, INIT, COMM to 115200 8N1 (`COMM:50000`), finds and initialises every wired
tool (PHSR 02 loop + PINIT, as dual-5DOF ports need), enables them (PHSR 03 + PENA D), TSTART,
reads N BX:0801 replies and N TX:0801 replies with the ndiGetBX*/ndiGetTX* getters, TSTOP, close.
Prints one JSON object on stdout with everything read: handles, and per reply and handle the frame
number, transform (q0 qx qy qz tx ty tz err, or "MISSING"/"DISABLED"), port status and the host
time just after the reply was read. Unmodified library calls only; no knowledge of emcal.
"""

import json
import sys
import time

import ndicapy


def check(dev, what):
    err = ndicapy.ndiGetError(dev)
    if err != ndicapy.NDI_OKAY:
        raise RuntimeError(f"{what}: {ndicapy.ndiErrorString(err)} (0x{err:04x})")


def main():
    link = sys.argv[1]
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 200
    period = float(sys.argv[3]) if len(sys.argv) > 3 else 0.0125
    out = {"link": link}

    t0 = time.time()
    out["probe"] = ndicapy.ndiProbe(link)
    out["probe_s"] = time.time() - t0
    if out["probe"] != ndicapy.NDI_OKAY:
        raise RuntimeError(f"probe failed: {ndicapy.ndiErrorString(out['probe'])}")

    dev = ndicapy.ndiOpen(link)
    if not dev:
        raise RuntimeError(f"ndiOpen({link}) failed")
    ndicapy.ndiCommand(dev, "INIT:")
    check(dev, "INIT")
    ndicapy.ndiCommand(dev, f"COMM:{ndicapy.NDI_115200:d}{ndicapy.NDI_8N1:03d}{ndicapy.NDI_NOHANDSHAKE:d}")
    check(dev, "COMM")
    out["ver0"] = ndicapy.ndiVER(dev, 0)
    check(dev, "VER 0")

    handles = []
    ndicapy.ndiCommand(dev, "PHSR:02")
    count = ndicapy.ndiGetPHSRNumberOfHandles(dev)
    rounds = 0
    while count > 0 and rounds < 10:
        for i in range(count):
            h = ndicapy.ndiGetPHSRHandle(dev, i)
            handles.append(h)
            ndicapy.ndiCommand(dev, f"PINIT:{h:02X}")
            check(dev, f"PINIT {h:02X}")
        ndicapy.ndiCommand(dev, "PHSR:02")
        count = ndicapy.ndiGetPHSRNumberOfHandles(dev)
        rounds += 1
    ndicapy.ndiCommand(dev, "PHSR:03")
    for i in range(ndicapy.ndiGetPHSRNumberOfHandles(dev)):
        h = ndicapy.ndiGetPHSRHandle(dev, i)
        if h not in handles:
            handles.append(h)
        ndicapy.ndiCommand(dev, f"PENA:{h:02X}D")
        check(dev, f"PENA {h:02X}")
    out["handles"] = handles

    ndicapy.ndiCommand(dev, "TSTART:")
    check(dev, "TSTART")
    replies = []
    for kind in ("BX", "TX"):
        get_frame = getattr(ndicapy, f"ndiGet{kind}Frame")
        get_transform = getattr(ndicapy, f"ndiGet{kind}Transform")
        get_port = getattr(ndicapy, f"ndiGet{kind}PortStatus")
        get_system = getattr(ndicapy, f"ndiGet{kind}SystemStatus")
        next_t = time.time()
        for _ in range(n):
            try:
                ndicapy.ndiCommand(dev, f"{kind}:0801")
            except UnicodeDecodeError:
                # The binding returns a binary BX reply decoded as UTF-8 text up to the first NUL
                # (ndi-protocol.md §4.1, ndicapi quirks); the C library has parsed the reply
                # already, and the getters below read it.
                if kind != "BX":
                    raise
            check(dev, kind)
            t = time.time()
            tools = []
            for h in handles:
                b = bytes([h])
                tr = get_transform(dev, b)
                tools.append({
                    "handle": h,
                    "frame": get_frame(dev, b),
                    "transform": tr if isinstance(tr, str) else list(tr),
                    "port_status": get_port(dev, b),
                })
            replies.append({"cmd": kind, "t": t, "system_status": get_system(dev), "tools": tools})
            next_t += period
            delay = next_t - time.time()
            if delay > 0:
                time.sleep(delay)
    out["replies"] = replies
    ndicapy.ndiCommand(dev, "TSTOP:")
    check(dev, "TSTOP")
    ndicapy.ndiClose(dev)
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
