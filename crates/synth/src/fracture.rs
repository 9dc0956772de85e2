//! The fracture simulator: wavy implicit cut surfaces placed anatomically, exact mesh cutting,
//! validation of every fragment (one piece, one boundary loop, large enough), bone loss, and
//! the two mesh kinds (open outer patch, closed cortical shell).

use crate::cut::CutMesh;
use crate::frame::Bone;
use crate::meshops;
use crate::{Anatomy, SynthError};
use boneset_engine::{Mesh, Role};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Point3, Rotation3, Unit, Vector3};
use rand::Rng;
use std::collections::HashMap;
use std::f64::consts::PI;

pub(crate) const SHAFT: u8 = 0;
pub(crate) const HEAD: u8 = 1;
pub(crate) const GT: u8 = 2;
pub(crate) const LT: u8 = 3;
pub(crate) const GTP: u8 = 4;
pub(crate) const HEAD2: u8 = 5;
pub(crate) const LT2: u8 = 6;
pub(crate) const GT3: u8 = 7;
/// Between the head and shaft cuts, outside the tuberosity wedges: joins the head at the end.
pub(crate) const REST: u8 = 8;

/// The most fragments a plan makes.
pub(crate) const MAX_FRAGMENTS: usize = 8;

/// Fragment ids, roles and labels in case order.
pub(crate) const FRAGMENTS: [(&str, Role, u8); MAX_FRAGMENTS] = [
    ("shaft", Role::Shaft, SHAFT),
    ("head", Role::Head, HEAD),
    ("gt", Role::Other, GT),
    ("lt", Role::Other, LT),
    ("gtp", Role::Other, GTP),
    ("head2", Role::Other, HEAD2),
    ("lt2", Role::Other, LT2),
    ("gt3", Role::Other, GT3),
];

/// Smallest accepted fragment, OBB area (mm²): the paper's `min_fragment_area`.
pub(crate) const MIN_OBB_AREA: f64 = 195.0;
/// How many random draws before giving up.
pub(crate) const MAX_ATTEMPTS: usize = 60;
/// Vertices this close (mm) to a cut are moved onto it, to avoid slivers.
const SNAP: f64 = 0.2;

/// One smooth displacement component: amp · sin(k·x + phase).
#[derive(Debug, Clone)]
struct Wave {
    k: Vector3<f64>,
    amp: f64,
    phase: f64,
}

#[derive(Debug, Clone)]
enum Base {
    /// Signed distance to a plane, positive on the side `n` points to.
    Plane { p: Point3<f64>, n: Vector3<f64> },
    /// A wedge about the `z` axis through the origin: angles within `half` of the direction
    /// `u`; about a signed distance (positive inside) near its two half-plane faces.
    Wedge {
        u: Vector3<f64>,
        cos_a: f64,
        sin_a: f64,
    },
}

/// An implicit cut surface: a plane or wedge plus a random smooth displacement.
#[derive(Debug, Clone)]
pub(crate) struct CutSurface {
    base: Base,
    waves: Vec<Wave>,
}

impl CutSurface {
    pub(crate) fn eval(&self, x: &Point3<f64>) -> f64 {
        let b = match &self.base {
            Base::Plane { p, n } => (x - p).dot(n),
            Base::Wedge { u, cos_a, sin_a } => {
                let r = (x.x * x.x + x.y * x.y).sqrt();
                (x.x * u.x + x.y * u.y - r * cos_a) / sin_a
            }
        };
        b + self
            .waves
            .iter()
            .map(|w| w.amp * libm::sin(w.k.dot(&x.coords) + w.phase))
            .sum::<f64>()
    }
}

fn unit_vector<R: Rng>(rng: &mut R) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let l = v.norm();
        if l > 0.1 && l <= 1.0 {
            return v / l;
        }
    }
}

