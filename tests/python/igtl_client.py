#!/usr/bin/env python3
"""An OpenIGTLink client on a TCP socket, framing with pyigtl (written apart from emcal).

Usage:
  igtl_client.py receive HOST PORT SECONDS   connect, print "connected", ask GET_CAPABIL and
                                             GET_STATUS, read until the server closes or SECONDS
                                             pass; print one JSON line with every message, then
                                             "done"
  igtl_client.py stall HOST PORT SECONDS     connect with a small receive buffer, print
                                             "connected", never read; after SECONDS print
                                             "done"
  igtl_client.py hostile HOST PORT KIND      connect, print "connected", send one malformed
                                             message (KIND: bad_size, huge_size, bad_crc), then
                                             read until the server closes (at most 5 s); print
                                             {"closed": true|false, "after_s": x}, then "done"

Headers and bodies are parsed by pyigtl's MessageBase.parse_header / unpack; CRCs are checked with
pyigtl's CRC64. Every message records the header's raw seconds and fraction (the timestamp to the
nanosecond) and the host time it was read. Run by tests/igtl_proxy.rs.
"""

import json
import socket
import struct
import sys
import time

import pyigtl
from pyigtl import messages
from pyigtl.messages import MessageBase

from igtl_pyigtl import EmptyMessage, create


def recv_exact(sock, n, deadline):
    data = b""
    while len(data) < n:
        sock.settimeout(max(0.01, deadline - time.time()))
        try:
            chunk = sock.recv(n - len(data))
        except socket.timeout:
            return None
        if not chunk:
            return None
        data += chunk
    return data


def receive(host, port, seconds):
    sock = socket.create_connection((host, port))
    print("connected", flush=True)
    for kind in ("GET_CAPABIL", "GET_STATUS"):
        q = EmptyMessage(kind, device_name="emcal-test")
        sock.sendall(q.pack())
    deadline = time.time() + seconds
    out = []
    while time.time() < deadline:
        head = recv_exact(sock, MessageBase.IGTL_HEADER_SIZE, deadline)
        if head is None:
            break
        fields = MessageBase.parse_header(head)
        s, f, _, crc = struct.unpack("> I I Q Q", head[34:58])
        body = recv_exact(sock, fields["body_size"], deadline + 1.0)
        if body is None:
            break
        received = time.time_ns()
        msg = create(fields["message_type"])
        msg.unpack(fields, body)
        m = {
            "type": msg.message_type,
            "device": msg.device_name,
            "header_version": msg.header_version,
            "seconds": s,
            "fraction": f,
            "crc_ok": messages.CRC64(body) == crc,
            "received_ns": received,
        }
        if isinstance(msg, pyigtl.TransformMessage):
            m["matrix"] = [[float(v) for v in row] for row in msg.matrix]
        elif msg.message_type == "CAPABILITY":
            m["types"] = msg.types
        elif msg.message_type == "STATUS":
            m["code"] = msg.code
        out.append(m)
    print(json.dumps({"messages": out}))
    print("done", flush=True)


def stall(host, port, seconds):
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, port))
    print("connected", flush=True)
    time.sleep(seconds)
    print("done", flush=True)
    sock.close()


def hostile(host, port, kind):
    sock = socket.create_connection((host, port))
    print("connected", flush=True)
    good = EmptyMessage("GET_STATUS", device_name="hostile").pack()
    if kind == "bad_crc":
        bad = bytearray(pyigtl.TransformMessage([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                                                device_name="Hostile").pack())
        bad[-1] ^= 0xFF
        bad = bytes(bad)
    elif kind == "huge_size":
        bad = good[:42] + struct.pack("> Q", 1 << 62) + good[50:]
    elif kind == "bad_size":
        # A TRANSFORM whose body is 10 bytes (a transform has 48), with a right CRC.
        body = b"\x00" * 10
        bad = good[:2] + b"TRANSFORM".ljust(12, b"\0") + good[14:42] + struct.pack("> Q Q", 10, messages.CRC64(body)) + body
    else:
        sys.exit(f"unknown kind {kind}")
    started = time.time()
    sock.sendall(bad)
    closed = False
    deadline = started + 5.0
    while time.time() < deadline:
        sock.settimeout(max(0.01, deadline - time.time()))
        try:
            chunk = sock.recv(65536)
        except socket.timeout:
            break
        except ConnectionResetError:
            closed = True
            break
        if not chunk:
            closed = True
            break
    print(json.dumps({"closed": closed, "after_s": time.time() - started}))
    print("done", flush=True)


def main():
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    mode, host, port, arg = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    if mode == "receive":
        receive(host, port, float(arg))
    elif mode == "stall":
        stall(host, port, float(arg))
    elif mode == "hostile":
        hostile(host, port, arg)
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()
