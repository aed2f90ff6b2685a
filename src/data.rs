//! Logs as calibration data: reading the tracker topics of one MCAP file, choosing the tools
//! (explicit flags or the contract's auto-pairing rule), and turning frames into time-stamped poses.
//!
//! Rules (`interfaces.md`, "emcal fit"): each file is one session; readers keep the first arrival of
//! each (handle, frame) (done by `emcal_log`); frames flagged out of volume or partially out of
//! volume are never calibration data; with a reference base body `F_OT = T_base⁻¹ · T_tool`, which
//! needs both bodies in the same reference frame.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use emcal_math::{Pose, Stamped, pose::pose_from_ndi};

/// One tool of one frame, as the calibration needs it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ToolObs {
    /// Port handle.
    pub handle: u8,
    /// Status `ok` (a pose is present).
    pub ok: bool,
    /// Out of volume or partially out of volume: never calibration data.
    pub flagged: bool,
    /// Quaternion `[w, x, y, z]` (meaningful when `ok`).
    pub q: [f64; 4],
    /// Translation (mm, meaningful when `ok`).
    pub t: [f64; 3],
}

/// One device reply: its log time and its tools.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameObs {
    /// MCAP `log_time` (ns since the Unix epoch).
    pub log_time: u64,
    /// The tools in the order of the reply.
    pub tools: Vec<ToolObs>,
}

impl FrameObs {
    /// The tool with this handle, if present.
    pub fn tool(&self, handle: u8) -> Option<&ToolObs> {
        self.tools.iter().find(|t| t.handle == handle)
    }
}

/// The tracker data of one log file.
#[derive(Clone, Debug, Default)]
pub struct LogData {
    /// Where it came from (for messages).
    pub path: PathBuf,
    /// `/aurora/frames`, de-duplicated, in file order.
    pub em: Vec<FrameObs>,
    /// `/reference/frames`, de-duplicated, in file order.
    pub reference: Vec<FrameObs>,
    /// The EM system's serial number from the session metadata (`VER 0`'s `NDI S/N`), when present.
    pub serial: Option<String>,
}

/// Which tools are paired.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pairing {
    /// EM sensor handle on `/aurora/frames`.
    pub em_tool: u8,
    /// Reference body on the calibration object, on `/reference/frames`.
    pub ref_tool: u8,
    /// Reference body fixed to the field generator, if any.
    pub ref_base: Option<u8>,
}

/// The pairing flags shared by `fit` and `eval`.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct PairingArgs {
    /// EM sensor port handle on /aurora/frames (two hex digits, e.g. 0A). Default: auto-paired.
    #[arg(long, value_name = "HANDLE", value_parser = parse_handle)]
    pub em_tool: Option<u8>,
    /// Reference body on the calibration object, on /reference/frames (hex). Default: auto-paired.
    #[arg(long, value_name = "HANDLE", value_parser = parse_handle)]
    pub ref_tool: Option<u8>,
    /// Reference body fixed to the field generator (hex): F_OT = T_base⁻¹ · T_tool.
    #[arg(long, value_name = "HANDLE", value_parser = parse_handle)]
    pub ref_base: Option<u8>,
}

/// Formats a handle as the device reports it: two upper-case hex digits.
pub struct Handle(pub u8);

impl fmt::Display for Handle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:02X}", self.0)
    }
}

/// Parses a port handle: hex digits as the device prints them (`0A`, `a`, optional `0x`).
pub fn parse_handle(s: &str) -> Result<u8, String> {
    let digits = s
        .strip_prefix("0x")
        .or_else(|| s.strip_prefix("0X"))
        .unwrap_or(s);
    if digits.is_empty() || digits.len() > 2 {
        return Err(format!(
            "`{s}` is not a port handle (one or two hex digits, e.g. 0A)"
        ));
    }
    u8::from_str_radix(digits, 16)
        .map_err(|_| format!("`{s}` is not a port handle (one or two hex digits, e.g. 0A)"))
}