/// Where a cut's displacement waves run.
#[derive(Clone, Copy)]
enum WaveDir {
    /// Within the plane of normal `n`: the displaced sheet stays a graph over the plane, so
    /// it never folds whatever the slope, and all of the amplitude shows along the line.
    Tangent(Vector3<f64>),
    /// Mostly along the shaft axis: a wedge face (a half-plane containing the axis) then
    /// wiggles along its length on the bone surface.
    Axial,
}

/// A displacement of amplitude ~1.5-4 mm at wavelengths ~8-30 mm.
fn random_waves<R: Rng>(rng: &mut R, dir: WaveDir) -> Vec<Wave> {
    let mut waves = Vec::new();
    let mut push = |rng: &mut R, lambda: f64, amp: f64, max_slope: f64| {
        let d = match dir {
            WaveDir::Tangent(n) => loop {
                let v = unit_vector(rng);
                let t = v - n * v.dot(&n);
                if t.norm() > 0.2 {
                    break t.normalize();
                }
            },
            WaveDir::Axial => (Vector3::z() + unit_vector(rng) * 0.5).normalize(),
        };
        waves.push(Wave {
            k: d * (2.0 * PI / lambda),
            amp: amp.min(max_slope * lambda / (2.0 * PI)),
            phase: rng.random_range(0.0..2.0 * PI),
        });
    };
    let (l1, a1) = (rng.random_range(16.0..30.0), rng.random_range(1.5..4.0));
    push(rng, l1, a1, 0.9);
    let (l2, a2) = (rng.random_range(10.0..16.0), rng.random_range(0.5..1.5));
    push(rng, l2, a2, 0.35);
    let (l3, a3) = (rng.random_range(7.0..10.0), rng.random_range(0.2..0.6));
    push(rng, l3, a3, 0.2);
    waves
}

/// `v` tilted by a random angle up to `max_deg` about a random perpendicular axis.
fn tilt<R: Rng>(rng: &mut R, v: &Vector3<f64>, max_deg: f64) -> Vector3<f64> {
    let mut p = unit_vector(rng);
    p -= v * p.dot(v);
    if p.norm() < 1e-6 {
        return *v;
    }
    let ang = rng.random_range(0.0..max_deg).to_radians();
    Rotation3::from_axis_angle(&Unit::new_normalize(p), ang) * v
}

fn wedge(from: f64, to: f64, waves: Vec<Wave>) -> CutSurface {
    let c = 0.5 * (from + to);
    let half = (0.5 * (to - from)).abs();
    CutSurface {
        base: Base::Wedge {
            u: Vector3::new(libm::cos(c), libm::sin(c), 0.0),
            cos_a: libm::cos(half),
            sin_a: libm::sin(half).max(0.2),
        },
        waves,
    }
}

/// One cut of a plan: points labelled in `domain` (a bit mask) on its positive side get
/// `label`.
#[derive(Debug, Clone)]
pub(crate) struct Step {
    domain: u32,
    surface: CutSurface,
    label: u8,
}

/// The fragment (its index in [`FRAGMENTS`], which is its label) a point of the bone's volume
/// belongs to under `plan`: the cuts applied in order as on the surface, then the rest of the
/// metaphysis joined to the head.
pub(crate) fn label_at(plan: &[Step], p: &Point3<f64>) -> u8 {
    let mut label = HEAD;
    for s in plan {
        if s.domain & (1 << label) != 0 && s.surface.eval(p) > 0.0 {
            label = s.label;
        }
    }
    if label == REST {
        HEAD
    } else {
        label
    }
}

/// One random fracture plan: the cuts in the order they are applied.
fn draw_plan<R: Rng>(rng: &mut R, bone: &Bone, n: usize) -> Vec<Step> {
    let (head_cut, shaft_cut) = neck_cuts(rng, bone);
    let mut steps = Vec::new();
    steps.push(Step {
        domain: 1 << HEAD,
        surface: shaft_cut,
        label: SHAFT,
    });
    if n == 2 {
        return steps;
    }
    steps.push(Step {
        domain: 1 << HEAD,
        surface: head_cut,
        label: REST,
    });
    let a = &bone.anatomy;
    let t = tuberosity_cuts(rng, a, n, &mut steps);
    if n >= 5 {
        split_cuts(rng, a, n, &t, &mut steps);
    }
    steps
}

