//! Tensor-product Bernstein polynomial error fields (`method.md` [27-29]).
//!
//! Each axis is normalised over the box of the fit data, `x̄ = (x − x_min)/(x_max − x_min)`, and
//! the six outputs share one basis `B_{N,j}(x̄) B_{N,k}(ȳ) B_{N,l}(z̄)`, `j, k, l = 0..N`, with
//! coefficient index `(j·(N+1) + k)·(N+1) + l`.
//!
//! # Least squares: normal equations, from moments
//! The fit minimises `‖A c − Y‖² + λ_s ‖D c‖² + λ_r ‖c‖²` (rows weighted by `ErrorSample::w`) for
//! all six columns of `Y` at once. `AᵀWA` and `AᵀWY` are built from one pass of weighted moments
//! ([`super::moments`]: `(2N+1)³ + 6(N+1)³` multiply-adds per sample), so memory stays
//! `O((N+1)⁶)` whatever the number of samples; a dense block-by-block accumulation remains as the
//! tests' reference. We factorise the
//! `(N+1)³`-square system once by Cholesky for all six outputs. Normal equations square the
//! condition number, which a QR would not; we accept that because (a) the Bernstein basis on
//! `[0, 1]` is far better conditioned than monomials, (b) the smoothness penalty bounds the
//! smallest eigenvalue away from zero where data are sparse, and (c) sums of normal matrices
//! make cross-validation cheap: the training system of a fold is `total − fold block`, so the
//! design matrix is built once per degree (see [`crate::field::cv`]). Tests check that a
//! polynomial of the model's own degree is reproduced to 1e-9.
//!
//! # Regularisation
//! `D` stacks the third differences of the coefficient net along x, y and z. Bernstein coefficients
//! form a control net that follows the function, so the penalty asks a corner with no data to
//! continue the net's quadratic trend instead of swinging wildly, and it does not penalise
//! quadratic fields at all (degrees 1 and 2 are therefore unpenalised; second differences would
//! bias a true quadratic, which cross-validation showed as a 2 % worse orientation score).
//! Its weight is relative (`λ_s = smoothing · trace(AᵀA)/trace(DᵀD)`, see [`FitOptions`]), hence
//! independent of sample count and units. A tiny ridge keeps the system definite when an axis
//! holds no spread at all.
//!
//! # Degenerate axes
//! An axis whose fit data span less than [`MIN_AXIS_WIDTH_MM`] is widened to that width around its
//! centre, so normalisation never divides by zero; the penalty and the ridge then fix the
//! polynomial along that axis.

use faer::{Mat, Side};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::{Aabb, ErrorField, ErrorSample, FitOptions, MAX_DEGREE, ModelSpec};
use crate::{Error, Result};

/// An axis of the fit box narrower than this (mm) is widened to it around its centre.
pub const MIN_AXIS_WIDTH_MM: f64 = 1.0;

/// Order of the differences of the coefficient net that the smoothness penalty takes (module docs).
pub(crate) const PENALTY_ORDER: usize = 3;

/// Rows of the design matrix built at a time while accumulating dense normal equations (the
/// reference fits of the tests and the joint fit of `axis_joint.rs`).
pub(crate) const BLOCK_ROWS: usize = 512;

pub(crate) const MAX_BASIS: usize = MAX_DEGREE as usize + 1;

/// Basis functions of the degree-`2N` products the moment fit uses ([`super::moments`]).
pub(crate) const MAX_WIDE_BASIS: usize = 2 * MAX_DEGREE as usize + 1;

/// Binomial coefficients `C(n, k)` for `n ≤ 16` (exact in `f64`).
pub(crate) const BINOMIAL: [[f64; MAX_WIDE_BASIS]; MAX_WIDE_BASIS] = {
    let mut t = [[0.0; MAX_WIDE_BASIS]; MAX_WIDE_BASIS];
    let mut n = 0;
    while n < MAX_WIDE_BASIS {
        t[n][0] = 1.0;
        let mut k = 1;
        while k <= n {
            t[n][k] = t[n - 1][k - 1] + if k < n { t[n - 1][k] } else { 0.0 };
            k += 1;
        }
        n += 1;
    }
    t
};

/// The Bernstein basis `B_{n,k}(u) = C(n,k) (1−u)^(n−k) u^k`, `k = 0..n`, into `out[..=n]`
/// (`n < K ≤ 17`).
#[inline]
pub(crate) fn basis<const K: usize>(n: usize, u: f64, out: &mut [f64; K]) {
    let mut up = [1.0; K];
    let mut vp = [1.0; K];
    for k in 1..=n {
        up[k] = up[k - 1] * u;
        vp[k] = vp[k - 1] * (1.0 - u);
    }
    for k in 0..=n {
        out[k] = BINOMIAL[n][k] * vp[n - k] * up[k];
    }
}

