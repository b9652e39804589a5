//! The descriptor index: exact k-nearest-neighbour and radius search over
//! descriptors, by a flat scan or through a KD-tree over a PCA projection.
//!
//! The projected search is exact by construction: the projection `P` has
//! orthonormal rows, so `|P(x - q)| <= |x - q|`. Candidates come from the
//! tree; their exact distances give a k-th best distance `D`; every entry
//! that could beat `D` has a projected distance under `D`, and a radius
//! query in the projected space at `D` collects all of them.

use std::collections::HashSet;
use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::whiten::Principal;

/// A search result: an entry and its squared Euclidean distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Index of the entry (insertion order).
    pub index: usize,
    /// Squared Euclidean distance to the query.
    pub distance_sq: f32,
}

/// Entries a search must skip: recent frames, so that a robot does not
/// "recognise" the place it has just been.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Exclude {
    /// Search everything.
    #[default]
    None,
    /// Skip entries inserted after this index.
    AfterIndex(usize),
    /// Skip entries whose timestamp is after this time (s).
    AfterTime(f64),
}

/// How the index searches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// An exact scan over every entry: the reference.
    Flat,
    /// A kiddo KD-tree over a PCA projection to `dims` dimensions (8, 16
    /// or 32), with exact re-ranking: the same answers as `Flat`.
    ProjectedKdTree {
        /// Projected dimensions: 8, 16 or 32.
        dims: usize,
    },
}

impl Default for Backend {
    /// The projected tree with 16 dimensions (docs/benchmarks.md).
    fn default() -> Self {
        Self::ProjectedKdTree { dims: 16 }
    }
}

enum Tree {
    D8(ImmutableKdTree<f32, 8>),
    D16(ImmutableKdTree<f32, 16>),
    D32(ImmutableKdTree<f32, 32>),
}

fn arrays<const K: usize>(flat: &[f32]) -> Vec<[f32; K]> {
    flat.chunks_exact(K)
        .map(|c| {
            let mut a = [0.0; K];
            a.copy_from_slice(c);
            a
        })
        .collect()
}

fn fixed<const K: usize>(q: &[f32]) -> [f32; K] {
    let mut a = [0.0; K];
    a.copy_from_slice(&q[..K]);
    a
}

impl Tree {
    fn build(dims: usize, flat: &[f32]) -> Option<Self> {
        match dims {
            8 => ImmutableKdTree::new_from_slice(&arrays::<8>(flat))
                .ok()
                .map(Self::D8),
            16 => ImmutableKdTree::new_from_slice(&arrays::<16>(flat))
                .ok()
                .map(Self::D16),
            32 => ImmutableKdTree::new_from_slice(&arrays::<32>(flat))
                .ok()
                .map(Self::D32),
            _ => None,
        }
    }

    fn nearest(&self, q: &[f32], n: usize) -> Vec<usize> {
        let Some(n) = NonZeroUsize::new(n) else {
            return Vec::new();
        };
        macro_rules! go {
            ($t:expr, $k:literal) => {
                $t.query(&fixed::<$k>(q))
                    .nearest_n::<SquaredEuclidean<f32>>(n)
                    .execute()
                    .into_iter()
                    .map(|r| r.item as usize)
                    .collect()
            };
        }
        match self {
            Self::D8(t) => go!(t, 8),
            Self::D16(t) => go!(t, 16),
            Self::D32(t) => go!(t, 32),
        }
    }

    fn within(&self, q: &[f32], r2: f32) -> Vec<usize> {
        macro_rules! go {
            ($t:expr, $k:literal) => {
                $t.query(&fixed::<$k>(q))
                    .within::<SquaredEuclidean<f32>>(r2)
                    .unsorted()
                    .execute()
                    .into_iter()
                    .map(|r| r.item as usize)
                    .collect()
            };
        }
        match self {
            Self::D8(t) => go!(t, 8),
            Self::D16(t) => go!(t, 16),
            Self::D32(t) => go!(t, 32),
        }
    }
}

/// A PCA projection with its tree over the first `indexed` entries.
struct Projected {
    dims: usize,
    mean: Vec<f32>,
    /// `dims x dim`, row-major, orthonormal rows.
    basis: Vec<f32>,
    tree: Tree,
    indexed: usize,
    /// Share of the descriptors' variance the projection keeps.
    explained: f64,
    /// Entries when it was fitted.
    fitted_on: usize,
}

/// Below this share of variance kept by the projection, its bound prunes too
/// little and the tree is slower than the scan (measured: isotropic 256-d
/// clusters, docs/benchmarks.md); the index then scans.
pub const MIN_EXPLAINED_VARIANCE: f64 = 0.8;

