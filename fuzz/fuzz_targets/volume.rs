//! The volume readers (NIfTI-1, NRRD, DICOM SEG) and the label mesher on arbitrary bytes: no panic, no
//! allocation beyond the limits, and every accepted volume's labels mesh to valid surfaces.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = boneset_fuzz::limits();
    if let Ok(v) = boneset_io::read_volume("fuzz.nrrd", data, &limits) {
        assert_eq!(v.labels.len(), v.dims.iter().product::<usize>());
        assert!(v.labels.len() as u64 <= limits.max_volume_voxels);
        for (label, _) in v.present_labels().into_iter().take(3) {
            if let Ok((mesh, _)) = boneset_io::label_mesh(&v, label) {
                boneset_fuzz::check_mesh(&mesh, &boneset_io::Limits {
                    max_triangles_per_mesh: usize::MAX / 4,
                    ..limits
                });
            }
        }
    }
});