/// `Σ_{j,k,l} b[0][j]·b[1][k]·b[2][l]·c_{jkl}` over the `n1³` sextuples of `coef` (index
/// `(j·n1 + k)·n1 + l`, `1 ≤ n1 ≤ MAX_BASIS`; a shorter `coef` contributes only its whole lines,
/// which the models' constructors rule out): the evaluation of a tensor-product Bernstein field
/// once the per-axis basis values `b` are known.
///
/// One axis at a time: the `z` sums of every line of the net, then the `y` sums, then the `x` sum
/// (`6·(n1³ + n1² + n1)` multiply-adds), each a short chain of adds that the processor overlaps,
/// with every loop bound a compile-time constant (one instance per degree: no bounds checks, fully
/// unrolled). The six outputs are independent lanes of the same arithmetic, so the AVX instance
/// (taken when the processor has AVX; multiplies and adds only, never fused) gives the same bits
/// as the baseline one.
#[inline]
pub(crate) fn tensor_sum(n1: usize, b: &[[f64; MAX_BASIS]; 3], coef: &[[f64; 6]]) -> [f64; 6] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the processor has AVX (checked just above), the only requirement of
        // `tensor_sum_avx`.
        return unsafe { tensor_sum_avx(n1, b, coef) };
    }
    tensor_sum_any(n1, b, coef)
}

/// [`tensor_sum`] compiled for AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn tensor_sum_avx(n1: usize, b: &[[f64; MAX_BASIS]; 3], coef: &[[f64; 6]]) -> [f64; 6] {
    tensor_sum_any(n1, b, coef)
}

/// [`tensor_sum`] for any `n1`, by its fixed-size instance.
#[inline(always)]
fn tensor_sum_any(n1: usize, b: &[[f64; MAX_BASIS]; 3], coef: &[[f64; 6]]) -> [f64; 6] {
    match n1 {
        1 => tensor_sum_fixed::<1>(b, coef),
        2 => tensor_sum_fixed::<2>(b, coef),
        3 => tensor_sum_fixed::<3>(b, coef),
        4 => tensor_sum_fixed::<4>(b, coef),
        5 => tensor_sum_fixed::<5>(b, coef),
        6 => tensor_sum_fixed::<6>(b, coef),
        7 => tensor_sum_fixed::<7>(b, coef),
        8 => tensor_sum_fixed::<8>(b, coef),
        _ => tensor_sum_fixed::<MAX_BASIS>(b, coef),
    }
}

/// `out[o] += w · x[o]` for the six outputs.
#[inline(always)]
fn add_scaled(out: &mut [f64; 6], w: f64, x: &[f64; 6]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o += w * v;
    }
}

/// [`tensor_sum`] with `n1 = N1` known at compile time.
#[inline(always)]
fn tensor_sum_fixed<const N1: usize>(b: &[[f64; MAX_BASIS]; 3], coef: &[[f64; 6]]) -> [f64; 6] {
    let (lines, _) = coef.as_chunks::<N1>();
    let (planes, _) = lines.as_chunks::<N1>();
    let (Some(bx), Some(by), Some(bz)) = (b[0].get(..N1), b[1].get(..N1), b[2].get(..N1)) else {
        return [0.0; 6];
    };
    let mut out = [0.0; 6];
    for (plane, &wx) in planes.iter().zip(bx) {
        let mut sx = [0.0; 6];
        // The lines two at a time ([`line_pair_sums`]), then an odd one alone; `sx` takes them
        // in their order.
        let (pairs, odd) = plane.as_chunks::<2>();
        for ([a, b], wy) in pairs.iter().zip(by.chunks_exact(2)) {
            let (sa, sb) = line_pair_sums(a, b, bz);
            add_scaled(&mut sx, wy[0], &sa);
            add_scaled(&mut sx, wy[1], &sb);
        }
        if let (Some(line), Some(&wy)) = (odd.first(), by.last()) {
            let mut sy = [0.0; 6];
            for (c, &wz) in line.iter().zip(bz) {
                add_scaled(&mut sy, wz, c);
            }
            add_scaled(&mut sx, wy, &sy);
        }
        add_scaled(&mut out, wx, &sx);
    }
    out
}

/// The `z` sums `Σ_l wz_l·c_l` of two lines of the net at once, each output's products added in
/// `l` order from 0 (the same bits as one line at a time): outputs 0-3 of each line as a group of
/// four, outputs 4-5 of both lines as a third, so that four-wide registers carry no idle lanes
/// (a line alone needs a four-wide and a two-wide operation per coefficient, a pair three
/// four-wide ones instead of four).
#[inline(always)]
fn line_pair_sums<const N1: usize>(
    a: &[[f64; 6]; N1],
    b: &[[f64; 6]; N1],
    bz: &[f64],
) -> ([f64; 6], [f64; 6]) {
    let (mut sa, mut sb, mut rest) = ([0.0; 4], [0.0; 4], [0.0; 4]);
    for ((ca, cb), &w) in a.iter().zip(b).zip(bz) {
        for i in 0..4 {
            sa[i] += w * ca[i];
            sb[i] += w * cb[i];
        }
        let r = [ca[4], ca[5], cb[4], cb[5]];
        for (s, v) in rest.iter_mut().zip(r) {
            *s += w * v;
        }
    }
    (
        [sa[0], sa[1], sa[2], sa[3], rest[0], rest[1]],
        [sb[0], sb[1], sb[2], sb[3], rest[2], rest[3]],
    )
}

/// [`basis`] with `n = N1 − 1` known at compile time, into `out[..N1]`: the same products in the
/// same order (so the same bits), without bounds checks.
#[inline(always)]
fn basis_fixed<const N1: usize>(u: f64, out: &mut [f64; MAX_BASIS]) {
    let mut up = [1.0; N1];
    let mut vp = [1.0; N1];
    for k in 1..N1 {
        up[k] = up[k - 1] * u;
        vp[k] = vp[k - 1] * (1.0 - u);
    }
    let row = &BINOMIAL[N1 - 1];
    for k in 0..N1 {
        out[k] = row[k] * vp[N1 - 1 - k] * up[k];
    }
}

