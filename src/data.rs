//! Port handles and serial numbers for the commands outside the calibration pipeline
//! (`cmd/proxy.rs`, `cmd/record.rs`): the library's own functions (`emcal_calib::handle`,
//! `emcal_calib::serial`), re-exported here until those commands import them from the library.

pub use emcal_calib::handle::parse_handle;
pub use emcal_calib::serial::serial_from_text;