/// The head cut (near the anatomical neck, positive toward the metaphysis) and the shaft cut
/// (the surgical neck), drawn in that order whatever the plan's size so a seed's first cuts
/// are the same.
fn neck_cuts<R: Rng>(rng: &mut R, bone: &Bone) -> (CutSurface, CutSurface) {
    let a = &bone.anatomy;
    let r = a.head_radius;
    let nh = tilt(rng, &a.head_axis, 10.0);
    // Through the articular surface just above its margin: below the margin the neck's
    // concave surface lies nearly in the cut plane and would leave islands.
    let ph = a.head_centre + a.head_axis * (a.rim_offset + r * rng.random_range(-0.02..0.12));
    let head_cut = CutSurface {
        base: Base::Plane { p: ph, n: -nh },
        waves: random_waves(rng, WaveDir::Tangent(nh)),
    };
    // Surgical neck: below the lowest point of the anatomical neck on the surface.
    let z_low = bone
        .mesh
        .vertices
        .iter()
        .filter(|v| (*v - ph).dot(&nh).abs() < 1.0)
        .map(|v| v.z)
        .fold(f64::INFINITY, f64::min);
    let z_low = if z_low.is_finite() {
        z_low
    } else {
        a.head_centre.z - r
    };
    // Low enough to pass below the tuberosities, where the metaphysis narrows.
    let z_sn = z_low - rng.random_range(10.0..18.0);
    let ns = tilt(rng, &Vector3::z(), 12.0);
    let shaft_cut = CutSurface {
        base: Base::Plane {
            p: Point3::new(0.0, 0.0, z_sn),
            n: -ns,
        },
        waves: random_waves(rng, WaveDir::Tangent(ns)),
    };
    (head_cut, shaft_cut)
}

/// Where a plan's tuberosity wedges lie about the shaft axis, which the cuts splitting them
/// again are placed within.
struct Tuberosities {
    /// Angle of the bicipital groove as drawn, radians.
    g: f64,
    /// The greater tuberosity's side of the groove (+1 or -1).
    dir: f64,
    /// Angular span of the greater tuberosity's wedge, radians.
    span_gt: f64,
    /// That of the lesser tuberosity's (0 without one).
    span_lt: f64,
}

/// The greater tuberosity's wedge from the groove, and for 4 fragments or more the lesser
/// tuberosity's on the other side.
fn tuberosity_cuts<R: Rng>(
    rng: &mut R,
    a: &Anatomy,
    n: usize,
    steps: &mut Vec<Step>,
) -> Tuberosities {
    let dir = a.gt_direction;
    let g = a.groove_angle + rng.random_range(-8.0f64..8.0).to_radians();
    let span_gt = if n == 3 {
        rng.random_range(130.0f64..180.0)
    } else if n < 8 {
        rng.random_range(110.0f64..160.0)
    } else {
        // Three greater tuberosity pieces need the room.
        rng.random_range(140.0f64..175.0)
    }
    .to_radians();
    steps.push(Step {
        domain: 1 << REST,
        surface: wedge(g, g + dir * span_gt, random_waves(rng, WaveDir::Axial)),
        label: GT,
    });
    let mut span_lt = 0.0;
    if n >= 4 {
        // The lesser tuberosity on the other side of the groove; its wedge starts inside the
        // greater one (already cut away) so the groove cut is shared.
        span_lt = if n < 7 {
            rng.random_range(55.0f64..95.0)
        } else {
            // Two lesser tuberosity pieces need the room.
            rng.random_range(80.0f64..110.0)
        }
        .to_radians();
        steps.push(Step {
            domain: 1 << REST,
            surface: wedge(
                g + dir * 10f64.to_radians(),
                g - dir * span_lt,
                random_waves(rng, WaveDir::Axial),
            ),
            label: LT,
        });
    }
    Tuberosities {
        g,
        dir,
        span_gt,
        span_lt,
    }
}

