//! The fragment's outer cortex, found from its mesh: outward normals near the fracture line,
//! the direction "away from the fragment", and surface samples for the interpenetration test
//! and the head's sphere fit.
//!
//! Works for both mesh kinds of the case format: closed cortical shells (outer and inner cortex
//! joined by the narrow fracture surface) and open outer-surface patches whose boundary is the
//! fracture. As docs/method.md explains, the outer surface of a shell is the largest piece left
//! after dropping faces near the fracture line and cutting at sharp (> 60°) edges.

use crate::geometry::{fit_sphere, triangle_normal, PointIndex};
use crate::Mesh;
use foldhash::{HashMap, HashMapExt};
use nalgebra::{Point3, Vector3};
use std::sync::Arc;

/// Faces whose centroid lies closer than this to the fracture line belong to the fracture
/// surface (or its rim) and are dropped before looking for the outer cortex, mm.
const RIM_RADIUS: f64 = 2.5;
/// Faces closer than this to the fracture line do not join pieces: the outer cortex is found
/// beyond it, then grown back to [`RIM_RADIUS`], mm.
const SEPARATION_RADIUS: f64 = 4.0;
/// Dihedral angle above which an edge separates two surface pieces, degrees.
const SHARP_EDGE_DEG: f64 = 60.0;
/// Surface samples closer than this to the fragment's own fracture line are "rim" samples,
/// exempt from the interpenetration test, mm.
const INTERIOR_MARGIN: f64 = 4.0;
/// Grid cell for thinning surface samples, mm.
const SAMPLE_CELL: f64 = 2.0;

/// Closed-mesh faces with an opposite wall behind them within this distance belong to a
/// cortical shell (cortex 0.75-4 mm thick), mm.
const SHELL_WALL_MM: f64 = 4.5;
/// An opposite wall nearer than this is the same surface folded by a voxel mesh's steps
/// (surface nets at 0.4 mm made solids look like shells with 0.3 mm), not a cortex, mm.
const PAIRED_MIN_DEPTH: f64 = 0.6;
/// A closed mesh is a shell when at least this fraction of its area has such a wall behind it;
/// a solid (marrow filled) fragment has it only at its thin edges. Measured: shells (synthetic
/// and CT-made, 0.4-1.0 mm voxels) 0.99-1.0; solids 0.04-0.23 at 0.6-1.0 mm voxels but up to
/// 0.58 at 0.4 mm, where the voxel steps fold the surface.
pub(crate) const SHELL_PAIRED_FRACTION: f64 = 0.8;
/// Components smaller than this fraction of the largest are not candidates for the outer
/// cortex (a lesser tuberosity's outer cortex beyond the separation band can be a fifth of
/// its fracture face).
const OUTER_MIN_AREA_FRACTION: f64 = 0.1;

/// The outer cortex within this many mm beyond the nearest outer point gives the direction
/// away from a fragment.
const AWAY_NEIGHBOURHOOD_MM: f64 = 6.0;
/// A few thousand faces pin a sphere; dense CT meshes would only cost time.
const SPHERE_FIT_FACES: usize = 3000;

/// The kind of mesh a fragment came as, detected from its geometry (the client need not say).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MeshKind {
    /// A closed cortical layer: outer and inner cortex joined by the narrow fracture surface.
    Shell,
    /// A closed, marrow-filled fragment (a threshold segmentation meshed by marching cubes):
    /// its fracture face is a broad surface through the bone, meeting the outer cortex at the
    /// fracture line.
    Solid,
    /// An open outer-surface patch whose boundary runs along the fracture.
    Open,
}

/// What the engine knows about a fragment's surface.
pub struct Surface {
    /// The kind of mesh.
    pub kind: MeshKind,
    /// Area of a closed mesh's second candidate outer piece, the one facing the other way
    /// (see [`Surface::both_sides`]), mm²; 0 when there is none.
    pub other_side_mm2: f64,
    /// Centroids of the outer-cortex faces (the largest smooth piece away from the line).
    pub outer_points: Vec<Point3<f64>>,
    /// Outward unit normals of those faces.
    pub outer_normals: Vec<Vector3<f64>>,
    /// Areas of those faces.
    pub outer_areas: Vec<f64>,
    outer_index: PointIndex,
    /// All faces (the paper's sign vector), shared by both sides of a closed mesh.
    all: Arc<AllFaces>,
    /// Thinned outer samples with normals and whether they lie away from the fracture line.
    pub samples: Vec<SurfaceSample>,
}

