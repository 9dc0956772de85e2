//! The mesh readers on arbitrary bytes named `fuzz.stl` (the extension only decides
//! ambiguous content; the seeds steer this target towards stl input).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = boneset_fuzz::limits();
    if let Ok(mesh) = boneset_io::read_mesh("fuzz.stl", data, &limits) {
        boneset_fuzz::check_mesh(&mesh, &limits);
    }
});
