//! The normal equations of tensor-product Bernstein fits from weighted moments, in one pass.
//!
//! A product of two Bernstein polynomials of degree `n` is one of degree `2n`:
//! `B_{n,i}(u) B_{n,j}(u) = C(n,i) C(n,j) / C(2n,i+j) · B_{2n,i+j}(u)`. The Gram matrix `AᵀWA` of
//! the tensor-product basis of degree `n` is therefore a fixed gather from the weighted moment
//! tensor `M[a,b,c] = Σ_s w_s B_{2n,a}(ū_s) B_{2n,b}(v̄_s) B_{2n,c}(w̄_s)` of `(2n+1)³` numbers,
//! and `AᵀWY` is the moment tensor of degree `n` of the outputs. Accumulating them costs
//! `(2N+1)³ + 6 (N+1)³` multiply-adds per sample (about 9 300 at degree 8) instead of the `m²`
//! of a dense row (`m = (N+1)³`, 530 000 at degree 8).
//!
//! One pass at the largest degree `N` serves every lower degree: by degree elevation
//! `B_{m,k} = Σ_j C(m,k) C(M−m, j−k) / C(M,j) · B_{M,j}`, so moments of degree `m ≤ M` are a
//! linear map of those of degree `M`, applied along each axis. Moments add and subtract like the
//! normal equations they stand for, so a cross-validation fold's training system is the total
//! minus the fold's own moments.

use super::FitOptions;
use super::bernstein::{BINOMIAL, BernsteinModel, MAX_WIDE_BASIS, NormalEquations, basis};
use super::{Aabb, ErrorSample, MAX_DEGREE};
use crate::{Error, Result};

const MAX_MOMENT_BASIS: usize = MAX_WIDE_BASIS;

/// `C(n, k)` for `n ≤ 16`, `0` for `k > n`.
fn binomial(n: usize, k: usize) -> f64 {
    if k > n { 0.0 } else { BINOMIAL[n][k] }
}

/// The degree-elevation matrix `E[k][j]` with `B_{m,k} = Σ_j E[k][j] B_{big,j}` (`m ≤ big`),
/// row-major `(m+1) × (big+1)`.
fn elevation(m: usize, big: usize) -> Vec<f64> {
    let d = big - m;
    let mut e = vec![0.0; (m + 1) * (big + 1)];
    for k in 0..=m {
        for j in k..=k + d {
            e[k * (big + 1) + j] = binomial(m, k) * binomial(d, j - k) / binomial(big, j);
        }
    }
    e
}

/// Applies `E` (rows `r`, columns `c`) along every axis of a cube `c³ × width` into `r³ × width`.
fn reduce_cube(cube: &[f64], c: usize, r: usize, width: usize, e: &[f64]) -> Vec<f64> {
    // Axis 0 (slowest) first, then 1, then 2; each pass shrinks one dimension.
    let mut cur = cube.to_vec();
    let mut dims = [c, c, c];
    for axis in 0..3 {
        let mut next_dims = dims;
        next_dims[axis] = r;
        let mut next = vec![0.0; next_dims.iter().product::<usize>() * width];
        let stride_in = |d: [usize; 3], a: usize, b: usize, cc: usize| (a * d[1] + b) * d[2] + cc;
        for a in 0..next_dims[0] {
            for b in 0..next_dims[1] {
                for cc in 0..next_dims[2] {
                    let out_at = stride_in(next_dims, a, b, cc) * width;
                    let mut idx = [a, b, cc];
                    let k = idx[axis];
                    for j in 0..c {
                        let f = e[k * c + j];
                        if f == 0.0 {
                            continue;
                        }
                        idx[axis] = j;
                        let in_at = stride_in(dims, idx[0], idx[1], idx[2]) * width;
                        for o in 0..width {
                            next[out_at + o] += f * cur[in_at + o];
                        }
                    }
                }
            }
        }
        cur = next;
        dims = next_dims;
    }
    cur
}

