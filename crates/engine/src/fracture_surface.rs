//! Fracture lines found on a fragment's mesh, for fragments uploaded without them.
//!
//! The paper's annotators clicked each line along the middle of the narrow fracture surface
//! (section 2.3). Here that surface is found from the mesh alone, by the kind of mesh:
//! - an open outer-surface patch: its boundary is the fracture;
//! - a closed cortical shell: the fracture band is where a face has no opposite cortex behind
//!   it; the line runs along the band's middle, between its outer and inner rim;
//! - a solid (marrow-filled) fragment: the outer cortex is the smooth piece that bulges most
//!   (the same test that finds it given a line, see [`crate::surface`]); the line runs along
//!   the crease where it meets the broad fracture faces.
//!
//! A flat end across an elongated fragment's long axis is where the CT's field of view cut the
//! shaft, not a break: it never becomes a line.

use crate::case::Mesh;
use crate::fracture_line::{dedup, smooth};
use crate::geometry::{fit_sphere, principal_axes, Obb, PointIndex};
use crate::surface::{
    bulge, components, face_geometry, has_wall_behind, paired_fraction, FaceGeometry, MeshKind,
    SHELL_PAIRED_FRACTION,
};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

/// Lines shorter than this are rim noise (a hole in the mesh, a speck of band), mm.
const MIN_LINE_MM: f64 = 15.0;
/// Neighbouring faces of one wall of a shell turn by less than this, degrees (the band meets
/// a wall at about 90).
const WALL_JOIN_DEG: f64 = 45.0;
/// A shell's normals are averaged over this many median edge lengths (at least 0.5 mm).
const SHELL_SMOOTHING_EDGES: f64 = 1.0;
/// A piece of a shell's wall is at least this fraction of the largest piece, and this many
/// mm²; smaller pieces with a cortex behind them lie in the fracture band.
const MIN_WALL_FRACTION: f64 = 0.05;
const MIN_WALL_MM2: f64 = 30.0;
/// The widest band (cortex) a shell's rims are paired across, mm.
const MAX_BAND_WIDTH_MM: f64 = 5.0;
/// A solid's normals are averaged over this many median edge lengths before creases are
/// looked for: a CT mesh's voxel steps are not creases.
const SMOOTHING_EDGES: f64 = 1.5;
/// ... and never over less than this, mm.
const MIN_SMOOTHING_MM: f64 = 1.0;
/// A face lies on a crease when a face within twice the smoothing radius has a smoothed
/// normal turned by more than this, degrees. The outer cortex turns by about 17 degrees over
/// 3 mm on the narrowest shaft (radius 10 mm); a break meets it at 60-120 degrees.
const CREASE_DEG: f64 = 40.0;
/// Solid pieces below this fraction of the largest are not candidates for the outer cortex.
const OUTER_MIN_FRACTION: f64 = 0.1;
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
}

/// Find the fracture lines of a fragment on its mesh. Fails with a message saying what to do
/// when the mesh shows no fracture surface (an intact bone, a sphere) or is too coarse.
pub fn find_lines(mesh: &Mesh) -> Result<LineFinding, String> {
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
    let (mut lines, crop_ends) = match kind {
        MeshKind::Open => open_patch(mesh, &faces, &edges, &obb),
        MeshKind::Shell => shell(mesh, &faces, &edges, &obb, h),
        MeshKind::Solid => solid(mesh, &faces, &edges, &obb, h),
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
    })
}

fn kind_name(kind: MeshKind) -> &'static str {
    match kind {
        MeshKind::Open => "open",
        MeshKind::Shell => "cortical shell",
        MeshKind::Solid => "solid",
    }
}

/// Length of a polyline, mm.
pub fn line_length_of(points: &[Point3<f64>], closed: bool) -> f64 {
    line_length(points, closed)
}

fn line_length(points: &[Point3<f64>], closed: bool) -> f64 {
    let mut s: f64 = points.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    if closed && points.len() > 2 {
        s += (points[0] - points[points.len() - 1]).norm();
    }
    s
}

fn median_edge(mesh: &Mesh) -> f64 {
    // Every few triangles are enough for a median.
    let step = (mesh.triangles.len() / 5000).max(1);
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
            rim.push(RimEdge { a, b });
        }
    }
    // Chain head to tail: edges sorted by their start vertex.
    rim.sort_unstable_by_key(|e| (e.a, e.b));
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
    let mut pts: Vec<Point3<f64>> = chain
        .iter()
        .map(|e| mesh.vertices[e.a as usize])
        .collect();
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
    let across = normal.dot(&obb.axes[0]).abs() >= CROP_MAX_TILT_DEG.to_radians().cos();
    let at_end = ((c - obb.center).dot(&obb.axes[0]) / (obb.sides[0] / 2.0).max(1e-9)).abs()
        >= CROP_MIN_END_FRACTION;
    if std::env::var("BONESET_DEBUG_LINES").is_ok() {
        eprintln!("DEBUG crop? n {} rms {rms:.2} tilt_cos {:.2} end {:.2} elong {:.2}", points.len(), normal.dot(&obb.axes[0]).abs(), ((c - obb.center).dot(&obb.axes[0]) / (obb.sides[0] / 2.0).max(1e-9)), obb.elongation());
    }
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
            confidence: if closed { 1.0 } else { 0.8 },
        });
    }
    (lines, crops)
}

