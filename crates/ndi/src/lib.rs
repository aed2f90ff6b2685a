//! emcal-ndi: the NDI Combined API (Aurora / Polaris serial protocol), sans-IO.
//!
//! - [`crc16`] / [`Crc16`]: CRC-16/ARC as the protocol uses it.
//! - [`CommandFramer`], [`parse_command`], [`encode_command`]: commands from a client, both forms.
//! - [`ReplyFramer`]: replies from a device, binary by length, ASCII up to CR, unsolicited resets.
//! - [`codec`]: typed replies (OKAY, ERROR, WARNING, VER, APIREV, PHSR, PHINF, BEEP, BX, TX).
//! - [`PoseRewriter`]: cut-through rewriting of BX/TX poses for the correcting proxy.
//! - [`client`]: a typed client, one request type per command, generic over its transport.
//!
//! Nothing here touches a port or a thread; only the client reads a clock (its deadlines).
//!
//! ```
//! use emcal_ndi::codec::{Reply, bx::{BxReply, BxHandle, HandleData}};
//! let reply = BxReply {
//!     handles: vec![BxHandle { handle: 0x0A, data: HandleData::Missing { port_status: 0x31, frame: 7 } }],
//!     system_status: 0,
//! };
//! let bytes = reply.to_bytes().unwrap();
//! assert_eq!(&bytes[..2], &[0xC4, 0xA5]);
//! assert_eq!(BxReply::decode(&bytes).unwrap(), reply);
//! ```
#![deny(missing_docs)]

pub mod client;
pub mod codec;
pub mod command;
pub mod crc;
pub mod device;
pub mod error;
mod hex;
pub mod reply;
pub mod rewrite;

pub use codec::Reply;
pub use command::{
    Baud, COMM_DEFAULT, CommSettings, Command, CommandForm, CommandFramer, CommandHead, DataBits,
    MAX_COMMAND_LEN, Parity, SOFT_RESET, StopBits, encode_command, parse_command,
};
pub use crc::{Crc16, crc16};
pub use error::{Error, Result};
pub use reply::{
    FrameProblem, FramerOptions, RESET_REPLY, ReplyEvent, ReplyExpectation, ReplyFramer, ReplyKind,
    ascii_crc_ok,
};
pub use rewrite::{PoseRewriter, RewriteFormat, ToolVisitor};
