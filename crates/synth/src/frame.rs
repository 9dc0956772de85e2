//! Finding a humerus' frame in an arbitrary mesh: long axis by PCA, the proximal end as the
//! end where a sphere (the head) fits best, the bicipital groove from the radial profile.
//! Also crops a whole humerus to its proximal part and closes the cut.

use crate::cut::CutMesh;
use crate::meshops;
use crate::{Anatomy, SynthError};
use boneset_engine::{geometry, Mesh};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A bone ready for the fracture simulator: closed outward surface in the bone frame.
#[derive(Debug, Clone)]
pub struct Bone {
    /// The surface in the bone frame (`z` proximal along the shaft, `x` lateral, origin on the
    /// shaft axis level with the head centre), edges at most about 1.5 mm.
    pub mesh: Mesh,
    /// Head, groove and tuberosity directions in that frame.
    pub anatomy: Anatomy,
    /// The rigid map from the caller's mesh coordinates to the bone frame.
    pub input_to_frame: Isometry3<f64>,
}

/// A head sphere and the articular cap found on it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SphereFit {
    pub centre: Point3<f64>,
    pub radius: f64,
    /// Fraction of the sphere's area covered by surface within 1 mm of it.
    pub coverage: f64,
    /// Unit direction from the centre to the cap's area centroid.
    pub axis: Vector3<f64>,
    /// Offset along `axis` of the cap's margin plane.
    pub rim_offset: f64,
}

/// The engine's weighted algebraic sphere fit of area-weighted samples: (centre, radius).
fn algebraic_sphere(pts: &[(Point3<f64>, f64)]) -> Option<(Point3<f64>, f64)> {
    let (points, weights): (Vec<Point3<f64>>, Vec<f64>) = pts.iter().copied().unzip();
    geometry::fit_sphere_weighted(&points, Some(&weights)).map(|s| (s.center, s.radius))
}

/// Robust sphere fit to area-weighted surface samples: fit, keep points near the sphere, refit.
pub(crate) fn fit_sphere(pts: &[(Point3<f64>, f64)]) -> Option<(Point3<f64>, f64)> {
    let (mut c, mut r) = algebraic_sphere(pts)?;
    for _ in 0..20 {
        let res: Vec<f64> = pts.iter().map(|p| ((p.0 - c).norm() - r).abs()).collect();
        let mut sorted = res.clone();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let thr = (3.0 * sorted[sorted.len() / 2]).clamp(1.0, 6.0);
        let inl: Vec<(Point3<f64>, f64)> = pts
            .iter()
            .zip(&res)
            .filter(|(_, r)| **r < thr)
            .map(|(p, _)| *p)
            .collect();
        let (c2, r2) = algebraic_sphere(&inl)?;
        let moved = (c2 - c).norm() + (r2 - r).abs();
        c = c2;
        r = r2;
        if moved < 1e-3 {
            break;
        }
    }
    Some((c, r))
}

/// The articular cap on a fitted sphere: the surface within 1 mm of it.
fn cap_of(
    pts: &[(Point3<f64>, f64)],
    normals: &[Vector3<f64>],
    c: Point3<f64>,
    r: f64,
) -> Option<SphereFit> {
    let close: Vec<(Point3<f64>, f64)> = pts
        .iter()
        .zip(normals)
        .filter(|(p, n)| {
            let d = p.0 - c;
            (d.norm() - r).abs() < 1.0 && n.dot(&d) > 0.9 * d.norm()
        })
        .map(|(p, _)| *p)
        .collect();
    let area: f64 = close.iter().map(|p| p.1).sum();
    if area <= 0.0 {
        return None;
    }
    let centroid = close
        .iter()
        .fold(Vector3::zeros(), |s, p| s + p.0.coords * p.1)
        / area;
    let axis = (centroid - c.coords).try_normalize(1e-9)?;
    // The margin from the cap's area (2πR(R - d) beyond offset d): robust to stray
    // inliers, unlike an extreme of their positions.
    let rim = (r - area / (2.0 * std::f64::consts::PI * r)).clamp(-0.2 * r, 0.6 * r);
    Some(SphereFit {
        centre: c,
        radius: r,
        coverage: area / (4.0 * std::f64::consts::PI * r * r),
        axis,
        rim_offset: rim,
    })
}