/// Of the candidate point sets that are crop ends, the flattest (its index).
fn flattest_crop<'a>(candidates: impl Iterator<Item = &'a [Point3<f64>]>, obb: &Obb) -> Option<usize> {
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
    // Which way a face looks from the fragment's centre (the centre of the sphere through
    // its faces): the outer cortex away from it, the inner towards it. Noise can turn normals
    // gradually across a thin band, but not this sign.
    let step = (nt / 3000).max(1);
    let sample: Vec<Point3<f64>> = faces.centroids.iter().step_by(step).copied().collect();
    let centre = fit_sphere(&sample).map_or_else(|| Obb::of(&sample).center, |s| s.center);
    let outward: Vec<bool> = (0..nt)
        .map(|t| normals[t].dot(&(faces.centroids[t] - centre)) >= 0.0)
        .collect();
    let cos_sharp = WALL_JOIN_DEG.to_radians().cos();
    let comp = components(nt, &faces.adjacency, |a, b| {
        paired[a]
            && paired[b]
            && outward[a] == outward[b]
            && normals[a].dot(&normals[b]) > cos_sharp
    });
    let area = component_areas(&comp, &faces.areas);
    let mut walls: Vec<usize> = (0..nt).filter(|&t| paired[t] && comp[t] == t).collect();
    walls.sort_by(|&a, &b| area[b].total_cmp(&area[a]).then(a.cmp(&b)));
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
    if std::env::var("BONESET_DEBUG_LINES").is_ok() {
        let np = paired.iter().filter(|&&p| p).count();
        let top: Vec<f64> = walls.iter().take(6).map(|&c| area[c]).collect();
        eprintln!("DEBUG shell {nt} faces, paired {np}, walls {top:.0?}, wall_min {wall_min:.0}, opposite pts {}", opposite.len());
    }
    let mut candidates: Vec<(Vec<Point3<f64>>, bool)> = rims(mesh, faces, edges, &inside)
        .into_iter()
        .map(|(chain, closed)| (chain_points(mesh, &chain, closed), closed))
        .filter(|(pts, closed)| line_length(pts, *closed) >= MIN_LINE_MM)
        .collect();
    let mut crops = 0;
    if let Some(k) = flattest_crop(candidates.iter().map(|c| c.0.as_slice()), obb) {
        candidates.remove(k);
        crops += 1;
    }
    let lines = candidates
        .into_iter()
        .map(|(guide, closed)| {
            let (points, paired) = midline(&guide, &opposite, 0.3, MAX_BAND_WIDTH_MM);
            FoundLine {
                points: smooth(&dedup(&points, closed), closed, CLOSED_LINE_SMOOTHING_MM),
                closed,
                confidence: paired,
            }
        })
        .collect();
    (lines, crops)
}

