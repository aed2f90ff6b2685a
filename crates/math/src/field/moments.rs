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
use super::axis::{AxisModelSpec, AxisNormalEquations, MAX_AXIS_DEGREE};
use super::bernstein::{BINOMIAL, BernsteinModel, MAX_WIDE_BASIS, NormalEquations, basis};
use super::{Aabb, ErrorSample, MAX_DEGREE};
use crate::{Error, Result};

const MAX_MOMENT_BASIS: usize = MAX_WIDE_BASIS;

/// Samples added at once by [`BernsteinMoments::accumulate_with_axes`] (`add_block`).
const SAMPLE_BLOCK: usize = 4;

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

/// The reach of [`BernsteinMoments`] for orientation-aware models `bernstein:N+axis:M`
/// (`axis.rs`): the largest axis degree `M` and the largest `N + M` served.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct AxisReach {
    /// The largest axis degree `M` served.
    pub(crate) axis_degree: u32,
    /// The largest `N + M` served (the degree of the `f`–`g_k` cross moments).
    pub(crate) cross_degree: u32,
}

impl AxisReach {
    /// The reach of one spec.
    pub(crate) fn of(spec: AxisModelSpec) -> AxisReach {
        AxisReach {
            axis_degree: spec.axis_degree,
            cross_degree: spec.degree + spec.axis_degree,
        }
    }

    /// The reach of every spec of `specs` together (`None` for none).
    pub(crate) fn of_all(specs: impl IntoIterator<Item = AxisModelSpec>) -> Option<AxisReach> {
        specs
            .into_iter()
            .map(AxisReach::of)
            .reduce(|a, b| AxisReach {
                axis_degree: a.axis_degree.max(b.axis_degree),
                cross_degree: a.cross_degree.max(b.cross_degree),
            })
    }
}

/// The moments of the axis terms `a_k g_k(p)` of an orientation-aware model (module docs).
#[derive(Clone, Debug, PartialEq)]
struct AxisMoments {
    /// The largest axis degree `M` served.
    axis_degree: usize,
    /// The degree `C` of `cross`: the largest `N + M` served.
    cross_degree: usize,
    /// `Σ w a_k B_{C,a} B_{C,b} B_{C,c}`, `(C+1)³ × 3`.
    cross: Vec<f64>,
    /// `Σ w a_k a_l B_{2M,a} B_{2M,b} B_{2M,c}`, `(2M+1)³ × 6` (`kl` = xx, xy, xz, yy, yz, zz).
    gram: Vec<f64>,
    /// `Σ w a_k y_o B_{M,j} B_{M,k} B_{M,l}`, `(M+1)³ × 18` (index `6k + o`).
    rhs: Vec<f64>,
}

/// The index of the axis product `a_k a_l` in [`AxisMoments::gram`]'s width.
fn pair_index(k: usize, l: usize) -> usize {
    let (k, l) = (k.min(l), k.max(l));
    [[0, 1, 2], [1, 3, 4], [2, 4, 5]][k][l]
}

/// `cube[((a·d1 + b)·d1 + c)·W + o] += b[0][a]·b[1][b]·b[2][c]·y[o]` over a cube of side `d1`.
#[inline(always)]
fn add_outer<const W: usize>(
    cube: &mut [f64],
    d1: usize,
    b: &[[f64; MAX_MOMENT_BASIS]; 3],
    y: &[f64; W],
) {
    for (a, plane) in cube.chunks_exact_mut(d1 * d1 * W).enumerate() {
        let ba = b[0][a];
        for (bb, line) in plane.chunks_exact_mut(d1 * W).enumerate() {
            let bab = ba * b[1][bb];
            for (cell, bc) in line.chunks_exact_mut(W).zip(&b[2][..d1]) {
                let f = bab * bc;
                for (c, yo) in cell.iter_mut().zip(y) {
                    *c += f * yo;
                }
            }
        }
    }
}

