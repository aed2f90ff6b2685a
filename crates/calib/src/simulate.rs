//! Synthetic session logs with their ground truth (`emcal simulate-log`, `interfaces.md`).
//!
//! Each log holds `/aurora/frames` and `/reference/frames` exactly as the recorder would write
//! them (one message per device reply, host receive time as `log_time`), `/truth/aurora` (the
//! true sensor poses, same `log_time` as `/aurora/frames`), `/truth/reference` (the true reference
//! poses) and an `emcal.session` metadata record. The scenario format is `docs/scenario.md`.

use std::collections::BTreeMap;
use std::path::Path;

use emcal_log::{FrameRecord, FrameTopic, LogOptions, LogWriter, SessionInfo, ToolSample};
use emcal_math::pose::{pose_to_ndi, same_hemisphere};
use emcal_sim::{EmFrame, Flags, Pose, RefFrame, Scene, SensorKind, SimSession};

use crate::{Error, Result};

/// Port status of an occupied, initialised, enabled tool (`ndi-protocol.md`), plus the volume bits.
const PORT_OK: u32 = 0x31;
const PORT_OUT_OF_VOLUME: u32 = 0x40;
const PORT_PARTIALLY_OUT: u32 = 0x80;

/// Device replies written to one log.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    /// EM tracker replies.
    pub em: usize,
    /// Reference tracker replies.
    pub reference: usize,
}

fn ndi_pose(pose: &Pose) -> ([f64; 4], [f64; 3]) {
    let (q, t) = pose_to_ndi(pose);
    (same_hemisphere(q, [1.0, 0.0, 0.0, 0.0]), t)
}

fn port_status(out: bool, partial: bool) -> u32 {
    let mut s = PORT_OK;
    if out {
        s |= PORT_OUT_OF_VOLUME;
    }
    if partial {
        s |= PORT_PARTIALLY_OUT;
    }
    s
}

/// What a simulated frame of either device carries for the log.
trait Reported {
    fn log_time_ns(&self) -> i64;
    fn tool(&self) -> (u8, u32, Flags);
    fn poses(&self) -> (&Pose, &Pose);
}

/// Both frame types carry the same fields under the same names.
macro_rules! impl_reported {
    ($($frame:ty),*) => {$(
        impl Reported for $frame {
            fn log_time_ns(&self) -> i64 {
                self.log_time_ns
            }
            fn tool(&self) -> (u8, u32, Flags) {
                (self.handle, self.frame, self.flags)
            }
            fn poses(&self) -> (&Pose, &Pose) {
                (&self.measured, &self.truth)
            }
        }
    )*};
}

impl_reported!(EmFrame, RefFrame);

/// The raw and the truth record of one device reply (all tools of one device frame). Handles
/// `five_dof` says are 5DOF report indicator value 0 and never "partially out of volume"
/// (`ndi-protocol.md` §7), as the virtual Aurora does.
fn records<T: Reported>(
    group: &[T],
    rms: f64,
    five_dof: &dyn Fn(u8) -> bool,
) -> Result<(FrameRecord, FrameRecord)> {
    let first = group.first().map_or(0, |f| f.log_time_ns());
    let log_time = u64::try_from(first).map_err(|_| Error::BeforeEpoch { log_time_ns: first })?;
    let mut raw = FrameRecord::new(log_time);
    let mut truth = FrameRecord::new(log_time);
    for f in group {
        let (handle, frame, flags) = f.tool();
        let (measured, true_pose) = f.poses();
        let five = five_dof(handle);
        let ps = port_status(flags.out_of_volume, flags.partially_out_of_volume && !five);
        let sample = if flags.missing {
            ToolSample::missing(handle, ps, frame)
        } else {
            let (q, t) = ndi_pose(measured);
            ToolSample::ok(handle, q, t, if five { 0.0 } else { rms }, ps, frame)
        };
        raw.push(sample)?;
        // The truth exists whether or not the device saw the tool.
        let (q, t) = ndi_pose(true_pose);
        truth.push(ToolSample::ok(handle, q, t, 0.0, ps, frame))?;
    }
    Ok((raw, truth))
}