/// Extracts the system serial number from `VER 0`-style text (`NDI S/N: D4-04652`).
pub fn serial_from_text(text: &str) -> Option<String> {
    let at = text.find("S/N")?;
    let rest = text[at + 3..].trim_start_matches([':', ' ', '\t']);
    let serial: String = rest
        .chars()
        .take_while(|c| !c.is_whitespace() && !c.is_control())
        .collect();
    (!serial.is_empty()).then_some(serial)
}

/// Chooses the handle of one topic by the contract's rule: the messages that have exactly one tool
/// `ok` must be at least half of all messages, and must name the same tool in at least half of all
/// messages. Otherwise refuse, listing every handle with its `ok` count.
pub fn auto_handle<'a>(
    frames: impl Iterator<Item = &'a FrameObs> + Clone,
    topic: &str,
    flag: &str,
) -> anyhow::Result<u8> {
    let mut total = 0usize;
    let mut single: BTreeMap<u8, usize> = BTreeMap::new();
    let mut ok_counts: BTreeMap<u8, usize> = BTreeMap::new();
    for f in frames {
        total += 1;
        let mut oks = f.tools.iter().filter(|t| t.ok);
        let first = oks.next();
        let more = oks.next().is_some();
        for t in f.tools.iter().filter(|t| t.ok) {
            *ok_counts.entry(t.handle).or_default() += 1;
        }
        if let (Some(t), false) = (first, more) {
            *single.entry(t.handle).or_default() += 1;
        }
    }
    if total == 0 {
        bail!("no messages on {topic}");
    }
    let qualified: Vec<u8> = single
        .iter()
        .filter(|&(_, &n)| 2 * n >= total)
        .map(|(&h, _)| h)
        .collect();
    // Two tools can only both qualify at exactly half each: ambiguous, refuse.
    if let [h] = qualified[..] {
        return Ok(h);
    }
    let listing = if ok_counts.is_empty() {
        "no tool is ever ok".to_string()
    } else {
        ok_counts
            .iter()
            .map(|(h, n)| format!("{} ok in {n}", Handle(*h)))
            .collect::<Vec<_>>()
            .join(", ")
    };
    bail!(
        "cannot pair {topic} automatically ({total} messages; {listing}); choose with {flag} HANDLE"
    )
}

/// Resolves the pairing over all logs: explicit handles win; the others are auto-paired.
pub fn resolve_pairing(logs: &[&LogData], args: &PairingArgs) -> anyhow::Result<Pairing> {
    let em_tool = match args.em_tool {
        Some(h) => h,
        None => auto_handle(
            logs.iter().flat_map(|l| l.em.iter()),
            "/aurora/frames",
            "--em-tool",
        )?,
    };
    let ref_tool = match args.ref_tool {
        Some(h) => h,
        None if args.ref_base.is_some() => bail!("--ref-base needs --ref-tool"),
        None => auto_handle(
            logs.iter().flat_map(|l| l.reference.iter()),
            "/reference/frames",
            "--ref-tool",
        )?,
    };
    if args.ref_base == Some(ref_tool) {
        bail!(
            "--ref-base and --ref-tool name the same handle {}",
            Handle(ref_tool)
        );
    }
    let pairing = Pairing {
        em_tool,
        ref_tool,
        ref_base: args.ref_base,
    };
    for log in logs {
        for (what, handle, frames) in [
            ("--em-tool", Some(em_tool), &log.em),
            ("--ref-tool", Some(ref_tool), &log.reference),
            ("--ref-base", pairing.ref_base, &log.reference),
        ] {
            if let Some(h) = handle
                && !frames.iter().any(|f| f.tool(h).is_some_and(|t| t.ok))
            {
                bail!(
                    "{}: tool {} ({what}) is never ok in this log",
                    log.path.display(),
                    Handle(h)
                );
            }
        }
    }
    Ok(pairing)
}