/// Sphere centre by Hough voting: every surface sample votes, weighted by its area, for the
/// points 15-35 mm inside along its normal; the head's normals all meet at its centre, the
/// tuberosities' do not. The radius is the area-weighted median distance of the samples whose
/// normal lines pass the winning centre.
fn hough_sphere(
    pts: &[(Point3<f64>, f64)],
    normals: &[Vector3<f64>],
    rmin: f64,
    rmax: f64,
) -> Option<(Point3<f64>, f64)> {
    if pts.len() < 50 {
        return None;
    }
    let cell = 1.0;
    let votes = Votes::cast(pts, normals, rmin, rmax, cell);
    let best = votes.peak();
    if best.0 <= 0.0 {
        return None;
    }
    let c = Point3::from(
        votes.lo
            + Vector3::new(
                best.1 as f64 + 0.5,
                best.2 as f64 + 0.5,
                best.3 as f64 + 0.5,
            ) * cell,
    );
    let r = median_radius(pts, normals, &c, rmin, rmax)?;
    Some((c, r))
}

/// The Hough accumulator: area-weighted votes for the sphere centre on a grid of cubic cells.
struct Votes {
    acc: Vec<f32>,
    /// Corner of the first cell.
    lo: Vector3<f64>,
    /// Cells along each axis.
    dims: Vector3<usize>,
}

impl Votes {
    /// Every sample's votes along its inward normal, from `rmin` to `rmax` every half cell,
    /// on a grid covering the samples grown by `rmax`.
    fn cast(
        pts: &[(Point3<f64>, f64)],
        normals: &[Vector3<f64>],
        rmin: f64,
        rmax: f64,
        cell: f64,
    ) -> Votes {
        let lo = pts
            .iter()
            .fold(Vector3::repeat(f64::INFINITY), |a, p| a.inf(&p.0.coords))
            - Vector3::repeat(rmax);
        let hi = pts.iter().fold(Vector3::repeat(f64::NEG_INFINITY), |a, p| {
            a.sup(&p.0.coords)
        }) + Vector3::repeat(rmax);
        let dims = (hi - lo).map(|x| (x / cell).ceil() as usize + 1);
        let mut acc = vec![0.0f32; dims.x * dims.y * dims.z];
        let index = |q: &Point3<f64>| {
            let g = (q.coords - lo) / cell;
            let (i, j, k) = (g.x as usize, g.y as usize, g.z as usize);
            (i < dims.x && j < dims.y && k < dims.z).then(|| i + dims.x * (j + dims.y * k))
        };
        for ((p, w), n) in pts.iter().zip(normals) {
            let mut t = rmin;
            while t <= rmax {
                if let Some(i) = index(&(p - n * t)) {
                    acc[i] += *w as f32;
                }
                t += 0.5 * cell;
            }
        }
        Votes { acc, lo, dims }
    }

    /// Peak of the 3x3x3-smoothed accumulator: (smoothed votes, cell i, j, k).
    fn peak(&self) -> (f32, usize, usize, usize) {
        let (acc, dims) = (&self.acc, self.dims);
        let mut best = (0.0f32, 0usize, 0usize, 0usize);
        for k in 1..dims.z - 1 {
            for j in 1..dims.y - 1 {
                for i in 1..dims.x - 1 {
                    if acc[i + dims.x * (j + dims.y * k)] * 27.0 < best.0 {
                        continue;
                    }
                    let mut s = 0.0;
                    for dk in 0..3 {
                        for dj in 0..3 {
                            for di in 0..3 {
                                s += acc[(i + di - 1)
                                    + dims.x * ((j + dj - 1) + dims.y * (k + dk - 1))];
                            }
                        }
                    }
                    if s > best.0 {
                        best = (s, i, j, k);
                    }
                }
            }
        }
        best
    }
}

