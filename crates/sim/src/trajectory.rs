//! Trajectories: the true pose of the primary EM sensor in field-generator coordinates as a
//! deterministic function of time since the session's start.
//!
//! - `static`: random registration poses in the cube, each held, with minimum-jerk moves between
//!   them; orientations within ±`rotation_deg` about every axis.
//! - `grid`: a serpentine robot grid (`grid_points`³), move, settle, hold; small random rotations.
//! - `sweep`: a smooth random hand-held path: per axis a rounded triangle wave plus two small
//!   sines with incommensurate frequencies (0.05-0.2 Hz), covering the cube about evenly and
//!   staying inside it, with rotations made of three sines per axis (0.02-0.15 Hz).
//! - `periodic`: a fast sine (`frequency_hz`, `amplitude_mm`, also in rotation) along a random
//!   direction on top of a slow sweep (0.05-0.08 Hz), for latency estimation.

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Pose;
use crate::scenario::{ResolvedTrajectory, TrajectoryKind};

/// A pose held for `hold_s`, then approached from the previous pose over `move_s` before it.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Key {
    /// When the move to this pose starts (s).
    move_start: f64,
    /// When the pose is reached and the hold starts (s).
    hold_start: f64,
    pose: Pose,
}

/// Sum of periodic terms per coordinate: `Σ a w(2π f t + φ)`, where `w` is `sin`, or for the first
/// term of an even-coverage path a rounded triangle wave `asin(0.97 sin x) / asin(0.97)`, which
/// spends about equal time at every position between its extremes (a plain sum of sines lingers
/// near the centre and leaves the cube's outer shell empty).
#[derive(Clone, Debug, PartialEq)]
struct Sines {
    /// Per coordinate: (amplitude, frequency Hz, phase rad).
    terms: [Vec<(f64, f64, f64)>; 3],
    /// Whether the first term of each coordinate is the rounded triangle wave.
    even: bool,
}

const ROUNDING: f64 = 0.97;

impl Sines {
    fn random(rng: &mut ChaCha8Rng, amplitude: f64, f_min: f64, f_max: f64, even: bool) -> Sines {
        let shares: &[f64] = if even {
            &[0.9, 0.06, 0.04]
        } else {
            &[0.5, 0.3, 0.2]
        };
        let terms = [0, 1, 2].map(|_| {
            shares
                .iter()
                .map(|s| {
                    (
                        s * amplitude,
                        rng.random_range(f_min..f_max),
                        rng.random_range(0.0..std::f64::consts::TAU),
                    )
                })
                .collect()
        });
        Sines { terms, even }
    }

    fn at(&self, t: f64) -> Vector3<f64> {
        let v = |terms: &Vec<(f64, f64, f64)>| {
            terms
                .iter()
                .enumerate()
                .map(|(i, (a, f, p))| {
                    let x = std::f64::consts::TAU * f * t + p;
                    if self.even && i == 0 {
                        a * (ROUNDING * x.sin()).asin() / ROUNDING.asin()
                    } else {
                        a * x.sin()
                    }
                })
                .sum::<f64>()
        };
        Vector3::new(v(&self.terms[0]), v(&self.terms[1]), v(&self.terms[2]))
    }
}

#[derive(Clone, Debug, PartialEq)]
enum Path {
    Keys(Vec<Key>),
    Continuous {
        centre: Point3<f64>,
        position: Box<Sines>,
        rotation: Box<Sines>,
        /// Fast periodic part: direction × amplitude, rotation axis × amplitude, frequency.
        fast: Option<(Vector3<f64>, Vector3<f64>, f64)>,
    },
}

/// A trajectory of one session (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    kind: TrajectoryKind,
    duration_s: f64,
    base: UnitQuaternion<f64>,
    path: Path,
}

fn minimum_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

fn random_rotation(rng: &mut ChaCha8Rng, amplitude: f64) -> UnitQuaternion<f64> {
    let v = Vector3::new(
        rng.random_range(-1.0..=1.0),
        rng.random_range(-1.0..=1.0),
        rng.random_range(-1.0..=1.0),
    ) * amplitude;
    UnitQuaternion::from_euler_angles(v.x, v.y, v.z)
}

