//! How well a calibration's expected error ([`emcal_math::field::expected`]) is calibrated on a
//! validation log: the fraction of the corrected frames whose actual error lies under the bound at
//! their measured position (and sensor axis, [`ExpectedErrorModel::eval_pose`]), overall and per octant of the bound's box (named as `emcal check`
//! names them: `"x+ y- z+"`, by the side of the box's centre on each axis). Near the bound's
//! coverage (0.95) when it is true; the `emcal eval --json` key `"expected_error_coverage"`.

use emcal_math::field::ExpectedErrorModel;
use nalgebra::{Point3, Vector3};
use serde::Serialize;

use crate::eval::Evaluation;

/// The octants' names, octant `i` on the upper side of axis `k` when bit `k` of `i` is set.
pub const REGIONS: [&str; 8] = [
    "x- y- z-", "x+ y- z-", "x- y+ z-", "x+ y+ z-", "x- y- z+", "x+ y- z+", "x- y+ z+", "x+ y+ z+",
];

/// The covered fractions of some frames.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Covered {
    /// Corrected frames counted.
    pub frames: usize,
    /// Of those, the fraction whose position error is at most the position bound (`None` without
    /// frames).
    pub position: Option<f64>,
    /// The fraction whose orientation error is at most the orientation bound.
    pub orientation: Option<f64>,
}

/// One octant's [`Covered`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RegionCovered {
    /// The octant ([`REGIONS`]).
    pub region: &'static str,
    /// Its fractions.
    #[serde(flatten)]
    pub covered: Covered,
}

/// The expected error's calibration on a validation log.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ExpectedCoverage {
    /// The coverage the bound was made for (0.95).
    pub target: f64,
    /// Every corrected frame.
    #[serde(flatten)]
    pub overall: Covered,
    /// Per octant, in [`REGIONS`] order.
    pub regions: [RegionCovered; 8],
}

#[derive(Clone, Copy, Default)]
struct Counts {
    frames: usize,
    position: usize,
    orientation: usize,
}

impl Counts {
    fn add(&mut self, position: bool, orientation: bool) {
        self.frames += 1;
        self.position += usize::from(position);
        self.orientation += usize::from(orientation);
    }

    fn covered(self) -> Covered {
        let of = |k: usize| (self.frames > 0).then(|| k as f64 / self.frames as f64);
        Covered {
            frames: self.frames,
            position: of(self.position),
            orientation: of(self.orientation),
        }
    }
}

/// The coverage of `model` on the corrected frames of `ev` (`None` when none was corrected).
pub fn coverage(ev: &Evaluation, model: &ExpectedErrorModel) -> Option<ExpectedCoverage> {
    let b = &model.bounds;
    let centre: [f64; 3] = std::array::from_fn(|k| 0.5 * (b.min[k] + b.max[k]));
    let mut all = Counts::default();
    let mut per = [Counts::default(); 8];
    let frames = ev
        .positions
        .iter()
        .zip(&ev.corrected)
        .zip(ev.position_after.iter().zip(&ev.orientation_after));
    for (i, ((p, _), (e, r))) in frames.enumerate().filter(|(_, ((_, c), _))| **c) {
        // At the frame's sensor axis (an orientation-aware model's leverage); without one the
        // axis does not matter.
        let a = ev.axes.get(i).copied().unwrap_or([0.0, 0.0, 1.0]);
        let x = model.eval_pose(&Point3::from(*p), &Vector3::from(a));
        let (inp, inr) = (*e <= x.position_mm, *r <= x.orientation_deg);
        all.add(inp, inr);
        let octant = (0..3).fold(0, |o, k| o | (usize::from(p[k] >= centre[k]) << k));
        if let Some(c) = per.get_mut(octant) {
            c.add(inp, inr);
        }
    }
    (all.frames > 0).then(|| ExpectedCoverage {
        target: model.coverage,
        overall: all.covered(),
        regions: std::array::from_fn(|i| RegionCovered {
            region: REGIONS[i],
            covered: per[i].covered(),
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_math::field::Aabb;

    #[test]
    fn fractions_per_octant_of_the_corrected_frames() {
        let model = ExpectedErrorModel {
            coverage: 0.95,
            bounds: Aabb {
                min: [-1.0; 3],
                max: [1.0; 3],
            },
            position_mm: [1.0; 8],
            orientation_deg: [0.5; 8],
            leverage: None,
        };
        let ev = Evaluation {
            // Two in x+ y+ z+ (one over in position), one in x- y- z- under both, one not corrected.
            positions: vec![[0.5; 3], [0.5; 3], [-0.5; 3], [0.5; 3]],
            corrected: vec![true, true, true, false],
            position_after: vec![0.5, 1.5, 0.2, 9.0],
            orientation_after: vec![0.1, 0.1, 0.1, 9.0],
            ..Evaluation::default()
        };
        let c = coverage(&ev, &model).unwrap();
        assert_eq!(c.overall.frames, 3);
        assert_eq!(c.overall.position, Some(2.0 / 3.0));
        assert_eq!(c.overall.orientation, Some(1.0));
        assert_eq!(c.regions[7].region, "x+ y+ z+");
        assert_eq!(c.regions[7].covered.position, Some(0.5));
        assert_eq!(c.regions[0].covered.frames, 1);
        assert_eq!(c.regions[1].covered.position, None);
        let v = serde_json::to_value(c).unwrap();
        assert_eq!(v["frames"], 3);
        assert_eq!(v["regions"][7]["region"], "x+ y+ z+");
        assert_eq!(v["regions"][7]["position"], 0.5);
        let none = Evaluation {
            corrected: vec![false],
            ..ev
        };
        assert_eq!(coverage(&none, &model), None);
    }
}