/// [`add_outer`] of `K` samples, each cell's terms added one after another in sample order (the
/// same bits as `K` calls), each cell loaded and stored once.
#[inline(always)]
fn add_outer_block<const W: usize, const K: usize>(
    cube: &mut [f64],
    d1: usize,
    b: &[[[f64; MAX_MOMENT_BASIS]; 3]; K],
    y: &[[f64; W]; K],
) {
    for (a, plane) in cube.chunks_exact_mut(d1 * d1 * W).enumerate() {
        let ba: [f64; K] = std::array::from_fn(|k| b[k][0][a]);
        for (bb, line) in plane.chunks_exact_mut(d1 * W).enumerate() {
            let bab: [f64; K] = std::array::from_fn(|k| ba[k] * b[k][1][bb]);
            for (c, cell) in line.chunks_exact_mut(W).enumerate() {
                let f: [f64; K] = std::array::from_fn(|k| bab[k] * b[k][2][c]);
                for (o, x) in cell.iter_mut().enumerate() {
                    let mut sum = *x;
                    for k in 0..K {
                        sum += f[k] * y[k][o];
                    }
                    *x = sum;
                }
            }
        }
    }
}

/// The per-axis basis values of degree `n` at the normalised position of `p` in `bounds`.
#[inline(always)]
fn basis_at(n: usize, bounds: &Aabb, p: &nalgebra::Point3<f64>) -> [[f64; MAX_MOMENT_BASIS]; 3] {
    let mut b = [[0.0; MAX_MOMENT_BASIS]; 3];
    for (i, bi) in b.iter_mut().enumerate() {
        basis(
            n,
            (p[i] - bounds.min[i]) / (bounds.max[i] - bounds.min[i]),
            bi,
        );
    }
    b
}

impl AxisMoments {
    fn zeros(reach: AxisReach) -> AxisMoments {
        let (m, c) = (reach.axis_degree as usize, reach.cross_degree as usize);
        AxisMoments {
            axis_degree: m,
            cross_degree: c,
            cross: vec![0.0; (c + 1).pow(3) * 3],
            gram: vec![0.0; (2 * m + 1).pow(3) * 6],
            rhs: vec![0.0; (m + 1).pow(3) * 18],
        }
    }

    /// Adds one sample: `(C+1)³·3 + (2M+1)³·6 + (M+1)³·18` multiply-adds.
    #[inline(always)]
    fn add(&mut self, bounds: &Aabb, s: &ErrorSample) {
        let (m, c) = (self.axis_degree, self.cross_degree);
        let a = [s.a.x, s.a.y, s.a.z];
        let wa = a.map(|ak| s.w * ak);
        add_outer(&mut self.cross, c + 1, &basis_at(c, bounds, &s.p), &wa);
        let waa = [
            wa[0] * a[0],
            wa[0] * a[1],
            wa[0] * a[2],
            wa[1] * a[1],
            wa[1] * a[2],
            wa[2] * a[2],
        ];
        add_outer(
            &mut self.gram,
            2 * m + 1,
            &basis_at(2 * m, bounds, &s.p),
            &waa,
        );
        let y = s.outputs();
        let way: [f64; 18] = std::array::from_fn(|i| wa[i / 6] * y[i % 6]);
        add_outer(&mut self.rhs, m + 1, &basis_at(m, bounds, &s.p), &way);
    }

    fn combine(&self, other: &AxisMoments, sign: f64) -> Option<AxisMoments> {
        if (self.axis_degree, self.cross_degree) != (other.axis_degree, other.cross_degree) {
            return None;
        }
        let add = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x + sign * y).collect();
        Some(AxisMoments {
            axis_degree: self.axis_degree,
            cross_degree: self.cross_degree,
            cross: add(&self.cross, &other.cross),
            gram: add(&self.gram, &other.gram),
            rhs: add(&self.rhs, &other.rhs),
        })
    }
}

/// `cube` (side `big + 1`, width `width`) reduced to side `n + 1` by degree elevation (itself when
/// `n == big`).
fn at_degree(cube: &[f64], big: usize, n: usize, width: usize) -> Vec<f64> {
    if n == big {
        cube.to_vec()
    } else {
        reduce_cube(cube, big + 1, n + 1, width, &elevation(n, big))
    }
}

/// `ratio[i][j] = C(p,i) C(q,j) / C(p+q,i+j)`, row-major `(p+1) × (q+1)`.
fn product_ratios(p: usize, q: usize) -> Vec<f64> {
    let q1 = q + 1;
    let mut ratio = vec![0.0; (p + 1) * q1];
    for i in 0..=p {
        for j in 0..=q {
            ratio[i * q1 + j] = binomial(p, i) * binomial(q, j) / binomial(p + q, i + j);
        }
    }
    ratio
}