/// The splits of 5 fragments and more: the greater tuberosity in two (`gtp`), then for the
/// comminuted plans the head (`head2`), the lesser tuberosity (`lt2`) and the greater
/// tuberosity once more (`gt3`).
fn split_cuts<R: Rng>(rng: &mut R, a: &Anatomy, n: usize, t: &Tuberosities, steps: &mut Vec<Step>) {
    let (g, dir, span_gt, span_lt) = (t.g, t.dir, t.span_gt, t.span_lt);
    let split = if n < 8 {
        g + dir * span_gt * rng.random_range(0.4..0.6)
    } else {
        g + dir * span_gt * rng.random_range(0.62..0.72)
    };
    steps.push(Step {
        domain: 1 << GT,
        surface: wedge(
            split,
            g + dir * (span_gt + 10f64.to_radians()),
            random_waves(rng, WaveDir::Axial),
        ),
        label: GTP,
    });
    if n >= 6 {
        steps.push(head_split(rng, a));
    }
    if n >= 7 {
        let lt_mid = g - dir * span_lt * rng.random_range(0.45..0.55);
        steps.push(Step {
            domain: 1 << LT,
            surface: wedge(
                lt_mid,
                g - dir * (span_lt + 10f64.to_radians()),
                random_waves(rng, WaveDir::Axial),
            ),
            label: LT2,
        });
    }
    if n >= 8 {
        // The greater tuberosity left between the groove and `split` cut in two again.
        let mid = g + dir * (split - g).abs() * rng.random_range(0.45..0.55);
        steps.push(Step {
            domain: 1 << GT,
            surface: wedge(
                mid,
                split + dir * 10f64.to_radians(),
                random_waves(rng, WaveDir::Axial),
            ),
            label: GT3,
        });
    }
}

/// Head split: a cut through the articular cap along the head axis, off centre so that the
/// smaller part (`head2`) is a third to a half of the cap.
fn head_split<R: Rng>(rng: &mut R, a: &Anatomy) -> Step {
    let r = a.head_radius;
    let u = {
        let v = unit_vector(rng);
        let t = v - a.head_axis * v.dot(&a.head_axis);
        t.try_normalize(1e-6).unwrap_or_else(|| {
            a.head_axis
                .cross(&Vector3::z())
                .try_normalize(1e-6)
                .unwrap_or_else(Vector3::x)
        })
    };
    let nu = tilt(rng, &u, 10.0);
    Step {
        domain: 1 << HEAD,
        surface: CutSurface {
            base: Base::Plane {
                p: a.head_centre + nu * (r * rng.random_range(0.1..0.35)),
                n: nu,
            },
            waves: random_waves(rng, WaveDir::Tangent(nu)),
        },
        label: HEAD2,
    }
}

/// A fragment's outer surface piece, in the bone frame, before noise and displacement.
#[derive(Debug, Clone)]
pub(crate) struct Piece {
    pub id: &'static str,
    pub role: Role,
    /// The outer-surface patch (after bone loss).
    pub outer: Mesh,
    /// Normals of the unbroken surface at its vertices (smoothed).
    pub normals: Vec<nalgebra::Vector3<f64>>,
    /// The boundary loop, local vertex indices, in the direction of the patch's edges.
    pub boundary: Vec<u32>,
    /// The fragment's faces in the original (unbroken) mesh: [start, end).
    pub original_faces: [usize; 2],
}

/// The result of cutting a bone.
#[derive(Debug, Clone)]
pub(crate) struct Fractured {
    /// The unbroken surface after cutting, faces grouped by fragment in case order.
    pub original: Mesh,
    pub pieces: Vec<Piece>,
    pub attempts: usize,
    /// The plan that made the pieces.
    pub plan: Vec<Step>,
}

