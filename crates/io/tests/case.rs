//! Case assembly from uploads and directories, writers and round trips.

mod common;

use boneset_engine::{Mesh, Role};
use boneset_io::{
    build_case, content_case_id, encode_mesh, load_case_dir, read_mesh, write_case_dir,
    write_manifest, CaseError, LimitName, Limits, Manifest, MeshFormat,
};
use common::{cube, fragment, soup};
use std::collections::BTreeMap;

const A: [f64; 3] = [0.0, 0.0, 0.0];
const B: [f64; 3] = [100.0, -50.0, 30.0];
const C: [f64; 3] = [-40.0, 80.0, 5.0];

/// A three-fragment case in three formats.
fn upload() -> (Manifest, BTreeMap<String, Vec<u8>>) {
    let mut m = common::manifest(vec![
        fragment("shaft", "shaft.stl", A),
        fragment("head", "head.ply", B),
        fragment("gt", "gt.obj", C),
    ]);
    m.fragments[0].role = Some(Role::Shaft);
    let mut meshes = BTreeMap::new();
    meshes.insert(
        "shaft.stl".into(),
        encode_mesh(&cube(A, 20.0), MeshFormat::StlBinary).unwrap(),
    );
    meshes.insert(
        "head.ply".into(),
        encode_mesh(&cube(B, 20.0), MeshFormat::PlyBinaryLittleEndian).unwrap(),
    );
    meshes.insert(
        "gt.obj".into(),
        encode_mesh(&cube(C, 20.0), MeshFormat::Obj).unwrap(),
    );
    (m, meshes)
}

fn build(
    m: &Manifest,
    meshes: &BTreeMap<String, Vec<u8>>,
) -> Result<boneset_io::LoadedCase, CaseError> {
    build_case(&write_manifest(m).unwrap(), meshes, &Limits::default())
}

#[test]
fn builds_a_mixed_format_case() {
    let (m, meshes) = upload();
    let loaded = build(&m, &meshes).unwrap();
    let case = &loaded.case;
    assert_eq!(case.fragments.len(), 3);
    let ids: Vec<&str> = case.fragments.iter().map(|f| f.id.as_str()).collect();
    assert_eq!(ids, ["shaft", "head", "gt"]);
    assert_eq!(case.fragments[0].role, Some(Role::Shaft));
    assert_eq!(case.fragments[1].role, None);
    for f in &case.fragments {
        assert_eq!(f.mesh.triangles.len(), 12);
        assert_eq!(
            f.mesh.vertices.len(),
            8,
            "{}: STL vertices are merged",
            f.id
        );
        assert!((f.mesh.area() - 2400.0).abs() < 1e-6);
        assert_eq!(f.fracture_lines.len(), 1);
        assert_eq!(f.fracture_lines[0].points.len(), 24);
        assert!(f.fracture_lines[0].closed);
    }
    assert_eq!(loaded.parameters, serde_json::json!({}));
    assert_eq!(loaded.manifest, m);
    // The id is a content hash: 16 hex digits, stable, and sensitive to the meshes.
    assert_eq!(case.id.len(), 16);
    assert!(case.id.chars().all(|c| c.is_ascii_hexdigit()));
    assert_eq!(build(&m, &meshes).unwrap().case.id, case.id);
    let bytes = write_manifest(&m).unwrap();
    let order: Vec<(&str, &[u8])> = m
        .fragments
        .iter()
        .map(|f| {
            let name = f.mesh.as_deref().unwrap();
            (name, meshes[name].as_slice())
        })
        .collect();
    assert_eq!(content_case_id(&bytes, order), case.id);
    let mut other = meshes.clone();
    other.insert(
        "gt.obj".into(),
        encode_mesh(&cube(C, 20.0), MeshFormat::StlAscii).unwrap(),
    );
    assert_ne!(build(&m, &other).unwrap().case.id, case.id);
}

#[test]
fn manifest_case_id_and_parameters_are_used() {
    let (mut m, meshes) = upload();
    m.case_id = Some("patient-less-id_1".into());
    let mut p = serde_json::Map::new();
    p.insert("b_max".into(), 5.into());
    m.parameters = Some(p);
    let loaded = build(&m, &meshes).unwrap();
    assert_eq!(loaded.case.id, "patient-less-id_1");
    assert_eq!(loaded.parameters, serde_json::json!({"b_max": 5}));
    let params = boneset_engine::Params::default()
        .with_overrides(&loaded.parameters)
        .unwrap();
    assert_eq!(params.b_max, 5);
}