/// The tensor-product Bernstein field of `n1 − 1`'th degree at normalised coordinates `u`:
/// [`basis`] of each axis, then [`tensor_sum`], in one fixed-size instance per degree (compiled
/// for AVX when the processor has it, like [`tensor_sum`]; the same bits as the two calls).
#[inline]
pub(crate) fn eval_tensor(n1: usize, u: [f64; 3], coef: &[[f64; 6]]) -> [f64; 6] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the processor has AVX (checked just above), the only requirement of
        // `eval_tensor_avx`.
        return unsafe { eval_tensor_avx(n1, u, coef) };
    }
    eval_tensor_any(n1, u, coef)
}

/// [`eval_tensor`] compiled for AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn eval_tensor_avx(n1: usize, u: [f64; 3], coef: &[[f64; 6]]) -> [f64; 6] {
    eval_tensor_any(n1, u, coef)
}

/// [`eval_tensor`] for any `n1`, by its fixed-size instance.
#[inline(always)]
fn eval_tensor_any(n1: usize, u: [f64; 3], coef: &[[f64; 6]]) -> [f64; 6] {
    match n1 {
        1 => eval_tensor_fixed::<1>(u, coef),
        2 => eval_tensor_fixed::<2>(u, coef),
        3 => eval_tensor_fixed::<3>(u, coef),
        4 => eval_tensor_fixed::<4>(u, coef),
        5 => eval_tensor_fixed::<5>(u, coef),
        6 => eval_tensor_fixed::<6>(u, coef),
        7 => eval_tensor_fixed::<7>(u, coef),
        8 => eval_tensor_fixed::<8>(u, coef),
        _ => eval_tensor_fixed::<MAX_BASIS>(u, coef),
    }
}

/// [`eval_tensor`] with `n1 = N1` known at compile time.
#[inline(always)]
fn eval_tensor_fixed<const N1: usize>(u: [f64; 3], coef: &[[f64; 6]]) -> [f64; 6] {
    let mut b = [[0.0; MAX_BASIS]; 3];
    for (bi, ui) in b.iter_mut().zip(u) {
        basis_fixed::<N1>(ui, bi);
    }
    tensor_sum_fixed::<N1>(&b, coef)
}

/// The orientation-aware field `f(p) + Σ_k a_k g_k(p)` of [`super::axis`] from its coefficients
/// (`(N+1)³` of `f`, then `(M+1)³` of each `g_k`, `k = x, y, z`) at `p` (box `bounds`) and axis
/// `a`: [`tensor_sum`] of each part. Allocation-free.
pub(crate) fn eval_with_axis(
    degree: u32,
    axis_degree: u32,
    bounds: &Aabb,
    coef: &[[f64; 6]],
    p: &Point3<f64>,
    a: &Vector3<f64>,
) -> [f64; 6] {
    let (n, m) = (degree as usize, axis_degree as usize);
    let mut bn = [[0.0; MAX_BASIS]; 3];
    let mut bm = [[0.0; MAX_BASIS]; 3];
    for (i, (bni, bmi)) in bn.iter_mut().zip(bm.iter_mut()).enumerate() {
        let u = (p[i] - bounds.min[i]) / (bounds.max[i] - bounds.min[i]);
        basis(n, u, bni);
        basis(m, u, bmi);
    }
    let (f, g) = coef.split_at((n + 1).pow(3).min(coef.len()));
    let mut out = tensor_sum(n + 1, &bn, f);
    for (ak, gk) in [a.x, a.y, a.z].iter().zip(g.chunks_exact((m + 1).pow(3))) {
        add_scaled(&mut out, *ak, &tensor_sum(m + 1, &bm, gk));
    }
    out
}

/// A Bernstein polynomial field: degree, box, and `(N+1)³` coefficient sextuples.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "BernsteinFile", into = "BernsteinFile")]
pub struct BernsteinModel {
    degree: u32,
    bounds: Aabb,
    /// `[e_x, e_y, e_z, r_x, r_y, r_z]` per basis function.
    coef: Vec<[f64; 6]>,
}

/// The calibration file's form of a Bernstein model.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct BernsteinFile {
    degree: u32,
    #[serde(rename = "box")]
    bounds: Aabb,
    /// Position-error coefficients (mm), `(N+1)³` triples.
    position: Vec<[f64; 3]>,
    /// Rotation-error coefficients (rad), `(N+1)³` triples.
    rotation: Vec<[f64; 3]>,
}

impl TryFrom<BernsteinFile> for BernsteinModel {
    type Error = Error;

    fn try_from(f: BernsteinFile) -> Result<Self> {
        let need = coefficient_count(f.degree).ok_or_else(|| Error::InvalidModel {
            reason: format!("bernstein degree {} is not in 1..=8", f.degree),
        })?;
        for (what, len) in [
            ("position", f.position.len()),
            ("rotation", f.rotation.len()),
        ] {
            if len != need {
                return Err(Error::InvalidModel {
                    reason: format!(
                        "a bernstein model of degree {} needs (N+1)³ = {need} {what} coefficients, found {len}",
                        f.degree
                    ),
                });
            }
        }
        let coef = join_outputs(&f.position, &f.rotation);
        BernsteinModel::from_coefficients(f.degree, f.bounds, coef)
    }
}

