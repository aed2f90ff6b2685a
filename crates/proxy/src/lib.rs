//! emcal-proxy: the correcting proxy's per-frame path, without I/O.
//!
//! - [`relay`]: the state machine between a navigation client and an NDI device (bytes in, bytes
//!   out, log records to the side); its `restore` submodule is the client-reset / device-restore
//!   machine.
//! - [`policy`]: which tools are corrected and how each outcome is counted; [`correct_tool`] is the
//!   one place a pose is corrected.
//! - [`records`]: the one BX/TX → log-record conversion and the 16-tool policy.
//! - [`latency`]: the added-latency histogram.
//! - [`monitor`]: the live distortion alarm (`--monitor`), a pure state machine fed corrected frames.
//! - [`igtl`]: frame records to OpenIGTLink `TRANSFORM` messages (for the proxy's server).
//!
//! The `emcal proxy` command owns the ports, the pseudo-terminal and the loop; everything it decides
//! per byte is here, so it can be benchmarked and fuzzed from outside.

pub mod expected;
pub mod igtl;
pub mod latency;
pub mod monitor;
pub mod policy;
pub mod records;
pub mod relay;

pub use latency::LatencyHistogram;
pub use policy::{CorrectStats, Selection, ToolOutcome, correct_record, correct_tool};
pub use relay::{NullIo, Relay, RelayIo, RelayOptions, RelayStats};