/// One thinned sample of the outer cortex.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceSample {
    /// Position.
    pub point: Point3<f64>,
    /// Outward normal.
    pub normal: Vector3<f64>,
    /// True when the sample is farther than a few mm from the fragment's fracture lines.
    pub interior: bool,
}

impl Surface {
    /// Analyse `mesh` given the (resampled, any direction) fracture line points.
    pub fn new(mesh: &Mesh, line_points: &[Point3<f64>]) -> Surface {
        Self::both_sides(mesh, line_points, f64::INFINITY).0
    }

    /// Both candidate outer cortices of `mesh` from one analysis of its faces: the likely
    /// side (the piece that looks most like the outside of a dome, see `bulge`), and, when
    /// the mesh is closed and that wall has at least `min_other_mm2` of area, the best piece
    /// facing the other way. On a small fragment from a concave stretch of bone (beside the
    /// bicipital groove) the inner cortex is the one that bulges, and only the neighbours can
    /// tell (the pipeline tries both). The likely side's `other_side_mm2` gives the other
    /// wall's area either way.
    pub fn both_sides(
        mesh: &Mesh,
        line_points: &[Point3<f64>],
        min_other_mm2: f64,
    ) -> (Surface, Option<Surface>) {
        Self::both_sides_given(mesh, line_points, min_other_mm2, None)
    }

    /// [`Surface::both_sides`], with the outer cortex of a solid given per face where the
    /// engine found its lines as that cortex's rim: the side the lines were found on is the
    /// outside, and no other side is tried.
    pub fn both_sides_given(
        mesh: &Mesh,
        line_points: &[Point3<f64>],
        min_other_mm2: f64,
        cortex: Option<&[bool]>,
    ) -> (Surface, Option<Surface>) {
        let FaceGeometry {
            centroids,
            normals,
            areas,
            adjacency,
            closed,
            index: all_index,
        } = face_geometry(mesh);
        let line_index = PointIndex::new(line_points);
        // Only distances below the widest band are ever compared (outer_cortex): a bounded
        // query, infinity beyond it.
        let line_distance: Vec<f64> = centroids
            .iter()
            .map(|c| {
                line_index
                    .nearest_within(c, SEPARATION_RADIUS)
                    .map_or(f64::INFINITY, |(_, d)| d)
            })
            .collect();
        let kind = if !closed {
            MeshKind::Open
        } else if paired_fraction(&all_index, &centroids, &normals, &areas) >= SHELL_PAIRED_FRACTION
        {
            MeshKind::Shell
        } else {
            MeshKind::Solid
        };

        let given = cortex
            .filter(|c| kind == MeshKind::Solid && c.len() == centroids.len())
            .map(|c| (0..c.len()).filter(|&t| c[t]).collect::<Vec<usize>>())
            .filter(|faces| !faces.is_empty());
        let given_side = given.is_some();
        let (likely, other) = match given {
            Some(faces) => (faces, None),
            None => outer_cortex(
                &adjacency,
                &line_distance,
                &centroids,
                &normals,
                &areas,
                closed,
            ),
        };
        let other_side_mm2 = other
            .as_ref()
            .map_or(0.0, |faces| faces.iter().map(|&t| areas[t]).sum());
        // The other wall faces its sphere's centre by choice: nothing of it is dropped.
        let likely = if closed && !given_side {
            without_inward_faces(likely, &centroids, &normals, &areas)
        } else {
            likely
        };
        let all = Arc::new(AllFaces {
            index: all_index,
            points: centroids,
            normals,
        });
        let side = |faces: Vec<usize>| {
            outer_surface(&faces, kind, other_side_mm2, &all, &areas, &line_index)
        };
        let other = other.filter(|_| other_side_mm2 >= min_other_mm2).map(&side);
        (side(likely), other)
    }

    /// Outward normal of the outer cortex near `p` (area-weighted over a few mm).
    pub fn outer_normal(&self, p: &Point3<f64>) -> Vector3<f64> {
        let Some((_, d0)) = self.outer_index.nearest(p) else {
            return Vector3::zeros();
        };
        let mut n = Vector3::zeros();
        for k in self.outer_index.within(p, d0 + 3.0) {
            n += self.outer_normals[k] * self.outer_areas[k];
        }
        n.try_normalize(1e-12).unwrap_or_else(Vector3::zeros)
    }

    /// Direction from the fragment's nearby outer cortex towards `p` (points away from the
    /// fragment when `p` is on its rim), not normalised.
    pub fn away_direction(&self, p: &Point3<f64>) -> Vector3<f64> {
        let Some((_, d0)) = self.outer_index.nearest(p) else {
            return Vector3::zeros();
        };
        let mut c = Vector3::zeros();
        let mut w = 0.0;
        for k in self.outer_index.within(p, d0 + AWAY_NEIGHBOURHOOD_MM) {
            c += self.outer_points[k].coords * self.outer_areas[k];
            w += self.outer_areas[k];
        }
        if w <= 0.0 {
            return Vector3::zeros();
        }
        p.coords - c / w
    }