impl Projected {
    fn project(&self, x: &[f32], out: &mut [f32]) {
        let dim = self.mean.len();
        for (r, o) in out.iter_mut().enumerate() {
            let row = &self.basis[r * dim..(r + 1) * dim];
            *o = row
                .iter()
                .zip(x)
                .zip(&self.mean)
                .map(|((b, v), m)| b * (v - m))
                .sum();
        }
    }

    /// Fits the projection on `data` (`n x dim`) and indexes all of it.
    fn fit(dims: usize, dim: usize, data: &[f32]) -> Option<Self> {
        let n = data.len() / dim;
        if n == 0 || dims > dim {
            return None;
        }
        // Fit on at most 20 000 evenly spaced entries: enough for the leading directions.
        let step = n.div_ceil(20_000).max(1);
        let rows: Vec<usize> = (0..n).step_by(step).collect();
        let pca = Principal::of_rows(dim, data, &rows)?;
        let total: f64 = pca.variances.iter().sum();
        let kept: f64 = pca.variances[..dims].iter().sum();
        let explained = if total > 0.0 { kept / total } else { 1.0 };
        let mut basis = vec![0.0f32; dims * dim];
        for r in 0..dims {
            for c in 0..dim {
                basis[r * dim + c] = pca.axes[(c, r)] as f32;
            }
        }
        let mean = pca.mean;
        let mut out = Self {
            dims,
            mean: mean.iter().map(|&m| m as f32).collect(),
            basis,
            tree: Tree::D8(ImmutableKdTree::new_from_slice(&[[0.0; 8]]).ok()?),
            indexed: n,
            explained,
            fitted_on: n,
        };
        if explained < MIN_EXPLAINED_VARIANCE {
            return Some(out.without_tree());
        }
        let mut points = vec![0.0f32; n * dims];
        points
            .par_chunks_mut(dims)
            .enumerate()
            .for_each(|(i, p)| out.project(&data[i * dim..(i + 1) * dim], p));
        out.tree = Tree::build(dims, &points)?;
        Some(out)
    }

    /// A projection whose bound would prune too little: no tree, and
    /// `indexed = 0` so that every entry is scanned.
    fn without_tree(mut self) -> Self {
        self.indexed = 0;
        self
    }
}

/// Squared Euclidean distance, over fixed lanes so that it vectorises.
#[inline(always)]
fn distance_sq(a: &[f32], b: &[f32]) -> f32 {
    const L: usize = 16;
    let n = a.len().min(b.len());
    let full = n - n % L;
    let mut acc = [0.0f32; L];
    for base in (0..full).step_by(L) {
        let (x, y) = (&a[base..base + L], &b[base..base + L]);
        for l in 0..L {
            let d = x[l] - y[l];
            acc[l] += d * d;
        }
    }
    let mut s: f32 = acc.iter().sum();
    for i in full..n {
        let d = a[i] - b[i];
        s += d * d;
    }
    s
}

/// The k best so far, ordered by `(distance, index)` so that ties break the
/// same way in every backend. The worst kept item is cached: most
/// candidates lose to it and cost one comparison.
struct TopK {
    k: usize,
    items: Vec<Neighbour>,
    worst: usize,
}

fn worse(a: &Neighbour, b: &Neighbour) -> bool {
    (a.distance_sq, a.index) > (b.distance_sq, b.index)
}

impl TopK {
    fn new(k: usize) -> Self {
        Self {
            k,
            items: Vec::with_capacity(k + 1),
            worst: 0,
        }
    }

    /// The k-th best distance, or infinity while fewer than k are held.
    fn bound(&self) -> f32 {
        if self.items.len() < self.k {
            f32::INFINITY
        } else {
            self.items[self.worst].distance_sq
        }
    }

    fn find_worst(&mut self) {
        let mut w = 0;
        for i in 1..self.items.len() {
            if worse(&self.items[i], &self.items[w]) {
                w = i;
            }
        }
        self.worst = w;
    }

    #[inline(always)]
    fn push(&mut self, n: Neighbour) {
        if self.items.len() < self.k {
            self.items.push(n);
            if self.items.len() == self.k {
                self.find_worst();
            }
        } else if worse(&self.items[self.worst], &n) {
            self.items[self.worst] = n;
            self.find_worst();
        }
    }

    fn into_sorted(mut self) -> Vec<Neighbour> {
        self.items.sort_by(|a, b| {
            a.distance_sq
                .total_cmp(&b.distance_sq)
                .then(a.index.cmp(&b.index))
        });
        self.items
    }
}

/// Descriptors with exact search. Entries are numbered in insertion order.
pub struct DescriptorIndex {
    dim: usize,
    backend: Backend,
    data: Vec<f32>,
    times: Vec<f64>,
    projected: Option<Projected>,
}