#[test]
fn missing_and_extra_parts() {
    let (m, mut meshes) = upload();
    let head = meshes.remove("head.ply").unwrap();
    meshes.insert("Head.ply".into(), head);
    let e = build(&m, &meshes).unwrap_err();
    assert_eq!(e.kind(), "missing_mesh");
    assert_eq!(e.fragment(), Some("head"));
    assert_eq!(e.part(), Some("head.ply"));
    assert!(
        e.to_string().contains("Head.ply"),
        "the hint lists the unused upload: {e}"
    );

    let (m, mut meshes) = upload();
    meshes.insert("notes.stl".into(), b"x".to_vec());
    let e = build(&m, &meshes).unwrap_err();
    assert_eq!(e.kind(), "extra_part");
    assert_eq!(e.part(), Some("notes.stl"));
    assert!(e.to_string().contains("notes.stl"), "{e}");
}

#[test]
fn mesh_errors_name_fragment_part_and_place() {
    let (m, mut meshes) = upload();
    let mut bytes = meshes["head.ply"].clone();
    bytes.truncate(bytes.len() - 3);
    meshes.insert("head.ply".into(), bytes);
    let e = build(&m, &meshes).unwrap_err();
    assert_eq!(e.kind(), "bad_mesh");
    assert_eq!(e.fragment(), Some("head"));
    assert_eq!(e.part(), Some("head.ply"));
    let me = e.mesh_error().unwrap();
    assert_eq!(me.kind.code(), "truncated");
    let msg = e.to_string();
    assert!(
        msg.contains("fragment `head`") && msg.contains("head.ply") && msg.contains("byte"),
        "{msg}"
    );

    let (m, meshes) = upload();
    let small = Limits {
        max_triangles_per_mesh: 11,
        ..Limits::default()
    };
    let e = build_case(&write_manifest(&m).unwrap(), &meshes, &small).unwrap_err();
    assert_eq!(e.kind(), "limit_exceeded");
    assert_eq!(e.limit(), Some((LimitName::MaxTrianglesPerMesh, 11)));
    assert_eq!(e.fragment(), Some("shaft"));
    assert_eq!(e.part(), Some("shaft.stl"));
    assert!(e.to_string().contains("max_triangles_per_mesh = 11"), "{e}");

    let total = Limits {
        max_total_triangles: 30,
        ..Limits::default()
    };
    let e = build_case(&write_manifest(&m).unwrap(), &meshes, &total).unwrap_err();
    assert_eq!(e.limit(), Some((LimitName::MaxTotalTriangles, 30)));
    assert_eq!(e.fragment(), Some("gt"));

    let bytes = Limits {
        max_mesh_bytes: 300,
        ..Limits::default()
    };
    let e = build_case(&write_manifest(&m).unwrap(), &meshes, &bytes).unwrap_err();
    assert_eq!(e.limit(), Some((LimitName::MaxMeshBytes, 300)));
    assert_eq!(e.fragment(), Some("shaft"));
}

#[test]
fn fracture_line_far_from_its_mesh() {
    let (mut m, meshes) = upload();
    // A line in the coordinates of another fragment.
    m.fragments[2].fracture_lines[0].points = common::ring(B, 20.0, 24);
    let e = build(&m, &meshes).unwrap_err();
    assert_eq!(e.kind(), "line_off_mesh");
    assert_eq!(e.fragment(), Some("gt"));
    assert_eq!(e.part(), Some("gt.obj"));
    assert_eq!(e.path(), Some("fragments[2].fracture_lines[0].points[0]"));
    assert!(
        e.to_string().contains("fragment `gt`") && e.to_string().contains("mm"),
        "{e}"
    );
    // Within tolerance of the box is fine.
    let (mut m, meshes) = upload();
    m.fragments[0].fracture_lines[0].points[3] = [29.0, 10.0, 10.0];
    build(&m, &meshes).unwrap();
    m.fragments[0].fracture_lines[0].points[3] = [31.0, 10.0, 10.0];
    assert_eq!(build(&m, &meshes).unwrap_err().kind(), "line_off_mesh");
}