    /// The paper's sign vector: the oriented normal of the nearest mesh face.
    pub fn nearest_face_normal(&self, p: &Point3<f64>) -> Vector3<f64> {
        match self.all.index.nearest(p) {
            Some((k, _)) => self.all.normals[k],
            None => Vector3::zeros(),
        }
    }

    /// Number of mesh faces analysed (for diagnostics).
    pub fn face_count(&self) -> usize {
        self.all.points.len()
    }
}

/// A mesh's faces as the analyses need them: centroids, outward unit normals (consistently
/// oriented), areas, edge adjacency and an index of the centroids.
pub(crate) struct FaceGeometry {
    pub(crate) centroids: Vec<Point3<f64>>,
    pub(crate) normals: Vec<Vector3<f64>>,
    pub(crate) areas: Vec<f64>,
    pub(crate) adjacency: Vec<Neighbours>,
    /// Every edge is shared by two faces.
    pub(crate) closed: bool,
    pub(crate) index: PointIndex,
}

/// The faces of `mesh`, their normals oriented consistently and outwards.
pub(crate) fn face_geometry(mesh: &Mesh) -> FaceGeometry {
    let nt = mesh.triangles.len();
    let mut normals = Vec::with_capacity(nt);
    let mut areas = Vec::with_capacity(nt);
    let mut centroids = Vec::with_capacity(nt);
    for t in &mesh.triangles {
        let (n, a) = triangle_normal(&mesh.vertices, t);
        normals.push(n);
        areas.push(a);
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize].coords);
        centroids.push(Point3::from((a + b + c) / 3.0));
    }
    let adjacency = edge_adjacency(mesh);
    let flip = consistent_orientation(&adjacency);
    for (n, f) in normals.iter_mut().zip(&flip) {
        if *f {
            *n = -*n;
        }
    }
    // Outward: a closed shell's winding is right when its signed volume is positive; an
    // open patch keeps the winding most of its area was uploaded with (meshes are written
    // outward-facing by convention, and the outer cortex alone cannot tell: a patch in the
    // bicipital groove is concave).
    let flipped_area: f64 = (0..nt).filter(|&t| flip[t]).map(|t| areas[t]).sum();
    let total_area: f64 = areas.iter().sum();
    let closed = adjacency.iter().all(|a| a.len() == 3);
    let index = PointIndex::new(&centroids);
    let invert = if closed {
        let mut vol = 0.0;
        for (t, tri) in mesh.triangles.iter().enumerate() {
            let [a, b, c] = tri.map(|i| mesh.vertices[i as usize].coords);
            let v = a.dot(&b.cross(&c));
            vol += if flip[t] { -v } else { v };
        }
        vol < 0.0
    } else {
        flipped_area > total_area / 2.0
    };
    if invert {
        for n in normals.iter_mut() {
            *n = -*n;
        }
    }
    FaceGeometry {
        centroids,
        normals,
        areas,
        adjacency,
        closed,
        index,
    }
}

/// Centroids, consistently oriented normals and an index of all of a mesh's faces (the
/// paper's sign vector), shared by both sides of a closed mesh.
struct AllFaces {
    index: PointIndex,
    points: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
}

/// The [`Surface`] whose outer cortex is made of `faces`.
fn outer_surface(
    faces: &[usize],
    kind: MeshKind,
    other_side_mm2: f64,
    all: &Arc<AllFaces>,
    areas: &[f64],
    line_index: &PointIndex,
) -> Surface {
    let outer_points: Vec<_> = faces.iter().map(|&t| all.points[t]).collect();
    let outer_normals: Vec<_> = faces.iter().map(|&t| all.normals[t]).collect();
    let outer_areas: Vec<_> = faces.iter().map(|&t| areas[t]).collect();

    // Thin the outer samples to one per SAMPLE_CELL mm, greedily in face order, so the
    // interpenetration test costs the same whatever the mesh resolution. Only distances
    // decide (the hash grid just finds neighbours), so the choice does not depend on the
    // fragment's pose.
    let mut thinning = SampleGrid::new(&outer_points);
    let mut samples: Vec<SurfaceSample> = Vec::new();
    for (k, p) in outer_points.iter().enumerate() {
        if thinning.crowded(p, |i| (samples[i].point - p).norm() < SAMPLE_CELL) {
            continue;
        }
        thinning.insert(p, samples.len());
        let interior = line_index
            .nearest_within(p, INTERIOR_MARGIN)
            .is_none_or(|(_, d)| d > INTERIOR_MARGIN);
        samples.push(SurfaceSample {
            point: *p,
            normal: outer_normals[k],
            interior,
        });
    }
    Surface {
        kind,
        other_side_mm2,
        outer_index: PointIndex::new(&outer_points),
        outer_points,
        outer_normals,
        outer_areas,
        all: Arc::clone(all),
        samples,
    }
}

