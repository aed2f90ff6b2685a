//! The binary's I/O: pseudo-terminals for clients and virtual devices, the watch of a client
//! pty's slave, the serial port of a real device, and the OpenIGTLink server.

pub mod igtl;
pub mod pty;
pub mod serial;
pub mod slave;
pub mod transport;
