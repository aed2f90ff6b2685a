//! One handler per command of the virtual device, and the table that picks it by name
//! ([`VirtualDevice::handler`]). A handler gets the parameter text and answers by appending to
//! `out`; `Err(code)` is answered `ERROR<code>` by the caller. The error codes chosen where the
//! notes leave a choice are listed in the [module documentation](super).

use std::time::Duration;

use super::wire;
use super::{
    DeviceKind, Effect, OPT_ALL_TRANSFORMS, OPT_TRANSFORMS, Output, ReplyFormat, Tool, ToolSource,
    VirtualDevice, code, hex_u8, hex_u16,
};
use crate::CommSettings;

/// What a command needs before it runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Needs {
    /// Nothing: accepted before `INIT` (INIT, COMM, VER, APIREV, BEEP, ECHO, RESET, TSTOP).
    Nothing,
    /// An accepted `INIT` since the last reset (else `ERROR10`).
    Init,
}

/// A command handler: parameters, the current instant, the output to append to.
pub(super) type Handler<S> =
    fn(&mut VirtualDevice<S>, &str, Duration, &mut Output) -> Result<(), u8>;

impl<S: ToolSource> VirtualDevice<S> {
    /// The handler of command `name` and what it needs; `None` for a command this device does not
    /// know (`PHRQ` is known only to a Polaris).
    pub(super) fn handler(&self, name: &str) -> Option<(Needs, Handler<S>)> {
        use Needs::{Init, Nothing};
        let entry: (Needs, Handler<S>) = match name {
            "INIT" => (Nothing, Self::init),
            "COMM" => (Nothing, Self::comm_command),
            "VER" => (Nothing, Self::ver),
            "APIREV" => (Nothing, Self::apirev),
            "BEEP" => (Nothing, Self::beep),
            "ECHO" => (Nothing, Self::echo),
            "RESET" => (Nothing, Self::reset_command),
            "TSTOP" => (Nothing, Self::tstop),
            "TSTART" => (Init, Self::tstart),
            "PHSR" => (Init, Self::phsr),
            "PHINF" => (Init, Self::phinf),
            "PHF" => (Init, Self::phf),
            "PINIT" => (Init, Self::pinit),
            "PENA" => (Init, Self::pena),
            "PDIS" => (Init, Self::pdis),
            "BX" => (Init, Self::bx),
            "TX" => (Init, Self::tx),
            "PVWR" => (Init, Self::pvwr),
            "PHRQ" if self.config.kind == DeviceKind::Polaris => (Init, Self::phrq),
            _ => return None,
        };
        Some(entry)
    }

    /// `INIT`: initialise (setup mode only).
    fn init(&mut self, _params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        self.setup_only()?;
        self.initialized = true;
        wire::okay(&mut out.reply);
        Ok(())
    }

    /// `RESET 0` (soft) or `RESET 1` (hard, the default).
    fn reset_command(&mut self, params: &str, now: Duration, out: &mut Output) -> Result<(), u8> {
        match params.trim() {
            "0" => self.reset(now, false, out),
            "" | "1" => self.reset(now, true, out),
            _ => return Err(code::OUT_OF_RANGE),
        }
        Ok(())
    }

    /// `COMM`: new line settings, in force right after the `OKAY`.
    fn comm_command(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        let settings = CommSettings::parse(params).map_err(|_| code::BAD_COMM)?;
        wire::okay(&mut out.reply);
        self.comm = settings;
        out.effects.push(Effect::CommChange {
            settings,
            after_reply: true,
        });
        Ok(())
    }

    /// `VER 0|4|5`: the configured version texts.
    fn ver(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        let n: u8 = params.trim().parse().map_err(|_| code::PARAMETERS)?;
        let text = match n {
            0 => &self.config.ver0,
            4 => &self.config.ver4,
            5 => &self.config.ver5,
            _ => return Err(code::OUT_OF_RANGE),
        };
        wire::text(text, &mut out.reply);
        Ok(())
    }

    /// `APIREV`.
    fn apirev(&mut self, _params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        wire::apirev(&self.config.apirev, &mut out.reply);
        Ok(())
    }