/// Counts of frames dropped while building tracks (for diagnostics and the report).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TrackStats {
    /// Frames with the tool present and ok.
    pub ok: usize,
    /// Of those, dropped for an out-of-volume flag.
    pub flagged: usize,
    /// Of those, dropped for an invalid pose (non-finite, bad quaternion).
    pub invalid: usize,
}

fn stamp(log_time: u64) -> i64 {
    i64::try_from(log_time).unwrap_or(i64::MAX)
}

fn obs_pose(t: &ToolObs) -> Option<Pose> {
    pose_from_ndi(t.q, t.t).ok()
}

/// The EM sensor's usable poses (ok, not flagged, valid), sorted by time.
pub fn em_track(log: &LogData, handle: u8) -> (Vec<Stamped>, TrackStats) {
    let mut stats = TrackStats::default();
    let mut track = Vec::with_capacity(log.em.len());
    for f in &log.em {
        let Some(tool) = f.tool(handle).filter(|t| t.ok) else {
            continue;
        };
        stats.ok += 1;
        if tool.flagged {
            stats.flagged += 1;
            continue;
        }
        match obs_pose(tool) {
            Some(pose) => track.push(Stamped {
                t_ns: stamp(f.log_time),
                pose,
            }),
            None => stats.invalid += 1,
        }
    }
    track.sort_by_key(|s| s.t_ns);
    (track, stats)
}

/// The reference body's usable poses `F_OT` (relative to the base body when there is one), sorted.
pub fn reference_track(log: &LogData, tool: u8, base: Option<u8>) -> (Vec<Stamped>, TrackStats) {
    let mut stats = TrackStats::default();
    let mut track = Vec::with_capacity(log.reference.len());
    for f in &log.reference {
        let Some(t) = f.tool(tool).filter(|t| t.ok) else {
            continue;
        };
        let b = match base {
            Some(h) => match f.tool(h).filter(|b| b.ok) {
                Some(b) => Some(b),
                None => continue,
            },
            None => None,
        };
        stats.ok += 1;
        if t.flagged || b.is_some_and(|b| b.flagged) {
            stats.flagged += 1;
            continue;
        }
        let pose = match (obs_pose(t), b.map(obs_pose)) {
            (Some(p), None) => Some(p),
            (Some(p), Some(Some(base_pose))) => Some(base_pose.inverse() * p),
            _ => None,
        };
        match pose {
            Some(pose) => track.push(Stamped {
                t_ns: stamp(f.log_time),
                pose,
            }),
            None => stats.invalid += 1,
        }
    }
    track.sort_by_key(|s| s.t_ns);
    (track, stats)
}

/// Both tracks of one log.
pub fn session_tracks(
    log: &LogData,
    pairing: &Pairing,
) -> anyhow::Result<(Vec<Stamped>, Vec<Stamped>)> {
    let (em, em_stats) = em_track(log, pairing.em_tool);
    let (reference, ref_stats) = reference_track(log, pairing.ref_tool, pairing.ref_base);
    tracing::info!(
        path = %log.path.display(),
        em_ok = em_stats.ok, em_flagged = em_stats.flagged, em_invalid = em_stats.invalid,
        ref_ok = ref_stats.ok, ref_flagged = ref_stats.flagged, ref_invalid = ref_stats.invalid,
        "tracks"
    );
    if em.is_empty() {
        bail!(
            "{}: no usable frames of EM tool {} ({} ok, {} out of volume, {} invalid)",
            log.path.display(),
            Handle(pairing.em_tool),
            em_stats.ok,
            em_stats.flagged,
            em_stats.invalid
        );
    }
    if reference.is_empty() {
        bail!(
            "{}: no usable frames of reference tool {} ({} ok, {} out of volume, {} invalid)",
            log.path.display(),
            Handle(pairing.ref_tool),
            ref_stats.ok,
            ref_stats.flagged,
            ref_stats.invalid
        );
    }
    Ok((em, reference))
}

