//! Framing of the byte stream from a device (device → host), sans-IO.
//!
//! The framer knows which reply is outstanding ([`ReplyFramer::expect`]). A reply that may be binary
//! (BX) is binary exactly when it starts with `C4 A5`; it is then framed by its length field (bodies can
//! contain 0x0D), with the header CRC checked. Everything else is ASCII up to CR. The unsolicited
//! `RESETBE6F\r` (power-up, break) is recognised at any time. Bytes that cannot be framed are reported as
//! [`ReplyEvent::Unframed`]: every input byte is accounted for by exactly one `Complete` or `Unframed`
//! event, in order, and its bytes are available from [`ReplyFramer::frame`] right after the event.

use crate::crc::crc16;
use crate::hex::parse_hex;

/// The unsolicited reset announcement.
pub const RESET_REPLY: &[u8] = b"RESETBE6F\r";

/// What the outstanding command's reply can be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyExpectation {
    /// ASCII up to CR (every command but BX and its relatives).
    Ascii,
    /// Binary if it starts with `C4 A5`, else ASCII (BX, BX2, GETLOG, VGET).
    Binary,
}

/// The kind of a complete reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyKind {
    /// ASCII text + 4 hex CRC + CR.
    Ascii,
    /// `C4 A5` binary reply, `len + 8` bytes.
    Binary,
    /// `RESETBE6F\r`.
    Reset,
}

/// Why the framer gave up framing; the bytes concerned follow as [`ReplyEvent::Unframed`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameProblem {
    /// The binary header CRC did not match.
    BadHeaderCrc {
        /// Carried in the header.
        expected: u16,
        /// Computed over its first 4 bytes.
        computed: u16,
    },
    /// The binary length field is outside the plausible range of [`FramerOptions`].
    ImplausibleLength(usize),
    /// No CR within the ASCII bound.
    AsciiTooLong {
        /// The bound.
        max: usize,
    },
}

/// One framing event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyEvent {
    /// A complete reply of `len` bytes (CR or body CRC included). `crc_ok` tells whether its (body)
    /// CRC matches; a `Reset` always has it.
    Complete {
        /// Kind of reply.
        kind: ReplyKind,
        /// Length in bytes.
        len: usize,
        /// Whether the CRC matches.
        crc_ok: bool,
    },
    /// `n` bytes passed on without framing (unexpected bytes, or after a [`ReplyEvent::Invalid`]).
    Unframed(usize),
    /// Framing failed; from here on bytes come as `Unframed` until the next [`ReplyFramer::expect`].
    Invalid(FrameProblem),
    /// Nothing more can be said until more bytes arrive.
    NeedMore,
}

/// Bounds of the reply framer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FramerOptions {
    /// Longest ASCII reply, CR included (default 16 KiB).
    pub max_ascii_len: usize,
    /// Smallest plausible binary body (default 3: a BX with no handles).
    pub min_binary_body: usize,
    /// Largest plausible binary body (default 32 KiB; a BX of 255 valid tools is 10 713 bytes).
    pub max_binary_body: usize,
}

impl Default for FramerOptions {
    fn default() -> Self {
        Self {
            max_ascii_len: 16 * 1024,
            min_binary_body: 3,
            max_binary_body: 32 * 1024,
        }
    }
}

impl FramerOptions {
    /// Set [`FramerOptions::max_ascii_len`] (at least 1).
    pub fn with_max_ascii_len(mut self, n: usize) -> Self {
        self.max_ascii_len = n.max(1);
        self
    }
    /// Set [`FramerOptions::min_binary_body`].
    pub fn with_min_binary_body(mut self, n: usize) -> Self {
        self.min_binary_body = n;
        self
    }
    /// Set [`FramerOptions::max_binary_body`].
    pub fn with_max_binary_body(mut self, n: usize) -> Self {
        self.max_binary_body = n;
        self
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// Nothing outstanding: only a `RESETBE6F\r` is framed.
    Idle,
    /// A binary-or-ASCII reply is outstanding and its first bytes have not been seen.
    Deciding,
    Ascii,
    BinaryHeader,
    BinaryBody {
        total: usize,
    },
    Passthrough,
}

/// The reply framer. See the module docs.
///
/// ```
/// use emcal_ndi::{ReplyEvent, ReplyExpectation, ReplyFramer, ReplyKind};
/// let mut f = ReplyFramer::new();
/// f.expect(ReplyExpectation::Ascii);
/// f.push(b"OKAYA8");
/// assert_eq!(f.next_event(), ReplyEvent::NeedMore);
/// f.push(b"96\r");
/// assert_eq!(f.next_event(), ReplyEvent::Complete { kind: ReplyKind::Ascii, len: 9, crc_ok: true });
/// assert_eq!(f.frame(), b"OKAYA896\r");
/// ```
#[derive(Clone)]
pub struct ReplyFramer {
    options: FramerOptions,
    state: State,
    /// Bytes pushed and not yet accounted for by an event.
    buf: Vec<u8>,
    /// Bytes of the last `Complete` / `Unframed` event.
    frame: Vec<u8>,
    /// Bytes buffered before the last `expect`, to be reported as unframed first.
    flush: usize,
}

impl std::fmt::Debug for ReplyFramer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReplyFramer")
            .field("options", &self.options)
            .field("state", &self.state)
            .field("buffered", &self.buf.len())
            .finish_non_exhaustive()
    }
}