/// The area-weighted median distance from `c` of the samples whose normal line passes within
/// 2 mm of it at a depth in `[rmin, rmax]`: the head's radius once its centre is found.
fn median_radius(
    pts: &[(Point3<f64>, f64)],
    normals: &[Vector3<f64>],
    c: &Point3<f64>,
    rmin: f64,
    rmax: f64,
) -> Option<f64> {
    let mut d: Vec<(f64, f64)> = pts
        .iter()
        .zip(normals)
        .filter_map(|(p, n)| {
            let v = p.0 - c;
            let along = v.dot(n);
            let off = (v - n * along).norm();
            (off < 2.0 && (rmin..=rmax).contains(&along)).then_some((v.norm(), p.1))
        })
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = d.iter().map(|x| x.1).sum();
    let mut acc_w = 0.0;
    for (r, w) in &d {
        acc_w += w;
        if acc_w >= 0.5 * total {
            return Some(*r);
        }
    }
    None
}

fn area_samples(mesh: &Mesh) -> Vec<(Point3<f64>, f64)> {
    mesh.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
            (
                Point3::from((a.coords + b.coords + c.coords) / 3.0),
                (b - a).cross(&(c - a)).norm() * 0.5,
            )
        })
        .collect()
}

/// Checks and orients an input mesh: closed, consistently oriented, outward (flipped when its
/// volume is negative).
pub(crate) fn closed_outward(mesh: &Mesh) -> Result<Mesh, SynthError> {
    let mut m = boneset_io::weld_exact(mesh);
    if m.triangles.len() < 100 {
        return Err(SynthError::BadMesh(format!(
            "the mesh has {} triangles; a humerus needs thousands",
            m.triangles.len()
        )));
    }
    let check = meshops::check_closed(&m);
    if !check.is_closed_and_oriented() {
        return Err(SynthError::BadMesh(format!(
            "the mesh must be watertight and consistently oriented: {} unmatched and {} duplicate directed edges, {} degenerate triangles",
            check.unmatched_edges, check.duplicate_edges, check.degenerate_triangles
        )));
    }
    if meshops::signed_volume(&m) < 0.0 {
        for t in &mut m.triangles {
            t.swap(1, 2);
        }
    }
    Ok(m)
}

/// Ends of the bone kept below the head centre when a longer bone is cropped, mm.
const KEEP_BELOW_HEAD: f64 = 125.0;

/// Prepares a humerus mesh: frame, crop to the proximal part (closing the cut), edges to at
/// most `max_edge` mm.
pub fn prepare_mesh(mesh: &Mesh, max_edge: f64) -> Result<Bone, SynthError> {
    let m = closed_outward(mesh)?;
    let samples = area_samples(&m);
    let pts: Vec<Point3<f64>> = samples.iter().map(|s| s.0).collect();
    let (centroid, [axis0, ..]) = geometry::principal_axes(&pts);
    let proj: Vec<f64> = pts.iter().map(|p| (p - centroid).dot(&axis0)).collect();
    let tmin = proj.iter().copied().fold(f64::INFINITY, f64::min);
    let tmax = proj.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if tmax - tmin < 60.0 {
        return Err(SynthError::FrameNotFound(format!(
            "the mesh is {:.0} mm long; a proximal humerus is at least 60 mm",
            tmax - tmin
        )));
    }
    let ends = BoneEnds {
        mesh: &m,
        samples: &samples,
        normals: face_normals(&m),
        proj: &proj,
        tmin,
        tmax,
    };
    let (fit_top, fit_bottom) = (ends.head_fit(true), ends.head_fit(false));
    let score = |f: &Option<SphereFit>| f.map_or(0.0, |f| f.coverage);
    let (head, z0) = if score(&fit_top) >= score(&fit_bottom) {
        (fit_top, axis0)
    } else {
        (fit_bottom, -axis0)
    };
    let head = head.ok_or_else(|| {
        SynthError::FrameNotFound("no end of the mesh fits a head sphere of radius 15-35 mm".into())
    })?;
    if head.coverage < 0.15 {
        return Err(SynthError::FrameNotFound(format!(
            "the best head sphere (radius {:.1} mm) covers only {:.0} % of its area",
            head.radius,
            100.0 * head.coverage
        )));
    }
    let input_to_frame = frame_of(&samples, &head, z0, centroid)?;
    bone_in_frame(&m, &head, input_to_frame, max_edge)
}