/// Gives every piece of a label but its largest to the neighbouring label it shares most
/// edges with: wavy cuts leave small islands (a strip of the metaphysis cut off by two
/// waves), which a real fracture would leave attached to a neighbour.
fn absorb_islands(cm: &mut CutMesh, n: usize) {
    for _ in 0..3 {
        let mut changed = false;
        for label in 0..n as u8 {
            let idx: Vec<usize> = (0..cm.tris.len())
                .filter(|&i| cm.labels[i] == label)
                .collect();
            if idx.is_empty() {
                continue;
            }
            let tris: Vec<[u32; 3]> = idx.iter().map(|&i| cm.tris[i]).collect();
            let (ncomp, comp) = meshops::edge_components(&tris);
            if ncomp < 2 {
                continue;
            }
            let mut size = vec![0usize; ncomp];
            for &c in &comp {
                size[c as usize] += 1;
            }
            let keep = (0..ncomp)
                .max_by_key(|&c| (size[c], std::cmp::Reverse(c)))
                .unwrap();
            // Undirected edge -> labels of the triangles using it.
            let mut edge_labels: HashMap<(u32, u32), Vec<u8>> = HashMap::new();
            for (t, &l) in cm.tris.iter().zip(&cm.labels) {
                for e in 0..3 {
                    let (a, b) = (t[e], t[(e + 1) % 3]);
                    edge_labels.entry((a.min(b), a.max(b))).or_default().push(l);
                }
            }
            for c in (0..ncomp).filter(|&c| c != keep) {
                let mut votes = [0usize; 16];
                for (k, &ti) in idx.iter().enumerate() {
                    if comp[k] as usize != c {
                        continue;
                    }
                    let t = cm.tris[ti];
                    for e in 0..3 {
                        let (a, b) = (t[e], t[(e + 1) % 3]);
                        for &l in &edge_labels[&(a.min(b), a.max(b))] {
                            if l != label {
                                votes[l as usize] += 1;
                            }
                        }
                    }
                }
                let best = (0..16)
                    .max_by_key(|&l| (votes[l], std::cmp::Reverse(l)))
                    .unwrap();
                if votes[best] == 0 {
                    continue;
                }
                for (k, &ti) in idx.iter().enumerate() {
                    if comp[k] as usize == c {
                        cm.labels[ti] = best as u8;
                    }
                }
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
}

fn check_piece(tris: &[[u32; 3]], verts: &[Point3<f64>]) -> Result<Vec<u32>, String> {
    if tris.is_empty() {
        return Err("empty".into());
    }
    let (ncomp, _) = meshops::edge_components(tris);
    if ncomp != 1 {
        return Err(format!("{ncomp} pieces"));
    }
    let loops = meshops::boundary_loops(tris)?;
    if loops.len() != 1 {
        return Err(format!("{} boundary loops", loops.len()));
    }
    let lp = loops.into_iter().next().unwrap();
    if lp.len() < 20 {
        return Err(format!("boundary of only {} vertices", lp.len()));
    }
    let mut ids: Vec<u32> = tris.iter().flatten().copied().collect();
    ids.sort_unstable();
    ids.dedup();
    let used: Vec<Point3<f64>> = ids.iter().map(|&i| verts[i as usize]).collect();
    let area = meshops::obb_area(&used);
    if area < MIN_OBB_AREA {
        return Err(format!("OBB area {area:.0} mm² below {MIN_OBB_AREA}"));
    }
    Ok(lp)
}

/// A surface patch: mesh, per-vertex normals, boundary loop.
type Patch = (Mesh, Vec<Vector3<f64>>, Vec<u32>);

/// Removes a band of `width` mm along the boundary of a patch: cut at that distance from the
/// boundary curve and keep the inner part.
fn remove_band(
    outer: &Mesh,
    normals: &[Vector3<f64>],
    boundary: &[u32],
    width: f64,
) -> Result<Patch, String> {
    let mut samples: Vec<[f64; 3]> = Vec::new();
    let n = boundary.len();
    for k in 0..n {
        let a = outer.vertices[boundary[k] as usize];
        let b = outer.vertices[boundary[(k + 1) % n] as usize];
        let steps = ((b - a).norm() / 0.05).ceil().max(1.0) as usize;
        for s in 0..steps {
            let p = a + (b - a) * (s as f64 / steps as f64);
            samples.push([p.x, p.y, p.z]);
        }
    }
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&samples);
    let dist = |p: &Point3<f64>| {
        tree.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z])
            .distance
            .sqrt()
            - width
    };
    let mut cm = CutMesh::new(outer, normals.to_vec(), 0);
    cm.cut(1, &dist, 1, 0.1);
    let kept = cm.triangles_of(1);
    if kept.is_empty() {
        return Err("bone loss removed the whole fragment".into());
    }
    let (ncomp, comp) = meshops::edge_components(&kept);
    let kept: Vec<[u32; 3]> = if ncomp > 1 {
        let mut count = vec![0usize; ncomp];
        for &c in &comp {
            count[c as usize] += 1;
        }
        let best = (0..ncomp).max_by_key(|&c| count[c]).unwrap() as u32;
        kept.iter()
            .zip(&comp)
            .filter(|(_, &c)| c == best)
            .map(|(t, _)| *t)
            .collect()
    } else {
        kept
    };
    let (sub, parent) = meshops::submesh(&cm.verts, &kept);
    let loops = meshops::boundary_loops(&sub.triangles)?;
    if loops.len() != 1 {
        return Err(format!("{} boundary loops after bone loss", loops.len()));
    }
    let nrm = parent.iter().map(|&i| cm.normals[i as usize]).collect();
    Ok((sub, nrm, loops.into_iter().next().unwrap()))
}