impl std::fmt::Debug for DescriptorIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DescriptorIndex")
            .field("dim", &self.dim)
            .field("len", &self.len())
            .field("backend", &self.backend)
            .field("indexed", &self.projected.as_ref().map_or(0, |p| p.indexed))
            .finish()
    }
}

/// Entries below which the projected backend scans instead of building a tree.
const MIN_TREE: usize = 64;

impl DescriptorIndex {
    /// An empty index of `dim`-dimensional descriptors.
    pub fn new(dim: usize, backend: Backend) -> Result<Self> {
        if dim == 0 {
            return Err(Error::Invalid {
                what: "dimension 0".into(),
            });
        }
        if let Backend::ProjectedKdTree { dims } = backend
            && (!matches!(dims, 8 | 16 | 32) || dims > dim)
        {
            return Err(Error::Invalid {
                what: format!(
                    "projected dimensions {dims} (8, 16 or 32, at most the descriptor's {dim})"
                ),
            });
        }
        Ok(Self {
            dim,
            backend,
            data: Vec::new(),
            times: Vec::new(),
            projected: None,
        })
    }

    /// An index of a batch (`descriptors` is `n x dim`, row-major), with
    /// optional timestamps (default: the entry's index).
    pub fn from_batch(
        dim: usize,
        descriptors: &[f32],
        times: Option<&[f64]>,
        backend: Backend,
    ) -> Result<Self> {
        let mut index = Self::new(dim, backend)?;
        index.check(descriptors)?;
        let n = descriptors.len() / dim;
        if let Some(t) = times
            && t.len() != n
        {
            return Err(Error::Invalid {
                what: format!("{} timestamps for {n} descriptors", t.len()),
            });
        }
        index.data = descriptors.to_vec();
        index.times = times.map_or_else(|| (0..n).map(|i| i as f64).collect(), <[f64]>::to_vec);
        index.rebuild();
        Ok(index)
    }

