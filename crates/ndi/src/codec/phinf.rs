//! `PHINF <ph><opt>`: port handle information (ndi-protocol.md §3). The reply holds one block per
//! requested option bit, in bit order; this crate decodes options 0x0001 (tool information),
//! 0x0004 (part number) and 0x0020 (physical location), and the `UNOCCUPIED` reply.

use super::{Cursor, ascii_text, finish_ascii, fixed_str, push_hex};
use crate::error::{Error, Result};

/// Option 0x0001: tool information (33 characters).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ToolInfo {
    /// Tool type: main type (2), number of switches (1), number of LEDs (1), reserved (2), subtype (2).
    pub tool_type: [u8; 8],
    /// Manufacturer ID.
    pub manufacturer: [u8; 12],
    /// Tool revision.
    pub revision: [u8; 3],
    /// Serial number (8 hex digits).
    pub serial: u32,
    /// Port status (2 hex digits).
    pub port_status: u8,
}

/// Option 0x0020: physical location (14 characters).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Location {
    /// System control unit serial number.
    pub scu_serial: [u8; 8],
    /// Reserved (2 characters).
    pub reserved: [u8; 2],
    /// Port, `01`–`04` on an Aurora.
    pub port: [u8; 2],
    /// Channel, `00` or `01` (dual 5DOF).
    pub channel: [u8; 2],
}

/// The blocks of a PHINF reply; a block is present exactly when its option bit was requested.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Phinf {
    /// Option 0x0001.
    pub tool_info: Option<ToolInfo>,
    /// Option 0x0004: part number (20 characters).
    pub part_number: Option<[u8; 20]>,
    /// Option 0x0020.
    pub location: Option<Location>,
}

/// A PHINF reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PhinfReply {
    /// `UNOCCUPIED`: no tool on the handle.
    Unoccupied,
    /// The requested blocks.
    Info(Phinf),
}

/// Option bits this crate decodes.
pub const SUPPORTED_OPTIONS: u16 = 0x0001 | 0x0004 | 0x0020;

impl Phinf {
    /// The option bits whose blocks are present.
    pub fn options(&self) -> u16 {
        let mut o = 0;
        if self.tool_info.is_some() {
            o |= 0x0001;
        }
        if self.part_number.is_some() {
            o |= 0x0004;
        }
        if self.location.is_some() {
            o |= 0x0020;
        }
        o
    }
}

impl ToolInfo {
    /// The tool type as text.
    pub fn tool_type_str(&self) -> &str {
        fixed_str(&self.tool_type)
    }
    /// The manufacturer as text.
    pub fn manufacturer_str(&self) -> &str {
        fixed_str(&self.manufacturer)
    }
}

impl PhinfReply {
    /// Append the complete reply.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        let start = out.len();
        match self {
            PhinfReply::Unoccupied => out.extend_from_slice(b"UNOCCUPIED"),
            PhinfReply::Info(p) => {
                if let Some(t) = &p.tool_info {
                    check_printable(&t.tool_type)?;
                    check_printable(&t.manufacturer)?;
                    check_printable(&t.revision)?;
                    out.extend_from_slice(&t.tool_type);
                    out.extend_from_slice(&t.manufacturer);
                    out.extend_from_slice(&t.revision);
                    push_hex(out, t.serial, 8);
                    push_hex(out, u32::from(t.port_status), 2);
                }
                if let Some(n) = &p.part_number {
                    check_printable(n)?;
                    out.extend_from_slice(n);
                }
                if let Some(l) = &p.location {
                    for f in [&l.scu_serial[..], &l.reserved, &l.port, &l.channel] {
                        check_printable(f)?;
                        out.extend_from_slice(f);
                    }
                }
            }
        }
        finish_ascii(out, start);
        Ok(())
    }

    /// The complete reply as a new vector.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut v = Vec::new();
        self.encode(&mut v)?;
        Ok(v)
    }

    /// Decode a reply to `PHINF` with reply option bits `options`.
    pub fn decode(bytes: &[u8], options: u16) -> Result<Self> {
        let text = ascii_text(bytes)?;
        if text == b"UNOCCUPIED" {
            return Ok(PhinfReply::Unoccupied);
        }
        if options & !SUPPORTED_OPTIONS != 0 {
            return Err(Error::UnsupportedOption(options & !SUPPORTED_OPTIONS));
        }
        let mut c = Cursor::new(text);
        let mut p = Phinf::default();
        if options & 0x0001 != 0 {
            p.tool_info = Some(ToolInfo {
                tool_type: c.printable()?,
                manufacturer: c.printable()?,
                revision: c.printable()?,
                serial: c.hex(8)?,
                // Two hex digits fit a u8.
                port_status: c.hex(2)? as u8,
            });
        }
        if options & 0x0004 != 0 {
            p.part_number = Some(c.printable()?);
        }
        if options & 0x0020 != 0 {
            p.location = Some(Location {
                scu_serial: c.printable()?,
                reserved: c.printable()?,
                port: c.printable()?,
                channel: c.printable()?,
            });
        }
        c.end()?;
        Ok(PhinfReply::Info(p))
    }
}

