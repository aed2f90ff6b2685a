//! emcal-ndi (work in progress).
#![deny(missing_docs)]