/// Reads the tracker topics of one log. A malformed message or a log without `/aurora/frames` or
/// `/reference/frames` is refused with a message that names the problem; a log cut short keeps the
/// frames of its complete chunks, with a warning on stderr.
pub fn load_log(path: &Path) -> anyhow::Result<LogData> {
    if let Err(e) = std::fs::metadata(path) {
        bail!("reading {}: {e}", path.display());
    }
    reader::read(path).with_context(|| format!("reading {}", path.display()))
}

/// Copies `input` into `output` with `/aurora/corrected` and `/foxglove/corrected` replaced by
/// `correct(raw)` of every `/aurora/frames` message (written right after it, same `log_time`).
pub fn correct_log<F>(
    input: &Path,
    output: &Path,
    correct: F,
) -> anyhow::Result<crate::cmd::correct::CorrectStats>
where
    F: FnMut(
        &emcal_log::FrameRecord,
        &mut crate::cmd::correct::CorrectStats,
    ) -> emcal_log::FrameRecord,
{
    reader::correct_log(input, output, correct)
}

mod reader {
    use super::*;
    use crate::cmd::correct::CorrectStats;
    use emcal_log::{
        AURORA_CORRECTED, AURORA_FRAMES, FOXGLOVE_CORRECTED, FrameRecord, FrameTopic, LogOptions,
        LogReader, LogRecord, LogWriter, REFERENCE_FRAMES, ToolStatus, TrackerFrame,
    };

    fn obs(frame: &TrackerFrame) -> Vec<ToolObs> {
        frame
            .tools
            .iter()
            .map(|t| {
                let ok = t.status == ToolStatus::Ok;
                ToolObs {
                    handle: t.handle,
                    ok: ok && t.q.is_some() && t.t.is_some(),
                    flagged: t.out_of_volume || t.partially_out_of_volume,
                    q: t.q.unwrap_or([f64::NAN; 4]),
                    t: t.t.unwrap_or([f64::NAN; 3]),
                }
            })
            .collect()
    }

    /// A log cut short (a crash, `kill -9`, a full disk) still holds every complete chunk: the
    /// writer closes a chunk at least every second precisely so that such a log stays usable.
    /// Its frames are used, and the loss is said on stderr, never silently.
    fn truncated(path: &Path, t: &Option<emcal_log::Truncation>) -> anyhow::Result<()> {
        if let Some(t) = t {
            eprintln!(
                "emcal: warning: {} is truncated ({t}); using the frames of its complete chunks",
                path.display()
            );
        }
        Ok(())
    }

    pub(super) fn read(path: &Path) -> anyhow::Result<LogData> {
        let topics = emcal_log::read_frame_topics(path, &[AURORA_FRAMES, REFERENCE_FRAMES])?;
        let mut log = LogData {
            path: path.to_path_buf(),
            ..Default::default()
        };
        for (name, frames) in topics {
            truncated(path, &frames.truncated)?;
            let converted: Vec<FrameObs> = frames
                .frames
                .iter()
                .map(|(t, f)| FrameObs {
                    log_time: *t,
                    tools: obs(f),
                })
                .collect();
            if frames.duplicates_dropped > 0 {
                tracing::info!(topic = %name, dropped = frames.duplicates_dropped, "repeated frames ignored");
            }
            if name == AURORA_FRAMES {
                log.em = converted;
            } else {
                log.reference = converted;
            }
        }
        for (topic, frames) in [(AURORA_FRAMES, &log.em), (REFERENCE_FRAMES, &log.reference)] {
            if frames.is_empty() {
                bail!("the log has no messages on {topic}");
            }
        }
        log.serial = read_serial(path)?;
        Ok(log)
    }

    /// The serial number in the log's metadata: `device_serial` of `emcal.session`, else an
    /// `NDI S/N` line in any metadata value (a `VER 0` reply).
    fn read_serial(path: &Path) -> anyhow::Result<Option<String>> {
        let mut reader = LogReader::open(path)?;
        let mut from_text = None;
        while let Some(record) = reader.next_record() {
            if let LogRecord::Metadata { map, .. } = record? {
                if let Some(s) = map.get("device_serial").filter(|s| !s.trim().is_empty()) {
                    return Ok(Some(s.trim().to_string()));
                }
                if from_text.is_none() {
                    from_text = map.values().find_map(|v| serial_from_text(v));
                }
            }
        }
        Ok(from_text)
    }

