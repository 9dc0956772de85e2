//! The two example cases in `shared/examples` (beside the repository), read in place.

use boneset_engine::Role;
use boneset_io::{load_case_dir, Limits};
use std::path::{Path, PathBuf};

fn examples() -> Option<PathBuf> {
    boneset_testkit::shared_path("examples")
}

/// The triangle count a mesh file declares: binary STL header, PLY `element face`, or
/// the `f` lines of an OBJ (each must be a triangle for the count to be a triangle count).
fn declared_triangles(path: &Path) -> usize {
    let bytes = std::fs::read(path).unwrap();
    match path.extension().unwrap().to_str().unwrap() {
        "stl" => {
            let n = u32::from_le_bytes(bytes[80..84].try_into().unwrap()) as usize;
            assert_eq!(84 + 50 * n, bytes.len(), "{}: a binary STL", path.display());
            n
        }
        "ply" => {
            let head = String::from_utf8_lossy(&bytes[..bytes.len().min(4096)]);
            let line = head
                .lines()
                .find(|l| l.starts_with("element face "))
                .unwrap();
            line["element face ".len()..].trim().parse().unwrap()
        }
        "obj" => {
            let text = String::from_utf8(bytes).unwrap();
            let faces: Vec<&str> = text.lines().filter(|l| l.starts_with("f ")).collect();
            assert!(
                faces.iter().all(|f| f.split_whitespace().count() == 4),
                "{}: triangles only",
                path.display()
            );
            faces.len()
        }
        other => panic!("unexpected mesh extension {other}"),
    }
}

fn check(case_dir: &Path, expected: &[(&str, Role, &str)]) {
    let loaded = load_case_dir(case_dir, &Limits::default())
        .unwrap_or_else(|e| panic!("{}: {e}", case_dir.display()));
    let case = &loaded.case;
    assert_eq!(case.fragments.len(), expected.len());
    assert_eq!(loaded.parameters, serde_json::json!({}));
    assert!(!case.id.is_empty());
    let mut formats = std::collections::BTreeSet::new();
    for (f, (id, role, mesh)) in case.fragments.iter().zip(expected) {
        assert_eq!(f.id, *id);
        assert_eq!(f.role, Some(*role), "{id}");
        let spec = loaded
            .manifest
            .fragments
            .iter()
            .find(|s| s.id == *id)
            .unwrap();
        assert_eq!(spec.mesh.as_deref(), Some(*mesh));
        formats.insert(mesh.rsplit('.').next().unwrap().to_string());
        let declared = declared_triangles(&case_dir.join(mesh));
        assert_eq!(
            f.mesh.triangles.len(),
            declared,
            "{id}: triangles as declared by {mesh}"
        );
        assert!(f.mesh.vertices.len() >= 3 && f.mesh.vertices.len() <= 3 * declared);
        assert!(
            f.mesh
                .vertices
                .iter()
                .all(|p| p.iter().all(|c| c.is_finite())),
            "{id}"
        );
        assert!(f.mesh.area() > 100.0, "{id}: area {} mm²", f.mesh.area());
        assert!(!f.fracture_lines.is_empty());
        for l in &f.fracture_lines {
            assert!(l.points.len() >= 10);
            assert!(
                l.points.iter().all(|p| p.iter().all(|c| c.is_finite())),
                "{id}"
            );
        }
    }
    assert_eq!(
        formats.len(),
        3,
        "the examples mix STL, PLY and OBJ: {formats:?}"
    );
    println!(
        "{}: {} fragments, case id {}",
        case_dir.display(),
        case.fragments.len(),
        case.id
    );
}

#[test]
fn k3_shell() {
    let Some(dir) = examples() else { return };
    check(
        &dir.join("k3-shell/case"),
        &[
            ("gt", Role::Other, "gt.stl"),
            ("shaft", Role::Shaft, "shaft.ply"),
            ("head", Role::Head, "head.obj"),
        ],
    );
}

#[test]
fn k4_open() {
    let Some(dir) = examples() else { return };
    check(
        &dir.join("k4-open/case"),
        &[
            ("gt", Role::Other, "gt.ply"),
            ("head", Role::Head, "head.obj"),
            ("shaft", Role::Shaft, "shaft.ply"),
            ("lt", Role::Other, "lt.stl"),
        ],
    );
}

/// The example meshes also survive every writer (what the synthetic generator relies on).
#[test]
fn example_meshes_round_trip_through_every_writer() {
    let Some(dir) = examples() else { return };
    let loaded = load_case_dir(&dir.join("k4-open/case"), &Limits::default()).unwrap();
    let mesh = &loaded.case.fragments[1].mesh;
    for f in [
        boneset_io::MeshFormat::StlBinary,
        boneset_io::MeshFormat::StlAscii,
        boneset_io::MeshFormat::PlyAscii,
        boneset_io::MeshFormat::PlyBinaryLittleEndian,
        boneset_io::MeshFormat::Obj,
    ] {
        let bytes = boneset_io::encode_mesh(mesh, f).unwrap();
        let back =
            boneset_io::read_mesh(&format!("x.{}", f.extension()), &bytes, &Limits::default())
                .unwrap();
        assert_eq!(back.triangles.len(), mesh.triangles.len(), "{f:?}");
        assert!(
            (back.area() - mesh.area()).abs() < 1e-3 * mesh.area(),
            "{f:?}"
        );
    }
}