impl Default for ReplyFramer {
    fn default() -> Self {
        Self::new()
    }
}

impl ReplyFramer {
    /// A framer with default bounds, nothing outstanding.
    pub fn new() -> Self {
        Self::with_options(FramerOptions::default())
    }

    /// A framer with the given bounds.
    pub fn with_options(options: FramerOptions) -> Self {
        Self {
            options,
            state: State::Idle,
            buf: Vec::new(),
            frame: Vec::new(),
            flush: 0,
        }
    }

    /// A command was sent: frame its reply. Bytes still buffered from before are reported as
    /// `Unframed` first.
    pub fn expect(&mut self, expectation: ReplyExpectation) {
        self.flush = self.buf.len();
        self.state = match expectation {
            ReplyExpectation::Ascii => State::Ascii,
            ReplyExpectation::Binary => State::Deciding,
        };
    }

    /// Nothing is outstanding any more (e.g. the client went away): buffered bytes are reported as
    /// `Unframed`, and only a `RESETBE6F\r` is framed from here on.
    pub fn cancel(&mut self) {
        self.flush = self.buf.len();
        self.state = State::Idle;
    }

    /// Whether a reply is outstanding and not yet complete.
    pub fn is_waiting(&self) -> bool {
        !matches!(self.state, State::Idle | State::Passthrough)
    }

    /// Add bytes from the device.
    pub fn push(&mut self, data: &[u8]) {
        self.buf.extend_from_slice(data);
    }

    /// Bytes pushed and not yet accounted for.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// The bytes of the last `Complete` or `Unframed` event.
    pub fn frame(&self) -> &[u8] {
        &self.frame
    }

    fn take(&mut self, n: usize) {
        self.frame.clear();
        self.frame.extend(self.buf.drain(..n));
    }

    fn unframed(&mut self, n: usize) -> ReplyEvent {
        self.take(n);
        ReplyEvent::Unframed(n)
    }

    /// The next event. Call until it returns [`ReplyEvent::NeedMore`].
    pub fn next_event(&mut self) -> ReplyEvent {
        if self.flush > 0 {
            let n = self.flush.min(self.buf.len());
            self.flush = 0;
            if n > 0 {
                return self.unframed(n);
            }
        }
        loop {
            match self.state {
                State::Idle => return self.idle(),
                State::Passthrough => {
                    return match self.buf.len() {
                        0 => ReplyEvent::NeedMore,
                        n => self.unframed(n),
                    };
                }
                State::Deciding => match (self.buf.first(), self.buf.get(1)) {
                    (None, _) | (Some(0xC4), None) => return ReplyEvent::NeedMore,
                    (Some(0xC4), Some(0xA5)) => self.state = State::BinaryHeader,
                    _ => self.state = State::Ascii,
                },
                State::Ascii => {
                    let max = self.options.max_ascii_len;
                    let window = &self.buf[..self.buf.len().min(max)];
                    return match window.iter().position(|&b| b == b'\r') {
                        Some(i) => {
                            let len = i + 1;
                            let line = &self.buf[..len];
                            let (kind, crc_ok) = if line == RESET_REPLY {
                                (ReplyKind::Reset, true)
                            } else {
                                (ReplyKind::Ascii, ascii_crc_ok(line))
                            };
                            self.take(len);
                            self.state = State::Idle;
                            ReplyEvent::Complete { kind, len, crc_ok }
                        }
                        None if self.buf.len() >= max => {
                            self.state = State::Passthrough;
                            ReplyEvent::Invalid(FrameProblem::AsciiTooLong { max })
                        }
                        None => ReplyEvent::NeedMore,
                    };
                }
                State::BinaryHeader => {
                    let Some(h) = self.buf.get(..6) else {
                        return ReplyEvent::NeedMore;
                    };
                    let expected = u16::from_le_bytes([h[4], h[5]]);
                    let computed = crc16(&h[..4]);
                    let n = usize::from(u16::from_le_bytes([h[2], h[3]]));
                    if expected != computed {
                        self.state = State::Passthrough;
                        return ReplyEvent::Invalid(FrameProblem::BadHeaderCrc {
                            expected,
                            computed,
                        });
                    }
                    if n < self.options.min_binary_body || n > self.options.max_binary_body {
                        self.state = State::Passthrough;
                        return ReplyEvent::Invalid(FrameProblem::ImplausibleLength(n));
                    }
                    self.state = State::BinaryBody { total: n + 8 };
                }
                State::BinaryBody { total } => {
                    let Some(all) = self.buf.get(..total) else {
                        return ReplyEvent::NeedMore;
                    };
                    let body = &all[6..total - 2];
                    let sent = u16::from_le_bytes([all[total - 2], all[total - 1]]);
                    let crc_ok = crc16(body) == sent;
                    self.take(total);
                    self.state = State::Idle;
                    return ReplyEvent::Complete {
                        kind: ReplyKind::Binary,
                        len: total,
                        crc_ok,
                    };
                }
            }
        }
    }

