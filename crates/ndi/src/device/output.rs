//! What one call into a [`VirtualDevice`](super::VirtualDevice) produces.

use std::time::Duration;

use super::source::SensorId;
use crate::CommSettings;

/// A side effect the transport must carry out, in the order given.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Effect {
    /// The device's line settings change. `after_reply: true` (COMM): the device switches right
    /// after the last byte of its reply has left, so the reply goes out at the old settings.
    /// `after_reply: false` (break, RESET, power-up): the device is already at `settings` and the
    /// reply goes out at them.
    CommChange {
        /// The new settings.
        settings: CommSettings,
        /// Whether the switch happens after the reply (true) or before it (false).
        after_reply: bool,
    },
    /// The device reset itself: every handle, the tracking mode and INIT were dropped.
    /// `hard`: a break, `RESET 1` or power-up (two beeps, `RESETBE6F` reply); otherwise `RESET 0`.
    Reset {
        /// Hard reset.
        hard: bool,
    },
    /// The device beeps `count` times (`BEEP n`, or 2 on a hard reset).
    Beep {
        /// Number of beeps.
        count: u8,
    },
}

/// Which reply carried a [`SentFrame`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyFormat {
    /// The binary BX reply (values are float32).
    Bx,
    /// The text TX reply (values carry TX rounding).
    Tx,
}

/// What the device reported for one handle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SentStatus {
    /// A transform, with the values exactly as the client decodes them (float32 for BX; TX
    /// rounding: quaternion to 1e-4, position to 0.01 mm, indicator to 1e-4).
    Valid {
        /// Orientation `[w, x, y, z]` as sent.
        q: [f64; 4],
        /// Position in mm as sent.
        t: [f64; 3],
        /// Indicator value as sent.
        rms: f64,
    },
    /// Reported missing (no transform). This includes an out-of-volume tool when the reply option
    /// did not ask for all transforms (0800).
    Missing,
    /// Reported disabled (the tool was unplugged).
    Disabled,
}

/// One handle of one BX/TX reply, as sent: what the transport writes to `--truth-log`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SentFrame {
    /// BX or TX.
    pub format: ReplyFormat,
    /// The port handle.
    pub handle: u8,
    /// The sensor behind the handle.
    pub sensor: SensorId,
    /// The frame number reported (for a disabled handle: the frame of the reply).
    pub frame: u32,
    /// The instant of that frame on the caller's clock (virtual in unpaced mode).
    pub instant: Duration,
    /// The port status reported (`None` for disabled handles, which carry none).
    pub port_status: Option<u32>,
    /// What was reported.
    pub status: SentStatus,
    /// The system status word of the reply.
    pub system_status: u16,
}

/// The result of feeding bytes or an event to the device.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Output {
    /// Reply bytes to send to the client, in order (replies to several commands are concatenated).
    pub reply: Vec<u8>,
    /// Side effects, in order.
    pub effects: Vec<Effect>,
    /// The handles reported by BX/TX replies in `reply`.
    pub sent: Vec<SentFrame>,
}

impl Output {
    /// Empties the output, keeping its allocations.
    pub fn clear(&mut self) {
        self.reply.clear();
        self.effects.clear();
        self.sent.clear();
    }

    /// Whether nothing at all was produced.
    pub fn is_empty(&self) -> bool {
        self.reply.is_empty() && self.effects.is_empty() && self.sent.is_empty()
    }
}