/// Cuts `bone` into `n` fragments (2..=5), retrying random plans until every fragment is valid.
pub(crate) fn fracture<R: Rng>(
    rng: &mut R,
    bone: &Bone,
    n: usize,
    bone_loss: f64,
) -> Result<Fractured, SynthError> {
    let normals = meshops::smoothed_normals(&bone.mesh.vertices, &bone.mesh.triangles, 12);
    let base = CutMesh::new(&bone.mesh, normals, HEAD);
    let mut last = String::new();
    'attempt: for attempt in 1..=MAX_ATTEMPTS {
        if std::env::var_os("SYNTH_DEBUG").is_some() && !last.is_empty() {
            eprintln!("attempt {}: {last}", attempt - 1);
        }
        let plan = draw_plan(rng, bone, n);
        let cm = cut_by_plan(&base, &plan, n);
        let mut pieces = Vec::new();
        let mut ordered: Vec<[u32; 3]> = Vec::with_capacity(cm.tris.len());
        for &(id, role, label) in FRAGMENTS.iter().take(n) {
            match cut_piece(&cm, id, role, label, bone_loss, &mut ordered) {
                Ok(piece) => pieces.push(piece),
                Err(e) => {
                    last = e;
                    continue 'attempt;
                }
            }
        }
        let stray = cm.labels.iter().filter(|&&l| l as usize >= n).count();
        if stray > 0 {
            last = format!("{stray} triangles left unassigned");
            continue;
        }
        return Ok(Fractured {
            original: Mesh {
                vertices: cm.verts,
                triangles: ordered,
            },
            pieces,
            attempts: attempt,
            plan,
        });
    }
    Err(SynthError::NoValidFracture {
        attempts: MAX_ATTEMPTS,
        reason: last,
    })
}

/// The unbroken surface labelled by a plan's cuts: the rest of the metaphysis joined to the
/// head and the islands the waves cut off given to a neighbour, as a real fracture leaves them.
fn cut_by_plan(base: &CutMesh, plan: &[Step], n: usize) -> CutMesh {
    let mut cm = base.clone();
    for s in plan {
        cm.cut(s.domain, &|p| s.surface.eval(p), s.label, SNAP);
    }
    cm.relabel(REST, HEAD);
    absorb_islands(&mut cm, n);
    cm
}

