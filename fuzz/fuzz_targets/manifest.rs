//! `case.json` parsing on arbitrary bytes: a case of meshes names a valid mesh per fragment;
//! a volume case names a valid volume and labels, and ids only where given.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = boneset_fuzz::limits();
    if let Ok(m) = boneset_io::parse_manifest(data, &limits) {
        assert!(m.fragments.len() <= limits.max_fragments);
        match &m.volume {
            None => {
                assert!(!m.fragments.is_empty(), "a case of meshes without fragments");
                for f in &m.fragments {
                    let mesh = f.mesh.as_deref().expect("a mesh fragment names its mesh");
                    assert!(boneset_io::check_mesh_name(mesh).is_ok(), "accepted mesh name");
                    assert!(f.label.is_none(), "a label in a case of meshes");
                    assert!(boneset_io::check_id(&f.id).is_ok(), "accepted id");
                }
            }
            Some(v) => {
                assert!(boneset_io::check_volume_name(v).is_ok(), "accepted volume name");
                for f in &m.fragments {
                    assert!(f.mesh.is_none(), "a mesh in a volume case");
                    assert!(f.label.is_some_and(|l| l >= 1), "a volume fragment's label");
                    // Unnamed fragments are named at assembly.
                    assert!(f.id.is_empty() || boneset_io::check_id(&f.id).is_ok());
                }
            }
        }
    }
});
