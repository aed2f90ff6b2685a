//! The frame counter, port handles and tracking replies of the virtual device: the pacing of
//! frames (see "Frames" in the [module documentation](super)), plug and unplug transitions, handle
//! allocation and the readings a BX/TX reply carries.

use std::time::Duration;

use super::wire::{self, HandleFrame};
use super::{
    Cached, Handle, Output, PS_ENABLED, PS_INITIALIZED, PS_OCCUPIED, PS_OUT_OF_VOLUME,
    PS_PARTIALLY_OUT, Pacing, Reading, ReplyFormat, SYS_PORT_OCCUPIED, SYS_PORT_UNOCCUPIED,
    SensorId, Tool, ToolSource, Tracking, VirtualDevice,
};

impl<S: ToolSource> VirtualDevice<S> {
    pub(super) fn period_rate(&self) -> f64 {
        if self.fast {
            self.config.fast_frame_rate_hz
        } else {
            self.config.frame_rate_hz
        }
    }

    /// The frame counter at `now` (paced by the clock).
    pub(super) fn counter(&self, now: Duration) -> u64 {
        let epoch = self.epoch.unwrap_or(now);
        let elapsed = now.saturating_sub(epoch).as_secs_f64();
        // A small tolerance so that `now` exactly on a frame instant counts that frame.
        self.base + (elapsed * self.period_rate() + 1e-9).floor() as u64
    }

    /// The instant of frame `k`.
    pub(super) fn instant(&self, k: u64) -> Duration {
        let epoch = self.epoch.unwrap_or_default();
        let frames = k.saturating_sub(self.base) as f64;
        epoch + Duration::from_secs_f64(frames / self.period_rate())
    }

    /// Moves the counter's epoch to the latest frame instant, keeping the count and the frames'
    /// phase (before a rate change). Unpaced: to `now`, counting on from the last reported frame.
    pub(super) fn rebase(&mut self, now: Duration) {
        let (count, epoch) = match self.config.pacing {
            Pacing::Clock => {
                let count = self.counter(now);
                (count, self.instant(count))
            }
            Pacing::Unpaced => (self.last_reported.map_or(self.base, |k| k + 1), now),
        };
        self.base = count;
        self.epoch = Some(epoch);
    }

    pub(super) fn start_tracking(&mut self, now: Duration, reset_counter: bool, fast: bool) {
        self.rebase(now);
        if reset_counter {
            // `TSTART 80`: frame 0 is the instant tracking starts.
            self.base = 0;
            self.epoch = Some(now);
            self.last_reported = None;
        }
        self.fast = fast;
        self.cache.clear();
        self.tracking = Some(Tracking {
            next_unpaced: self.base,
        });
        self.plugged_seen = (0..self.config.ports.len())
            .map(|i| self.port_plugged(i, now))
            .collect();
    }

    pub(super) fn port_plugged(&mut self, idx: usize, now: Duration) -> bool {
        let p = &self.config.ports[idx];
        let port = p.port;
        p.plugged_at(now) && self.source.plugged(port, now)
    }

    /// The lowest free handle number at or above the kind's first handle.
    pub(super) fn free_handle(&self) -> Option<u8> {
        (self.config.kind.first_handle()..=0xFF).find(|id| self.handles.iter().all(|h| h.id != *id))
    }

    pub(super) fn allocate(
        &mut self,
        port_idx: usize,
        channel: u8,
        initialized: bool,
    ) -> Option<u8> {
        let id = self.free_handle()?;
        let port = self.config.ports[port_idx].port;
        let pos = self
            .handles
            .iter()
            .position(|h| h.id > id)
            .unwrap_or(self.handles.len());
        self.handles.insert(
            pos,
            Handle {
                id,
                port_idx,
                sensor: SensorId { port, channel },
                occupied: true,
                initialized,
                enabled: false,
                rom_loaded: false,
            },
        );
        Some(id)
    }

    /// PHSR's side effects: handles of unplugged tools become "to be freed", newly plugged tools
    /// get handles (a dual-5DOF port's channel 1 once channel 0 has been initialised).
    pub(super) fn refresh_ports(&mut self, now: Duration) {
        for idx in 0..self.config.ports.len() {
            let plugged = self.port_plugged(idx, now);
            if !plugged {
                for h in self.handles.iter_mut().filter(|h| h.port_idx == idx) {
                    h.occupied = false;
                }
                continue;
            }
            let tool = &self.config.ports[idx].tool;
            if matches!(tool, Tool::Passive(_)) {
                continue;
            }
            let channels = tool.channels();
            let live = |hs: &[Handle], ch: u8| {
                hs.iter()
                    .find(|h| h.port_idx == idx && h.sensor.channel == ch && h.occupied)
                    .map(|h| h.initialized)
            };
            if channels >= 1 && live(&self.handles, 0).is_none() {
                self.allocate(idx, 0, false);
            } else if channels == 2
                && live(&self.handles, 0) == Some(true)
                && live(&self.handles, 1).is_none()
            {
                self.allocate(idx, 1, true);
            }
        }
    }