/// Writes the Gram block of the degree-`p` basis (rows from `row0`) against the degree-`q` basis
/// (columns from `col0`), and its transpose when `mirror`, gathered from `cube` (side `p + q + 1`,
/// width `width`, component `comp`): `B_{p,i} B_{q,j} = C(p,i) C(q,j) / C(p+q,i+j) · B_{p+q,i+j}`.
///
/// Column by column (the matrix is column-major), row index `(i, j, k)` by nested loops: the
/// factor `ratio(i,a)·ratio(j,b)` is formed once per line of `k`, no index is divided, and each
/// column is one slice (a block that does not fit in `gram` is left out). Every entry is the same
/// product in the same order as entry by entry, so the same bits.
#[allow(clippy::too_many_arguments)]
fn gather_block(
    gram: &mut faer::Mat<f64>,
    (row0, col0): (usize, usize),
    (p, q): (usize, usize),
    cube: &[f64],
    width: usize,
    comp: usize,
    mirror: bool,
) {
    let (p1, q1, g1) = (p + 1, q + 1, p + q + 1);
    let rows = p1 * p1 * p1;
    let cols = q1 * q1 * q1;
    if row0 + rows > gram.nrows()
        || col0 + cols > gram.ncols()
        || (mirror && (col0 + cols > gram.nrows() || row0 + rows > gram.ncols()))
        || cube.len() < g1 * g1 * g1 * width
        || comp >= width
    {
        return;
    }
    let ratio = product_ratios(p, q);
    // `ratio(k, d)` for the current `d`, contiguous in `k`.
    let mut ratio_d = [0.0; MAX_MOMENT_BASIS];
    for a in 0..q1 {
        for b in 0..q1 {
            for d in 0..q1 {
                for (k, r) in ratio_d.iter_mut().take(p1).enumerate() {
                    *r = ratio[k * q1 + d];
                }
                let c = (a * q1 + b) * q1 + d;
                let column = &mut gram.col_as_slice_mut(col0 + c)[row0..row0 + rows];
                let mut lines = column.chunks_exact_mut(p1);
                for i in 0..p1 {
                    let fa = ratio[i * q1 + a];
                    for j in 0..p1 {
                        let fab = fa * ratio[j * q1 + b];
                        let Some(line) = lines.next() else {
                            return;
                        };
                        let start = (((i + a) * g1 + (j + b)) * g1 + d) * width + comp;
                        let moments = cube[start..].iter().step_by(width);
                        for ((out, rk), m) in line.iter_mut().zip(&ratio_d).zip(moments) {
                            *out = fab * rk * m;
                        }
                    }
                }
                if mirror {
                    for r in 0..rows {
                        let v = gram[(row0 + r, col0 + c)];
                        gram[(col0 + c, row0 + r)] = v;
                    }
                }
            }
        }
    }
}

/// Weighted moments of a set of samples on a box, for Bernstein degrees up to `max_degree` and,
/// when asked for, the axis terms of orientation-aware models within an [`AxisReach`].
#[derive(Clone, Debug, PartialEq)]
pub struct BernsteinMoments {
    max_degree: usize,
    bounds: Aabb,
    /// `Σ w B_{2N,a} B_{2N,b} B_{2N,c}`, `(2N+1)³`.
    gram: Vec<f64>,
    /// `Σ w y_o B_{N,j} B_{N,k} B_{N,l}`, `(N+1)³ × 6`.
    rhs: Vec<f64>,
    /// The axis terms' moments (orientation-aware models only).
    axis: Option<AxisMoments>,
    /// Samples summed.
    count: usize,
}

impl BernsteinMoments {
    /// Sums the moments of `samples` (weights `w`) normalised over `bounds`, for degrees up to
    /// `max_degree` (1..=8).
    pub fn accumulate(max_degree: u32, bounds: &Aabb, samples: &[ErrorSample]) -> Result<Self> {
        Self::accumulate_with_axes(max_degree, None, bounds, samples)
    }

