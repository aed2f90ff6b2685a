//! One [`Request`] type per command the client sends, each with its reply type.
//!
//! Commands answered `OKAY` reply with an [`Ack`] (a `WARNING<xx>` is an accepted reply too).
//! The parameters are written as the API guide spells them (upper-case hex, fixed widths); the
//! client adds the colon, the CRC and the CR ([`Request::encode`]).

use std::fmt::Write as _;

use super::Request;
use crate::codec::Reply;
use crate::codec::apirev::ApiRev as ApiRevReply;
use crate::codec::ascii_text;
use crate::codec::beep::Beep as BeepReply;
use crate::codec::bx::BxReply;
use crate::codec::okay::{Okay, Warning};
use crate::codec::phinf::PhinfReply;
use crate::codec::phsr::Phsr as PhsrReply;
use crate::codec::tx::TxReply;
use crate::codec::ver::Ver as VerReply;
use crate::error::{Error, Result};
use crate::{CommSettings, RESET_REPLY, ReplyExpectation};

/// The reply of a command that answers `OKAY`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ack {
    /// `OKAY`.
    Okay,
    /// `WARNING<xx>`: carried out, with a warning.
    Warning(u8),
}

impl Ack {
    fn decode(reply: &[u8]) -> Result<Ack> {
        if reply.starts_with(b"WARNING") {
            return Warning::decode(reply).map(|w| Ack::Warning(w.0));
        }
        Okay::decode(reply).map(|_| Ack::Okay)
    }
}

/// A command with a fixed name answered `OKAY`, with the parameter text `params` writes.
macro_rules! ack_request {
    ($ty:ty, $name:literal, |$s:ident, $out:ident| $params:expr) => {
        impl Request for $ty {
            const NAME: &'static str = $name;
            type Reply = Ack;
            fn params(&self, $out: &mut String) {
                let $s = self;
                $params
            }
            fn decode(&self, reply: &[u8]) -> Result<Ack> {
                Ack::decode(reply)
            }
        }
    };
}

fn hex2(out: &mut String, v: u8) {
    let _ = write!(out, "{v:02X}");
}

/// `INIT`: initialise the system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Init;
ack_request!(Init, "INIT", |_s, _out| ());

/// `COMM`: the line settings the device switches to after its `OKAY`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Comm(pub CommSettings);
ack_request!(Comm, "COMM", |s, out| out.push_str(&s.0.to_params()));

/// `TSTART <option>`: start tracking (option 0x80 resets the frame counter, 0x40 fast mode).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Tstart(pub Option<u8>);
ack_request!(Tstart, "TSTART", |s, out| if let Some(o) = s.0 {
    hex2(out, o)
});

/// `TSTOP`: stop tracking.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Tstop;
ack_request!(Tstop, "TSTOP", |_s, _out| ());

/// `PINIT <handle>`: initialise a port handle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pinit(pub u8);
ack_request!(Pinit, "PINIT", |s, out| hex2(out, s.0));

/// `PDIS <handle>`: disable a port handle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pdis(pub u8);
ack_request!(Pdis, "PDIS", |s, out| hex2(out, s.0));

/// `PHF <handle>`: free a port handle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Phf(pub u8);
ack_request!(Phf, "PHF", |s, out| hex2(out, s.0));

/// The tracking priority of `PENA`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Priority {
    /// `S`: a static tool.
    Static,
    /// `D`: a dynamic tool (the usual choice).
    #[default]
    Dynamic,
    /// `B`: a button box.
    ButtonBox,
}

/// `PENA <handle><priority>`: enable a port handle for tracking.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pena {
    /// The handle.
    pub handle: u8,
    /// Its priority.
    pub priority: Priority,
}
ack_request!(Pena, "PENA", |s, out| {
    hex2(out, s.handle);
    out.push(match s.priority {
        Priority::Static => 'S',
        Priority::Dynamic => 'D',
        Priority::ButtonBox => 'B',
    });
});

/// `PVWR <handle><address><64 bytes>`: one 64-byte block of a tool definition file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pvwr {
    /// The handle (from `PHRQ`).
    pub handle: u8,
    /// The block's address in the file (a multiple of 64).
    pub address: u16,
    /// The block (a last, short block is padded with zeros).
    pub data: [u8; 64],
}
ack_request!(Pvwr, "PVWR", |s, out| {
    hex2(out, s.handle);
    let _ = write!(out, "{:04X}", s.address);
    for b in s.data {
        hex2(out, b);
    }
});

/// `RESET <0|1>`: a soft reset (`OKAY`) or a hard one (`RESETBE6F`, back to 9600).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reset {
    /// Hard (`RESET 1`) or soft (`RESET 0`).
    pub hard: bool,
}

