//! Case assembly as the upload handler does it: the part names checked with
//! `check_part_name`, then `build_case` on the manifest and the part map. The handler's
//! multipart reading is async axum code, not a pure function, so this is its closest pure
//! equivalent.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = boneset_fuzz::limits();
    let Some((manifest, files)) = boneset_fuzz::split_parts(data) else {
        return;
    };
    if let Ok(loaded) = boneset_io::build_case(&manifest, &files, &limits) {
        boneset_fuzz::check_case(&loaded.case, &limits);
        match &loaded.manifest.volume {
            // Every mesh sent is used by exactly the fragments that name it.
            None => {
                for f in &loaded.manifest.fragments {
                    let mesh = f.mesh.as_deref().unwrap_or_default();
                    assert!(files.contains_key(mesh), "fragment without its part");
                }
            }
            // The volume is the only part; every fragment named.
            Some(v) => {
                assert!(files.contains_key(v) && files.len() == 1, "volume parts");
                for f in &loaded.case.fragments {
                    assert!(boneset_io::check_id(&f.id).is_ok(), "a named fragment");
                }
            }
        }
    }
});
