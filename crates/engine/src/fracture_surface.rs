//! Fracture lines found on a fragment's mesh, for fragments uploaded without them.
//!
//! The paper's annotators clicked each line along the middle of the narrow fracture surface
//! (section 2.3). Here that surface is found from the mesh alone, by the kind of mesh:
//! - an open outer-surface patch: its boundary is the fracture;
//! - a closed cortical shell: the fracture band is where a face has no opposite cortex behind
//!   it; the line runs along the band's middle, between its outer and inner rim;
//! - a solid (marrow-filled) fragment: the fracture faces are rough, the outer cortex smooth;
//!   the cortex is seeded by the large smooth piece that bulges most (the test that finds it
//!   given a line, in `surface.rs`), grown up to the rounded edge where it turns into a
//!   fracture face, and that edge is the line.
//!
//! A flat end across an elongated fragment's long axis is where the CT's field of view cut the
//! shaft, not a break: it never becomes a line.

use crate::case::Mesh;
use crate::fracture_line::{dedup, smooth};
use crate::fragments::select;
use crate::geometry::{fit_sphere, principal_axes, Obb, PointIndex};
use crate::result::{FragmentLines, LineDoc, LineSource, LinesDocument};
use crate::surface::{
    bulge, components, face_geometry, has_wall_behind, paired_fraction, FaceGeometry, MeshKind,
    SHELL_PAIRED_FRACTION,
};
use crate::{Case, EngineError, FractureLineInput, Params};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use std::borrow::Cow;
use std::collections::BTreeMap;

/// Lines shorter than this are rim noise (a hole in the mesh, a speck of band), mm.
const MIN_LINE_MM: f64 = 15.0;
/// A closed rim shorter than this is a hole in a wall, not a fragment's loop: it encloses
/// less than 130 mm², below the smallest fragment the engine takes (195 mm² by default), mm.
const MIN_LOOP_MM: f64 = 40.0;

/// The shortest rim of a wall that can guide a line.
fn min_guide(closed: bool) -> f64 {
    if closed {
        MIN_LOOP_MM
    } else {
        MIN_LINE_MM
    }
}
/// Neighbouring faces of one wall of a shell turn by less than this, degrees (the band meets
/// a wall at about 90).
const WALL_JOIN_DEG: f64 = 45.0;
/// A shell's normals are averaged over this many median edge lengths (at least 0.5 mm).
const SHELL_SMOOTHING_EDGES: f64 = 1.0;
/// A piece of a shell's wall is at least this fraction of the largest piece, and this many
/// mm²; smaller pieces with a cortex behind them lie in the fracture band.
const MIN_WALL_FRACTION: f64 = 0.05;
const MIN_WALL_MM2: f64 = 30.0;
/// A shell's guide is not split where it borders another wall for at most this long, mm.
const BRIDGE_MM: f64 = 3.0;
/// The widest band (cortex) a shell's rims are paired across, mm.
const MAX_BAND_WIDTH_MM: f64 = 5.0;
/// A solid's normals are averaged over this many median edge lengths before creases are
/// looked for: a CT mesh's voxel steps are not creases.
const SMOOTHING_EDGES: f64 = 2.0;
/// ... and never over less than this, mm.
const MIN_SMOOTHING_MM: f64 = 1.0;
/// A solid's face is smooth when every smoothed normal within [`SMOOTH_WINDOW_MM`] lies
/// within this of its own, degrees: the outer cortex turns by about 17 degrees over 3 mm on
/// the narrowest shaft (radius 10 mm); a break is wavy by millimetres and meets the cortex at
/// 60-120 degrees.
const SMOOTH_DEG: f64 = 25.0;
/// See [`SMOOTH_DEG`], mm.
const SMOOTH_WINDOW_MM: f64 = 2.5;
/// The outer cortex grows over faces whose normal lies within this of the nearest face of the
/// cortex as found, degrees (see [`grow_cortex`]).
const GROW_DEG: f64 = 35.0;
/// ... up to this many times the smoothness window and smoothing radius from it: the faces
/// next to a rounded edge are not smooth, and the edge is rounded over about one window.
const GROW_REACH: f64 = 2.0;
/// Solid pieces below this fraction of the largest are not candidates for the outer cortex.
const OUTER_MIN_FRACTION: f64 = 0.1;
/// Smooth pieces smaller than this are specks, mm².
const MIN_PIECE_MM2: f64 = 20.0;
/// A piece the cortex's growth reaches is cortex too when it bulges at least this much (a
/// fracture face's piece is flat or hollow: about -0.8 to 0.3; the cortex's 0.4 on the shaft,
/// 0.8-0.9 elsewhere).
const ABSORB_MIN_BULGE: f64 = 0.35;
/// Where the neighbours are near, a piece that does not face them is cortex when it bulges
/// at least this much (a hollow piece is a fracture face a wave bent).
const FACED_MIN_BULGE: f64 = 0.0;
/// ... and the largest such piece, weighted by how much it bulges (at least this), seeds it.
const FACED_MIN_SCORE_BULGE: f64 = 0.1;
/// Where the neighbours are near, the cortex grows again from where it stopped this many
/// times at most, never onto a face that faces a neighbour (a tuberosity's cortex is bumpy:
/// one growth from a small smooth seed covers half of it).
const FACED_GROWTH_ROUNDS: usize = 4;
/// Pieces of cortex joined across gaps, at most (rounds of growth).
const MAX_CORTEX_PIECES: usize = 16;
/// A crop end is flat to within this RMS, mm (a cut by the field of view is a plane; a break
/// is wavy by millimetres).
const CROP_MAX_RMS_MM: f64 = 0.5;
/// A crop end's plane lies across the fragment's long axis within this angle, degrees.
const CROP_MAX_TILT_DEG: f64 = 25.0;
/// Only a fragment this elongated (OBB longest side over the second) has a crop end.
const CROP_MIN_ELONGATION: f64 = 1.5;
/// A crop end lies in the outer part of the fragment's length: beyond this fraction of the
/// half length from the box centre.
const CROP_MIN_END_FRACTION: f64 = 0.5;
/// Meshes coarser than this (median edge, mm) cannot show a cortex a few mm thick.
const MAX_MEDIAN_EDGE_MM: f64 = 3.0;
/// Gaussian smoothing along a found line, mm: a CT mesh's rims step by a voxel.
const CLOSED_LINE_SMOOTHING_MM: f64 = 1.0;
/// Below this confidence a found line is reported as unsure.
pub const UNSURE_CONFIDENCE: f64 = 0.6;
/// A line this long or longer is not doubted for its length, mm.
const CONFIDENT_LENGTH_MM: f64 = 40.0;
/// An open line (its ends where the fracture surface ends on no cortex, or a crop cut it) is
/// less sure than a closed loop.
const OPEN_LINE_CONFIDENCE: f64 = 0.8;
/// Every few triangles are enough for a median edge length: about this many.
const MEDIAN_EDGE_TRIANGLES: usize = 5000;