impl From<BernsteinModel> for BernsteinFile {
    fn from(m: BernsteinModel) -> Self {
        let (position, rotation) = split_outputs(&m.coef);
        BernsteinFile {
            degree: m.degree,
            bounds: m.bounds,
            position,
            rotation,
        }
    }
}

/// Refuses an empty or non-finite box and non-finite coefficients of a `kind` model.
pub(crate) fn check_box_and_coefficients(
    bounds: &Aabb,
    coef: &[[f64; 6]],
    kind: &'static str,
) -> Result<()> {
    if !bounds.is_valid() || bounds.widths().iter().any(|w| *w <= 0.0) {
        return Err(Error::InvalidModel {
            reason: format!("{kind} box {bounds:?} is empty or not finite"),
        });
    }
    if coef.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Error::NonFinite {
            what: match kind {
                "bernstein" => "bernstein coefficients",
                _ => "axis model coefficients",
            },
        });
    }
    Ok(())
}

/// Sextuples `[e_x, e_y, e_z, r_x, r_y, r_z]` from the file's position and rotation triples.
pub(crate) fn join_outputs(position: &[[f64; 3]], rotation: &[[f64; 3]]) -> Vec<[f64; 6]> {
    position
        .iter()
        .zip(rotation)
        .map(|(p, r)| [p[0], p[1], p[2], r[0], r[1], r[2]])
        .collect()
}

/// The file's position and rotation triples of sextuples (inverse of [`join_outputs`]).
pub(crate) fn split_outputs(coef: &[[f64; 6]]) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    (
        coef.iter().map(|c| [c[0], c[1], c[2]]).collect(),
        coef.iter().map(|c| [c[3], c[4], c[5]]).collect(),
    )
}

/// `(N+1)³` for a valid degree.
fn coefficient_count(degree: u32) -> Option<usize> {
    (1..=MAX_DEGREE)
        .contains(&degree)
        .then(|| (degree as usize + 1).pow(3))
}

/// The box used to normalise a fit: the data's box with narrow axes widened (see the module docs).
pub(crate) fn fit_box(samples: &[ErrorSample]) -> Result<Aabb> {
    let mut b = Aabb::from_points(samples.iter().map(|s| &s.p)).ok_or(Error::TooFewSamples {
        what: "error field",
        need: 1,
        got: 0,
    })?;
    for i in 0..3 {
        if b.max[i] - b.min[i] < MIN_AXIS_WIDTH_MM {
            let c = 0.5 * (b.min[i] + b.max[i]);
            b.min[i] = c - 0.5 * MIN_AXIS_WIDTH_MM;
            b.max[i] = c + 0.5 * MIN_AXIS_WIDTH_MM;
        }
    }
    Ok(b)
}

impl BernsteinModel {
    /// Fits a degree-`degree` field to `samples` by regularised least squares (module docs).
    pub fn fit(degree: u32, samples: &[ErrorSample], options: &FitOptions) -> Result<Self> {
        let bounds = fit_box(samples)?;
        super::moments::BernsteinMoments::accumulate(degree, &bounds, samples)?.fit(degree, options)
    }

    /// Builds a model from its coefficients (`[e_x, e_y, e_z, r_x, r_y, r_z]` per basis function,
    /// index `(j·(N+1) + k)·(N+1) + l`), checking degree, count, box and finiteness.
    pub fn from_coefficients(degree: u32, bounds: Aabb, coef: Vec<[f64; 6]>) -> Result<Self> {
        let need = coefficient_count(degree).ok_or_else(|| Error::InvalidModel {
            reason: format!("bernstein degree {degree} is not in 1..=8"),
        })?;
        if coef.len() != need {
            return Err(Error::InvalidModel {
                reason: format!(
                    "a bernstein model of degree {degree} needs {need} coefficients, found {}",
                    coef.len()
                ),
            });
        }
        check_box_and_coefficients(&bounds, &coef, "bernstein")?;
        Ok(BernsteinModel {
            degree,
            bounds,
            coef,
        })
    }

    /// The degree `N`.
    pub fn degree(&self) -> u32 {
        self.degree
    }

    /// The coefficients, `(N+1)³` sextuples `[e_x, e_y, e_z, r_x, r_y, r_z]`.
    pub fn coefficients(&self) -> &[[f64; 6]] {
        &self.coef
    }

    /// `(N+1)³`.
    pub fn coefficient_count(&self) -> usize {
        self.coef.len()
    }
}

impl ErrorField for BernsteinModel {
    fn bounds(&self) -> &Aabb {
        &self.bounds
    }

    fn eval_unbounded(&self, p: &Point3<f64>) -> [f64; 6] {
        let mut u = [0.0; 3];
        for (i, ui) in u.iter_mut().enumerate() {
            *ui = (p[i] - self.bounds.min[i]) / (self.bounds.max[i] - self.bounds.min[i]);
        }
        // `coef` has exactly (n+1)³ entries (checked at construction).
        eval_tensor(self.degree as usize + 1, u, &self.coef)
    }

    fn spec(&self) -> ModelSpec {
        ModelSpec::Bernstein {
            degree: self.degree,
        }
    }
}

