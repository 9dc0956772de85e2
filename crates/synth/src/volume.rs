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
        // Per piece: voxel count, centroid and index bounds in the unbroken grid.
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
        let h = g.h;
        let present: Vec<bool> = self.fragments.iter().map(|f| !f.missing).collect();
        let centres: Vec<Point3<f64>> = (0..pieces)
            .map(|l| Point3::from(sum[l] / count[l].max(1) as f64))
            .collect();
        for (l, f) in self.fragments.iter().enumerate() {
            if count[l] == 0 {
                return Err(SynthError::BadMesh(format!("fragment {}: no voxels", f.id)));
            }
        }
        // The output grid: the unbroken grid on the same lattice, grown by the farthest any
        // voxel can move (the shift plus the rotation's arc at the farthest box corner).
        let mut reach = 0.0f64;
        for l in 0..pieces {
            for c in 0..8 {
                let ijk = [0, 1, 2].map(|a| {
                    if c >> a & 1 == 0 {
                        bmin[l][a]
                    } else {
                        bmax[l][a]
                    }
                });
                reach = reach.max((g.pos(ijk[0], ijk[1], ijk[2]) - centres[l]).norm());
            }
        }
        let margin = ((disp.max_shift_mm + reach * disp.max_rotation_deg.to_radians()) / h).ceil()
            as usize
            + 2;
        let n = [0, 1, 2].map(|a| g.n[a] + 2 * margin);
        let lo = g.lo - Vector3::repeat(margin as f64 * h);
        let index = |i: usize, j: usize, k: usize| i + n[0] * (j + n[1] * k);
        // Voxels of the output grid piece `l` covers when moved by `d` (its indicator resampled
        // from the unbroken grid, visiting the output voxels of its moved box).
        let covered = |l: usize, d: &Isometry3<f64>, visit: &mut dyn FnMut(usize)| {
            let inv = d.inverse();
            let (mut blo, mut bhi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for c in 0..8 {
                let ijk = [0, 1, 2].map(|a| {
                    if c >> a & 1 == 0 {
                        bmin[l][a] as f64 - 1.0
                    } else {
                        bmax[l][a] as f64 + 1.0
                    }
                });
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
                            visit(index(i, j, k));
                        }
                    }
                }
            }
        };
        // Fragments placed one by one, the reference first and kept where it is; each other
        // one gets the displacement, of CANDIDATES drawn, that overlaps the fragments placed
        // before it least (displaced fragments in a CT lie apart or impacted, rarely through
        // each other; the shift leans away from the bone's centre). 0: nobody, l + 1: piece l, u8::MAX: claimed twice.
        const CANDIDATES: usize = 48;
        let total: usize = count.iter().sum();
        let bone_centre = Point3::from(
            (0..pieces).fold(Vector3::zeros(), |s, l| {
                s + centres[l].coords * count[l] as f64
            }) / total as f64,
        );
        let outward = |l: usize| {
            let v = centres[l] - bone_centre;
            if v.norm() > 1e-9 {
                v.normalize()
            } else {
                Vector3::zeros()
            }
        };
        let mut out = vec![0u8; n[0] * n[1] * n[2]];
        let mut iso = vec![Isometry3::identity(); pieces];
        let reference = self
            .fragments
            .iter()
            .position(|f| f.id == self.truth.reference);
        let order: Vec<usize> = reference
            .into_iter()
            .chain((0..pieces).filter(|&l| Some(l) != reference))
            .collect();
        for &l in &order {
            let d = if Some(l) == reference {
                Isometry3::identity()
            } else {
                let mut best: Option<(usize, Isometry3<f64>)> = None;
                for _ in 0..CANDIDATES {
                    let axis = Unit::new_normalize(random_unit(&mut rng));
                    let angle = rng.random_range(0.3..=1.0) * disp.max_rotation_deg.to_radians();
                    let rot = UnitQuaternion::from_axis_angle(&axis, angle);
                    // Away from the rest of the bone, give or take a random direction.
                    let dir = random_unit(&mut rng) + outward(l);
                    let dir = if dir.norm() > 1e-6 {
                        dir.normalize()
                    } else {
                        outward(l)
                    };
                    let shift = dir * rng.random_range(0.3..=1.0) * disp.max_shift_mm;
                    let c = centres[l];
                    let d = Isometry3::from_parts(
                        Translation3::from(c.coords + shift - rot * c.coords),
                        rot,
                    );
                    let mut overlap = 0usize;
                    covered(l, &d, &mut |v| overlap += usize::from(out[v] != 0));
                    if best.as_ref().is_none_or(|b| overlap < b.0) {
                        best = Some((overlap, d));
                    }
                    if overlap == 0 {
                        break;
                    }
                }
                best.expect("CANDIDATES > 0").1
            };
            iso[l] = d;
            if present[l] {
                covered(l, &d, &mut |v| {
                    out[v] = if out[v] == 0 { l as u8 + 1 } else { u8::MAX };
                });
            }
        }
        let mut truth = self.truth.clone();
        for (l, f) in self.fragments.iter().enumerate() {
            if let Some(t) = truth.fragments.get_mut(&f.id) {
                t.d = iso[l].to_homogeneous();
            }
        }
        let mut overlap_voxels = 0;
        let mut voxels = BTreeMap::new();
        for o in &mut out {
            if *o == u8::MAX {
                *o = 0;
                overlap_voxels += 1;
            } else if *o > 0 {
                *voxels
                    .entry(self.fragments[*o as usize - 1].id.clone())
                    .or_insert(0usize) += 1;
            }
        }
        let nifti_gz =
            nifti1_u8_gz(&out, n, lo, h).map_err(|e| SynthError::Write(e.to_string()))?;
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
