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
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use std::fmt;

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

/// Calls the instance of an evaluation for this processor: `$fma` (compiled for AVX2 and FMA,
/// the multiply-adds fused) when it has both, else `$avx` (compiled for AVX, unfused) when it has
/// AVX, else `$any::<false>` (the baseline, unfused). On one machine every caller gets the same
/// instance, so the same bits.
macro_rules! per_processor {
    ($any:ident, $fma:ident, $avx:ident, ($($arg:expr),*)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the processor has AVX2 and FMA (checked just above), the only
                // requirement of the instance.
                return unsafe { $fma($($arg),*) };
            }
            if std::arch::is_x86_feature_detected!("avx") {
                // SAFETY: the processor has AVX (checked just above), the only requirement of
                // the instance.
                return unsafe { $avx($($arg),*) };
            }
        }
        $any::<false>($($arg),*)
    }};
}

/// The coefficients of one tensor-product net (or of several of one degree, one after the other)
/// in the layout their evaluation reads ([`Net::eval`]), made once when a model is built and never
/// serialised (the calibration file keeps the coefficient order of the module docs).
///
/// A net of `n1` points per axis has `n1²` lines `(j, k)` of `n1` sextuples (`l`); nets stacked
/// one after the other continue the lines' count. The lines go two at a time in their order,
/// `(0, 1), (2, 3), …`, with a zero line after the last when their number is odd: for each pair
/// `(a, b)` and each `l` one cell of twelve values `[a₀ a₁ a₂ a₃ b₀ b₁ b₂ b₃ a₄ a₅ b₄ b₅]`
/// (subscripts: outputs), so that a pair's `z` sums are three four-wide multiply-adds per `l`
/// reading the cell in place, with no idle lanes and nothing gathered.
#[derive(Clone, PartialEq)]
pub(crate) struct Net {
    n1: usize,
    cells: Vec<[f64; 12]>,
}

impl fmt::Debug for Net {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Net")
            .field("n1", &self.n1)
            .field("cells", &self.cells.len())
            .finish()
    }
}

impl Net {
    /// The layout of `nets` nets of `n1` points per axis from their coefficients (`coef`:
    /// `nets·n1³` sextuples, net after net, each in the order `(j·n1 + k)·n1 + l`; missing ones
    /// count as zero, which the models' constructors rule out).
    pub(crate) fn new(n1: usize, nets: usize, coef: &[[f64; 6]]) -> Net {
        const ZERO: [f64; 6] = [0.0; 6];
        let lines = nets * n1 * n1;
        let at = |line: usize, l: usize| {
            if line < lines {
                coef.get(line * n1 + l).unwrap_or(&ZERO)
            } else {
                &ZERO
            }
        };
        let pairs = lines.div_ceil(2);
        let mut cells = Vec::with_capacity(pairs * n1);
        for pair in 0..pairs {
            for l in 0..n1 {
                let (a, b) = (at(2 * pair, l), at(2 * pair + 1, l));
                cells.push([
                    a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3], a[4], a[5], b[4], b[5],
                ]);
            }
        }
        Net { n1, cells }
    }

    /// The net's field at normalised coordinates `u`: `Σ_{j,k,l} B_j(u₀)·B_k(u₁)·B_l(u₂)·c_{jkl}`
    /// with the Bernstein bases of degree `n1 − 1` (the evaluation: [`eval_fixed`]).
    /// Allocation-free.
    #[inline]
    pub(crate) fn eval(&self, u: [f64; 3]) -> [f64; 6] {
        per_processor!(one_any, one_fma, one_avx, (self, u))
    }

    /// The sum over three stacked nets `Σ_k s_k·net_k(u)` (an axis model's `Σ_k a_k g_k` with
    /// `s = a`; the evaluation: [`eval_fixed`]). Allocation-free.
    #[inline]
    pub(crate) fn eval_scaled(&self, u: [f64; 3], s: [f64; 3]) -> [f64; 6] {
        per_processor!(three_any, three_fma, three_avx, (self, u, s))
    }
}

/// [`Net::eval`] with fused multiply-adds, compiled for AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn one_fma(net: &Net, u: [f64; 3]) -> [f64; 6] {
    one_any::<true>(net, u)
}

/// [`Net::eval`] unfused, compiled for AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn one_avx(net: &Net, u: [f64; 3]) -> [f64; 6] {
    one_any::<false>(net, u)
}

/// [`Net::eval_scaled`] with fused multiply-adds, compiled for AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn three_fma(net: &Net, u: [f64; 3], s: [f64; 3]) -> [f64; 6] {
    three_any::<true>(net, u, s)
}

