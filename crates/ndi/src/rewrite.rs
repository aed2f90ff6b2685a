//! Rewriting of the poses in BX and TX replies, for the correcting proxy.
//!
//! The rewriter is fed the bytes of one reply in arbitrary chunks, as they arrive from the device. A
//! reply it may rewrite (started as [`RewriteFormat::Bx`] or [`RewriteFormat::Tx`]) is held whole, in
//! a fixed buffer allocated once ([`MAX_HELD`] bytes), until its CRC is known: the corrector is
//! called as each valid tool's pose and indicator value complete (the indicator follows the pose
//! in both formats, and is passed so that a 5DOF sensor, whose indicator is always 0, can be told
//! apart), and when the reply ends
//! - with a right CRC, the rewritten reply goes out (its CRC refitted);
//! - with a wrong CRC, the bytes the device sent go out byte-exact (the client sees exactly the
//!   device's bad CRC, and nothing computed from corrupted bytes reaches it).
//!
//! A client cannot use a reply before its last byte, so the price is the write of the held bytes at
//! the end. A reply cut short stays held until [`PoseRewriter::flush`] (or the next
//! [`PoseRewriter::start`]) lets its bytes out unchanged; what follows passes through. The length
//! never changes. The outgoing CRC is `crc_in ⊕ CRC(body_in) ⊕ CRC(body_out)`: CRC-16/ARC with init 0
//! and no final XOR is linear over messages of equal length.
//!
//! A BX reply is copied into the hold as it comes (a copy per `push`, whatever the chunks) and its
//! body parsed a field at a time over what is held: a valid tool's pose goes to the callback as
//! soon as its 32 bytes are held, and the two CRCs are taken in one pass each when the reply is
//! whole. A TX reply goes a character at a time (its fields are text of variable extent).
//!
//! One file of about 850 lines: the hold, the BX and the TX state machines share the output cursor,
//! the CRC bookkeeping and the status-flag rule; split by format each would need them exported.
//!
//! Anything that is not a well-formed reply (an ASCII `ERROR` to BX, a bad header CRC, an implausible
//! length, an unknown status) passes through unchanged until [`PoseRewriter::start`] is called for the
//! next reply. With a corrector that changes nothing the output equals the input byte for byte, for
//! every input. No allocation, no panics.
//!
//! ```
//! use emcal_ndi::{PoseRewriter, RewriteFormat, codec::Reply, codec::bx::*};
//! let reply = BxReply {
//!     handles: vec![BxHandle { handle: 0x0A, data: HandleData::Valid {
//!         q: [1.0, 0.0, 0.0, 0.0], t: [1.0, 2.0, 3.0], rms: 0.0, port_status: 0x31, frame: 1 } }],
//!     system_status: 0,
//! };
//! let input = reply.to_bytes().unwrap();
//! let mut rw = PoseRewriter::new();
//! rw.start(RewriteFormat::Bx);
//! let mut out = [0u8; 256];
//! let mut shift = |_h: u8, _ind: f64, _q: &mut [f64; 4], t: &mut [f64; 3]| {
//!     t[0] += 0.5;
//!     true
//! };
//! let n = rw.push(&input, &mut out, &mut shift).unwrap();
//! let fixed = BxReply::decode(&out[..n]).unwrap(); // CRC right
//! assert!(matches!(fixed.handles[0].data, HandleData::Valid { t: [1.5, 2.0, 3.0], .. }));
//! ```

use crate::codec::bx::{
    BxHandle, HEADER_LEN, HandleData, START, STATUS_DISABLED, STATUS_MISSING, STATUS_VALID,
};
use crate::codec::tx::{
    ERR_WIDTH, POSE_TEXT_LEN, Q_SCALE, Q_WIDTH, parse_fixed, parse_pose_text, write_pose_text,
};
use crate::crc::{Crc16, crc16};
use crate::error::{Error, Result};
use crate::hex::{parse_hex, write_hex};

/// The most bytes the rewriter ever holds back: the longest BX reply it rewrites (header, a
/// 32 KiB body, CRC), more than the longest ASCII reply the reply framer accepts. `push` needs
/// `input.len() + held()` bytes of output room, at most `input.len() + MAX_HELD`. A reply longer
/// than this passes through unchanged from the byte that does not fit.
pub const MAX_HELD: usize = HEADER_LEN + MAX_BODY + 2;

/// BX pose: 7 little-endian f32.
const BX_POSE_LEN: usize = 28;
/// The BX indicator value (RMS error, f32) after the pose: held with it until the callback.
const BX_INDICATOR_LEN: usize = 4;
/// Bytes after the BX pose and indicator of a valid handle: port status, frame.
const BX_AFTER_POSE: usize = 8;
/// Plausible BX body lengths (as the reply framer's defaults).
const MIN_BODY: usize = 3;
const MAX_BODY: usize = 32 * 1024;

