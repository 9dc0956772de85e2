//! A point index for nearest-neighbour and radius queries.

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use nalgebra::Point3;

/// A static nearest-neighbour index over points: a uniform grid for queries bounded by a
/// radius of a few cells (the contact and refinement queries, which look only a few mm
/// around a point and mostly find nothing), and a k-d tree from the `kiddo` crate, built on
/// the first query the grid cannot answer (an unbounded nearest neighbour far away).
pub struct PointIndex {
    points: Vec<[f64; 3]>,
    grid: Grid,
    tree: std::sync::OnceLock<Option<KdTree>>,
}

/// Cells the grid may have per indexed point: few enough that building it stays linear and
/// small, enough that an occupied cell holds a handful of points.
const GRID_CELLS_PER_POINT: usize = 2;
/// A bounded query that would visit more cells than this goes to the k-d tree instead.
const GRID_MAX_VISIT: usize = 125;

/// The grid's cell grows by this factor until the cell budget holds.
const GRID_CELL_GROWTH: f64 = 1.25;

/// The k-d tree behind the grid (32 points a leaf, kiddo's default bucket).
type KdTree = ImmutableKdTree<f64, u32, 3, 32>;

/// Points bucketed by cube cells (counting sort: each cell's points are contiguous).
struct Grid {
    lo: [f64; 3],
    inv_cell: f64,
    dims: [usize; 3],
    /// Start of each cell's points in `pts`; one entry more than there are cells.
    starts: Vec<u32>,
    pts: Vec<[f64; 3]>,
    ids: Vec<u32>,
}

impl Grid {
    fn new(points: &[[f64; 3]]) -> Grid {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if points.is_empty() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let ext = [0, 1, 2].map(|k| (hi[k] - lo[k]).max(0.0));
        let budget = (GRID_CELLS_PER_POINT * points.len()).max(1);
        let count = |c: f64| -> [usize; 3] { ext.map(|e| (e / c).floor() as usize + 1) };
        // Start from the cell of a uniformly filled box, grow until the budget holds (flat or
        // thin sets fill far less than their box).
        let vol = ext.iter().map(|e| e.max(1e-3)).product::<f64>();
        let mut cell = libm::cbrt(vol / budget as f64).max(1e-6);
        let mut dims = count(cell);
        while dims.iter().product::<usize>() > budget {
            cell *= GRID_CELL_GROWTH;
            dims = count(cell);
        }
        let inv_cell = 1.0 / cell;
        let n_cells = dims.iter().product::<usize>();
        let cell_of = |p: &[f64; 3]| -> usize {
            let c = [0, 1, 2].map(|k| (((p[k] - lo[k]) * inv_cell) as usize).min(dims[k] - 1));
            (c[2] * dims[1] + c[1]) * dims[0] + c[0]
        };
        let mut starts = vec![0u32; n_cells + 1];
        let cells: Vec<usize> = points.iter().map(cell_of).collect();
        for &c in &cells {
            starts[c + 1] += 1;
        }
        for c in 0..n_cells {
            starts[c + 1] += starts[c];
        }
        let mut fill: Vec<u32> = starts[..n_cells].to_vec();
        let mut pts = vec![[0.0; 3]; points.len()];
        let mut ids = vec![0u32; points.len()];
        for (i, &c) in cells.iter().enumerate() {
            let slot = fill[c] as usize;
            fill[c] += 1;
            pts[slot] = points[i];
            ids[slot] = i as u32;
        }
        Grid {
            lo,
            inv_cell,
            dims,
            starts,
            pts,
            ids,
        }
    }

    /// Inclusive cell ranges per axis covering the ball (p, r), clipped to the grid; `None`
    /// when the ball misses the grid.
    #[inline]
    fn range(&self, p: &[f64; 3], r: f64) -> Option<[(usize, usize); 3]> {
        let mut out = [(0, 0); 3];
        for k in 0..3 {
            let a = (p[k] - r - self.lo[k]) * self.inv_cell;
            let b = (p[k] + r - self.lo[k]) * self.inv_cell;
            if b < 0.0 || a >= self.dims[k] as f64 || a.is_nan() || b.is_nan() {
                return None;
            }
            out[k] = (
                (a.max(0.0) as usize).min(self.dims[k] - 1),
                (b as usize).min(self.dims[k] - 1),
            );
        }
        Some(out)
    }

