//! emcal-proxy: the correcting proxy's per-frame path, without I/O.
//!
//! - [`relay`]: the state machine between a navigation client and an NDI device (bytes in, bytes
//!   out, log records to the side).
//! - [`igtl`]: frame records to OpenIGTLink `TRANSFORM` messages (for the proxy's server).
//! - [`policy`]: which tools are corrected and how each outcome is counted; the one place a pose is
//!   corrected.
//!
//! The `emcal proxy` command owns the ports, the pseudo-terminal and the loop; everything it decides
//! per byte is here, so it can be benchmarked and fuzzed from outside.

pub mod igtl;
pub mod policy;
pub mod relay;

pub use policy::{CorrectStats, Selection, correct_pose, correct_record};
pub use relay::{LatencyHistogram, Relay, RelayIo, RelayOptions, RelayStats};
