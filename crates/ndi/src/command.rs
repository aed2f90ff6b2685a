//! Commands from a client (host → device): framing, parsing, encoding, typed parameters.
//!
//! Two forms exist (ndi-protocol.md §1.1): `CMD:params` followed by a 4-hex-digit CRC over everything
//! from the first letter up to the CRC, and `CMD params` with no CRC. Both end in CR. Commands are not
//! case-sensitive; the name is the leading run of `[A-Za-z0-9]`, upper-cased.

use std::ops::Range;

use crate::crc::crc16;
use crate::error::{Error, Result};
use crate::hex::{parse_hex, write_hex};
use crate::reply::ReplyExpectation;
use crate::rewrite::RewriteFormat;

/// How a command was written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandForm {
    /// `CMD:params<CRC>`. `crc_ok` tells whether the 4 hex digits at the end match; `sent` is the CRC
    /// read from the command (None if the last 4 characters are not hex or missing), `computed` the CRC
    /// over the name, colon and parameters.
    Colon {
        /// Whether the sent CRC matches.
        crc_ok: bool,
        /// The CRC the command carries.
        sent: Option<u16>,
        /// The CRC over the bytes before it.
        computed: u16,
    },
    /// `CMD params` (a space after the name, no CRC).
    Space,
    /// `CMD` alone, followed directly by CR (no parameters, no CRC).
    Bare,
}

/// A parsed command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Command {
    /// The name, upper-case (`BX`, `PINIT`, ...).
    pub name: String,
    /// The parameter text as sent (case kept, CRC and CR removed).
    pub params: String,
    /// The form it was written in.
    pub form: CommandForm,
}

impl Command {
    /// `Ok` unless the command is in colon form with a missing or wrong CRC
    /// ([`Error::BadCrc`] with the sent and computed values, or [`Error::MissingCrc`]).
    pub fn check_crc(&self) -> Result<()> {
        match self.form {
            CommandForm::Colon { crc_ok: true, .. } | CommandForm::Space | CommandForm::Bare => {
                Ok(())
            }
            CommandForm::Colon {
                sent: Some(expected),
                computed,
                ..
            } => Err(Error::BadCrc { expected, computed }),
            CommandForm::Colon { sent: None, .. } => Err(Error::MissingCrc {
                name: self.name.clone(),
            }),
        }
    }

    /// The parameter characters in `range` (byte offsets into [`Command::params`]).
    pub fn param_str(&self, range: Range<usize>) -> Result<&str> {
        self.params.get(range.clone()).ok_or(Error::Truncated {
            need: range.end,
            have: self.params.len(),
        })
    }

    /// Parameter characters `range` read as hexadecimal (either case) into a `u8`.
    pub fn param_hex_u8(&self, range: Range<usize>) -> Result<u8> {
        let v = self.param_hex_u32(range.clone())?;
        u8::try_from(v).map_err(|_| Error::BadHex {
            offset: range.start,
        })
    }

    /// Parameter characters `range` read as hexadecimal (either case) into a `u16`.
    pub fn param_hex_u16(&self, range: Range<usize>) -> Result<u16> {
        let v = self.param_hex_u32(range.clone())?;
        u16::try_from(v).map_err(|_| Error::BadHex {
            offset: range.start,
        })
    }

    /// Parameter characters `range` (at most 8) read as hexadecimal (either case) into a `u32`.
    pub fn param_hex_u32(&self, range: Range<usize>) -> Result<u32> {
        let s = self.param_str(range.clone())?;
        if s.is_empty() || s.len() > 8 {
            return Err(Error::BadHex {
                offset: range.start,
            });
        }
        parse_hex(s.as_bytes()).ok_or(Error::BadHex {
            offset: range.start,
        })
    }

    /// How the reply to this command is framed: binary-or-ASCII for `BX`, `BX2`, `GETLOG` and `VGET`
    /// (as ndicapi decides), ASCII otherwise.
    pub fn reply_expectation(&self) -> ReplyExpectation {
        expectation_of(self.name.as_bytes())
    }

    /// Which pose rewriting the reply needs: `BX` and `TX` replies carry poses, nothing else does.
    pub fn rewrite_format(&self) -> RewriteFormat {
        format_of(self.name.as_bytes())
    }

