//! The held-out unit of the expected error's residuals, sized by the data's own spacing.
//!
//! The cross-validation holds out interleaved one-second blocks ([`super::fold_blocks`]). On a
//! sweep a held-out sample's nearest training samples are then about as near as a later path's
//! frames are to the calibration samples. On a semi-static robot grid (a few hundred
//! milliseconds held per point) a one-second block is one or two whole grid points, so every
//! held-out residual is an extrapolation over a hole a grid step or two wide, a use the
//! calibration never has: a new path runs between the points of the full grid.
//!
//! [`bound_block_samples`] measures both distances with a KD-tree (`kiddo`): the *use distance*,
//! the median distance from [`PROBE_POINTS`] quasi-random points (Halton, bases 2, 3, 5) in the
//! samples' box to the nearest sample, and the *hold-out distance* of a block length, the median
//! distance from each held-out sample to its fold's nearest training sample. It returns the longest
//! block of [`super::BLOCK_SAMPLES`], `/2`, `/4`, ... 1 whose hold-out distance is at most the use
//! distance, so a held-out residual is no more of an extrapolation than a new path's frame. The
//! hold-out distance is measured on the folds the bound holds out ([`sensor_fold_blocks`]: with
//! several sensors on one body, their samples of the same time together).

use std::num::NonZeroUsize;
use std::ops::Range;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Point3;

use super::cv::BLOCK_SAMPLES;
use crate::{Error, Result};

/// How many quasi-random points probe the distance from a new path to the samples.
pub const PROBE_POINTS: usize = 2048;

/// The `k` folds of `n` samples in interleaved blocks of about `block` samples: `B = k·m`
/// contiguous blocks `[b·n/B, (b+1)·n/B)` with `m = max(1, n / (k·block))`, block `b` in fold
/// `b mod k` ([`super::fold_blocks`] is this with [`BLOCK_SAMPLES`]).
pub fn fold_blocks_of(n: usize, k: usize, block: usize) -> Vec<Vec<Range<usize>>> {
    let k = k.max(1);
    let blocks = k * (n / (k * block.max(1))).max(1);
    let mut folds: Vec<Vec<Range<usize>>> = vec![Vec::new(); k];
    for b in 0..blocks {
        let r = b * n / blocks..(b + 1) * n / blocks;
        if let Some(f) = folds.get_mut(b % k)
            && !r.is_empty()
        {
            f.push(r);
        }
    }
    folds
}

/// The block [`bound_block_samples`] chose, and the distances it chose it by (mm).
#[derive(Clone, Debug, PartialEq)]
pub struct BlockChoice {
    /// The block length (samples).
    pub block: usize,
    /// The use distance: the median distance from a probe point to the nearest sample.
    pub use_distance: f64,
    /// `(block length, hold-out distance)` of each candidate measured, longest first.
    pub tried: Vec<(usize, f64)>,
}

/// The block length (samples) of the expected error's folds over samples at `positions` with `k`
/// folds (module docs): the samples of one or several sensors, `lengths` of each in order and
/// each in time order, held out in the folds the bound uses ([`sensor_fold_blocks`]), so the
/// hold-out distance is measured on those folds (over the concatenation, a held-out sample of one
/// sensor could find the other sensors' samples of the same second in its training data). Errors
/// when there are fewer than `2k` positions, one is not finite, or `lengths` do not add up.
pub fn bound_block_samples(
    positions: &[Point3<f64>],
    lengths: &[usize],
    k: usize,
) -> Result<BlockChoice> {
    let n = positions.len();
    if n < 2 * k.max(1) {
        return Err(Error::TooFewSamples {
            what: "the expected error's folds",
            need: 2 * k.max(1),
            got: n,
        });
    }
    if let Some(p) = positions.iter().find(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(Error::InvalidModel {
            reason: format!("the expected error's folds: position {p:?} is not finite"),
        });
    }
    if lengths.iter().sum::<usize>() != n {
        return Err(Error::LengthMismatch {
            what: "the expected error's folds (samples of each sensor)",
            left: n,
            right: lengths.iter().sum(),
        });
    }
    let points: Vec<[f64; 3]> = positions.iter().map(|p| [p.x, p.y, p.z]).collect();
    let target = use_distance(&points)?;
    let mut block = BLOCK_SAMPLES;
    let mut tried = Vec::new();
    loop {
        let d = hold_out_distance(&points, &sensor_fold_blocks(lengths, k, block))?;
        tried.push((block, d));
        if d <= target || block <= 1 {
            break;
        }
        block /= 2;
    }
    Ok(BlockChoice {
        block,
        use_distance: target,
        tried,
    })
}

