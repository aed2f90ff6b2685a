//! Whole simulated sessions (both devices' clocks, latency, jitter, every sensor on every frame)
//! and the scene's ground truth.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use emcal_math::PoseJson;

use super::*;

impl Scene {
    /// Simulates a whole session: both devices' clocks (phase, rate error), the EM tracker's
    /// latency, host receive jitter, and every sensor and body on every frame.
    pub fn simulate_session(&self, phase: Phase) -> SimSession {
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(self.seed, TAG_SESSION + phase.index()));
        let start_ns = self.session_start_ns(phase);
        let duration = self.trajectory(phase).duration_s();
        let sc = &self.scenario;
        let ref_delay = sc.reference.latency_ms * 1e-3;
        let em_delay = ref_delay + sc.latency_ms * 1e-3;
        let mut em_times = device_frames(&mut rng, &sc.em, duration, em_delay, start_ns);
        let mut ref_times = device_frames(
            &mut rng,
            &sc.reference.clock(),
            duration,
            ref_delay,
            start_ns,
        );
        let arrival_seed = sub_seed(self.seed, crate::clock::TAG_ARRIVAL + phase.index());
        sc.arrival.em.apply(arrival_seed, &mut em_times);
        sc.arrival.reference.apply(arrival_seed ^ 1, &mut ref_times);
        let mut em = Vec::with_capacity(em_times.len() * self.sensors.len());
        for (t_phys, log, frame) in &em_times {
            for (i, s) in self.sensors.iter().enumerate() {
                // Indices come from our own sensor list, so sampling cannot fail.
                if let Ok(sample) = self.sample_em_in(phase, i, *t_phys, &mut rng) {
                    em.push(EmFrame {
                        log_time_ns: *log,
                        frame: *frame,
                        handle: s.handle,
                        sensor: i,
                        t_phys_s: *t_phys,
                        measured: sample.measured,
                        truth: sample.truth,
                        flags: sample.flags,
                    });
                }
            }
        }
        let mut reference = Vec::with_capacity(ref_times.len() * self.bodies.len());
        for (t_phys, log, frame) in &ref_times {
            for (i, b) in self.bodies.iter().enumerate() {
                if let Ok(sample) = self.sample_reference_in(phase, i, *t_phys, &mut rng) {
                    reference.push(RefFrame {
                        log_time_ns: *log,
                        frame: *frame,
                        handle: b.handle,
                        body: i,
                        t_phys_s: *t_phys,
                        measured: sample.measured,
                        truth: sample.truth,
                        flags: sample.flags,
                    });
                }
            }
        }
        SimSession {
            phase,
            start_ns,
            duration_s: duration,
            em,
            reference,
        }
    }

    /// The ground truth, without sessions (the caller adds those it writes).
    pub fn truth(&self) -> Truth {
        let hex = |h: u8| format!("{h:02X}");
        let sc = &self.scenario;
        Truth {
            format: "emcal-sim-truth".to_owned(),
            version: 1,
            seed: self.seed,
            f_a: PoseJson::from(&self.f_a),
            f_b: self
                .sensors
                .first()
                .map(|s| PoseJson::from(&s.f_b))
                .unwrap_or(PoseJson::from(&Pose::identity())),
            latency_ms: sc.latency_ms,
            noise: sc.noise,
            field: self.field.clone(),
            sensors: self
                .sensors
                .iter()
                .map(|s| SensorTruth {
                    handle: hex(s.handle),
                    kind: s.kind,
                    tool: s.tool,
                    f_b: PoseJson::from(&s.f_b),
                })
                .collect(),
            reference: ReferenceTruth {
                handle: hex(self.bodies.first().map_or(1, |b| b.handle)),
                base_handle: self
                    .bodies
                    .iter()
                    .find(|b| b.role == BodyRole::Base)
                    .map(|b| hex(b.handle)),
                camera_base: self.camera_base.as_ref().map(PoseJson::from),
                latency_ms: sc.reference.latency_ms,
                clock: sc.reference.clock(),
            },
            em_clock: sc.em,
            volume: sc.volume.clone(),
            sessions: Vec::new(),
            scenario: sc.clone(),
        }
    }
}

/// One device's frames over a session: `(physical time s, host log time ns, frame number)`.
/// The device clock starts at a random phase and runs `drift_ppm` fast; the host receives each
/// frame `delay_s` plus Gaussian jitter (clipped at 3σ) after its physical instant, never
/// out of order.
fn device_frames(
    rng: &mut ChaCha8Rng,
    clock: &ClockConfig,
    duration_s: f64,
    delay_s: f64,
    start_ns: i64,
) -> Vec<(f64, i64, u32)> {
    let period = 1.0 / (clock.rate_hz * (1.0 + clock.drift_ppm * 1e-6));
    let phase = rng.random::<f64>() * period;
    let first_frame: u32 = rng.random_range(1_000..200_000);
    let sigma = clock.jitter_ms * 1e-3;
    let n = ((duration_s - phase) / period).floor().max(-1.0) as i64 + 1;
    let mut out = Vec::with_capacity(n.max(0) as usize);
    let mut last = i64::MIN;
    for k in 0..n.max(0) {
        let t = phase + k as f64 * period;
        let j: f64 = rng.sample::<f64, _>(StandardNormal).clamp(-3.0, 3.0) * sigma;
        let mut log = start_ns + ((t + delay_s + j) * 1e9).round() as i64;
        if log <= last {
            log = last + 1;
        }
        last = log;
        out.push((t, log, first_frame.wrapping_add(k as u32)));
    }
    out
}

/// Simulates one session of a scenario (builds the scene first; prefer [`Scene::simulate_session`]
/// for several sessions of one scene).
pub fn simulate_session(scenario: &Scenario, phase: Phase, seed: u64) -> Result<SimSession> {
    Ok(Scene::new(scenario, seed)?.simulate_session(phase))
}