fn check_printable(field: &[u8]) -> Result<()> {
    match field
        .iter()
        .position(|b| !(b.is_ascii_graphic() || *b == b' '))
    {
        Some(offset) => Err(Error::BadText { offset }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::fixed_text;
    use proptest::prelude::*;

    fn sample() -> Phinf {
        Phinf {
            tool_info: Some(ToolInfo {
                tool_type: fixed_text("0A000000"),
                manufacturer: fixed_text("NDI"),
                revision: fixed_text("001"),
                serial: 0x3A5B_00C1,
                port_status: 0x31,
            }),
            part_number: Some(fixed_text("610029")),
            location: Some(Location {
                scu_serial: fixed_text("3426B21C"),
                reserved: fixed_text("00"),
                port: fixed_text("02"),
                channel: fixed_text("01"),
            }),
        }
    }

    #[test]
    fn options_and_layout() {
        let p = sample();
        let bytes = PhinfReply::Info(p).to_bytes().unwrap();
        assert_eq!(bytes.len(), 33 + 20 + 14 + 5);
        assert_eq!(&bytes[..33], b"0A000000NDI         0013A5B00C131");
        assert_eq!(PhinfReply::decode(&bytes, 0x0025), Ok(PhinfReply::Info(p)));
        let only_tool = Phinf {
            tool_info: p.tool_info,
            ..Phinf::default()
        };
        let b = PhinfReply::Info(only_tool).to_bytes().unwrap();
        assert_eq!(
            PhinfReply::decode(&b, 0x0001),
            Ok(PhinfReply::Info(only_tool))
        );
        // Wrong option for the text: length mismatch.
        assert!(PhinfReply::decode(&b, 0x0021).is_err());
        let loc = Phinf {
            tool_info: p.tool_info,
            location: p.location,
            ..Phinf::default()
        };
        let b = PhinfReply::Info(loc).to_bytes().unwrap();
        assert_eq!(PhinfReply::decode(&b, 0x0021), Ok(PhinfReply::Info(loc)));
        assert_eq!(
            PhinfReply::decode(&b, 0x0003),
            Err(Error::UnsupportedOption(0x0002))
        );
        let u = PhinfReply::Unoccupied.to_bytes().unwrap();
        assert_eq!(PhinfReply::decode(&u, 0x0001), Ok(PhinfReply::Unoccupied));
        assert_eq!(sample().options(), 0x0025);
        assert_eq!(
            sample().tool_info.unwrap().manufacturer_str().trim_end(),
            "NDI"
        );
    }

    proptest! {
        #[test]
        fn round_trip(
            tool in proptest::option::of(("[ -~]{8}", "[ -~]{12}", "[ -~]{3}", any::<u32>(), any::<u8>())),
            part in proptest::option::of("[ -~]{20}"),
            loc in proptest::option::of("[ -~]{14}"),
        ) {
            let p = Phinf {
                tool_info: tool.map(|(a, b, c, serial, port_status)| ToolInfo {
                    tool_type: fixed_text(&a), manufacturer: fixed_text(&b), revision: fixed_text(&c), serial, port_status,
                }),
                part_number: part.map(|s| fixed_text(&s)),
                location: loc.map(|s| Location {
                    scu_serial: fixed_text(&s[..8]), reserved: fixed_text(&s[8..10]),
                    port: fixed_text(&s[10..12]), channel: fixed_text(&s[12..]),
                }),
            };
            let bytes = PhinfReply::Info(p).to_bytes().unwrap();
            let back = PhinfReply::decode(&bytes, p.options()).unwrap();
            // UNOCCUPIED is ambiguous only for a 10-character part-number-only reply, which is 20 long.
            prop_assert_eq!(back, PhinfReply::Info(p));
            prop_assert_eq!(back.to_bytes().unwrap(), bytes);
        }
    }
}
