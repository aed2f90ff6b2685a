//! The distortion field's configuration (the scenario's `[field]` table) and its family names:
//! the types both the scenario (which validates them) and the field (which is built from them)
//! use.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The parts a family name asks for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Family {
    /// A smooth polynomial part.
    pub smooth: bool,
    /// Gaussian bumps.
    pub bump: bool,
    /// Fine ripples.
    pub ripple: bool,
}

/// Parses a family name: `none`, or `smooth`, `bump`, `ripple` joined by `+` (`bump` and `ripple`
/// always come with the smooth part they sit on).
pub fn parse_family(text: &str) -> Result<Family> {
    let mut f = Family::default();
    let bad = || Error::Invalid {
        key: "field.family".into(),
        value: format!("{text:?}"),
        reason: "must be none, or smooth / bump / ripple joined by '+'",
    };
    let trimmed = text.trim();
    if trimmed == "none" {
        return Ok(f);
    }
    for part in trimmed.split('+') {
        match part.trim() {
            "smooth" => f.smooth = true,
            "bump" => {
                f.smooth = true;
                f.bump = true;
            }
            "ripple" => {
                f.smooth = true;
                f.ripple = true;
            }
            _ => return Err(bad()),
        }
    }
    Ok(f)
}

/// The distortion field: families and their magnitudes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FieldConfig {
    /// `smooth`, `bump` (smooth + bumps), `ripple` (smooth + ripple), `none`, or a sum such as
    /// `bump+ripple`.
    pub family: String,
    /// Mean position error magnitude over the calibration cube (mm).
    pub position_mm: f64,
    /// Mean orientation error magnitude over the calibration cube (degrees).
    pub orientation_deg: f64,
    /// The smooth part.
    pub smooth: SmoothConfig,
    /// The bumps.
    pub bump: BumpConfig,
    /// The ripple.
    pub ripple: RippleConfig,
    /// The orientation-dependent term (off by default, and then not written out, so that a
    /// scenario without it serialises exactly as before).
    #[serde(skip_serializing_if = "AxisConfig::is_off")]
    pub axis: AxisConfig,
}

impl Default for FieldConfig {
    fn default() -> Self {
        FieldConfig {
            family: "smooth".to_owned(),
            position_mm: 2.0,
            orientation_deg: 0.6,
            smooth: SmoothConfig::default(),
            bump: BumpConfig::default(),
            ripple: RippleConfig::default(),
            axis: AxisConfig::default(),
        }
    }
}

/// A polynomial of low total degree in the normalised position (no constant term).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SmoothConfig {
    /// Highest total degree (1..=6).
    pub degree: u32,
    /// Relative weight of this part before the whole field is scaled.
    pub weight: f64,
}

impl Default for SmoothConfig {
    fn default() -> Self {
        SmoothConfig {
            degree: 3,
            weight: 1.0,
        }
    }
}

/// Gaussian bumps, as a piece of metal near the volume makes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BumpConfig {
    /// How many bumps.
    pub count: u32,
    /// Width (standard deviation) of each bump (mm).
    pub sigma_mm: f64,
    /// Relative weight of the bumps (the smooth part has its own).
    pub weight: f64,
}

impl Default for BumpConfig {
    fn default() -> Self {
        BumpConfig {
            count: 2,
            sigma_mm: 50.0,
            weight: 1.0,
        }
    }
}

/// Plane-wave ripples finer than the error models can follow.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RippleConfig {
    /// How many plane waves.
    pub count: u32,
    /// Their wavelength (mm).
    pub wavelength_mm: f64,
    /// Relative weight of the ripple.
    pub weight: f64,
}

impl Default for RippleConfig {
    fn default() -> Self {
        RippleConfig {
            count: 2,
            wavelength_mm: 30.0,
            weight: 0.3,
        }
    }
}

/// The orientation-dependent term: smooth matrix fields `M(p)`, `N(p)` applied to the sensor axis
/// `a = R·ẑ`, adding `M(p)·a` to the position error and `N(p)·a` to the rotation error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AxisConfig {
    /// Mean `|M(p)·u|` over the calibration cube and unit vectors `u` (mm): turning the axis by
    /// `θ` changes the position error by `2 sin(θ/2)` times this on average. 0 turns it off.
    pub position_mm: f64,
    /// Mean `|N(p)·u|` likewise, for the rotation error (degrees). 0 turns it off.
    pub orientation_deg: f64,
    /// Highest total degree of the polynomial entries of `M` and `N` (0..=4; constants included).
    pub degree: u32,
}

impl Default for AxisConfig {
    fn default() -> Self {
        AxisConfig {
            position_mm: 0.0,
            orientation_deg: 0.0,
            degree: 2,
        }
    }
}

impl AxisConfig {
    /// Whether the term is absent: both strengths zero, the degree at its default.
    pub fn is_off(&self) -> bool {
        *self == AxisConfig::default()
    }
}