/// A face of a solid faces a neighbour's face when one lies within this in front of it, mm:
/// in a CT the fragments of a fracture lie where the break left them, a few mm apart.
const FACING_MM: f64 = 12.0;
/// ... with its outward normal turned at least this far from the face's, degrees (the two
/// sides of a break face each other; cortex beside cortex across a line runs parallel).
const FACING_MIN_DEG: f64 = 140.0;
/// The other face may lie this far behind the face (voxels two fragments both claimed are
/// left out, but a moved fragment may dip into its neighbour), mm.
const FACING_BEHIND_MM: f64 = 1.0;
/// The neighbours tell a solid's faces apart only when at least this fraction of its area
/// faces one: otherwise the fragments were moved apart (or the case has one), and the
/// mesh's shape alone decides.
const MIN_FACING_FRACTION: f64 = 0.05;
/// A smooth piece that faces a neighbour over more than this fraction of its area is a
/// fracture face, not the outer cortex.
const MAX_CORTEX_FACING: f64 = 0.5;
/// The fragments lie in place (as a CT shows them) when at least this fraction of them face
/// another over [`MIN_FACING_FRACTION`] of their surface; only then do the neighbours count.
const IN_PLACE_FRAGMENTS: f64 = 2.0 / 3.0;
/// The neighbours' faces are thinned to about one per this area, mm².
const NEIGHBOUR_FACE_MM2: f64 = 0.5;

/// The other fragments of a case where they lie: their faces' centroids and outward
/// normals, thinned. A solid's fracture faces face a neighbour's; its outer cortex does not.
pub struct Neighbours {
    index: PointIndex,
    points: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
    fragment: Vec<usize>,
    in_place: bool,
}

impl Neighbours {
    /// The faces of every mesh, tagged with its position in `meshes`.
    pub fn of(meshes: &[&Mesh]) -> Neighbours {
        let mut points = Vec::new();
        let mut normals = Vec::new();
        let mut fragment = Vec::new();
        for (i, mesh) in meshes.iter().enumerate() {
            // Normals as the line finding orients them (outwards).
            let faces = face_geometry(mesh);
            let mut area = 0.0;
            for t in 0..faces.centroids.len() {
                area += faces.areas[t];
                if area >= NEIGHBOUR_FACE_MM2 {
                    area = 0.0;
                    points.push(faces.centroids[t]);
                    normals.push(faces.normals[t]);
                    fragment.push(i);
                }
            }
        }
        let mut n = Neighbours {
            index: PointIndex::new(&points),
            points,
            normals,
            fragment,
            in_place: false,
        };
        // In place: most fragments face another over part of their surface (fragments moved
        // apart at random touch one now and then; a CT's touch all round).
        let facing_ones = (0..meshes.len())
            .filter(|&i| {
                let own: Vec<usize> = (0..n.points.len())
                    .filter(|&u| n.fragment[u] == i)
                    .collect();
                let faced = own
                    .iter()
                    .filter(|&&u| n.faces_another(&n.points[u], &n.normals[u], i))
                    .count();
                !own.is_empty() && faced as f64 >= MIN_FACING_FRACTION * own.len() as f64
            })
            .count();
        n.in_place =
            meshes.len() >= 2 && facing_ones as f64 >= IN_PLACE_FRAGMENTS * meshes.len() as f64;
        n
    }

    /// Whether the fragments lie as a CT shows a fracture: most of them face another over part
    /// of their surface.
    pub fn in_place(&self) -> bool {
        self.in_place
    }

    /// Whether a face at `c` with outward normal `n` of the fragment `own` faces another's.
    fn faces_another(&self, c: &Point3<f64>, n: &Vector3<f64>, own: usize) -> bool {
        let cos = libm::cos(FACING_MIN_DEG.to_radians());
        self.index.any_within(c, FACING_MM, |u| {
            self.fragment[u] != own
                && self.normals[u].dot(n) <= cos
                && (self.points[u] - c).dot(n) >= -FACING_BEHIND_MM
        })
    }

    /// Per face of `faces` (of the fragment at `own`), whether it faces another fragment's.
    fn facing(&self, faces: &FaceGeometry, own: usize) -> Vec<bool> {
        (0..faces.centroids.len())
            .into_par_iter()
            .map(|t| self.faces_another(&faces.centroids[t], &faces.normals[t], own))
            .collect()
    }
}

/// A fracture line found on a mesh, in the mesh's coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct FoundLine {
    /// Points along the line, about one per mesh edge.
    pub points: Vec<Point3<f64>>,
    /// A loop (the last point joins the first).
    pub closed: bool,
    /// How sure the finding is, 0-1: the fraction of the line where the fracture surface was
    /// seen on both of its sides (both rims of a shell's band, the outer cortex and the
    /// fracture face of a solid), less for short lines. Open patches' boundaries are certain.
    pub confidence: f64,
}

/// What was found on one mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct LineFinding {
    /// The kind of mesh, as the engine detects it.
    pub kind: MeshKind,
    /// The fracture lines, longest first.
    pub lines: Vec<FoundLine>,
    /// Flat crop ends (the CT's field of view) that were left out.
    pub crop_ends: usize,
    /// A solid's outer cortex as found, per face of the mesh: the side of its lines the
    /// engine takes for the outside (the lines are its rim).
    pub cortex: Option<Vec<bool>>,
    /// The fragment was looked at among its case's fragments and they lie in place (as a
    /// segmentation leaves them, see [`Neighbours::in_place`]).
    pub in_place: bool,
}

/// Find the fracture lines of a fragment on its mesh. Fails with a message saying what to do
/// when the mesh shows no fracture surface (an intact bone, a sphere) or is too coarse.
pub fn find_lines(mesh: &Mesh) -> Result<LineFinding, String> {
    find_lines_among(mesh, None)
}