/// The normal equations `AᵀA`, `AᵀY` of a set of samples for one degree and box.
#[derive(Clone, Debug)]
pub(crate) struct NormalEquations {
    degree: u32,
    /// `AᵀA`, `m × m`, `m = (N+1)³`.
    gram: Mat<f64>,
    /// `AᵀY`, `m × 6`.
    rhs: Mat<f64>,
    /// Number of samples summed.
    n: usize,
}

impl NormalEquations {
    /// Sums the normal equations of `samples` densely, row by row (blocked; module docs): the
    /// reference the moment accumulation ([`super::moments`]) is tested against.
    #[cfg(test)]
    pub(crate) fn accumulate(degree: u32, bounds: &Aabb, samples: &[ErrorSample]) -> Result<Self> {
        use faer::linalg::matmul::matmul;
        use faer::{Accum, MatRef, Par};
        let m = coefficient_count(degree).ok_or_else(|| Error::BadModelSpec {
            input: format!("bernstein:{degree}"),
            reason: "degree is not in 1..=8".into(),
        })?;
        let n = degree as usize;
        let n1 = n + 1;
        let mut gram = Mat::<f64>::zeros(m, m);
        let mut rhs = Mat::<f64>::zeros(m, 6);
        let mut a = vec![0.0; BLOCK_ROWS * m];
        let mut y = vec![0.0; BLOCK_ROWS * 6];
        for block in samples.chunks(BLOCK_ROWS) {
            let rows = block.len();
            for (s, (arow, yrow)) in block
                .iter()
                .zip(a.chunks_exact_mut(m).zip(y.chunks_exact_mut(6)))
            {
                let mut b = [[0.0; MAX_BASIS]; 3];
                for (i, bi) in b.iter_mut().enumerate() {
                    let u = (s.p[i] - bounds.min[i]) / (bounds.max[i] - bounds.min[i]);
                    basis(n, u, bi);
                }
                // Weighted least squares: each row scaled by √w (`ErrorSample::w`).
                let sw = s.w.sqrt();
                for (idx, v) in arow.iter_mut().enumerate() {
                    let (j, k, l) = (idx / (n1 * n1), (idx / n1) % n1, idx % n1);
                    *v = sw * b[0][j] * b[1][k] * b[2][l];
                }
                for (y, o) in yrow.iter_mut().zip(s.outputs()) {
                    *y = sw * o;
                }
            }
            let ab = MatRef::from_row_major_slice(&a[..rows * m], rows, m);
            let yb = MatRef::from_row_major_slice(&y[..rows * 6], rows, 6);
            matmul(gram.as_mut(), Accum::Add, ab.transpose(), ab, 1.0, Par::Seq);
            matmul(rhs.as_mut(), Accum::Add, ab.transpose(), yb, 1.0, Par::Seq);
        }
        Ok(NormalEquations {
            degree,
            gram,
            rhs,
            n: samples.len(),
        })
    }

    /// Normal equations from their parts (`gram` `m × m`, `rhs` `m × 6`, `m = (N+1)³`).
    pub(crate) fn from_parts(degree: u32, gram: Mat<f64>, rhs: Mat<f64>, n: usize) -> Self {
        NormalEquations {
            degree,
            gram,
            rhs,
            n,
        }
    }

    /// `AᵀA` and `AᵀY`.
    #[cfg(test)]
    pub(crate) fn parts(&self) -> (&Mat<f64>, &Mat<f64>) {
        (&self.gram, &self.rhs)
    }

    /// Solves the regularised system for the coefficients of a model on `bounds`.
    pub(crate) fn solve(&self, bounds: &Aabb, options: &FitOptions) -> Result<BernsteinModel> {
        if self.n == 0 {
            return Err(Error::TooFewSamples {
                what: "bernstein fit",
                need: 1,
                got: 0,
            });
        }
        if !(options.smoothing >= 0.0 && options.smoothing.is_finite()) {
            return Err(Error::BadOption {
                what: "smoothing",
                value: options.smoothing,
            });
        }
        if !(options.ridge >= 0.0 && options.ridge.is_finite()) {
            return Err(Error::BadOption {
                what: "ridge",
                value: options.ridge,
            });
        }
        let m = self.gram.nrows();
        let n1 = self.degree as usize + 1;
        let trace: f64 = (0..m).map(|i| self.gram[(i, i)]).sum();
        let mut h = self.gram.clone();
        if options.smoothing > 0.0 && n1 > PENALTY_ORDER {
            let k = difference_gram(n1);
            let tr_k: f64 = (0..n1).map(|i| k[i * n1 + i]).sum();
            // trace(P) for P = K⊗I⊗I + I⊗K⊗I + I⊗I⊗K.
            let tr_p = 3.0 * tr_k * (n1 * n1) as f64;
            let lambda = options.smoothing * trace / tr_p;
            add_penalty(&mut h, &k, n1, lambda);
        }
        let ridge = options.ridge * trace / m as f64;
        for i in 0..m {
            h[(i, i)] += ridge;
        }
        let llt = h.llt(Side::Lower).map_err(|_| Error::Singular {
            what: "the bernstein fit",
        })?;
        let c = faer::linalg::solvers::Solve::solve(&llt, self.rhs.as_ref());
        let coef: Vec<[f64; 6]> = (0..m)
            .map(|i| {
                [
                    c[(i, 0)],
                    c[(i, 1)],
                    c[(i, 2)],
                    c[(i, 3)],
                    c[(i, 4)],
                    c[(i, 5)],
                ]
            })
            .collect();
        if coef.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::Singular {
                what: "the bernstein fit",
            });
        }
        BernsteinModel::from_coefficients(self.degree, *bounds, coef)
    }
}

