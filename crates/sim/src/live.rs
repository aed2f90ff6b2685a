//! Glue between a scenario and the virtual devices of `emcal sim` (emcal-ndi's
//! [`VirtualDevice`](emcal_ndi::device::VirtualDevice)): the live
//! [`World`] (true sensor and marker poses at any instant, what the trackers measure), the
//! [`SimSource`] that answers the device's [`ToolSource`] questions from it, and the
//! [`TruthLog`] that records what the devices sent next to the truth.
//!
//! Time: the device asks for frame `k` at its instant `t` (time since `emcal sim` started). The
//! optical reference reports the physical instant `t − reference.latency_ms`; the Aurora reports
//! `t − reference.latency_ms − latency_ms`, so the Aurora's frames reach the host `latency_ms` later
//! than the reference's frames of the same instant (interfaces.md). The scene's live schedule plays
//! the registration, calibration and validation trajectories in turn, then repeats
//! (`emcal_sim::Scene::phase_at`).
//!
//! Noise is drawn from a generator seeded by (scenario seed, device, sensor, frame), so the same
//! frame always gets the same noise whatever the order of the questions.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use crate::{Error, Result, Scenario, Scene, SensorKind};
use emcal_log::{
    BackgroundOptions, BackgroundWriter, FrameRecord, FrameTopic, LogOptions, LogWriter,
    ToolSample, WriterStats,
};
use emcal_math::Pose;
use emcal_math::pose::pose_to_ndi;
use emcal_ndi::device::{
    DeviceConfig, Pacing, PortConfig, Reading, SensorId, SentFrame, SentStatus, Tool, ToolIdentity,
    ToolSource,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Which device a source feeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The virtual Aurora (EM sensors).
    Em,
    /// The virtual optical reference (Polaris-like; the marker body, and the base body if any).
    Reference,
}

impl Role {
    /// A short name for diagnostics.
    pub fn name(self) -> &'static str {
        match self {
            Role::Em => "aurora",
            Role::Reference => "reference",
        }
    }
}

/// One sensor of a device: its port/channel and its index in the scene.
#[derive(Debug, Clone, Copy)]
struct SensorSlot {
    id: SensorId,
    /// Index into the scene's EM sensors (Em) or bodies (Reference).
    index: usize,
    /// 5DOF (EM only).
    five_dof: bool,
}

/// The simulated lab, shared by both devices.
#[derive(Debug)]
pub struct World {
    scene: Scene,
    em_slots: Vec<SensorSlot>,
    ref_slots: Vec<SensorSlot>,
}

impl World {
    /// Builds the scene of `scenario` (with its seed). The EM tools of the scenario go to the
    /// Aurora's ports 1, 2, ... in order (a dual-5DOF tool's two sensors on channels 0 and 1 of its
    /// port); the reference bodies (marker body, then the base body) to the reference's ports.
    pub fn new(scenario: &Scenario) -> Result<Arc<World>> {
        let scene = Scene::new(scenario, scenario.seed)?;
        let mut em_slots: Vec<SensorSlot> = Vec::new();
        for (index, sensor) in scene.sensors().iter().enumerate() {
            let port = u8::try_from(sensor.tool + 1)
                .ok()
                .filter(|p| *p <= 4)
                .ok_or(Error::NoPort {
                    tool: sensor.tool + 1,
                })?;
            let channel = em_slots.iter().filter(|s| s.id.port == port).count();
            let channel = u8::try_from(channel).unwrap_or(u8::MAX);
            em_slots.push(SensorSlot {
                id: SensorId { port, channel },
                index,
                five_dof: sensor.kind == SensorKind::FiveDof,
            });
        }
        let ref_slots = (0..scene.bodies().len())
            .map(|index| SensorSlot {
                id: SensorId {
                    port: u8::try_from(index + 1).unwrap_or(u8::MAX),
                    channel: 0,
                },
                index,
                five_dof: false,
            })
            .collect();
        Ok(Arc::new(World {
            scene,
            em_slots,
            ref_slots,
        }))
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        self.scene.scenario()
    }