/// The reply to [`Reset`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetReply {
    /// `RESETBE6F`: the device restarted at 9600.
    Hard,
    /// `OKAY`.
    Soft,
}

impl Request for Reset {
    const NAME: &'static str = "RESET";
    const RESETS: bool = true;
    type Reply = ResetReply;
    fn params(&self, out: &mut String) {
        out.push(if self.hard { '1' } else { '0' });
    }
    fn decode(&self, reply: &[u8]) -> Result<ResetReply> {
        if reply == RESET_REPLY {
            return Ok(ResetReply::Hard);
        }
        Okay::decode(reply).map(|_| ResetReply::Soft)
    }
}

/// `VER <n>`: the version text (0: the system, with its serial number).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ver(pub u8);

impl Request for Ver {
    const NAME: &'static str = "VER";
    type Reply = VerReply;
    fn params(&self, out: &mut String) {
        let _ = write!(out, "{}", self.0);
    }
    fn decode(&self, reply: &[u8]) -> Result<VerReply> {
        VerReply::decode(reply)
    }
}

/// `APIREV`: the API revision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ApiRev;

impl Request for ApiRev {
    const NAME: &'static str = "APIREV";
    type Reply = ApiRevReply;
    fn params(&self, _out: &mut String) {}
    fn decode(&self, reply: &[u8]) -> Result<ApiRevReply> {
        ApiRevReply::decode(reply)
    }
}

/// `BEEP <n>`: beep 1 to 9 times.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Beep(pub u8);

impl Request for Beep {
    const NAME: &'static str = "BEEP";
    type Reply = BeepReply;
    fn params(&self, out: &mut String) {
        let _ = write!(out, "{}", self.0);
    }
    fn decode(&self, reply: &[u8]) -> Result<BeepReply> {
        BeepReply::decode(reply)
    }
}

/// `PHSR <option>`: the port handles in a state (0 all, 1 to be freed, 2 not initialised,
/// 3 initialised not enabled, 4 enabled).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Phsr(pub u8);

impl Request for Phsr {
    const NAME: &'static str = "PHSR";
    type Reply = PhsrReply;
    fn params(&self, out: &mut String) {
        hex2(out, self.0);
    }
    fn decode(&self, reply: &[u8]) -> Result<PhsrReply> {
        PhsrReply::decode(reply)
    }
}

/// `PHRQ`: a new port handle for a passive (wireless) tool, any device, system type and port.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Phrq;

impl Request for Phrq {
    const NAME: &'static str = "PHRQ";
    /// The handle the device assigned.
    type Reply = u8;
    fn params(&self, out: &mut String) {
        // Hardware device and system type: any; tool type 1 (passive); port and dummy part: any.
        out.push_str("*********1****");
    }
    fn decode(&self, reply: &[u8]) -> Result<u8> {
        let text = ascii_text(reply)?;
        std::str::from_utf8(text)
            .ok()
            .filter(|s| s.len() == 2)
            .and_then(|s| u8::from_str_radix(s, 16).ok())
            .ok_or_else(|| Error::UnexpectedReply(String::from_utf8_lossy(text).into_owned()))
    }
}

/// `PHINF <handle><option>`: what a port handle holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Phinf {
    /// The handle.
    pub handle: u8,
    /// The reply option (blocks of [`crate::codec::phinf::SUPPORTED_OPTIONS`]).
    pub options: u16,
}

impl Request for Phinf {
    const NAME: &'static str = "PHINF";
    type Reply = PhinfReply;
    fn params(&self, out: &mut String) {
        hex2(out, self.handle);
        let _ = write!(out, "{:04X}", self.options);
    }
    fn decode(&self, reply: &[u8]) -> Result<PhinfReply> {
        PhinfReply::decode(reply, self.options)
    }
}

/// `BX <option>`: one binary tracking reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bx(pub u16);

impl Request for Bx {
    const NAME: &'static str = "BX";
    const EXPECTATION: ReplyExpectation = ReplyExpectation::Binary;
    type Reply = BxReply;
    fn params(&self, out: &mut String) {
        let _ = write!(out, "{:04X}", self.0);
    }
    fn decode(&self, reply: &[u8]) -> Result<BxReply> {
        BxReply::decode(reply)
    }
}

/// `TX <option>`: one text tracking reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tx(pub u16);

impl Request for Tx {
    const NAME: &'static str = "TX";
    type Reply = TxReply;
    fn params(&self, out: &mut String) {
        let _ = write!(out, "{:04X}", self.0);
    }
    fn decode(&self, reply: &[u8]) -> Result<TxReply> {
        TxReply::decode(reply)
    }
}