/// [`find_lines`] for the fragment at `own` of the meshes `neighbours` was made of: where
/// the fragments lie as the CT left them, a solid's faces that face a neighbour's are taken
/// for fracture faces.
pub fn find_lines_among(
    mesh: &Mesh,
    neighbours: Option<(&Neighbours, usize)>,
) -> Result<LineFinding, String> {
    if mesh.triangles.len() < 4 {
        return Err("the mesh has too few triangles to show a fracture surface".into());
    }
    let h = median_edge(mesh);
    if h > MAX_MEDIAN_EDGE_MM {
        return Err(format!(
            "the mesh is too coarse to find a fracture line on (median edge {h:.1} mm, at most \
             {MAX_MEDIAN_EDGE_MM} mm): export it at the CT's resolution, or annotate its lines"
        ));
    }
    let faces = face_geometry(mesh);
    let edges = EdgeFaces::new(mesh);
    let vertices: Vec<Point3<f64>> = used_vertices(mesh);
    let obb = Obb::of(&vertices);
    let kind = if !faces.closed {
        MeshKind::Open
    } else if paired_fraction(&faces.index, &faces.centroids, &faces.normals, &faces.areas)
        >= SHELL_PAIRED_FRACTION
    {
        MeshKind::Shell
    } else {
        MeshKind::Solid
    };
    let (mut lines, crop_ends, cortex) = match kind {
        MeshKind::Open => {
            let (lines, crops) = open_patch(mesh, &faces, &edges, &obb);
            (lines, crops, None)
        }
        MeshKind::Shell => {
            let (lines, crops) = shell(mesh, &faces, &edges, &obb, h);
            (lines, crops, None)
        }
        MeshKind::Solid => {
            let facing = neighbours
                .filter(|(n, _)| n.in_place)
                .map(|(n, own)| n.facing(&faces, own));
            solid(mesh, &faces, &edges, &obb, h, facing.as_deref())
        }
    };
    lines.retain(|l| line_length(&l.points, l.closed) >= MIN_LINE_MM);
    if lines.is_empty() {
        let why = match kind {
            MeshKind::Open => "its boundary is only a flat crop end",
            MeshKind::Shell => "every face of the shell has an opposite cortex behind it",
            MeshKind::Solid => "its surface has no crease where a break would meet the cortex",
        };
        return Err(format!(
            "no fracture surface was found on this {} mesh ({why}): is it an intact bone? \
             Annotate its fracture lines, or leave it out",
            kind_name(kind)
        ));
    }
    for l in &mut lines {
        let length = line_length(&l.points, l.closed);
        l.confidence = (l.confidence * (length / CONFIDENT_LENGTH_MM).min(1.0)).clamp(0.0, 1.0);
    }
    lines.sort_by(|a, b| {
        line_length(&b.points, b.closed).total_cmp(&line_length(&a.points, a.closed))
    });
    Ok(LineFinding {
        kind,
        lines,
        crop_ends,
        cortex,
        in_place: neighbours.is_some_and(|(n, _)| n.in_place),
    })
}

fn kind_name(kind: MeshKind) -> &'static str {
    match kind {
        MeshKind::Open => "open",
        MeshKind::Shell => "cortical shell",
        MeshKind::Solid => "solid",
    }
}

fn line_length(points: &[Point3<f64>], closed: bool) -> f64 {
    let mut s: f64 = points.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    if closed && points.len() > 2 {
        s += (points[0] - points[points.len() - 1]).norm();
    }
    s
}

fn median_edge(mesh: &Mesh) -> f64 {
    let step = (mesh.triangles.len() / MEDIAN_EDGE_TRIANGLES).max(1);
    let mut e: Vec<f64> = mesh
        .triangles
        .iter()
        .step_by(step)
        .map(|t| (mesh.vertices[t[1] as usize] - mesh.vertices[t[0] as usize]).norm())
        .collect();
    if e.is_empty() {
        return 0.0;
    }
    let mid = e.len() / 2;
    *e.select_nth_unstable_by(mid, f64::total_cmp).1
}

fn used_vertices(mesh: &Mesh) -> Vec<Point3<f64>> {
    let mut used = vec![false; mesh.vertices.len()];
    for t in &mesh.triangles {
        for &v in t {
            used[v as usize] = true;
        }
    }
    mesh.vertices
        .iter()
        .zip(&used)
        .filter(|(_, &u)| u)
        .map(|(p, _)| *p)
        .collect()
}

/// No face across an edge (a boundary or a non-manifold edge).
const NONE: u32 = u32::MAX;

/// For every triangle and each of its edges `(t[k], t[k+1])`, the triangle across it.
struct EdgeFaces {
    across: Vec<[u32; 3]>,
}

impl EdgeFaces {
    fn new(mesh: &Mesh) -> EdgeFaces {
        let nt = mesh.triangles.len();
        let mut keys: Vec<(u32, u32, u32, u8)> = Vec::with_capacity(3 * nt);
        for (t, tri) in mesh.triangles.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                if a != b {
                    keys.push((a.min(b), a.max(b), t as u32, k as u8));
                }
            }
        }
        keys.sort_unstable();
        let mut across = vec![[NONE; 3]; nt];
        let mut i = 0;
        while i < keys.len() {
            let mut j = i + 1;
            while j < keys.len() && keys[j].0 == keys[i].0 && keys[j].1 == keys[i].1 {
                j += 1;
            }
            // Only a manifold edge joins two faces.
            if j - i == 2 && keys[i].2 != keys[i + 1].2 {
                let (a, b) = (keys[i], keys[i + 1]);
                across[a.2 as usize][a.3 as usize] = b.2;
                across[b.2 as usize][b.3 as usize] = a.2;
            }
            i = j;
        }
        EdgeFaces { across }
    }
}

/// One directed edge on the rim of a face set: from vertex `a` to `b`, the way round that
/// keeps the set on the left seen from outside.
#[derive(Clone, Copy)]
struct RimEdge {
    a: u32,
    b: u32,
    /// The face across the edge, outside the set ([`NONE`] on a mesh boundary).
    across: u32,
}

/// The rim of the faces where `inside` holds: polylines of vertex indices with the faces
/// across each edge, and whether each closes.
fn rims(
    mesh: &Mesh,
    faces: &FaceGeometry,
    edges: &EdgeFaces,
    inside: &[bool],
) -> Vec<(Vec<RimEdge>, bool)> {
    let mut rim: Vec<RimEdge> = Vec::new();
    for (t, tri) in mesh.triangles.iter().enumerate() {
        if !inside[t] {
            continue;
        }
        // Walk the edges the way the outward normal says is counter-clockwise.
        let [p, q, r] = tri.map(|i| mesh.vertices[i as usize]);
        let along = (q - p).cross(&(r - p)).dot(&faces.normals[t]) >= 0.0;
        for k in 0..3 {
            let u = edges.across[t][k];
            if u != NONE && inside[u as usize] {
                continue;
            }
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            let (a, b) = if along { (a, b) } else { (b, a) };
            rim.push(RimEdge { a, b, across: u });
        }
    }
    // Chain head to tail: edges sorted by their start vertex.
    rim.sort_unstable_by_key(|e| (e.a, e.b, e.across));
    let starting = |v: u32| {
        let lo = rim.partition_point(|e| e.a < v);
        let hi = rim.partition_point(|e| e.a <= v);
        lo..hi
    };
    let mut used = vec![false; rim.len()];
    let mut out = Vec::new();
    for s in 0..rim.len() {
        if used[s] {
            continue;
        }
        used[s] = true;
        let mut chain = vec![rim[s]];
        let mut closed = false;
        loop {
            let end = chain[chain.len() - 1].b;
            if end == rim[s].a {
                closed = true;
                break;
            }
            let Some(next) = starting(end).find(|&e| !used[e]) else {
                break;
            };
            used[next] = true;
            chain.push(rim[next]);
        }
        out.push((chain, closed));
    }
    // An open chain may continue one that started later at its end: join them.
    join_open_chains(out)
}

