//! Process-boundary tests: the built `emcal` binary driven from outside (one module per file).

mod util;

mod sim_ndicapi;
mod sim_protocol;
mod sim_sksurgery;
mod simulate_log;

mod calib_files;
mod check;
mod check_other_lab;
mod end_to_end;
mod fit_common;
mod fit_errors;
mod orientation;
mod other_lab;
mod record_sim;
mod registration_opencv;
mod timing;

mod demo;
mod fault_calib;
mod fault_flags;
mod fault_signals;
mod misbehaving;
mod proxy_clients;
mod proxy_common;
mod proxy_device;

mod igtl_proxy;
mod monitor;

mod expected_error;
mod five_dof;
mod multi_sensor;