/// Face normals averaged (by area) over the faces within `radius` mm.
fn smoothed_normals(faces: &FaceGeometry, radius: f64) -> Vec<Vector3<f64>> {
    (0..faces.centroids.len())
        .into_par_iter()
        .map(|t| {
            let mut n = Vector3::zeros();
            for u in faces.index.within(&faces.centroids[t], radius) {
                n += faces.normals[u] * faces.areas[u];
            }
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

/// Each guide point moved half way to its nearest opposite point when that lies within
/// `[min, max]` mm, and the fraction of points that had one.
fn midline(
    guide: &[Point3<f64>],
    opposite: &[Point3<f64>],
    min: f64,
    max: f64,
) -> (Vec<Point3<f64>>, f64) {
    if opposite.is_empty() || guide.is_empty() {
        return (guide.to_vec(), 0.0);
    }
    let index = PointIndex::new(opposite);
    let mut paired = 0usize;
    let points = guide
        .iter()
        .map(|p| match index.nearest_within(p, max) {
            Some((k, d)) if d >= min => {
                paired += 1;
                Point3::from((p.coords + opposite[k].coords) / 2.0)
            }
            _ => *p,
        })
        .collect();
    (points, paired as f64 / guide.len() as f64)
}

/// A solid fragment: the outer cortex is the piece between creases that bulges most; its rim
/// (less a crop end) moved half way across the crease is the line.
fn solid(
    mesh: &Mesh,
    faces: &FaceGeometry,
    edges: &EdgeFaces,
    obb: &Obb,
    median_edge: f64,
) -> (Vec<FoundLine>, usize) {
    let nt = mesh.triangles.len();
    let radius = (SMOOTHING_EDGES * median_edge).max(MIN_SMOOTHING_MM);
    let smoothed = smoothed_normals(faces, radius);
    let cos_crease = CREASE_DEG.to_radians().cos();
    let crease: Vec<bool> = (0..nt)
        .into_par_iter()
        .map(|t| {
            faces
                .index
                .any_within(&faces.centroids[t], 2.0 * radius, |u| {
                    smoothed[u].dot(&smoothed[t]) < cos_crease
                })
        })
        .collect();
    let comp = components(nt, &faces.adjacency, |a, b| !crease[a] && !crease[b]);
    let area = component_areas(&comp, &faces.areas);
    let largest = (0..nt)
        .filter(|&t| !crease[t])
        .map(|t| area[comp[t]])
        .fold(0.0, f64::max);
    let mut ids: Vec<usize> = (0..nt)
        .filter(|&t| !crease[t] && comp[t] == t && area[t] >= OUTER_MIN_FRACTION * largest)
        .collect();
    ids.sort_unstable();
    let (crease_r, comp_r) = (&crease, &comp);
    let members = move |c: usize| (0..nt).filter(move |&t| !crease_r[t] && comp_r[t] == c);
    // Ties go to the smaller component id, as in the surface analysis.
    let outer = ids
        .iter()
        .map(|&c| (c, bulge(members(c), &faces.centroids, &faces.normals, &faces.areas)))
        .fold(None::<(usize, f64)>, |b, x| {
            if b.is_none_or(|b| x.1 > b.1) {
                Some(x)
            } else {
                b
            }
        });
    let Some((outer, _)) = outer else {
        return (Vec::new(), 0);
    };
    if std::env::var("BONESET_DEBUG_LINES").is_ok() {
        let ncrease = (0..nt).filter(|&t| crease[t]).count();
        let info: Vec<(f64, f64)> = ids.iter().map(|&c| (area[c], bulge(members(c), &faces.centroids, &faces.normals, &faces.areas))).collect();
        eprintln!("DEBUG solid: {nt} faces, h {median_edge:.2} radius {radius:.2}, crease {ncrease}, total {:.0} mm2, pieces (area, bulge) {info:.2?}, outer {:.0}", faces.areas.iter().sum::<f64>(), area[outer]);
    }
    // The crop end: the flattest other large piece that is one.
    let others: Vec<usize> = ids.iter().copied().filter(|&c| c != outer).collect();
    let pieces: Vec<Vec<Point3<f64>>> = others
        .iter()
        .map(|&c| face_vertices(mesh, members(c)))
        .collect();
    let crop = flattest_crop(pieces.iter().map(|p| p.as_slice()), obb).map(|k| others[k]);
    // The fracture side of the crease: faces off the crease and off the outer cortex.
    let fracture_faces: Vec<usize> = (0..nt)
        .filter(|&t| !crease[t] && comp[t] != outer)
        .collect();
    let fracture_points: Vec<Point3<f64>> =
        fracture_faces.iter().map(|&t| faces.centroids[t]).collect();
    let fracture_index = PointIndex::new(&fracture_points);
    let inside: Vec<bool> = (0..nt).map(|t| !crease[t] && comp[t] == outer).collect();
    let reach = 4.0 * radius;
    let mut lines = Vec::new();
    for (chain, closed) in rims(mesh, faces, edges, &inside) {
        let pts = chain_points(mesh, &chain, closed);
        // Per rim point: the nearest fracture-side face across the crease, if any near.
        let across: Vec<Option<(usize, f64)>> = pts
            .iter()
            .map(|p| fracture_index.nearest_within(p, reach))
            .collect();
        let is_crop = |a: &Option<(usize, f64)>| {
            a.is_some_and(|(k, _)| Some(comp[fracture_faces[k]]) == crop)
        };
        // Split the rim where it runs along the crop end.
        for (run, run_closed) in runs(&pts, closed, |i| !is_crop(&across[i])) {
            let mut paired = 0usize;
            let points: Vec<Point3<f64>> = run
                .iter()
                .map(|&i| match across[i] {
                    Some((k, _)) => {
                        paired += 1;
                        Point3::from((pts[i].coords + fracture_points[k].coords) / 2.0)
                    }
                    None => pts[i],
                })
                .collect();
            let confidence = paired as f64 / run.len().max(1) as f64;
            lines.push(FoundLine {
                points: smooth(&dedup(&points, run_closed), run_closed, CLOSED_LINE_SMOOTHING_MM),
                closed: run_closed,
                confidence,
            });
        }
    }
    let crops = usize::from(crop.is_some());
    (lines, crops)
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