/// Chains that end where another begins are one chain (the walk may start mid-way).
fn join_open_chains(chains: Vec<(Vec<RimEdge>, bool)>) -> Vec<(Vec<RimEdge>, bool)> {
    let (mut closed, mut open): (Vec<_>, Vec<_>) = chains.into_iter().partition(|c| c.1);
    let mut joined = true;
    while joined {
        joined = false;
        'outer: for i in 0..open.len() {
            for j in 0..open.len() {
                if i != j && open[i].0.last().map(|e| e.b) == open[j].0.first().map(|e| e.a) {
                    let tail = std::mem::take(&mut open[j].0);
                    open[i].0.extend(tail);
                    open.remove(j);
                    joined = true;
                    break 'outer;
                }
            }
        }
    }
    for c in &mut open {
        if c.0.first().map(|e| e.a) == c.0.last().map(|e| e.b) {
            c.1 = true;
        }
    }
    closed.extend(open);
    closed
}

fn chain_points(mesh: &Mesh, chain: &[RimEdge], closed: bool) -> Vec<Point3<f64>> {
    let mut pts: Vec<Point3<f64>> = chain.iter().map(|e| mesh.vertices[e.a as usize]).collect();
    if !closed {
        if let Some(e) = chain.last() {
            pts.push(mesh.vertices[e.b as usize]);
        }
    }
    pts
}

/// Whether `points` are a flat crop end of the fragment in `obb`: a plane across the long
/// axis of an elongated fragment, at one of its ends.
fn is_crop_end(points: &[Point3<f64>], obb: &Obb) -> bool {
    if points.len() < 8 || obb.elongation() < CROP_MIN_ELONGATION {
        return false;
    }
    let (c, axes) = principal_axes(points);
    let normal = axes[2];
    let rms = (points
        .iter()
        .map(|p| (p - c).dot(&normal).powi(2))
        .sum::<f64>()
        / points.len() as f64)
        .sqrt();
    let across = normal.dot(&obb.axes[0]).abs() >= libm::cos(CROP_MAX_TILT_DEG.to_radians());
    let at_end = ((c - obb.center).dot(&obb.axes[0]) / (obb.sides[0] / 2.0).max(1e-9)).abs()
        >= CROP_MIN_END_FRACTION;
    rms <= CROP_MAX_RMS_MM && across && at_end
}

/// An open patch: every boundary loop but a flat crop end.
fn open_patch(
    mesh: &Mesh,
    faces: &FaceGeometry,
    edges: &EdgeFaces,
    obb: &Obb,
) -> (Vec<FoundLine>, usize) {
    let all = vec![true; mesh.triangles.len()];
    let mut crops = 0;
    let mut lines = Vec::new();
    let mut candidates: Vec<(Vec<Point3<f64>>, bool)> = rims(mesh, faces, edges, &all)
        .into_iter()
        .map(|(chain, closed)| (chain_points(mesh, &chain, closed), closed))
        .collect();
    // At most one crop end: the flattest of the candidates.
    if let Some(k) = flattest_crop(candidates.iter().map(|c| c.0.as_slice()), obb) {
        candidates.remove(k);
        crops += 1;
    }
    for (pts, closed) in candidates {
        lines.push(FoundLine {
            points: dedup(&pts, closed),
            closed,
            confidence: if closed { 1.0 } else { OPEN_LINE_CONFIDENCE },
        });
    }
    (lines, crops)
}