#[test]
fn case_directory_round_trip() {
    let dir = common::temp_dir("case-dir");
    let (m, meshes) = upload();
    write_case_dir(&dir, &m, &meshes).unwrap();
    let loaded = load_case_dir(&dir, &Limits::default()).unwrap();
    assert_eq!(
        loaded.case,
        build(&m, &meshes).unwrap().case,
        "directory and upload agree, id included"
    );
    // Other files in a directory are ignored.
    std::fs::write(dir.join("README.txt"), "notes").unwrap();
    load_case_dir(&dir, &Limits::default()).unwrap();

    std::fs::remove_file(dir.join("gt.obj")).unwrap();
    let e = load_case_dir(&dir, &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "missing_mesh");
    assert_eq!(e.fragment(), Some("gt"));
    assert!(
        e.to_string()
            .contains(&dir.join("gt.obj").display().to_string()),
        "names the path: {e}"
    );

    let small = Limits {
        max_manifest_bytes: 50,
        ..Limits::default()
    };
    assert_eq!(
        load_case_dir(&dir, &small).unwrap_err().limit(),
        Some((LimitName::MaxManifestBytes, 50))
    );

    std::fs::remove_file(dir.join("case.json")).unwrap();
    let e = load_case_dir(&dir, &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "missing_manifest");
    assert!(e.to_string().contains("case.json"), "{e}");

    let e = load_case_dir(&dir.join("nope"), &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "missing_manifest");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn write_case_dir_refuses_what_could_not_be_read_back() {
    let dir = common::temp_dir("case-dir-refuse");
    let (mut m, meshes) = upload();
    m.fragments[1].mesh = Some("../escape.ply".into());
    let e = write_case_dir(&dir, &m, &meshes).unwrap_err();
    assert_eq!(e.kind(), "bad_mesh_name");
    assert!(!dir.parent().unwrap().join("escape.ply").exists());
    let (m, mut meshes) = upload();
    meshes.remove("gt.obj");
    assert_eq!(
        write_case_dir(&dir, &m, &meshes).unwrap_err().kind(),
        "missing_mesh"
    );
    assert!(!dir.join("case.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An irregular mesh with coordinates that are not exact in f32.
fn odd_mesh() -> Mesh {
    let mut m = cube([0.1, -3.3, 1e-3], 17.123_456_789);
    m.vertices
        .push(nalgebra::Point3::new(-1.0 / 3.0, 2.0 / 7.0, 1e5 + 0.1));
    m.triangles.push([0, 8, 1]);
    m
}

#[test]
fn every_writer_round_trips() {
    let mesh = odd_mesh();
    for (format, exact) in [
        (MeshFormat::StlBinary, false),
        (MeshFormat::StlAscii, true),
        (MeshFormat::PlyAscii, true),
        (MeshFormat::PlyBinaryLittleEndian, false),
        (MeshFormat::PlyBinaryBigEndian, false),
        (MeshFormat::Obj, true),
    ] {
        let bytes = encode_mesh(&mesh, format).unwrap();
        let name = format!("m.{}", format.extension());
        assert_eq!(boneset_io::detect_format(&name, &bytes).unwrap(), format);
        let back = read_mesh(&name, &bytes, &Limits::default()).unwrap();
        assert_eq!(back.triangles.len(), mesh.triangles.len(), "{format:?}");
        assert_eq!(back.vertices.len(), mesh.vertices.len(), "{format:?}");
        for (a, b) in soup(&mesh).iter().zip(soup(&back).iter()) {
            for (p, q) in a.iter().zip(b) {
                for (x, y) in p.iter().zip(q) {
                    if exact {
                        assert_eq!(x, y, "{format:?}");
                    } else {
                        assert_eq!(*y, f64::from(*x as f32), "{format:?}: f32 precision");
                    }
                }
            }
        }
        if !matches!(format, MeshFormat::StlBinary | MeshFormat::StlAscii) {
            assert_eq!(
                back.triangles, mesh.triangles,
                "{format:?}: indexed formats keep indices"
            );
        }
    }
}

#[test]
fn writers_reject_bad_indices() {
    let mut mesh = cube(A, 1.0);
    mesh.triangles.push([0, 1, 99]);
    for f in [MeshFormat::StlBinary, MeshFormat::PlyAscii, MeshFormat::Obj] {
        let e = encode_mesh(&mesh, f).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::InvalidInput);
    }
}

#[test]
fn case_error_accessors_are_consistent() {
    // Every kind is snake_case and non-empty; messages are non-empty.
    let (m, mut meshes) = upload();
    meshes.insert("x.stl".into(), vec![]);
    let e = build(&m, &meshes).unwrap_err();
    assert!(!e.kind().is_empty() && e.kind().chars().all(|c| c.is_ascii_lowercase() || c == '_'));
    assert!(!e.is_server_fault());
}

#[test]
fn result_document_round_trip() {
    use boneset_engine::{Reconstruction, Stats, RESULT_FORMAT};
    use boneset_io::{read_result, write_result, ResultError};
    let r = Reconstruction {
        format: RESULT_FORMAT.into(),
        case_id: "c1".into(),
        reference_fragment: "shaft".into(),
        excluded_fragments: vec![],
        warnings: vec![],
        solutions: vec![],
        stats: Stats::default(),
        mesh_kinds: Default::default(),
        bone_loss: Default::default(),
        found_lines: Vec::new(),
        frame: None,
    };
    let bytes = write_result(&r);
    assert_eq!(read_result(&bytes).unwrap(), r);
    let mut other = r.clone();
    other.format = "boneset-result/9".into();
    assert!(matches!(
        read_result(&write_result(&other)),
        Err(ResultError::WrongFormat(_))
    ));
    assert!(matches!(read_result(b"{}"), Err(ResultError::Invalid(_))));
}