    /// [`Self::accumulate`], and with `axes` the moments of the axis terms within that reach
    /// (module docs), for the orientation-aware models `bernstein:N+axis:M` with `N ≤ max_degree`,
    /// `M ≤ axes.axis_degree`, `N + M ≤ axes.cross_degree` (each sample's axis `a`).
    pub(crate) fn accumulate_with_axes(
        max_degree: u32,
        axes: Option<AxisReach>,
        bounds: &Aabb,
        samples: &[ErrorSample],
    ) -> Result<Self> {
        if !(1..=MAX_DEGREE).contains(&max_degree) {
            return Err(Error::BadModelSpec {
                input: format!("bernstein:{max_degree}"),
                reason: "degree is not in 1..=8".into(),
            });
        }
        if let Some(r) = axes
            && (r.axis_degree > MAX_AXIS_DEGREE || r.cross_degree > 2 * MAX_DEGREE)
        {
            return Err(Error::BadModelSpec {
                input: format!("axis:{} (cross degree {})", r.axis_degree, r.cross_degree),
                reason: format!("axis degrees up to {MAX_AXIS_DEGREE} are served"),
            });
        }
        let n = max_degree as usize;
        let (n1, g1) = (n + 1, 2 * n + 1);
        let mut moments = BernsteinMoments {
            max_degree: n,
            bounds: *bounds,
            gram: vec![0.0; g1 * g1 * g1],
            rhs: vec![0.0; n1 * n1 * n1 * 6],
            axis: axes.map(AxisMoments::zeros),
            count: samples.len(),
        };
        moments.add_samples(samples);
        Ok(moments)
    }