    /// The reply option of `BX`/`TX` (4 hex digits; 0x0001 when none is given).
    pub fn reply_option(&self) -> Result<u16> {
        if self.params.is_empty() {
            Ok(0x0001)
        } else {
            if self.params.len() != 4 {
                return Err(Error::BadParameter {
                    what: "reply option (4 hex digits)",
                    value: self.params.clone(),
                });
            }
            self.param_hex_u16(0..4)
        }
    }

    /// COMM's five parameter characters (`COMM 50000` → 115200 8N1, no handshake).
    pub fn comm_settings(&self) -> Result<CommSettings> {
        CommSettings::parse(&self.params)
    }
}

/// Commands whose reply may be binary (as ndicapi decides).
const BINARY_REPLY: [&[u8]; 4] = [b"BX", b"BX2", b"GETLOG", b"VGET"];

fn expectation_of(name: &[u8]) -> ReplyExpectation {
    if BINARY_REPLY.iter().any(|n| name.eq_ignore_ascii_case(n)) {
        ReplyExpectation::Binary
    } else {
        ReplyExpectation::Ascii
    }
}

fn format_of(name: &[u8]) -> RewriteFormat {
    if name.eq_ignore_ascii_case(b"BX") {
        RewriteFormat::Bx
    } else if name.eq_ignore_ascii_case(b"TX") {
        RewriteFormat::Tx
    } else {
        RewriteFormat::Passthrough
    }
}

/// The length of a command's name: the leading run of `[A-Za-z0-9]`.
fn name_len(bytes: &[u8]) -> usize {
    bytes
        .iter()
        .take_while(|b| b.is_ascii_alphanumeric())
        .count()
}

/// `COMM:00000` with its CRC: back to 9600 8N1 at the device's current rate.
pub const COMM_DEFAULT: [u8; 15] = crate::crc::with_crc(b"COMM:00000");
/// `RESET:0` with its CRC: a soft reset (its `OKAY` comes at 9600).
pub const SOFT_RESET: [u8; 12] = crate::crc::with_crc(b"RESET:0");

/// A command's name and what follows it, borrowed and unchecked, for per-command paths that must not
/// allocate (the proxy classifies every command it forwards). The name follows the rule of
/// [`parse_command`] (the leading `[A-Za-z0-9]` run, any case); `params` is everything after the one
/// separator character (`:` or space), CRC and CR included.
///
/// ```
/// use emcal_ndi::{Baud, CommandHead, ReplyExpectation};
/// let c = CommandHead::of(b"comm 50000\r");
/// assert!(c.is("COMM"));
/// assert_eq!(c.comm_baud(), Some(Baud::B115200));
/// assert_eq!(CommandHead::of(b"BX:080100EC\r").reply_expectation(), ReplyExpectation::Binary);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandHead<'a> {
    /// The name as sent (any case).
    pub name: &'a [u8],
    /// The bytes after the separator (empty for a bare command).
    pub params: &'a [u8],
}

impl<'a> CommandHead<'a> {
    /// Split a command (with or without its CR).
    pub fn of(bytes: &'a [u8]) -> Self {
        let n = name_len(bytes);
        CommandHead {
            name: bytes.get(..n).unwrap_or_default(),
            params: bytes.get(n + 1..).unwrap_or_default(),
        }
    }

    /// Whether the name is `name`, ignoring case.
    pub fn is(&self, name: &str) -> bool {
        self.name.eq_ignore_ascii_case(name.as_bytes())
    }

    /// As [`Command::reply_expectation`].
    pub fn reply_expectation(&self) -> ReplyExpectation {
        expectation_of(self.name)
    }

    /// As [`Command::rewrite_format`].
    pub fn rewrite_format(&self) -> RewriteFormat {
        format_of(self.name)
    }

    /// The first parameter character read as a `COMM` baud code (either case), whatever the name.
    pub fn comm_baud(&self) -> Option<Baud> {
        self.params.first().and_then(|&c| Baud::from_code(c))
    }
}

