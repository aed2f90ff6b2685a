//! The simulated lab: rig, sensors, field, trajectories, clocks; sampled live or as whole sessions
//! (the `session` submodule); the values it hands out are in the `types` submodule.

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use emcal_math::PoseJson;

use crate::events::{EventClock, events_error};
use crate::field::DistortionField;
use crate::scenario::{ClockConfig, EpisodeKind, Phase, Scenario, ToolKind, parse_handle};
use crate::trajectory::Trajectory;
use crate::{Error, Pose, Result};

mod session;
mod types;

pub use session::simulate_session;
pub use types::{
    BodyInfo, BodyRole, EmFrame, Flags, RefFrame, ReferenceTruth, Sample, SensorInfo, SensorKind,
    SensorTruth, SessionTruth, SimSession, Truth,
};

/// Derives an independent seed for one purpose from the scene's seed (SplitMix64).
pub fn sub_seed(seed: u64, tag: u64) -> u64 {
    let mut z = seed ^ tag.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

const TAG_RIG: u64 = 1;
const TAG_FIELD: u64 = 2;
const TAG_TRAJECTORY: u64 = 10;
const TAG_EPISODES: u64 = 20;
const TAG_SESSION: u64 = 30;
const TAG_EPOCH: u64 = 40;

#[derive(Clone, Copy, Debug, PartialEq)]
struct Episode {
    kind: EpisodeKind,
    start: f64,
    end: f64,
}

/// The simulated lab, deterministic given the scenario and the seed.
#[derive(Clone, Debug)]
pub struct Scene {
    scenario: Scenario,
    seed: u64,
    f_a: Pose,
    camera_base: Option<Pose>,
    sensors: Vec<SensorInfo>,
    bodies: Vec<BodyInfo>,
    field: DistortionField,
    trajectories: [Trajectory; 3],
    /// Per tool, per phase.
    episodes: Vec<[Vec<Episode>; 3]>,
    epoch_ns: i64,
}

fn random_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
    loop {
        let q: [f64; 4] = [0, 1, 2, 3].map(|_| rng.sample(StandardNormal));
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if n > 1e-6 {
            return UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q[0], q[1], q[2], q[3],
            ));
        }
    }
}

fn random_direction(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    random_rotation(rng) * Vector3::z()
}

fn random_pose(rng: &mut ChaCha8Rng, distance: f64) -> Pose {
    let r = random_rotation(rng);
    let t = random_direction(rng) * distance;
    Pose::from_parts(Translation3::from(t), r)
}

fn gauss3(rng: &mut ChaCha8Rng, sigma: f64) -> Vector3<f64> {
    Vector3::new(
        rng.sample::<f64, _>(StandardNormal),
        rng.sample::<f64, _>(StandardNormal),
        rng.sample::<f64, _>(StandardNormal),
    ) * sigma
}

/// Applies measurement noise: `p + n_p`, `R · exp(n_r)`.
fn noisy(pose: &Pose, rng: &mut ChaCha8Rng, sigma_mm: f64, sigma_rad: f64) -> Pose {
    let dp = gauss3(rng, sigma_mm);
    let dr = gauss3(rng, sigma_rad);
    Pose::from_parts(
        Translation3::from(pose.translation.vector + dp),
        pose.rotation * UnitQuaternion::from_scaled_axis(dr),
    )
}

/// The 5DOF report of a rotation: the minimal rotation taking `+z` to the rotated `+z`.
pub fn five_dof(r: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let axis = r * Vector3::z();
    UnitQuaternion::rotation_between(&Vector3::z(), &axis).unwrap_or_else(|| {
        // Antiparallel: a half turn about x.
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    })
}

/// The roll a 5DOF sensor reports about its coil axis (radians): the device does not measure it,
/// so it is an arbitrary but deterministic slow drift in the session time `t_s`, with its own
/// offset per sensor, unrelated to the true roll. The reported rotation is `five_dof(R) · Rz(roll)`.
pub fn five_dof_roll(sensor: usize, t_s: f64) -> f64 {
    let k = sensor as f64;
    0.7 * k + 0.05 * t_s + 0.4 * (std::f64::consts::TAU * 0.031 * t_s + k).sin()
}

/// The rotation a sensor of `kind` measures with the field's rotation error `r` at its true pose.
/// A 6DOF sensor's error is taken in its own frame, `R*·exp(r)` (the error convention of
/// `method.md`). A 5DOF coil is symmetric about its axis and senses no roll, so its error cannot
/// depend on the roll it does not sense: it is taken in the tracker's frame, `exp(r)·R*`, whose
/// axis `exp(r(p*, a*))·a*` is a function of the true position and axis alone (the device's roll
/// report replaces the rest, [`five_dof_roll`]).
fn distorted_rotation(
    kind: SensorKind,
    truth: &UnitQuaternion<f64>,
    r: &Vector3<f64>,
) -> UnitQuaternion<f64> {
    let err = UnitQuaternion::from_scaled_axis(*r);
    match kind {
        SensorKind::SixDof => truth * err,
        SensorKind::FiveDof => err * truth,
    }
}