/// Groups consecutive frames that one reply carries (same log time).
fn groups<T>(frames: &[T], key: impl Fn(&T) -> i64) -> Vec<&[T]> {
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..=frames.len() {
        let split = match (frames.get(i), frames.get(start)) {
            (Some(a), Some(b)) => key(a) != key(b),
            _ => true,
        };
        if split && i > start {
            out.push(&frames[start..i]);
            start = i;
        }
    }
    out
}

/// Writes one simulated session as the recorder would (module docs); `progress` is told of every
/// device reply written.
pub fn write_session(
    path: &Path,
    scene: &Scene,
    session: &SimSession,
    progress: &mut dyn FnMut(u64),
) -> Result<Counts> {
    let sc = scene.scenario();
    let mut writer = LogWriter::create(path, LogOptions::default())?;
    let mut extra = BTreeMap::new();
    extra.insert("source".to_owned(), "emcal simulate-log".to_owned());
    extra.insert("phase".to_owned(), session.phase.name().to_owned());
    extra.insert("seed".to_owned(), scene.seed().to_string());
    extra.insert(
        "trajectory".to_owned(),
        scene.trajectory(session.phase).kind().name().to_owned(),
    );
    extra.insert(
        "em_handles".to_owned(),
        scene
            .sensors()
            .iter()
            .map(|s| format!("{:02X}", s.handle))
            .collect::<Vec<_>>()
            .join(","),
    );
    extra.insert(
        "reference_handles".to_owned(),
        scene
            .bodies()
            .iter()
            .map(|b| format!("{:02X}", b.handle))
            .collect::<Vec<_>>()
            .join(","),
    );
    writer.session(&SessionInfo {
        emcal_version: Some(env!("CARGO_PKG_VERSION").to_owned()),
        extra,
        ..SessionInfo::default()
    })?;

    // A plausible device RMS: the size of the measurement noise.
    let em_rms = sc.noise.em_indicator();
    let ref_rms = sc.noise.reference_indicator();
    let five_dof_handles: Vec<u8> = scene
        .sensors()
        .iter()
        .filter(|s| s.kind == SensorKind::FiveDof)
        .map(|s| s.handle)
        .collect();
    let em_five = |h: u8| five_dof_handles.contains(&h);
    let em = groups(&session.em, |f| f.log_time_ns);
    let reference = groups(&session.reference, |f| f.log_time_ns);
    // Merge both devices' replies in log-time order, as a recorder would see them.
    let (mut i, mut j) = (0, 0);
    while i < em.len() || j < reference.len() {
        let em_next = em.get(i).and_then(|g| g.first()).map(|f| f.log_time_ns);
        let ref_next = reference
            .get(j)
            .and_then(|g| g.first())
            .map(|f| f.log_time_ns);
        let take_em = match (em_next, ref_next) {
            (Some(a), Some(b)) => a <= b,
            (Some(_), None) => true,
            _ => false,
        };
        if take_em {
            if let Some(group) = em.get(i) {
                let (raw, truth) = records(group, em_rms, &em_five)?;
                writer.frame(FrameTopic::AuroraFrames, &raw)?;
                writer.frame(FrameTopic::TruthAurora, &truth)?;
            }
            i += 1;
        } else {
            if let Some(group) = reference.get(j) {
                let (raw, truth) = records(group, ref_rms, &|_| false)?;
                writer.frame(FrameTopic::ReferenceFrames, &raw)?;
                writer.frame(FrameTopic::TruthReference, &truth)?;
            }
            j += 1;
        }
        progress(1);
    }
    writer.finish()?;
    Ok(Counts {
        em: em.len(),
        reference: reference.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_split_on_key_changes() {
        let v = [1, 1, 2, 3, 3, 3];
        let g = groups(&v, |x| *x);
        assert_eq!(g, vec![&[1, 1][..], &[2][..], &[3, 3, 3][..]]);
        assert!(groups(&[] as &[i64], |x| *x).is_empty());
    }

    #[test]
    fn port_status_bits() {
        assert_eq!(port_status(false, false), 0x31);
        assert_eq!(port_status(true, false), 0x71);
        assert_eq!(port_status(false, true), 0xB1);
    }
}
