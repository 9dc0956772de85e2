//! A generated CT-like case as a labelled volume, the way a hospital's segmentation hands it
//! over: one NIfTI-1 label map (`labels.nii.gz`, one voxel value per fragment) with a
//! case.json naming the `volume` and each fragment's `label`, no meshes and no fracture lines.
//!
//! The fragments are the unbroken bone's labelled voxels (the grid the CT-like meshes were
//! made from), each moved by a small rigid displacement about its centroid (the shaft, the
//! reference, stays): fragments in a CT are displaced moderately, not scattered as the mesh
//! cases are. The label map is resampled from the unbroken grid per label (trilinear, at the
//! half level: see `inside_fraction`). Each
//! fragment's displacement is the one, of a few dozen drawn (shift leaning away from the
//! bone's centre), that overlaps the fragments placed before it least; a voxel two displaced
//! fragments still both claim is left background, so no two fragments share a voxel (a little
//! bone lost there, counted in [`VolumeCase::overlap_voxels`]). The truth's `D` of each
//! fragment is its displacement, so the scorer works on these cases unchanged.

use crate::ct::{Grid, EMPTY};
use crate::{io_err, SynthCase, SynthError, Truth};
use boneset_engine::Mesh;
use boneset_io::{encode_mesh, FragmentSpec, Manifest, MeshFormat};
use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

/// File name of the label map in the case folder.
pub const VOLUME_FILE: &str = "labels.nii.gz";

/// How far the fragments of a volume case are moved from the unbroken bone.
#[derive(Debug, Clone, Copy)]
pub struct VolumeDisplacement {
    /// Largest shift of a fragment's centroid, mm; each fragment gets 30-100 % of it.
    pub max_shift_mm: f64,
    /// Largest rotation about the centroid, degrees; each fragment gets 30-100 % of it.
    pub max_rotation_deg: f64,
    /// Seed of the displacements.
    pub seed: u64,
}

/// A case as a labelled volume, with its truth.
#[derive(Debug, Clone)]
pub struct VolumeCase {
    /// case.json: `volume` and per fragment `label`, `id` and `role`.
    pub manifest: Manifest,
    /// The gzip-compressed NIfTI-1 label map (uint8, sform in the generator's mm frame).
    pub nifti_gz: Vec<u8>,
    /// The truth: per fragment its displacement as `D`.
    pub truth: Truth,
    /// The unbroken outer surface (faces grouped by fragment, as truth's `original_faces`).
    pub original: Mesh,
    /// Voxels per fragment id in the label map.
    pub voxels: BTreeMap<String, usize>,
    /// Voxels two displaced fragments both claimed (left background).
    pub overlap_voxels: usize,
    /// Grid size of the label map.
    pub dims: [usize; 3],
}