    /// The device configuration of `role`.
    pub fn device_config(&self, role: Role, unpaced: bool) -> DeviceConfig {
        let pacing = if unpaced {
            Pacing::Unpaced
        } else {
            Pacing::Clock
        };
        let scenario = self.scene.scenario();
        match role {
            Role::Em => {
                let mut ports: Vec<PortConfig> = Vec::new();
                for slot in &self.em_slots {
                    let serial =
                        0x3A1F_0000 + u32::from(slot.id.port) * 2 + u32::from(slot.id.channel);
                    match ports.iter_mut().find(|p| p.port == slot.id.port) {
                        Some(p) => {
                            if let Tool::FiveDof(first) = &p.tool {
                                p.tool = Tool::DualFiveDof(
                                    first.clone(),
                                    ToolIdentity::five_dof(serial),
                                );
                            }
                        }
                        None => {
                            let tool = if slot.five_dof {
                                Tool::FiveDof(ToolIdentity::five_dof(serial))
                            } else {
                                Tool::SixDof(ToolIdentity::six_dof(serial))
                            };
                            ports.push(PortConfig::new(slot.id.port, tool));
                        }
                    }
                }
                DeviceConfig::aurora()
                    .with_frame_rate_hz(drifted(scenario.em.rate_hz, scenario.em.drift_ppm))
                    .with_pacing(pacing)
                    .with_ports(ports)
            }
            Role::Reference => {
                let ports = self
                    .ref_slots
                    .iter()
                    .map(|s| {
                        let id = ToolIdentity::passive(0x5000_0000 + u32::from(s.id.port));
                        PortConfig::new(s.id.port, Tool::Passive(id))
                    })
                    .collect();
                DeviceConfig::polaris()
                    .with_frame_rate_hz(drifted(
                        scenario.reference.rate_hz,
                        scenario.reference.drift_ppm,
                    ))
                    .with_pacing(pacing)
                    .with_ports(ports)
            }
        }
    }
}

/// A device's frame rate as the host clock sees it: the nominal rate with the device clock's drift.
fn drifted(rate_hz: f64, drift_ppm: f64) -> f64 {
    rate_hz * (1.0 + drift_ppm * 1e-6)
}

/// The true pose behind one (sensor, frame), kept for the truth log.
#[derive(Debug, Clone, Copy)]
struct TruthEntry {
    sensor: SensorId,
    frame: u32,
    truth: Pose,
}

/// How many recent (sensor, frame) truths a source keeps (BX and TX of the last frames).
const TRUTH_CACHE: usize = 256;

/// Answers a virtual device's pose questions from the [`World`].
#[derive(Debug)]
pub struct SimSource {
    world: Arc<World>,
    role: Role,
    truths: VecDeque<TruthEntry>,
    sink: Option<TruthSink>,
}

impl SimSource {
    /// A source for `role`; `sink` receives the sent frames with their truth.
    pub fn new(world: Arc<World>, role: Role, sink: Option<TruthSink>) -> SimSource {
        SimSource {
            world,
            role,
            truths: VecDeque::with_capacity(TRUTH_CACHE),
            sink,
        }
    }

    fn physical_s(&self, t: Duration) -> f64 {
        let s = self.world.scenario();
        let lag_ms = match self.role {
            Role::Em => s.reference.latency_ms + s.latency_ms,
            Role::Reference => s.reference.latency_ms,
        };
        t.as_secs_f64() - lag_ms / 1000.0
    }

    fn noise_rng(&self, sensor: SensorId, frame: u32) -> ChaCha8Rng {
        let role = match self.role {
            Role::Em => 1u64,
            Role::Reference => 2,
        };
        let key = self
            .world
            .scenario()
            .seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ role << 56
            ^ u64::from(sensor.port) << 48
            ^ u64::from(sensor.channel) << 40
            ^ u64::from(frame);
        ChaCha8Rng::seed_from_u64(key)
    }

    fn slot(&self, sensor: SensorId) -> Option<SensorSlot> {
        let slots = match self.role {
            Role::Em => &self.world.em_slots,
            Role::Reference => &self.world.ref_slots,
        };
        slots.iter().copied().find(|s| s.id == sensor)
    }