    /// `ECHO`: the parameters back.
    fn echo(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        wire::text(params, &mut out.reply);
        Ok(())
    }

    /// `BEEP 1..9`.
    fn beep(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        let n: u8 = params.trim().parse().map_err(|_| code::PARAMETERS)?;
        if !(1..=9).contains(&n) {
            return Err(code::OUT_OF_RANGE);
        }
        out.effects.push(Effect::Beep { count: n });
        wire::beep(true, &mut out.reply);
        Ok(())
    }

    /// `TSTART [opt]`: 0x80 resets the frame counter, 0x40 the fast rate.
    fn tstart(&mut self, params: &str, now: Duration, out: &mut Output) -> Result<(), u8> {
        self.setup_only()?;
        let opt = if params.is_empty() {
            0
        } else {
            hex_u8(params)?
        };
        if opt & !0xC0 != 0 {
            return Err(code::OUT_OF_RANGE);
        }
        self.start_tracking(now, opt & 0x80 != 0, opt & 0x40 != 0);
        wire::okay(&mut out.reply);
        Ok(())
    }

    /// `TSTOP` (`OKAY` in setup mode too).
    fn tstop(&mut self, _params: &str, now: Duration, out: &mut Output) -> Result<(), u8> {
        if self.tracking.is_some() {
            self.rebase(now);
            self.tracking = None;
        }
        wire::okay(&mut out.reply);
        Ok(())
    }

    /// `PHSR [opt]`: the handles in a state, after refreshing the ports.
    fn phsr(&mut self, params: &str, now: Duration, out: &mut Output) -> Result<(), u8> {
        let opt = if params.is_empty() {
            0
        } else {
            hex_u8(params)?
        };
        if opt > 4 {
            return Err(code::OUT_OF_RANGE);
        }
        self.refresh_ports(now);
        let entries: Vec<(u8, u16)> = self
            .handles
            .iter()
            .filter(|h| match opt {
                0 => true,
                1 => !h.occupied,
                2 => h.occupied && !h.initialized,
                3 => h.occupied && h.initialized && !h.enabled,
                _ => h.occupied && h.enabled,
            })
            .map(|h| (h.id, h.phsr_status()))
            .collect();
        wire::phsr(&entries, &mut out.reply);
        Ok(())
    }

    /// `PHINF hh[oooo]`: tool information, part number and location blocks.
    fn phinf(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        if !(params.len() == 2 || params.len() == 6) {
            return Err(code::PARAMETERS);
        }
        let id = hex_u8(&params[..2])?;
        let opt = if params.len() == 6 {
            hex_u16(&params[2..])?
        } else {
            0x0001
        };
        if opt == 0 || opt & !0x0025 != 0 {
            return Err(code::OUT_OF_RANGE);
        }
        let h = self.handle(id)?;
        if !h.occupied {
            wire::unoccupied(&mut out.reply);
        } else {
            let h = h.clone();
            let port = &self.config.ports[h.port_idx];
            let identity = port.tool.identity(h.sensor.channel);
            let port_status = self.base_port_status(&h);
            wire::phinf(
                opt,
                identity,
                port_status,
                self.config.scu_serial,
                port.port,
                h.sensor.channel,
                &mut out.reply,
            );
        }
        Ok(())
    }

    /// `PHF hh`: free a handle.
    fn phf(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        self.setup_only()?;
        let id = hex_u8(params)?;
        self.handle(id)?;
        self.handles.retain(|h| h.id != id);
        wire::okay(&mut out.reply);
        Ok(())
    }

    /// `PINIT hh`: initialise a handle (a passive tool needs its ROM).
    fn pinit(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        self.setup_only()?;
        let id = hex_u8(params)?;
        let ports = &self.config.ports;
        let h = self
            .handles
            .iter_mut()
            .find(|h| h.id == id)
            .ok_or(code::INVALID_HANDLE)?;
        if !h.occupied {
            return Err(code::NO_TOOL);
        }
        if matches!(ports[h.port_idx].tool, Tool::Passive(_)) && !h.rom_loaded {
            return Err(code::CANNOT_INIT_HANDLE);
        }
        h.initialized = true;
        h.enabled = false;
        wire::okay(&mut out.reply);
        Ok(())
    }

