#!/usr/bin/env python3
"""OpenIGTLink messages through pyigtl, an implementation written apart from emcal.

Usage:
  igtl_pyigtl.py decode IN.bin      read messages emcal-igtl wrote; print one JSON object per line
  igtl_pyigtl.py encode SPEC.json OUT.bin
                                    write the messages SPEC.json describes with pyigtl; print one
                                    JSON object per line with the header fields pyigtl wrote

Framing is pyigtl's throughout: MessageBase.parse_header, MessageBase.unpack (header version 2
extended header and metadata), MessageBase.pack, its CRC64 and its timestamp conversion. pyigtl
does not check CRCs when it receives, so `decode` checks each one with pyigtl's CRC64 and reports
it. pyigtl has no STATUS or CAPABILITY classes; the small subclasses below lay those contents out
from the protocol pages (status.md, capability.md) on top of pyigtl's MessageBase. TRANSFORM and
STRING are pyigtl's own. Run by crates/igtl/tests/pyigtl.rs.
"""

import json
import struct
import sys

import pyigtl
from pyigtl import messages
from pyigtl.messages import MessageBase


class StatusMessage(MessageBase):
    """STATUS: code u16, subcode i64, error name char[20], message (NUL-terminated)."""

    def __init__(self, code=1, subcode=0, error_name="", status_message="", timestamp=None, device_name=None):
        MessageBase.__init__(self, timestamp=timestamp, device_name=device_name)
        self._message_type = "STATUS"
        self.code = code
        self.subcode = subcode
        self.error_name = error_name
        self.status_message = status_message
        self._valid_message = True

    def _pack_content(self):
        out = struct.pack("> H q 20s", self.code, self.subcode, self.error_name.encode("utf8"))
        return out + self.status_message.encode("utf8") + b"\0"

    def _unpack_content(self, content):
        self.code, self.subcode, name = struct.unpack("> H q 20s", content[:30])
        self.error_name = name.split(b"\0", 1)[0].decode("utf8")
        self.status_message = content[30:].split(b"\0", 1)[0].decode("utf8")


class CapabilityMessage(MessageBase):
    """CAPABILITY: type names, char[12] each."""

    def __init__(self, types=(), timestamp=None, device_name=None):
        MessageBase.__init__(self, timestamp=timestamp, device_name=device_name)
        self._message_type = "CAPABILITY"
        self.types = list(types)
        self._valid_message = True

    def _pack_content(self):
        return b"".join(struct.pack("> 12s", t.encode("ascii")) for t in self.types)

    def _unpack_content(self, content):
        self.types = [content[i:i + 12].split(b"\0", 1)[0].decode("ascii") for i in range(0, len(content), 12)]


class EmptyMessage(MessageBase):
    """A query with no content (GET_CAPABIL, GET_STATUS)."""

    def __init__(self, message_type="GET_CAPABIL", timestamp=None, device_name=None):
        MessageBase.__init__(self, timestamp=timestamp, device_name=device_name)
        self._message_type = message_type
        self._valid_message = True


def create(message_type):
    msg = MessageBase.create_message(message_type)
    if msg is not None:
        return msg
    if message_type == "STATUS":
        return StatusMessage()
    if message_type == "CAPABILITY":
        return CapabilityMessage()
    return EmptyMessage(message_type)


def decode(path):
    data = open(path, "rb").read()
    at = 0
    while at < len(data):
        if len(data) - at < MessageBase.IGTL_HEADER_SIZE:
            raise RuntimeError(f"truncated header at {at}")
        raw_header = data[at:at + MessageBase.IGTL_HEADER_SIZE]
        fields = MessageBase.parse_header(raw_header)
        seconds, frac, _, crc = struct.unpack("> I I Q Q", raw_header[34:58])
        body_start = at + MessageBase.IGTL_HEADER_SIZE
        body = data[body_start:body_start + fields["body_size"]]
        if len(body) != fields["body_size"]:
            raise RuntimeError(f"truncated body at {at}")
        msg = create(fields["message_type"])
        msg.unpack(fields, body)
        out = {
            "type": msg.message_type,
            "device": msg.device_name,
            "header_version": msg.header_version,
            "timestamp": msg.timestamp,
            "seconds": seconds,
            "fraction": frac,
            "fraction_ns": messages._igtl_frac_to_nanosec(frac),
            "body_size": fields["body_size"],
            "crc": crc,
            "crc_ok": messages.CRC64(body) == crc,
            "message_id": msg.message_id,
            "metadata": msg.metadata,
        }
        if isinstance(msg, pyigtl.TransformMessage):
            out["matrix"] = [[float(v) for v in row] for row in msg.matrix]
        elif isinstance(msg, StatusMessage):
            out.update(code=msg.code, subcode=msg.subcode, error_name=msg.error_name, message=msg.status_message)
        elif isinstance(msg, CapabilityMessage):
            out["types"] = msg.types
        print(json.dumps(out))
        at = body_start + fields["body_size"]


def encode(spec_path, out_path):
    specs = json.load(open(spec_path))
    with open(out_path, "wb") as out:
        for s in specs:
            ts = s["timestamp_ns"] / 1e9
            kind = s["type"]
            if kind == "TRANSFORM":
                msg = pyigtl.TransformMessage(s["matrix"], timestamp=ts, device_name=s["device"])
            elif kind == "STRING":
                msg = pyigtl.StringMessage(s["string"], timestamp=ts, device_name=s["device"])
            elif kind == "STATUS":
                msg = StatusMessage(s["code"], s["subcode"], s["error_name"], s["message"], timestamp=ts, device_name=s["device"])
            elif kind == "CAPABILITY":
                msg = CapabilityMessage(s["types"], timestamp=ts, device_name=s["device"])
            else:
                msg = EmptyMessage(kind, timestamp=ts, device_name=s["device"])
            msg.header_version = s["header_version"]
            msg.message_id = s.get("message_id", 0)
            msg.metadata = s.get("metadata", {})
            packed = msg.pack()
            out.write(packed)
            seconds, frac = struct.unpack("> I I", packed[34:42])
            ns = s["timestamp_ns"] % 1_000_000_000
            print(json.dumps({
                "seconds": seconds,
                "fraction": frac,
                "fraction_of_ns": messages._igtl_nanosec_to_frac(ns),
                "crc": struct.unpack("> Q", packed[50:58])[0],
                "length": len(packed),
            }))


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "decode":
        decode(sys.argv[2])
    elif len(sys.argv) == 4 and sys.argv[1] == "encode":
        encode(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()