/// Parse one command. `bytes` may end with the CR or not.
///
/// A bad CRC is not an error here (the device answers it with `ERROR04`, so a caller needs the
/// name); see [`Command::check_crc`].
///
/// ```
/// use emcal_ndi::{parse_command, CommandForm};
/// let c = parse_command(b"PINIT:0a0DEA\r").unwrap();
/// assert_eq!(c.name, "PINIT");
/// assert_eq!(c.params, "0a");
/// assert!(matches!(c.form, CommandForm::Colon { crc_ok: true, .. }));
/// assert_eq!(c.param_hex_u8(0..2).unwrap(), 0x0A);
/// ```
pub fn parse_command(bytes: &[u8]) -> Result<Command> {
    let bytes = bytes.strip_suffix(b"\r").unwrap_or(bytes);
    let name_len = name_len(bytes);
    if name_len == 0 {
        return Err(Error::EmptyCommand);
    }
    let name = ascii_upper(&bytes[..name_len]);
    let rest = &bytes[name_len..];
    match rest.first() {
        None => Ok(Command {
            name,
            params: String::new(),
            form: CommandForm::Bare,
        }),
        Some(b' ') => Ok(Command {
            name,
            params: text(&rest[1..], name_len + 1)?,
            form: CommandForm::Space,
        }),
        Some(b':') => {
            let after = &rest[1..];
            let (params, sent, covered) = if after.len() >= 4 {
                let split = after.len() - 4;
                // Four hex digits always fit a u16.
                let sent = parse_hex(&after[split..]).map(|v| v as u16);
                (&after[..split], sent, &bytes[..bytes.len() - 4])
            } else {
                (after, None, bytes)
            };
            let computed = crc16(covered);
            let form = CommandForm::Colon {
                crc_ok: sent == Some(computed),
                sent,
                computed,
            };
            Ok(Command {
                name,
                params: text(params, name_len + 1)?,
                form,
            })
        }
        Some(&byte) => Err(Error::BadCommandSyntax { name, byte }),
    }
}

/// Encode a command: `NAME:params<CRC>\r` when `with_crc`, else `NAME params\r`.
///
/// ```
/// assert_eq!(emcal_ndi::encode_command("BX", "0801", true), b"BX:080100EC\r");
/// assert_eq!(emcal_ndi::encode_command("INIT", "", false), b"INIT \r");
/// ```
pub fn encode_command(name: &str, params: &str, with_crc: bool) -> Vec<u8> {
    let mut out = Vec::with_capacity(name.len() + params.len() + 6);
    out.extend_from_slice(name.as_bytes());
    if with_crc {
        out.push(b':');
        out.extend_from_slice(params.as_bytes());
        let mut hex = [0u8; 4];
        write_hex(&mut hex, u32::from(crc16(&out)));
        out.extend_from_slice(&hex);
    } else {
        out.push(b' ');
        out.extend_from_slice(params.as_bytes());
    }
    out.push(b'\r');
    out
}

fn ascii_upper(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| char::from(b.to_ascii_uppercase()))
        .collect()
}

fn text(bytes: &[u8], base: usize) -> Result<String> {
    match bytes
        .iter()
        .position(|b| !(b.is_ascii_graphic() || *b == b' '))
    {
        Some(i) => Err(Error::BadText { offset: base + i }),
        None => Ok(bytes.iter().map(|&b| char::from(b)).collect()),
    }
}

/// Maximum command length the framer accepts, CR included.
pub const MAX_COMMAND_LEN: usize = 1024;

/// Splits the byte stream from a client into CR-terminated commands. Sans-IO: [`push`](Self::push)
/// bytes as they arrive, then call [`next`](Self::next) until it returns `None`.
///
/// A command longer than the bound ([`MAX_COMMAND_LEN`] by default) yields one
/// [`Error::CommandTooLong`]; its bytes are discarded up to and including the next CR.
#[derive(Debug, Clone)]
pub struct CommandFramer {
    buf: Vec<u8>,
    max: usize,
    discarding: bool,
}

impl Default for CommandFramer {
    fn default() -> Self {
        Self::new()
    }
}

impl CommandFramer {
    /// A framer with the default bound.
    pub fn new() -> Self {
        Self::with_max_len(MAX_COMMAND_LEN)
    }