/// The piece labelled `label` as a fragment's outer surface (after bone loss), its faces
/// appended to `ordered` (the unbroken surface grouped by fragment); or why it is no valid
/// fragment, which makes the plan be drawn again.
fn cut_piece(
    cm: &CutMesh,
    id: &'static str,
    role: Role,
    label: u8,
    bone_loss: f64,
    ordered: &mut Vec<[u32; 3]>,
) -> Result<Piece, String> {
    let tris = cm.triangles_of(label);
    let lp = check_piece(&tris, &cm.verts).map_err(|e| format!("fragment {id}: {e}"))?;
    let (outer, parent) = meshops::submesh(&cm.verts, &tris);
    let mut local = std::collections::HashMap::new();
    for (i, &p) in parent.iter().enumerate() {
        local.insert(p, i as u32);
    }
    let mut boundary: Vec<u32> = lp.iter().map(|g| local[g]).collect();
    let mut nrm: Vec<Vector3<f64>> = parent.iter().map(|&i| cm.normals[i as usize]).collect();
    let mut outer = outer;
    if bone_loss > 0.0 {
        match remove_band(&outer, &nrm, &boundary, bone_loss) {
            Ok((o, nn, b)) => {
                if let Err(e) = check_piece(&o.triangles, &o.vertices) {
                    return Err(format!("fragment {id} after bone loss: {e}"));
                }
                outer = o;
                nrm = nn;
                boundary = b;
            }
            Err(e) => return Err(format!("fragment {id}: {e}")),
        }
    }
    let start = ordered.len();
    ordered.extend_from_slice(&tris);
    Ok(Piece {
        id,
        role,
        outer,
        normals: nrm,
        boundary,
        original_faces: [start, ordered.len()],
    })
}

/// The closed cortical shell of a piece: the outer patch, the inner cortex offset inward by
/// `t` along the unbroken surface's normals (reversed), and the fracture band joining the two
/// boundary loops. Also returns the fracture line centred in the cortex.
pub(crate) fn shell(piece: &Piece, t: f64) -> (Mesh, Vec<Point3<f64>>) {
    let o = &piece.outer;
    let nv = o.vertices.len() as u32;
    let mut v = o.vertices.clone();
    v.extend(
        o.vertices
            .iter()
            .zip(&piece.normals)
            .map(|(p, n)| p - n * t),
    );
    let mut tris = o.triangles.clone();
    tris.extend(
        o.triangles
            .iter()
            .map(|f| [f[0] + nv, f[2] + nv, f[1] + nv]),
    );
    let b = &piece.boundary;
    let nb = b.len();
    let rings = ((t / 1.0).round() as usize).max(1);
    // ring[j][k]: vertex of ring j (0 outer .. rings inner) at boundary vertex k.
    let mut ring: Vec<Vec<u32>> = vec![b.clone()];
    for j in 1..rings {
        let f = j as f64 / rings as f64;
        let mut r = Vec::with_capacity(nb);
        for &bi in b {
            v.push(o.vertices[bi as usize] - piece.normals[bi as usize] * (t * f));
            r.push((v.len() - 1) as u32);
        }
        ring.push(r);
    }
    ring.push(b.iter().map(|&i| i + nv).collect());
    for j in 0..rings {
        for k in 0..nb {
            let k1 = (k + 1) % nb;
            let (a0, a1, b0, b1) = (ring[j][k], ring[j][k1], ring[j + 1][k], ring[j + 1][k1]);
            tris.push([a1, a0, b0]);
            tris.push([a1, b0, b1]);
        }
    }
    let line = b
        .iter()
        .map(|&i| o.vertices[i as usize] - piece.normals[i as usize] * (0.5 * t))
        .collect();
    (
        Mesh {
            vertices: v,
            triangles: tris,
        },
        line,
    )
}

/// The open outer patch of a piece and its fracture line (its boundary).
pub(crate) fn open_patch(piece: &Piece) -> (Mesh, Vec<Point3<f64>>) {
    let line = piece
        .boundary
        .iter()
        .map(|&i| piece.outer.vertices[i as usize])
        .collect();
    (piece.outer.clone(), line)
}