/// The `k` folds of samples of several sensors concatenated (`lengths` of each, in order): each
/// sensor's samples cut into blocks of about `block` samples ([`fold_blocks_of`]), block `b` of
/// every sensor in fold `b mod k`, so the sensors' samples of the same time are held out
/// together. One sensor (`[n]`) is [`fold_blocks_of`]`(n, k, block)`.
pub fn sensor_fold_blocks(lengths: &[usize], k: usize, block: usize) -> Vec<Vec<Range<usize>>> {
    let mut out: Vec<Vec<Range<usize>>> = vec![Vec::new(); k.max(1)];
    let mut start = 0;
    for &n in lengths {
        for (fold, blocks) in out.iter_mut().zip(fold_blocks_of(n, k, block)) {
            fold.extend(blocks.into_iter().map(|r| r.start + start..r.end + start));
        }
        start += n;
    }
    out
}

fn tree(points: &[[f64; 3]]) -> Result<ImmutableKdTree<f64, 3>> {
    ImmutableKdTree::<f64, 3>::new_from_slice(points).map_err(|e| Error::InvalidModel {
        reason: format!("the expected error's folds: kd-tree: {e:?}"),
    })
}

/// The distance (mm) from `q` to the nearest point of `tree`.
fn nearest(tree: &ImmutableKdTree<f64, 3>, q: &[f64; 3]) -> f64 {
    tree.query(q)
        .nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::MIN)
        .execute()
        .first()
        .map_or(f64::INFINITY, |r| r.distance.sqrt())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::INFINITY)
}

/// The `i`-th element of the van der Corput sequence in `base` (in [0, 1)).
fn radical_inverse(mut i: usize, base: usize) -> f64 {
    let (mut f, mut out) = (1.0, 0.0);
    while i > 0 {
        f /= base as f64;
        out += f * (i % base) as f64;
        i /= base;
    }
    out
}

/// The median distance from [`PROBE_POINTS`] Halton points in the box of `points` to the nearest
/// of them.
fn use_distance(points: &[[f64; 3]]) -> Result<f64> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let t = tree(points)?;
    let d = (1..=PROBE_POINTS)
        .map(|i| {
            let u = [2, 3, 5].map(|b| radical_inverse(i, b));
            let q: [f64; 3] = std::array::from_fn(|k| lo[k] + u[k] * (hi[k] - lo[k]));
            nearest(&t, &q)
        })
        .collect();
    Ok(median(d))
}