/// A sample grid is dense (a flat array of cells, no hashing) while it has at most this many
/// cells per point plus [`DENSE_MIN_CELLS`]: a fragment's points fill a thin shell of their
/// bounding box, and a sparse grid beyond that would cost more memory than the hash map.
const DENSE_CELLS_PER_POINT: u64 = 16;
/// Cells any grid may have and still be dense (small fragments).
const DENSE_MIN_CELLS: u64 = 4096;

/// The accepted samples of the thinning by [`SAMPLE_CELL`] cells: a dense array of cells over
/// the points' box when that stays small (always for a bone; a list per cell threaded
/// through `next`), a hash map of cells otherwise. Which samples are accepted depends only on
/// the distances, not on how the neighbours are found.
struct SampleGrid {
    lo: [i64; 3],
    dims: [i64; 3],
    /// First sample of each cell (dense), `u32::MAX` for none.
    heads: Vec<u32>,
    /// First sample of each cell (sparse fallback; looked up only, never iterated).
    sparse: HashMap<(i64, i64, i64), u32>,
    /// The next sample of the same cell, `u32::MAX` at the end.
    next: Vec<u32>,
}

impl SampleGrid {
    fn cell(p: &Point3<f64>) -> [i64; 3] {
        [
            (p.x / SAMPLE_CELL).floor() as i64,
            (p.y / SAMPLE_CELL).floor() as i64,
            (p.z / SAMPLE_CELL).floor() as i64,
        ]
    }

    fn new(points: &[Point3<f64>]) -> SampleGrid {
        let mut lo = [i64::MAX; 3];
        let mut hi = [i64::MIN; 3];
        for p in points {
            let c = Self::cell(p);
            for k in 0..3 {
                lo[k] = lo[k].min(c[k]);
                hi[k] = hi[k].max(c[k]);
            }
        }
        // One cell of margin on each side: the neighbours of every point are inside.
        let dims = [0, 1, 2].map(|k| (hi[k].saturating_sub(lo[k])).saturating_add(3).max(0));
        let cells = dims.iter().try_fold(1i64, |a, &d| a.checked_mul(d));
        let dense = !points.is_empty()
            && cells.is_some_and(|c| {
                c as u64 <= DENSE_CELLS_PER_POINT * points.len() as u64 + DENSE_MIN_CELLS
            });
        SampleGrid {
            lo: lo.map(|l| l.saturating_sub(1)),
            dims,
            heads: if dense {
                vec![u32::MAX; cells.unwrap_or(0) as usize]
            } else {
                Vec::new()
            },
            sparse: HashMap::new(),
            next: Vec::new(),
        }
    }

    fn head(&self, c: [i64; 3]) -> u32 {
        if self.heads.is_empty() {
            return self
                .sparse
                .get(&(c[0], c[1], c[2]))
                .copied()
                .unwrap_or(u32::MAX);
        }
        let r = [0, 1, 2].map(|k| c[k] - self.lo[k]);
        if (0..3).any(|k| r[k] < 0 || r[k] >= self.dims[k]) {
            return u32::MAX;
        }
        self.heads[((r[2] * self.dims[1] + r[1]) * self.dims[0] + r[0]) as usize]
    }

    /// Whether `near(i)` holds for a sample `i` in the 27 cells around `p`.
    fn crowded(&self, p: &Point3<f64>, mut near: impl FnMut(usize) -> bool) -> bool {
        let c = Self::cell(p);
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let mut i = self.head([c[0] + dx, c[1] + dy, c[2] + dz]);
                    while i != u32::MAX {
                        if near(i as usize) {
                            return true;
                        }
                        i = self.next[i as usize];
                    }
                }
            }
        }
        false
    }

    /// Add sample `i` (the next one: samples are numbered in insertion order) at `p`.
    fn insert(&mut self, p: &Point3<f64>, i: usize) {
        debug_assert_eq!(i, self.next.len());
        let c = Self::cell(p);
        let slot = if self.heads.is_empty() {
            self.sparse.entry((c[0], c[1], c[2])).or_insert(u32::MAX)
        } else {
            let r = [0, 1, 2].map(|k| c[k] - self.lo[k]);
            &mut self.heads[((r[2] * self.dims[1] + r[1]) * self.dims[0] + r[0]) as usize]
        };
        self.next.push(*slot);
        *slot = i as u32;
    }
}