    fn cells_in(range: &[(usize, usize); 3]) -> usize {
        range.iter().map(|(a, b)| b - a + 1).product()
    }

    /// Calls `f(id, squared distance)` for every point within `r` of `p` until it returns
    /// true; returns whether it did.
    #[inline]
    fn visit(
        &self,
        p: &[f64; 3],
        range: &[(usize, usize); 3],
        r: f64,
        mut f: impl FnMut(u32, f64) -> bool,
    ) -> bool {
        let r2 = r * r;
        let [(x0, x1), (y0, y1), (z0, z1)] = *range;
        for z in z0..=z1 {
            for y in y0..=y1 {
                if self.scan_row(p, z, y, x0, x1, r2, &mut f) {
                    return true;
                }
            }
        }
        false
    }
}

impl Grid {
    /// The points of cells x0..=x1 of row (z, y) within sqrt(r2) of `p`, to `f` until it
    /// returns true (then true): the inner loop of both visiting orders.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    fn scan_row(
        &self,
        p: &[f64; 3],
        z: usize,
        y: usize,
        x0: usize,
        x1: usize,
        r2: f64,
        f: &mut impl FnMut(u32, f64) -> bool,
    ) -> bool {
        let row = (z * self.dims[1] + y) * self.dims[0];
        let (s, e) = (
            self.starts[row + x0] as usize,
            self.starts[row + x1 + 1] as usize,
        );
        // Zipped slices: one bounds check per row, not two per point.
        for (q, &id) in self.pts[s..e].iter().zip(&self.ids[s..e]) {
            let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2);
            if d2 <= r2 && f(id, d2) {
                return true;
            }
        }
        false
    }

    /// As [`Grid::visit`], the rows of cells (z, y) in order of their distance from the
    /// query's row, the nearest first.
    #[inline]
    fn visit_centre_out(
        &self,
        p: &[f64; 3],
        range: &[(usize, usize); 3],
        r: f64,
        mut f: impl FnMut(u32, f64) -> bool,
    ) -> bool {
        let r2 = r * r;
        let [(x0, x1), (y0, y1), (z0, z1)] = *range;
        let centre = |k: usize, a: usize, b: usize| {
            let c = ((p[k] - self.lo[k]) * self.inv_cell).max(0.0) as usize;
            c.clamp(a, b)
        };
        let (yc, zc) = (centre(1, y0, y1), centre(2, z0, z1));
        for z in CentreOut::new(zc, z0, z1) {
            for y in CentreOut::new(yc, y0, y1) {
                if self.scan_row(p, z, y, x0, x1, r2, &mut f) {
                    return true;
                }
            }
        }
        false
    }
}

/// The integers of `lo..=hi` from `c` outwards: c, c + 1, c - 1, c + 2, ...
struct CentreOut {
    c: usize,
    lo: usize,
    hi: usize,
    step: usize,
}

impl CentreOut {
    fn new(c: usize, lo: usize, hi: usize) -> CentreOut {
        CentreOut { c, lo, hi, step: 0 }
    }
}

impl Iterator for CentreOut {
    type Item = usize;
    fn next(&mut self) -> Option<usize> {
        // Steps 0, 1, 2, 3, ... are c, c + 1, c - 1, c + 2, c - 2, ...; skip those outside.
        loop {
            let k = self.step;
            let off = k.div_ceil(2);
            if off > (self.hi - self.lo) {
                return None;
            }
            self.step += 1;
            let v = if k % 2 == 1 {
                self.c.checked_add(off).filter(|&v| v <= self.hi)
            } else {
                self.c.checked_sub(off).filter(|&v| v >= self.lo)
            };
            if v.is_some() {
                return v;
            }
        }
    }
}