/// Unit normals of a mesh's triangles (zero for a degenerate one).
fn face_normals(m: &Mesh) -> Vec<Vector3<f64>> {
    m.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| m.vertices[i as usize]);
            (b - a)
                .cross(&(c - a))
                .try_normalize(1e-12)
                .unwrap_or_else(Vector3::zeros)
        })
        .collect()
}

/// The mesh's triangles by where they lie along its long axis, to look for the head at
/// either end.
struct BoneEnds<'a> {
    mesh: &'a Mesh,
    /// Per triangle: centroid and area.
    samples: &'a [(Point3<f64>, f64)],
    /// Per triangle: unit normal.
    normals: Vec<Vector3<f64>>,
    /// Per triangle: position along the long axis, mm.
    proj: &'a [f64],
    tmin: f64,
    tmax: f64,
}

impl BoneEnds<'_> {
    /// The head sphere and its articular cap at the top (`top`) or bottom 80 mm of the long
    /// axis, if a sphere of radius 15-35 mm fits there.
    fn head_fit(&self, top: bool) -> Option<SphereFit> {
        let near_end = |t: f64, depth: f64| {
            if top {
                t > self.tmax - depth
            } else {
                t < self.tmin + depth
            }
        };
        let idx: Vec<usize> = (0..self.samples.len())
            .filter(|&i| near_end(self.proj[i], 80.0))
            .collect();
        let region: Vec<(Point3<f64>, f64)> = idx.iter().map(|&i| self.samples[i]).collect();
        let nrm: Vec<Vector3<f64>> = idx.iter().map(|&i| self.normals[i]).collect();
        let (c, r) = hough_sphere(&region, &nrm, 15.0, 35.0)?;
        let (c, r, cap) = self.refine_on_cap(&idx, &region, &nrm, c, r)?;
        if !(15.0..=35.0).contains(&r) {
            return None;
        }
        let pts: Vec<(Point3<f64>, f64)> = cap.iter().map(|&k| region[k]).collect();
        let cn: Vec<Vector3<f64>> = cap.iter().map(|&k| nrm[k]).collect();
        cap_of(&pts, &cn, c, r)
    }

    /// Refits the sphere (centre `c`, radius `r`) on the largest connected patch lying on it
    /// and facing away from its centre: the articular surface. Other surface near the sphere
    /// (a greater tuberosity continuing the head's contour) is cut off from it by the
    /// anatomical neck. Returns the sphere and the patch (indices into `region`).
    fn refine_on_cap(
        &self,
        idx: &[usize],
        region: &[(Point3<f64>, f64)],
        nrm: &[Vector3<f64>],
        c: Point3<f64>,
        r: f64,
    ) -> Option<(Point3<f64>, f64, Vec<usize>)> {
        let (mut c, mut r) = (c, r);
        let mut cap: Vec<usize> = Vec::new();
        for _ in 0..4 {
            let on_sphere = |k: usize, tol: f64, align: f64| {
                let d = region[k].0 - c;
                (d.norm() - r).abs() < tol && nrm[k].dot(&d) > align * d.norm()
            };
            let sel: Vec<usize> = (0..idx.len()).filter(|&k| on_sphere(k, 1.0, 0.9)).collect();
            let tris: Vec<[u32; 3]> = sel.iter().map(|&k| self.mesh.triangles[idx[k]]).collect();
            let (ncomp, comp) = meshops::edge_components(&tris);
            let mut area = vec![0.0; ncomp];
            for (j, &k) in sel.iter().enumerate() {
                area[comp[j] as usize] += region[k].1;
            }
            let best = (0..ncomp).max_by(|&x, &y| area[x].total_cmp(&area[y]))? as u32;
            cap = sel
                .iter()
                .zip(&comp)
                .filter(|(k, &cc)| cc == best && on_sphere(**k, 1.5, 0.9))
                .map(|(k, _)| *k)
                .collect();
            let pts: Vec<(Point3<f64>, f64)> = cap.iter().map(|&k| region[k]).collect();
            let (c2, r2) = fit_sphere(&pts)?;
            c = c2;
            r = r2;
        }
        Some((c, r, cap))
    }
}