/// The faces of the outer cortex. An open patch: its largest piece beyond [`RIM_RADIUS`] of
/// the line. A closed mesh: of the large pieces, the one that bulges out most like a piece of
/// a dome ([`bulge`]); the inner cortex of a shell faces inwards and the fracture face of a
/// solid is a cut through the bone (flat, wavy, or the ridged back of a wedge-shaped piece),
/// while the outer cortex is smoothly convex. The pieces of a closed mesh are cut out at two
/// widths of the band around the line: [`RIM_RADIUS`], and [`SEPARATION_RADIUS`] where a line
/// clicked a few mm off a solid's edge (noise, sparse clicks, a CT's rounded edge) lets the
/// outer cortex leak into the fracture face; a piece of the wider cut grows back into the
/// ring between them. Ties go to the narrower cut, then the smallest component id.
fn outer_cortex(
    adjacency: &[Neighbours],
    line_distance: &[f64],
    centroids: &[Point3<f64>],
    normals: &[Vector3<f64>],
    areas: &[f64],
    closed: bool,
) -> (Vec<usize>, Option<Vec<usize>>) {
    let nt = centroids.len();
    let cos_sharp = libm::cos(SHARP_EDGE_DEG.to_radians());
    let radii: &[f64] = if closed {
        &[RIM_RADIUS, SEPARATION_RADIUS]
    } else {
        &[RIM_RADIUS]
    };
    let pieces_at = |radius: f64| {
        let away: Vec<bool> = line_distance.iter().map(|&d| d >= radius).collect();
        let comp = components(nt, adjacency, |a, b| {
            away[a] && away[b] && normals[a].dot(&normals[b]) > cos_sharp
        });
        (away, comp)
    };
    // Per radius, which faces lie away from the line and their components, kept for `grow`.
    let partitions: Vec<(Vec<bool>, Vec<usize>)> = radii.iter().map(|&r| pieces_at(r)).collect();
    let candidates = candidate_pieces(&partitions, centroids, normals, areas, closed);
    // The first best in candidate order, as before: ties keep the smaller radius.
    let best_of = |keep: &dyn Fn(&Piece) -> bool| {
        candidates
            .iter()
            .filter(|c| keep(c))
            .fold(None::<&Piece>, |b, c| {
                if b.is_none_or(|b| c.0 > b.0) {
                    Some(c)
                } else {
                    b
                }
            })
    };
    let grow = |ri: usize, c: usize| {
        grow_piece(
            adjacency,
            line_distance,
            normals,
            radii[ri],
            &partitions[ri],
            c,
            ri > 0,
        )
    };
    // Everything is near the line (a tiny fragment): use all faces.
    let Some(&(_, ri, c, normal)) = best_of(&|_| true) else {
        return ((0..nt).collect(), None);
    };
    let other = if closed {
        best_of(&|x| x.3.dot(&normal) < 0.0).map(|&(_, ri, c, _)| grow(ri, c))
    } else {
        None
    };
    (grow(ri, c), other)
}

/// A candidate piece of the outer cortex: (score, radius index, component id, area-weighted
/// normal); the score is the bulge for closed meshes, the area for open patches.
type Piece = (f64, usize, usize, Vector3<f64>);

/// The large pieces (at least [`OUTER_MIN_AREA_FRACTION`] of the largest) of every partition,
/// scored, in partition then component order.
fn candidate_pieces(
    partitions: &[(Vec<bool>, Vec<usize>)],
    centroids: &[Point3<f64>],
    normals: &[Vector3<f64>],
    areas: &[f64],
    closed: bool,
) -> Vec<Piece> {
    let nt = centroids.len();
    let mut candidates: Vec<Piece> = Vec::new();
    for (ri, (away, comp)) in partitions.iter().enumerate() {
        // Component ids are triangle indices: areas and normals by id, in id order.
        let mut comp_area: Vec<Option<(f64, Vector3<f64>)>> = vec![None; nt];
        for t in (0..nt).filter(|&t| away[t]) {
            let e = comp_area[comp[t]].get_or_insert((0.0, Vector3::zeros()));
            e.0 += areas[t];
            e.1 += normals[t] * areas[t];
        }
        let largest = comp_area.iter().flatten().fold(0.0f64, |m, a| m.max(a.0));
        for (c, (area, normal)) in comp_area
            .iter()
            .enumerate()
            .filter_map(|(c, a)| a.map(|a| (c, a)))
            .filter(|&(_, a)| a.0 >= OUTER_MIN_AREA_FRACTION * largest)
        {
            let faces = (0..nt).filter(|&t| away[t] && comp[t] == c);
            let score = if closed {
                bulge(faces, centroids, normals, areas)
            } else {
                area
            };
            candidates.push((score, ri, c, normal));
        }
    }
    candidates
}