    fn remember(&mut self, sensor: SensorId, frame: u32, truth: Pose) {
        if self.truths.len() == TRUTH_CACHE {
            self.truths.pop_front();
        }
        self.truths.push_back(TruthEntry {
            sensor,
            frame,
            truth,
        });
    }

    fn truth_of(&self, sensor: SensorId, frame: u32) -> Option<Pose> {
        self.truths
            .iter()
            .rev()
            .find(|e| e.sensor == sensor && e.frame == frame)
            .map(|e| e.truth)
    }

    /// Records the frames a reply sent (one log message per reply; the truth beside it).
    pub fn record_sent(&mut self, sent: &[SentFrame], log_time_ns: i64) {
        let Some(sink) = &self.sink else { return };
        let log_time = u64::try_from(log_time_ns).unwrap_or(0);
        let (sent_topic, truth_topic) = match self.role {
            Role::Em => (FrameTopic::AuroraFrames, FrameTopic::TruthAurora),
            Role::Reference => (FrameTopic::ReferenceFrames, FrameTopic::TruthReference),
        };
        // Replies to several commands can arrive in one output: a repeated handle starts a new one.
        let mut start = 0;
        while start < sent.len() {
            let mut end = start + 1;
            while end < sent.len()
                && !sent[start..end]
                    .iter()
                    .any(|s| s.handle == sent[end].handle)
            {
                end += 1;
            }
            let mut raw = FrameRecord::new(log_time);
            let mut truth = FrameRecord::new(log_time);
            for s in &sent[start..end] {
                let sample = match s.status {
                    SentStatus::Valid { q, t, rms } => {
                        ToolSample::ok(s.handle, q, t, rms, s.port_status.unwrap_or(0), s.frame)
                    }
                    SentStatus::Missing => {
                        ToolSample::missing(s.handle, s.port_status.unwrap_or(0), s.frame)
                    }
                    SentStatus::Disabled => ToolSample::disabled(s.handle),
                };
                if raw.push(sample).is_err() {
                    break;
                }
                if let Some(pose) = self.truth_of(s.sensor, s.frame) {
                    let (q, t) = pose_to_ndi(&pose);
                    let mut ts =
                        ToolSample::ok(s.handle, q, t, 0.0, s.port_status.unwrap_or(0), s.frame);
                    ts.out_of_volume = sample.out_of_volume;
                    ts.partially_out_of_volume = sample.partially_out_of_volume;
                    let _ = truth.push(ts);
                }
            }
            sink.send(sent_topic, raw);
            if !truth.is_empty() {
                sink.send(truth_topic, truth);
            }
            start = end;
        }
    }
}

impl ToolSource for SimSource {
    fn sample(&mut self, sensor: SensorId, frame: u32, t: Duration) -> Reading {
        let Some(slot) = self.slot(sensor) else {
            return Reading::Missing;
        };
        let t_phys = self.physical_s(t);
        let mut rng = self.noise_rng(sensor, frame);
        let world = Arc::clone(&self.world);
        let scene = &world.scene;
        let sample = match self.role {
            Role::Em => scene.sample_em(slot.index, t_phys, &mut rng),
            Role::Reference => scene.sample_reference(slot.index, t_phys, &mut rng),
        };
        let Ok(s) = sample else {
            return Reading::Missing;
        };
        self.remember(sensor, frame, s.truth);
        if s.flags.missing {
            return Reading::Missing;
        }
        let (q, t) = pose_to_ndi(&s.measured);
        let noise = &scene.scenario().noise;
        // The indicator value: the order of the position noise (5DOF sensors report 0).
        let rms = match self.role {
            Role::Em if slot.five_dof => 0.0,
            Role::Em => noise.em_indicator(),
            Role::Reference => noise.reference_indicator(),
        };
        Reading::Valid {
            q,
            t,
            rms,
            out_of_volume: s.flags.out_of_volume,
            partially_out_of_volume: s.flags.partially_out_of_volume && !slot.five_dof,
        }
    }
}

/// A handle on the [`TruthLog`]'s background writer. Never blocks: a full queue drops the
/// record and the writer counts it.
#[derive(Debug, Clone)]
pub struct TruthSink {
    writer: Arc<BackgroundWriter>,
}

