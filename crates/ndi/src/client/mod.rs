//! A typed client of the NDI Combined API, generic over its [`Transport`].
//!
//! Every command the client sends is a [`Request`] type ([`requests`]): it encodes itself (colon
//! form, CRC computed) and decodes its reply into a typed value with this crate's codecs.
//! [`Client::send`] does the one round trip: it clears stale input, writes the command, frames
//! the reply with a [`ReplyFramer`] under a deadline and turns `ERROR<xx>`, silence, a bad CRC, an
//! unexpected reset or a reply that does not decode into a [`ClientError`] that names the command.
//! The session logic that is more than one request (probing the rate, `COMM` with its wait,
//! loading tools, the closing sequence) is in [`session`].
//!
//! The client does no I/O of its own: a [`Transport`] writes and reads bytes (a serial port, a
//! pty, the [`mock::MockTransport`] of the tests). It reads the clock for its deadlines.
//!
//! ```
//! use std::time::Duration;
//! use emcal_ndi::Reply as _;
//! use emcal_ndi::client::{Client, ClientOptions, mock::MockTransport, requests::Ver};
//! use emcal_ndi::codec::ver::Ver as VerText;
//! let reply = VerText("Aurora\nNDI S/N: P6-00001\n".into()).to_bytes().unwrap();
//! let mut mock = MockTransport::new();
//! // The reply arrives in two pieces.
//! mock.expect_request(&Ver(0), &[&reply[..9], &reply[9..]]);
//! let mut client = Client::new(mock, ClientOptions::default());
//! let ver = client.send(&Ver(0)).unwrap();
//! assert_eq!(ver.serial_number(), Some("P6-00001"));
//! ```

pub mod mock;
pub mod requests;
pub mod session;

#[cfg(test)]
mod tests;

use std::io;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crate::codec::Reply as _;
use crate::codec::okay::ErrorReply;
use crate::{FrameProblem, ReplyEvent, ReplyExpectation, ReplyFramer, ReplyKind, encode_command};

/// The rate every NDI device talks at after power-up or a reset.
pub const DEFAULT_BAUD: u32 = 9600;

/// The bytes between the client and a device: a serial port, a pty, a mock.
pub trait Transport {
    /// Writes all of `bytes`.
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()>;

    /// Reads what arrives within `timeout` into `buf`; `Ok(0)` when nothing arrived in time. A
    /// port that went away is an error ([`io::ErrorKind::UnexpectedEof`] when it was closed).
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize>;

    /// Sets the port's rate (after the bytes already written have gone out).
    fn set_baud(&mut self, bps: u32) -> io::Result<()>;

    /// Discards everything pending in both directions, then sends a serial break of `length`.
    fn send_break(&mut self, length: Duration) -> io::Result<()>;

    /// Discards received bytes not read yet.
    fn clear_input(&mut self) -> io::Result<()>;

    /// Waits `d` (the pause after a `COMM`'s `OKAY`); a mock may return at once.
    fn sleep(&mut self, d: Duration) {
        std::thread::sleep(d);
    }

    /// Host wall-clock ns since the Unix epoch (the arrival time of a reply).
    fn now_ns(&self) -> u64 {
        wall_ns()
    }
}

impl<T: Transport + ?Sized> Transport for &mut T {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        (**self).write_all(bytes)
    }
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        (**self).read(buf, timeout)
    }
    fn set_baud(&mut self, bps: u32) -> io::Result<()> {
        (**self).set_baud(bps)
    }
    fn send_break(&mut self, length: Duration) -> io::Result<()> {
        (**self).send_break(length)
    }
    fn clear_input(&mut self) -> io::Result<()> {
        (**self).clear_input()
    }
    fn sleep(&mut self, d: Duration) {
        (**self).sleep(d)
    }
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }
}

/// Wall-clock ns since the Unix epoch (0 before it, saturating far after it).
pub fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// One command: its name, its parameters, and how its reply decodes.
pub trait Request {
    /// The command name (`VER`, `PINIT`, ...).
    const NAME: &'static str;
    /// How the reply is framed: binary-or-ASCII for `BX`, ASCII otherwise.
    const EXPECTATION: ReplyExpectation = ReplyExpectation::Ascii;
    /// Whether `RESETBE6F` is this command's reply (`RESET 1`) rather than a failure.
    const RESETS: bool = false;
    /// The typed reply.
    type Reply;

