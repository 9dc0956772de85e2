//! Shared pieces of the fuzz targets: small limits (so a run explores rather than allocates)
//! and the invariants every accepted mesh and case must hold.

use boneset_engine::{Case, Mesh};
use boneset_io::Limits;

/// Limits well below the service's defaults: large enough for the seeds, small enough that
/// libFuzzer's 2 GB RSS limit is never the thing that stops a run.
pub fn limits() -> Limits {
    Limits {
        max_fragments: 8,
        max_triangles_per_mesh: 20_000,
        max_total_triangles: 50_000,
        max_points_per_line: 2_000,
        max_total_points: 10_000,
        max_mesh_bytes: 1 << 20,
        max_manifest_bytes: 1 << 20,
        max_volume_voxels: 1 << 18,
    }
}

/// What the engine relies on from a mesh the readers accepted.
pub fn check_mesh(m: &Mesh, l: &Limits) {
    assert!(!m.triangles.is_empty(), "accepted an empty mesh");
    assert!(
        m.triangles.len() <= l.max_triangles_per_mesh,
        "triangle limit"
    );
    let n = m.vertices.len();
    for t in &m.triangles {
        assert!(t.iter().all(|&i| (i as usize) < n), "index out of range");
    }
    for v in &m.vertices {
        assert!(v.iter().all(|c| c.is_finite()), "non-finite vertex");
    }
    assert!(m.area().is_finite(), "non-finite area");
}

/// What the engine relies on from a case `build_case` accepted.
pub fn check_case(c: &Case, l: &Limits) {
    assert!(!c.fragments.is_empty() && c.fragments.len() <= l.max_fragments);
    for f in &c.fragments {
        check_mesh(&f.mesh, l);
        assert!(
            !f.fracture_lines.is_empty() || c.fragments.iter().all(|f| f.fracture_lines.is_empty()),
            "fragment without lines in a case of annotated meshes"
        );
        for line in &f.fracture_lines {
            assert!(
                line.points.len() <= l.max_points_per_line,
                "line point limit"
            );
            for p in &line.points {
                assert!(p.iter().all(|c| c.is_finite()), "non-finite line point");
            }
        }
    }
}

/// Mesh bytes by part name, as the upload handler collects them.
pub type Parts = std::collections::BTreeMap<String, Vec<u8>>;

/// Split fuzz input like a multipart body: the manifest, then parts `\n--part NAME\n BYTES`.
/// Names are checked as the upload handler checks them; a name it would refuse ends the input.
pub fn split_parts(data: &[u8]) -> Option<(Vec<u8>, Parts)> {
    const SEP: &[u8] = b"\n--part ";
    let mut chunks = Vec::new();
    let mut rest = data;
    while let Some(i) = rest.windows(SEP.len()).position(|w| w == SEP) {
        chunks.push(&rest[..i]);
        rest = &rest[i + SEP.len()..];
    }
    chunks.push(rest);
    let manifest = chunks[0].to_vec();
    let mut files = std::collections::BTreeMap::new();
    for c in &chunks[1..] {
        let nl = c.iter().position(|&b| b == b'\n').unwrap_or(c.len());
        let name = std::str::from_utf8(&c[..nl]).ok()?;
        boneset_io::check_part_name(name).ok()?;
        let body = c.get(nl + 1..).unwrap_or_default().to_vec();
        if files.insert(name.to_string(), body).is_some() {
            return None; // the handler answers duplicate_part
        }
    }
    Some((manifest, files))
}
