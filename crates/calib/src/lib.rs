//! emcal-calib: the calibration pipeline of emcal as a library (no printing, no command line).
//!
//! - [`logs`]: the tracker topics of one log ([`load_log`]);
//! - [`clock`]: frame times from the devices' own clocks (`--timing device`);
//! - [`pairing`]: which tools are paired (explicit, or the contract's auto-pairing rule);
//! - [`tracks`]: frames to time-stamped poses, the sessions of the pipeline;
//! - [`fit`]: latency, registration, error field, model choice, safety bound and the calibration
//!   ([`fit()`] → [`FitOutcome`] with a typed [`FitReport`]);
//! - [`eval`]: Table 2 of a calibration on a validation log ([`evaluate`] → [`EvalReport`]);
//! - [`check`]: whether a calibration still holds, per region ([`check::check_log`] → [`check::CheckReport`]);
//! - [`correct`]: offline correction of a log file, with the proxy's own policy
//!   ([`emcal_proxy::policy::correct_record`]);
//! - [`calibfile`]: calibration files on disk (strict load, atomic save);
//! - [`report`]: the self-contained HTML report of a fit;
//! - [`simulate`]: synthetic session logs with their ground truth (`emcal simulate-log`);
//! - [`handle`], [`serial`]: port handles and device serial numbers as the device prints them.
//!
//! One error type, [`Error`].

pub mod calibfile;
pub mod check;
pub mod clock;
pub mod correct;
pub mod coverage;
mod error;
pub mod eval;
pub mod fit;
pub mod handle;
pub mod logs;
pub mod pairing;
pub mod report;
pub mod serial;
pub mod simulate;
pub mod tracks;

pub use correct::{Corrected, correct_file};
pub use emcal_proxy::policy::{CorrectStats, Selection};
pub use error::{Error, Result};
pub use eval::{EvalReport, Evaluation, evaluate, evaluate_log};
pub use fit::{FitOptions, FitOutcome, FitReport, ModelChoice, RefineOn, fit, fit_with_progress};
pub use handle::{Handle, parse_handle};
pub use logs::{LogData, load_log};
pub use pairing::{Pairing, PairingChoice, pairing_for, resolve_pairing};

/// Reference gaps longer than this are never interpolated across (`interfaces.md`).
pub const MAX_GAP_NS: i64 = 500_000_000;
/// Folds of the model-selection cross-validation.
pub const CV_FOLDS: usize = 5;
/// The fewest calibration samples a fit accepts (four per fold).
pub const MIN_FIT_SAMPLES: usize = 4 * CV_FOLDS;