/// The rigid map from the mesh's coordinates to the bone frame: `z` along the shaft (through
/// its slice centroids, toward the head), `x` lateral (away from the head axis), origin on
/// the shaft axis level with the head centre.
fn frame_of(
    samples: &[(Point3<f64>, f64)],
    head: &SphereFit,
    z0: Vector3<f64>,
    centroid: Point3<f64>,
) -> Result<Isometry3<f64>, SynthError> {
    let z = refine_shaft_axis(samples, &head.centre, head.radius, z0);
    let axis_point = shaft_axis_point(samples, &head.centre, head.radius, &z).unwrap_or(centroid);
    let origin = axis_point + z * (head.centre - axis_point).dot(&z);
    let head_axis = head.axis;
    let medial = head_axis - z * head_axis.dot(&z);
    if medial.norm() < 0.2 {
        return Err(SynthError::FrameNotFound(
            "the head axis is nearly parallel to the shaft: cannot tell medial from lateral".into(),
        ));
    }
    let x = -medial.normalize();
    let y = z.cross(&x);
    let rot = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
        x.transpose(),
        y.transpose(),
        z.transpose(),
    ]));
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    Ok(Isometry3::from_parts(
        Translation3::from(-(q * origin.coords)),
        q,
    ))
}

/// The mesh moved into the bone frame, a whole humerus cropped to its proximal part, edges
/// subdivided to `max_edge`, with its anatomy (the groove found on it when it can be).
fn bone_in_frame(
    m: &Mesh,
    head: &SphereFit,
    input_to_frame: Isometry3<f64>,
    max_edge: f64,
) -> Result<Bone, SynthError> {
    let mut fm = Mesh {
        vertices: m.vertices.iter().map(|p| input_to_frame * p).collect(),
        triangles: m.triangles.clone(),
    };
    let head_centre = input_to_frame * head.centre;
    let zmin = fm
        .vertices
        .iter()
        .map(|p| p.z)
        .fold(f64::INFINITY, f64::min);
    if zmin < -(KEEP_BELOW_HEAD + 15.0) {
        fm = crop_below(&fm, -KEEP_BELOW_HEAD)?;
    }
    let fm = meshops::subdivide_long_edges(&fm, max_edge);
    let mut anatomy = Anatomy {
        head_centre,
        head_radius: head.radius,
        head_axis: input_to_frame.rotation * head.axis,
        rim_offset: head.rim_offset,
        groove_angle: 40f64.to_radians(),
        gt_direction: -1.0,
    };
    if let Some(g) = find_groove(&fm, &anatomy) {
        anatomy.groove_angle = g;
        anatomy.gt_direction = if g > 0.0 { -1.0 } else { 1.0 };
    }
    Ok(Bone {
        mesh: fm,
        anatomy,
        input_to_frame,
    })
}

/// Slice centroids of the shaft between 40 and 120 mm below the head centre.
fn shaft_slices(
    samples: &[(Point3<f64>, f64)],
    head: &Point3<f64>,
    radius: f64,
    z: &Vector3<f64>,
) -> Vec<Point3<f64>> {
    let mut out = Vec::new();
    let start = radius + 20.0;
    let mut d = start;
    while d < 120.0 {
        let (mut s, mut w) = (Vector3::zeros(), 0.0);
        for (p, a) in samples {
            let t = (head - p).dot(z);
            if (t - d).abs() < 3.0 {
                s += p.coords * *a;
                w += a;
            }
        }
        if w > 0.0 {
            out.push(Point3::from(s / w));
        }
        d += 6.0;
    }
    out
}

