//! The client-reset / device-restore machine of the relay: a client's break is answered locally with
//! `RESETBE6F`, and the device is brought back to 9600 gently: `COMM 00000` at its current rate
//! (when it is not at 9600), then `RESET 0`, and a real break only if neither is answered. Client
//! bytes that arrive meanwhile are held and forwarded once the device is back.

use std::io;
use std::time::Instant;

use emcal_log::{Event, Port, SerialDirection};
use emcal_ndi::codec::okay::OKAY_BYTES;
use emcal_ndi::{COMM_DEFAULT, RESET_REPLY, ReplyEvent, ReplyExpectation, ReplyKind, SOFT_RESET};

use super::{BREAK_RESET_TIMEOUT, DEFAULT_BAUD, RESTORE_STEP_TIMEOUT, Relay, RelayIo};

/// Steps of the gentle device reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RestoreStep {
    /// `COMM 00000` at the device's current rate (its OKAY comes at that rate).
    CommDown,
    /// `RESET 0` (its OKAY comes at 9600).
    SoftReset,
    /// A real break; `RESETBE6F` comes at 9600.
    Break,
}

/// The restore in progress: its step and when the step times out.
#[derive(Debug, Clone, Copy)]
pub(super) struct Restore {
    step: RestoreStep,
    pub(super) deadline: Instant,
}

impl Relay {
    /// The loop inferred a client break: answer `RESETBE6F` locally and reset the device gently.
    pub fn on_client_break<I: RelayIo>(&mut self, now: Instant, io: &mut I) -> io::Result<()> {
        self.stats.local_resets += 1;
        self.cmd_len = 0;
        self.held_client.clear();
        self.reset_framing();
        io.to_client(RESET_REPLY)?;
        let t = io.wall_ns();
        io.serial(SerialDirection::ToClient, t, RESET_REPLY);
        io.event(t, Event::DeviceReset { port: Port::Client });
        if self.device_baud == DEFAULT_BAUD {
            self.restore_step(RestoreStep::SoftReset, now, io)
        } else {
            self.restore_step(RestoreStep::CommDown, now, io)
        }
    }

    /// Starts one step of the gentle device reset.
    fn restore_step<I: RelayIo>(
        &mut self,
        step: RestoreStep,
        now: Instant,
        io: &mut I,
    ) -> io::Result<()> {
        let timeout = match step {
            RestoreStep::Break => BREAK_RESET_TIMEOUT,
            _ => RESTORE_STEP_TIMEOUT,
        };
        self.restore = Some(Restore {
            step,
            deadline: now + timeout,
        });
        match step {
            RestoreStep::CommDown => self.send_restore_command(&COMM_DEFAULT, io),
            RestoreStep::SoftReset => {
                self.send_restore_command(&SOFT_RESET, io)?;
                // RESET 0 answers at 9600 (a no-op when the COMM step got there already).
                self.switch_baud(DEFAULT_BAUD, io)
            }
            RestoreStep::Break => {
                self.stats.device_breaks += 1;
                self.framer.cancel();
                io.device_break()?;
                self.switch_baud(DEFAULT_BAUD, io)
            }
        }
    }

    fn send_restore_command<I: RelayIo>(&mut self, cmd: &[u8], io: &mut I) -> io::Result<()> {
        self.framer.expect(ReplyExpectation::Ascii);
        io.to_device(cmd)?;
        io.serial(SerialDirection::ToDevice, io.wall_ns(), cmd);
        Ok(())
    }

    pub(super) fn restore_events<I: RelayIo>(
        &mut self,
        now: Instant,
        io: &mut I,
    ) -> io::Result<()> {
        loop {
            let Some(restore) = self.restore else {
                return Ok(());
            };
            match self.framer.next_event() {
                ReplyEvent::NeedMore => return Ok(()),
                ReplyEvent::Complete { kind, .. } => {
                    let okay = self.framer.frame() == OKAY_BYTES;
                    let reset = kind == ReplyKind::Reset;
                    match restore.step {
                        RestoreStep::CommDown if okay => {
                            // At 9600 now; the soft reset gives the client the fresh device
                            // it expects after its reset.
                            self.switch_baud(DEFAULT_BAUD, io)?;
                            self.restore_step(RestoreStep::SoftReset, now, io)?;
                        }
                        RestoreStep::SoftReset if okay => return self.restore_done(io),
                        _ if reset => return self.restore_done(io),
                        _ => self.next_restore_step(now, io)?,
                    }
                }
                ReplyEvent::Unframed(_) | ReplyEvent::Invalid(_) => {}
            }
        }
    }

    /// Timers: the steps of the gentle device reset; held bytes of a reply cut short once the
    /// device has been quiet for [`super::HELD_FLUSH_QUIET`].
    pub fn poll<I: RelayIo>(&mut self, now: Instant, io: &mut I) -> io::Result<()> {
        match self.restore {
            Some(r) if now >= r.deadline => self.next_restore_step(now, io),
            Some(_) => Ok(()),
            None if self.held_deadline().is_some_and(|d| now >= d) => self.flush_held(io),
            None => Ok(()),
        }
    }

    fn next_restore_step<I: RelayIo>(&mut self, now: Instant, io: &mut I) -> io::Result<()> {
        let Some(r) = self.restore else {
            return Ok(());
        };
        match r.step {
            RestoreStep::CommDown => {
                tracing::info!("device did not answer COMM 00000; trying RESET 0");
                self.restore_step(RestoreStep::SoftReset, now, io)
            }
            RestoreStep::SoftReset => {
                tracing::warn!("device did not answer COMM 00000 nor RESET 0: sending a break");
                self.restore_step(RestoreStep::Break, now, io)
            }
            RestoreStep::Break => {
                tracing::warn!("device did not announce a reset after the break; going on");
                self.restore_done(io)
            }
        }
    }

    fn restore_done<I: RelayIo>(&mut self, io: &mut I) -> io::Result<()> {
        self.restore = None;
        // The device is at 9600 now (RESET 0, COMM 00000 and a break all end there).
        self.switch_baud(DEFAULT_BAUD, io)?;
        self.reset_framing();
        io.event(io.wall_ns(), Event::DeviceReset { port: Port::Aurora });
        let held = std::mem::take(&mut self.held_client);
        // The client's line after its reset is 9600 too; what it sent meanwhile goes on.
        let result = self.client_commands(&held, None, io);
        self.held_client = held;
        self.held_client.clear();
        result
    }
}