/// Weighted moments of a set of samples on a box, for Bernstein degrees up to `max_degree`.
#[derive(Clone, Debug, PartialEq)]
pub struct BernsteinMoments {
    max_degree: usize,
    bounds: Aabb,
    /// `Σ w B_{2N,a} B_{2N,b} B_{2N,c}`, `(2N+1)³`.
    gram: Vec<f64>,
    /// `Σ w y_o B_{N,j} B_{N,k} B_{N,l}`, `(N+1)³ × 6`.
    rhs: Vec<f64>,
    /// Samples summed.
    count: usize,
}

impl BernsteinMoments {
    /// Sums the moments of `samples` (weights `w`) normalised over `bounds`, for degrees up to
    /// `max_degree` (1..=8).
    pub fn accumulate(max_degree: u32, bounds: &Aabb, samples: &[ErrorSample]) -> Result<Self> {
        if !(1..=MAX_DEGREE).contains(&max_degree) {
            return Err(Error::BadModelSpec {
                input: format!("bernstein:{max_degree}"),
                reason: "degree is not in 1..=8".into(),
            });
        }
        let n = max_degree as usize;
        let (n1, g1) = (n + 1, 2 * n + 1);
        let mut gram = vec![0.0; g1 * g1 * g1];
        let mut rhs = vec![0.0; n1 * n1 * n1 * 6];
        let mut wide = [[0.0; MAX_MOMENT_BASIS]; 3];
        let mut narrow = [[0.0; MAX_MOMENT_BASIS]; 3];
        for s in samples {
            for i in 0..3 {
                let u = (s.p[i] - bounds.min[i]) / (bounds.max[i] - bounds.min[i]);
                basis(2 * n, u, &mut wide[i]);
                basis(n, u, &mut narrow[i]);
            }
            let w = s.w;
            for (a, plane) in gram.chunks_exact_mut(g1 * g1).enumerate() {
                let wa = w * wide[0][a];
                for (b, line) in plane.chunks_exact_mut(g1).enumerate() {
                    let wab = wa * wide[1][b];
                    for (v, bc) in line.iter_mut().zip(&wide[2][..g1]) {
                        *v += wab * bc;
                    }
                }
            }
            let y = s.outputs().map(|v| v * w);
            for (j, plane) in rhs.chunks_exact_mut(n1 * n1 * 6).enumerate() {
                let bj = narrow[0][j];
                for (k, line) in plane.chunks_exact_mut(n1 * 6).enumerate() {
                    let bjk = bj * narrow[1][k];
                    for (cell, bl) in line.chunks_exact_mut(6).zip(&narrow[2][..n1]) {
                        let f = bjk * bl;
                        for (c, yo) in cell.iter_mut().zip(&y) {
                            *c += f * yo;
                        }
                    }
                }
            }
        }
        Ok(BernsteinMoments {
            max_degree: n,
            bounds: *bounds,
            gram,
            rhs,
            count: samples.len(),
        })
    }

    /// The largest degree these moments serve.
    pub fn max_degree(&self) -> u32 {
        self.max_degree as u32
    }

    /// Samples summed.
    pub fn count(&self) -> usize {
        self.count
    }

    /// `self − other` (same degree and box; the training moments of a fold).
    pub fn minus(&self, other: &BernsteinMoments) -> Result<BernsteinMoments> {
        self.combine(other, -1.0)
    }

    /// `self + other` (same degree and box).
    pub fn plus(&self, other: &BernsteinMoments) -> Result<BernsteinMoments> {
        self.combine(other, 1.0)
    }