    /// Appends the parameter text (nothing when the command takes none).
    fn params(&self, out: &mut String);

    /// Appends the complete command: `NAME:params<CRC>\r`.
    fn encode(&self, out: &mut Vec<u8>) {
        let mut params = String::new();
        self.params(&mut params);
        out.extend_from_slice(&encode_command(Self::NAME, &params, true));
    }

    /// Decodes a complete reply (`ERROR<xx>` never reaches this: the client reports it).
    fn decode(&self, reply: &[u8]) -> crate::Result<Self::Reply>;

    /// `NAME params`, for messages.
    fn text(&self) -> String {
        let mut params = String::new();
        self.params(&mut params);
        if params.is_empty() {
            Self::NAME.to_owned()
        } else {
            format!("{} {params}", Self::NAME)
        }
    }
}

/// What can go wrong talking to a device. Every variant names the command (`NAME params`).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// The device answered `ERROR<code>`.
    #[error("the device answered `{command}` with ERROR{code:02X} ({text})", text = ErrorReply(*.code).text())]
    Device {
        /// The command.
        command: String,
        /// The device's error code.
        code: u8,
    },
    /// No complete reply within the deadline.
    #[error("no reply to `{command}` within {:.1} s ({received} bytes received)", .waited.as_secs_f64())]
    Timeout {
        /// The command.
        command: String,
        /// How long the client waited.
        waited: Duration,
        /// Bytes that did arrive.
        received: usize,
    },
    /// The reply's CRC does not match.
    #[error("the reply to `{command}` has a bad CRC: {reply}")]
    BadCrc {
        /// The command.
        command: String,
        /// The reply, escaped.
        reply: String,
    },
    /// The reply could not be framed.
    #[error("the reply to `{command}` cannot be framed: {problem:?}")]
    Unframed {
        /// The command.
        command: String,
        /// Why.
        problem: FrameProblem,
    },
    /// A framed reply with a good CRC that is not what the command answers.
    #[error("decoding the reply to `{command}`: {source}")]
    Malformed {
        /// The command.
        command: String,
        /// What the codec found.
        source: crate::Error,
    },
    /// The device sent `RESETBE6F` instead of the reply.
    #[error("the device reset itself while answering `{command}`")]
    Reset {
        /// The command.
        command: String,
    },
    /// The transport failed (the port went away, a write failed).
    #[error("the link failed during `{command}`: {source}")]
    Io {
        /// The command, or what the client was doing.
        command: String,
        /// The transport's error.
        source: io::Error,
    },
    /// A request the client refuses to send (its parameters are out of range).
    #[error("cannot send `{command}`: {problem}")]
    BadRequest {
        /// The command.
        command: String,
        /// What is wrong.
        problem: String,
    },
    /// The device answered no `INIT` at any rate, nor reset after a break.
    #[error("no answer to INIT at any rate, nor a reset after a break")]
    NoDevice,
    /// `PHSR 02` kept listing new handles.
    #[error("PHSR 02 kept listing new handles after {rounds} rounds")]
    EndlessHandles {
        /// Rounds tried.
        rounds: usize,
    },
}

impl ClientError {
    /// The device's error code, if the device answered `ERROR<xx>`.
    pub fn device_code(&self) -> Option<u8> {
        match self {
            ClientError::Device { code, .. } => Some(*code),
            _ => None,
        }
    }
}

/// Result with a [`ClientError`].
pub type Result<T> = std::result::Result<T, ClientError>;

/// How the client talks to a device.
#[derive(Debug, Clone, PartialEq)]
pub struct ClientOptions {
    /// The rate to switch to with `COMM` after `INIT` (9600: stay).
    pub baud: u32,
    /// How long an ordinary reply may take (GUIDE4 §2.5: commands answer within 10 s; `PINIT`,
    /// `TSTART` up to 5 s).
    pub timeout: Duration,
    /// How long the probe `INIT` at each rate waits for `OKAY`.
    pub probe_timeout: Duration,
    /// How long to wait for `RESETBE6F` after a break (a reset may take 12 s).
    pub reset_timeout: Duration,
    /// BX reply option (0x0801: transforms, also out of volume).
    pub reply_option: u16,
    /// Whether dropping the client runs [`Client::close`] (stop tracking, back to 9600).
    pub close_on_drop: bool,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            baud: 115_200,
            timeout: Duration::from_secs(10),
            probe_timeout: Duration::from_millis(400),
            reset_timeout: Duration::from_secs(15),
            reply_option: 0x0801,
            close_on_drop: true,
        }
    }
}

