//! Range checks of a [`Scenario`]: one method per part of the file, each error naming its key.

use super::{Phase, Scenario, TrajectoryKind};
use crate::{Error, Result};

const POS: &str = "must be a finite number > 0";
const NONNEG: &str = "must be a finite number >= 0";
const FIN: &str = "must be a finite number";

fn check(key: &str, v: f64, ok: bool, reason: &'static str) -> Result<()> {
    if ok && v.is_finite() {
        Ok(())
    } else {
        Err(Error::Invalid {
            key: key.to_owned(),
            value: v.to_string(),
            reason,
        })
    }
}

impl Scenario {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<()> {
        self.validate_lab()?;
        self.validate_field()?;
        self.validate_field_axis()?;
        self.validate_noise()?;
        self.validate_clocks()?;
        self.arrival.validate()?;
        self.validate_reference()?;
        self.validate_phases()?;
        self.validate_tools()?;
        Ok(())
    }

    /// The ranges of the delays, the volume and the rig.
    fn validate_lab(&self) -> Result<()> {
        check(
            "latency_ms",
            self.latency_ms,
            self.latency_ms.abs() < 5000.0,
            "must be finite, |latency| < 5000 ms",
        )?;
        let v = &self.volume;
        for i in 0..3 {
            check("volume.centre_mm", v.centre_mm[i], true, FIN)?;
            check(
                "volume.tracker_max_mm",
                v.tracker_max_mm[i],
                v.tracker_max_mm[i] > v.tracker_min_mm[i],
                "must exceed tracker_min_mm on every axis",
            )?;
            check("volume.tracker_min_mm", v.tracker_min_mm[i], true, FIN)?;
        }
        check("volume.size_mm", v.size_mm, v.size_mm > 0.0, POS)?;
        check(
            "volume.partial_margin_mm",
            v.partial_margin_mm,
            v.partial_margin_mm >= 0.0,
            NONNEG,
        )?;
        let r = &self.rig;
        if let Some(d) = r.reference_distance_mm {
            check("rig.reference_distance_mm", d, d >= 0.0, NONNEG)?;
        }
        check(
            "rig.sensor_offset_mm",
            r.sensor_offset_mm,
            r.sensor_offset_mm >= 0.0,
            NONNEG,
        )?;
        if let Some(p) = &r.f_a {
            p.to_pose().map_err(|source| Error::Pose {
                key: "rig.f_a".into(),
                source,
            })?;
        }
        Ok(())
    }

    /// The ranges of the distortion field.
    fn validate_field(&self) -> Result<()> {
        let f = &self.field;
        crate::field_config::parse_family(&f.family)?;
        check(
            "field.position_mm",
            f.position_mm,
            f.position_mm >= 0.0,
            NONNEG,
        )?;
        check(
            "field.orientation_deg",
            f.orientation_deg,
            f.orientation_deg >= 0.0,
            NONNEG,
        )?;
        check(
            "field.smooth.degree",
            f64::from(f.smooth.degree),
            (1..=6).contains(&f.smooth.degree),
            "must be 1..=6",
        )?;
        check(
            "field.smooth.weight",
            f.smooth.weight,
            f.smooth.weight >= 0.0,
            NONNEG,
        )?;
        check(
            "field.bump.count",
            f64::from(f.bump.count),
            f.bump.count <= 64,
            "must be at most 64",
        )?;
        check(
            "field.bump.sigma_mm",
            f.bump.sigma_mm,
            f.bump.sigma_mm > 0.0,
            POS,
        )?;
        check(
            "field.bump.weight",
            f.bump.weight,
            f.bump.weight >= 0.0,
            NONNEG,
        )?;
        check(
            "field.ripple.count",
            f64::from(f.ripple.count),
            f.ripple.count <= 64,
            "must be at most 64",
        )?;
        check(
            "field.ripple.wavelength_mm",
            f.ripple.wavelength_mm,
            f.ripple.wavelength_mm > 0.0,
            POS,
        )?;
        check(
            "field.ripple.weight",
            f.ripple.weight,
            f.ripple.weight >= 0.0,
            NONNEG,
        )?;
        Ok(())
    }

    /// The ranges of the orientation-dependent term (`[field.axis]`).
    fn validate_field_axis(&self) -> Result<()> {
        let a = &self.field.axis;
        check(
            "field.axis.position_mm",
            a.position_mm,
            (0.0..=50.0).contains(&a.position_mm),
            "must be in [0, 50] mm",
        )?;
        check(
            "field.axis.orientation_deg",
            a.orientation_deg,
            (0.0..=10.0).contains(&a.orientation_deg),
            "must be in [0, 10] degrees",
        )?;
        check(
            "field.axis.degree",
            f64::from(a.degree),
            a.degree <= 4,
            "must be 0..=4",
        )
    }

    /// The ranges of the measurement noise.
    fn validate_noise(&self) -> Result<()> {
        let n = &self.noise;
        check(
            "noise.em_position_mm",
            n.em_position_mm,
            n.em_position_mm >= 0.0,
            NONNEG,
        )?;
        check(
            "noise.em_orientation_deg",
            n.em_orientation_deg,
            n.em_orientation_deg >= 0.0,
            NONNEG,
        )?;
        check(
            "noise.reference_position_mm",
            n.reference_position_mm,
            n.reference_position_mm >= 0.0,
            NONNEG,
        )?;
        check(
            "noise.reference_orientation_deg",
            n.reference_orientation_deg,
            n.reference_orientation_deg >= 0.0,
            NONNEG,
        )?;
        Ok(())
    }