    fn check(&self, d: &[f32]) -> Result<()> {
        if !d.len().is_multiple_of(self.dim) {
            return Err(Error::Invalid {
                what: format!(
                    "a batch of {} values is not a whole number of {}-d descriptors",
                    d.len(),
                    self.dim
                ),
            });
        }
        if let Some(at) = d.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                index: at / self.dim,
                component: at % self.dim,
            });
        }
        Ok(())
    }

    /// Adds one descriptor (online loop closure); returns its index. The
    /// projected backend refits and rebuilds its tree when the entries
    /// outside it grow past a quarter of those inside; until then they are
    /// scanned exactly.
    pub fn insert(&mut self, descriptor: &[f32], time: f64) -> Result<usize> {
        if descriptor.len() != self.dim {
            return Err(Error::Dimension {
                expected: self.dim,
                got: descriptor.len(),
            });
        }
        self.check(descriptor)?;
        self.data.extend_from_slice(descriptor);
        self.times.push(time);
        let n = self.len();
        let fitted = self.projected.as_ref().map_or(0, |p| p.fitted_on);
        if matches!(self.backend, Backend::ProjectedKdTree { .. })
            && n >= MIN_TREE
            && n - fitted > (fitted / 4).max(MIN_TREE)
        {
            self.rebuild();
        }
        Ok(n - 1)
    }

    fn rebuild(&mut self) {
        self.projected = match self.backend {
            Backend::ProjectedKdTree { dims } if self.len() >= MIN_TREE => {
                Projected::fit(dims, self.dim, &self.data)
            }
            _ => None,
        };
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.data.len() / self.dim
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The backend.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// For the projected backend, the share of variance its projection
    /// keeps, and whether a tree is in use (it is not below
    /// [`MIN_EXPLAINED_VARIANCE`], where the scan is faster).
    pub fn projection(&self) -> Option<(f64, bool)> {
        self.projected
            .as_ref()
            .map(|p| (p.explained, p.indexed > 0))
    }

    /// Entry `i`'s descriptor.
    pub fn descriptor(&self, i: usize) -> Option<&[f32]> {
        self.data.get(i * self.dim..(i + 1) * self.dim)
    }

    /// Entry `i`'s timestamp.
    pub fn time(&self, i: usize) -> Option<f64> {
        self.times.get(i).copied()
    }

    fn allowed(&self, i: usize, exclude: Exclude) -> bool {
        match exclude {
            Exclude::None => true,
            Exclude::AfterIndex(last) => i <= last,
            Exclude::AfterTime(t) => self.times[i] <= t,
        }
    }

    #[inline(always)]
    fn exact(&self, q: &[f32], i: usize) -> Neighbour {
        Neighbour {
            index: i,
            distance_sq: distance_sq(q, &self.data[i * self.dim..(i + 1) * self.dim]),
        }
    }

    fn check_query(&self, q: &[f32]) -> Result<()> {
        if q.len() != self.dim {
            return Err(Error::Dimension {
                expected: self.dim,
                got: q.len(),
            });
        }
        if let Some(c) = q.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                index: 0,
                component: c,
            });
        }
        if self.is_empty() {
            return Err(Error::Empty);
        }
        Ok(())
    }

    /// The `k` nearest entries to `q`, nearest first (ties by index).
    pub fn search(&self, q: &[f32], k: usize, exclude: Exclude) -> Result<Vec<Neighbour>> {
        self.check_query(q)?;
        Ok(pulp::Arch::new().dispatch(SearchOp {
            index: self,
            q,
            k,
            exclude,
        }))
    }

    /// Many queries (`n x dim`) in parallel.
    pub fn search_batch(
        &self,
        queries: &[f32],
        k: usize,
        exclude: Exclude,
    ) -> Result<Vec<Vec<Neighbour>>> {
        self.check(queries)?;
        queries
            .par_chunks(self.dim)
            .map(|q| self.search(q, k, exclude))
            .collect()
    }

    /// Every entry within `radius` (Euclidean) of `q`, nearest first.
    pub fn within(&self, q: &[f32], radius: f32, exclude: Exclude) -> Result<Vec<Neighbour>> {
        self.check_query(q)?;
        if !(radius.is_finite() && radius >= 0.0) {
            return Err(Error::Invalid {
                what: format!("radius {radius}"),
            });
        }
        let r2 = radius * radius;
        let mut out: Vec<Neighbour> = match self.projected.as_ref().filter(|p| p.indexed > 0) {
            None => (0..self.len()).map(|i| self.exact(q, i)).collect(),
            Some(p) => {
                let mut pq = vec![0.0; p.dims];
                p.project(q, &mut pq);
                let mut v: Vec<Neighbour> = p
                    .tree
                    .within(&pq, slack(r2))
                    .into_iter()
                    .map(|i| self.exact(q, i))
                    .collect();
                v.extend((p.indexed..self.len()).map(|i| self.exact(q, i)));
                v
            }
        };
        out.retain(|n| n.distance_sq <= r2 && self.allowed(n.index, exclude));
        out.sort_by(|a, b| {
            a.distance_sq
                .total_cmp(&b.distance_sq)
                .then(a.index.cmp(&b.index))
        });
        Ok(out)
    }

    #[inline(always)]
    fn knn(&self, q: &[f32], k: usize, exclude: Exclude) -> Vec<Neighbour> {
        let mut top = TopK::new(k.max(1));
        let Some(p) = &self.projected else {
            for i in (0..self.len()).filter(|&i| self.allowed(i, exclude)) {
                top.push(self.exact(q, i));
            }
            return top.into_sorted();
        };
        // Entries added since the tree was built: exactly.
        for i in (p.indexed..self.len()).filter(|&i| self.allowed(i, exclude)) {
            top.push(self.exact(q, i));
        }
        if p.indexed == 0 {
            return top.into_sorted();
        }
        let mut pq = vec![0.0; p.dims];
        p.project(q, &mut pq);
        let mut seen = HashSet::new();
        let mut want = (4 * k).clamp(1, p.indexed);
        loop {
            for i in p.tree.nearest(&pq, want) {
                if seen.insert(i) && self.allowed(i, exclude) {
                    top.push(self.exact(q, i));
                }
            }
            if top.items.len() >= k || want >= p.indexed {
                break;
            }
            want = (want * 2).min(p.indexed);
        }
        let bound = top.bound();
        if bound.is_finite() {
            // Anything that could beat the k-th best lies within it in the projection.
            for i in p.tree.within(&pq, slack(bound)) {
                if seen.insert(i) && self.allowed(i, exclude) {
                    top.push(self.exact(q, i));
                }
            }
        }
        top.into_sorted()
    }
}

/// A radius a little larger than `r2`, so that rounding in the projected
/// coordinates can never drop an entry the exact distance would keep.
fn slack(r2: f32) -> f32 {
    r2 * (1.0 + 1e-4) + 1e-6
}

struct SearchOp<'a> {
    index: &'a DescriptorIndex,
    q: &'a [f32],
    k: usize,
    exclude: Exclude,
}

impl pulp::WithSimd for SearchOp<'_> {
    type Output = Vec<Neighbour>;
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) -> Self::Output {
        self.index.knn(self.q, self.k, self.exclude)
    }
}

/// The raw parts, for saving.
pub(crate) fn parts(index: &DescriptorIndex) -> (&[f32], &[f64]) {
    (&index.data, &index.times)
}