fn refine_shaft_axis(
    samples: &[(Point3<f64>, f64)],
    head: &Point3<f64>,
    radius: f64,
    z0: Vector3<f64>,
) -> Vector3<f64> {
    let mut z = z0;
    for _ in 0..3 {
        let sl = shaft_slices(samples, head, radius, &z);
        if sl.len() < 5 {
            return z;
        }
        let (_, [a, ..]) = geometry::principal_axes(&sl);
        z = if a.dot(&z0) >= 0.0 { a } else { -a };
    }
    z
}

fn shaft_axis_point(
    samples: &[(Point3<f64>, f64)],
    head: &Point3<f64>,
    radius: f64,
    z: &Vector3<f64>,
) -> Option<Point3<f64>> {
    let sl = shaft_slices(samples, head, radius, z);
    if sl.is_empty() {
        return None;
    }
    let n = sl.len() as f64;
    Some(Point3::from(
        sl.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n,
    ))
}

/// Cuts the bone at height `z_cut`, keeps the part above and closes the cut with a flat cap.
pub(crate) fn crop_below(mesh: &Mesh, z_cut: f64) -> Result<Mesh, SynthError> {
    let normals = geometry::vertex_normals(&mesh.vertices, &mesh.triangles);
    let mut c = CutMesh::new(mesh, normals, 0);
    c.cut(1, &|p: &Point3<f64>| p.z - z_cut, 1, 0.3);
    let kept = c.triangles_of(1);
    let (mut sub, _) = meshops::submesh(&c.verts, &kept);
    let (ncomp, comp) = meshops::edge_components(&sub.triangles);
    if ncomp != 1 {
        // Keep the biggest piece (the shaft); anything else would be stray debris.
        let mut count = vec![0usize; ncomp];
        for &k in &comp {
            count[k as usize] += 1;
        }
        let best = (0..ncomp).max_by_key(|&k| count[k]).unwrap() as u32;
        let tris: Vec<[u32; 3]> = sub
            .triangles
            .iter()
            .zip(&comp)
            .filter(|(_, &k)| k == best)
            .map(|(t, _)| *t)
            .collect();
        sub = meshops::submesh(&sub.vertices, &tris).0;
    }
    let loops = meshops::boundary_loops(&sub.triangles).map_err(SynthError::BadMesh)?;
    if loops.len() != 1 {
        return Err(SynthError::BadMesh(format!(
            "cropping the shaft left {} boundary loops",
            loops.len()
        )));
    }
    cap_loop(&mut sub, &loops[0], 1.5);
    Ok(sub)
}

/// Closes a star-shaped planar-ish boundary loop with concentric rings toward its centroid.
/// `lp` runs as its edges do in the mesh's triangles; the cap uses them reversed.
pub(crate) fn cap_loop(mesh: &mut Mesh, lp: &[u32], spacing: f64) {
    let pts: Vec<Point3<f64>> = lp.iter().map(|&i| mesh.vertices[i as usize]).collect();
    let n = pts.len();
    let c = Point3::from(pts.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n as f64);
    let rmax = pts.iter().map(|p| (p - c).norm()).fold(0.0, f64::max);
    let rings = ((rmax / spacing).ceil() as usize).max(1);
    // Arc-length parameter of the outer loop, to place inner ring points alike.
    let mut cum = vec![0.0; n + 1];
    for i in 0..n {
        cum[i + 1] = cum[i] + (pts[(i + 1) % n] - pts[i]).norm();
    }
    let total = cum[n];
    let at = |u: f64| {
        let s = u * total;
        let k = cum.partition_point(|&x| x <= s).clamp(1, n) - 1;
        let seg = (cum[k + 1] - cum[k]).max(1e-12);
        let t = ((s - cum[k]) / seg).clamp(0.0, 1.0);
        pts[k] + (pts[(k + 1) % n] - pts[k]) * t
    };
    let mut outer: Vec<u32> = lp.to_vec();
    for j in 1..rings {
        let f = 1.0 - j as f64 / rings as f64;
        let m = ((n as f64 * f).round() as usize).max(3);
        let mut ring = Vec::with_capacity(m);
        for k in 0..m {
            let p = at(k as f64 / m as f64);
            mesh.vertices.push(c + (p - c) * f);
            ring.push((mesh.vertices.len() - 1) as u32);
        }
        zip_rings(mesh, &outer, &ring);
        outer = ring;
    }
    mesh.vertices.push(c);
    let centre = (mesh.vertices.len() - 1) as u32;
    for k in 0..outer.len() {
        mesh.triangles
            .push([outer[(k + 1) % outer.len()], outer[k], centre]);
    }
}