    /// The ranges of the trackers' clocks and the reference's delay.
    fn validate_clocks(&self) -> Result<()> {
        for (name, c) in [("em", &self.em), ("reference", &self.reference.clock())] {
            check(
                &format!("{name}.rate_hz"),
                c.rate_hz,
                c.rate_hz > 0.0 && c.rate_hz <= 1000.0,
                "must be in (0, 1000] Hz",
            )?;
            check(
                &format!("{name}.drift_ppm"),
                c.drift_ppm,
                c.drift_ppm.abs() <= 10_000.0,
                "must be within ±10000 ppm",
            )?;
            check(
                &format!("{name}.jitter_ms"),
                c.jitter_ms,
                c.jitter_ms >= 0.0,
                NONNEG,
            )?;
        }
        check(
            "reference.latency_ms",
            self.reference.latency_ms,
            self.reference.latency_ms >= 0.0,
            NONNEG,
        )?;
        if self.reference.latency_ms + self.latency_ms < 0.0 {
            return Err(Error::Invalid {
                key: "latency_ms".into(),
                value: self.latency_ms.to_string(),
                reason: "reference.latency_ms + latency_ms (the EM tracker's own delay) must be >= 0",
            });
        }
        Ok(())
    }

    /// The ranges of the reference's handles and camera base.
    fn validate_reference(&self) -> Result<()> {
        let body = parse_handle("reference.handle", &self.reference.handle)?;
        if self.reference.base_body {
            let base = parse_handle("reference.base_handle", &self.reference.base_handle)?;
            if base == body {
                return Err(Error::Invalid {
                    key: "reference.base_handle".into(),
                    value: self.reference.base_handle.clone(),
                    reason: "must differ from reference.handle",
                });
            }
        }
        if let Some(p) = &self.reference.camera_base {
            p.to_pose().map_err(|source| Error::Pose {
                key: "reference.camera_base".into(),
                source,
            })?;
        }
        Ok(())
    }

    /// The ranges of the trajectories of every phase.
    fn validate_phases(&self) -> Result<()> {
        for phase in Phase::ALL {
            let t = self.trajectory(phase);
            let k = |s: &str| format!("{}.{s}", phase.name());
            check(
                &k("poses"),
                f64::from(t.poses),
                (2..=100_000).contains(&t.poses),
                "must be 2..=100000",
            )?;
            check(&k("hold_s"), t.hold_s, t.hold_s >= 0.0, NONNEG)?;
            check(
                &k("move_s"),
                t.move_s,
                t.move_s > 0.0
                    || t.kind == TrajectoryKind::Sweep
                    || t.kind == TrajectoryKind::Periodic,
                POS,
            )?;
            check(
                &k("grid_points"),
                f64::from(t.grid_points),
                (2..=50).contains(&t.grid_points),
                "must be 2..=50",
            )?;
            check(
                &k("rotation_deg"),
                t.rotation_rad,
                (0.0..=std::f64::consts::PI).contains(&t.rotation_rad),
                "must be 0..=180",
            )?;
            check(
                &k("duration_s"),
                t.duration_s,
                t.duration_s > 0.0 && t.duration_s <= 86_400.0,
                "must be in (0, 86400] s",
            )?;
            check(
                &k("frequency_hz"),
                t.frequency_hz,
                t.frequency_hz > 0.0,
                POS,
            )?;
            check(
                &k("amplitude_mm"),
                t.amplitude_mm,
                t.amplitude_mm >= 0.0,
                NONNEG,
            )?;
            check(&k("extent_mm"), t.extent_mm, t.extent_mm > 0.0, POS)?;
            for c in t.centre_mm {
                check(&k("centre_mm"), c, true, FIN)?;
            }
        }
        Ok(())
    }

    /// The ranges of the EM tools.
    fn validate_tools(&self) -> Result<()> {
        if self.tools.is_empty() {
            return Err(Error::Invalid {
                key: "tools".into(),
                value: "[]".into(),
                reason: "at least one tool is needed",
            });
        }
        let mut handles = Vec::new();
        for (i, t) in self.tools.iter().enumerate() {
            let k = |s: &str| format!("tools[{i}].{s}");
            if let Some(h) = &t.handle {
                handles.push(parse_handle(&k("handle"), h)?);
            }
            if let Some(p) = &t.f_b {
                p.to_pose().map_err(|source| Error::Pose {
                    key: k("f_b"),
                    source,
                })?;
            }
            check(
                &k("missing_per_min"),
                t.missing_per_min,
                t.missing_per_min >= 0.0,
                NONNEG,
            )?;
            check(
                &k("out_of_volume_per_min"),
                t.out_of_volume_per_min,
                t.out_of_volume_per_min >= 0.0,
                NONNEG,
            )?;
            check(
                &k("episode_mean_s"),
                t.episode_mean_s,
                t.episode_mean_s > 0.0,
                POS,
            )?;
            for (j, e) in t.episodes.iter().enumerate() {
                check(&k(&format!("episodes[{j}].start_s")), e.start_s, true, FIN)?;
                check(
                    &k(&format!("episodes[{j}].duration_s")),
                    e.duration_s,
                    e.duration_s >= 0.0,
                    NONNEG,
                )?;
            }
        }
        Ok(())
    }
}

/// Parses a port handle written as two hex digits (either case).
pub fn parse_handle(key: &str, text: &str) -> Result<u8> {
    if text.len() == 2
        && let Ok(h) = u8::from_str_radix(text, 16)
    {
        return Ok(h);
    }
    Err(Error::Invalid {
        key: key.to_owned(),
        value: format!("{text:?}"),
        reason: "must be two hex digits, e.g. \"0A\"",
    })
}