/// The median distance from each held-out sample to its fold's nearest training sample.
fn hold_out_distance(points: &[[f64; 3]], folds: &[Vec<Range<usize>>]) -> Result<f64> {
    let mut d = Vec::with_capacity(points.len());
    for fold in folds {
        let mut held = vec![false; points.len()];
        for r in fold {
            for h in held.get_mut(r.clone()).unwrap_or(&mut []) {
                *h = true;
            }
        }
        let train: Vec<[f64; 3]> = points
            .iter()
            .zip(&held)
            .filter(|&(_, &h)| !h)
            .map(|(p, _)| *p)
            .collect();
        if train.is_empty() {
            continue;
        }
        let t = tree(&train)?;
        d.extend(
            points
                .iter()
                .zip(&held)
                .filter(|&(_, &h)| h)
                .map(|(p, _)| nearest(&t, p)),
        );
    }
    Ok(median(d))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A robot grid in time order: `g`³ points `step` mm apart, each held for `hold` samples
    /// (jittered by a few micrometres) and reached by `moves` samples along the way.
    fn grid(g: usize, step: f64, hold: usize, moves: usize) -> Vec<Point3<f64>> {
        let mut out = Vec::new();
        let mut last = Point3::origin();
        for i in 0..g * g * g {
            let p = Point3::new(
                (i % g) as f64 * step,
                (i / g % g) as f64 * step,
                (i / (g * g)) as f64 * step,
            );
            for m in 0..moves {
                out.push(last + (p - last) * ((m + 1) as f64 / (moves + 1) as f64));
            }
            for h in 0..hold {
                out.push(p + nalgebra::Vector3::repeat(0.003 * ((h * 7 % 5) as f64 - 2.0)));
            }
            last = p;
        }
        out
    }

    /// A slow sweep through a 200 mm box at 40 Hz.
    fn sweep(n: usize) -> Vec<Point3<f64>> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.025;
                Point3::new(
                    100.0 * (0.21 * t).sin(),
                    100.0 * (0.13 * t + 1.0).sin(),
                    100.0 * (0.17 * t + 2.0).sin(),
                )
            })
            .collect()
    }

    #[test]
    fn fold_blocks_of_partitions_in_blocks_of_the_length_asked() {
        for (n, k, b) in [(1000, 5, 40), (1000, 5, 5), (1003, 5, 1), (7, 3, 10)] {
            let folds = fold_blocks_of(n, k, b);
            let mut seen = vec![0u32; n];
            for r in folds.iter().flatten() {
                assert!(r.len() <= 2 * b || n < k * b, "{r:?}");
                r.clone().for_each(|i| seen[i] += 1);
            }
            assert!(seen.iter().all(|&c| c == 1), "n {n} k {k} b {b}");
        }
        assert_eq!(
            fold_blocks_of(2000, 5, BLOCK_SAMPLES),
            super::super::fold_blocks(2000, 5)
        );
    }

    #[test]
    fn a_grid_gets_blocks_shorter_than_a_second_and_a_sweep_keeps_one_second() {
        // 5 x 5 x 5 points 50 mm apart, 14 samples held and 10 moving per point (bump.toml's
        // grid): one-second blocks hold out whole points (a hold-out distance of 18.7 mm against
        // a use distance of 16.0 mm), half-second ones do not (9.1 mm).
        let g = grid(5, 50.0, 14, 10);
        let choice = bound_block_samples(&g, &[g.len()], 5).unwrap();
        assert_eq!(choice.block, BLOCK_SAMPLES / 2, "{choice:?}");
        assert_eq!(choice.tried.len(), 2);
        let s = sweep(3000);
        assert_eq!(
            bound_block_samples(&s, &[3000], 5).unwrap().block,
            BLOCK_SAMPLES
        );
    }

    #[test]
    fn several_sensors_are_measured_on_the_folds_that_hold_their_same_times_out_together() {
        // Two sensors at the same places at the same times (a dual sensor on one robot grid):
        // 2990 samples each, not a multiple of 5 x 40, so blocks over the concatenation fall out
        // of step between the sensors and a held-out sample finds its twin in the training data
        // (a hold-out distance near 0: one-second blocks kept). On the sensors' own folds the
        // twins are held out together and the grid gets the one sensor's block.
        // bump.toml's grid with the frames a session loses at its end: 2990 of 3000 samples.
        let g = grid(5, 50.0, 14, 10)[..2990].to_vec();
        let n = g.len();
        assert_ne!(n % (5 * BLOCK_SAMPLES), 0);
        let both: Vec<Point3<f64>> = g.iter().chain(&g).copied().collect();
        let single = bound_block_samples(&g, &[n], 5).unwrap().block;
        let paired = bound_block_samples(&both, &[n, n], 5).unwrap();
        assert_eq!(paired.block, single, "{paired:?}");
        let points: Vec<[f64; 3]> = both.iter().map(|p| [p.x, p.y, p.z]).collect();
        let concatenated = hold_out_distance(&points, &fold_blocks_of(2 * n, 5, BLOCK_SAMPLES));
        assert!(
            concatenated.unwrap() < 0.5 * paired.tried[0].1,
            "{paired:?}"
        );
        assert!(bound_block_samples(&both, &[n, n + 1], 5).is_err());
    }

    #[test]
    fn bad_positions_are_refused() {
        assert!(bound_block_samples(&sweep(5), &[5], 5).is_err());
        let mut s = sweep(100);
        s[3].x = f64::NAN;
        assert!(bound_block_samples(&s, &[100], 5).is_err());
    }
}