    /// Adds every sample of `samples` to the sums (the loop of [`Self::accumulate_with_axes`]).
    /// Compiled for AVX when the processor has it: the sums are independent lanes of multiplies
    /// and adds (never fused), so the same bits as the baseline instance, in fewer instructions.
    fn add_samples(&mut self, samples: &[ErrorSample]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the processor has AVX (checked just above), the only requirement of
            // `add_samples_avx`.
            return unsafe { self.add_samples_avx(samples) };
        }
        self.add_samples_any(samples);
    }

    /// [`Self::add_samples`] compiled for AVX.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    fn add_samples_avx(&mut self, samples: &[ErrorSample]) {
        self.add_samples_any(samples);
    }

    /// [`Self::add_samples`]' loop: [`SAMPLE_BLOCK`] samples at a time, then the rest one by one.
    #[inline(always)]
    fn add_samples_any(&mut self, samples: &[ErrorSample]) {
        let mut blocks = samples.chunks_exact(SAMPLE_BLOCK);
        for block in blocks.by_ref() {
            if let Ok(block) = <&[ErrorSample; SAMPLE_BLOCK]>::try_from(block) {
                self.add_block(block);
            }
        }
        for s in blocks.remainder() {
            self.add_block(std::array::from_ref(s));
        }
    }

    /// Adds the samples of `block`: every sum takes their terms one after another in sample order
    /// (the same bits as one sample at a time), loaded and stored once per block.
    #[inline(always)]
    fn add_block<const K: usize>(&mut self, block: &[ErrorSample; K]) {
        let n = self.max_degree;
        let (n1, g1) = (n + 1, 2 * n + 1);
        let bounds = self.bounds;
        let mut wide = [[[0.0; MAX_MOMENT_BASIS]; 3]; K];
        let mut narrow = [[[0.0; MAX_MOMENT_BASIS]; 3]; K];
        for ((s, wide), narrow) in block.iter().zip(&mut wide).zip(&mut narrow) {
            for i in 0..3 {
                let u = (s.p[i] - bounds.min[i]) / (bounds.max[i] - bounds.min[i]);
                basis(2 * n, u, &mut wide[i]);
                basis(n, u, &mut narrow[i]);
            }
        }
        for (a, plane) in self.gram.chunks_exact_mut(g1 * g1).enumerate() {
            let wa: [f64; K] = std::array::from_fn(|k| block[k].w * wide[k][0][a]);
            for (b, line) in plane.chunks_exact_mut(g1).enumerate() {
                let wab: [f64; K] = std::array::from_fn(|k| wa[k] * wide[k][1][b]);
                for (c, v) in line.iter_mut().enumerate() {
                    let mut sum = *v;
                    for k in 0..K {
                        sum += wab[k] * wide[k][2][c];
                    }
                    *v = sum;
                }
            }
        }
        let y: [[f64; 6]; K] = std::array::from_fn(|k| block[k].outputs().map(|v| v * block[k].w));
        add_outer_block(&mut self.rhs, n1, &narrow, &y);
        if let Some(axis) = self.axis.as_mut() {
            for s in block {
                axis.add(&bounds, s);
            }
        }
    }

    /// The largest degree these moments serve.
    pub fn max_degree(&self) -> u32 {
        self.max_degree as u32
    }

    /// Samples summed.
    pub fn count(&self) -> usize {
        self.count
    }

    /// `self − other` (same degree, reach and box; the training moments of a fold).
    pub fn minus(&self, other: &BernsteinMoments) -> Result<BernsteinMoments> {
        self.combine(other, -1.0)
    }

    /// `self + other` (same degree, reach and box).
    pub fn plus(&self, other: &BernsteinMoments) -> Result<BernsteinMoments> {
        self.combine(other, 1.0)
    }

    fn combine(&self, other: &BernsteinMoments, sign: f64) -> Result<BernsteinMoments> {
        let mismatch = || Error::InvalidModel {
            reason: "moments of different degrees or boxes cannot be combined".into(),
        };
        if self.max_degree != other.max_degree || self.bounds != other.bounds {
            return Err(mismatch());
        }
        let axis = match (&self.axis, &other.axis) {
            (None, None) => None,
            (Some(a), Some(b)) => Some(a.combine(b, sign).ok_or_else(mismatch)?),
            _ => return Err(mismatch()),
        };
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
            axis,
            count,
        })
    }

    /// Fits a Bernstein model of degree `degree ≤ max_degree` on the moments' box: the same
    /// regularised system as [`BernsteinModel::fit`], built from the moments.
    pub fn fit(&self, degree: u32, options: &FitOptions) -> Result<BernsteinModel> {
        self.normal_equations(degree)?.solve(&self.bounds, options)
    }

    /// Checks `1 ≤ degree ≤ max_degree`.
    fn check_degree(&self, degree: u32, input: impl FnOnce() -> String) -> Result<usize> {
        let n = degree as usize;
        if n == 0 || n > self.max_degree {
            return Err(Error::BadModelSpec {
                input: input(),
                reason: format!("moments serve degrees 1..={}", self.max_degree),
            });
        }
        Ok(n)
    }

    /// The normal equations `AᵀWA`, `AᵀWY` of degree `degree ≤ max_degree`.
    pub(crate) fn normal_equations(&self, degree: u32) -> Result<NormalEquations> {
        let n = self.check_degree(degree, || format!("bernstein:{degree}"))?;
        let big = self.max_degree;
        let moments = at_degree(&self.gram, 2 * big, 2 * n, 1);
        let rhs = at_degree(&self.rhs, big, n, 6);
        let m = (n + 1).pow(3);
        let mut gram = faer::Mat::<f64>::zeros(m, m);
        gather_block(&mut gram, (0, 0), (n, n), &moments, 1, 0, false);
        let rhs = faer::Mat::<f64>::from_fn(m, 6, |r, o| rhs[r * 6 + o]);
        Ok(NormalEquations::from_parts(degree, gram, rhs, self.count))
    }

    /// The normal equations of the orientation-aware model `spec` (`axis.rs`: the basis of `f`,
    /// then `a_x`, `a_y`, `a_z` times that of `g`), gathered from the moments; refused when
    /// `spec` is beyond the degree or the [`AxisReach`] the moments were accumulated for.
    pub(crate) fn axis_normal_equations(&self, spec: AxisModelSpec) -> Result<AxisNormalEquations> {
        let n = self.check_degree(spec.degree, || spec.to_string())?;
        let axis = self
            .axis
            .as_ref()
            .filter(|a| {
                spec.axis_degree as usize <= a.axis_degree
                    && (spec.degree + spec.axis_degree) as usize <= a.cross_degree
            })
            .ok_or_else(|| Error::BadModelSpec {
                input: spec.to_string(),
                reason: "the moments were not accumulated for these axis terms".into(),
            })?;
        let m = spec.axis_degree as usize;
        let big = self.max_degree;
        let (pn, pm) = ((n + 1).pow(3), (m + 1).pow(3));
        let size = spec.parameter_count();
        let mut gram = faer::Mat::<f64>::zeros(size, size);
        let ff = at_degree(&self.gram, 2 * big, 2 * n, 1);
        gather_block(&mut gram, (0, 0), (n, n), &ff, 1, 0, false);
        let cross = at_degree(&axis.cross, axis.cross_degree, n + m, 3);
        let gg = at_degree(&axis.gram, 2 * axis.axis_degree, 2 * m, 6);
        for k in 0..3 {
            let gk = pn + k * pm;
            gather_block(&mut gram, (0, gk), (n, m), &cross, 3, k, true);
            for l in k..3 {
                let at = (gk, pn + l * pm);
                gather_block(&mut gram, at, (m, m), &gg, 6, pair_index(k, l), l != k);
            }
        }
        let rf = at_degree(&self.rhs, big, n, 6);
        let rg = at_degree(&axis.rhs, axis.axis_degree, m, 18);
        let rhs = faer::Mat::<f64>::from_fn(size, 6, |r, o| {
            if r < pn {
                rf[r * 6 + o]
            } else {
                let (k, j) = ((r - pn) / pm, (r - pn) % pm);
                rg[j * 18 + k * 6 + o]
            }
        });
        Ok(AxisNormalEquations::from_sums(spec, gram, rhs, self.count))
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

    /// Orientation-aware samples with weights 1..3.
    fn axis_samples(n: usize, seed: u64) -> Vec<ErrorSample> {
        use crate::field::test_fields::{axis_samples, oriented};
        let mut s = axis_samples(n, seed, 40.0, 0.05, oriented);
        for (i, x) in s.iter_mut().enumerate() {
            x.w = (1 + i % 3) as f64;
        }
        s
    }

    #[test]
    fn axis_moments_give_the_dense_axis_normal_equations() {
        let s = axis_samples(600, 31);
        let bounds = fit_box(&s).expect("box");
        let specs: Vec<AxisModelSpec> = [(1, 0), (2, 1), (3, 1), (4, 2), (6, 2), (3, 4)]
            .into_iter()
            .map(|(degree, axis_degree)| AxisModelSpec {
                degree,
                axis_degree,
            })
            .collect();
        // Each spec from moments of its own degrees, and all from one pass at their joint reach
        // (degree elevation).
        let reach = AxisReach::of_all(specs.iter().copied());
        let shared = BernsteinMoments::accumulate_with_axes(6, reach, &bounds, &s).expect("all");
        for spec in specs {
            let own = AxisReach::of(spec);
            let alone = BernsteinMoments::accumulate_with_axes(spec.degree, Some(own), &bounds, &s)
                .expect("own");
            let dense = AxisNormalEquations::accumulate(spec, &bounds, s.iter());
            let (g, r) = dense.parts();
            for moments in [&alone, &shared] {
                let from_moments = moments.axis_normal_equations(spec).expect("normal");
                let (gm, rm) = from_moments.parts();
                assert!(max_rel_diff(g, gm) < 1e-11, "gram, {spec}");
                assert!(max_rel_diff(r, rm) < 1e-11, "rhs, {spec}");
            }
        }
        // Beyond the reach: refused.
        let narrow = BernsteinMoments::accumulate_with_axes(
            4,
            Some(AxisReach {
                axis_degree: 1,
                cross_degree: 5,
            }),
            &bounds,
            &s,
        )
        .expect("narrow");
        for (degree, axis_degree) in [(4, 2), (5, 1), (3, 3)] {
            let spec = AxisModelSpec {
                degree,
                axis_degree,
            };
            assert!(narrow.axis_normal_equations(spec).is_err(), "{spec}");
        }
        assert!(
            narrow
                .axis_normal_equations(AxisModelSpec {
                    degree: 4,
                    axis_degree: 1
                })
                .is_ok()
        );
        let plain = BernsteinMoments::accumulate(4, &bounds, &s).expect("plain");
        assert!(
            plain
                .axis_normal_equations(AxisModelSpec {
                    degree: 2,
                    axis_degree: 0
                })
                .is_err()
        );
        assert!(plain.minus(&narrow).is_err());
    }

    #[test]
    fn axis_fold_moments_subtract_like_the_data() {
        let s = axis_samples(500, 32);
        let bounds = fit_box(&s).expect("box");
        let spec = AxisModelSpec {
            degree: 3,
            axis_degree: 2,
        };
        let reach = Some(AxisReach::of(spec));
        let acc = |x: &[ErrorSample]| {
            BernsteinMoments::accumulate_with_axes(4, reach, &bounds, x).expect("moments")
        };
        let train = acc(&s).minus(&acc(&s[..170])).expect("minus");
        let a = train.axis_normal_equations(spec).expect("a");
        let b = acc(&s[170..]).axis_normal_equations(spec).expect("b");
        assert!(max_rel_diff(a.parts().0, b.parts().0) < 1e-11);
        assert!(max_rel_diff(a.parts().1, b.parts().1) < 1e-11);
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