impl PointIndex {
    /// Index `points`; item `i` of a query answer is `points[i]`.
    pub fn new(points: &[Point3<f64>]) -> Self {
        let arr: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        PointIndex {
            grid: Grid::new(&arr),
            points: arr,
            tree: std::sync::OnceLock::new(),
        }
    }

    fn tree(&self) -> Option<&KdTree> {
        self.tree
            .get_or_init(|| {
                (!self.points.is_empty()).then(|| ImmutableKdTree::new_from_slice(&self.points))
            })
            .as_ref()
    }

    /// The nearest indexed point: (index, distance). `None` when the index is empty.
    #[inline]
    pub fn nearest(&self, p: &Point3<f64>) -> Option<(usize, f64)> {
        if self.points.is_empty() {
            return None;
        }
        // Most queries lie near the points: try the grid's neighbourhood of the query first;
        // a point found within that radius is the nearest of all.
        let r = 1.0 / self.grid.inv_cell;
        if let Some(found) = self.nearest_within(p, r) {
            return Some(found);
        }
        let t = self.tree()?;
        let nn = t.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z]);
        Some((nn.item as usize, nn.distance.sqrt()))
    }

    /// The nearest indexed point within `r` of `p` (distance at most `r`): (index, distance).
    /// Ties go to the smaller index.
    #[inline]
    pub fn nearest_within(&self, p: &Point3<f64>, r: f64) -> Option<(usize, f64)> {
        if self.points.is_empty() || r.is_nan() || r < 0.0 {
            return None;
        }
        let q = [p.x, p.y, p.z];
        let range = if r.is_finite() {
            self.grid.range(&q, r)
        } else {
            None
        };
        match range {
            None if r.is_finite() => None,
            Some(range) if Grid::cells_in(&range) <= GRID_MAX_VISIT => {
                let mut best: Option<(u32, f64)> = None;
                self.grid.visit(&q, &range, r, |id, d2| {
                    if best.is_none_or(|(b, bd)| d2 < bd || (d2 == bd && id < b)) {
                        best = Some((id, d2));
                    }
                    false
                });
                best.map(|(id, d2)| (id as usize, d2.sqrt()))
            }
            _ => {
                let t = self.tree()?;
                let nn = t.nearest_one::<SquaredEuclidean>(&q);
                let d = nn.distance.sqrt();
                (d <= r).then_some((nn.item as usize, d))
            }
        }
    }

    /// Whether some indexed point within `r` of `p` satisfies `pred` (given its index);
    /// stops at the first one. Rows of cells are visited from the query's outwards, where a
    /// point that satisfies it usually is (`pred` must not depend on the order).
    pub fn any_within(&self, p: &Point3<f64>, r: f64, mut pred: impl FnMut(usize) -> bool) -> bool {
        let q = [p.x, p.y, p.z];
        match self.grid.range(&q, r) {
            None => false,
            Some(range) => self
                .grid
                .visit_centre_out(&q, &range, r, |id, _| pred(id as usize)),
        }
    }

    /// Indices of all points within `r` of `p`, in no particular order (but always the same
    /// order for the same index and query).
    pub fn within(&self, p: &Point3<f64>, r: f64) -> Vec<usize> {
        let mut out = Vec::new();
        let q = [p.x, p.y, p.z];
        if let Some(range) = self.grid.range(&q, r) {
            self.grid.visit(&q, &range, r, |id, _| {
                out.push(id as usize);
                false
            });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_out_visits_each_once_nearest_first() {
        for (c, lo, hi) in [(0, 0, 0), (3, 0, 9), (0, 0, 5), (9, 2, 9), (5, 5, 6)] {
            let seq: Vec<usize> = CentreOut::new(c, lo, hi).collect();
            let mut sorted = seq.clone();
            sorted.sort();
            assert_eq!(sorted, (lo..=hi).collect::<Vec<_>>(), "{c} {lo} {hi}");
            let dist: Vec<usize> = seq.iter().map(|&v| v.abs_diff(c)).collect();
            assert!(dist.windows(2).all(|w| w[0] <= w[1]), "{seq:?}");
        }
    }
}
