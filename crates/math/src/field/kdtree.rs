//! KD-tree error fields (`method.md` [25-26]): the box is split recursively, and each leaf holds a
//! linear model `e = C · [1, x̄, ȳ, z̄]ᵀ` of all six outputs.
//!
//! # Choices
//! - **Split**: at the median sample along the axis on which the cell's samples spread widest, so
//!   both children hold about half the samples wherever the data are dense (an equal-volume split
//!   would leave sparse cells nearly empty). Samples equal to the median go right; a split that would
//!   leave a child below `min_points` is not made.
//! - **Stopping rule**: a cell becomes a leaf when any of these holds: fewer than `2·min_points`
//!   samples; the RMS position residual of its own linear fit is at most `residual_mm` (the field is
//!   linear enough there); the samples spread less than `2·min_size_mm` on every axis; `max_depth`
//!   reached.
//! - **Leaf fit**: least squares on the cell's samples in local coordinates
//!   (`x̄ = (x − centre)/scale`, centre and half-extent of the fitted samples), with a tiny ridge on
//!   the slopes so that coplanar samples still give a definite system. A leaf with fewer than
//!   `fit_points` samples borrows the `fit_points` samples nearest to its centroid (a `kiddo`
//!   k-nearest-neighbour query over all fit samples), so that small cells do not fit noise.
//! - **Evaluation**: descend from the root comparing one coordinate per level, then evaluate the
//!   leaf's linear model: no allocation, `O(depth)`. Children always have larger indices than their
//!   parent (checked when loading), so descent terminates.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix4, Point3, Vector4};
use serde::{Deserialize, Serialize};

use super::{Aabb, ErrorField, ErrorSample, ModelSpec};
use crate::{Error, Result};

/// Settings of the KD-tree fit (see the module docs for the rules they control).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KdTreeOptions {
    /// A cell is split only if both children keep at least this many samples. Default 48.
    pub min_points: usize,
    /// A leaf fit uses at least this many samples, borrowing nearest neighbours. Default 24.
    pub fit_points: usize,
    /// A cell whose linear fit has an RMS position residual ≤ this (mm) is not split. Default 0.05.
    pub residual_mm: f64,
    /// A cell whose samples spread less than twice this (mm) on every axis is not split. Default 10.
    pub min_size_mm: f64,
    /// Largest depth of the tree. Default 16.
    pub max_depth: u32,
}

impl Default for KdTreeOptions {
    fn default() -> Self {
        KdTreeOptions {
            min_points: 48,
            fit_points: 24,
            residual_mm: 0.05,
            min_size_mm: 10.0,
            max_depth: 16,
        }
    }
}

impl KdTreeOptions {
    /// Sets [`KdTreeOptions::min_points`].
    pub fn with_min_points(mut self, n: usize) -> Self {
        self.min_points = n;
        self
    }
    /// Sets [`KdTreeOptions::fit_points`].
    pub fn with_fit_points(mut self, n: usize) -> Self {
        self.fit_points = n;
        self
    }
    /// Sets [`KdTreeOptions::residual_mm`].
    pub fn with_residual_mm(mut self, mm: f64) -> Self {
        self.residual_mm = mm;
        self
    }
    /// Sets [`KdTreeOptions::min_size_mm`].
    pub fn with_min_size_mm(mut self, mm: f64) -> Self {
        self.min_size_mm = mm;
        self
    }
    /// Sets [`KdTreeOptions::max_depth`].
    pub fn with_max_depth(mut self, depth: u32) -> Self {
        self.max_depth = depth;
        self
    }

    /// Checks the ranges; the error text says which value is wrong.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.min_points < 1 {
            return Err("min_points must be at least 1".into());
        }
        if self.fit_points < 4 {
            return Err("fit_points must be at least 4 (a linear model has 4 coefficients)".into());
        }
        if !(self.residual_mm.is_finite() && self.residual_mm >= 0.0) {
            return Err(format!(
                "residual_mm {} must be finite and ≥ 0",
                self.residual_mm
            ));
        }
        if !(self.min_size_mm.is_finite() && self.min_size_mm >= 0.0) {
            return Err(format!(
                "min_size_mm {} must be finite and ≥ 0",
                self.min_size_mm
            ));
        }
        if self.max_depth > 32 {
            return Err(format!("max_depth {} must be at most 32", self.max_depth));
        }
        Ok(())
    }
}