/// Of the candidate point sets that are crop ends, the flattest (its index).
fn flattest_crop<'a>(
    candidates: impl Iterator<Item = &'a [Point3<f64>]>,
    obb: &Obb,
) -> Option<usize> {
    candidates
        .enumerate()
        .filter(|(_, pts)| is_crop_end(pts, obb))
        .map(|(k, pts)| (k, flatness(pts)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(k, _)| k)
}

fn flatness(points: &[Point3<f64>]) -> f64 {
    let (c, axes) = principal_axes(points);
    points
        .iter()
        .map(|p| (p - c).dot(&axes[2]).powi(2))
        .sum::<f64>()
        / points.len().max(1) as f64
}

/// Vertex positions of the faces in `set`.
fn face_vertices(mesh: &Mesh, set: impl Iterator<Item = usize>) -> Vec<Point3<f64>> {
    set.flat_map(|t| mesh.triangles[t].map(|v| mesh.vertices[v as usize]))
        .collect()
}

/// A closed cortical shell: its walls are the large pieces of faces with an opposite cortex
/// behind them; the line runs along the rim of the largest wall (the outer cortex), moved
/// half way across the band to the other wall's rim.
///
/// The walls' rims are followed rather than the band itself: a band face that a wavy break
/// tilts by more than about 45 degrees sees the other wall behind it, which cuts the band into
/// pieces but only dents a wall's rim.
fn shell(
    mesh: &Mesh,
    faces: &FaceGeometry,
    edges: &EdgeFaces,
    obb: &Obb,
    median_edge: f64,
) -> (Vec<FoundLine>, usize) {
    let nt = mesh.triangles.len();
    // Mesh noise turns single faces by tens of degrees: both tests read smoothed normals.
    let normals = smoothed_normals(faces, (SHELL_SMOOTHING_EDGES * median_edge).max(0.5));
    let paired: Vec<bool> = (0..nt)
        .into_par_iter()
        .map(|t| has_wall_behind(&faces.index, &faces.centroids, &normals, t))
        .collect();
    let (comp, area, walls) = wall_components(faces, &normals, &paired);
    let Some(&outer) = walls.first() else {
        return (Vec::new(), 0);
    };
    let wall_min = (MIN_WALL_FRACTION * area[outer]).max(MIN_WALL_MM2);
    let is_other_wall = |t: usize| paired[t] && comp[t] != outer && area[comp[t]] >= wall_min;
    let other_walls: Vec<bool> = (0..nt).map(is_other_wall).collect();
    let opposite: Vec<Point3<f64>> = rims(mesh, faces, edges, &other_walls)
        .into_iter()
        .flat_map(|(chain, closed)| chain_points(mesh, &chain, closed))
        .collect();
    let inside: Vec<bool> = (0..nt).map(|t| paired[t] && comp[t] == outer).collect();
    let mut candidates = rim_guides(mesh, faces, edges, &inside, &paired, median_edge);
    let mut crops = 0;
    if let Some(k) = flattest_crop(candidates.iter().map(|c| c.0.as_slice()), obb) {
        candidates.remove(k);
        crops += 1;
    }
    let mut lines = Vec::new();
    for (guide, on_band, closed) in candidates {
        for (points, run_closed) in
            midline_runs(&guide, closed, &opposite, MAX_BAND_WIDTH_MM, &on_band)
        {
            lines.push(FoundLine {
                points: smooth(
                    &dedup(&points, run_closed),
                    run_closed,
                    CLOSED_LINE_SMOOTHING_MM,
                ),
                closed: run_closed,
                confidence: 1.0,
            });
        }
    }
    (lines, crops)
}

/// The walls of a shell: faces with a wall behind them (`paired`) joined across smooth edges
/// where they look the same way from the fragment's centre. Component ids, areas by id, and
/// the walls (component ids) largest first.
fn wall_components(
    faces: &FaceGeometry,
    normals: &[Vector3<f64>],
    paired: &[bool],
) -> (Vec<usize>, Vec<f64>, Vec<usize>) {
    let nt = normals.len();
    // Which way a face looks from the fragment's centre (the centre of the sphere through
    // its faces): the outer cortex away from it, the inner towards it. Noise can turn normals
    // gradually across a thin band, but not this sign.
    let step = (nt / CENTRE_SAMPLE_FACES).max(1);
    let sample: Vec<Point3<f64>> = faces.centroids.iter().step_by(step).copied().collect();
    let centre = fit_sphere(&sample).map_or_else(|| Obb::of(&sample).center, |s| s.center);
    let outward: Vec<bool> = (0..nt)
        .map(|t| normals[t].dot(&(faces.centroids[t] - centre)) >= 0.0)
        .collect();
    let cos_sharp = libm::cos(WALL_JOIN_DEG.to_radians());
    let comp = components(nt, &faces.adjacency, |a, b| {
        paired[a]
            && paired[b]
            && outward[a] == outward[b]
            && normals[a].dot(&normals[b]) > cos_sharp
    });
    let area = component_areas(&comp, &faces.areas);
    let mut walls: Vec<usize> = (0..nt).filter(|&t| paired[t] && comp[t] == t).collect();
    walls.sort_by(|&a, &b| area[b].total_cmp(&area[a]).then(a.cmp(&b)));
    (comp, area, walls)
}

/// The fragment's centre is fitted to about this many face centroids (every n-th face of a
/// larger mesh): enough for a sphere, and quick on a CT mesh of a million faces.
const CENTRE_SAMPLE_FACES: usize = 3000;

/// The rims of the outer wall (`inside`) long enough to guide a line, each with, per point,
/// whether its edge borders the band, and whether it is closed.
fn rim_guides(
    mesh: &Mesh,
    faces: &FaceGeometry,
    edges: &EdgeFaces,
    inside: &[bool],
    paired: &[bool],
    median_edge: f64,
) -> Vec<(Vec<Point3<f64>>, Vec<bool>, bool)> {
    // A rim edge whose other side is another wall (an inner wall touching the outer one where
    // noise flips a normal's sign) is not where the wall meets the band: the guide is split
    // there, unless only for a few mm (a speck of band with a wall behind it). Each guide point keeps whether its edge borders the band.
    rims(mesh, faces, edges, inside)
        .into_iter()
        .map(|(chain, closed)| {
            let on_band = chain
                .iter()
                .map(|e| e.across == NONE || !paired[e.across as usize])
                .chain((!closed).then_some(true))
                .collect();
            let on_band = bridged(on_band, closed, (BRIDGE_MM / median_edge).ceil() as usize);
            (chain_points(mesh, &chain, closed), on_band, closed)
        })
        .filter(|(pts, _, closed)| line_length(pts, *closed) >= min_guide(*closed))
        .collect()
}

/// `keep` with its runs of `false` no longer than `max` filled in (wrapping on a loop).
fn bridged(mut keep: Vec<bool>, closed: bool, max: usize) -> Vec<bool> {
    let n = keep.len();
    if n == 0 || keep.iter().all(|&k| !k) {
        return keep;
    }
    // Start just after a kept point so that no gap is cut by the wrap.
    let start = if closed {
        (0..n).position(|i| keep[i]).map_or(0, |i| (i + 1) % n)
    } else {
        0
    };
    let mut gap: Vec<usize> = Vec::new();
    let mut seen_kept = false;
    for s in 0..n {
        let i = (start + s) % n;
        if keep[i] {
            // A gap at the open start or end of a line is not between two kept stretches.
            if gap.len() <= max && (closed || seen_kept) {
                for &g in &gap {
                    keep[g] = true;
                }
            }
            gap.clear();
            seen_kept = true;
        } else {
            gap.push(i);
        }
    }
    if closed && gap.len() <= max {
        for &g in &gap {
            keep[g] = true;
        }
    }
    keep
}

/// Face normals averaged (by area) over the faces within `radius` mm.
fn smoothed_normals(faces: &FaceGeometry, radius: f64) -> Vec<Vector3<f64>> {
    (0..faces.centroids.len())
        .into_par_iter()
        .map(|t| {
            let mut n = Vector3::zeros();
            // A visit, not a list: one allocation per face cost a third of the time.
            faces.index.any_within(&faces.centroids[t], radius, |u| {
                n += faces.normals[u] * faces.areas[u];
                false
            });
            n.try_normalize(1e-12).unwrap_or(faces.normals[t])
        })
        .collect()
}

fn component_areas(comp: &[usize], areas: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; comp.len()];
    for (t, &c) in comp.iter().enumerate() {
        out[c] += areas[t];
    }
    out
}

/// The guide polyline's points moved half way to their nearest opposite point, in runs where
/// one lies within `max` mm (each run with whether it is the whole loop): where no opposite
/// rim is near, the guide does not follow a fracture band (it detours round a fold of the
/// inner wall, or runs along a flat end), and is left out.
fn midline_runs(
    guide: &[Point3<f64>],
    closed: bool,
    opposite: &[Point3<f64>],
    max: f64,
    on_band: &[bool],
) -> Vec<(Vec<Point3<f64>>, bool)> {
    if opposite.is_empty() || guide.is_empty() {
        return Vec::new();
    }
    let index = PointIndex::new(opposite);
    let partner: Vec<Option<usize>> = guide
        .iter()
        .map(|p| index.nearest_within(p, max).map(|(k, _)| k))
        .collect();
    runs(guide, closed, |i| partner[i].is_some() && on_band[i])
        .into_iter()
        .map(|(run, run_closed)| {
            let pts = run
                .iter()
                .map(|&i| {
                    let q = opposite[partner[i].expect("kept points have a partner")];
                    Point3::from((guide[i].coords + q.coords) / 2.0)
                })
                .collect();
            (pts, run_closed)
        })
        .collect()
}