/// Triangulates the band between loop `a` (outer, its edges used reversed) and loop `b`
/// (inner, edges used forward), both running the same way round, by the shorter rung.
fn zip_rings(mesh: &mut Mesh, a: &[u32], b: &[u32]) {
    let (na, nb) = (a.len(), b.len());
    let p = |i: u32| mesh.vertices[i as usize];
    // Start b at the point nearest a[0].
    let off = (0..nb)
        .min_by(|&i, &j| {
            (p(b[i]) - p(a[0]))
                .norm_squared()
                .total_cmp(&(p(b[j]) - p(a[0])).norm_squared())
        })
        .unwrap_or(0);
    let bi = |j: usize| b[(j + off) % nb];
    let (mut i, mut j) = (0usize, 0usize);
    let mut tris = Vec::with_capacity(na + nb);
    while i < na || j < nb {
        let adv_a = if i == na {
            false
        } else if j == nb {
            true
        } else {
            let da = (p(a[(i + 1) % na]) - p(bi(j))).norm_squared();
            let db = (p(a[i % na]) - p(bi(j + 1))).norm_squared();
            da <= db
        };
        if adv_a {
            tris.push([a[(i + 1) % na], a[i % na], bi(j)]);
            i += 1;
        } else {
            tris.push([a[i % na], bi(j), bi(j + 1)]);
            j += 1;
        }
    }
    mesh.triangles.extend(tris);
}

/// The bicipital groove: the deepest notch of the outer radial profile on the lateral half,
/// between 5 and 22 mm below the head centre. Returns its angle from `x` toward `y`.
pub(crate) fn find_groove(mesh: &Mesh, a: &Anatomy) -> Option<f64> {
    const BINS: usize = 90;
    let mut r = [0.0f64; BINS];
    let (zlo, zhi) = (
        a.head_centre.z - 0.95 * a.head_radius,
        a.head_centre.z - 0.25 * a.head_radius,
    );
    for p in &mesh.vertices {
        if p.z < zlo || p.z > zhi {
            continue;
        }
        if ((p - a.head_centre).norm() - a.head_radius).abs() < 2.0 {
            continue;
        }
        let th = libm::atan2(p.y, p.x);
        let b = (((th + std::f64::consts::PI) / (2.0 * std::f64::consts::PI) * BINS as f64)
            as usize)
            .min(BINS - 1);
        r[b] = r[b].max((p.x * p.x + p.y * p.y).sqrt());
    }
    if r.iter().filter(|&&v| v > 0.0).count() < BINS / 2 {
        return None;
    }
    let sm: Vec<f64> = (0..BINS)
        .map(|i| (r[(i + BINS - 1) % BINS] + 2.0 * r[i] + r[(i + 1) % BINS]) / 4.0)
        .collect();
    let angle = |i: usize| {
        -std::f64::consts::PI + (i as f64 + 0.5) * 2.0 * std::f64::consts::PI / BINS as f64
    };
    let span = BINS * 50 / 360;
    let mut best: Option<(f64, f64)> = None;
    for i in 0..BINS {
        let th = angle(i);
        if th.abs() > 80f64.to_radians() {
            continue;
        }
        let (l, rr) = (sm[(i + BINS - 1) % BINS], sm[(i + 1) % BINS]);
        if sm[i] > l || sm[i] > rr {
            continue;
        }
        let left = (1..=span)
            .map(|k| sm[(i + BINS - k) % BINS])
            .fold(0.0, f64::max);
        let right = (1..=span).map(|k| sm[(i + k) % BINS]).fold(0.0, f64::max);
        let depth = left.min(right) - sm[i];
        if depth > 0.7 && best.is_none_or(|b| depth > b.1) {
            best = Some((th, depth));
        }
    }
    best.map(|b| b.0)
}
