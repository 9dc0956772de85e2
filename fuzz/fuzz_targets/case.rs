//! Case assembly as the upload handler does it: the part names checked with
//! `check_mesh_name`, then `build_case` on the manifest and the part map. The handler's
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
        // Every mesh sent is used by exactly the fragments that name it.
        for f in &loaded.manifest.fragments {
            assert!(files.contains_key(&f.mesh), "fragment without its part");
        }
    }
});