/// A leaf's linear model: output `o` is `coef[o] · [1, x̄, ȳ, z̄]` with `x̄ = (x − center_x)/scale_x`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KdLeaf {
    /// Centre of the local coordinates (mm).
    pub center: [f64; 3],
    /// Scale of the local coordinates per axis (mm, > 0).
    pub scale: [f64; 3],
    /// Position-error rows `[c0, cx, cy, cz]` for e_x, e_y, e_z (mm).
    pub position: [[f64; 4]; 3],
    /// Rotation-error rows `[c0, cx, cy, cz]` for r_x, r_y, r_z (rad).
    pub rotation: [[f64; 4]; 3],
}

impl KdLeaf {
    #[inline]
    fn eval(&self, p: &Point3<f64>) -> [f64; 6] {
        let u = [
            1.0,
            (p.x - self.center[0]) / self.scale[0],
            (p.y - self.center[1]) / self.scale[1],
            (p.z - self.center[2]) / self.scale[2],
        ];
        let row = |c: &[f64; 4]| c[0] * u[0] + c[1] * u[1] + c[2] * u[2] + c[3] * u[3];
        [
            row(&self.position[0]),
            row(&self.position[1]),
            row(&self.position[2]),
            row(&self.rotation[0]),
            row(&self.rotation[1]),
            row(&self.rotation[2]),
        ]
    }

    fn is_valid(&self) -> bool {
        self.center
            .iter()
            .chain(self.position.iter().flatten())
            .chain(self.rotation.iter().flatten())
            .all(|v| v.is_finite())
            && self.scale.iter().all(|s| s.is_finite() && *s > 0.0)
    }
}

/// A split: points with `p[axis] < value` go to `left`, the others to `right`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KdSplit {
    /// 0 = x, 1 = y, 2 = z.
    pub axis: u8,
    /// The split coordinate (mm).
    pub value: f64,
    /// Index of the child for `p[axis] < value` (greater than this node's index).
    pub left: u32,
    /// Index of the other child (greater than this node's index).
    pub right: u32,
}

/// A node of the tree, written `{"split": {...}}` or `{"leaf": {...}}`; the root is node 0.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
// Leaves are about half the nodes, so boxing them would save little and cost a pointer chase.
#[allow(clippy::large_enum_variant)]
pub enum KdNode {
    /// An inner node.
    Split(KdSplit),
    /// A leaf.
    Leaf(KdLeaf),
}

/// A KD-tree error field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "KdTreeFile", into = "KdTreeFile")]
pub struct KdTreeModel {
    bounds: Aabb,
    options: KdTreeOptions,
    nodes: Vec<KdNode>,
    /// The nodes as the descent reads them, same indices ([`Step`]), derived from `nodes`.
    steps: Box<[Step]>,
}

/// One node of the tree for the descent (24 bytes, where a [`KdNode`] takes 248: the splits of
/// a tree of a few hundred nodes stay in the first-level cache): a split's coordinate, axis and
/// children, or a leaf (`axis` [`Step::LEAF`]), whose `left` is its own index in `nodes`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Step {
    value: f64,
    axis: u32,
    left: u32,
    right: u32,
}

impl Step {
    /// The `axis` of a leaf.
    const LEAF: u32 = u32::MAX;

