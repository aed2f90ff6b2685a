//! emcal-igtl: the OpenIGTLink protocol, sans-IO.
//!
//! - [`Header`] (58 bytes, big-endian), [`HeaderVersion`] 1 and 2, [`ExtendedHeader`] and
//!   [`Metadata`] of version 2.
//! - [`crc64`]: CRC-64 with the ECMA-182 polynomial, over the body, as the standard defines it.
//! - [`Timestamp`]: the header's 32.32 fixed-point seconds since the Unix epoch.
//! - Contents: [`Transform`] (`TRANSFORM`, with [`Transform::from_quaternion`] for NDI poses),
//!   [`Status`] (`STATUS`), [`Capability`] (`CAPABILITY`), [`Empty`] queries (`GET_CAPABIL`,
//!   `GET_STATUS`), [`Raw`] for anything else; decoded together as [`Body`].
//! - [`Decoder`]: bytes in any chunks, checked [`Message`]s or a typed [`Error`] out (bad CRC,
//!   body over a limit, truncated …), so a server can drop a hostile connection.
//! - [`encode`]: a whole message into the caller's buffer, no allocation.
//!
//! Nothing here touches a socket, a thread or a clock.
//!
//! ```
//! use emcal_igtl::{Body, Decoder, DeviceName, Envelope, Timestamp, Transform, TRANSFORM_MESSAGE_LEN, encode};
//! // A corrected pose: quaternion (w, x, y, z) and millimetres, stamped with a log_time.
//! let pose = Transform::from_quaternion([1.0, 0.0, 0.0, 0.0], [12.5, -3.25, -250.0])?;
//! let envelope = Envelope::v1(DeviceName::new("Sensor0AToTracker")?, Timestamp::from_unix_nanos(1_700_000_000_000_000_000)?);
//! let mut wire = [0u8; TRANSFORM_MESSAGE_LEN];
//! let n = encode(&mut wire, &envelope, &pose)?;
//!
//! let mut decoder = Decoder::new();
//! for byte in &wire[..n] {
//!     decoder.push(std::slice::from_ref(byte));
//! }
//! let message = decoder.next_message()?.expect("one message");
//! assert_eq!(message.header.device_name, "Sensor0AToTracker");
//! assert_eq!(message.header.timestamp.unix_nanos(), 1_700_000_000_000_000_000);
//! assert_eq!(message.body()?, Body::Transform(pose));
//! # Ok::<(), emcal_igtl::Error>(())
//! ```
#![deny(missing_docs)]

pub mod body;
pub mod crc;
pub mod decoder;
pub mod encoder;
pub mod error;
pub mod header;
pub mod metadata;
pub mod name;
pub mod timestamp;

pub use body::{Body, Capability, Content, Empty, Raw, Status, StatusCode, Transform};
pub use crc::crc64;
pub use decoder::{DEFAULT_MAX_BODY, Decoder, DecoderOptions, Message};
pub use encoder::{Envelope, TRANSFORM_MESSAGE_LEN, encode, encode_to_vec, encoded_len};
pub use error::{Error, NameProblem, Result};
pub use header::{EXTENDED_HEADER_SIZE, ExtendedHeader, HEADER_SIZE, Header, HeaderVersion};
pub use metadata::{ENCODING_US_ASCII, ENCODING_UTF8, MetaEntry, Metadata};
pub use name::{DeviceName, Name, TypeName};
pub use timestamp::Timestamp;