    /// `PENA hhp`: enable a handle with priority S, D or B.
    fn pena(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        self.setup_only()?;
        if params.len() != 3 {
            return Err(code::PARAMETERS);
        }
        let id = hex_u8(&params[..2])?;
        let priority = params.as_bytes()[2].to_ascii_uppercase();
        let h = self.handle_mut(id)?;
        if !h.occupied {
            return Err(code::NO_TOOL);
        }
        if !h.initialized {
            return Err(code::NOT_INITIALIZED);
        }
        if !matches!(priority, b'S' | b'D' | b'B') {
            return Err(code::PRIORITY);
        }
        h.enabled = true;
        wire::okay(&mut out.reply);
        Ok(())
    }

    /// `PDIS hh`: disable a handle.
    fn pdis(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        self.setup_only()?;
        let id = hex_u8(params)?;
        let h = self.handle_mut(id)?;
        if !h.initialized {
            return Err(code::NOT_INITIALIZED);
        }
        if !h.enabled {
            return Err(code::NOT_ENABLED);
        }
        h.enabled = false;
        wire::okay(&mut out.reply);
        Ok(())
    }

    /// `PHRQ`: a handle for the next passive tool (Polaris only).
    fn phrq(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        self.setup_only()?;
        if params.len() != 14 {
            return Err(code::PARAMETERS);
        }
        let taken: Vec<usize> = self.handles.iter().map(|h| h.port_idx).collect();
        let idx = self
            .config
            .ports
            .iter()
            .enumerate()
            .find(|(i, p)| matches!(p.tool, Tool::Passive(_)) && !taken.contains(i))
            .map(|(i, _)| i)
            .ok_or(code::ALL_HANDLES)?;
        let id = self.allocate(idx, 0, false).ok_or(code::ALL_HANDLES)?;
        wire::text(&format!("{id:02X}"), &mut out.reply);
        Ok(())
    }

    /// `PVWR hhaaaa<128 hex>`: one ROM block of a passive tool.
    fn pvwr(&mut self, params: &str, _now: Duration, out: &mut Output) -> Result<(), u8> {
        self.setup_only()?;
        if params.len() != 2 + 4 + 128 {
            return Err(code::PARAMETERS);
        }
        let id = hex_u8(&params[..2])?;
        hex_u16(&params[2..6])?;
        if !params[6..].bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(code::PARAMETERS);
        }
        self.handle_mut(id)?.rom_loaded = true;
        wire::okay(&mut out.reply);
        Ok(())
    }

    /// `BX [opt]`: one binary tracking reply.
    fn bx(&mut self, params: &str, now: Duration, out: &mut Output) -> Result<(), u8> {
        self.tracking_command(ReplyFormat::Bx, params, now, out)
    }

    /// `TX [opt]`: one text tracking reply.
    fn tx(&mut self, params: &str, now: Duration, out: &mut Output) -> Result<(), u8> {
        self.tracking_command(ReplyFormat::Tx, params, now, out)
    }

    /// BX and TX: the reply option checked, then the reply of the current frame.
    fn tracking_command(
        &mut self,
        format: ReplyFormat,
        params: &str,
        now: Duration,
        out: &mut Output,
    ) -> Result<(), u8> {
        if self.tracking.is_none() {
            return Err(code::WRONG_MODE);
        }
        let opt = if params.is_empty() {
            OPT_TRANSFORMS
        } else {
            if params.len() != 4 {
                return Err(code::PARAMETERS);
            }
            hex_u16(params)?
        };
        if opt == 0 || opt & !(OPT_TRANSFORMS | OPT_ALL_TRANSFORMS) != 0 {
            return Err(code::OUT_OF_RANGE);
        }
        self.tracking_reply(format, opt & OPT_ALL_TRANSFORMS != 0, now, out);
        Ok(())
    }
}
