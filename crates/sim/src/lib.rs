//! emcal-sim: synthetic ground truth for emcal. A simulated lab with unknown `F_A` (field
//! generator `G` → reference `W`) and `F_B` (EM sensor `S` → marker body `B`), one or more EM
//! sensors on the rigid body, an optional reference base body, a ground-truth distortion field,
//! trajectories, measurement noise, and two unsynchronised device clocks with latency and jitter
//! (`method.md`, `interfaces.md`; the scenario format is `docs/scenario.md`).
//!
//! Two consumers:
//! - offline, [`Scene::simulate_session`] gives every frame of a session with its host log time
//!   and truth, and [`Scene::truth`] the ground truth for `truth.json`;
//! - live (the virtual device), [`Scene::sample_em`] / [`Scene::sample_reference`] sample at any
//!   physical time, the device applying its own clock and latency; [`live`] wires a scene to
//!   emcal-ndi's virtual devices ([`SimSource`]) and records what they sent ([`TruthLog`]).
//!
//! The truth relations (tested): an EM sensor at true pose `(R*, p*)` in `G` is measured as
//! `(R* · exp(r(p*)) · exp(n_r), p* + e(p*) + n_p)` with the field's `e`, `r` and Gaussian noise;
//! the optical tracker reports `F_OT = F_A · T_G_B · ...` so that `F_A · F_m* = F_OT* · F_B` \[1\],
//! or `T_W_base · F_OT` and `T_W_base` with a base body; an EM frame logged at host time `t`
//! was measured at physical time `t − reference.latency − latency − jitter`.
//!
//! ```
//! use emcal_sim::{Phase, Scenario, Scene};
//!
//! let mut scenario = Scenario::from_toml_str("[validation]\nduration_s = 2.0").unwrap();
//! scenario.noise.em_position_mm = 0.0;
//! let scene = Scene::new(&scenario, 7).unwrap();
//! let session = scene.simulate_session(Phase::Validation);
//! assert_eq!(session.em.len(), 80); // 40 Hz for 2 s
//! let truth = scene.truth();
//! assert_eq!(truth.latency_ms, 83.7);
//! ```
#![deny(missing_docs)]

pub mod clock;
mod error;
pub mod events;
pub mod field;
pub mod field_config;
pub mod live;
pub mod scenario;
pub mod scene;
pub mod trajectory;

pub use emcal_math::Pose;
pub use error::{Error, Result};
pub use field::DistortionField;
pub use live::{Role, SimSource, TruthLog, TruthSink, World};
pub use scenario::{Phase, Scenario, TrajectoryKind};
pub use scene::{
    EmFrame, Flags, RefFrame, Sample, Scene, SensorInfo, SensorKind, SimSession, Truth,
    simulate_session,
};
pub use trajectory::Trajectory;