/// What kind of reply the rewriter is about to see.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RewriteFormat {
    /// A reply to BX (binary, or an ASCII error that passes through).
    Bx,
    /// A reply to TX.
    Tx,
    /// Not a pose reply: everything passes through.
    Passthrough,
}

/// What the rewriter hands the tools of a reply to, as it parses them: the one decode of a
/// pose reply on the proxy's path (the wire's correction and the log's raw record both come from
/// it). Any `FnMut(handle, indicator, q, t) -> bool` closure is one that only corrects.
pub trait ToolVisitor {
    /// A valid tool's pose (quaternion scalar first, mm) and indicator value (BX: the f32
    /// widened; TX: on the 10⁻⁴ grid, as the codecs decode it), as soon as they are held: correct
    /// the pose in place and return whether it changed. Not called while observing
    /// ([`PoseRewriter::observe`]).
    fn correct(&mut self, handle: u8, indicator: f64, q: &mut [f64; 4], t: &mut [f64; 3]) -> bool;

    /// A BX handle as the device sent it (the pose before [`Self::correct`]), once all its bytes
    /// are held, in reply order: what `codec::bx::visit_body` would give for it. Whether the
    /// body decoded whole is known when the reply ends ([`PoseRewriter::bx_decoded`]). The default
    /// does nothing.
    fn bx_handle(&mut self, handle: &BxHandle) {
        let _ = handle;
    }
}