/// The outer cortex of a solid fragment as found on its faces.
struct SolidCortex {
    /// The faces of the outer cortex.
    inside: Vec<bool>,
    /// Where the cortex's growth stopped at a turn (the edge seen).
    sharp: PointIndex,
    /// The centroids of the crop end's faces (empty: none).
    crop_faces: Vec<Point3<f64>>,
    /// The smoothing radius of the normals, mm.
    radius: f64,
}

/// A solid's smooth pieces: faces whose smoothed normals within [`SMOOTH_WINDOW_MM`] all
/// lie within [`SMOOTH_DEG`] of their own, joined where they touch.
struct SmoothPieces {
    is_smooth: Vec<bool>,
    /// Per face, the piece it belongs to (named by its lowest face).
    comp: Vec<usize>,
    /// Per piece name, its area, mm².
    area: Vec<f64>,
    /// The largest piece's area, mm².
    largest: f64,
    /// The pieces that are not specks, by name.
    ids: Vec<usize>,
    /// Per piece of `ids`, how it bulges ([`bulge`]).
    bulges: Vec<f64>,
}

impl SmoothPieces {
    fn new(faces: &FaceGeometry, smoothed: &[Vector3<f64>]) -> SmoothPieces {
        let nt = faces.centroids.len();
        let cos_smooth = libm::cos(SMOOTH_DEG.to_radians());
        let is_smooth: Vec<bool> = (0..nt)
            .into_par_iter()
            .map(|t| {
                !faces
                    .index
                    .any_within(&faces.centroids[t], SMOOTH_WINDOW_MM, |u| {
                        smoothed[u].dot(&smoothed[t]) < cos_smooth
                    })
            })
            .collect();
        let comp = components(nt, &faces.adjacency, |a, b| is_smooth[a] && is_smooth[b]);
        let area = component_areas(&comp, &faces.areas);
        let largest = (0..nt)
            .filter(|&t| is_smooth[t])
            .map(|t| area[comp[t]])
            .fold(0.0, f64::max);
        // Candidates for the outer cortex are large pieces; for a crop end any that is not a
        // speck.
        let mut ids: Vec<usize> = (0..nt)
            .filter(|&t| is_smooth[t] && comp[t] == t && area[t] >= MIN_PIECE_MM2)
            .collect();
        ids.sort_unstable();
        let mut pieces = SmoothPieces {
            is_smooth,
            comp,
            area,
            largest,
            ids,
            bulges: Vec::new(),
        };
        pieces.bulges = pieces
            .ids
            .iter()
            .map(|&c| {
                bulge(
                    pieces.members(c),
                    &faces.centroids,
                    &faces.normals,
                    &faces.areas,
                )
            })
            .collect();
        pieces
    }

    /// The faces of piece `c`.
    fn members(&self, c: usize) -> impl Iterator<Item = usize> + '_ {
        (0..self.comp.len()).filter(move |&t| self.is_smooth[t] && self.comp[t] == c)
    }

    /// Per piece of `ids`, the fraction of its area that faces a neighbour (0 without).
    fn faced(&self, faces: &FaceGeometry, facing: Option<&[bool]>) -> Vec<f64> {
        self.ids
            .iter()
            .map(|&c| match facing {
                None => 0.0,
                Some(f) => {
                    let (mut a, mut all) = (0.0, 0.0);
                    for t in self.members(c) {
                        all += faces.areas[t];
                        if f[t] {
                            a += faces.areas[t];
                        }
                    }
                    a / all.max(1e-12)
                }
            })
            .collect()
    }
}

/// `facing` when it tells the solid's faces apart: when at least [`MIN_FACING_FRACTION`] of
/// its area faces a neighbour.
fn informative<'a>(faces: &FaceGeometry, facing: Option<&'a [bool]>) -> Option<&'a [bool]> {
    let total: f64 = faces.areas.iter().sum();
    facing.filter(|f| {
        (0..f.len())
            .filter(|&t| f[t])
            .map(|t| faces.areas[t])
            .sum::<f64>()
            >= MIN_FACING_FRACTION * total
    })
}

/// The outer cortex of a solid, on each face: the smooth pieces are found first, the one
/// that bulges most seeds the cortex, which is grown face by face while the surface goes on as
/// the cortex does. `None` when no piece bulges like cortex.
///
/// Where the neighbours are near (`facing`, see [`Neighbours`]), a piece that faces them is a
/// fracture face however it bulges, every other piece that is not hollow seeds the cortex,
/// and the growth goes on, never onto a face that faces a neighbour.
fn solid_cortex(
    mesh: &Mesh,
    faces: &FaceGeometry,
    edges: &EdgeFaces,
    obb: &Obb,
    median_edge: f64,
    facing: Option<&[bool]>,
) -> Option<SolidCortex> {
    let nt = mesh.triangles.len();
    let radius = (SMOOTHING_EDGES * median_edge).max(MIN_SMOOTHING_MM);
    let smoothed = smoothed_normals(faces, radius);
    let pieces = SmoothPieces::new(faces, &smoothed);
    let (ids, bulges, area) = (&pieces.ids, &pieces.bulges, &pieces.area);
    let facing = informative(faces, facing);
    let faced = pieces.faced(faces, facing);
    let min_bulge = if facing.is_some() {
        FACED_MIN_BULGE
    } else {
        ABSORB_MIN_BULGE
    };
    let cortex_like = |k: usize| bulges[k] >= min_bulge && faced[k] <= MAX_CORTEX_FACING;
    // The seed of the outer cortex: of the large pieces that bulge like cortex, the one with
    // the most area times bulge (an anatomical groove splits the cortex into pieces, each a
    // candidate; a wave crest of a fracture face can look like a small dome).
    let score = |k: usize| area[ids[k]] * bulges[k].max(FACED_MIN_SCORE_BULGE);
    let best = (0..ids.len())
        .filter(|&k| area[ids[k]] >= OUTER_MIN_FRACTION * pieces.largest && cortex_like(k))
        .fold(None::<usize>, |b, k| match b {
            Some(b) if score(b) >= score(k) => Some(b),
            _ => Some(k),
        })?;
    let outer = ids[best];
    // The crop end: the flattest other smooth piece that is one. Nothing lies beyond the
    // CT's field of view, so a piece that faces a neighbour is a break, however flat.
    let others: Vec<usize> = (0..ids.len())
        .filter(|&k| ids[k] != outer && faced[k] <= MAX_CORTEX_FACING)
        .map(|k| ids[k])
        .collect();
    let outlines: Vec<Vec<Point3<f64>>> = others
        .iter()
        .map(|&c| face_vertices(mesh, pieces.members(c)))
        .collect();
    let crop = flattest_crop(outlines.iter().map(|p| p.as_slice()), obb).map(|k| others[k]);
    let mut inside: Vec<bool> = (0..nt)
        .map(|t| pieces.comp[t] == outer && pieces.is_smooth[t])
        .collect();
    if facing.is_some() {
        for k in (0..ids.len()).filter(|&k| cortex_like(k) && Some(ids[k]) != crop) {
            for t in pieces.members(ids[k]) {
                inside[t] = true;
            }
        }
    }
    let absorbable: std::collections::BTreeSet<usize> = (0..ids.len())
        .filter(|&k| bulges[k] >= ABSORB_MIN_BULGE && faced[k] <= MAX_CORTEX_FACING)
        .map(|k| ids[k])
        .collect();
    let grow = Growth {
        faces,
        edges,
        smoothed: &smoothed,
        reach: GROW_REACH * (SMOOTH_WINDOW_MM + radius),
    };
    let mut sharp = grow.absorbing(&pieces, &absorbable, crop, &mut inside);
    if let Some(f) = facing {
        if let Some(s) = grow.faced(f, &mut inside) {
            sharp = s;
        }
    }
    let crop_faces = crop
        .map(|c| pieces.members(c).map(|t| faces.centroids[t]).collect())
        .unwrap_or_default();
    Some(SolidCortex {
        inside,
        sharp,
        crop_faces,
        radius,
    })
}