    pub(super) fn correct_log<F>(
        input: &Path,
        output: &Path,
        mut correct: F,
    ) -> anyhow::Result<CorrectStats>
    where
        F: FnMut(&FrameRecord, &mut CorrectStats) -> FrameRecord,
    {
        let mut reader = LogReader::open(input)?;
        let mut writer = LogWriter::create(output, LogOptions::default())
            .with_context(|| format!("creating {}", output.display()))?;
        let mut stats = CorrectStats::default();
        let copy = emcal_log::copy_through(
            &mut reader,
            &mut writer,
            &[AURORA_CORRECTED, FOXGLOVE_CORRECTED],
            |m, w| {
                if m.topic() != AURORA_FRAMES {
                    return Ok(());
                }
                let raw = m.tracker_frame()?.to_record(m.log_time)?;
                let corrected = correct(&raw, &mut stats);
                // `frame` mirrors the corrected frame onto /foxglove/corrected.
                w.frame(FrameTopic::AuroraCorrected, &corrected)
            },
        )?;
        truncated(input, &copy.truncated)?;
        writer.finish()?;
        if stats.frames == 0 {
            bail!("the log has no messages on {AURORA_FRAMES}");
        }
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn tool(handle: u8, ok: bool) -> ToolObs {
        ToolObs {
            handle,
            ok,
            flagged: false,
            q: [1.0, 0.0, 0.0, 0.0],
            t: [1.0, 2.0, 3.0],
        }
    }

    fn frame(t: u64, tools: Vec<ToolObs>) -> FrameObs {
        FrameObs { log_time: t, tools }
    }

    #[test]
    fn handles_parse_as_hex() {
        assert_eq!(parse_handle("0A"), Ok(10));
        assert_eq!(parse_handle("0x1f"), Ok(31));
        assert_eq!(parse_handle("a"), Ok(10));
        assert!(parse_handle("").is_err());
        assert!(parse_handle("100").is_err());
        assert!(parse_handle("zz").is_err());
        assert_eq!(Handle(10).to_string(), "0A");
    }

    #[test]
    fn serial_from_ver_reply() {
        let ver = "Aurora Control Firmware\nNDI S/N: D4-04652\nCharacterization Date: 2016-12-21\n";
        assert_eq!(serial_from_text(ver).as_deref(), Some("D4-04652"));
        assert_eq!(serial_from_text("no serial here"), None);
        assert_eq!(serial_from_text("NDI S/N: \n"), None);
    }

    #[test]
    fn auto_pairing_takes_the_single_ok_tool() {
        // 10 frames: tool 0A ok alone in 6, with 0B in 2, nothing in 2.
        let mut frames = Vec::new();
        for i in 0..6 {
            frames.push(frame(i, vec![tool(10, true), tool(11, false)]));
        }
        for i in 6..8 {
            frames.push(frame(i, vec![tool(10, true), tool(11, true)]));
        }
        for i in 8..10 {
            frames.push(frame(i, vec![tool(10, false), tool(11, false)]));
        }
        assert_eq!(
            auto_handle(frames.iter(), "/aurora/frames", "--em-tool").unwrap(),
            10
        );
    }

    #[test]
    fn auto_pairing_refuses_two_bodies_and_lists_counts() {
        let frames: Vec<FrameObs> = (0..10)
            .map(|i| frame(i, vec![tool(1, true), tool(2, i < 7)]))
            .collect();
        let err = auto_handle(frames.iter(), "/reference/frames", "--ref-tool").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("01 ok in 10"), "{msg}");
        assert!(msg.contains("02 ok in 7"), "{msg}");
        assert!(msg.contains("--ref-tool"), "{msg}");
        // Exactly one ok per message, but split 5/5 over two tools: ambiguous, refused.
        let frames: Vec<FrameObs> = (0..10)
            .map(|i| frame(i, vec![tool(1, i % 2 == 0), tool(2, i % 2 == 1)]))
            .collect();
        assert!(auto_handle(frames.iter(), "t", "f").is_err());
        // 6/4: the tool alone in 6 of 10 is taken.
        let frames: Vec<FrameObs> = (0..10)
            .map(|i| frame(i, vec![tool(1, i < 6), tool(2, i >= 6)]))
            .collect();
        assert_eq!(auto_handle(frames.iter(), "t", "f").unwrap(), 1);
        // 4 of 10: refused.
        let frames: Vec<FrameObs> = (0..10)
            .map(|i| frame(i, vec![tool(1, i < 4), tool(2, i >= 6)]))
            .collect();
        assert!(auto_handle(frames.iter(), "t", "f").is_err());
        assert!(auto_handle([].iter(), "t", "f").is_err());
    }