impl Trajectory {
    /// Builds a trajectory from its resolved settings and a seed. `base` is the sensor's nominal
    /// orientation, about which the rotations happen.
    pub fn new(config: &ResolvedTrajectory, base: UnitQuaternion<f64>, seed: u64) -> Trajectory {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let centre = Point3::from(config.centre_mm);
        let half = 0.5 * config.extent_mm;
        let keys_from = |poses: Vec<Pose>, hold: f64, mv: f64| {
            let mut keys = Vec::with_capacity(poses.len());
            let mut t = 0.0;
            for (i, pose) in poses.into_iter().enumerate() {
                let move_start = t;
                if i > 0 {
                    t += mv;
                }
                keys.push(Key {
                    move_start,
                    hold_start: t,
                    pose,
                });
                t += hold;
            }
            (keys, t)
        };
        let (path, duration_s) = match config.kind {
            TrajectoryKind::Static => {
                let poses = (0..config.poses)
                    .map(|_| {
                        let v = Vector3::new(
                            rng.random_range(-half..=half),
                            rng.random_range(-half..=half),
                            rng.random_range(-half..=half),
                        );
                        let r = random_rotation(&mut rng, config.rotation_rad);
                        Pose::from_parts(Translation3::from(centre.coords + v), r)
                    })
                    .collect();
                let (keys, d) = keys_from(poses, config.hold_s, config.move_s);
                (Path::Keys(keys), d)
            }
            TrajectoryKind::Grid => {
                let n = config.grid_points.max(2);
                let step = 2.0 * half / f64::from(n - 1);
                let mut poses = Vec::new();
                for i in 0..n {
                    for j0 in 0..n {
                        let j = if i.is_multiple_of(2) { j0 } else { n - 1 - j0 };
                        for k0 in 0..n {
                            let k = if (i * n + j0).is_multiple_of(2) {
                                k0
                            } else {
                                n - 1 - k0
                            };
                            let v = Vector3::new(
                                f64::from(i) * step - half,
                                f64::from(j) * step - half,
                                f64::from(k) * step - half,
                            );
                            let r = random_rotation(&mut rng, config.rotation_rad);
                            poses.push(Pose::from_parts(Translation3::from(centre.coords + v), r));
                        }
                    }
                }
                let (keys, d) = keys_from(poses, config.hold_s, config.move_s);
                (Path::Keys(keys), d)
            }
            TrajectoryKind::Sweep | TrajectoryKind::Periodic => {
                let fast = (config.kind == TrajectoryKind::Periodic).then(|| {
                    let d = Vector3::new(
                        rng.random_range(-1.0..=1.0),
                        rng.random_range(-1.0..=1.0),
                        rng.random_range(-1.0..=1.0),
                    );
                    let d = if d.norm() > 1e-6 {
                        d.normalize()
                    } else {
                        Vector3::x()
                    };
                    let a = Vector3::new(
                        rng.random_range(-1.0..=1.0),
                        rng.random_range(-1.0..=1.0),
                        rng.random_range(-1.0..=1.0),
                    );
                    let a = if a.norm() > 1e-6 {
                        a.normalize()
                    } else {
                        Vector3::z()
                    };
                    (
                        d * config.amplitude_mm,
                        a * config.rotation_rad,
                        config.frequency_hz,
                    )
                });
                // The slow part leaves room for the fast part inside the cube.
                let slow = match &fast {
                    Some((d, _, _)) => (half - d.norm()).max(0.2 * half),
                    None => half,
                };
                // The periodic trajectory's slow part wanders slowly, so its fast part dominates.
                let f_max = if fast.is_some() { 0.08 } else { 0.2 };
                let position = Sines::random(&mut rng, 0.95 * slow, 0.05, f_max, true);
                let rotation = Sines::random(&mut rng, config.rotation_rad, 0.02, 0.15, false);
                (
                    Path::Continuous {
                        centre,
                        position: Box::new(position),
                        rotation: Box::new(rotation),
                        fast,
                    },
                    config.duration_s,
                )
            }
        };
        Trajectory {
            kind: config.kind,
            duration_s,
            base,
            path,
        }
    }

    /// The kind of trajectory.
    pub fn kind(&self) -> TrajectoryKind {
        self.kind
    }