impl SynthCase {
    /// The case as a labelled volume (see the module comment); only for the CT-like kinds.
    pub fn volume_case(&self, disp: &VolumeDisplacement) -> Result<VolumeCase, SynthError> {
        let g = self.grid.as_ref().ok_or_else(|| {
            SynthError::InvalidSpec("a volume case needs a CT-like kind (solid, ct-shell)".into())
        })?;
        if !(disp.max_shift_mm.is_finite()
            && (0.0..=20.0).contains(&disp.max_shift_mm)
            && disp.max_rotation_deg.is_finite()
            && (0.0..=45.0).contains(&disp.max_rotation_deg))
        {
            return Err(SynthError::InvalidSpec(format!(
                "volume displacement {} mm / {} degrees outside [0, 20] mm / [0, 45] degrees",
                disp.max_shift_mm, disp.max_rotation_deg
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(disp.seed ^ 0x51_7cc1_b727_220a);
        let pieces = self.fragments.len();
        let stats = PieceVoxels::of(g, pieces);
        let present: Vec<bool> = self.fragments.iter().map(|f| !f.missing).collect();
        for (l, f) in self.fragments.iter().enumerate() {
            if stats.count[l] == 0 {
                return Err(SynthError::BadMesh(format!("fragment {}: no voxels", f.id)));
            }
        }
        let resampler = Resampler::new(g, &stats, disp);
        let reference = self
            .fragments
            .iter()
            .position(|f| f.id == self.truth.reference);
        let (mut out, iso) = resampler.place(&stats, reference, &present, disp, &mut rng);
        let mut truth = self.truth.clone();
        for (l, f) in self.fragments.iter().enumerate() {
            if let Some(t) = truth.fragments.get_mut(&f.id) {
                t.d = iso[l].to_homogeneous();
            }
        }
        let (overlap_voxels, voxels) = self.settle_overlaps(&mut out);
        let n = resampler.n;
        let nifti_gz = nifti1_u8_gz(&out, n, resampler.lo, resampler.h)
            .map_err(|e| SynthError::Write(e.to_string()))?;
        let manifest = self.volume_manifest(&present);
        truth.case_id = format!("{}-vol", self.case.id);
        Ok(VolumeCase {
            manifest,
            nifti_gz,
            truth,
            original: self.original.clone(),
            voxels,
            overlap_voxels,
            dims: n,
        })
    }

    /// Leaves background every voxel two displaced fragments both claimed (so no two share
    /// one) and counts them, and the voxels left to each fragment id.
    fn settle_overlaps(&self, out: &mut [u8]) -> (usize, BTreeMap<String, usize>) {
        let mut overlap_voxels = 0;
        let mut voxels = BTreeMap::new();
        for o in out.iter_mut() {
            if *o == u8::MAX {
                *o = 0;
                overlap_voxels += 1;
            } else if *o > 0 {
                *voxels
                    .entry(self.fragments[*o as usize - 1].id.clone())
                    .or_insert(0usize) += 1;
            }
        }
        (overlap_voxels, voxels)
    }

    /// case.json of the volume case: the label map, and per fragment in the case its label
    /// (piece index + 1), id and role, no meshes and no lines.
    fn volume_manifest(&self, present: &[bool]) -> Manifest {
        let frags = self
            .fragments
            .iter()
            .enumerate()
            .filter(|(l, _)| present[*l])
            .map(|(l, f)| FragmentSpec {
                id: f.id.clone(),
                mesh: None,
                label: Some(l as u16 + 1),
                role: Some(f.role),
                fracture_lines: Vec::new(),
            })
            .collect();
        let mut manifest = Manifest::new(frags);
        manifest.case_id = Some(format!("{}-vol", self.case.id));
        manifest.volume = Some(VOLUME_FILE.into());
        manifest
    }
}

/// Per piece of the unbroken grid: voxel count, centroid and index bounds, which the
/// displacements turn about and the resampling visits.
struct PieceVoxels {
    count: Vec<usize>,
    centres: Vec<Point3<f64>>,
    bmin: Vec<[usize; 3]>,
    bmax: Vec<[usize; 3]>,
}

impl PieceVoxels {
    /// The figures of the `pieces` pieces labelled in `g`.
    fn of(g: &Grid, pieces: usize) -> PieceVoxels {
        let mut count = vec![0usize; pieces];
        let mut sum = vec![Vector3::zeros(); pieces];
        let mut bmin = vec![[usize::MAX; 3]; pieces];
        let mut bmax = vec![[0usize; 3]; pieces];
        for (v, &l) in g.label.iter().enumerate() {
            if l == EMPTY {
                continue;
            }
            let l = l as usize;
            let i = v % g.n[0];
            let j = (v / g.n[0]) % g.n[1];
            let k = v / (g.n[0] * g.n[1]);
            count[l] += 1;
            sum[l] += g.pos(i, j, k).coords;
            for (a, c) in [i, j, k].into_iter().enumerate() {
                bmin[l][a] = bmin[l][a].min(c);
                bmax[l][a] = bmax[l][a].max(c);
            }
        }
        let centres: Vec<Point3<f64>> = (0..pieces)
            .map(|l| Point3::from(sum[l] / count[l].max(1) as f64))
            .collect();
        PieceVoxels {
            count,
            centres,
            bmin,
            bmax,
        }
    }

    /// Corner `c` (bit `a` set: the high end along axis `a`) of piece `l`'s index box grown
    /// by a voxel on every side, so the box moved holds every voxel the trilinear resampling
    /// can reach.
    fn padded_corner(&self, l: usize, c: usize) -> [f64; 3] {
        [0, 1, 2].map(|a| {
            if c >> a & 1 == 0 {
                self.bmin[l][a] as f64 - 1.0
            } else {
                self.bmax[l][a] as f64 + 1.0
            }
        })
    }

    /// The centroid of the whole bone, each piece weighted by its voxels.
    fn bone_centre(&self) -> Point3<f64> {
        let total: usize = self.count.iter().sum();
        Point3::from(
            (0..self.count.len()).fold(Vector3::zeros(), |s, l| {
                s + self.centres[l].coords * self.count[l] as f64
            }) / total as f64,
        )
    }
}

/// The output grid (the unbroken grid's lattice grown by the farthest any voxel can move) and
/// the resampling of the unbroken grid's pieces onto it.
struct Resampler<'a> {
    g: &'a Grid,
    /// Size of the output grid.
    n: [usize; 3],
    /// Its first voxel centre.
    lo: Point3<f64>,
    /// Its voxel edge (the unbroken grid's), mm.
    h: f64,
}

impl<'a> Resampler<'a> {
    /// The unbroken grid on the same lattice, grown by the farthest any voxel can move (the
    /// shift plus the rotation's arc at the farthest box corner).
    fn new(g: &'a Grid, stats: &PieceVoxels, disp: &VolumeDisplacement) -> Resampler<'a> {
        let h = g.h;
        let mut reach = 0.0f64;
        for l in 0..stats.count.len() {
            for c in 0..8 {
                let ijk = [0, 1, 2].map(|a| {
                    if c >> a & 1 == 0 {
                        stats.bmin[l][a]
                    } else {
                        stats.bmax[l][a]
                    }
                });
                reach = reach.max((g.pos(ijk[0], ijk[1], ijk[2]) - stats.centres[l]).norm());
            }
        }
        let margin = ((disp.max_shift_mm + reach * disp.max_rotation_deg.to_radians()) / h).ceil()
            as usize
            + 2;
        let n = [0, 1, 2].map(|a| g.n[a] + 2 * margin);
        let lo = g.lo - Vector3::repeat(margin as f64 * h);
        Resampler { g, n, lo, h }
    }

    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.n[0] * (j + self.n[1] * k)
    }

    /// Visits the voxels of the output grid piece `l` covers when moved by `d` (its indicator
    /// resampled from the unbroken grid, over the output voxels of its moved box).
    fn covered(
        &self,
        stats: &PieceVoxels,
        l: usize,
        d: &Isometry3<f64>,
        visit: &mut dyn FnMut(usize),
    ) {
        let (g, n, lo, h) = (self.g, self.n, self.lo, self.h);
        let inv = d.inverse();
        let (mut blo, mut bhi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for c in 0..8 {
            let ijk = stats.padded_corner(l, c);
            let p = d * (g.lo + Vector3::new(ijk[0], ijk[1], ijk[2]) * h);
            for a in 0..3 {
                let x = (p[a] - lo[a]) / h;
                blo[a] = blo[a].min(x.floor());
                bhi[a] = bhi[a].max(x.ceil());
            }
        }
        let range = |a: usize| {
            let from = blo[a].max(0.0) as usize;
            let to = (bhi[a].max(0.0) as usize).min(n[a] - 1);
            from..=to
        };
        for k in range(2) {
            for j in range(1) {
                for i in range(0) {
                    let p = lo + Vector3::new(i as f64, j as f64, k as f64) * h;
                    let q = (inv * p - g.lo) / h;
                    if inside_fraction(g, l, [q.x, q.y, q.z]) > 0.5 {
                        visit(self.index(i, j, k));
                    }
                }
            }
        }
    }

    /// Places the fragments one by one, the reference first and kept where it is, each other
    /// one by [`Resampler::least_overlapping`]: the output labels (0: nobody, l + 1: piece l,
    /// `u8::MAX`: claimed twice; only present pieces are drawn) and every piece's
    /// displacement.
    fn place(
        &self,
        stats: &PieceVoxels,
        reference: Option<usize>,
        present: &[bool],
        disp: &VolumeDisplacement,
        rng: &mut ChaCha8Rng,
    ) -> (Vec<u8>, Vec<Isometry3<f64>>) {
        let pieces = stats.count.len();
        let bone_centre = stats.bone_centre();
        let mut out = vec![0u8; self.n[0] * self.n[1] * self.n[2]];
        let mut iso = vec![Isometry3::identity(); pieces];
        let order: Vec<usize> = reference
            .into_iter()
            .chain((0..pieces).filter(|&l| Some(l) != reference))
            .collect();
        for &l in &order {
            let d = if Some(l) == reference {
                Isometry3::identity()
            } else {
                self.least_overlapping(stats, l, &bone_centre, &out, disp, rng)
            };
            iso[l] = d;
            if present[l] {
                self.covered(stats, l, &d, &mut |v| {
                    out[v] = if out[v] == 0 { l as u8 + 1 } else { u8::MAX };
                });
            }
        }
        (out, iso)
    }

    /// Piece `l`'s displacement: of CANDIDATES drawn, the one that overlaps the fragments
    /// placed before it (`out`) least. Displaced fragments in a CT lie apart or impacted,
    /// rarely through each other, and the shift leans away from the bone's centre.
    fn least_overlapping(
        &self,
        stats: &PieceVoxels,
        l: usize,
        bone_centre: &Point3<f64>,
        out: &[u8],
        disp: &VolumeDisplacement,
        rng: &mut ChaCha8Rng,
    ) -> Isometry3<f64> {
        const CANDIDATES: usize = 48;
        let outward = |l: usize| {
            let v = stats.centres[l] - bone_centre;
            if v.norm() > 1e-9 {
                v.normalize()
            } else {
                Vector3::zeros()
            }
        };
        let mut best: Option<(usize, Isometry3<f64>)> = None;
        for _ in 0..CANDIDATES {
            let axis = Unit::new_normalize(random_unit(rng));
            let angle = rng.random_range(0.3..=1.0) * disp.max_rotation_deg.to_radians();
            let rot = UnitQuaternion::from_axis_angle(&axis, angle);
            // Away from the rest of the bone, give or take a random direction.
            let dir = random_unit(rng) + outward(l);
            let dir = if dir.norm() > 1e-6 {
                dir.normalize()
            } else {
                outward(l)
            };
            let shift = dir * rng.random_range(0.3..=1.0) * disp.max_shift_mm;
            let c = stats.centres[l];
            let d =
                Isometry3::from_parts(Translation3::from(c.coords + shift - rot * c.coords), rot);
            let mut overlap = 0usize;
            self.covered(stats, l, &d, &mut |v| overlap += usize::from(out[v] != 0));
            if best.as_ref().is_none_or(|b| overlap < b.0) {
                best = Some((overlap, d));
            }
            if overlap == 0 {
                break;
            }
        }
        best.expect("CANDIDATES > 0").1
    }
}

impl VolumeCase {
    /// Writes `dir/case/` (case.json and labels.nii.gz), `dir/truth.json` and
    /// `dir/original.ply`, the layout of [`SynthCase::write`].
    pub fn write(&self, dir: &Path) -> Result<(), SynthError> {
        let case_dir = dir.join(&self.truth.case_dir);
        let files = BTreeMap::from([(VOLUME_FILE.to_string(), self.nifti_gz.clone())]);
        boneset_io::write_case_dir(&case_dir, &self.manifest, &files)
            .map_err(|e| SynthError::Write(e.to_string()))?;
        let truth = dir.join("truth.json");
        std::fs::write(&truth, self.truth.to_json_string()).map_err(io_err(&truth))?;
        let orig = dir.join(&self.truth.original);
        let bytes = encode_mesh(&self.original, MeshFormat::PlyBinaryLittleEndian)
            .map_err(io_err(&orig))?;
        std::fs::write(&orig, bytes).map_err(io_err(&orig))?;
        Ok(())
    }
}

/// The trilinear interpolation at grid coordinates `q` of piece `l`'s indicator (1 on its
/// voxels, 0 elsewhere and outside the grid): a label map resampled per label, as registration
/// tools do, so a rotated fragment's surface is quantised once (as a CT of it would be) rather
/// than twice (nearest neighbour of an already voxelised mask leaves one-voxel jags).
fn inside_fraction(g: &Grid, l: usize, q: [f64; 3]) -> f64 {
    let base = q.map(|x| x.floor());
    let t = [0, 1, 2].map(|a| q[a] - base[a]);
    let mut acc = 0.0;
    for c in 0..8 {
        let mut w = 1.0;
        let mut ijk = [0usize; 3];
        let mut outside = false;
        for a in 0..3 {
            let up = c >> a & 1 == 1;
            let x = base[a] + f64::from(u8::from(up));
            w *= if up { t[a] } else { 1.0 - t[a] };
            if x < 0.0 || x >= g.n[a] as f64 {
                outside = true;
            } else {
                ijk[a] = x as usize;
            }
        }
        if !outside && w > 0.0 && g.label[g.idx(ijk[0], ijk[1], ijk[2])] as usize == l {
            acc += w;
        }
    }
    acc
}

fn random_unit<R: Rng>(rng: &mut R) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let n = v.norm();
        if (1e-3..=1.0).contains(&n) {
            return v / n;
        }
    }
}

/// A gzip-compressed single-file NIfTI-1 (`n+1`) of `uint8` labels, x fastest, voxel
/// `(i, j, k)` at `lo + h·(i, j, k)` (sform, code 1; qform unset), mm.
///
/// Written by hand: the `nifti` crate the reader uses has no writer without ndarray, and a
/// label map needs only the fixed 348-byte header (the fields nibabel writes for a uint8
/// image), the 4-byte empty extension flag and the voxels. The volume tests also read
/// nibabel's own files, so the reader is not checked only against this writer.
pub(crate) fn nifti1_u8_gz(
    labels: &[u8],
    n: [usize; 3],
    lo: Point3<f64>,
    h: f64,
) -> std::io::Result<Vec<u8>> {
    assert_eq!(
        labels.len(),
        n[0] * n[1] * n[2],
        "labels match the dimensions"
    );
    let mut hd = vec![0u8; 352];
    let put_i16 = |b: &mut [u8], at: usize, v: i16| b[at..at + 2].copy_from_slice(&v.to_le_bytes());
    let put_f32 = |b: &mut [u8], at: usize, v: f32| b[at..at + 4].copy_from_slice(&v.to_le_bytes());
    hd[0..4].copy_from_slice(&348i32.to_le_bytes());
    hd[38] = b'r'; // regular
    let dim = [3, n[0], n[1], n[2], 1, 1, 1, 1];
    for (a, &d) in dim.iter().enumerate() {
        put_i16(
            &mut hd,
            40 + 2 * a,
            i16::try_from(d).expect("dimension fits NIfTI-1"),
        );
    }
    put_i16(&mut hd, 70, 2); // datatype: DT_UINT8
    put_i16(&mut hd, 72, 8); // bitpix
    let pix = [1.0, h, h, h, 1.0, 0.0, 0.0, 0.0];
    for (a, &p) in pix.iter().enumerate() {
        put_f32(&mut hd, 76 + 4 * a, p as f32);
    }
    put_f32(&mut hd, 108, 352.0); // vox_offset
    put_f32(&mut hd, 112, 1.0); // scl_slope
    hd[123] = 2; // xyzt_units: mm
    let descrip = b"boneset synth label map";
    hd[148..148 + descrip.len()].copy_from_slice(descrip);
    put_i16(&mut hd, 252, 0); // qform_code
    put_i16(&mut hd, 254, 1); // sform_code: scanner
    for r in 0..3 {
        for c in 0..4 {
            let v = match c {
                3 => lo[r],
                _ if c == r => h,
                _ => 0.0,
            };
            put_f32(&mut hd, 280 + 16 * r + 4 * c, v as f32);
        }
    }
    hd[344..348].copy_from_slice(b"n+1\0");
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    gz.write_all(&hd)?;
    gz.write_all(labels)?;
    gz.finish()
}