    /// A framer accepting commands of at most `max` bytes, CR included (at least 1).
    pub fn with_max_len(max: usize) -> Self {
        Self {
            buf: Vec::new(),
            max: max.max(1),
            discarding: false,
        }
    }

    /// Add bytes from the client.
    pub fn push(&mut self, data: &[u8]) {
        self.buf.extend_from_slice(data);
    }

    /// Bytes buffered that do not yet form a command.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Forget buffered bytes (e.g. after the client flushed or reset).
    pub fn clear(&mut self) {
        self.buf.clear();
        self.discarding = false;
    }

    /// The next complete command (CR included), an error for an overlong one, or `None`.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Option<Result<Vec<u8>>> {
        loop {
            if self.discarding {
                match self.buf.iter().position(|&b| b == b'\r') {
                    Some(i) => {
                        self.buf.drain(..=i);
                        self.discarding = false;
                    }
                    None => {
                        self.buf.clear();
                        return None;
                    }
                }
                continue;
            }
            let window = &self.buf[..self.buf.len().min(self.max)];
            return match window.iter().position(|&b| b == b'\r') {
                Some(i) => Some(Ok(self.buf.drain(..=i).collect())),
                None if self.buf.len() >= self.max => {
                    self.discarding = true;
                    Some(Err(Error::CommandTooLong { max: self.max }))
                }
                None => None,
            };
        }
    }
}

/// Baud rate codes of COMM (ndi-protocol.md §2.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Baud {
    /// Code 0: 9600 (the default after reset).
    B9600,
    /// Code 1: 14400.
    B14400,
    /// Code 2: 19200.
    B19200,
    /// Code 3: 38400.
    B38400,
    /// Code 4: 57600.
    B57600,
    /// Code 5: 115200.
    B115200,
    /// Code 6: 921600 (USB only).
    B921600,
    /// Code 7: 1228739 (NDI sample code).
    B1228739,
    /// Code A: 230400.
    B230400,
}

impl Baud {
    /// Every rate, in code order.
    pub const ALL: [Baud; 9] = [
        Baud::B9600,
        Baud::B14400,
        Baud::B19200,
        Baud::B38400,
        Baud::B57600,
        Baud::B115200,
        Baud::B921600,
        Baud::B1228739,
        Baud::B230400,
    ];

    /// The rate in bits per second.
    pub const fn bits_per_second(self) -> u32 {
        match self {
            Baud::B9600 => 9600,
            Baud::B14400 => 14400,
            Baud::B19200 => 19200,
            Baud::B38400 => 38400,
            Baud::B57600 => 57600,
            Baud::B115200 => 115_200,
            Baud::B921600 => 921_600,
            Baud::B1228739 => 1_228_739,
            Baud::B230400 => 230_400,
        }
    }

    /// The COMM code character (upper case).
    pub const fn code(self) -> u8 {
        match self {
            Baud::B9600 => b'0',
            Baud::B14400 => b'1',
            Baud::B19200 => b'2',
            Baud::B38400 => b'3',
            Baud::B57600 => b'4',
            Baud::B115200 => b'5',
            Baud::B921600 => b'6',
            Baud::B1228739 => b'7',
            Baud::B230400 => b'A',
        }
    }

    /// The rate for a COMM code character (either case).
    pub fn from_code(code: u8) -> Option<Baud> {
        Baud::ALL
            .into_iter()
            .find(|b| b.code() == code.to_ascii_uppercase())
    }

    /// The rate whose bits per second are `bps`.
    pub fn from_bits_per_second(bps: u32) -> Option<Baud> {
        Baud::ALL.into_iter().find(|b| b.bits_per_second() == bps)
    }
}

/// Data bits of COMM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DataBits {
    /// Code 0: 8 bits (required for BX).
    Eight,
    /// Code 1: 7 bits.
    Seven,
}

/// Parity of COMM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Parity {
    /// Code 0.
    None,
    /// Code 1.
    Odd,
    /// Code 2.
    Even,
}

/// Stop bits of COMM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StopBits {
    /// Code 0.
    One,
    /// Code 1.
    Two,
}

/// The serial settings of a COMM command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CommSettings {
    /// Baud rate.
    pub baud: Baud,
    /// Data bits.
    pub data_bits: DataBits,
    /// Parity.
    pub parity: Parity,
    /// Stop bits.
    pub stop_bits: StopBits,
    /// Hardware handshake on.
    pub handshake: bool,
}