    #[test]
    fn tracks_drop_flagged_and_invalid_and_sort() {
        let mut bad = tool(10, true);
        bad.q = [2.0, 0.0, 0.0, 0.0];
        let mut flagged = tool(10, true);
        flagged.flagged = true;
        let log = LogData {
            path: "x.mcap".into(),
            em: vec![
                frame(30, vec![tool(10, true)]),
                frame(10, vec![tool(10, true)]),
                frame(20, vec![flagged]),
                frame(25, vec![bad]),
                frame(40, vec![tool(10, false)]),
            ],
            ..Default::default()
        };
        let (track, stats) = em_track(&log, 10);
        assert_eq!(
            track.iter().map(|s| s.t_ns).collect::<Vec<_>>(),
            vec![10, 30]
        );
        assert_eq!(
            stats,
            TrackStats {
                ok: 4,
                flagged: 1,
                invalid: 1
            }
        );
    }

    #[test]
    fn reference_relative_to_base() {
        let base = Pose::from_parts(
            Translation3::new(10.0, -5.0, 100.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.5)),
        );
        let body = Pose::from_parts(
            Translation3::new(-20.0, 30.0, 50.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.3, 0.0, 0.0)),
        );
        let obs = |handle: u8, p: &Pose| {
            let (q, t) = emcal_math::pose::pose_to_ndi(p);
            ToolObs {
                handle,
                ok: true,
                flagged: false,
                q,
                t,
            }
        };
        let log = LogData {
            reference: vec![
                frame(1, vec![obs(1, &base), obs(2, &body)]),
                frame(2, vec![obs(2, &body)]),
            ],
            ..Default::default()
        };
        let (track, stats) = reference_track(&log, 2, Some(1));
        assert_eq!(track.len(), 1, "a frame without the base is skipped");
        assert_eq!(stats.ok, 1);
        let expected = base.inverse() * body;
        assert!((track[0].pose.translation.vector - expected.translation.vector).norm() < 1e-9);
        assert!(track[0].pose.rotation.angle_to(&expected.rotation) < 1e-9);
        let (plain, _) = reference_track(&log, 2, None);
        assert_eq!(plain.len(), 2);
    }

    #[test]
    fn pairing_checks_tools_exist() {
        let log = LogData {
            path: "a.mcap".into(),
            em: vec![frame(1, vec![tool(10, true)])],
            reference: vec![frame(1, vec![tool(1, true)])],
            serial: None,
        };
        let p = resolve_pairing(&[&log], &PairingArgs::default()).unwrap();
        assert_eq!(
            p,
            Pairing {
                em_tool: 10,
                ref_tool: 1,
                ref_base: None
            }
        );
        let args = PairingArgs {
            em_tool: Some(11),
            ..Default::default()
        };
        let err = resolve_pairing(&[&log], &args).unwrap_err().to_string();
        assert!(err.contains("tool 0B (--em-tool) is never ok"), "{err}");
        let args = PairingArgs {
            ref_base: Some(1),
            ..Default::default()
        };
        assert!(resolve_pairing(&[&log], &args).is_err());
    }
}
