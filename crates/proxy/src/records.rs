//! Log records from decoded replies: the one BX/TX handle → [`ToolSample`] conversion (the proxy and
//! `emcal record` both use it), the 16-tool policy, and the per-reply results of the rewriter's
//! correction callback from which the proxy builds its corrected record.
//!
//! A [`FrameRecord`] holds at most [`MAX_TOOLS`] tools: of a reply with more, the first
//! [`MAX_TOOLS`] are logged and the rest counted as dropped (the wire still carries all of them,
//! corrected).

use emcal_log::{FrameRecord, MAX_TOOLS, Reason, ToolSample};
use emcal_ndi::codec::bx::{BxHandle, HandleData};
use emcal_ndi::codec::tx::{TxData, TxHandle};

use crate::policy::{CorrectStats, ToolOutcome, mark_record_into};

/// The log sample of one BX handle (floats widened to f64).
#[inline]
pub fn bx_tool(h: &BxHandle) -> ToolSample {
    match h.data {
        HandleData::Valid {
            q,
            t,
            rms,
            port_status,
            frame,
        } => ToolSample::ok(
            h.handle,
            q.map(f64::from),
            t.map(f64::from),
            f64::from(rms),
            port_status,
            frame,
        ),
        HandleData::Missing { port_status, frame } => {
            ToolSample::missing(h.handle, port_status, frame)
        }
        HandleData::Disabled => ToolSample::disabled(h.handle),
    }
}

/// The log sample of one TX handle.
pub fn tx_tool(h: &TxHandle) -> ToolSample {
    match h.data {
        TxData::Valid {
            q,
            t,
            err,
            port_status,
            frame,
        } => ToolSample::ok(h.handle, q, t, err, port_status, frame),
        TxData::Missing { port_status, frame } => ToolSample::missing(h.handle, port_status, frame),
        TxData::Disabled => ToolSample::disabled(h.handle),
        TxData::Unoccupied => ToolSample::unoccupied(h.handle),
    }
}

/// A raw record being filled tool by tool: keeps the first [`MAX_TOOLS`], counts the rest.
#[derive(Debug, Clone, Copy)]
pub struct RecordBuilder {
    record: FrameRecord,
    dropped: usize,
}

impl RecordBuilder {
    /// An empty record at `log_time`.
    pub fn new(log_time: u64) -> Self {
        RecordBuilder {
            record: FrameRecord::new(log_time),
            dropped: 0,
        }
    }

    /// Empties it for the next reply at `log_time` (writes no tool: the proxy reuses one).
    pub fn reset(&mut self, log_time: u64) {
        self.record.log_time = log_time;
        self.record.clear();
        self.dropped = 0;
    }

    /// Sets the record's log time (the proxy's, when the reply it was filled from ended).
    pub fn set_log_time(&mut self, log_time: u64) {
        self.record.log_time = log_time;
    }

    /// The record so far.
    pub fn record(&self) -> &FrameRecord {
        &self.record
    }

    /// How many tools did not fit so far.
    pub fn dropped(&self) -> usize {
        self.dropped
    }

    /// Adds the next tool (counted as dropped when the record is full).
    #[inline]
    pub fn push(&mut self, tool: ToolSample) {
        // Full is checked first, so that the per-frame path builds no error to drop.
        if self.record.len() >= MAX_TOOLS || self.record.push(tool).is_err() {
            self.dropped += 1;
        }
    }

    /// The record and how many tools did not fit.
    pub fn finish(self) -> (FrameRecord, usize) {
        (self.record, self.dropped)
    }
}

/// The raw record of a BX reply's handles (the first [`MAX_TOOLS`]) and how many were dropped.
pub fn bx_record<'a, I>(log_time: u64, handles: I) -> (FrameRecord, usize)
where
    I: IntoIterator<Item = &'a BxHandle>,
{
    let mut b = RecordBuilder::new(log_time);
    for h in handles {
        b.push(bx_tool(h));
    }
    b.finish()
}

/// What the correction callback did to one ok tool of the reply in flight.
#[derive(Debug, Clone, Copy)]
struct Fix {
    handle: u8,
    outcome: ToolOutcome,
    q: [f64; 4],
    t: [f64; 3],
}

const NO_FIX: Fix = Fix {
    handle: 0,
    outcome: ToolOutcome::Raw(Reason::NotOk),
    q: [0.0; 4],
    t: [0.0; 3],
};

/// The outcomes and poses the rewriter's callback produced for the ok tools of one reply, in
/// order (the first [`MAX_TOOLS`]; fixed capacity, no allocation). Cleared when a reply starts.
#[derive(Debug, Clone, Copy)]
pub struct Fixes {
    items: [Fix; MAX_TOOLS],
    len: usize,
}

impl Default for Fixes {
    fn default() -> Self {
        Fixes {
            items: [NO_FIX; MAX_TOOLS],
            len: 0,
        }
    }
}

impl Fixes {
    /// Forgets the previous reply.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Records the callback's result for the next ok tool: its outcome and its pose afterwards.
    pub fn push(&mut self, handle: u8, outcome: ToolOutcome, q: [f64; 4], t: [f64; 3]) {
        if let Some(slot) = self.items.get_mut(self.len) {
            *slot = Fix {
                handle,
                outcome,
                q,
                t,
            };
            self.len += 1;
        }
    }

    /// The corrected record of `raw` (decoded from the same reply), into `out`: its ok tools
    /// take the callback's outcomes in order, the others pass raw; every outcome is counted. An ok
    /// tool the callback did not see (the two disagree only on a reply the rewriter could not
    /// follow) is logged raw as not ok.
    pub fn corrected_into(
        &self,
        raw: &FrameRecord,
        out: &mut FrameRecord,
        stats: &mut CorrectStats,
    ) {
        let mut next = self.items.iter().take(self.len);
        mark_record_into(raw, out, stats, |tool| match next.next() {
            Some(f) if f.handle == tool.handle => (f.outcome, f.q, f.t),
            _ => (ToolOutcome::Raw(Reason::NotOk), tool.q, tool.t),
        });
    }
}