impl ClientOptions {
    /// Sets [`ClientOptions::baud`].
    pub fn with_baud(mut self, baud: u32) -> Self {
        self.baud = baud;
        self
    }

    /// Sets [`ClientOptions::timeout`].
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// Sets [`ClientOptions::probe_timeout`].
    pub fn with_probe_timeout(mut self, timeout: Duration) -> Self {
        self.probe_timeout = timeout;
        self
    }

    /// Sets [`ClientOptions::reset_timeout`].
    pub fn with_reset_timeout(mut self, timeout: Duration) -> Self {
        self.reset_timeout = timeout;
        self
    }

    /// Sets [`ClientOptions::close_on_drop`].
    pub fn with_close_on_drop(mut self, close: bool) -> Self {
        self.close_on_drop = close;
        self
    }
}

/// A typed reply and the host time (wall-clock ns) its last byte arrived.
#[derive(Debug, Clone, PartialEq)]
pub struct Timed<R> {
    /// Host wall-clock ns (Unix epoch) when the reply's last byte arrived.
    pub log_time: u64,
    /// The decoded reply.
    pub reply: R,
}

/// A connection to one NDI device over a [`Transport`]. Dropping it stops tracking and returns
/// the device to 9600 (best effort), as [`Client::close`] does, unless
/// [`ClientOptions::close_on_drop`] is off.
pub struct Client<T: Transport> {
    transport: T,
    options: ClientOptions,
    framer: ReplyFramer,
    buf: Vec<u8>,
    baud: u32,
    tracking: bool,
    closed: bool,
    warnings: Vec<(String, u8)>,
}

impl<T: Transport> std::fmt::Debug for Client<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("baud", &self.baud)
            .field("tracking", &self.tracking)
            .finish_non_exhaustive()
    }
}

impl<T: Transport> Client<T> {
    /// A client over `transport`, which is taken to run at 9600 (call
    /// [`set_port_baud`](Self::set_port_baud) otherwise). Sends nothing.
    pub fn new(transport: T, options: ClientOptions) -> Client<T> {
        Client {
            transport,
            options,
            framer: ReplyFramer::new(),
            buf: vec![0u8; 4096],
            baud: DEFAULT_BAUD,
            tracking: false,
            closed: false,
            warnings: Vec::new(),
        }
    }

    /// The `WARNING<xx>` replies since the last call: (command, code). A warning is an accepted
    /// reply; the caller decides whether to show it.
    pub fn take_warnings(&mut self) -> Vec<(String, u8)> {
        std::mem::take(&mut self.warnings)
    }

    /// The options.
    pub fn options(&self) -> &ClientOptions {
        &self.options
    }

    /// The transport.
    pub fn transport(&self) -> &T {
        &self.transport
    }