    fn of(i: usize, node: &KdNode) -> Step {
        match node {
            KdNode::Split(s) => Step {
                value: s.value,
                axis: u32::from(s.axis),
                left: s.left,
                right: s.right,
            },
            KdNode::Leaf(_) => Step {
                value: 0.0,
                axis: Step::LEAF,
                left: u32::try_from(i).unwrap_or(u32::MAX),
                right: 0,
            },
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct KdTreeFile {
    #[serde(rename = "box")]
    bounds: Aabb,
    options: KdTreeOptions,
    nodes: Vec<KdNode>,
}

impl TryFrom<KdTreeFile> for KdTreeModel {
    type Error = Error;
    fn try_from(f: KdTreeFile) -> Result<Self> {
        KdTreeModel::from_nodes(f.bounds, f.options, f.nodes)
    }
}

impl From<KdTreeModel> for KdTreeFile {
    fn from(m: KdTreeModel) -> Self {
        KdTreeFile {
            bounds: m.bounds,
            options: m.options,
            nodes: m.nodes,
        }
    }
}

impl KdTreeModel {
    /// Builds a tree from its parts, checking the structure (see [`KdNode`], [`KdSplit`]).
    pub fn from_nodes(bounds: Aabb, options: KdTreeOptions, nodes: Vec<KdNode>) -> Result<Self> {
        let bad = |reason: String| Error::InvalidModel { reason };
        options
            .validate()
            .map_err(|r| bad(format!("kdtree options: {r}")))?;
        if !bounds.is_valid() {
            return Err(bad(format!(
                "kdtree box {bounds:?} is not finite or min > max"
            )));
        }
        if nodes.is_empty() {
            return Err(bad("kdtree has no nodes".into()));
        }
        let len = nodes.len();
        for (i, n) in nodes.iter().enumerate() {
            match n {
                KdNode::Split(s) => {
                    let ok_child = |c: u32| (c as usize) > i && (c as usize) < len;
                    if s.axis > 2 || !s.value.is_finite() || !ok_child(s.left) || !ok_child(s.right)
                    {
                        return Err(bad(format!(
                            "kdtree node {i}: axis must be 0..2, value finite, children in {}..{len}",
                            i + 1
                        )));
                    }
                }
                KdNode::Leaf(l) => {
                    if !l.is_valid() {
                        return Err(bad(format!(
                            "kdtree node {i}: non-finite leaf or scale ≤ 0"
                        )));
                    }
                }
            }
        }
        let steps = nodes
            .iter()
            .enumerate()
            .map(|(i, n)| Step::of(i, n))
            .collect();
        Ok(KdTreeModel {
            bounds,
            options,
            nodes,
            steps,
        })
    }

    /// Fits a tree to `samples` (module docs).
    pub fn fit(options: &KdTreeOptions, samples: &[ErrorSample]) -> Result<Self> {
        let (bounds, builder) = Builder::grown(options, samples)?;
        KdTreeModel::from_nodes(bounds, *options, builder.nodes)
    }

    /// The trees of several [`KdTreeOptions`] on the same samples, in order, each equal to
    /// [`KdTreeModel::fit`]'s. Options that differ only in `min_points` (and borrow no
    /// neighbours: `fit_points ≤ 2·min_points`) share one build: the tree of the smallest
    /// `min_points` holds every larger one's as its top (the splits do not depend on
    /// `min_points`, only whether a cell splits), which is cut out of it by the cells' sample
    /// counts. Other options are fitted one by one. The cross-validation's KD-tree candidates use
    /// it (one build per fold instead of one per candidate and fold).
    pub fn fit_nested(options: &[KdTreeOptions], samples: &[ErrorSample]) -> Result<Vec<Self>> {
        let shares = |o: &KdTreeOptions, base: &KdTreeOptions| {
            o.fit_points <= 2 * o.min_points && *o == base.with_min_points(o.min_points)
        };
        let Some(base) = options.iter().min_by_key(|o| o.min_points) else {
            return Ok(Vec::new());
        };
        if options.len() < 2 || !options.iter().all(|o| shares(o, base)) {
            return options
                .iter()
                .map(|o| KdTreeModel::fit(o, samples))
                .collect();
        }
        let (bounds, builder) = Builder::grown(base, samples)?;
        options
            .iter()
            .map(|o| {
                let mut nodes = Vec::new();
                prune(&builder.nodes, &builder.cells, o.min_points, 0, &mut nodes);
                KdTreeModel::from_nodes(bounds, *o, nodes)
            })
            .collect()
    }

    /// The nodes, root first.
    pub fn nodes(&self) -> &[KdNode] {
        &self.nodes
    }

    /// The number of leaves.
    pub fn leaf_count(&self) -> usize {
        self.nodes
            .iter()
            .filter(|n| matches!(n, KdNode::Leaf(_)))
            .count()
    }

    /// The options the tree was fitted with.
    pub fn options(&self) -> &KdTreeOptions {
        &self.options
    }
}

impl ErrorField for KdTreeModel {
    fn bounds(&self) -> &Aabb {
        &self.bounds
    }

    fn eval_unbounded(&self, p: &Point3<f64>) -> [f64; 6] {
        let mut i = 0usize;
        // Children have larger indices than parents, so at most `len` steps.
        for _ in 0..self.steps.len() {
            let Some(s) = self.steps.get(i) else {
                break;
            };
            if s.axis == Step::LEAF {
                return match self.nodes.get(s.left as usize) {
                    Some(KdNode::Leaf(l)) => l.eval(p),
                    _ => [0.0; 6],
                };
            }
            let c = p.coords.get(s.axis as usize).copied().unwrap_or(f64::NAN);
            i = if c < s.value {
                s.left as usize
            } else {
                s.right as usize
            };
        }
        [0.0; 6]
    }

    fn spec(&self) -> ModelSpec {
        ModelSpec::KdTree(self.options)
    }
}

struct Builder<'a> {
    samples: &'a [ErrorSample],
    options: &'a KdTreeOptions,
    neighbours: Option<ImmutableKdTree<f64, 3>>,
    nodes: Vec<KdNode>,
    /// Per node (same index): its cell's own linear fit and sample count, kept for
    /// [`KdTreeModel::fit_nested`], which turns split nodes back into leaves.
    cells: Vec<(KdLeaf, usize)>,
}

/// Copies the subtree at `node` of a tree built with a smaller `min_points` into `out` (in the
/// builder's pre-order, so the indices are those a direct build gives), cutting it where a cell
/// with `min_points` would not split: fewer than `2·min_points` samples, or a child with fewer
/// than `min_points` (the other stopping rules do not depend on `min_points`).
fn prune(
    nodes: &[KdNode],
    cells: &[(KdLeaf, usize)],
    min_points: usize,
    node: usize,
    out: &mut Vec<KdNode>,
) {
    let (Some(n), Some(&(leaf, count))) = (nodes.get(node), cells.get(node)) else {
        return;
    };
    let at = out.len();
    out.push(KdNode::Leaf(leaf));
    let KdNode::Split(s) = n else { return };
    let count_of = |c: u32| cells.get(c as usize).map_or(0, |c| c.1);
    if count < 2 * min_points || count_of(s.left) < min_points || count_of(s.right) < min_points {
        return;
    }
    let left = out.len() as u32;
    prune(nodes, cells, min_points, s.left as usize, out);
    let right = out.len() as u32;
    prune(nodes, cells, min_points, s.right as usize, out);
    if let Some(slot) = out.get_mut(at) {
        *slot = KdNode::Split(KdSplit { left, right, ..*s });
    }
}

impl<'a> Builder<'a> {
    /// The checks, the box (a Bernstein fit's: the data's, narrow axes widened to 1 mm) and the
    /// grown tree of [`KdTreeModel::fit`].
    fn grown(options: &'a KdTreeOptions, samples: &'a [ErrorSample]) -> Result<(Aabb, Self)> {
        options.validate().map_err(|reason| Error::BadModelSpec {
            input: ModelSpec::KdTree(*options).to_string(),
            reason,
        })?;
        if samples.len() < 4 {
            return Err(Error::TooFewSamples {
                what: "kdtree fit",
                need: 4,
                got: samples.len(),
            });
        }
        let bounds = super::bernstein::fit_box(samples)?;
        let points: Vec<[f64; 3]> = samples.iter().map(|s| [s.p.x, s.p.y, s.p.z]).collect();
        let neighbours = if options.fit_points > 2 * options.min_points {
            // Some leaves may fall short of fit_points: index the samples for borrowing.
            Some(
                ImmutableKdTree::<f64, 3>::new_from_slice(&points).map_err(|e| {
                    Error::InvalidModel {
                        reason: format!("kdtree neighbour index: {e:?}"),
                    }
                })?,
            )
        } else {
            None
        };
        let mut builder = Builder {
            samples,
            options,
            neighbours,
            nodes: Vec::new(),
            cells: Vec::new(),
        };
        let mut idx: Vec<u32> = (0..samples.len() as u32).collect();
        builder.build(&mut idx, 0)?;
        Ok((bounds, builder))
    }

    /// Builds the subtree of the samples `idx` and returns its node index.
    fn build(&mut self, idx: &mut [u32], depth: u32) -> Result<u32> {
        let node = self.nodes.len();
        let (leaf, rms) = self.fit_leaf(idx)?;
        self.nodes.push(KdNode::Leaf(leaf));
        self.cells.push((leaf, idx.len()));
        let o = self.options;
        if idx.len() < 2 * o.min_points || depth >= o.max_depth || rms <= o.residual_mm {
            return Ok(node as u32);
        }
        let (lo, hi) = extent(self.samples, idx);
        let axis = (0..3)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
            .unwrap_or(0);
        if hi[axis] - lo[axis] < 2.0 * o.min_size_mm {
            return Ok(node as u32);
        }
        let coord = |i: &u32| self.samples.get(*i as usize).map_or(0.0, |s| s.p[axis]);
        let mid = idx.len() / 2;
        idx.select_nth_unstable_by(mid, |a, b| coord(a).total_cmp(&coord(b)));
        let value = coord(&idx[mid]);
        let mut n_left = 0;
        for j in 0..idx.len() {
            if coord(&idx[j]) < value {
                idx.swap(n_left, j);
                n_left += 1;
            }
        }
        if n_left < o.min_points || idx.len() - n_left < o.min_points {
            return Ok(node as u32);
        }
        let (left_idx, right_idx) = idx.split_at_mut(n_left);
        let left = self.build(left_idx, depth + 1)?;
        let right = self.build(right_idx, depth + 1)?;
        self.nodes[node] = KdNode::Split(KdSplit {
            axis: axis as u8,
            value,
            left,
            right,
        });
        Ok(node as u32)
    }

    /// The linear fit of a cell (borrowing neighbours when it is small) and the RMS position
    /// residual over the cell's own samples.
    fn fit_leaf(&self, idx: &[u32]) -> Result<(KdLeaf, f64)> {
        let borrowed: Vec<u32>;
        let fit_idx: &[u32] = match &self.neighbours {
            Some(tree) if idx.len() < self.options.fit_points => {
                let c = centroid(self.samples, idx);
                let k = NonZeroUsize::new(self.options.fit_points).unwrap_or(NonZeroUsize::MIN);
                borrowed = tree
                    .query(&c)
                    .nearest_n::<SquaredEuclidean<f64>>(k)
                    .execute()
                    .into_iter()
                    .map(|r| r.item)
                    .collect();
                &borrowed
            }
            _ => idx,
        };
        let leaf = linear_fit(self.samples, fit_idx)?;
        let mut sum = 0.0;
        for &i in idx {
            if let Some(s) = self.samples.get(i as usize) {
                let e = leaf.eval(&s.p);
                sum += (s.e.x - e[0]).powi(2) + (s.e.y - e[1]).powi(2) + (s.e.z - e[2]).powi(2);
            }
        }
        Ok((leaf, (sum / idx.len().max(1) as f64).sqrt()))
    }
}

fn extent(samples: &[ErrorSample], idx: &[u32]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for s in idx.iter().filter_map(|&i| samples.get(i as usize)) {
        for a in 0..3 {
            lo[a] = lo[a].min(s.p[a]);
            hi[a] = hi[a].max(s.p[a]);
        }
    }
    (lo, hi)
}

fn centroid(samples: &[ErrorSample], idx: &[u32]) -> [f64; 3] {
    let mut c = [0.0; 3];
    let mut n = 0.0;
    for s in idx.iter().filter_map(|&i| samples.get(i as usize)) {
        for (ca, pa) in c.iter_mut().zip(s.p.iter()) {
            *ca += pa;
        }
        n += 1.0;
    }
    c.map(|v| if n > 0.0 { v / n } else { 0.0 })
}

/// Least-squares linear model of the six outputs over the samples `idx`, in local coordinates.
fn linear_fit(samples: &[ErrorSample], idx: &[u32]) -> Result<KdLeaf> {
    let center = centroid(samples, idx);
    let (lo, hi) = extent(samples, idx);
    let scale: [f64; 3] = std::array::from_fn(|a| {
        let h = 0.5 * (hi[a] - lo[a]);
        if h.is_finite() && h > 0.5 { h } else { 0.5 }
    });
    let mut h = Matrix4::<f64>::zeros();
    let mut rhs = [Vector4::<f64>::zeros(); 6];
    let mut n = 0usize;
    let mut w_sum = 0.0;
    for s in idx.iter().filter_map(|&i| samples.get(i as usize)) {
        let u = Vector4::new(
            1.0,
            (s.p.x - center[0]) / scale[0],
            (s.p.y - center[1]) / scale[1],
            (s.p.z - center[2]) / scale[2],
        );
        // Weighted least squares (`ErrorSample::w`).
        h += u * u.transpose() * s.w;
        for (r, y) in rhs.iter_mut().zip(s.outputs()) {
            *r += u * (y * s.w);
        }
        n += 1;
        w_sum += s.w;
    }
    if n == 0 {
        return Err(Error::TooFewSamples {
            what: "kdtree leaf",
            need: 1,
            got: 0,
        });
    }
    // A tiny ridge on the slopes keeps coplanar or collinear cells definite.
    for d in 1..4 {
        h[(d, d)] += 1e-9 * w_sum;
    }
    let chol = h.cholesky().ok_or(Error::Singular {
        what: "a kdtree leaf fit",
    })?;
    let c: Vec<[f64; 4]> = rhs
        .iter()
        .map(|r| {
            let x = chol.solve(r);
            [x[0], x[1], x[2], x[3]]
        })
        .collect();
    let row = |o: usize| c.get(o).copied().unwrap_or([0.0; 4]);
    let leaf = KdLeaf {
        center,
        scale,
        position: [row(0), row(1), row(2)],
        rotation: [row(3), row(4), row(5)],
    };
    if !leaf.is_valid() {
        return Err(Error::Singular {
            what: "a kdtree leaf fit",
        });
    }
    Ok(leaf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{down_weighted_outliers, samples, smooth};
    use nalgebra::Vector3;

    /// Linear in each of the eight octants around (0, 0, -200): piecewise linear with the splits
    /// a median tree finds on uniform data.
    fn piecewise(p: &Point3<f64>) -> [f64; 6] {
        let oct = (p.x >= 0.0) as usize + 2 * (p.y >= 0.0) as usize + 4 * (p.z >= -200.0) as usize;
        let a = oct as f64;
        [
            a + 0.01 * (a - 3.0) * p.x,
            -a + 0.02 * p.y,
            0.5 * a - 0.003 * (a + 1.0) * (p.z + 200.0),
            1e-3 * a,
            -2e-4 * p.x,
            1e-5 * a * p.y,
        ]
    }

    /// The descent over the compact steps reaches the leaf the nodes themselves lead to (the
    /// descent they replaced, kept here as the reference): the same bits at points inside, on
    /// the splits, outside the box and not finite.
    #[test]
    fn the_steps_descend_as_the_nodes_do() {
        fn by_nodes(m: &KdTreeModel, p: &Point3<f64>) -> [f64; 6] {
            let mut i = 0usize;
            for _ in 0..m.nodes.len() {
                match m.nodes.get(i) {
                    Some(KdNode::Split(s)) => {
                        let c = p.coords.get(s.axis as usize).copied().unwrap_or(f64::NAN);
                        i = if c < s.value {
                            s.left as usize
                        } else {
                            s.right as usize
                        };
                    }
                    Some(KdNode::Leaf(l)) => return l.eval(p),
                    None => break,
                }
            }
            [0.0; 6]
        }
        let s = samples(3000, 5, 0.02, piecewise);
        let m = KdTreeModel::fit(&KdTreeOptions::default(), &s).unwrap();
        assert!(m.leaf_count() > 8);
        let mut points: Vec<Point3<f64>> = s.iter().map(|s| s.p).collect();
        for n in m.nodes() {
            if let KdNode::Split(sp) = n {
                let mut p = s[0].p;
                p[sp.axis as usize] = sp.value;
                points.push(p);
            }
        }
        points.extend([
            Point3::new(1e4, -1e4, 0.0),
            Point3::new(f64::NAN, 0.0, -200.0),
            Point3::new(0.0, f64::INFINITY, -200.0),
        ]);
        for p in &points {
            let (a, b) = (m.eval_unbounded(p), by_nodes(&m, p));
            assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits), "{p:?}");
        }
    }

    #[test]
    fn honours_sample_weights() {
        let clean = samples(3000, 12, 0.02, smooth);
        let bad = down_weighted_outliers(&clean);
        let unweighted: Vec<ErrorSample> = bad.iter().map(|s| s.with_weight(1.0)).collect();
        let opts = KdTreeOptions::default();
        let err = |m: &KdTreeModel| {
            clean
                .iter()
                .map(|s| {
                    let (e, t) = (m.eval(&s.p).unwrap(), smooth(&s.p));
                    (e[0] - t[0]).abs()
                })
                .sum::<f64>()
                / clean.len() as f64
        };
        let (ew, eu) = (
            err(&KdTreeModel::fit(&opts, &bad).unwrap()),
            err(&KdTreeModel::fit(&opts, &unweighted).unwrap()),
        );
        assert!(ew < 0.3 * eu, "weighted {ew} mm, unweighted {eu} mm");
    }

    #[test]
    fn fits_piecewise_linear_field_exactly() {
        // Octant-aligned data on a grid so that medians fall exactly on the octant boundaries.
        let mut s = Vec::new();
        for i in 0..16 {
            for j in 0..16 {
                for k in 0..16 {
                    let p = Point3::new(
                        -93.75 + 12.5 * i as f64,
                        -75.0 + 10.0 * j as f64,
                        -293.75 + 12.5 * k as f64,
                    );
                    let f = piecewise(&p);
                    s.push(ErrorSample {
                        p,
                        e: Vector3::new(f[0], f[1], f[2]),
                        r: Vector3::new(f[3], f[4], f[5]),
                        a: Vector3::z(),
                        w: 1.0,
                        axis_only: false,
                    });
                }
            }
        }
        let o = KdTreeOptions::default()
            .with_min_points(64)
            .with_residual_mm(1e-9);
        let m = KdTreeModel::fit(&o, &s).unwrap();
        assert!(m.leaf_count() >= 8, "{} leaves", m.leaf_count());
        for c in samples(300, 11, 0.0, piecewise) {
            // The median splits of the grid lie half a grid step beside the octant boundaries.
            if c.p.x.abs() < 6.25 || c.p.y.abs() < 5.0 || (c.p.z + 200.0).abs() < 6.25 {
                continue;
            }
            let Some(e) = m.eval(&c.p) else { continue };
            let t = piecewise(&c.p);
            for o in 0..6 {
                assert!(
                    (e[o] - t[o]).abs() < 1e-6,
                    "output {o}: {} vs {} at {:?}",
                    e[o],
                    t[o],
                    c.p
                );
            }
        }
    }

    #[test]
    fn fits_smooth_field_sensibly() {
        let s = samples(4000, 12, 0.0, smooth);
        let m = KdTreeModel::fit(&KdTreeOptions::default(), &s).unwrap();
        let check = samples(500, 13, 0.0, smooth);
        let (mut err, mut base, mut n) = (0.0, 0.0, 0);
        for c in &check {
            if let Some(e) = m.eval(&c.p) {
                err += (c.e - Vector3::new(e[0], e[1], e[2])).norm();
                base += c.e.norm();
                n += 1;
            }
        }
        let (err, base) = (err / n as f64, base / n as f64);
        assert!(err < 0.15, "mean error {err} mm (field mean {base} mm)");
        assert!(err < 0.05 * base, "mean error {err} mm vs field {base} mm");
    }

    #[test]
    fn small_leaves_borrow_neighbours() {
        let s = samples(600, 14, 0.02, smooth);
        let o = KdTreeOptions::default()
            .with_min_points(4)
            .with_fit_points(20)
            .with_residual_mm(0.0)
            .with_min_size_mm(0.0);
        let m = KdTreeModel::fit(&o, &s).unwrap();
        assert!(m.leaf_count() > 60, "{} leaves", m.leaf_count());
        for c in samples(200, 15, 0.0, smooth) {
            if let Some(e) = m.eval(&c.p) {
                assert!(e.iter().all(|v| v.is_finite()));
                assert!((c.e - Vector3::new(e[0], e[1], e[2])).norm() < 1.0);
            }
        }
    }

    #[test]
    fn planar_data_get_a_usable_box() {
        let mut s = samples(400, 17, 0.0, smooth);
        for x in &mut s {
            x.p.z = -200.0;
        }
        let m = KdTreeModel::fit(&KdTreeOptions::default(), &s).unwrap();
        assert!(m.eval(&Point3::new(0.0, 0.0, -200.3)).is_some());
        assert!(m.eval(&Point3::new(0.0, 0.0, -201.0)).is_none());
    }

    #[test]
    fn nested_trees_equal_their_own_fits() {
        let s = samples(3000, 18, 0.02, smooth);
        let base = KdTreeOptions::default().with_residual_mm(0.0);
        let sizes = [384, 16, 48, 128];
        let opts: Vec<KdTreeOptions> = sizes.iter().map(|&m| base.with_min_points(m)).collect();
        let nested = KdTreeModel::fit_nested(&opts, &s).unwrap();
        assert_eq!(nested.len(), opts.len());
        for (o, m) in opts.iter().zip(&nested) {
            assert_eq!(
                *m,
                KdTreeModel::fit(o, &s).unwrap(),
                "min_points {}",
                o.min_points
            );
        }
        // Distinct trees, so the cut is exercised.
        assert!(nested[1].leaf_count() > nested[2].leaf_count());
        assert!(nested[2].leaf_count() > nested[0].leaf_count());
        // Options that borrow neighbours or differ otherwise are fitted one by one.
        let mixed = [base.with_min_points(4), base.with_min_size_mm(30.0)];
        let each = KdTreeModel::fit_nested(&mixed, &s).unwrap();
        for (o, m) in mixed.iter().zip(&each) {
            assert_eq!(*m, KdTreeModel::fit(o, &s).unwrap());
        }
        assert!(KdTreeModel::fit_nested(&[], &s).unwrap().is_empty());
    }

    #[test]
    fn loading_checks_structure() {
        let s = samples(300, 16, 0.0, smooth);
        let m = KdTreeModel::fit(&KdTreeOptions::default().with_min_points(20), &s).unwrap();
        let v = serde_json::to_value(&m).unwrap();
        assert_eq!(serde_json::from_value::<KdTreeModel>(v.clone()).unwrap(), m);
        let mut bad = v.clone();
        bad["nodes"][0] =
            serde_json::json!({"split": {"axis": 0, "value": 0.0, "left": 0, "right": 1}});
        let err = serde_json::from_value::<KdTreeModel>(bad)
            .unwrap_err()
            .to_string();
        assert!(err.contains("kdtree node 0"), "{err}");
    }
}