/// How a solid's outer cortex grows (see [`grow_cortex`]).
struct Growth<'a> {
    faces: &'a FaceGeometry,
    edges: &'a EdgeFaces,
    smoothed: &'a [Vector3<f64>],
    reach: f64,
}

impl Growth<'_> {
    /// One growth of `inside` ([`grow_cortex`]), never onto a `blocked` face.
    fn grow(&self, inside: &mut [bool], blocked: Option<&[bool]>) -> PointIndex {
        grow_cortex(
            self.faces,
            self.edges,
            self.smoothed,
            inside,
            self.reach,
            blocked,
        )
    }

    /// Grow, and across the gaps between pieces of the cortex: a piece the growth reaches is
    /// cortex too when it is `absorbable`, unless it is the crop end. Where growth stopped.
    fn absorbing(
        &self,
        pieces: &SmoothPieces,
        absorbable: &std::collections::BTreeSet<usize>,
        crop: Option<usize>,
        inside: &mut [bool],
    ) -> PointIndex {
        let nt = inside.len();
        let (is_smooth, comp) = (&pieces.is_smooth, &pieces.comp);
        let mut sharp = self.grow(inside, None);
        for _ in 0..MAX_CORTEX_PIECES {
            let reached: std::collections::BTreeSet<usize> = (0..nt)
                .filter(|&t| inside[t])
                .flat_map(|t| self.edges.across[t])
                .filter(|&u| u != NONE)
                .map(|u| u as usize)
                .filter(|&u| is_smooth[u] && !inside[u] && Some(comp[u]) != crop)
                .map(|u| comp[u])
                .filter(|c| absorbable.contains(c))
                .collect();
            if reached.is_empty() {
                break;
            }
            for t in 0..nt {
                if is_smooth[t] && reached.contains(&comp[t]) {
                    inside[t] = true;
                }
            }
            sharp = self.grow(inside, None);
        }
        sharp
    }

    /// Grow again from where the cortex stopped, up to [`FACED_GROWTH_ROUNDS`] times, never
    /// onto a face in `facing`. Where the last growth that added faces stopped, if any did.
    fn faced(&self, facing: &[bool], inside: &mut [bool]) -> Option<PointIndex> {
        let mut sharp = None;
        for _ in 0..FACED_GROWTH_ROUNDS {
            let before = inside.iter().filter(|&&b| b).count();
            let grown = self.grow(inside, Some(facing));
            if inside.iter().filter(|&&b| b).count() == before {
                break;
            }
            sharp = Some(grown);
        }
        sharp
    }
}

/// A solid fragment. Its fracture faces are broad and rough (a break through the marrow is wavy
/// by millimetres), its outer cortex is smooth ([`solid_cortex`]), up to the edge where it
/// turns into a fracture face. That edge, less a crop end, is the line.
fn solid(
    mesh: &Mesh,
    faces: &FaceGeometry,
    edges: &EdgeFaces,
    obb: &Obb,
    median_edge: f64,
    facing: Option<&[bool]>,
) -> (Vec<FoundLine>, usize, Option<Vec<bool>>) {
    let Some(cortex) = solid_cortex(mesh, faces, edges, obb, median_edge, facing) else {
        return (Vec::new(), 0, None);
    };
    let crop_index = PointIndex::new(&cortex.crop_faces);
    let reach = SMOOTH_WINDOW_MM + 2.0 * cortex.radius;
    let mut lines = Vec::new();
    for (chain, closed) in rims(mesh, faces, edges, &cortex.inside) {
        let pts = chain_points(mesh, &chain, closed);
        if line_length(&pts, closed) < min_guide(closed) {
            continue;
        }
        let on_crop = |i: usize| crop_index.nearest_within(&pts[i], reach).is_some();
        for (run, run_closed) in runs(&pts, closed, |i| !on_crop(i)) {
            let edge = run
                .iter()
                .filter(|&&i| {
                    cortex
                        .sharp
                        .nearest_within(&pts[i], 2.0 * median_edge)
                        .is_some()
                })
                .count();
            let points: Vec<Point3<f64>> = run.iter().map(|&i| pts[i]).collect();
            lines.push(FoundLine {
                points: smooth(
                    &dedup(&points, run_closed),
                    run_closed,
                    CLOSED_LINE_SMOOTHING_MM,
                ),
                closed: run_closed,
                confidence: edge as f64 / run.len().max(1) as f64,
            });
        }
    }
    let crops = usize::from(!cortex.crop_faces.is_empty());
    (lines, crops, Some(cortex.inside))
}

/// Grow the outer cortex `inside` across its rim while each new face goes on as the cortex
/// does: its normal within [`GROW_DEG`] of the nearest face of the cortex as found (the cortex
/// turns by less than that over the window; a fracture face meets it at 60-120 degrees) and
/// within `reach` of it. Returns where growth stopped at a turn (the edge seen), as an index of
/// those faces' centroids.
fn grow_cortex(
    faces: &FaceGeometry,
    edges: &EdgeFaces,
    smoothed: &[Vector3<f64>],
    inside: &mut [bool],
    reach: f64,
    blocked: Option<&[bool]>,
) -> PointIndex {
    let seed: Vec<usize> = (0..inside.len()).filter(|&t| inside[t]).collect();
    let seed_points: Vec<Point3<f64>> = seed.iter().map(|&t| faces.centroids[t]).collect();
    let seed_index = PointIndex::new(&seed_points);
    let cos_grow = libm::cos(GROW_DEG.to_radians());
    let mut frontier: Vec<usize> = seed.clone();
    let mut stopped = Vec::new();
    while let Some(t) = frontier.pop() {
        for &u in &edges.across[t] {
            if u == NONE || inside[u as usize] {
                continue;
            }
            let u = u as usize;
            if inside[u] {
                continue;
            }
            // A face that faces a neighbour is a fracture face: the edge is seen there too.
            if blocked.is_some_and(|b| b[u]) {
                stopped.push(faces.centroids[u]);
                continue;
            }
            let Some((k, _)) = seed_index.nearest_within(&faces.centroids[u], reach) else {
                continue;
            };
            if smoothed[u].dot(&smoothed[seed[k]]) >= cos_grow {
                inside[u] = true;
                frontier.push(u);
            } else {
                stopped.push(faces.centroids[u]);
            }
        }
    }
    PointIndex::new(&stopped)
}