/// [`Net::eval_scaled`] unfused, compiled for AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn three_avx(net: &Net, u: [f64; 3], s: [f64; 3]) -> [f64; 6] {
    three_any::<false>(net, u, s)
}

/// [`Net::eval`] for any `n1` up to [`MAX_BASIS`] by its fixed-size instance (`P`, the second
/// parameter, the number of pairs of lines); zero for any other.
#[inline(always)]
fn one_any<const FUSED: bool>(net: &Net, u: [f64; 3]) -> [f64; 6] {
    let (c, s) = (&net.cells, [1.0]);
    match net.n1 {
        1 => eval_fixed::<1, 1, 1, FUSED>(u, s, c),
        2 => eval_fixed::<2, 2, 1, FUSED>(u, s, c),
        3 => eval_fixed::<3, 5, 1, FUSED>(u, s, c),
        4 => eval_fixed::<4, 8, 1, FUSED>(u, s, c),
        5 => eval_fixed::<5, 13, 1, FUSED>(u, s, c),
        6 => eval_fixed::<6, 18, 1, FUSED>(u, s, c),
        7 => eval_fixed::<7, 25, 1, FUSED>(u, s, c),
        8 => eval_fixed::<8, 32, 1, FUSED>(u, s, c),
        9 => eval_fixed::<9, 41, 1, FUSED>(u, s, c),
        _ => [0.0; 6],
    }
}

/// [`Net::eval_scaled`] for any `n1` up to `MAX_AXIS_DEGREE + 1`, like [`one_any`].
#[inline(always)]
fn three_any<const FUSED: bool>(net: &Net, u: [f64; 3], s: [f64; 3]) -> [f64; 6] {
    let c = &net.cells;
    match net.n1 {
        1 => eval_fixed::<1, 2, 3, FUSED>(u, s, c),
        2 => eval_fixed::<2, 6, 3, FUSED>(u, s, c),
        3 => eval_fixed::<3, 14, 3, FUSED>(u, s, c),
        4 => eval_fixed::<4, 24, 3, FUSED>(u, s, c),
        5 => eval_fixed::<5, 38, 3, FUSED>(u, s, c),
        _ => [0.0; 6],
    }
}