impl TruthSink {
    fn send(&self, topic: FrameTopic, record: FrameRecord) {
        let _ = self.writer.try_frame(topic, record);
    }
}

/// The `--truth-log` MCAP file, written by emcal-log's background writer (a thread behind a
/// bounded queue), so device timing never waits on the disk.
#[derive(Debug)]
pub struct TruthLog {
    writer: Arc<BackgroundWriter>,
}

impl TruthLog {
    /// Creates the log file and starts its writer thread. The scenario is stored as metadata
    /// (`emcal.sim`: scenario TOML, seed, emcal version).
    pub fn create(path: &Path, world: &World) -> Result<TruthLog> {
        let log_error = |what: &'static str| {
            move |source| Error::TruthLog {
                what,
                path: path.to_path_buf(),
                source,
            }
        };
        let mut writer =
            LogWriter::create(path, LogOptions::default()).map_err(log_error("cannot create"))?;
        let mut meta = std::collections::BTreeMap::new();
        meta.insert("scenario".to_string(), world.scenario().to_toml_string());
        meta.insert("seed".to_string(), world.scenario().seed.to_string());
        meta.insert(
            "emcal_version".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        );
        writer
            .metadata("emcal.sim", &meta)
            .map_err(log_error("cannot write the metadata of"))?;
        let writer = BackgroundWriter::spawn(writer, BackgroundOptions::default())
            .map_err(log_error("cannot start the writer of"))?;
        Ok(TruthLog {
            writer: Arc::new(writer),
        })
    }

    /// A handle for a device's source.
    pub fn sink(&self) -> Option<TruthSink> {
        Some(TruthSink {
            writer: Arc::clone(&self.writer),
        })
    }

    /// Writes everything queued and the summary. Every [`TruthSink`] must have been dropped.
    pub fn finish(self) -> Result<WriterStats> {
        match Arc::try_unwrap(self.writer) {
            Ok(w) => w
                .finish()
                .map_err(|source| Error::TruthLogFinish { source }),
            Err(_) => Err(Error::TruthLogInUse),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_ndi::device::ReplyFormat;

    const THREE_TOOLS: &str = "seed = 3\n[[tools]]\nkind = \"6dof\"\n[[tools]]\nkind = \"dual-5dof\"\n[[tools]]\nkind = \"5dof\"\n";

    fn world(text: &str) -> Arc<World> {
        World::new(&Scenario::from_toml_str(text).expect("scenario")).expect("world")
    }

    #[test]
    fn tools_map_to_ports_and_channels() {
        let w = world(THREE_TOOLS);
        let em = w.device_config(Role::Em, false);
        assert_eq!(em.ports.len(), 3);
        assert_eq!(
            (em.ports[0].port, em.ports[1].port, em.ports[2].port),
            (1, 2, 3)
        );
        assert!(matches!(em.ports[0].tool, Tool::SixDof(_)));
        assert!(matches!(em.ports[1].tool, Tool::DualFiveDof(..)));
        assert!(matches!(em.ports[2].tool, Tool::FiveDof(_)));
        assert!(em.validate().is_ok());
        assert_eq!(em.pacing, Pacing::Clock);
        assert!(
            (em.frame_rate_hz - 40.0).abs() < 0.01,
            "{}",
            em.frame_rate_hz
        );
        let slots: Vec<SensorId> = w.em_slots.iter().map(|s| s.id).collect();
        let id = |port, channel| SensorId { port, channel };
        assert_eq!(slots, vec![id(1, 0), id(2, 0), id(2, 1), id(3, 0)]);
        let reference = w.device_config(Role::Reference, true);
        assert_eq!(reference.pacing, Pacing::Unpaced);
        assert!(matches!(reference.ports[0].tool, Tool::Passive(_)));
        assert!((reference.frame_rate_hz - 60.0).abs() < 0.01);
        // More than four EM tools do not fit an Aurora.
        let five = "[[tools]]\nkind = \"6dof\"\n".repeat(5);
        assert!(World::new(&Scenario::from_toml_str(&five).expect("scenario")).is_err());
    }

    #[test]
    fn samples_are_deterministic_per_frame_and_lag_the_reference() {
        let w = world(THREE_TOOLS);
        let mut a = SimSource::new(Arc::clone(&w), Role::Em, None);
        let mut b = SimSource::new(Arc::clone(&w), Role::Em, None);
        let s = SensorId {
            port: 1,
            channel: 0,
        };
        let t = Duration::from_millis(2500);
        let first = a.sample(s, 100, t);
        let _ = b.sample(
            SensorId {
                port: 2,
                channel: 1,
            },
            7,
            Duration::from_secs(1),
        );
        assert_eq!(
            b.sample(s, 100, t),
            first,
            "same (sensor, frame, t): same reading"
        );
        assert_ne!(a.sample(s, 101, t), first, "another frame: other noise");
        // The EM truth at t is the scene's truth at t − (reference latency + latency).
        let lag = w.scenario().latency_ms + w.scenario().reference.latency_ms;
        let expected = w
            .scene
            .sample_em(
                0,
                t.as_secs_f64() - lag / 1000.0,
                &mut ChaCha8Rng::seed_from_u64(0),
            )
            .expect("sample")
            .truth;
        let truth = a.truth_of(s, 100).expect("remembered");
        assert!((truth.translation.vector - expected.translation.vector).norm() < 1e-9);
        match first {
            Reading::Valid { rms, .. } => assert!(rms > 0.0 && rms < 1.0, "6DOF indicator {rms}"),
            other => panic!("expected a pose, got {other:?}"),
        }
        match a.sample(
            SensorId {
                port: 3,
                channel: 0,
            },
            100,
            t,
        ) {
            Reading::Valid {
                rms,
                partially_out_of_volume,
                ..
            } => {
                assert_eq!(rms, 0.0, "5DOF sensors report no indicator");
                assert!(!partially_out_of_volume);
            }
            other => panic!("expected a pose, got {other:?}"),
        }
        assert_eq!(
            a.sample(
                SensorId {
                    port: 4,
                    channel: 0
                },
                100,
                t
            ),
            Reading::Missing
        );
    }

    #[test]
    fn sent_frames_go_to_the_truth_log_one_message_per_reply() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("truth.mcap");
        let w = world(THREE_TOOLS);
        let log = TruthLog::create(&path, &w).expect("log");
        let mut src = SimSource::new(Arc::clone(&w), Role::Em, log.sink());
        let s0 = SensorId {
            port: 1,
            channel: 0,
        };
        let s1 = SensorId {
            port: 2,
            channel: 0,
        };
        let t = Duration::from_secs(3);
        let mut sent = Vec::new();
        for (handle, sensor) in [(0x0A, s0), (0x0B, s1)] {
            let Reading::Valid { q, t: p, rms, .. } = src.sample(sensor, 120, t) else {
                panic!("pose expected");
            };
            sent.push(SentFrame {
                format: ReplyFormat::Bx,
                handle,
                sensor,
                frame: 120,
                instant: t,
                port_status: Some(0x31),
                status: SentStatus::Valid { q, t: p, rms },
                system_status: 0,
            });
        }
        // Two replies in one output (the handle repeats): two messages per topic.
        let mut two = sent.clone();
        two.extend(sent.iter().copied());
        src.record_sent(&two, 1_700_000_000_000_000_000);
        drop(src);
        let stats = log.finish().expect("finish");
        assert_eq!(stats.written, 4);
        assert_eq!(stats.dropped, 0);
        let mut counts = std::collections::BTreeMap::new();
        for m in emcal_log::LogReader::open(&path).expect("open") {
            let m = m.expect("message");
            if !emcal_log::is_frame_topic(m.topic()) {
                continue; // the Foxglove mirror
            }
            let frame = m.tracker_frame().expect("frame");
            assert_eq!(frame.tools.len(), 2);
            assert_eq!(frame.tools[0].frame, Some(120));
            *counts.entry(m.topic().to_owned()).or_insert(0) += 1;
        }
        assert_eq!(counts.get(emcal_log::AURORA_FRAMES), Some(&2));
        assert_eq!(counts.get(emcal_log::TRUTH_AURORA), Some(&2));
    }
}
