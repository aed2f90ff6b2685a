//! What a recording makes of BX replies: log records, the first arrival of each frame, the live
//! counts and the session metadata.

use std::collections::BTreeMap;

use emcal_log::{FrameRecord, SessionInfo};
use emcal_ndi::codec::bx::BxReply;

use super::{DeviceInfo, Role};

/// The log record of one BX reply (at most [`emcal_log::MAX_TOOLS`] tools; more are dropped with
/// a warning).
pub fn frame_record(log_time: u64, reply: &BxReply) -> FrameRecord {
    let (record, dropped) = emcal_proxy::records::bx_record(log_time, &reply.handles);
    if dropped > 0 {
        tracing::warn!(
            "a reply with {} tools: only the first {} are logged",
            reply.handles.len(),
            emcal_log::MAX_TOOLS
        );
    }
    record
}

/// Keeps the first arrival of each (handle, frame): a reply is new when one of its tools carries a
/// frame number other than the last one passed on for its handle.
#[derive(Debug, Clone)]
pub struct FrameDedup {
    last: [Option<u32>; 256],
}

impl Default for FrameDedup {
    fn default() -> Self {
        FrameDedup { last: [None; 256] }
    }
}

impl FrameDedup {
    /// Whether `record` carries a new frame; remembers its frames.
    pub fn is_new(&mut self, record: &FrameRecord) -> bool {
        let mut new = false;
        for tool in record.tools() {
            let Some(frame) = tool.frame else { continue };
            let slot = &mut self.last[usize::from(tool.handle)];
            if *slot != Some(frame) {
                *slot = Some(frame);
                new = true;
            }
        }
        new
    }
}

/// The `emcal.session` metadata of a recording.
pub fn session_info(infos: &[DeviceInfo], extra: &[(&str, String)]) -> SessionInfo {
    let hex = |v: &[u8]| {
        v.iter()
            .map(|h| format!("{h:02X}"))
            .collect::<Vec<_>>()
            .join(",")
    };
    let mut map = BTreeMap::new();
    map.insert("source".to_owned(), "emcal record".to_owned());
    let mut info = SessionInfo {
        emcal_version: Some(env!("CARGO_PKG_VERSION").to_owned()),
        ..SessionInfo::default()
    };
    for d in infos {
        let key = d.role.name();
        map.insert(format!("{key}_port"), d.path.display().to_string());
        map.insert(format!("{key}_handles"), hex(&d.handles));
        map.insert(format!("{key}_baud"), d.baud.to_string());
        match d.role {
            Role::Em => {
                info.device_version = Some(d.ver0.clone());
                info.device_serial = d.serial.clone();
            }
            Role::Reference => {
                map.insert("reference_version".to_owned(), d.ver0.clone());
                if let Some(s) = &d.serial {
                    map.insert("reference_serial".to_owned(), s.clone());
                }
                let roms: Vec<String> = d
                    .roms
                    .iter()
                    .map(|(_, h, p)| format!("{h:02X}={}", p.display()))
                    .collect();
                if !roms.is_empty() {
                    map.insert("reference_roms".to_owned(), roms.join(";"));
                }
            }
        }
    }
    for (k, v) in extra {
        map.insert((*k).to_owned(), v.clone());
    }
    info.extra = map;
    info
}

/// Live counts for the progress line and the summary.
#[derive(Debug, Default, Clone)]
pub struct Counts {
    /// Per role (in order of first arrival): messages, handles seen `ok`.
    pub roles: Vec<(Role, u64, std::collections::BTreeSet<u8>)>,
}

impl Counts {
    /// Counts one message.
    pub fn add(&mut self, role: Role, record: &FrameRecord) {
        let i = match self.roles.iter().position(|r| r.0 == role) {
            Some(i) => i,
            None => {
                self.roles.push((role, 0, Default::default()));
                self.roles.len() - 1
            }
        };
        if let Some(entry) = self.roles.get_mut(i) {
            entry.1 += 1;
            for t in record.tools() {
                if t.status == emcal_log::ToolStatus::Ok {
                    entry.2.insert(t.handle);
                }
            }
        }
    }

    /// `aurora 1234 frames (tools 0A) · reference 2000 frames (tools 01)`.
    pub fn line(&self) -> String {
        self.roles
            .iter()
            .map(|(role, n, seen)| {
                let tools = seen
                    .iter()
                    .map(|h| format!("{h:02X}"))
                    .collect::<Vec<_>>()
                    .join(" ");
                format!("{} {n} frames (tools {tools})", role.name())
            })
            .collect::<Vec<_>>()
            .join(" · ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_ndi::codec::bx::{BxHandle, HandleData};

    fn reply(frame: u32, status_b: u8) -> BxReply {
        let valid = HandleData::Valid {
            q: [1.0, 0.0, 0.0, 0.0],
            t: [1.5, -2.0, -250.25],
            rms: 0.1,
            port_status: 0x31,
            frame,
        };
        let b = match status_b {
            1 => valid,
            2 => HandleData::Missing {
                port_status: 0x71,
                frame,
            },
            _ => HandleData::Disabled,
        };
        BxReply {
            handles: vec![
                BxHandle {
                    handle: 0x0A,
                    data: valid,
                },
                BxHandle {
                    handle: 0x0B,
                    data: b,
                },
            ],
            system_status: 0,
        }
    }

    #[test]
    fn replies_become_records_and_repeats_are_dropped() {
        let r = frame_record(42, &reply(7, 2));
        assert_eq!(r.log_time, 42);
        let tools = r.tools();
        assert_eq!(tools.len(), 2);
        assert_eq!(tools[0].t, [1.5, -2.0, -250.25]);
        assert_eq!(tools[0].frame, Some(7));
        assert_eq!(tools[1].status, emcal_log::ToolStatus::Missing);
        assert!(tools[1].out_of_volume, "port status 0x40 sets the flag");
        let mut d = FrameDedup::default();
        assert!(d.is_new(&r));
        assert!(
            !d.is_new(&frame_record(43, &reply(7, 2))),
            "same frame again"
        );
        assert!(d.is_new(&frame_record(44, &reply(8, 2))));
        // Disabled tools carry no frame and never make a reply new on their own.
        let mut d2 = FrameDedup::default();
        let only_disabled = BxReply {
            handles: vec![BxHandle {
                handle: 0x0C,
                data: HandleData::Disabled,
            }],
            system_status: 0,
        };
        assert!(!d2.is_new(&frame_record(1, &only_disabled)));
    }

    #[test]
    fn counts_line_lists_tools_seen_ok() {
        let mut c = Counts::default();
        c.add(Role::Em, &frame_record(1, &reply(1, 2)));
        c.add(Role::Em, &frame_record(2, &reply(2, 1)));
        c.add(Role::Reference, &frame_record(2, &reply(2, 3)));
        assert_eq!(
            c.line(),
            "aurora 2 frames (tools 0A 0B) · reference 1 frames (tools 0A)"
        );
    }
}