    /// Nothing outstanding: frame a `RESETBE6F\r`, pass anything else on.
    fn idle(&mut self) -> ReplyEvent {
        if self.buf.is_empty() {
            return ReplyEvent::NeedMore;
        }
        let k = self
            .buf
            .iter()
            .zip(RESET_REPLY)
            .take_while(|(a, b)| a == b)
            .count();
        if k == RESET_REPLY.len() {
            self.take(k);
            return ReplyEvent::Complete {
                kind: ReplyKind::Reset,
                len: k,
                crc_ok: true,
            };
        }
        if k == self.buf.len() {
            return ReplyEvent::NeedMore;
        }
        // `R` occurs once in RESETBE6F, so no reset can start inside a matched prefix.
        let n = if k > 0 {
            k
        } else {
            self.buf.iter().take_while(|&&b| b != b'R').count()
        };
        self.unframed(n)
    }
}

/// Whether an ASCII reply (CR included or not) ends in the correct 4-hex-digit CRC.
pub fn ascii_crc_ok(line: &[u8]) -> bool {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    let Some(split) = line.len().checked_sub(4) else {
        return false;
    };
    parse_hex(&line[split..]) == Some(u32::from(crc16(&line[..split])))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The GUIDE4 p.15 BX example, rebuilt in wire order (header + 87-byte body + body CRC).
    pub(crate) fn guide_bx() -> Vec<u8> {
        crate::codec::bx::tests::guide_example_bytes()
    }

    fn drain(f: &mut ReplyFramer) -> Vec<(ReplyEvent, Vec<u8>)> {
        let mut out = Vec::new();
        loop {
            let e = f.next_event();
            if e == ReplyEvent::NeedMore {
                return out;
            }
            out.push((e, f.frame().to_vec()));
        }
    }

    #[test]
    fn binary_reply_with_cr_inside_framed_by_length() {
        let bx = guide_bx();
        let mut f = ReplyFramer::new();
        f.expect(ReplyExpectation::Binary);
        for chunk in bx.chunks(1) {
            f.push(chunk);
            let ev = drain(&mut f);
            if f.pending() == 0 {
                assert_eq!(ev.len(), 1);
                assert_eq!(
                    ev[0].0,
                    ReplyEvent::Complete {
                        kind: ReplyKind::Binary,
                        len: 95,
                        crc_ok: true
                    }
                );
                assert_eq!(ev[0].1, bx);
            } else {
                assert!(ev.is_empty());
            }
        }
        // A body CRC error is reported, not hidden.
        let mut bad = bx.clone();
        bad[10] ^= 1;
        f.expect(ReplyExpectation::Binary);
        f.push(&bad);
        assert_eq!(
            f.next_event(),
            ReplyEvent::Complete {
                kind: ReplyKind::Binary,
                len: 95,
                crc_ok: false
            }
        );
    }

    #[test]
    fn error_reply_to_bx_is_ascii() {
        let mut f = ReplyFramer::new();
        f.expect(ReplyExpectation::Binary);
        f.push(b"ERROR0C4E42\r");
        assert_eq!(
            f.next_event(),
            ReplyEvent::Complete {
                kind: ReplyKind::Ascii,
                len: 12,
                crc_ok: true
            }
        );
        assert_eq!(f.next_event(), ReplyEvent::NeedMore);
    }

    #[test]
    fn bad_header_and_implausible_length_pass_through() {
        let mut bx = guide_bx();
        bx[4] ^= 0xFF;
        let mut f = ReplyFramer::new();
        f.expect(ReplyExpectation::Binary);
        f.push(&bx);
        assert_eq!(
            f.next_event(),
            ReplyEvent::Invalid(FrameProblem::BadHeaderCrc {
                expected: 0x2313 ^ 0xFF,
                computed: 0x2313
            })
        );
        assert_eq!(f.next_event(), ReplyEvent::Unframed(95));
        f.push(b"more");
        assert_eq!(f.next_event(), ReplyEvent::Unframed(4));
        // A header with a consistent CRC but a 1-byte body is implausible.
        let mut h = vec![0xC4, 0xA5, 0x01, 0x00];
        let c = crc16(&h);
        h.extend_from_slice(&c.to_le_bytes());
        f.expect(ReplyExpectation::Binary);
        f.push(&h);
        assert_eq!(
            f.next_event(),
            ReplyEvent::Invalid(FrameProblem::ImplausibleLength(1))
        );
        assert_eq!(f.next_event(), ReplyEvent::Unframed(6));
    }

    #[test]
    fn unsolicited_reset_anywhere() {
        const RESET: ReplyEvent = ReplyEvent::Complete {
            kind: ReplyKind::Reset,
            len: 10,
            crc_ok: true,
        };
        let mut f = ReplyFramer::new();
        f.push(b"xyRESET");
        assert_eq!(f.next_event(), ReplyEvent::Unframed(2));
        assert_eq!(f.frame(), b"xy");
        assert_eq!(f.next_event(), ReplyEvent::NeedMore);
        f.push(b"BE6F\r");
        assert_eq!(f.next_event(), RESET);
        f.push(b"RESEX");
        assert_eq!(f.next_event(), ReplyEvent::Unframed(4));
        assert_eq!(f.next_event(), ReplyEvent::Unframed(1));
        // A reset in place of a reply.
        f.expect(ReplyExpectation::Binary);
        f.push(RESET_REPLY);
        assert_eq!(f.next_event(), RESET);
    }

    #[test]
    fn ascii_bound_and_stale_bytes() {
        let mut f = ReplyFramer::with_options(FramerOptions::default().with_max_ascii_len(8));
        f.expect(ReplyExpectation::Ascii);
        f.push(b"OKAYA896\r");
        assert_eq!(
            f.next_event(),
            ReplyEvent::Invalid(FrameProblem::AsciiTooLong { max: 8 })
        );
        assert_eq!(f.next_event(), ReplyEvent::Unframed(9));
        // Stale partial bytes before a new command are reported unframed first.
        let mut f = ReplyFramer::new();
        f.expect(ReplyExpectation::Ascii);
        f.push(b"OKA");
        assert_eq!(f.next_event(), ReplyEvent::NeedMore);
        f.expect(ReplyExpectation::Ascii);
        f.push(b"OKAYA896\r");
        assert_eq!(f.next_event(), ReplyEvent::Unframed(3));
        assert_eq!(
            f.next_event(),
            ReplyEvent::Complete {
                kind: ReplyKind::Ascii,
                len: 9,
                crc_ok: true
            }
        );
        assert!(ascii_crc_ok(b"001414\r"));
        assert!(!ascii_crc_ok(b"001415\r"));
        assert!(!ascii_crc_ok(b"14\r"));
    }

    #[derive(Debug, Clone)]
    enum Step {
        Push(Vec<u8>),
        Expect(bool),
        Cancel,
    }

    fn step() -> impl Strategy<Value = Step> {
        let piece = prop_oneof![
            proptest::collection::vec(any::<u8>(), 0..40),
            Just(RESET_REPLY.to_vec()),
            Just(b"OKAYA896\r".to_vec()),
            Just(guide_bx()),
            Just(guide_bx()[..50].to_vec()),
            Just(vec![0xC4, 0xA5]),
        ];
        prop_oneof![
            4 => piece.prop_map(Step::Push),
            2 => any::<bool>().prop_map(Step::Expect),
            1 => Just(Step::Cancel),
        ]
    }

    proptest! {
        /// Every byte is accounted for exactly once, in order.
        #[test]
        fn never_drops_bytes(steps in proptest::collection::vec(step(), 0..20)) {
            let mut f = ReplyFramer::with_options(FramerOptions::default().with_max_ascii_len(64));
            let mut input = Vec::new();
            let mut output = Vec::new();
            for s in steps {
                match s {
                    Step::Push(b) => { input.extend_from_slice(&b); f.push(&b); }
                    Step::Expect(bin) => f.expect(if bin { ReplyExpectation::Binary } else { ReplyExpectation::Ascii }),
                    Step::Cancel => f.cancel(),
                }
                for (e, bytes) in drain(&mut f) {
                    match e {
                        ReplyEvent::Complete { len, .. } | ReplyEvent::Unframed(len) => {
                            prop_assert_eq!(len, bytes.len());
                            prop_assert!(len > 0);
                            output.extend_from_slice(&bytes);
                        }
                        ReplyEvent::Invalid(_) => {}
                        ReplyEvent::NeedMore => unreachable!(),
                    }
                }
            }
            prop_assert_eq!(output.len() + f.pending(), input.len());
            prop_assert_eq!(&input[..output.len()], &output[..]);
        }
    }
}