    pub(super) fn base_port_status(&self, h: &Handle) -> u32 {
        (if h.occupied { PS_OCCUPIED } else { 0 })
            | (if h.initialized { PS_INITIALIZED } else { 0 })
            | (if h.enabled { PS_ENABLED } else { 0 })
    }

    pub(super) fn reading(&mut self, sensor: SensorId, k: u64, instant: Duration) -> Reading {
        if let Some(c) = self
            .cache
            .iter()
            .find(|c| c.sensor == sensor && c.frame == k)
        {
            return c.reading;
        }
        let reading = self.source.sample(sensor, k as u32, instant);
        match self.cache.iter_mut().find(|c| c.sensor == sensor) {
            Some(c) => {
                *c = Cached {
                    sensor,
                    frame: k,
                    reading,
                }
            }
            None => self.cache.push(Cached {
                sensor,
                frame: k,
                reading,
            }),
        }
        reading
    }

    pub(super) fn tracking_reply(
        &mut self,
        format: ReplyFormat,
        all: bool,
        now: Duration,
        out: &mut Output,
    ) {
        let k = match (self.config.pacing, self.tracking.as_mut()) {
            (Pacing::Unpaced, Some(t)) => {
                let k = t.next_unpaced;
                t.next_unpaced += 1;
                k
            }
            _ => self.counter(now),
        };
        self.last_reported = Some(k);
        let instant = self.instant(k);
        let frame = k as u32;

        // Plug/unplug transitions (system status bits 6/7); unplugged tools' handles are freed.
        for idx in 0..self.config.ports.len() {
            let plugged = self.port_plugged(idx, instant.max(now.min(instant)));
            let seen = self.plugged_seen.get(idx).copied().unwrap_or(true);
            if plugged != seen {
                self.system_pending |= if plugged {
                    SYS_PORT_OCCUPIED
                } else {
                    SYS_PORT_UNOCCUPIED
                };
                if let Some(s) = self.plugged_seen.get_mut(idx) {
                    *s = plugged;
                }
            }
            if !plugged {
                for h in self.handles.iter_mut().filter(|h| h.port_idx == idx) {
                    h.occupied = false;
                }
            }
        }

        let mut frames: Vec<HandleFrame> = Vec::new();
        let reported: Vec<Handle> = self.handles.iter().filter(|h| h.enabled).cloned().collect();
        for h in &reported {
            let six_dof = self.config.ports[h.port_idx].tool.is_six_dof();
            let data = if !h.occupied {
                wire::Data::Disabled
            } else {
                let status = self.base_port_status(h);
                match self.reading(h.sensor, k, instant) {
                    Reading::Valid {
                        q,
                        t,
                        rms,
                        out_of_volume,
                        partially_out_of_volume,
                    } => {
                        let partial = partially_out_of_volume && six_dof;
                        let status = status
                            | if out_of_volume { PS_OUT_OF_VOLUME } else { 0 }
                            | if partial { PS_PARTIALLY_OUT } else { 0 };
                        if (out_of_volume || partial) && !all {
                            wire::Data::Missing {
                                port_status: status,
                                frame,
                            }
                        } else {
                            let rms = if six_dof { rms } else { 0.0 };
                            wire::Data::Valid {
                                q,
                                t,
                                err: rms,
                                port_status: status,
                                frame,
                            }
                        }
                    }
                    Reading::Missing => wire::Data::Missing {
                        port_status: status,
                        frame,
                    },
                    Reading::Unplugged => {
                        if let Some(hm) = self.handles.iter_mut().find(|x| x.id == h.id) {
                            hm.occupied = false;
                        }
                        self.system_pending |= SYS_PORT_UNOCCUPIED;
                        wire::Data::Disabled
                    }
                }
            };
            frames.push(HandleFrame {
                handle: h.id,
                sensor: h.sensor,
                data,
            });
        }
        let system_status = std::mem::take(&mut self.system_pending);
        wire::tracking(format, &frames, system_status, instant, out);
    }
}
