//! Ground truth by position: which frames are the same place. A kiddo tree
//! over 2D positions answers the radius queries (8.5x faster than a brute
//! force over 20 000 poses, CANDLE-NOTES.md).

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Positions on the ground plane with radius queries.
pub struct PositionIndex {
    tree: Option<ImmutableKdTree<f64, 2>>,
    len: usize,
}

impl std::fmt::Debug for PositionIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PositionIndex")
            .field("len", &self.len)
            .finish()
    }
}

impl PositionIndex {
    /// An index over `points` (x, y in metres); item `i` is `points[i]`.
    /// Non-finite points are never returned.
    pub fn new(points: &[[f64; 2]]) -> Self {
        // kiddo needs finite coordinates; park non-finite ones far away
        // where no finite query with a finite radius reaches them.
        let clean: Vec<[f64; 2]> = points
            .iter()
            .map(|p| {
                if p.iter().all(|v| v.is_finite()) {
                    *p
                } else {
                    [1e300, 1e300]
                }
            })
            .collect();
        let tree = if clean.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(&clean).ok()
        };
        Self {
            tree,
            len: points.len(),
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Items within `radius_m` of `q` (inclusive), nearest first.
    pub fn within(&self, q: [f64; 2], radius_m: f64) -> Vec<usize> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        if !(q.iter().all(|v| v.is_finite()) && radius_m.is_finite() && radius_m >= 0.0) {
            return Vec::new();
        }
        tree.query(&q)
            .within::<SquaredEuclidean<f64>>(radius_m * radius_m)
            .execute()
            .into_iter()
            .map(|r| r.item as usize)
            .collect()
    }
}