impl<F> ToolVisitor for F
where
    F: FnMut(u8, f64, &mut [f64; 4], &mut [f64; 3]) -> bool,
{
    fn correct(&mut self, handle: u8, indicator: f64, q: &mut [f64; 4], t: &mut [f64; 3]) -> bool {
        self(handle, indicator, q, t)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BxBody {
    Count,
    Handle {
        left: u8,
    },
    Status {
        left: u8,
        handle: u8,
    },
    Pose {
        left: u8,
        handle: u8,
    },
    /// The `n` bytes left of the port status and frame after a valid tool's pose, or a missing
    /// tool's (`tool` holds it).
    Skip {
        left: u8,
        n: usize,
    },
    /// Every handle parsed: the system status follows.
    End,
    /// The rest goes out as it came.
    Tail,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TxBody {
    Count { got: usize, value: u8 },
    Handle { left: u8, got: usize, value: u8 },
    First { left: u8, handle: u8 },
    Pose { left: u8, handle: u8, got: usize },
    ToLf { left: u8 },
    Tail,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Passthrough,
    /// A BX header being held (`raw` holds its first bytes).
    BxHeader,
    /// A BX body of `n` bytes being held: the first `pos` parsed (and rewritten into `cooked`),
    /// `parse` what comes at `pos`; its CRC follows.
    BxBody {
        n: usize,
        pos: usize,
        parse: BxBody,
    },
    Tx(TxBody),
}

/// Rewrites the poses of BX and TX replies as their bytes stream through. See the module docs.
#[derive(Clone)]
pub struct PoseRewriter {
    state: State,
    /// Held TX pose and indicator text.
    pose: [u8; POSE_TEXT_LEN + ERR_WIDTH],
    /// A TX body's CRC as it came and as rewritten, running (byte by byte through the delay
    /// lines); a BX body's are taken of the held body in one pass each when it is whole.
    crc_in: Crc16,
    crc_out: Crc16,
    /// TX: the last (up to) 4 input and output bytes, not yet in `crc_in` / `crc_out`.
    ring_in: Ring,
    ring_out: Ring,
    changed: bool,
    complete: bool,
    /// The reply held so far, as it came (`raw`) and as rewritten (`cooked`, never longer).
    raw: Box<[u8]>,
    raw_len: usize,
    cooked: Box<[u8]>,
    cooked_len: usize,
    /// Bytes at the front of `raw` left from the previous reply when `start` was called: they go
    /// out first, unchanged.
    pending_len: usize,
    /// Whether the reply that ended had a right CRC.
    crc_ok: bool,
    /// Port status bits set on every tool whose pose the callback changed ([`Self::set_status_flags`]).
    status_flags: u32,
    /// Whether the tool being passed changed (its port status takes `status_flags`).
    flag_tool: bool,
    /// TX: characters of the current tool passed since its pose.
    tx_after: usize,
    /// Observing ([`Self::observe`]): the bytes went out as they came; `raw` only parses them.
    observe: bool,
    /// The BX handle being parsed (its port status and frame filled in when held).
    tool: BxHandle,
    /// Where the BX body's system status starts, once every handle parsed cleanly.
    handles_end: Option<usize>,
    /// Whether the BX reply that ended decoded whole (see [`Self::bx_decoded`]).
    bx_decoded: bool,
}

impl std::fmt::Debug for PoseRewriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PoseRewriter")
            .field("state", &self.state)
            .field("held", &self.held())
            .field("changed", &self.changed)
            .field("complete", &self.complete)
            .finish_non_exhaustive()
    }
}

impl Default for PoseRewriter {
    fn default() -> Self {
        Self::new()
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Ring {
    bytes: [u8; 4],
    len: usize,
}

impl Ring {
    /// Push a byte; the byte that falls out (if the ring was full) is returned.
    fn push(&mut self, b: u8) -> Option<u8> {
        if self.len < 4 {
            self.bytes[self.len] = b;
            self.len += 1;
            None
        } else {
            let old = self.bytes[0];
            self.bytes.copy_within(1.., 0);
            self.bytes[3] = b;
            Some(old)
        }
    }
    fn as_slice(&self) -> &[u8] {
        &self.bytes[..self.len]
    }
    fn clear(&mut self) {
        self.len = 0;
    }
}

/// Output cursor over the caller's buffer (its size was checked up front).
struct Out<'a> {
    buf: &'a mut [u8],
    n: usize,
}

impl Out<'_> {
    fn put(&mut self, b: u8) {
        if let Some(slot) = self.buf.get_mut(self.n) {
            *slot = b;
            self.n += 1;
        }
    }
    /// As many of `bytes` as fit, in one copy (the same bytes as [`Out::put`] of each).
    fn put_all(&mut self, bytes: &[u8]) {
        let k = bytes.len().min(self.buf.len().saturating_sub(self.n));
        if let (Some(dst), Some(src)) = (self.buf.get_mut(self.n..self.n + k), bytes.get(..k)) {
            dst.copy_from_slice(src);
            self.n += k;
        }
    }
}

impl PoseRewriter {
    /// A rewriter in pass-through mode.
    pub fn new() -> Self {
        Self {
            state: State::Passthrough,
            pose: [0; POSE_TEXT_LEN + ERR_WIDTH],
            crc_in: Crc16::new(),
            crc_out: Crc16::new(),
            ring_in: Ring::default(),
            ring_out: Ring::default(),
            changed: false,
            complete: false,
            raw: vec![0; MAX_HELD].into_boxed_slice(),
            raw_len: 0,
            cooked: vec![0; MAX_HELD].into_boxed_slice(),
            cooked_len: 0,
            pending_len: 0,
            crc_ok: false,
            status_flags: 0,
            flag_tool: false,
            tx_after: 0,
            observe: false,
            tool: BxHandle {
                handle: 0,
                data: HandleData::Disabled,
            },
            handles_end: None,
            bx_decoded: false,
        }
    }

    /// Port status bits to set (OR) on every tool whose pose the callback changes, from the next
    /// tool on (the proxy's `--flag-distortion`: 0x80, "partially out of volume"); 0 sets none.
    /// The CRC follows by the same linear rule as the poses.
    pub fn set_status_flags(&mut self, bits: u32) {
        self.status_flags = bits;
    }

    /// The port status byte or character `b` at `index` (BX: byte of the little-endian u32; TX:
    /// hex digit, most significant first) with [`Self::set_status_flags`]'s bits.
    fn flagged(&mut self, b: u8, index: usize, tx: bool) -> u8 {
        let out = if tx {
            let shift = 4 * (7 - index.min(7));
            let nibble = (self.status_flags >> shift) & 0xF;
            match char::from(b).to_digit(16) {
                Some(d) if nibble != 0 => {
                    let mut c = [b];
                    write_hex(&mut c, d | nibble);
                    c[0]
                }
                _ => b,
            }
        } else {
            b | self
                .status_flags
                .to_le_bytes()
                .get(index)
                .copied()
                .unwrap_or(0)
        };
        self.changed |= out != b;
        out
    }

    /// Get ready for the reply to the command just sent. Bytes still held from an unfinished previous
    /// reply are not lost: they go out unchanged, first, at the next `push` or `flush`.
    pub fn start(&mut self, format: RewriteFormat) {
        self.begin(format, false);
    }

    /// Like [`Self::start`], but nothing is held or changed: the reply's bytes go out as they
    /// come, and a BX reply is parsed as they pass for [`ToolVisitor::bx_handle`] (never
    /// [`ToolVisitor::correct`]) and [`Self::bx_decoded`]; a TX reply passes through (the proxy
    /// without a calibration, which logs what it forwards).
    pub fn observe(&mut self, format: RewriteFormat) {
        let format = match format {
            RewriteFormat::Bx => RewriteFormat::Bx,
            RewriteFormat::Tx | RewriteFormat::Passthrough => RewriteFormat::Passthrough,
        };
        self.begin(format, true);
    }

    fn begin(&mut self, format: RewriteFormat, observe: bool) {
        // Observed bytes already went out: only held ones are pending.
        self.raw_len = self.held();
        self.observe = observe;
        self.handles_end = None;
        self.bx_decoded = false;
        self.pending_len = self.raw_len;
        self.cooked_len = 0;
        self.state = match format {
            RewriteFormat::Bx => State::BxHeader,
            RewriteFormat::Tx => State::Tx(TxBody::Count { got: 0, value: 0 }),
            RewriteFormat::Passthrough => State::Passthrough,
        };
        self.crc_in = Crc16::new();
        self.crc_out = Crc16::new();
        self.ring_in.clear();
        self.ring_out.clear();
        self.changed = false;
        self.complete = false;
        self.crc_ok = false;
    }

    /// Drop every held byte (they were meant for a client that left) and pass through.
    pub fn discard(&mut self) {
        self.start(RewriteFormat::Passthrough);
        self.raw_len = 0;
        self.pending_len = 0;
    }

    /// Bytes currently held back (none while observing).
    pub fn held(&self) -> usize {
        if self.observe { 0 } else { self.raw_len }
    }

    /// Whether the reply has ended (body CRC or final CR seen).
    pub fn is_complete(&self) -> bool {
        self.complete
    }

    /// Whether the reply that ended had a right CRC (a reply with a wrong one went out as it came).
    pub fn crc_ok(&self) -> bool {
        self.crc_ok
    }

    /// Whether the BX reply that ended decoded whole as transforms, as `codec::bx::visit_body`
    /// would (the handle count, every handle with a known status and all its bytes, the two
    /// system status bytes, nothing more): then the handles [`ToolVisitor::bx_handle`] saw are
    /// the reply's. Says nothing of its CRC ([`Self::crc_ok`]).
    pub fn bx_decoded(&self) -> bool {
        self.bx_decoded
    }

    /// Whether an output byte of this reply differs from its input byte (so far: of the held
    /// rewrite; a reply that went out as it came changed nothing).
    pub fn changed(&self) -> bool {
        self.changed
    }

    /// Emit every held byte unchanged (e.g. the reply was cut short, or its rest comes late) and
    /// pass everything through from here on: the rest of a BX reply is still parsed as it passes,
    /// as [`Self::observe`] does (nothing more corrected). Returns the bytes written; `out` needs
    /// [`held`](Self::held) bytes.
    pub fn flush(&mut self, out: &mut [u8]) -> Result<usize> {
        let need = self.held();
        if out.len() < need {
            return Err(Error::OutputTooSmall {
                need,
                have: out.len(),
            });
        }
        let mut o = Out { buf: out, n: 0 };
        o.put_all(self.raw.get(..need).unwrap_or_default());
        if self.pending_len > 0 {
            // A previous reply's bytes: none of this one's are held yet.
            self.raw_len = 0;
            self.pending_len = 0;
        }
        match self.state {
            State::BxHeader | State::BxBody { .. } => {
                self.observe = true;
                self.changed = false;
            }
            State::Passthrough | State::Tx(_) => self.discard(),
        }
        Ok(o.n)
    }

    /// Feed reply bytes; the bytes that may go out are written to `out` and their count returned.
    /// `out` must have room for `input.len() + held()` bytes ([`Error::OutputTooSmall`] otherwise,
    /// with nothing consumed). `corrector` ([`ToolVisitor`], or a closure
    /// `(handle, indicator, q, t) -> bool`) gets each valid tool's pose to correct, once, and each
    /// BX handle as it came.
    pub fn push<F>(&mut self, input: &[u8], out: &mut [u8], corrector: &mut F) -> Result<usize>
    where
        F: ToolVisitor,
    {
        let need = input.len() + self.held();
        if out.len() < need {
            return Err(Error::OutputTooSmall {
                need,
                have: out.len(),
            });
        }
        let mut o = Out { buf: out, n: 0 };
        if self.pending_len > 0 {
            o.put_all(&self.raw[..self.pending_len]);
            self.raw_len = 0;
            self.pending_len = 0;
        }
        let mut rest = input;
        while let Some(&b) = rest.first() {
            match self.state {
                State::Passthrough => {
                    o.put_all(rest);
                    break;
                }
                State::BxHeader | State::BxBody { .. } => {
                    let k = self.bx_hold(rest, &mut o, corrector);
                    rest = rest.get(k..).unwrap_or_default();
                }
                State::Tx(_) => {
                    self.held_byte(b, &mut o, corrector);
                    rest = rest.get(1..).unwrap_or_default();
                }
            }
        }
        Ok(o.n)
    }

    /// Holds the next bytes of a BX reply (as many of `rest` as the reply still lacks: the header,
    /// then the body and its CRC, whose length the header gives), parses and rewrites what is
    /// newly held ([`Self::bx_parse`]) and, when the reply is whole or turns out not to be one,
    /// lets it out ([`Self::bx_end`], [`Self::let_out`]). Returns how many bytes of `rest` it took.
    fn bx_hold<F>(&mut self, rest: &[u8], o: &mut Out<'_>, corrector: &mut F) -> usize
    where
        F: ToolVisitor,
    {
        let total = match self.state {
            State::BxBody { n, .. } => HEADER_LEN + n + 2,
            _ => HEADER_LEN,
        };
        let k = total.saturating_sub(self.raw_len).min(rest.len());
        let (Some(dst), Some(src)) = (
            self.raw.get_mut(self.raw_len..self.raw_len + k),
            rest.get(..k),
        ) else {
            // Never (the hold has room for the longest reply): out as it came, the rest passes.
            self.let_out(o);
            return 0;
        };
        dst.copy_from_slice(src);
        self.raw_len += k;
        if self.observe {
            o.put_all(src);
        }
        if matches!(self.state, State::BxHeader) {
            self.bx_header(o);
        } else {
            self.bx_parse(corrector);
            if self.raw_len == total {
                self.bx_end(o);
            }
        }
        k
    }

    /// The held bytes of a BX header so far: a wrong start, a bad header CRC or an implausible
    /// length let them out as they came (the rest of the reply passes through); a whole right
    /// header starts the body.
    fn bx_header(&mut self, o: &mut Out<'_>) {
        let h = &self.raw[..self.raw_len.min(HEADER_LEN)];
        if h.iter().zip(START).any(|(&b, s)| b != s) {
            self.let_out(o);
            return;
        }
        let Some(h) = h.first_chunk::<HEADER_LEN>() else {
            return;
        };
        let n = usize::from(u16::from_le_bytes([h[2], h[3]]));
        let ok = crc16(&h[..4]) == u16::from_le_bytes([h[4], h[5]]);
        if ok && (MIN_BODY..=MAX_BODY).contains(&n) {
            let h = *h;
            if let Some(c) = self.cooked.get_mut(..HEADER_LEN) {
                c.copy_from_slice(&h);
            }
            self.cooked_len = HEADER_LEN;
            self.state = State::BxBody {
                n,
                pos: 0,
                parse: BxBody::Count,
            };
        } else {
            self.let_out(o);
        }
    }

    /// Everything held goes out as it came and the rest of the reply passes through (not a reply
    /// the rewriter follows).
    fn let_out(&mut self, o: &mut Out<'_>) {
        o.put_all(self.raw.get(..self.held()).unwrap_or_default());
        self.raw_len = 0;
        self.cooked_len = 0;
        self.changed = false;
        self.state = State::Passthrough;
    }

    /// Parses the BX body bytes held since the last call, a field at a time, writing each as
    /// rewritten into `cooked` at its place: the count, handle and status bytes as they came, a
    /// valid tool's pose once its 28 bytes and the 4 of its indicator are held (the callback's
    /// pose, narrowed to f32, the indicator as it came), the 8 bytes after it or a missing tool's
    /// as they came (the port status of a changed tool with the status flags), from an unknown
    /// status, the end of the handle count or a pose the body cuts short on, the rest as it came.
    fn bx_parse<F>(&mut self, corrector: &mut F)
    where
        F: ToolVisitor,
    {
        let State::BxBody {
            n,
            mut pos,
            mut parse,
        } = self.state
        else {
            return;
        };
        let next_handle = |left: u8| {
            if left <= 1 {
                BxBody::End
            } else {
                BxBody::Handle { left: left - 1 }
            }
        };
        // Both buffers taken out for the loop (an empty boxed slice in their place allocates
        // nothing); `cooked` is as long as `raw`.
        let raw = std::mem::take(&mut self.raw);
        let mut cooked = std::mem::take(&mut self.cooked);
        let body = raw
            .get(HEADER_LEN..self.raw_len.min(HEADER_LEN + n))
            .unwrap_or_default();
        let out = cooked.get_mut(HEADER_LEN..).unwrap_or_default();
        while let Some(&b) = body.get(pos) {
            parse = match parse {
                BxBody::Count | BxBody::Handle { .. } | BxBody::Status { .. } => {
                    if let Some(c) = out.get_mut(pos) {
                        *c = b;
                    }
                    pos += 1;
                    match parse {
                        BxBody::Count if b == 0 => BxBody::End,
                        BxBody::Count => BxBody::Handle { left: b },
                        BxBody::Handle { left } => {
                            self.flag_tool = false;
                            BxBody::Status { left, handle: b }
                        }
                        BxBody::Status { left, handle } => match b {
                            STATUS_VALID => BxBody::Pose { left, handle },
                            STATUS_MISSING => {
                                self.tool = BxHandle {
                                    handle,
                                    data: HandleData::Missing {
                                        port_status: 0,
                                        frame: 0,
                                    },
                                };
                                BxBody::Skip {
                                    left,
                                    n: BX_AFTER_POSE,
                                }
                            }
                            STATUS_DISABLED => {
                                corrector.bx_handle(&BxHandle {
                                    handle,
                                    data: HandleData::Disabled,
                                });
                                next_handle(left)
                            }
                            _ => BxBody::Tail,
                        },
                        other => other,
                    }
                }
                BxBody::Pose { left, handle } => {
                    const LEN: usize = BX_POSE_LEN + BX_INDICATOR_LEN;
                    if n - pos < LEN {
                        // The body ends inside the pose: it goes out as it came.
                        BxBody::Tail
                    } else if let (Some(held), Some(dst)) = (
                        body.get(pos..pos + LEN)
                            .and_then(|s| s.first_chunk::<LEN>()),
                        out.get_mut(pos..pos + LEN),
                    ) {
                        let fixed = self.bx_pose(handle, held, dst, corrector);
                        self.flag_tool = fixed && self.status_flags != 0;
                        pos += LEN;
                        BxBody::Skip {
                            left,
                            n: BX_AFTER_POSE,
                        }
                    } else {
                        // Not all held yet.
                        break;
                    }
                }
                BxBody::Skip { left, n: k } => {
                    let m = k.min(body.len() - pos);
                    if let (Some(src), Some(dst)) =
                        (body.get(pos..pos + m), out.get_mut(pos..pos + m))
                    {
                        dst.copy_from_slice(src);
                        if self.flag_tool {
                            // The port status follows the pose and its 4 indicator bytes: the
                            // first 4 of the 8.
                            for (i, (d, &s)) in dst.iter_mut().zip(src).enumerate() {
                                let index = BX_AFTER_POSE - (k - i);
                                if index < 4 {
                                    *d = self.flagged(s, index, false);
                                }
                            }
                        }
                    }
                    pos += m;
                    if k == m {
                        // The tool's port status and frame, as they came, end it.
                        // (A new value, not `tool` patched in place and read back at once.)
                        if let Some(&[a, b, c, d, e, f, g, h]) = body.get(pos - BX_AFTER_POSE..pos)
                        {
                            let port_status = u32::from_le_bytes([a, b, c, d]);
                            let frame = u32::from_le_bytes([e, f, g, h]);
                            let data = match self.tool.data {
                                HandleData::Valid { q, t, rms, .. } => HandleData::Valid {
                                    q,
                                    t,
                                    rms,
                                    port_status,
                                    frame,
                                },
                                _ => HandleData::Missing { port_status, frame },
                            };
                            corrector.bx_handle(&BxHandle {
                                handle: self.tool.handle,
                                data,
                            });
                        }
                        next_handle(left)
                    } else {
                        BxBody::Skip { left, n: k - m }
                    }
                }
                BxBody::End | BxBody::Tail => {
                    if parse == BxBody::End {
                        self.handles_end = Some(pos);
                    }
                    if let (Some(src), Some(dst)) = (body.get(pos..), out.get_mut(pos..body.len()))
                    {
                        dst.copy_from_slice(src);
                    }
                    pos = body.len();
                    BxBody::Tail
                }
            };
        }
        self.cooked_len = HEADER_LEN + pos;
        self.raw = raw;
        self.cooked = cooked;
        self.state = State::BxBody { n, pos, parse };
    }

    /// A valid BX tool's held pose and indicator (`held`: 7 f32 and 1, little-endian) through the
    /// callback into `dst`: the callback's pose narrowed to f32 if it changed it, else the bytes
    /// as they came; the indicator as it came. Returns what the callback returned (false,
    /// uncalled, while observing). The tool as it came is kept in `tool` for its handle event.
    fn bx_pose<F>(
        &mut self,
        handle: u8,
        held: &[u8; BX_POSE_LEN + BX_INDICATOR_LEN],
        dst: &mut [u8],
        corrector: &mut F,
    ) -> bool
    where
        F: ToolVisitor,
    {
        let f = |i: usize| {
            f32::from_le_bytes([
                held[4 * i],
                held[4 * i + 1],
                held[4 * i + 2],
                held[4 * i + 3],
            ])
        };
        let (q32, t32, rms) = ([f(0), f(1), f(2), f(3)], [f(4), f(5), f(6)], f(7));
        self.tool = BxHandle {
            handle,
            data: HandleData::Valid {
                q: q32,
                t: t32,
                rms,
                port_status: 0,
                frame: 0,
            },
        };
        let indicator = f64::from(rms);
        let mut q = q32.map(f64::from);
        let mut t = t32.map(f64::from);
        let mut fields = *held;
        let fixed = !self.observe && corrector.correct(handle, indicator, &mut q, &mut t);
        if fixed {
            for (i, v) in q.iter().chain(&t).enumerate() {
                // Narrowing to the wire's f32 is the point here.
                #[allow(clippy::cast_possible_truncation)]
                fields[4 * i..4 * i + 4].copy_from_slice(&(*v as f32).to_le_bytes());
            }
            self.changed |= fields != *held;
        }
        dst.copy_from_slice(&fields);
        fixed
    }

    /// The whole BX reply is held (its body parsed): its CRC as it came decides. Right: the
    /// rewritten reply goes out, its CRC `crc_in ⊕ CRC(body_in) ⊕ CRC(body_out)`, that is the
    /// rewritten body's own (or, nothing changed, the bytes as they came, the same bytes); wrong:
    /// the bytes as they came. One CRC pass over each body.
    fn bx_end(&mut self, o: &mut Out<'_>) {
        let total = self.raw_len;
        let body_end = total.saturating_sub(2);
        let body_in = self.raw.get(HEADER_LEN..body_end).unwrap_or_default();
        let sent = match self.raw.get(body_end..total) {
            Some(&[lo, hi]) => u16::from_le_bytes([lo, hi]),
            _ => 0,
        };
        let crc_in = crc16(body_in);
        self.crc_ok = sent == crc_in;
        self.complete = true;
        self.bx_decoded = matches!(self.state, State::BxBody { n, .. }
            if self.handles_end == Some(n.saturating_sub(2)));
        if self.observe {
            // Its bytes went out as they came.
        } else if self.crc_ok && self.changed && self.cooked_len == body_end {
            let crc_out = crc16(self.cooked.get(HEADER_LEN..body_end).unwrap_or_default());
            let crc = sent ^ crc_in ^ crc_out;
            if let Some(c) = self.cooked.get_mut(body_end..total) {
                c.copy_from_slice(&crc.to_le_bytes());
            }
            o.put_all(self.cooked.get(..total).unwrap_or_default());
        } else {
            if !self.crc_ok {
                self.changed = false;
            }
            o.put_all(&self.raw[..total]);
        }
        self.raw_len = 0;
        self.cooked_len = 0;
        self.state = State::Passthrough;
    }

    /// One byte of a held TX reply: kept as it came and as rewritten; when the reply ends (or
    /// turns out not to be one), the rewritten bytes go out if its CRC is right, else the bytes as
    /// they came.
    fn held_byte<F>(&mut self, b: u8, o: &mut Out<'_>, corrector: &mut F)
    where
        F: ToolVisitor,
    {
        let Some(slot) = self.raw.get_mut(self.raw_len) else {
            // Longer than any reply the framer accepts: out as it came, the rest passes through.
            o.put_all(&self.raw[..self.raw_len]);
            o.put(b);
            self.discard();
            return;
        };
        *slot = b;
        self.raw_len += 1;
        // The rewritten bytes go straight into `cooked` (taken out for the call: an empty boxed
        // slice in its place allocates nothing). It never outgrows `raw`.
        let mut cooked = std::mem::take(&mut self.cooked);
        let mut s = Out {
            buf: cooked.get_mut(self.cooked_len..).unwrap_or_default(),
            n: 0,
        };
        match self.state {
            State::Tx(parse) => self.tx_byte(b, parse, &mut s, corrector),
            _ => s.put(b),
        }
        self.cooked_len += s.n;
        self.cooked = cooked;
        if matches!(self.state, State::Passthrough) {
            let rewritten = self.complete && self.crc_ok && self.cooked_len == self.raw_len;
            if rewritten {
                o.put_all(&self.cooked[..self.cooked_len]);
            } else {
                self.changed = false;
                o.put_all(&self.raw[..self.raw_len]);
            }
            self.raw_len = 0;
            self.cooked_len = 0;
        }
    }
    /// TX output goes through a 4-byte delay line so that the CRC (the last 4 characters before CR)
    /// can be fixed when the CR arrives.
    fn tx_emit(&mut self, b: u8, o: &mut Out<'_>) {
        if let Some(old) = self.ring_out.push(b) {
            self.crc_out.update_byte(old);
            o.put(old);
        }
    }

    fn tx_byte<F>(&mut self, b: u8, parse: TxBody, o: &mut Out<'_>, corrector: &mut F)
    where
        F: ToolVisitor,
    {
        if b == b'\r' {
            self.tx_end(parse, o);
            return;
        }
        if let Some(old) = self.ring_in.push(b) {
            self.crc_in.update_byte(old);
        }
        let hex = char::from(b).to_digit(16);
        let next_handle = |left: u8| {
            if left <= 1 {
                TxBody::Tail
            } else {
                TxBody::Handle {
                    left: left - 1,
                    got: 0,
                    value: 0,
                }
            }
        };
        let b = match parse {
            // After the pose: the error, then the 8 port status digits.
            TxBody::ToLf { .. } if self.flag_tool => {
                let i = self.tx_after;
                self.tx_after += 1;
                match i.checked_sub(ERR_WIDTH) {
                    Some(k) if k < 8 => self.flagged(b, k, true),
                    _ => b,
                }
            }
            TxBody::Handle { .. } => {
                self.flag_tool = false;
                b
            }
            _ => b,
        };
        if !matches!(parse, TxBody::Pose { .. } | TxBody::First { .. }) {
            self.tx_emit(b, o);
        }
        let parse = match parse {
            TxBody::Count { got, value } => match hex {
                // One hex digit fits a u8 nibble.
                Some(d) if got == 0 => TxBody::Count {
                    got: 1,
                    value: d as u8,
                },
                Some(d) => {
                    let n = (value << 4) | d as u8;
                    if n == 0 {
                        TxBody::Tail
                    } else {
                        TxBody::Handle {
                            left: n,
                            got: 0,
                            value: 0,
                        }
                    }
                }
                None => TxBody::Tail,
            },
            TxBody::Handle { left, got, value } => match hex {
                Some(d) if got == 0 => TxBody::Handle {
                    left,
                    got: 1,
                    value: d as u8,
                },
                Some(d) => TxBody::First {
                    left,
                    handle: (value << 4) | d as u8,
                },
                None => TxBody::Tail,
            },
            TxBody::First { left, handle } => {
                if b == b'+' || b == b'-' {
                    self.pose[0] = b;
                    TxBody::Pose {
                        left,
                        handle,
                        got: 1,
                    }
                } else {
                    self.tx_emit(b, o);
                    if b == b'\n' {
                        next_handle(left)
                    } else {
                        TxBody::ToLf { left }
                    }
                }
            }
            TxBody::Pose { left, handle, got } => {
                self.pose[got] = b;
                let got = got + 1;
                if got < POSE_TEXT_LEN + ERR_WIDTH {
                    TxBody::Pose { left, handle, got }
                } else {
                    let held = self.pose;
                    let (pose, indicator) = held.split_at(POSE_TEXT_LEN);
                    let mut raw = [0u8; POSE_TEXT_LEN];
                    raw.copy_from_slice(pose);
                    let mut fields = raw;
                    let parsed = parse_pose_text(&raw)
                        .zip(parse_fixed(indicator, Q_SCALE))
                        .map(|((q, t), e)| (q, t, e));
                    self.flag_tool = false;
                    // The indicator's characters go out with the pose.
                    self.tx_after = ERR_WIDTH;
                    if let Some((mut q, mut t, e)) = parsed
                        && corrector.correct(handle, e, &mut q, &mut t)
                    {
                        let q_in = parsed.map(|(q, _, _)| q);
                        write_pose_text(&mut fields, q, t);
                        if q_in == Some(q) {
                            // The rotation passed as reported: its characters as they came (the
                            // writer would renormalise the 4-decimal quaternion).
                            fields[..4 * Q_WIDTH].copy_from_slice(&raw[..4 * Q_WIDTH]);
                        }
                        self.changed |= fields != raw;
                        self.flag_tool = self.status_flags != 0;
                    }
                    for &c in fields.iter().chain(indicator) {
                        self.tx_emit(c, o);
                    }
                    if parsed.is_some() {
                        TxBody::ToLf { left }
                    } else {
                        TxBody::Tail
                    }
                }
            }
            TxBody::ToLf { left } => {
                if b == b'\n' {
                    next_handle(left)
                } else {
                    TxBody::ToLf { left }
                }
            }
            TxBody::Tail => TxBody::Tail,
        };
        self.state = State::Tx(parse);
    }

    fn tx_end(&mut self, parse: TxBody, o: &mut Out<'_>) {
        if let TxBody::Pose { got, .. } = parse {
            // The reply ended inside a pose: let it out unchanged (it is also the input).
            let held = self.pose;
            for &c in &held[..got] {
                self.tx_emit(c, o);
            }
        }
        let mut tail = [0u8; 4];
        let len = self.ring_out.len;
        tail[..len].copy_from_slice(self.ring_out.as_slice());
        self.crc_ok = self.ring_in.len == 4
            && parse_hex(self.ring_in.as_slice()) == Some(u32::from(self.crc_in.value()));
        let delta = self.crc_in.value() ^ self.crc_out.value();
        if delta != 0
            && len == 4
            && let Some(sent) = parse_hex(&tail)
        {
            // Four hex digits fit a u16.
            write_hex(&mut tail, u32::from(sent as u16 ^ delta));
        }
        o.put_all(&tail[..len]);
        o.put(b'\r');
        self.ring_out.clear();
        self.ring_in.clear();
        self.complete = true;
        self.state = State::Passthrough;
    }
}

#[cfg(test)]
mod tests;