/// The faces of component `c` of a partition cut at `radius`; a piece of a wider cut
/// (`regrow`) grows back, across smooth edges, into the ring between [`RIM_RADIUS`] and
/// `radius`.
fn grow_piece(
    adjacency: &[Neighbours],
    line_distance: &[f64],
    normals: &[Vector3<f64>],
    radius: f64,
    (away, comp): &(Vec<bool>, Vec<usize>),
    c: usize,
    regrow: bool,
) -> Vec<usize> {
    let nt = normals.len();
    let cos_sharp = libm::cos(SHARP_EDGE_DEG.to_radians());
    let mut member: Vec<bool> = (0..nt).map(|t| away[t] && comp[t] == c).collect();
    if regrow {
        let mut stack: Vec<usize> = (0..nt).filter(|&t| member[t]).collect();
        while let Some(t) = stack.pop() {
            for (u, _) in adjacency[t].iter() {
                if !member[u]
                    && (RIM_RADIUS..radius).contains(&line_distance[u])
                    && normals[t].dot(&normals[u]) > cos_sharp
                {
                    member[u] = true;
                    stack.push(u);
                }
            }
        }
    }
    (0..nt).filter(|&t| member[t]).collect()
}

/// Fitted spheres or circles wider than this are taken as flat: no bulge, mm.
const BULGE_MAX_RADIUS_MM: f64 = 60.0;

/// How much a piece looks like the outside of a dome: the area-weighted mean of
/// n · (p - c)/|p - c|, c the centre of the least-squares sphere through its faces. Near 1
/// for the outer cortex of the head and the tuberosities, about 0.5 for the shaft's tube, 0
/// for a flat cut (its sphere is wider than [`BULGE_MAX_RADIUS_MM`]), low for the ridged back
/// of a wedge-shaped solid piece (no one centre explains its normals) and negative for the
/// inner cortex of a shell, which faces inwards. Checked against the true outer surface of
/// CT-made solid cases: the convexity about the piece's own centroid, used before, took the
/// back of 3 of 18 lesser tuberosities and 1 greater tuberosity. (A sphere fitted to the
/// positions and the normals together was tried: it explains a convex ridge as a dome and
/// took the back of 2 more greater tuberosities.)
pub(crate) fn bulge(
    faces: impl Iterator<Item = usize>,
    centroids: &[Point3<f64>],
    normals: &[Vector3<f64>],
    areas: &[f64],
) -> f64 {
    let faces: Vec<usize> = faces.collect();
    let step = (faces.len() / SPHERE_FIT_FACES).max(1);
    let faces: Vec<usize> = faces.into_iter().step_by(step).collect();
    let w: f64 = faces.iter().map(|&t| areas[t]).sum();
    if faces.len() < 8 || w <= 0.0 {
        return f64::NEG_INFINITY;
    }
    let pts: Vec<Point3<f64>> = faces.iter().map(|&t| centroids[t]).collect();
    let Some(sphere) = fit_sphere(&pts) else {
        return f64::NEG_INFINITY;
    };
    if sphere.radius > BULGE_MAX_RADIUS_MM {
        return 0.0;
    }
    faces
        .iter()
        .filter_map(|&t| {
            let radial = (centroids[t] - sphere.center).try_normalize(1e-9)?;
            Some(areas[t] * normals[t].dot(&radial))
        })
        .sum::<f64>()
        / w
}