    /// Its duration (s). Outside `[0, duration]` the pose holds at the nearest end.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// The true primary-sensor pose in field-generator coordinates at `t_s` seconds after the start.
    pub fn pose_at(&self, t_s: f64) -> Pose {
        let t = if t_s.is_finite() {
            t_s.clamp(0.0, self.duration_s)
        } else {
            0.0
        };
        let local = match &self.path {
            Path::Keys(keys) => {
                // The last key whose move has started.
                let i = keys
                    .partition_point(|k| k.move_start <= t)
                    .saturating_sub(1);
                match (keys.get(i), i.checked_sub(1).and_then(|j| keys.get(j))) {
                    (Some(k), Some(prev)) if t < k.hold_start => {
                        let s = minimum_jerk((t - k.move_start) / (k.hold_start - k.move_start));
                        let p = prev
                            .pose
                            .translation
                            .vector
                            .lerp(&k.pose.translation.vector, s);
                        let r = prev.pose.rotation.slerp(&k.pose.rotation, s);
                        Pose::from_parts(Translation3::from(p), r)
                    }
                    (Some(k), _) => k.pose,
                    (None, _) => Pose::identity(),
                }
            }
            Path::Continuous {
                centre,
                position,
                rotation,
                fast,
            } => {
                let mut p = centre.coords + position.at(t);
                let mut r = rotation.at(t);
                if let Some((d, a, f)) = fast {
                    let s = (std::f64::consts::TAU * f * t).sin();
                    p += d * s;
                    r += a * s;
                }
                Pose::from_parts(Translation3::from(p), UnitQuaternion::from_scaled_axis(r))
            }
        };
        Pose::from_parts(local.translation, local.rotation * self.base)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::{Phase, Scenario, TrajectoryConfig};

    fn resolved(kind: TrajectoryKind) -> ResolvedTrajectory {
        let s = Scenario {
            calibration: TrajectoryConfig {
                kind: Some(kind),
                ..TrajectoryConfig::default()
            },
            ..Scenario::default()
        };
        s.trajectory(Phase::Calibration)
    }

    #[test]
    fn stays_in_the_cube_and_is_continuous() {
        for kind in [
            TrajectoryKind::Static,
            TrajectoryKind::Grid,
            TrajectoryKind::Sweep,
            TrajectoryKind::Periodic,
        ] {
            let traj = Trajectory::new(&resolved(kind), UnitQuaternion::identity(), 4);
            let dt = 0.005;
            let mut prev = traj.pose_at(0.0);
            let mut t = dt;
            let mut max_rot_step: f64 = 0.0;
            while t <= traj.duration_s() {
                let p = traj.pose_at(t);
                let c = p.translation.vector - Vector3::new(0.0, 0.0, -250.0);
                assert!(
                    c.amax() <= 100.0 + 1e-9,
                    "{kind:?} left the cube at {t}: {c}"
                );
                let step = (p.translation.vector - prev.translation.vector).norm();
                assert!(step < 5.0, "{kind:?} jumped {step} mm at {t}");
                max_rot_step = max_rot_step.max(p.rotation.angle_to(&prev.rotation));
                prev = p;
                t += dt;
            }
            assert!(
                max_rot_step < 0.05,
                "{kind:?} rotation jumped {max_rot_step} rad"
            );
        }
    }

    #[test]
    fn sweeps_cover_the_cube_evenly() {
        // Every axis spends a fair share of time in its outer fifths, not only near the centre.
        for seed in [1, 2, 3] {
            let r = resolved(TrajectoryKind::Sweep);
            let traj = Trajectory::new(&r, UnitQuaternion::identity(), seed);
            let mut outer = [0usize; 3];
            let mut n = 0usize;
            let mut t = 0.0;
            while t < traj.duration_s() {
                let c = traj.pose_at(t).translation.vector - Vector3::new(0.0, 0.0, -250.0);
                for (o, v) in outer.iter_mut().zip(c.iter()) {
                    if v.abs() > 60.0 {
                        *o += 1;
                    }
                }
                n += 1;
                t += 0.025;
            }
            for o in outer {
                let share = o as f64 / n as f64;
                assert!(
                    share > 0.2,
                    "seed {seed}: {share} of the time beyond ±60 mm"
                );
            }
        }
    }

    #[test]
    fn static_poses_hold_and_rotate_widely() {
        let r = resolved(TrajectoryKind::Static);
        let traj = Trajectory::new(&r, UnitQuaternion::identity(), 9);
        assert!((traj.duration_s() - (300.0 * 1.0 + 299.0 * 0.7)).abs() < 1e-9);
        // Held: identical poses within a hold.
        let a = traj.pose_at(10.0 * 1.7 + 0.1);
        let b = traj.pose_at(10.0 * 1.7 + 0.9);
        assert_eq!(a, b);
        // Rotations span about ±40° about every axis.
        let mut max = [0.0f64; 3];
        for i in 0..300 {
            let (x, y, z) = traj
                .pose_at(f64::from(i) * 1.7 + 0.5)
                .rotation
                .euler_angles();
            for (m, v) in max.iter_mut().zip([x, y, z]) {
                *m = m.max(v.abs());
            }
        }
        for m in max {
            assert!(m.to_degrees() > 35.0 && m.to_degrees() < 40.5, "{max:?}");
        }
    }

    #[test]
    fn periodic_has_its_frequency() {
        let r = resolved(TrajectoryKind::Periodic);
        let traj = Trajectory::new(&r, UnitQuaternion::identity(), 2);
        // One period later the fast part is back; half a period later it is across its swing.
        let period = 1.0 / 2.5;
        let (mut full, mut half, mut n) = (0.0, 0.0, 0.0);
        let mut t = 0.0;
        while t < 20.0 {
            let p = traj.pose_at(t).translation.vector;
            full += (traj.pose_at(t + period).translation.vector - p).norm();
            half += (traj.pose_at(t + 0.5 * period).translation.vector - p).norm();
            n += 1.0;
            t += 0.013;
        }
        let (full, half) = (full / n, half / n);
        assert!(
            half > 40.0 && full < 0.3 * half,
            "half {half} mm, full {full} mm"
        );
    }

    #[test]
    fn deterministic_by_seed() {
        let r = resolved(TrajectoryKind::Sweep);
        let a = Trajectory::new(&r, UnitQuaternion::identity(), 1);
        let b = Trajectory::new(&r, UnitQuaternion::identity(), 1);
        let c = Trajectory::new(&r, UnitQuaternion::identity(), 2);
        assert_eq!(a.pose_at(3.3), b.pose_at(3.3));
        assert_ne!(a.pose_at(3.3), c.pose_at(3.3));
    }
}