/// The maximal runs of consecutive indices of a polyline where `keep` holds (wrapping on a
/// loop), each with whether it is the whole loop.
fn runs(
    pts: &[Point3<f64>],
    closed: bool,
    keep: impl Fn(usize) -> bool,
) -> Vec<(Vec<usize>, bool)> {
    let n = pts.len();
    if n == 0 {
        return Vec::new();
    }
    let kept: Vec<bool> = (0..n).map(&keep).collect();
    if kept.iter().all(|&k| k) {
        return vec![((0..n).collect(), closed)];
    }
    // On a loop, start just after a dropped point so no run is cut by the wrap.
    let start = if closed {
        (0..n).position(|i| !kept[i]).map_or(0, |i| (i + 1) % n)
    } else {
        0
    };
    let mut out = Vec::new();
    let mut cur: Vec<usize> = Vec::new();
    for s in 0..n {
        let i = (start + s) % n;
        if kept[i] {
            cur.push(i);
        } else if !cur.is_empty() {
            out.push((std::mem::take(&mut cur), false));
        }
    }
    if !cur.is_empty() {
        out.push((cur, false));
    }
    out
}

/// The case with lines found on the mesh of every taking-part fragment that was given none,
/// and what was found for each such fragment (its id to the finding).
///
/// A fragment excluded by area keeps no line (it takes no part). A taking-part fragment on
/// which no line can be found is an error naming it: never a silent guess.
pub fn with_found_lines<'a>(
    case: &'a Case,
    params: &Params,
) -> Result<(Cow<'a, Case>, BTreeMap<String, LineFinding>), EngineError> {
    let missing: Vec<usize> = (0..case.fragments.len())
        .filter(|&i| case.fragments[i].fracture_lines.is_empty())
        .collect();
    if missing.is_empty() {
        return Ok((Cow::Borrowed(case), BTreeMap::new()));
    }
    let included: Vec<bool> = match select(case, params) {
        Ok(s) => (0..case.fragments.len())
            .map(|i| s.included.contains(&i))
            .collect(),
        // The search says why it cannot run; every fragment is looked at meanwhile.
        Err(_) => vec![true; case.fragments.len()],
    };
    let neighbours = case_neighbours(case);
    let found: Vec<(usize, Result<LineFinding, String>)> = missing
        .par_iter()
        .filter(|&&i| included[i])
        .map(|&i| {
            let mesh = &case.fragments[i].mesh;
            (i, find_lines_among(mesh, Some((&neighbours, i))))
        })
        .collect();
    let mut filled = case.clone();
    let mut findings = BTreeMap::new();
    for (i, finding) in found {
        let fragment = &mut filled.fragments[i];
        let finding = finding.map_err(|message| EngineError::BadFragment {
            fragment: fragment.id.clone(),
            message: format!("it was uploaded without fracture lines, and {message}"),
        })?;
        fragment.fracture_lines = finding
            .lines
            .iter()
            .map(|l| FractureLineInput {
                points: l.points.clone(),
                closed: l.closed,
            })
            .collect();
        findings.insert(fragment.id.clone(), finding);
    }
    Ok((Cow::Owned(filled), findings))
}

/// Every fragment of the case as a neighbour of the others (in case order).
fn case_neighbours(case: &Case) -> Neighbours {
    let meshes: Vec<&Mesh> = case.fragments.iter().map(|f| &f.mesh).collect();
    Neighbours::of(&meshes)
}

/// [`case_lines`] with the case id: the document of `boneset lines`.
pub fn lines_document(case: &Case) -> LinesDocument {
    LinesDocument {
        case_id: case.id.clone(),
        fragments: case_lines(case),
    }
}

/// The fracture lines of every fragment of a case as a front end draws them: given lines as
/// uploaded, the others found on the mesh (with their confidence), or why none was found.
pub fn case_lines(case: &Case) -> Vec<FragmentLines> {
    let neighbours = case_neighbours(case);
    let found: Vec<Option<Result<LineFinding, String>>> = case
        .fragments
        .par_iter()
        .enumerate()
        .map(|(i, f)| {
            f.fracture_lines
                .is_empty()
                .then(|| find_lines_among(&f.mesh, Some((&neighbours, i))))
        })
        .collect();
    case.fragments
        .iter()
        .zip(found)
        .map(|(f, found)| match found {
            None => FragmentLines {
                id: f.id.clone(),
                source: LineSource::Given,
                mesh_kind: None,
                lines: f
                    .fracture_lines
                    .iter()
                    .map(|l| LineDoc {
                        points: l.points.iter().map(|p| [p.x, p.y, p.z]).collect(),
                        closed: l.closed,
                        confidence: None,
                    })
                    .collect(),
                error: None,
            },
            Some(Ok(finding)) => FragmentLines::found(&f.id, &finding),
            Some(Err(e)) => FragmentLines {
                id: f.id.clone(),
                source: LineSource::Extracted,
                mesh_kind: None,
                lines: Vec::new(),
                error: Some(e),
            },
        })
        .collect()
}

impl FragmentLines {
    /// The lines found on fragment `id`.
    pub fn found(id: &str, finding: &LineFinding) -> FragmentLines {
        FragmentLines {
            id: id.to_string(),
            source: LineSource::Extracted,
            mesh_kind: Some(finding.kind),
            lines: finding
                .lines
                .iter()
                .map(|l| LineDoc {
                    points: l.points.iter().map(|p| [p.x, p.y, p.z]).collect(),
                    closed: l.closed,
                    confidence: Some(l.confidence),
                })
                .collect(),
            error: None,
        }
    }

    /// True when every found line is below [`UNSURE_CONFIDENCE`].
    pub fn unsure(&self) -> bool {
        self.source == LineSource::Extracted
            && self
                .lines
                .iter()
                .all(|l| l.confidence.unwrap_or(1.0) < UNSURE_CONFIDENCE)
    }
}