    /// The transport, mutably (bytes written behind the client's back confuse its state).
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }

    /// The rate the port runs at now.
    pub fn baud(&self) -> u32 {
        self.baud
    }

    /// Whether the client started tracking (`TSTART`) and has not stopped it.
    pub fn is_tracking(&self) -> bool {
        self.tracking
    }

    /// Sets the port's rate (the device is not told: that is [`set_baud`](Self::set_baud)).
    pub fn set_port_baud(&mut self, bps: u32) -> Result<()> {
        self.transport
            .set_baud(bps)
            .map_err(|source| ClientError::Io {
                command: format!("setting {bps} baud"),
                source,
            })?;
        self.baud = bps;
        Ok(())
    }

    /// Sends `request` and returns its typed reply, waiting at most [`ClientOptions::timeout`].
    pub fn send<R: Request>(&mut self, request: &R) -> Result<R::Reply> {
        let timeout = self.options.timeout;
        self.send_timed(request, timeout).map(|t| t.reply)
    }

    /// Sends `request` and returns its typed reply with the time its last byte arrived, waiting
    /// at most `timeout`.
    pub fn send_timed<R: Request>(
        &mut self,
        request: &R,
        timeout: Duration,
    ) -> Result<Timed<R::Reply>> {
        let mut bytes = Vec::with_capacity(32);
        request.encode(&mut bytes);
        let (frame, log_time) = self.exchange(
            &bytes,
            R::EXPECTATION,
            R::RESETS,
            || request.text(),
            timeout,
        )?;
        let reply = request
            .decode(&frame)
            .map_err(|source| ClientError::Malformed {
                command: request.text(),
                source,
            })?;
        Ok(Timed { log_time, reply })
    }

    /// Writes `bytes` and reads one complete reply: its bytes and arrival time.
    fn exchange(
        &mut self,
        bytes: &[u8],
        expectation: ReplyExpectation,
        resets: bool,
        text: impl Fn() -> String,
        timeout: Duration,
    ) -> Result<(Vec<u8>, u64)> {
        // Stale input (a late reply, a spurious reset) would be taken for this reply.
        let _ = self.transport.clear_input();
        self.framer = ReplyFramer::new();
        self.framer.expect(expectation);
        self.transport
            .write_all(bytes)
            .map_err(|source| ClientError::Io {
                command: text(),
                source,
            })?;
        let start = Instant::now();
        let deadline = start + timeout;
        let mut received = 0usize;
        loop {
            if let Some(done) = self.next_reply(resets, &text)? {
                return Ok(done);
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(ClientError::Timeout {
                    command: text(),
                    waited: now - start,
                    received,
                });
            }
            let wait = (deadline - now).min(Duration::from_millis(200));
            match self.transport.read(&mut self.buf, wait) {
                Ok(n) => {
                    received += n;
                    self.framer.push(self.buf.get(..n).unwrap_or_default());
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(ClientError::Io {
                        command: text(),
                        source,
                    });
                }
            }
        }
    }

    /// The reply, once the framer has a complete one.
    fn next_reply(
        &mut self,
        resets: bool,
        text: &impl Fn() -> String,
    ) -> Result<Option<(Vec<u8>, u64)>> {
        loop {
            match self.framer.next_event() {
                ReplyEvent::NeedMore => return Ok(None),
                // Junk before the reply (line noise, a late echo) is skipped.
                ReplyEvent::Unframed(_) => {}
                ReplyEvent::Invalid(problem) => {
                    return Err(ClientError::Unframed {
                        command: text(),
                        problem,
                    });
                }
                ReplyEvent::Complete { kind, crc_ok, .. } => {
                    let t = self.transport.now_ns();
                    let frame = self.framer.frame().to_vec();
                    if kind == ReplyKind::Reset {
                        self.tracking = false;
                        if self.baud != DEFAULT_BAUD {
                            let _ = self.set_port_baud(DEFAULT_BAUD);
                        }
                        if resets {
                            return Ok(Some((frame, t)));
                        }
                        return Err(ClientError::Reset { command: text() });
                    }
                    if !crc_ok {
                        return Err(ClientError::BadCrc {
                            command: text(),
                            reply: String::from_utf8_lossy(&frame).escape_debug().to_string(),
                        });
                    }
                    if kind == ReplyKind::Ascii && frame.starts_with(b"ERROR") {
                        return Err(match ErrorReply::decode(&frame) {
                            Ok(ErrorReply(code)) => ClientError::Device {
                                command: text(),
                                code,
                            },
                            Err(source) => ClientError::Malformed {
                                command: text(),
                                source,
                            },
                        });
                    }
                    if kind == ReplyKind::Ascii
                        && frame.starts_with(b"WARNING")
                        && let Ok(w) = crate::codec::okay::Warning::decode(&frame)
                    {
                        self.warnings.push((text(), w.0));
                    }
                    return Ok(Some((frame, t)));
                }
            }
        }
    }
}

impl<T: Transport> Drop for Client<T> {
    fn drop(&mut self) {
        if self.options.close_on_drop {
            let _ = self.close();
        }
    }
}
