//! Scenario events that change the field during a run (`docs/scenario.md`, `[[events]]`).
//!
//! A distortion event is a metal object arriving at `centre` at `start_s`: from then on (after an
//! optional linear ramp, until an optional end) the EM sensors' measurements carry an extra error
//!
//! ```text
//! v = (p − centre) / radius,   g(v) = v · exp((1 − |v|²) / 2)     (|g| ≤ 1, largest at |v| = 1)
//! e_event(p) = strength · g(v)   (mm),   r_event(p) = rotation_deg · g(v)   (degrees, as a rotation vector)
//! ```
//!
//! a radial push whose magnitude is `strength` at one `radius` from the centre and fades to
//! nothing at the centre and far away. It adds to the static field of the scenario.
//!
//! Time: in `simulate-log` sessions `start_s` counts from the start of each session (of `phase`
//! only, when given); in `emcal sim` (live) it counts from the device's start and `phase` is not
//! consulted (the event happens once and stays, or ends after `duration_s`).

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::scenario::Phase;

/// What an event does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// A metal object arrives: the field changes near `centre`.
    Distortion,
}

fn default_radius() -> f64 {
    60.0
}

/// One `[[events]]` entry.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventConfig {
    /// What happens.
    pub kind: EventKind,
    /// When it starts (s; see the module docs for the clock).
    pub start_s: f64,
    /// Largest extra position error (mm), one `radius_mm` from the centre.
    pub strength: f64,
    /// Where the object is (mm, field-generator coordinates).
    pub centre: [f64; 3],
    /// Its reach (mm; default 60).
    #[serde(default = "default_radius")]
    pub radius_mm: f64,
    /// Largest extra orientation error (degrees; default 0).
    #[serde(default)]
    pub rotation_deg: f64,
    /// Time to arrive (s; the error grows linearly over it; default 0, at once).
    #[serde(default)]
    pub ramp_s: f64,
    /// How long it stays (s; default: to the end).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// The `simulate-log` session it happens in (default every session; live ignores it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase: Option<Phase>,
}

/// Which clock an event is asked about.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EventClock {
    /// `t_s` seconds into a session of `simulate-log`.
    Session {
        /// The session.
        phase: Phase,
        /// Seconds since its start.
        t_s: f64,
    },
    /// `t_s` seconds since the live device started.
    Live {
        /// Seconds since the start.
        t_s: f64,
    },
}

impl EventConfig {
    /// How much of the event is present (0 before, 1 once arrived, 0 after it ended).
    pub fn level(&self, clock: EventClock) -> f64 {
        let t = match clock {
            EventClock::Session { phase, t_s } => {
                if self.phase.is_some_and(|p| p != phase) {
                    return 0.0;
                }
                t_s
            }
            EventClock::Live { t_s } => t_s,
        };
        let since = t - self.start_s;
        if !since.is_finite() || since < 0.0 || self.duration_s.is_some_and(|d| since >= d) {
            return 0.0;
        }
        if self.ramp_s > 0.0 {
            (since / self.ramp_s).min(1.0)
        } else {
            1.0
        }
    }

    /// The full event's extra error at the true position `p`: position (mm), rotation vector
    /// (radians).
    pub fn error_at(&self, p: &Point3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let v = (p - Point3::from(self.centre)) / self.radius_mm;
        let g = v * (0.5 * (1.0 - v.norm_squared())).exp();
        (g * self.strength, g * self.rotation_deg.to_radians())
    }
}

/// The sum of every event's extra error at `p` on `clock`.
pub fn events_error(
    events: &[EventConfig],
    clock: EventClock,
    p: &Point3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let mut e = Vector3::zeros();
    let mut r = Vector3::zeros();
    for ev in events {
        let level = ev.level(clock);
        if level > 0.0 {
            let (de, dr) = ev.error_at(p);
            e += de * level;
            r += dr * level;
        }
    }
    (e, r)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event() -> EventConfig {
        EventConfig {
            kind: EventKind::Distortion,
            start_s: 2.0,
            strength: 1.5,
            centre: [0.0, 0.0, -250.0],
            radius_mm: 50.0,
            rotation_deg: 0.4,
            ramp_s: 1.0,
            duration_s: Some(5.0),
            phase: Some(Phase::Validation),
        }
    }

    #[test]
    fn strength_is_reached_one_radius_away_and_fades() {
        let ev = event();
        let (e, r) = ev.error_at(&Point3::new(50.0, 0.0, -250.0));
        assert!((e.norm() - 1.5).abs() < 1e-12 && e.x > 0.0, "{e}");
        assert!((r.norm() - 0.4f64.to_radians()).abs() < 1e-12);
        assert!(ev.error_at(&Point3::new(0.0, 0.0, -250.0)).0.norm() < 1e-12);
        assert!(ev.error_at(&Point3::new(400.0, 0.0, -250.0)).0.norm() < 1e-6);
    }

    #[test]
    fn the_clock_ramps_ends_and_follows_the_phase() {
        let ev = event();
        let at = |t_s| {
            ev.level(EventClock::Session {
                phase: Phase::Validation,
                t_s,
            })
        };
        assert_eq!(at(1.9), 0.0);
        assert!((at(2.5) - 0.5).abs() < 1e-12);
        assert_eq!(at(4.0), 1.0);
        assert_eq!(at(7.0), 0.0);
        let other = EventClock::Session {
            phase: Phase::Calibration,
            t_s: 4.0,
        };
        assert_eq!(ev.level(other), 0.0);
        assert_eq!(ev.level(EventClock::Live { t_s: 4.0 }), 1.0);
        let p = Point3::new(0.0, 50.0, -250.0);
        let (e, _) = events_error(&[ev, ev], EventClock::Live { t_s: 4.0 }, &p);
        assert!((e.norm() - 3.0).abs() < 1e-12);
    }

    #[test]
    fn the_scene_feels_an_event_on_both_clocks() {
        use crate::scenario::{NoiseConfig, Scenario};
        use crate::{Sample, Scene};
        use rand::SeedableRng;
        let text = "[field]\nfamily = \"none\"\n[[events]]\nkind = \"distortion\"\n\
                    start_s = 1.0\nstrength = 2.0\ncentre = [0.0, 0.0, 750.0]\n\
                    radius_mm = 1000.0\nphase = \"validation\"\n";
        let mut s = Scenario::from_toml_str(text).unwrap();
        s.noise = NoiseConfig {
            em_position_mm: 0.0,
            em_orientation_deg: 0.0,
            reference_position_mm: 0.0,
            reference_orientation_deg: 0.0,
        };
        let scene = Scene::new(&s, 3).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let off = |sample: Sample| {
            (sample.measured.translation.vector - sample.truth.translation.vector).norm()
        };
        let mut session = |phase, t| off(scene.sample_em_in(phase, 0, t, &mut rng).unwrap());
        assert!(session(Phase::Validation, 0.5) < 1e-9);
        assert!((session(Phase::Validation, 1.5) - 2.0).abs() < 0.05);
        assert!(session(Phase::Calibration, 1.5) < 1e-9);
        // Live: from the device's start, whatever phase plays.
        let mut live = |t| off(scene.sample_em(0, t, &mut rng).unwrap());
        assert!(live(0.5) < 1e-9);
        assert!((live(1.5) - 2.0).abs() < 0.05);
    }
}