/// `K = DᵀD` for the difference operator of order [`PENALTY_ORDER`] on `n1` points (row-major
/// `n1 × n1`; zero when `n1 ≤ PENALTY_ORDER`).
pub(crate) fn difference_gram(n1: usize) -> Vec<f64> {
    // Coefficients of the forward difference of order d: (−1)^(d−i) C(d, i).
    let d = PENALTY_ORDER;
    let w: Vec<f64> = (0..=d)
        .map(|i| {
            if (d - i).is_multiple_of(2) {
                BINOMIAL[d][i]
            } else {
                -BINOMIAL[d][i]
            }
        })
        .collect();
    let mut k = vec![0.0; n1 * n1];
    for r in 0..n1.saturating_sub(d) {
        for (i, a) in w.iter().enumerate() {
            for (j, b) in w.iter().enumerate() {
                k[(r + i) * n1 + r + j] += a * b;
            }
        }
    }
    k
}

/// `h += λ (K⊗I⊗I + I⊗K⊗I + I⊗I⊗K)` for coefficient index `(j·n1 + k)·n1 + l`.
fn add_penalty(h: &mut Mat<f64>, k: &[f64], n1: usize, lambda: f64) {
    add_penalty_at(h, k, n1, lambda, 0);
}

/// [`add_penalty`] on the block of `h` whose coefficient index starts at `offset`.
pub(crate) fn add_penalty_at(h: &mut Mat<f64>, k: &[f64], n1: usize, lambda: f64, offset: usize) {
    let idx = |j: usize, kk: usize, l: usize| offset + (j * n1 + kk) * n1 + l;
    for a in 0..n1 {
        for b in 0..n1 {
            let kab = k[a * n1 + b];
            if kab == 0.0 {
                continue;
            }
            for u in 0..n1 {
                for v in 0..n1 {
                    h[(idx(a, u, v), idx(b, u, v))] += lambda * kab;
                    h[(idx(u, a, v), idx(u, b, v))] += lambda * kab;
                    h[(idx(u, v, a), idx(u, v, b))] += lambda * kab;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{down_weighted_outliers, samples, smooth};
    use nalgebra::Vector3;

    fn mean_error(
        m: &BernsteinModel,
        s: &[ErrorSample],
        f: impl Fn(&Point3<f64>) -> [f64; 6],
    ) -> f64 {
        s.iter()
            .map(|s| {
                let e = m.eval(&s.p).unwrap();
                let t = f(&s.p);
                Vector3::new(e[0] - t[0], e[1] - t[1], e[2] - t[2]).norm()
            })
            .sum::<f64>()
            / s.len() as f64
    }

    #[test]
    fn honours_sample_weights() {
        // Every 7th sample is 3 mm off; weighted down, it barely moves the fit.
        let clean = samples(1500, 11, 0.02, smooth);
        let bad = down_weighted_outliers(&clean);
        let unweighted: Vec<ErrorSample> = bad.iter().map(|s| s.with_weight(1.0)).collect();
        let opts = FitOptions::default();
        let w = BernsteinModel::fit(3, &bad, &opts).unwrap();
        let u = BernsteinModel::fit(3, &unweighted, &opts).unwrap();
        let c = BernsteinModel::fit(3, &clean, &opts).unwrap();
        let (ew, eu) = (
            mean_error(&w, &clean, smooth),
            mean_error(&u, &clean, smooth),
        );
        let ec = mean_error(&c, &clean, smooth);
        assert!(
            ew < ec + 0.01 && eu > ec + 0.2,
            "weighted {ew} mm, unweighted {eu} mm, clean {ec} mm"
        );
        // Weight 2 on a sample is the sample twice.
        let twice: Vec<ErrorSample> = clean
            .iter()
            .chain(clean.iter().take(100))
            .copied()
            .collect();
        let heavy: Vec<ErrorSample> = clean
            .iter()
            .enumerate()
            .map(|(i, s)| if i < 100 { s.with_weight(2.0) } else { *s })
            .collect();
        let (a, b) = (
            BernsteinModel::fit(2, &twice, &opts).unwrap(),
            BernsteinModel::fit(2, &heavy, &opts).unwrap(),
        );
        for (x, y) in a
            .coefficients()
            .iter()
            .flatten()
            .zip(b.coefficients().iter().flatten())
        {
            assert!((x - y).abs() < 1e-9, "{x} vs {y}");
        }
    }

    /// The direct sum over the basis, coefficient by coefficient (the evaluation before
    /// [`tensor_sum`]).
    fn direct_sum(n1: usize, b: &[[f64; MAX_BASIS]; 3], coef: &[[f64; 6]]) -> [f64; 6] {
        let mut out = [0.0; 6];
        for (i, c) in coef.iter().enumerate() {
            let w = b[0][i / (n1 * n1)] * b[1][(i / n1) % n1] * b[2][i % n1];
            for o in 0..6 {
                out[o] += w * c[o];
            }
        }
        out
    }

    /// The tensor sum one line of the net at a time (its form before [`line_pair_sums`]): the
    /// reference its bits must equal.
    fn line_by_line(n1: usize, b: &[[f64; MAX_BASIS]; 3], coef: &[[f64; 6]]) -> [f64; 6] {
        let mut out = [0.0; 6];
        for (j, plane) in coef.chunks_exact(n1 * n1).enumerate() {
            let mut sx = [0.0; 6];
            for (k, line) in plane.chunks_exact(n1).enumerate() {
                let mut sy = [0.0; 6];
                for (l, c) in line.iter().enumerate() {
                    add_scaled(&mut sy, b[2][l], c);
                }
                add_scaled(&mut sx, b[1][k], &sy);
            }
            add_scaled(&mut out, b[0][j], &sx);
        }
        out
    }

    #[test]
    fn tensor_sum_is_the_direct_sum_and_the_same_bits_on_every_path() {
        for n in 1..=8usize {
            let n1 = n + 1;
            let coef: Vec<[f64; 6]> = (0..n1.pow(3))
                .map(|i| std::array::from_fn(|o| ((i * 7 + o * 13) as f64 * 0.37).sin() * 3.0))
                .collect();
            for u in [[0.0, 0.5, 1.0], [0.13, 0.77, 0.31], [0.999, 0.001, 0.62]] {
                let mut b = [[0.0; MAX_BASIS]; 3];
                for (bi, ui) in b.iter_mut().zip(u) {
                    basis(n, ui, bi);
                }
                let (fast, plain, direct, lines) = (
                    tensor_sum(n1, &b, &coef),
                    tensor_sum_any(n1, &b, &coef),
                    direct_sum(n1, &b, &coef),
                    line_by_line(n1, &b, &coef),
                );
                for o in 0..6 {
                    assert_eq!(fast[o].to_bits(), plain[o].to_bits(), "degree {n}");
                    assert_eq!(fast[o].to_bits(), lines[o].to_bits(), "degree {n}");
                    assert!(
                        (fast[o] - direct[o]).abs() < 1e-13,
                        "degree {n} output {o}: {} vs {}",
                        fast[o],
                        direct[o]
                    );
                }
            }
        }
    }

    /// The per-degree evaluation ([`eval_tensor`], the model's) gives the bits of the generic
    /// basis followed by [`tensor_sum`] (the evaluation before it, kept here as the reference), on
    /// the AVX and the baseline instance, at random points inside and outside the unit cube.
    #[test]
    fn eval_tensor_is_basis_then_tensor_sum_bit_for_bit() {
        let mut x = 0.5f64;
        let mut next = || {
            x = (x * 3.7 + 0.123).fract();
            x * 1.4 - 0.2
        };
        for n in 1..=8usize {
            let n1 = n + 1;
            let coef: Vec<[f64; 6]> = (0..n1.pow(3))
                .map(|i| std::array::from_fn(|o| ((i * 5 + o * 11) as f64 * 0.29).cos() * 2.0))
                .collect();
            for _ in 0..50 {
                let u = [next(), next(), next()];
                let mut b = [[0.0; MAX_BASIS]; 3];
                for (bi, ui) in b.iter_mut().zip(u) {
                    basis(n, ui, bi);
                }
                let reference = tensor_sum(n1, &b, &coef);
                for fast in [eval_tensor(n1, u, &coef), eval_tensor_any(n1, u, &coef)] {
                    for o in 0..6 {
                        assert_eq!(
                            fast[o].to_bits(),
                            reference[o].to_bits(),
                            "degree {n} at {u:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn axis_evaluation_is_the_sum_over_its_design_row() {
        use crate::field::axis::{AxisModelSpec, design_row};
        let bounds = Aabb {
            min: [-100.0, -80.0, -300.0],
            max: [100.0, 80.0, -100.0],
        };
        for (degree, axis_degree) in [(4u32, 2u32), (3, 0), (8, 4), (1, 1)] {
            let spec = AxisModelSpec {
                degree,
                axis_degree,
            };
            let coef: Vec<[f64; 6]> = (0..spec.parameter_count())
                .map(|i| std::array::from_fn(|o| ((i * 5 + o * 11) as f64 * 0.29).cos()))
                .collect();
            let p = Point3::new(12.0, -33.0, -170.0);
            let a = Vector3::new(0.3, -0.2, 0.9).normalize();
            let fast = eval_with_axis(degree, axis_degree, &bounds, &coef, &p, &a);
            let mut direct = [0.0; 6];
            design_row(&spec, &bounds, &p, &a).for_each(|i, w| {
                for o in 0..6 {
                    direct[o] += w * coef[i][o];
                }
            });
            for o in 0..6 {
                assert!(
                    (fast[o] - direct[o]).abs() < 1e-12,
                    "{spec} output {o}: {} vs {}",
                    fast[o],
                    direct[o]
                );
            }
        }
    }

    #[test]
    fn basis_is_a_partition_of_unity() {
        let mut b = [0.0; MAX_BASIS];
        for n in 1..=8 {
            for u in [0.0, 0.13, 0.5, 0.99, 1.0] {
                basis(n, u, &mut b);
                let s: f64 = b[..=n].iter().sum();
                assert!((s - 1.0).abs() < 1e-14, "n {n} u {u} sum {s}");
            }
        }
        assert_eq!(BINOMIAL[8][4], 70.0);
    }

    #[test]
    fn reproduces_polynomials_of_its_own_degree() {
        for degree in [1u32, 3, 5] {
            let d = degree as i32;
            // A polynomial of total degree ≤ N per axis: x^N y^(N-1) z + ...
            let f = move |p: &Point3<f64>| {
                let (x, y, z) = (p.x / 100.0, p.y / 80.0, (p.z + 200.0) / 100.0);
                let a = 0.5 + x.powi(d) * y.powi(d - 1) - 2.0 * z.powi(d) + x * y * z;
                let b = y.powi(d) - 0.3 * x * z.powi(d);
                [a, b, a - b, 0.01 * a, -0.02 * b, 0.005 * x.powi(d)]
            };
            let s = samples(1500, 7 + degree as u64, 0.0, f);
            let opts = FitOptions::default().with_smoothing(0.0).with_ridge(0.0);
            let m = BernsteinModel::fit(degree, &s, &opts).unwrap();
            let check = samples(200, 99, 0.0, f);
            for c in &check {
                let Some(e) = m.eval(&c.p) else { continue };
                let t = f(&c.p);
                for o in 0..6 {
                    assert!(
                        (e[o] - t[o]).abs() < 1e-9,
                        "degree {degree} output {o}: {} vs {}",
                        e[o],
                        t[o]
                    );
                }
            }
        }
    }

    #[test]
    fn higher_degree_beats_lower_on_a_smooth_field() {
        let s = samples(2000, 3, 0.0, smooth);
        let check = samples(500, 4, 0.0, smooth);
        let check: Vec<_> = {
            let b = fit_box(&s).unwrap();
            check.into_iter().filter(|c| b.contains(&c.p)).collect()
        };
        let opts = FitOptions::default();
        let err: Vec<f64> = [2u32, 4, 6]
            .iter()
            .map(|&d| mean_error(&BernsteinModel::fit(d, &s, &opts).unwrap(), &check, smooth))
            .collect();
        assert!(
            err[1] < 0.5 * err[0],
            "degree 4 {} vs degree 2 {}",
            err[1],
            err[0]
        );
        assert!(
            err[2] < 0.5 * err[1],
            "degree 6 {} vs degree 4 {}",
            err[2],
            err[1]
        );
        assert!(err[1] < 0.05, "degree 4 error {}", err[1]);
    }

    #[test]
    fn eval_outside_box_is_none_and_clamped_matches() {
        let s = samples(500, 5, 0.0, smooth);
        let m = BernsteinModel::fit(3, &s, &FitOptions::default()).unwrap();
        let b = *m.bounds();
        let outside = Point3::new(b.max[0] + 1.0, 0.0, -200.0);
        assert!(m.eval(&outside).is_none());
        assert!(m.eval(&Point3::new(0.0, b.min[1] - 0.01, -200.0)).is_none());
        let clamped = m.eval_clamped(&outside);
        let at = m.eval(&Point3::new(b.max[0], 0.0, -200.0)).unwrap();
        assert_eq!(clamped, at);
        let corner = Point3::new(b.min[0], b.min[1], b.min[2]);
        assert!(m.eval(&corner).is_some());
    }

    #[test]
    fn degenerate_axis_is_guarded() {
        // All samples on the plane z = -200: the z axis has no width.
        let mut s = samples(400, 6, 0.0, smooth);
        for x in &mut s {
            x.p.z = -200.0;
        }
        let m = BernsteinModel::fit(3, &s, &FitOptions::default()).unwrap();
        let w = m.bounds().widths();
        assert!((w[2] - MIN_AXIS_WIDTH_MM).abs() < 1e-12);
        let e = m.eval(&Point3::new(10.0, 5.0, -200.0)).unwrap();
        assert!(e.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn sparse_corner_stays_bounded() {
        // Data in a ball leave the box corners empty: degree 8 must not blow up there.
        let s: Vec<_> = samples(3000, 8, 0.05, smooth)
            .into_iter()
            .filter(|s| {
                (s.p.x / 100.0).powi(2) + (s.p.y / 80.0).powi(2) + ((s.p.z + 200.0) / 100.0).powi(2)
                    < 1.0
            })
            .collect();
        let max_seen = s.iter().map(|s| s.e.norm()).fold(0.0, f64::max);
        let m = BernsteinModel::fit(8, &s, &FitOptions::default()).unwrap();
        let b = *m.bounds();
        for c in 0..8 {
            let p = Point3::new(
                if c & 1 == 0 { b.min[0] } else { b.max[0] },
                if c & 2 == 0 { b.min[1] } else { b.max[1] },
                if c & 4 == 0 { b.min[2] } else { b.max[2] },
            );
            let e = m.eval(&p).unwrap();
            let mag = Vector3::new(e[0], e[1], e[2]).norm();
            assert!(
                mag < 3.0 * max_seen,
                "corner {c}: {mag} mm vs max seen {max_seen}"
            );
        }
    }

    #[test]
    fn serde_checks_coefficient_count() {
        let s = samples(300, 9, 0.0, smooth);
        let m = BernsteinModel::fit(2, &s, &FitOptions::default()).unwrap();
        let mut v = serde_json::to_value(&m).unwrap();
        let back: BernsteinModel = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(back, m);
        v["position"].as_array_mut().unwrap().pop();
        let err = serde_json::from_value::<BernsteinModel>(v)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("needs (N+1)³ = 27 position coefficients, found 26"),
            "{err}"
        );
    }
}