impl Scene {
    /// Builds the scene of a scenario with a seed (use `scenario.seed` unless overridden).
    pub fn new(scenario: &Scenario, seed: u64) -> Result<Scene> {
        scenario.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(seed, TAG_RIG));
        let base_body = scenario.reference.base_body;
        let distance =
            scenario
                .rig
                .reference_distance_mm
                .unwrap_or(if base_body { 150.0 } else { 1500.0 });
        let pose_of = |p: &PoseJson, key: &str| {
            p.to_pose().map_err(|source| Error::Pose {
                key: key.to_owned(),
                source,
            })
        };
        // Draw everything in a fixed order, so a given pose does not change the others.
        let random_f_a = random_pose(&mut rng, distance);
        let f_a = match &scenario.rig.f_a {
            Some(p) => pose_of(p, "rig.f_a")?,
            None => random_f_a,
        };
        let random_base = random_pose(&mut rng, 1500.0);
        let camera_base = if base_body {
            Some(match &scenario.reference.camera_base {
                Some(p) => pose_of(p, "reference.camera_base")?,
                None => random_base,
            })
        } else {
            None
        };
        let offset = scenario.rig.sensor_offset_mm;
        let first_f_b = random_pose(&mut rng, offset);
        let mut sensors: Vec<SensorInfo> = Vec::new();
        let mut used: Vec<u8> = Vec::new();
        for (i, t) in scenario.tools.iter().enumerate() {
            if let Some(h) = &t.handle {
                used.push(parse_handle(&format!("tools[{i}].handle"), h)?);
            }
        }
        let mut next_free = 0x0Au8;
        let mut take_free = |used: &mut Vec<u8>| {
            while used.contains(&next_free) && next_free < u8::MAX {
                next_free += 1;
            }
            let h = next_free;
            used.push(h);
            h
        };
        for (i, t) in scenario.tools.iter().enumerate() {
            // Further tools sit close to the first on the same object.
            let near = random_pose(&mut rng, 0.3 * offset);
            let drawn = if i == 0 { first_f_b } else { first_f_b * near };
            let f_b = match &t.f_b {
                Some(p) => pose_of(p, &format!("tools[{i}].f_b"))?,
                None => drawn,
            };
            let handle = match &t.handle {
                Some(h) => parse_handle(&format!("tools[{i}].handle"), h)?,
                None => take_free(&mut used),
            };
            match t.kind {
                ToolKind::SixDof | ToolKind::FiveDof => sensors.push(SensorInfo {
                    handle,
                    kind: if t.kind == ToolKind::SixDof {
                        SensorKind::SixDof
                    } else {
                        SensorKind::FiveDof
                    },
                    tool: i,
                    f_b,
                }),
                ToolKind::Dual5Dof => {
                    // Two coils 15 mm apart, axes 45° apart, so that together they give 6DOF.
                    let second = f_b
                        * Pose::from_parts(
                            Translation3::new(0.0, 0.0, 15.0),
                            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 45f64.to_radians()),
                        );
                    let next = handle.wrapping_add(1);
                    let handle2 = if used.contains(&next) {
                        take_free(&mut used)
                    } else {
                        used.push(next);
                        next
                    };
                    for (h, fb) in [(handle, f_b), (handle2, second)] {
                        sensors.push(SensorInfo {
                            handle: h,
                            kind: SensorKind::FiveDof,
                            tool: i,
                            f_b: fb,
                        });
                    }
                }
            }
        }
        let mut bodies = vec![BodyInfo {
            handle: parse_handle("reference.handle", &scenario.reference.handle)?,
            role: BodyRole::Tool,
        }];
        if base_body {
            bodies.push(BodyInfo {
                handle: parse_handle("reference.base_handle", &scenario.reference.base_handle)?,
                role: BodyRole::Base,
            });
        }
        let field = DistortionField::new(
            &scenario.field,
            scenario.volume.centre_mm,
            scenario.volume.size_mm,
            sub_seed(seed, TAG_FIELD),
        )?;
        let trajectories = Phase::ALL.map(|phase| {
            Trajectory::new(
                &scenario.trajectory(phase),
                UnitQuaternion::identity(),
                sub_seed(seed, TAG_TRAJECTORY + phase.index()),
            )
        });
        let episodes = scenario
            .tools
            .iter()
            .enumerate()
            .map(|(i, tool)| {
                Phase::ALL.map(|phase| {
                    let duration = trajectories[phase.index() as usize].duration_s();
                    let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(
                        seed,
                        TAG_EPISODES + 3 * i as u64 + phase.index(),
                    ));
                    let mut list: Vec<Episode> = tool
                        .episodes
                        .iter()
                        .filter(|e| e.phase.is_none_or(|p| p == phase))
                        .map(|e| Episode {
                            kind: e.kind,
                            start: e.start_s,
                            end: e.start_s + e.duration_s,
                        })
                        .collect();
                    for (kind, per_min) in [
                        (EpisodeKind::Missing, tool.missing_per_min),
                        (EpisodeKind::OutOfVolume, tool.out_of_volume_per_min),
                    ] {
                        if per_min <= 0.0 {
                            continue;
                        }
                        let mean_gap = 60.0 / per_min;
                        let mut t = 0.0;
                        loop {
                            t += -mean_gap * (1.0 - rng.random::<f64>()).ln();
                            if t >= duration {
                                break;
                            }
                            let len = -tool.episode_mean_s * (1.0 - rng.random::<f64>()).ln();
                            list.push(Episode {
                                kind,
                                start: t,
                                end: t + len,
                            });
                            t += len;
                        }
                    }
                    list
                })
            })
            .collect();
        // A plausible fixed epoch: some second of 2025, from the seed.
        let epoch_s = 1_735_689_600i64 + (sub_seed(seed, TAG_EPOCH) % (365 * 86_400)) as i64;
        Ok(Scene {
            scenario: scenario.clone(),
            seed,
            f_a,
            camera_base,
            sensors,
            bodies,
            field,
            trajectories,
            episodes,
            epoch_ns: epoch_s * 1_000_000_000,
        })
    }

    /// The scenario the scene was built from.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// `F_A`: field generator → reference coordinates.
    pub fn f_a(&self) -> &Pose {
        &self.f_a
    }

    /// The base body's pose in camera coordinates, when there is a base body.
    pub fn camera_base(&self) -> Option<&Pose> {
        self.camera_base.as_ref()
    }

    /// Every EM sensor, in handle-assignment order (a dual-5DOF tool gives two).
    pub fn sensors(&self) -> &[SensorInfo] {
        &self.sensors
    }

    /// Every body the reference tracks: the tool body first, then the base body if any.
    pub fn bodies(&self) -> &[BodyInfo] {
        &self.bodies
    }

    /// The distortion field.
    pub fn field(&self) -> &DistortionField {
        &self.field
    }

    /// The trajectory of a phase.
    pub fn trajectory(&self, phase: Phase) -> &Trajectory {
        &self.trajectories[phase.index() as usize]
    }

    /// The host time (ns) at which a phase's session starts: the phases follow each other with a
    /// minute between them, from a fixed epoch drawn from the seed.
    pub fn session_start_ns(&self, phase: Phase) -> i64 {
        let mut t = self.epoch_ns;
        for p in Phase::ALL {
            if p == phase {
                break;
            }
            t += ((self.trajectory(p).duration_s() + 60.0).ceil() as i64) * 1_000_000_000;
        }
        t
    }

    /// The live schedule: which phase's trajectory plays at physical time `t_s` since the
    /// device started, and the time within it. The phases play in order and then repeat.
    pub fn phase_at(&self, t_s: f64) -> (Phase, f64) {
        let total: f64 = Phase::ALL
            .iter()
            .map(|p| self.trajectory(*p).duration_s())
            .sum();
        let mut t = if t_s.is_finite() && total > 0.0 {
            t_s.max(0.0) % total
        } else {
            0.0
        };
        for p in Phase::ALL {
            let d = self.trajectory(p).duration_s();
            if t < d {
                return (p, t);
            }
            t -= d;
        }
        (
            Phase::Validation,
            self.trajectory(Phase::Validation).duration_s(),
        )
    }

    /// The true pose of sensor `sensor` in `G` at `t_s` seconds into `phase`.
    pub fn sensor_truth(&self, phase: Phase, sensor: usize, t_s: f64) -> Result<Pose> {
        let s = self.sensor(sensor)?;
        let x0 = self.trajectory(phase).pose_at(t_s);
        Ok(self.body_in_g(&x0) * s.f_b)
    }

    fn sensor(&self, index: usize) -> Result<&SensorInfo> {
        self.sensors.get(index).ok_or(Error::NoSuchIndex {
            what: "EM sensor",
            index,
            count: self.sensors.len(),
        })
    }

    fn body_in_g(&self, x0: &Pose) -> Pose {
        // The trajectory is the first sensor's pose; the body follows from its F_B.
        match self.sensors.first() {
            Some(s) => x0 * s.f_b.inverse(),
            None => *x0,
        }
    }

    fn flags(&self, phase: Phase, tool: usize, t_s: f64, p: &Point3<f64>) -> Flags {
        let v = &self.scenario.volume;
        let mut flags = Flags::default();
        let mut inside_margin = f64::INFINITY;
        for i in 0..3 {
            let d = (p[i] - v.tracker_min_mm[i]).min(v.tracker_max_mm[i] - p[i]);
            inside_margin = inside_margin.min(d);
        }
        if inside_margin < 0.0 {
            flags.out_of_volume = true;
        } else if inside_margin < v.partial_margin_mm {
            flags.partially_out_of_volume = true;
        }
        if let Some(eps) = self.episodes.get(tool) {
            for e in &eps[phase.index() as usize] {
                if t_s >= e.start && t_s < e.end {
                    match e.kind {
                        EpisodeKind::Missing => flags.missing = true,
                        EpisodeKind::OutOfVolume => flags.out_of_volume = true,
                        EpisodeKind::PartiallyOutOfVolume => flags.partially_out_of_volume = true,
                    }
                }
            }
        }
        flags
    }

    /// Samples EM sensor `sensor` at `t_s` seconds into `phase`: truth, the field, noise, flags.
    /// Always draws the same amount of randomness, so that flags do not shift the noise.
    pub fn sample_em_in(
        &self,
        phase: Phase,
        sensor: usize,
        t_s: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<Sample> {
        let clock = EventClock::Session { phase, t_s };
        self.sample_em_clocked(phase, sensor, t_s, clock, rng)
    }

    /// [`Scene::sample_em_in`] with the scenario's `[[events]]` on `clock`.
    fn sample_em_clocked(
        &self,
        phase: Phase,
        sensor: usize,
        t_s: f64,
        clock: EventClock,
        rng: &mut ChaCha8Rng,
    ) -> Result<Sample> {
        let s = *self.sensor(sensor)?;
        let truth = self.sensor_truth(phase, sensor, t_s)?;
        let p = Point3::from(truth.translation.vector);
        let (e, r) = self
            .field
            .eval_with_axis(&p, &(truth.rotation * Vector3::z()));
        let (e_ev, r_ev) = events_error(&self.scenario.events, clock, &p);
        let (e, r) = (e + e_ev, r + r_ev);
        let distorted = Pose::from_parts(
            Translation3::from(truth.translation.vector + e),
            distorted_rotation(s.kind, &truth.rotation, &r),
        );
        let n = &self.scenario.noise;
        let mut measured = noisy(
            &distorted,
            rng,
            n.em_position_mm,
            n.em_orientation_deg.to_radians(),
        );
        if s.kind == SensorKind::FiveDof {
            let roll =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), five_dof_roll(sensor, t_s));
            measured.rotation = five_dof(&measured.rotation) * roll;
        }
        Ok(Sample {
            measured,
            truth,
            flags: self.flags(phase, s.tool, t_s, &p),
        })
    }

    /// Samples reference body `body` at `t_s` seconds into `phase`, in camera coordinates.
    pub fn sample_reference_in(
        &self,
        phase: Phase,
        body: usize,
        t_s: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<Sample> {
        let info = self.bodies.get(body).ok_or(Error::NoSuchIndex {
            what: "reference body",
            index: body,
            count: self.bodies.len(),
        })?;
        let truth = match info.role {
            BodyRole::Tool => {
                let x0 = self.trajectory(phase).pose_at(t_s);
                let f_ot = self.f_a * self.body_in_g(&x0);
                match &self.camera_base {
                    Some(c) => c * f_ot,
                    None => f_ot,
                }
            }
            BodyRole::Base => self.camera_base.unwrap_or_else(Pose::identity),
        };
        let n = &self.scenario.noise;
        let measured = noisy(
            &truth,
            rng,
            n.reference_position_mm,
            n.reference_orientation_deg.to_radians(),
        );
        Ok(Sample {
            measured,
            truth,
            flags: Flags::default(),
        })
    }

    /// Live sampling for the virtual device: EM sensor `sensor` at physical time `t_phys_s` since
    /// the device started (the device subtracts its own latency first), on [`Scene::phase_at`]'s
    /// schedule.
    pub fn sample_em(&self, sensor: usize, t_phys_s: f64, rng: &mut ChaCha8Rng) -> Result<Sample> {
        let (phase, t) = self.phase_at(t_phys_s);
        let clock = EventClock::Live { t_s: t_phys_s };
        self.sample_em_clocked(phase, sensor, t, clock, rng)
    }

    /// Live sampling of reference body `body` (see [`Scene::sample_em`]).
    pub fn sample_reference(
        &self,
        body: usize,
        t_phys_s: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<Sample> {
        let (phase, t) = self.phase_at(t_phys_s);
        self.sample_reference_in(phase, body, t, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::NoiseConfig;
    use crate::scenario::{EpisodeConfig, ToolConfig, TrajectoryConfig};

    fn quiet(mut s: Scenario) -> Scenario {
        s.noise = NoiseConfig {
            em_position_mm: 0.0,
            em_orientation_deg: 0.0,
            reference_position_mm: 0.0,
            reference_orientation_deg: 0.0,
        };
        s
    }

    fn short() -> Scenario {
        let mut s = Scenario::default();
        s.registration.poses = Some(6);
        s.calibration.duration_s = Some(4.0);
        s.validation.duration_s = Some(3.0);
        s
    }

    fn close(a: &Pose, b: &Pose, mm: f64, rad: f64) -> bool {
        (a.translation.vector - b.translation.vector).norm() <= mm
            && a.rotation.angle_to(&b.rotation) <= rad
    }

    #[test]
    fn noise_free_em_is_truth_with_the_field() {
        let scene = Scene::new(&quiet(short()), 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for t in [0.0, 0.7, 1.3, 2.9] {
            let s = scene
                .sample_em_in(Phase::Calibration, 0, t, &mut rng)
                .unwrap();
            let (e, r) = scene
                .field()
                .eval(&Point3::from(s.truth.translation.vector));
            assert!(e.norm() > 0.1, "the field should be felt: {e}");
            let expected = Pose::from_parts(
                Translation3::from(s.truth.translation.vector + e),
                s.truth.rotation * UnitQuaternion::from_scaled_axis(r),
            );
            assert!(close(&s.measured, &expected, 1e-9, 1e-12));
            // The error representation of method.md [23-24] gives the field back.
            let r_err = s.truth.rotation.inverse() * s.measured.rotation;
            assert!((r_err.scaled_axis() - r).norm() < 1e-12);
        }
    }

    #[test]
    fn noise_free_reference_is_f_a_truth_f_b_inverse() {
        for base in [false, true] {
            let mut sc = quiet(short());
            sc.reference.base_body = base;
            let scene = Scene::new(&sc, 5).unwrap();
            let f_b = scene.sensors()[0].f_b;
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            for t in [0.0, 1.1, 3.5] {
                let em = scene
                    .sample_em_in(Phase::Calibration, 0, t, &mut rng)
                    .unwrap();
                let tool = scene
                    .sample_reference_in(Phase::Calibration, 0, t, &mut rng)
                    .unwrap();
                let f_ot = if base {
                    let b = scene
                        .sample_reference_in(Phase::Calibration, 1, t, &mut rng)
                        .unwrap();
                    assert_eq!(scene.bodies()[1].role, BodyRole::Base);
                    b.measured.inverse() * tool.measured
                } else {
                    tool.measured
                };
                // [1]: F_A · F_m* = F_OT · F_B.
                let expected = scene.f_a() * em.truth * f_b.inverse();
                assert!(close(&f_ot, &expected, 1e-9, 1e-12), "base {base} t {t}");
            }
        }
    }

    #[test]
    fn noise_has_the_configured_size() {
        let scene = Scene::new(&short(), 8).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let quiet_scene = Scene::new(&quiet(short()), 8).unwrap();
        let (mut sp, mut sr, mut rp, n) = (0.0, 0.0, 0.0, 4000);
        for i in 0..n {
            let t = f64::from(i) * 0.001;
            let a = scene
                .sample_em_in(Phase::Calibration, 0, t, &mut rng)
                .unwrap();
            let b = quiet_scene
                .sample_em_in(Phase::Calibration, 0, t, &mut rng)
                .unwrap();
            sp += (a.measured.translation.vector - b.measured.translation.vector).norm_squared();
            sr += (b.measured.rotation.inverse() * a.measured.rotation)
                .scaled_axis()
                .norm_squared();
            let c = scene
                .sample_reference_in(Phase::Calibration, 0, t, &mut rng)
                .unwrap();
            rp += (c.measured.translation.vector - c.truth.translation.vector).norm_squared();
        }
        let per_axis = |s: f64| (s / (3.0 * f64::from(n))).sqrt();
        assert!((per_axis(sp) - 0.06).abs() < 0.003, "{}", per_axis(sp));
        assert!(
            (per_axis(sr).to_degrees() - 0.02).abs() < 0.001,
            "{}",
            per_axis(sr).to_degrees()
        );
        assert!((per_axis(rp) - 0.03).abs() < 0.0015, "{}", per_axis(rp));
    }

    #[test]
    fn logged_times_carry_the_latency_and_jitter() {
        let scene = Scene::new(&short(), 11).unwrap();
        let sc = scene.scenario();
        let session = scene.simulate_session(Phase::Calibration);
        let start = session.start_ns;
        let (mut sum, mut n) = (0.0, 0.0);
        for f in &session.em {
            let delay_ms = (f.log_time_ns - start) as f64 * 1e-6 - f.t_phys_s * 1e3;
            let off = delay_ms - sc.latency_ms;
            assert!(
                off.abs() <= 3.0 * sc.em.jitter_ms + 1e-6,
                "EM offset {off} ms"
            );
            sum += off;
            n += 1.0;
            let truth = scene
                .sensor_truth(Phase::Calibration, 0, f.t_phys_s)
                .unwrap();
            assert_eq!(truth, f.truth);
        }
        assert!((sum / n).abs() < 0.15, "mean EM jitter {} ms", sum / n);
        let jitter_sd = {
            let v: f64 = session
                .em
                .iter()
                .map(|f| {
                    let d =
                        (f.log_time_ns - start) as f64 * 1e-6 - f.t_phys_s * 1e3 - sc.latency_ms;
                    d * d
                })
                .sum::<f64>()
                / n;
            v.sqrt()
        };
        assert!(
            (jitter_sd - sc.em.jitter_ms).abs() < 0.15,
            "jitter sd {jitter_sd}"
        );
        for f in &session.reference {
            let off = (f.log_time_ns - start) as f64 * 1e-6 - f.t_phys_s * 1e3;
            assert!(
                off.abs() <= 3.0 * sc.reference.jitter_ms + 1e-6,
                "ref offset {off}"
            );
        }
        // Rates, with the clocks' rate errors, and increasing log times.
        let period = |ts: Vec<f64>| (ts[ts.len() - 1] - ts[0]) / (ts.len() - 1) as f64;
        let em_p = period(session.em.iter().map(|f| f.t_phys_s).collect());
        assert!((em_p - 1.0 / (40.0 * (1.0 + 30e-6))).abs() < 1e-12);
        let ref_p = period(session.reference.iter().map(|f| f.t_phys_s).collect());
        assert!((ref_p - 1.0 / (60.0 * (1.0 - 20e-6))).abs() < 1e-12);
        assert!(
            session
                .em
                .windows(2)
                .all(|w| w[0].log_time_ns < w[1].log_time_ns)
        );
        assert!(
            session
                .em
                .windows(2)
                .all(|w| w[1].frame == w[0].frame.wrapping_add(1))
        );
        assert!((session.em.len() as f64 - 4.0 * 40.0).abs() <= 1.0);
        assert!((session.reference.len() as f64 - 4.0 * 60.0).abs() <= 1.0);
    }

    #[test]
    fn reference_at_t_minus_latency_matches_the_em_truth() {
        // The contract's latency convention, through the logs only: the reference frame logged
        // nearest to t − latency shows the body where the EM frame logged at t saw it.
        let mut sc = quiet(short());
        sc.em.jitter_ms = 0.0;
        sc.reference.jitter_ms = 0.0;
        sc.reference.latency_ms = 7.0;
        sc.reference.rate_hz = 1000.0;
        let scene = Scene::new(&sc, 2).unwrap();
        let s = scene.simulate_session(Phase::Calibration);
        let f_b = scene.sensors()[0].f_b;
        let lat_ns = (sc.latency_ms * 1e6) as i64;
        let mut checked = 0;
        for f in s.em.iter().step_by(7) {
            let target = f.log_time_ns - lat_ns;
            let i = s.reference.partition_point(|r| r.log_time_ns < target);
            let nearest = [i.wrapping_sub(1), i]
                .iter()
                .filter_map(|&j| s.reference.get(j))
                .min_by_key(|r| (r.log_time_ns - target).abs());
            let Some(r) = nearest else { continue };
            if (r.log_time_ns - target).abs() > 600_000 {
                continue;
            }
            let expected = scene.f_a() * f.truth * f_b.inverse();
            // Within 0.6 ms of motion (< 100 mm/s, < 1 rad/s).
            assert!(
                close(&r.measured, &expected, 0.1, 1e-3),
                "at {}",
                f.t_phys_s
            );
            checked += 1;
        }
        assert!(checked > 20, "{checked} frames checked");
    }

    #[test]
    fn deterministic_by_seed() {
        let sc = short();
        let a = Scene::new(&sc, 21)
            .unwrap()
            .simulate_session(Phase::Registration);
        let b = simulate_session(&sc, Phase::Registration, 21).unwrap();
        let c = simulate_session(&sc, Phase::Registration, 22).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.em[0].measured, c.em[0].measured);
        assert_ne!(a.start_ns, c.start_ns);
        assert_eq!(
            serde_json::to_string(&Scene::new(&sc, 21).unwrap().truth()).unwrap(),
            serde_json::to_string(&Scene::new(&sc, 21).unwrap().truth()).unwrap()
        );
    }

    #[test]
    fn tools_handles_and_five_dof() {
        let mut sc = quiet(short());
        sc.tools = vec![
            ToolConfig::default(),
            ToolConfig {
                kind: ToolKind::Dual5Dof,
                ..ToolConfig::default()
            },
            ToolConfig {
                kind: ToolKind::FiveDof,
                handle: Some("1F".into()),
                ..ToolConfig::default()
            },
        ];
        let scene = Scene::new(&sc, 4).unwrap();
        let handles: Vec<u8> = scene.sensors().iter().map(|s| s.handle).collect();
        assert_eq!(handles, vec![0x0A, 0x0B, 0x0C, 0x1F]);
        let kinds: Vec<SensorKind> = scene.sensors().iter().map(|s| s.kind).collect();
        assert_eq!(
            kinds,
            vec![
                SensorKind::SixDof,
                SensorKind::FiveDof,
                SensorKind::FiveDof,
                SensorKind::FiveDof
            ]
        );
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for i in 0..4 {
            let s = scene
                .sample_em_in(Phase::Validation, i, 1.0, &mut rng)
                .unwrap();
            let (_, r) = scene
                .field()
                .eval(&Point3::from(s.truth.translation.vector));
            let err = UnitQuaternion::from_scaled_axis(r);
            let axis = match scene.sensors()[i].kind {
                SensorKind::SixDof => s.truth.rotation * err * Vector3::z(),
                SensorKind::FiveDof => err * s.truth.rotation * Vector3::z(),
            };
            assert!((s.measured.rotation * Vector3::z() - axis).norm() < 1e-9);
            if scene.sensors()[i].kind == SensorKind::FiveDof {
                // The roll is the drift, about the measured axis: swing from z, then Rz(roll).
                let roll =
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), five_dof_roll(i, 1.0));
                let swing = s.measured.rotation * roll.inverse();
                assert!(swing.scaled_axis().z.abs() < 1e-9);
            }
        }
        // All sensors sit on one rigid body: their relative pose never changes.
        let rel = |t: f64| {
            let a = scene.sensor_truth(Phase::Calibration, 0, t).unwrap();
            let b = scene.sensor_truth(Phase::Calibration, 2, t).unwrap();
            a.inverse() * b
        };
        assert!(close(&rel(0.3), &rel(3.3), 1e-9, 1e-12));
        let session = scene.simulate_session(Phase::Validation);
        assert_eq!(session.em.len() % 4, 0);
    }

    #[test]
    fn episodes_and_volume_flags() {
        let mut sc = short();
        sc.tools[0].episodes = vec![
            EpisodeConfig {
                kind: EpisodeKind::Missing,
                start_s: 1.0,
                duration_s: 0.5,
                phase: Some(Phase::Calibration),
            },
            EpisodeConfig {
                kind: EpisodeKind::PartiallyOutOfVolume,
                start_s: 2.0,
                duration_s: 0.25,
                phase: None,
            },
        ];
        let scene = Scene::new(&sc, 6).unwrap();
        let s = scene.simulate_session(Phase::Calibration);
        for f in &s.em {
            let missing = (1.0..1.5).contains(&f.t_phys_s);
            assert_eq!(f.flags.missing, missing, "at {}", f.t_phys_s);
            assert_eq!(
                f.flags.partially_out_of_volume,
                (2.0..2.25).contains(&f.t_phys_s)
            );
            assert!(!f.flags.out_of_volume);
        }
        let v = scene.simulate_session(Phase::Validation);
        assert!(v.em.iter().all(|f| !f.flags.missing));
        assert!(v.em.iter().any(|f| f.flags.partially_out_of_volume));
        // Geometry: a trajectory that leaves the tracker's volume is flagged there.
        let mut sc = short();
        sc.validation = TrajectoryConfig {
            centre_mm: Some([0.0, 0.0, -520.0]),
            ..TrajectoryConfig::default()
        };
        let scene = Scene::new(&sc, 6).unwrap();
        let v = scene.simulate_session(Phase::Validation);
        for f in &v.em {
            let z = f.truth.translation.z;
            assert_eq!(f.flags.out_of_volume, z < -550.0, "z {z}");
            assert_eq!(
                f.flags.partially_out_of_volume,
                (-550.0..-540.0).contains(&z),
                "z {z}"
            );
        }
        assert!(v.em.iter().any(|f| f.flags.out_of_volume));
        // Random missing episodes at the configured rate.
        let mut sc = short();
        sc.calibration.duration_s = Some(600.0);
        sc.tools[0].missing_per_min = 6.0;
        sc.tools[0].episode_mean_s = 0.5;
        let scene = Scene::new(&sc, 6).unwrap();
        let eps = &scene.episodes[0][1];
        assert!((40..=85).contains(&eps.len()), "{} episodes", eps.len());
    }

    #[test]
    fn live_schedule_follows_the_phases() {
        let scene = Scene::new(&short(), 9).unwrap();
        let reg = scene.trajectory(Phase::Registration).duration_s();
        assert_eq!(scene.phase_at(0.5), (Phase::Registration, 0.5));
        let (p, t) = scene.phase_at(reg + 1.0);
        assert_eq!(p, Phase::Calibration);
        assert!((t - 1.0).abs() < 1e-9);
        let total = reg + 4.0 + 3.0;
        let (p, t) = scene.phase_at(total + 0.25);
        assert_eq!(p, Phase::Registration);
        assert!((t - 0.25).abs() < 1e-9);
        let mut a = ChaCha8Rng::seed_from_u64(3);
        let mut b = ChaCha8Rng::seed_from_u64(3);
        let live = scene.sample_em(0, reg + 1.0, &mut a).unwrap();
        let direct = scene
            .sample_em_in(Phase::Calibration, 0, 1.0, &mut b)
            .unwrap();
        assert!(close(&live.measured, &direct.measured, 1e-9, 1e-12));
        assert!(matches!(
            scene.sample_em(5, 0.0, &mut a),
            Err(Error::NoSuchIndex {
                index: 5,
                count: 1,
                ..
            })
        ));
        assert!(scene.sample_reference(1, 0.0, &mut a).is_err());
    }

    #[test]
    fn given_transforms_are_used_and_truth_round_trips() {
        let mut sc = short();
        let f_a = PoseJson {
            q: [0.5, 0.5, -0.5, 0.5],
            t: [100.0, -200.0, 1300.0],
        };
        sc.rig.f_a = Some(f_a);
        let scene = Scene::new(&sc, 1).unwrap();
        let truth = scene.truth();
        assert_eq!(truth.f_a, f_a);
        assert_eq!(truth.sensors[0].handle, "0A");
        assert_eq!(truth.reference.handle, "01");
        let json = serde_json::to_string_pretty(&truth).unwrap();
        let back: Truth = serde_json::from_str(&json).unwrap();
        let (a, b) = (back.f_b.to_pose().unwrap(), truth.f_b.to_pose().unwrap());
        assert!(close(&a, &b, 1e-9, 1e-12));
        assert_eq!(back.scenario, truth.scenario);
        // F_B of a random rig has the configured length.
        let fb = truth.f_b.to_pose().unwrap();
        assert!((fb.translation.vector.norm() - 80.0).abs() < 1e-9);
    }

    #[test]
    fn example_scenarios_parse() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../calib/scenarios");
        let mut names = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let text = std::fs::read_to_string(&path).unwrap();
                let sc = Scenario::from_toml_str(&text)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                Scene::new(&sc, sc.seed).unwrap();
                names.push(path.file_name().unwrap().to_string_lossy().into_owned());
            }
        }
        names.sort();
        for expected in [
            "bump.toml",
            "default.toml",
            "dynamic.toml",
            "ripple.toml",
            "orientation.toml",
            "5dof.toml",
            "multi-sensor.toml",
        ] {
            assert!(
                names.iter().any(|n| n == expected),
                "{expected} missing: {names:?}"
            );
        }
        // default.toml is the default scenario, written out.
        let text = std::fs::read_to_string(dir.join("default.toml")).unwrap();
        let mut written = Scenario::from_toml_str(&text).unwrap();
        let default = Scenario::default();
        for phase in Phase::ALL {
            assert_eq!(
                written.trajectory(phase),
                default.trajectory(phase),
                "{phase:?}"
            );
        }
        written.registration = TrajectoryConfig::default();
        written.calibration = TrajectoryConfig::default();
        written.validation = TrajectoryConfig::default();
        assert_eq!(written, default);
    }

    #[test]
    fn axis_term_at_zero_changes_nothing() {
        // An explicit zero strength is the default scenario, byte for byte.
        let text = "[field.axis]\nposition_mm = 0.0\norientation_deg = 0.0\n";
        let explicit = Scenario::from_toml_str(text).unwrap();
        let mut a = short();
        let mut b = short();
        b.field = explicit.field;
        a.calibration.duration_s = Some(2.0);
        b.calibration.duration_s = Some(2.0);
        let (sa, sb) = (Scene::new(&a, 1).unwrap(), Scene::new(&b, 1).unwrap());
        let ja = serde_json::to_string(&sa.truth()).unwrap();
        assert_eq!(ja, serde_json::to_string(&sb.truth()).unwrap());
        assert!(!ja.contains("axis"));
        assert_eq!(
            sa.simulate_session(Phase::Calibration),
            sb.simulate_session(Phase::Calibration)
        );
    }

    #[test]
    fn em_samples_feel_the_axis_term() {
        let mut sc = quiet(short());
        sc.field.axis.position_mm = 0.9;
        sc.field.axis.orientation_deg = 0.3;
        sc.tools = vec![ToolConfig::default(), ToolConfig::default()];
        let scene = Scene::new(&sc, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for sensor in 0..2 {
            let s = scene
                .sample_em_in(Phase::Calibration, sensor, 1.7, &mut rng)
                .unwrap();
            let p = Point3::from(s.truth.translation.vector);
            let a = s.truth.rotation * Vector3::z();
            let (e, r) = scene.field().eval_with_axis(&p, &a);
            assert!(scene.field().axis_part(&p, &a).0.norm() > 0.05);
            let expected = Pose::from_parts(
                Translation3::from(s.truth.translation.vector + e),
                s.truth.rotation * UnitQuaternion::from_scaled_axis(r),
            );
            assert!(
                close(&s.measured, &expected, 1e-9, 1e-12),
                "sensor {sensor}"
            );
        }
    }

    #[test]
    fn five_dof_roll_is_not_the_true_roll_but_the_axis_is_exact() {
        let mut sc = quiet(short());
        sc.field.family = "none".into();
        sc.tools = vec![
            ToolConfig {
                kind: ToolKind::FiveDof,
                ..ToolConfig::default()
            },
            ToolConfig {
                kind: ToolKind::Dual5Dof,
                ..ToolConfig::default()
            },
        ];
        let scene = Scene::new(&sc, 12).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (mut far, mut n) = (0, 0);
        for sensor in 0..3 {
            for k in 0..40 {
                let t = 0.1 * f64::from(k);
                let s = scene
                    .sample_em_in(Phase::Calibration, sensor, t, &mut rng)
                    .unwrap();
                let z = Vector3::z();
                let axis_err = (s.measured.rotation * z - s.truth.rotation * z).norm();
                assert!(
                    axis_err < 1e-9,
                    "sensor {sensor} t {t}: axis off {axis_err}"
                );
                // Same axis, so truth⁻¹ · measured is a pure twist about z: the roll difference.
                let twist = (s.truth.rotation.inverse() * s.measured.rotation).angle();
                if twist > 2f64.to_radians() {
                    far += 1;
                }
                n += 1;
                // Deterministic: the same time gives the same report.
                let again = scene
                    .sample_em_in(Phase::Calibration, sensor, t, &mut rng)
                    .unwrap();
                assert_eq!(again.measured.rotation, s.measured.rotation);
            }
        }
        assert!(far > n * 9 / 10, "{far} of {n} reports carry another roll");
    }

    /// A coil cannot sense its roll: two sensors at the same position with the same axis but a
    /// different roll (the second's `F_B` is the first's turned about its `ẑ`) measure the same
    /// axis in an orientation-dependent field when they are 5DOF, and different ones when 6DOF.
    #[test]
    fn five_dof_measured_axis_does_not_depend_on_the_true_roll() {
        let mut sc = quiet(short());
        sc.field.axis.position_mm = 0.9;
        sc.field.axis.orientation_deg = 0.3;
        let f_b = Pose::from_parts(
            Translation3::new(30.0, -10.0, 40.0),
            UnitQuaternion::from_euler_angles(0.4, -0.2, 0.9),
        );
        let mut largest_six: f64 = 0.0;
        for kind in [ToolKind::FiveDof, ToolKind::SixDof] {
            sc.tools = [0.0, 1.3, 2.9]
                .map(|roll| ToolConfig {
                    kind,
                    f_b: Some(PoseJson::from(
                        &(f_b * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll)),
                    )),
                    ..ToolConfig::default()
                })
                .to_vec();
            let scene = Scene::new(&sc, 8).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            for k in 0..30 {
                let t = 0.13 * f64::from(k);
                let s: Vec<Sample> = (0..3)
                    .map(|i| scene.sample_em_in(Phase::Calibration, i, t, &mut rng))
                    .collect::<Result<_>>()
                    .unwrap();
                let z = Vector3::z();
                for other in &s[1..] {
                    // Same true position and axis, another true roll.
                    assert!(close(&s[0].truth, &other.truth, 1e-9, f64::INFINITY));
                    let axis = (s[0].truth.rotation * z).angle(&(other.truth.rotation * z));
                    assert!(axis < 1e-9);
                    assert!(s[0].truth.rotation.angle_to(&other.truth.rotation) > 1.0);
                    let p = (s[0].measured.translation.vector - other.measured.translation.vector)
                        .norm();
                    let a = (s[0].measured.rotation * z).angle(&(other.measured.rotation * z));
                    match kind {
                        ToolKind::FiveDof => {
                            assert!(p < 1e-9 && a < 1e-12, "t {t}: {p} mm, {a} rad")
                        }
                        _ => largest_six = largest_six.max(a),
                    }
                }
            }
        }
        // The 6DOF sensors' errors are in their own frames, so their roll moves their axis.
        assert!(largest_six > 1e-3, "6DOF axes differ by {largest_six} rad");
    }
}
