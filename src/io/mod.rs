//! The binary's I/O: pseudo-terminals for clients and virtual devices, and the serial port of a
//! real device, and the OpenIGTLink server.

pub mod igtl;
pub mod pty;
pub mod serial;
pub mod transport;
