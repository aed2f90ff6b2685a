//! emcal-log (work in progress).
#![deny(missing_docs)]