/// A shell's fracture line that does not close (an annotation gap) leaves its outer and inner
/// cortex one piece. The inner cortex faces the piece's sphere centre, the outer cortex away
/// from it: when more than [`INWARD_MERGED_FRACTION`] of the area faces inwards, those faces
/// are dropped (a genuinely concave stretch of outer cortex, such as the bicipital groove, is
/// far less). A piece that faces inwards almost all over is one wall of a concave fragment
/// (a split lesser tuberosity beside the groove), not two walls merged: it is kept whole,
/// where trimming left 1 % of it.
fn without_inward_faces(
    faces: Vec<usize>,
    centroids: &[Point3<f64>],
    normals: &[Vector3<f64>],
    areas: &[f64],
) -> Vec<usize> {
    let step = (faces.len() / SPHERE_FIT_FACES).max(1);
    let pts: Vec<Point3<f64>> = faces.iter().step_by(step).map(|&t| centroids[t]).collect();
    let Some(sphere) = fit_sphere(&pts) else {
        return faces;
    };
    let inward = |t: usize| normals[t].dot(&(centroids[t] - sphere.center)) < 0.0;
    let total: f64 = faces.iter().map(|&t| areas[t]).sum();
    let facing_in: f64 = faces
        .iter()
        .filter(|&&t| inward(t))
        .map(|&t| areas[t])
        .sum();
    if facing_in <= INWARD_MERGED_FRACTION * total
        || facing_in >= (1.0 - INWARD_MERGED_FRACTION) * total
    {
        return faces;
    }
    faces.into_iter().filter(|&t| !inward(t)).collect()
}

/// See [`without_inward_faces`].
const INWARD_MERGED_FRACTION: f64 = 0.2;

/// Fraction of a closed mesh's area that has an opposite wall (a face facing the other way)
/// straight behind it within [`SHELL_WALL_MM`]: most of it for a cortical shell, little for a
/// solid fragment. About [`PAIRED_SAMPLE_FACES`] faces are looked at (every n-th of a larger
/// mesh; the estimate needs no more).
pub(crate) fn paired_fraction(
    index: &PointIndex,
    centroids: &[Point3<f64>],
    normals: &[Vector3<f64>],
    areas: &[f64],
) -> f64 {
    let step = (centroids.len() / PAIRED_SAMPLE_FACES).max(1);
    let (mut paired, mut total) = (0.0, 0.0);
    for t in (0..centroids.len()).step_by(step) {
        total += areas[t];
        if has_wall_behind(index, centroids, normals, t) {
            paired += areas[t];
        }
    }
    if total > 0.0 {
        paired / total
    } else {
        0.0
    }
}

/// Whether face `t` has an opposite wall (a face facing the other way) straight behind it
/// within [`SHELL_WALL_MM`]: the other cortex of a shell. A shell's fracture band has none.
pub(crate) fn has_wall_behind(
    index: &PointIndex,
    centroids: &[Point3<f64>],
    normals: &[Vector3<f64>],
    t: usize,
) -> bool {
    let (p, n) = (centroids[t], normals[t]);
    // Look around the point half a wall behind, so the query stays small.
    let probe = p - n * (SHELL_WALL_MM / 2.0);
    index.any_within(&probe, SHELL_WALL_MM / 2.0 + WALL_PROBE_SLACK_MM, |q| {
        let off = p - centroids[q];
        let depth = off.dot(&n);
        normals[q].dot(&n) < WALL_MAX_COS
            && depth > PAIRED_MIN_DEPTH
            && depth <= SHELL_WALL_MM
            && (off - n * depth).norm() < WALL_MAX_ASIDE_MM
    })
}

/// Faces [`paired_fraction`] looks at, about.
const PAIRED_SAMPLE_FACES: usize = 4000;
/// A face behind is the other wall when its normal is turned more than about 134 degrees
/// from this face's (cosine below this): the walls of a shell face away from each other.
const WALL_MAX_COS: f64 = -0.7;
/// ...and it lies at most this far aside of the line straight behind, mm.
const WALL_MAX_ASIDE_MM: f64 = 2.0;
/// The probe's radius beyond half a wall, mm, so a face on the far wall's edge is in it.
const WALL_PROBE_SLACK_MM: f64 = 0.5;

/// A triangle's neighbours across manifold edges (at most one per edge, so three), with
/// whether the shared edge runs the same way in both (an orientation flip).
#[derive(Clone, Copy, Default)]
pub(crate) struct Neighbours {
    len: u8,
    tri: [u32; 3],
    same_dir: [bool; 3],
}

impl Neighbours {
    fn len(&self) -> usize {
        self.len as usize
    }
    fn push(&mut self, t: usize, same_dir: bool) {
        let k = self.len as usize;
        self.tri[k] = t as u32;
        self.same_dir[k] = same_dir;
        self.len += 1;
    }
    pub(crate) fn iter(&self) -> impl Iterator<Item = (usize, bool)> + '_ {
        (0..self.len()).map(|k| (self.tri[k] as usize, self.same_dir[k]))
    }
}