impl Default for CommSettings {
    /// 9600 8N1, no handshake: the settings after a reset.
    fn default() -> Self {
        Self {
            baud: Baud::B9600,
            data_bits: DataBits::Eight,
            parity: Parity::None,
            stop_bits: StopBits::One,
            handshake: false,
        }
    }
}

impl CommSettings {
    /// Parse COMM's five parameter characters `<b><d><p><s><h>`.
    pub fn parse(params: &str) -> Result<CommSettings> {
        let p = params.as_bytes();
        let bad = |what: &'static str| Error::BadParameter {
            what,
            value: params.to_owned(),
        };
        if p.len() != 5 {
            return Err(bad("COMM settings (5 characters)"));
        }
        let baud = Baud::from_code(p[0]).ok_or_else(|| bad("COMM baud"))?;
        let data_bits = match p[1] {
            b'0' => DataBits::Eight,
            b'1' => DataBits::Seven,
            _ => return Err(bad("COMM data bits")),
        };
        let parity = match p[2] {
            b'0' => Parity::None,
            b'1' => Parity::Odd,
            b'2' => Parity::Even,
            _ => return Err(bad("COMM parity")),
        };
        let stop_bits = match p[3] {
            b'0' => StopBits::One,
            b'1' => StopBits::Two,
            _ => return Err(bad("COMM stop bits")),
        };
        let handshake = match p[4] {
            b'0' => false,
            b'1' => true,
            _ => return Err(bad("COMM handshake")),
        };
        Ok(CommSettings {
            baud,
            data_bits,
            parity,
            stop_bits,
            handshake,
        })
    }

    /// The five parameter characters.
    pub fn to_params(&self) -> String {
        let d = match self.data_bits {
            DataBits::Eight => '0',
            DataBits::Seven => '1',
        };
        let p = match self.parity {
            Parity::None => '0',
            Parity::Odd => '1',
            Parity::Even => '2',
        };
        let s = match self.stop_bits {
            StopBits::One => '0',
            StopBits::Two => '1',
        };
        let h = if self.handshake { '1' } else { '0' };
        [char::from(self.baud.code()), d, p, s, h].iter().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn worked_commands_parse_with_good_crc() {
        for (wire, name, params) in [
            (&b"INIT:E3A5\r"[..], "INIT", ""),
            (b"BX:080100EC\r", "BX", "0801"),
            (b"TX:0801C19B\r", "TX", "0801"),
            (b"COMM:500000048\r", "COMM", "50000"),
            (b"PHSR:02E17E\r", "PHSR", "02"),
            (b"TSTART:5423\r", "TSTART", ""),
            (b"TSTOP:2C14\r", "TSTOP", ""),
            (b"VER:065EE\r", "VER", "0"),
            (
                b"GETINFO:Features.Firmware.Version0492\r",
                "GETINFO",
                "Features.Firmware.Version",
            ),
        ] {
            let c = parse_command(wire).unwrap();
            assert_eq!(c.name, name);
            assert_eq!(c.params, params);
            assert!(
                matches!(c.form, CommandForm::Colon { crc_ok: true, .. }),
                "{c:?}"
            );
            assert_eq!(c.check_crc(), Ok(()));
            assert_eq!(encode_command(name, params, true), wire);
        }
    }

    #[test]
    fn lowercase_handles_from_sks() {
        // PINIT:0a0DEA and PENA:0aD6D07 are what scikit-surgerynditracker sends.
        let c = parse_command(b"PINIT:0a0DEA\r").unwrap();
        assert_eq!((c.name.as_str(), c.params.as_str()), ("PINIT", "0a"));
        assert_eq!(c.check_crc(), Ok(()));
        let c = parse_command(b"PENA:0aD6D07\r").unwrap();
        assert_eq!(c.params, "0aD");
        assert_eq!(c.param_hex_u8(0..2), Ok(0x0A));
        assert_eq!(c.param_str(2..3), Ok("D"));
        assert_eq!(c.check_crc(), Ok(()));
        // The CRC covers the bytes as sent, so a lower-case name has its own CRC.
        let wire = format!("pinit:0a{:04X}\r", crc16(b"pinit:0a"));
        let c = parse_command(wire.as_bytes()).unwrap();
        assert_eq!((c.name.as_str(), c.check_crc()), ("PINIT", Ok(())));
        let c = parse_command(b"pinit:0a0DEA\r").unwrap();
        assert!(matches!(c.form, CommandForm::Colon { crc_ok: false, .. }));
        let c = parse_command(b"pena 0bD\r").unwrap();
        assert_eq!(c.name, "PENA");
        assert_eq!(c.form, CommandForm::Space);
        assert_eq!(c.param_hex_u8(0..2), Ok(0x0B));
    }

    #[test]
    fn space_and_bare_forms() {
        let c = parse_command(b"INIT \r").unwrap();
        assert_eq!(
            (c.name.as_str(), c.params.as_str(), c.form),
            ("INIT", "", CommandForm::Space)
        );
        let c = parse_command(b"BX 0801").unwrap();
        assert_eq!(
            (c.name.as_str(), c.params.as_str(), c.form),
            ("BX", "0801", CommandForm::Space)
        );
        let c = parse_command(b"apirev\r").unwrap();
        assert_eq!((c.name.as_str(), c.form), ("APIREV", CommandForm::Bare));
        assert_eq!(encode_command("PHSR", "02", false), b"PHSR 02\r");
    }

    #[test]
    fn bad_crc_is_reported_with_both_values() {
        let c = parse_command(b"INIT:E3A6\r").unwrap();
        assert!(matches!(
            c.form,
            CommandForm::Colon {
                crc_ok: false,
                sent: Some(0xE3A6),
                computed: 0xE3A5
            }
        ));
        let e = c.check_crc().unwrap_err();
        assert_eq!(
            e,
            Error::BadCrc {
                expected: 0xE3A6,
                computed: 0xE3A5
            }
        );
        assert_eq!(
            e.to_string(),
            "bad CRC: message carries E3A6, computed E3A5"
        );
        let c = parse_command(b"INIT:\r").unwrap();
        assert_eq!(
            c.check_crc(),
            Err(Error::MissingCrc {
                name: "INIT".into()
            })
        );
        // Lower-case hex in the CRC is accepted (commands are not case-sensitive).
        assert_eq!(parse_command(b"INIT:e3a5\r").unwrap().check_crc(), Ok(()));
    }

    #[test]
    fn malformed_commands() {
        assert_eq!(parse_command(b"\r"), Err(Error::EmptyCommand));
        assert_eq!(parse_command(b":E3A5\r"), Err(Error::EmptyCommand));
        assert_eq!(
            parse_command(b"INIT;\r"),
            Err(Error::BadCommandSyntax {
                name: "INIT".into(),
                byte: b';'
            })
        );
        assert!(matches!(
            parse_command(b"ECHO \x01\r"),
            Err(Error::BadText { offset: 5 })
        ));
        let c = parse_command(b"PINIT zz\r").unwrap();
        assert_eq!(c.param_hex_u8(0..2), Err(Error::BadHex { offset: 0 }));
        assert_eq!(
            c.param_hex_u8(1..4),
            Err(Error::Truncated { need: 4, have: 2 })
        );
    }

    #[test]
    fn reply_kind_and_option() {
        let c = parse_command(b"BX:080100EC\r").unwrap();
        assert_eq!(c.reply_expectation(), ReplyExpectation::Binary);
        assert_eq!(c.rewrite_format(), RewriteFormat::Bx);
        assert_eq!(c.reply_option(), Ok(0x0801));
        let c = parse_command(b"tx \r").unwrap();
        assert_eq!(c.reply_expectation(), ReplyExpectation::Ascii);
        assert_eq!(c.rewrite_format(), RewriteFormat::Tx);
        assert_eq!(c.reply_option(), Ok(0x0001));
        let c = parse_command(b"GETLOG 1\r").unwrap();
        assert_eq!(c.reply_expectation(), ReplyExpectation::Binary);
        assert!(c.reply_option().is_err());
        let c = parse_command(b"PHSR:02E17E\r").unwrap();
        assert_eq!(
            (c.reply_expectation(), c.rewrite_format()),
            (ReplyExpectation::Ascii, RewriteFormat::Passthrough)
        );
    }

    #[test]
    fn comm_settings_every_rate() {
        let want = [
            (b'0', 9600),
            (b'1', 14400),
            (b'2', 19200),
            (b'3', 38400),
            (b'4', 57600),
            (b'5', 115_200),
            (b'6', 921_600),
            (b'7', 1_228_739),
            (b'A', 230_400),
            (b'a', 230_400),
        ];
        for (code, bps) in want {
            let params = format!("{}0000", char::from(code));
            let s = CommSettings::parse(&params).unwrap();
            assert_eq!(s.baud.bits_per_second(), bps);
            assert_eq!(Baud::from_bits_per_second(bps), Some(s.baud));
            assert_eq!(s.to_params(), params.to_uppercase());
        }
        let c = parse_command(b"COMM:500000048\r").unwrap();
        let s = c.comm_settings().unwrap();
        assert_eq!(
            s,
            CommSettings {
                baud: Baud::B115200,
                ..CommSettings::default()
            }
        );
        let s = CommSettings::parse("41211").unwrap();
        assert_eq!(
            s,
            CommSettings {
                baud: Baud::B57600,
                data_bits: DataBits::Seven,
                parity: Parity::Even,
                stop_bits: StopBits::Two,
                handshake: true
            }
        );
        assert!(CommSettings::parse("80000").is_err());
        assert!(CommSettings::parse("5000").is_err());
        assert!(CommSettings::parse("50300").is_err());
    }

    #[test]
    fn framer_splits_and_bounds() {
        let mut f = CommandFramer::with_max_len(16);
        f.push(b"INIT:E3A5\rBX:08");
        assert_eq!(f.next(), Some(Ok(b"INIT:E3A5\r".to_vec())));
        assert_eq!(f.next(), None);
        f.push(b"0100EC\r");
        assert_eq!(f.next(), Some(Ok(b"BX:080100EC\r".to_vec())));
        assert_eq!(f.next(), None);
        f.push(b"ECHO 0123456789abcdef");
        assert_eq!(f.next(), Some(Err(Error::CommandTooLong { max: 16 })));
        assert_eq!(f.next(), None);
        f.push(b"xyz\rPHSR 02\r");
        assert_eq!(f.next(), Some(Ok(b"PHSR 02\r".to_vec())));
        assert_eq!(f.next(), None);
        assert_eq!(f.pending(), 0);
        // Exactly at the bound is accepted.
        f.push(b"ECHO 0123456789\r");
        assert_eq!(f.next(), Some(Ok(b"ECHO 0123456789\r".to_vec())));
    }

    proptest! {
        #[test]
        fn encode_parse_round_trip(
            name in "[A-Z][A-Z0-9]{0,7}",
            params in "[ -~]{0,40}",
            with_crc: bool,
        ) {
            let wire = encode_command(&name, &params, with_crc);
            let c = parse_command(&wire).unwrap();
            prop_assert_eq!(&c.name, &name);
            prop_assert_eq!(&c.params, &params);
            prop_assert_eq!(c.check_crc(), Ok(()));
        }

        #[test]
        fn parse_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..64)) {
            let _ = parse_command(&bytes);
        }

        /// Every complete command comes out whole, however the stream is chunked.
        #[test]
        fn framer_chunking_is_irrelevant(
            cmds in proptest::collection::vec("[ -~]{0,20}", 0..6),
            cuts in proptest::collection::vec(0usize..200, 0..8),
        ) {
            let stream: Vec<u8> = cmds.iter().flat_map(|c| c.bytes().chain([b'\r'])).collect();
            let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c.min(stream.len())).collect();
            cuts.sort_unstable();
            let mut f = CommandFramer::new();
            let mut got = Vec::new();
            let mut last = 0;
            for c in cuts.into_iter().chain([stream.len()]) {
                f.push(&stream[last..c]);
                last = c;
                while let Some(r) = f.next() {
                    got.push(r.unwrap());
                }
            }
            let want: Vec<Vec<u8>> = cmds.iter().map(|c| c.bytes().chain([b'\r']).collect()).collect();
            prop_assert_eq!(got, want);
        }
    }
}
