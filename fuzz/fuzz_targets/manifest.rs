//! `case.json` parsing on arbitrary bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = boneset_fuzz::limits();
    if let Ok(m) = boneset_io::parse_manifest(data, &limits) {
        assert!(!m.fragments.is_empty() && m.fragments.len() <= limits.max_fragments);
        for f in &m.fragments {
            assert!(
                boneset_io::check_mesh_name(&f.mesh).is_ok(),
                "accepted mesh name"
            );
            assert!(boneset_io::check_id(&f.id).is_ok(), "accepted id");
        }
    }
});