/// `Σ_{n,j,k,l} s_n·B_j(u₀)·B_k(u₁)·B_l(u₂)·c_{njkl}` over `S` stacked nets of `n1 = N1`
/// points per axis in `P` pairs of lines, all known at compile time (no bounds checks, inner
/// loops unrolled): the basis of each axis, then per line its weight `(s_n·B_j)·B_k` (`B_j·B_k`
/// for one net), per pair of lines the `z` sums `Σ_l B_l·c_l` (three four-wide multiply-adds per
/// `l`), each weighted into accumulators of the even and of the odd lines, added at the end.
/// `FUSED` (the instance for AVX2 and FMA): the pairs' sums by [`pair_sums_fma`], every
/// multiply-add fused (one rounding); otherwise a multiply then an add. The two agree to a few
/// units of `ε·Σ|terms|` (tested against the direct sum).
#[inline(always)]
fn eval_fixed<const N1: usize, const P: usize, const S: usize, const FUSED: bool>(
    u: [f64; 3],
    s: [f64; S],
    cells: &[[f64; 12]],
) -> [f64; 6] {
    const { assert!(2 * P >= S * N1 * N1 && 2 * P <= S * N1 * N1 + 1) };
    let Some(pairs) = cells.as_chunks::<N1>().0.first_chunk::<P>() else {
        return [0.0; 6];
    };
    let mut b = [[0.0; MAX_BASIS]; 3];
    for (bi, ui) in b.iter_mut().zip(u) {
        basis_fixed::<N1>(ui, bi);
    }
    let [bx, by, bz] = &b;
    // The lines' weights `(s_n·B_j)·B_k`, two per pair (the zero line after an odd count: 0).
    let mut w = [[0.0; 2]; P];
    let mut lines = w.as_flattened_mut().as_chunks_mut::<N1>().0.iter_mut();
    for sn in s {
        for &bj in &bx[..N1] {
            let xj = if S == 1 { bj } else { sn * bj };
            if let Some(line) = lines.next() {
                for (wk, &bk) in line.iter_mut().zip(&by[..N1]) {
                    *wk = xj * bk;
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    if FUSED {
        // SAFETY: the fused instance is compiled and called only by `one_fma` and `three_fma`,
        // which the processor runs only when it has AVX2 and FMA (`per_processor!`), the
        // requirement of `pair_sums_fma`.
        return unsafe { pair_sums_fma(pairs, &w, bz) };
    }
    // Outputs 0-3 of the even lines and of the odd lines; outputs 4-5 of both, `[4 even, 5 even,
    // 4 odd, 5 odd]`, as the cells hold them.
    let (mut even, mut odd, mut high) = ([0.0; 4], [0.0; 4], [0.0; 4]);
    for (pair, &[wa, wb]) in pairs.iter().zip(&w) {
        // The `z` sums from their first products.
        let mut z: [f64; 12] = std::array::from_fn(|i| bz[0] * pair[0][i]);
        for l in 1..N1 {
            for (zi, c) in z.iter_mut().zip(&pair[l]) {
                *zi += bz[l] * c;
            }
        }
        let (za, zb, zh) = (&z[..4], &z[4..8], &z[8..]);
        let wh = [wa, wa, wb, wb];
        for i in 0..4 {
            even[i] += wa * za[i];
            odd[i] += wb * zb[i];
            high[i] += wh[i] * zh[i];
        }
    }
    [
        even[0] + odd[0],
        even[1] + odd[1],
        even[2] + odd[2],
        even[3] + odd[3],
        high[0] + high[2],
        high[1] + high[3],
    ]
}

/// The pairs' sums of [`eval_fixed`] (weights `w`, `z` basis `bz`) with fused multiply-adds in
/// four-wide registers: per pair and `l` three multiply-adds reading the cell in place, per pair
/// three into the accumulators (the same operations in the same order as the unfused loop of
/// [`eval_fixed`], each fused). Written with the intrinsics because the compiler, left to itself,
/// splits the outputs 4-5 into two two-wide halves (five multiply-adds per `l` instead of three).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn pair_sums_fma<const N1: usize>(
    pairs: &[[[f64; 12]; N1]],
    w: &[[f64; 2]],
    bz: &[f64; MAX_BASIS],
) -> [f64; 6] {
    use std::arch::x86_64::{
        __m256d, _mm_add_pd, _mm256_blend_pd, _mm256_castpd256_pd128, _mm256_extractf128_pd,
        _mm256_fmadd_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_setr_pd, _mm256_setzero_pd,
    };
    let four = |v: [f64; 4]| _mm256_setr_pd(v[0], v[1], v[2], v[3]);
    let mut wz = [_mm256_setzero_pd(); N1];
    for (z, &b) in wz.iter_mut().zip(bz) {
        *z = _mm256_set1_pd(b);
    }
    let (mut even, mut odd, mut high) = (
        _mm256_setzero_pd(),
        _mm256_setzero_pd(),
        _mm256_setzero_pd(),
    );
    let quarters = |c: &[f64; 12]| {
        let [a0, a1, a2, a3, b0, b1, b2, b3, h0, h1, h2, h3] = *c;
        (
            four([a0, a1, a2, a3]),
            four([b0, b1, b2, b3]),
            four([h0, h1, h2, h3]),
        )
    };
    for (pair, &[wa, wb]) in pairs.iter().zip(w) {
        // The `z` sums from their first products.
        let (ca, cb, ch) = quarters(&pair[0]);
        let (mut za, mut zb, mut zh) = (
            _mm256_mul_pd(wz[0], ca),
            _mm256_mul_pd(wz[0], cb),
            _mm256_mul_pd(wz[0], ch),
        );
        for l in 1..N1 {
            let (ca, cb, ch) = quarters(&pair[l]);
            za = _mm256_fmadd_pd(wz[l], ca, za);
            zb = _mm256_fmadd_pd(wz[l], cb, zb);
            zh = _mm256_fmadd_pd(wz[l], ch, zh);
        }
        let (wa, wb) = (_mm256_set1_pd(wa), _mm256_set1_pd(wb));
        even = _mm256_fmadd_pd(wa, za, even);
        odd = _mm256_fmadd_pd(wb, zb, odd);
        high = _mm256_fmadd_pd(_mm256_blend_pd::<0b1100>(wa, wb), zh, high);
    }
    let lanes = |v: __m256d| -> [f64; 4] {
        // SAFETY: `__m256d` is four `f64` in lane order, as `[f64; 4]` is.
        unsafe { std::mem::transmute(v) }
    };
    let (e, o) = (lanes(even), lanes(odd));
    let h = _mm_add_pd(
        _mm256_castpd256_pd128(high),
        _mm256_extractf128_pd::<1>(high),
    );
    // SAFETY: `__m128d` is two `f64` in lane order, as `[f64; 2]` is.
    let h: [f64; 2] = unsafe { std::mem::transmute(h) };
    [
        e[0] + o[0],
        e[1] + o[1],
        e[2] + o[2],
        e[3] + o[3],
        h[0],
        h[1],
    ]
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

/// `p` in the coordinates of `bounds` normalised to the unit cube, `(p − min)/(max − min)` per
/// axis (the module docs).
#[inline]
pub(crate) fn unit_coordinates(bounds: &Aabb, p: &Point3<f64>) -> [f64; 3] {
    std::array::from_fn(|i| (p[i] - bounds.min[i]) / (bounds.max[i] - bounds.min[i]))
}

/// A Bernstein polynomial field: degree, box, and `(N+1)³` coefficient sextuples.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "BernsteinFile", into = "BernsteinFile")]
pub struct BernsteinModel {
    degree: u32,
    bounds: Aabb,
    /// `[e_x, e_y, e_z, r_x, r_y, r_z]` per basis function.
    coef: Vec<[f64; 6]>,
    /// `coef` in the layout of its evaluation.
    net: Net,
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
            net: Net::new(degree as usize + 1, 1, &coef),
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
        self.net.eval(unit_coordinates(&self.bounds, p))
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

    /// The direct sum over the basis, term by term, `(B_j·B_k)·B_l·c_{jkl}` added with
    /// Neumaier's compensation (so within `3ε·Σ|terms|` of the exact sum of the exact products,
    /// the terms' three roundings), and `Σ|terms|` per output.
    fn direct_sum(n1: usize, b: &[[f64; MAX_BASIS]; 3], coef: &[[f64; 6]]) -> ([f64; 6], [f64; 6]) {
        let (mut sum, mut comp, mut abs) = ([0.0; 6], [0.0f64; 6], [0.0; 6]);
        for (i, c) in coef.iter().enumerate() {
            let w = b[0][i / (n1 * n1)] * b[1][(i / n1) % n1] * b[2][i % n1];
            for o in 0..6 {
                let t = w * c[o];
                let s = sum[o] + t;
                comp[o] += if sum[o].abs() >= t.abs() {
                    (sum[o] - s) + t
                } else {
                    (t - s) + sum[o]
                };
                sum[o] = s;
                abs[o] += t.abs();
            }
        }
        (std::array::from_fn(|o| sum[o] + comp[o]), abs)
    }

    /// Pseudo-random coefficients of `count` sextuples (a fixed sequence per `seed`).
    fn coefficients(count: usize, seed: usize) -> Vec<[f64; 6]> {
        (0..count)
            .map(|i| std::array::from_fn(|o| ((i * 7 + o * 13 + seed) as f64 * 0.37).sin() * 3.0))
            .collect()
    }

    /// Every instance of the evaluation the processor can run, by name: fused (AVX2 and FMA),
    /// unfused for AVX, and the baseline (unfused, any processor).
    fn instances(net: &Net, u: [f64; 3], s: Option<[f64; 3]>) -> Vec<(&'static str, [f64; 6])> {
        let run = |any: fn(&Net, [f64; 3]) -> [f64; 6],
                   three: fn(&Net, [f64; 3], [f64; 3]) -> [f64; 6]| match s {
            None => any(net, u),
            Some(s) => three(net, u, s),
        };
        let mut out = vec![("baseline", run(one_any::<false>, three_any::<false>))];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx") {
                // SAFETY: the processor has AVX (checked just above).
                let (one, three) = unsafe { (one_avx(net, u), s.map(|s| three_avx(net, u, s))) };
                out.push(("avx", three.unwrap_or(one)));
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the processor has AVX2 and FMA (checked just above).
                let (one, three) = unsafe { (one_fma(net, u), s.map(|s| three_fma(net, u, s))) };
                out.push(("fma", three.unwrap_or(one)));
            }
        }
        out
    }

    /// Points in and around the unit cube (the evaluation takes any: clamping is the caller's).
    fn unit_points(count: usize) -> Vec<[f64; 3]> {
        let mut x = 0.5f64;
        let mut next = || {
            x = (x * 3.7 + 0.123).fract();
            x * 1.4 - 0.2
        };
        let mut points = vec![[0.0, 0.5, 1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]];
        points.extend((0..count).map(|_| [next(), next(), next()]));
        points
    }

    /// How far, in units of `ε·Σ|terms|` of the output, an evaluation may lie from the exact sum
    /// (the compensated direct sum stands for it): the fused and unfused instances' rounding
    /// through the `z` sums, the line weights and the accumulation over the pairs (largest seen on
    /// the points of these tests: under 3; the worst case of the sum's depth is about `n1 + 25`
    /// at degree 4), plus the reference's own 3.
    const ULPS_OF_TERMS: f64 = 8.0;

    #[test]
    fn net_evaluation_is_the_direct_sum_on_every_instance() {
        let mut worst = 0.0f64;
        for n in 1..=8usize {
            let n1 = n + 1;
            let coef = coefficients(n1.pow(3), n);
            let net = Net::new(n1, 1, &coef);
            for u in unit_points(60) {
                let mut b = [[0.0; MAX_BASIS]; 3];
                for (bi, ui) in b.iter_mut().zip(u) {
                    basis(n, ui, bi);
                }
                let (direct, abs) = direct_sum(n1, &b, &coef);
                let instances = instances(&net, u, None);
                // The model's evaluation is the best instance the processor has; the unfused
                // ones give the same bits.
                let bits = |v: &[f64; 6]| v.map(f64::to_bits);
                assert_eq!(bits(&net.eval(u)), bits(&instances[instances.len() - 1].1));
                for (name, got) in &instances[1..] {
                    if *name == "avx" {
                        assert_eq!(bits(got), bits(&instances[0].1), "degree {n} at {u:?}");
                    }
                }
                for (name, got) in &instances {
                    for o in 0..6 {
                        let ulps = (got[o] - direct[o]).abs() / (f64::EPSILON * abs[o]);
                        worst = worst.max(ulps);
                        assert!(
                            ulps <= ULPS_OF_TERMS,
                            "{name}, degree {n} at {u:?}, output {o}: {} vs {} ({ulps} ε·Σ|terms|)",
                            got[o],
                            direct[o]
                        );
                    }
                }
            }
        }
        eprintln!("worst: {worst} ε·Σ|terms|");
    }
    /// The axis model's evaluation (`f`, then the stacked `g_k` weighted by the axis) is the sum
    /// over its design row, on every instance, to the same bound as a position-only net.
    #[test]
    fn axis_evaluation_is_the_sum_over_its_design_row() {
        use crate::field::axis::{AxisBernsteinModel, AxisCone, AxisModelSpec, design_row};
        let bounds = Aabb {
            min: [-100.0, -80.0, -300.0],
            max: [100.0, 80.0, -100.0],
        };
        let cone = AxisCone {
            mean: [0.0, 0.0, 1.0],
            max_angle_deg: 180.0,
        };
        for (degree, axis_degree) in [(4u32, 2u32), (3, 0), (8, 4), (1, 1), (2, 3)] {
            let spec = AxisModelSpec {
                degree,
                axis_degree,
            };
            let coef = coefficients(spec.parameter_count(), degree as usize);
            let model = AxisBernsteinModel::from_parts(spec, bounds, cone, coef.clone()).unwrap();
            let (n1, m1) = (degree as usize + 1, axis_degree as usize + 1);
            let (f, g) = coef.split_at(n1.pow(3));
            let (f, g) = (Net::new(n1, 1, f), Net::new(m1, 3, g));
            for (i, u) in unit_points(20).into_iter().enumerate() {
                let p = Point3::from(std::array::from_fn(|k| {
                    bounds.min[k] + u[k] * (bounds.max[k] - bounds.min[k])
                }));
                let a = Vector3::new(0.3, -0.2 + 0.05 * i as f64, 0.9).normalize();
                let (mut direct, mut abs) = ([0.0; 6], [0.0; 6]);
                design_row(&spec, &bounds, &p, &a).for_each(|i, w| {
                    for o in 0..6 {
                        direct[o] += w * coef[i][o];
                        abs[o] += (w * coef[i][o]).abs();
                    }
                });
                let chosen = model.eval_unbounded(&p, &a);
                let u = unit_coordinates(&bounds, &p);
                let fs = instances(&f, u, None);
                let gs = instances(&g, u, Some([a.x, a.y, a.z]));
                for ((name, fv), (_, gv)) in fs.iter().zip(&gs) {
                    let got: [f64; 6] = std::array::from_fn(|o| fv[o] + gv[o]);
                    // The design row's plain sum has its own depth: the bound of the nets plus
                    // its number of terms.
                    let bound = ULPS_OF_TERMS + spec.parameter_count() as f64;
                    for o in 0..6 {
                        let ulps = (got[o] - direct[o]).abs() / (f64::EPSILON * abs[o]);
                        assert!(
                            ulps <= bound,
                            "{name}, {spec} output {o}: {} vs {} ({ulps} ε·Σ|terms|)",
                            got[o],
                            direct[o]
                        );
                    }
                    if *name == fs[fs.len() - 1].0 {
                        assert_eq!(got.map(f64::to_bits), chosen.map(f64::to_bits), "{spec}");
                    }
                }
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