/// For each triangle, its neighbours across manifold edges (edges shared by exactly two
/// triangles), in the order of the edges' (smaller, larger) vertex pairs.
///
/// Edges are bucketed by their smaller vertex (a counting sort) instead of hashed: linear,
/// no per-edge allocation, and each bucket holds the few edges of one vertex.
fn edge_adjacency(mesh: &Mesh) -> Vec<Neighbours> {
    let nt = mesh.triangles.len();
    let nv = mesh.vertices.len();
    let edge = |t: usize, k: usize| {
        let tri = &mesh.triangles[t];
        (tri[k], tri[(k + 1) % 3])
    };
    let mut starts = vec![0u32; nv + 1];
    for t in 0..nt {
        for k in 0..3 {
            let (a, b) = edge(t, k);
            if a != b {
                starts[a.min(b) as usize + 1] += 1;
            }
        }
    }
    for v in 0..nv {
        starts[v + 1] += starts[v];
    }
    // (larger vertex, triangle, runs from smaller to larger), in triangle order per bucket.
    let mut fill: Vec<u32> = starts[..nv].to_vec();
    let mut entries = vec![(0u32, 0u32, false); starts[nv] as usize];
    for t in 0..nt {
        for k in 0..3 {
            let (a, b) = edge(t, k);
            if a != b {
                let lo = a.min(b) as usize;
                entries[fill[lo] as usize] = (a.max(b), t as u32, a < b);
                fill[lo] += 1;
            }
        }
    }
    let mut adj = vec![Neighbours::default(); nt];
    for v in 0..nv {
        let bucket = &mut entries[starts[v] as usize..starts[v + 1] as usize];
        // Stable: the users of one edge stay in triangle order.
        bucket.sort_by_key(|e| e.0);
        let mut i = 0;
        while i < bucket.len() {
            let mut j = i + 1;
            while j < bucket.len() && bucket[j].0 == bucket[i].0 {
                j += 1;
            }
            if j - i == 2 {
                let ((_, t1, d1), (_, t2, d2)) = (bucket[i], bucket[i + 1]);
                if t1 != t2 {
                    // Consistently oriented neighbours traverse the shared edge in opposite
                    // directions.
                    let same_dir = d1 == d2;
                    adj[t1 as usize].push(t2 as usize, same_dir);
                    adj[t2 as usize].push(t1 as usize, same_dir);
                }
            }
            i = j;
        }
    }
    adj
}

/// Per-triangle flip flags that make the winding consistent within each connected piece.
fn consistent_orientation(adj: &[Neighbours]) -> Vec<bool> {
    let n = adj.len();
    let mut flip = vec![false; n];
    let mut seen = vec![false; n];
    let mut stack = Vec::new();
    for s in 0..n {
        if seen[s] {
            continue;
        }
        seen[s] = true;
        stack.push(s);
        while let Some(t) = stack.pop() {
            for (u, same_dir) in adj[t].iter() {
                if !seen[u] {
                    seen[u] = true;
                    flip[u] = flip[t] ^ same_dir;
                    stack.push(u);
                }
            }
        }
    }
    flip
}

/// Connected components of triangles over adjacency edges accepted by `joins`.
pub(crate) fn components(
    n: usize,
    adj: &[Neighbours],
    joins: impl Fn(usize, usize) -> bool,
) -> Vec<usize> {
    let mut comp = vec![usize::MAX; n];
    let mut stack = Vec::new();
    for s in 0..n {
        if comp[s] != usize::MAX {
            continue;
        }
        comp[s] = s;
        stack.push(s);
        while let Some(t) = stack.pop() {
            for (u, _) in adj[t].iter() {
                if comp[u] == usize::MAX && joins(t, u) {
                    comp[u] = s;
                    stack.push(u);
                }
            }
        }
    }
    comp
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The thinning's grid accepts what a scan of every accepted sample accepts.
    #[test]
    fn sample_grid_thins_as_brute_force() {
        let mut x: u64 = 7;
        let mut rnd = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        for spread in [5.0, 40.0, 1e6] {
            let pts: Vec<Point3<f64>> = (0..3000)
                .map(|_| Point3::new(rnd() * spread - 3.0, rnd() * 30.0, rnd() * 2.0 - 1.0))
                .collect();
            let mut grid = SampleGrid::new(&pts);
            let mut kept: Vec<Point3<f64>> = Vec::new();
            let mut brute: Vec<Point3<f64>> = Vec::new();
            for p in &pts {
                if !grid.crowded(p, |i| (kept[i] - p).norm() < SAMPLE_CELL) {
                    grid.insert(p, kept.len());
                    kept.push(*p);
                }
                if !brute.iter().any(|q| (q - p).norm() < SAMPLE_CELL) {
                    brute.push(*p);
                }
            }
            assert_eq!(kept, brute, "spread {spread}");
            assert_eq!(
                grid.heads.is_empty(),
                spread > 1e5,
                "dense unless the box is huge"
            );
        }
    }
}