    fn combine(&self, other: &BernsteinMoments, sign: f64) -> Result<BernsteinMoments> {
        if self.max_degree != other.max_degree || self.bounds != other.bounds {
            return Err(Error::InvalidModel {
                reason: "moments of different degrees or boxes cannot be combined".into(),
            });
        }
        let add = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x + sign * y).collect();
        let count = if sign > 0.0 {
            self.count + other.count
        } else {
            self.count.saturating_sub(other.count)
        };
        Ok(BernsteinMoments {
            max_degree: self.max_degree,
            bounds: self.bounds,
            gram: add(&self.gram, &other.gram),
            rhs: add(&self.rhs, &other.rhs),
            count,
        })
    }

    /// Fits a Bernstein model of degree `degree ≤ max_degree` on the moments' box: the same
    /// regularised system as [`BernsteinModel::fit`], built from the moments.
    pub fn fit(&self, degree: u32, options: &FitOptions) -> Result<BernsteinModel> {
        self.normal_equations(degree)?.solve(&self.bounds, options)
    }

    /// The normal equations `AᵀWA`, `AᵀWY` of degree `degree ≤ max_degree`.
    pub(crate) fn normal_equations(&self, degree: u32) -> Result<NormalEquations> {
        let n = degree as usize;
        if n == 0 || n > self.max_degree {
            return Err(Error::BadModelSpec {
                input: format!("bernstein:{degree}"),
                reason: format!("moments serve degrees 1..={}", self.max_degree),
            });
        }
        let big = self.max_degree;
        let (n1, g1) = (n + 1, 2 * n + 1);
        let moments = if n == big {
            self.gram.clone()
        } else {
            reduce_cube(&self.gram, 2 * big + 1, g1, 1, &elevation(2 * n, 2 * big))
        };
        let rhs = if n == big {
            self.rhs.clone()
        } else {
            reduce_cube(&self.rhs, big + 1, n1, 6, &elevation(n, big))
        };
        // ratio[i][j] = C(n,i) C(n,j) / C(2n,i+j).
        let mut ratio = vec![0.0; n1 * n1];
        for i in 0..n1 {
            for j in 0..n1 {
                ratio[i * n1 + j] = binomial(n, i) * binomial(n, j) / binomial(2 * n, i + j);
            }
        }
        let m = n1 * n1 * n1;
        let mut gram = faer::Mat::<f64>::zeros(m, m);
        for r in 0..m {
            let (i, j, k) = (r / (n1 * n1), (r / n1) % n1, r % n1);
            for c in 0..m {
                let (a, b, d) = (c / (n1 * n1), (c / n1) % n1, c % n1);
                let f = ratio[i * n1 + a] * ratio[j * n1 + b] * ratio[k * n1 + d];
                gram[(r, c)] = f * moments[((i + a) * g1 + (j + b)) * g1 + (k + d)];
            }
        }
        let rhs = faer::Mat::<f64>::from_fn(m, 6, |r, o| rhs[r * 6 + o]);
        Ok(NormalEquations::from_parts(degree, gram, rhs, self.count))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::bernstein::fit_box;
    use nalgebra::{Point3, Vector3};

    fn samples(n: usize, weighted: bool) -> Vec<ErrorSample> {
        (0..n)
            .map(|i| {
                let t = i as f64;
                let p = Point3::new(
                    80.0 * (0.37 * t).sin(),
                    60.0 * (0.23 * t + 1.0).cos(),
                    -250.0 + 90.0 * (0.11 * t).sin(),
                );
                let e = Vector3::new(0.01 * p.x, -0.002 * p.y * p.z / 100.0, (0.05 * t).cos());
                let r = Vector3::new(1e-4 * p.z, 2e-3, -1e-5 * p.x);
                let w = if weighted { (1 + i % 3) as f64 } else { 1.0 };
                ErrorSample::new(p, e, r).with_weight(w)
            })
            .collect()
    }

    fn max_rel_diff(a: &faer::Mat<f64>, b: &faer::Mat<f64>) -> f64 {
        let scale = (0..a.nrows())
            .flat_map(|i| (0..a.ncols()).map(move |j| (i, j)))
            .map(|(i, j)| a[(i, j)].abs())
            .fold(0.0, f64::max);
        (0..a.nrows())
            .flat_map(|i| (0..a.ncols()).map(move |j| (i, j)))
            .map(|(i, j)| (a[(i, j)] - b[(i, j)]).abs() / scale)
            .fold(0.0, f64::max)
    }

    #[test]
    fn elevation_reproduces_the_lower_basis() {
        let mut lo = [0.0; MAX_MOMENT_BASIS];
        let mut hi = [0.0; MAX_MOMENT_BASIS];
        for (m, big) in [(2, 5), (4, 16), (1, 1), (7, 8)] {
            let e = elevation(m, big);
            for u in [0.0, 0.13, 0.5, 0.97, 1.0] {
                basis(m, u, &mut lo);
                basis(big, u, &mut hi);
                for k in 0..=m {
                    let v: f64 = (0..=big).map(|j| e[k * (big + 1) + j] * hi[j]).sum();
                    assert!((v - lo[k]).abs() < 1e-13, "m {m} big {big} u {u} k {k}");
                }
            }
        }
    }

    #[test]
    fn moments_give_the_dense_normal_equations_for_every_degree() {
        let s = samples(700, true);
        let bounds = fit_box(&s).expect("box");
        let moments = BernsteinMoments::accumulate(6, &bounds, &s).expect("moments");
        for degree in 1..=6 {
            let from_moments = moments.normal_equations(degree).expect("normal");
            let dense = NormalEquations::accumulate(degree, &bounds, &s).expect("dense");
            let (g1, r1) = from_moments.parts();
            let (g2, r2) = dense.parts();
            assert!(max_rel_diff(g2, g1) < 1e-11, "gram, degree {degree}");
            assert!(max_rel_diff(r2, r1) < 1e-11, "rhs, degree {degree}");
        }
    }

    #[test]
    fn a_fit_from_moments_equals_the_direct_fit() {
        use crate::field::ErrorField;
        let s = samples(900, false);
        let bounds = fit_box(&s).expect("box");
        let moments = BernsteinMoments::accumulate(5, &bounds, &s).expect("moments");
        for degree in [2, 4, 5] {
            let direct = BernsteinModel::fit(degree, &s, &FitOptions::default()).expect("direct");
            let via = moments
                .fit(degree, &FitOptions::default())
                .expect("moments");
            for x in s.iter().step_by(37) {
                let (a, b) = (direct.eval_unbounded(&x.p), via.eval_unbounded(&x.p));
                for o in 0..6 {
                    assert!(
                        (a[o] - b[o]).abs() < 1e-9,
                        "degree {degree}: {a:?} vs {b:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_weight_counts_like_repeated_samples() {
        let s = samples(300, true);
        let repeated: Vec<ErrorSample> = s
            .iter()
            .flat_map(|x| std::iter::repeat_n(x.with_weight(1.0), x.w as usize))
            .collect();
        let bounds = fit_box(&s).expect("box");
        let a = BernsteinMoments::accumulate(4, &bounds, &s).expect("weighted");
        let b = BernsteinMoments::accumulate(4, &bounds, &repeated).expect("repeated");
        let (na, nb) = (
            a.normal_equations(4).expect("a"),
            b.normal_equations(4).expect("b"),
        );
        assert!(max_rel_diff(na.parts().0, nb.parts().0) < 1e-12);
        assert!(max_rel_diff(na.parts().1, nb.parts().1) < 1e-12);
    }

    #[test]
    fn fold_moments_subtract_like_the_data() {
        let s = samples(400, true);
        let bounds = fit_box(&s).expect("box");
        let all = BernsteinMoments::accumulate(4, &bounds, &s).expect("all");
        let head = BernsteinMoments::accumulate(4, &bounds, &s[..150]).expect("head");
        let tail = BernsteinMoments::accumulate(4, &bounds, &s[150..]).expect("tail");
        let train = all.minus(&head).expect("minus");
        assert_eq!(train.count(), 250);
        let a = train.normal_equations(3).expect("a");
        let b = tail.normal_equations(3).expect("b");
        assert!(max_rel_diff(a.parts().0, b.parts().0) < 1e-11);
        assert!(max_rel_diff(a.parts().1, b.parts().1) < 1e-11);
        assert_eq!(head.plus(&tail).expect("plus").count(), 400);
    }

    #[test]
    fn mismatched_moments_and_degrees_are_refused() {
        let s = samples(50, false);
        let bounds = fit_box(&s).expect("box");
        let a = BernsteinMoments::accumulate(3, &bounds, &s).expect("a");
        let b = BernsteinMoments::accumulate(4, &bounds, &s).expect("b");
        assert!(a.minus(&b).is_err());
        assert!(a.normal_equations(4).is_err());
        assert!(a.normal_equations(0).is_err());
        assert!(BernsteinMoments::accumulate(9, &bounds, &s).is_err());
    }
}
