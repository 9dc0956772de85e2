//! Regressions of the fuzz targets in `fuzz/`: every seed they start from is accepted (a
//! seed the readers refuse would leave the fuzzer exploring error paths only), and the
//! inputs that lie about their size are refused with a code, quickly and without
//! allocating what they promise. Inputs that crash a fuzz target go here, bytes inline,
//! with the fix.

use boneset_io::{build_case, label_mesh, parse_manifest, read_mesh, read_volume, Limits};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

fn seeds(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/seeds")
        .join(target);
    let mut out: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| {
            let p = e.unwrap().path();
            (
                p.file_name().unwrap().to_string_lossy().to_string(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    out.sort();
    assert!(!out.is_empty(), "no seeds for {target}");
    out
}

/// The case target's split (fuzz/src/lib.rs): the manifest, then `\n--part NAME\n BYTES`.
fn split(data: &[u8]) -> (Vec<u8>, BTreeMap<String, Vec<u8>>) {
    let sep = b"\n--part ";
    let mut chunks = Vec::new();
    let mut rest = data;
    while let Some(i) = rest.windows(sep.len()).position(|w| w == sep) {
        chunks.push(&rest[..i]);
        rest = &rest[i + sep.len()..];
    }
    chunks.push(rest);
    let files = chunks[1..]
        .iter()
        .map(|c| {
            let nl = c.iter().position(|&b| b == b'\n').unwrap();
            (
                String::from_utf8(c[..nl].to_vec()).unwrap(),
                c[nl + 1..].to_vec(),
            )
        })
        .collect();
    (chunks[0].to_vec(), files)
}

#[test]
fn every_fuzz_seed_is_accepted() {
    let l = Limits::default();
    for target in ["stl", "ply", "obj"] {
        for (name, bytes) in seeds(target) {
            let m = read_mesh(&name, &bytes, &l).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(m.triangles.len(), 12, "{name}");
        }
    }
    for (name, bytes) in seeds("manifest") {
        parse_manifest(&bytes, &l).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    for (name, bytes) in seeds("volume") {
        let v = read_volume(&name, &bytes, &l).unwrap_or_else(|e| panic!("{name}: {e}"));
        let labels: Vec<u16> = v.present_labels().iter().map(|p| p.0).collect();
        assert_eq!(labels, [1, 2], "{name}");
        for label in labels {
            label_mesh(&v, label).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
    for (name, bytes) in seeds("case") {
        let (manifest, files) = split(&bytes);
        let c = build_case(&manifest, &files, &l).unwrap_or_else(|e| panic!("{name}: {e}"));
        // A volume seed holds two labelled fragments in its one part.
        let want = if c.volume.is_some() { 2 } else { files.len() };
        assert_eq!(c.case.fragments.len(), want, "{name}");
    }
}

/// Headers that promise far more than the bytes hold: refused at once with a code, not read
/// into a huge allocation.
#[test]
fn lying_headers_are_refused_quickly() {
    let l = Limits::default();
    let tri = {
        let mut t = vec![0u8; 12];
        for v in [[0f32, 0., 0.], [1., 0., 0.], [0., 1., 0.]] {
            for c in v {
                t.extend_from_slice(&c.to_le_bytes());
            }
        }
        t.extend_from_slice(&[0, 0]);
        t
    };
    let stl = |count: u32| {
        let mut b = vec![0u8; 80];
        b.extend_from_slice(&count.to_le_bytes());
        b.extend_from_slice(&tri);
        b
    };
    let cases: Vec<(&str, &str, Vec<u8>)> = vec![
        ("billion-triangle STL header", "a.stl", stl(1_000_000_000)),
        ("u32::MAX-triangle STL header", "a.stl", stl(u32::MAX)),
        ("STL header, no triangles", "a.stl", stl(5)[..84].to_vec()),
        (
            "PLY of 4e9 vertices",
            "a.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n".to_vec(),
        ),
        (
            "PLY face count past u64",
            "a.ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 99999999999999999999999\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n".to_vec(),
        ),
        (
            "PLY face of 4e9 indices",
            "a.ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n4294967295 0 1 2\n".to_vec(),
        ),
        (
            "binary PLY face of 4e9 indices",
            "a.ply",
            {
                let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n".to_vec();
                for v in [[0f32, 0., 0.], [1., 0., 0.], [0., 1., 0.]] {
                    for c in v {
                        b.extend_from_slice(&c.to_le_bytes());
                    }
                }
                b.extend_from_slice(&u32::MAX.to_le_bytes());
                b.extend_from_slice(&[0; 12]);
                b
            },
        ),
        (
            "OBJ index past u64",
            "a.obj",
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n".to_vec(),
        ),
        (
            "OBJ index i64::MIN",
            "a.obj",
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -9223372036854775808\n".to_vec(),
        ),
        (
            "OBJ face of a million vertices",
            "a.obj",
            {
                let mut b = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf".to_vec();
                for _ in 0..1_000_000 {
                    b.extend_from_slice(b" 1");
                }
                b.push(b'\n');
                b
            },
        ),
    ];
    for (what, name, bytes) in cases {
        let t = Instant::now();
        let e = match read_mesh(name, &bytes, &l) {
            Ok(m) => panic!("{what}: accepted with {} triangles", m.triangles.len()),
            Err(e) => e,
        };
        assert!(
            t.elapsed() < Duration::from_secs(2),
            "{what}: {:?}",
            t.elapsed()
        );
        assert!(
            !e.kind.code().is_empty() && e.to_string().contains(name),
            "{what}: {e}"
        );
        println!("{what}: {} ({e})", e.kind.code());
    }
}

/// A DICOM SEG whose element headers lie (found by the volume target: a sequence item's OB
/// value declaring 4 GB made dicom-parser reserve it) and one nested past any SEG's depth:
/// refused as malformed by the header walk before dicom-object parses, quickly.
#[test]
fn lying_dicom_headers_are_refused_before_parsing() {
    let l = Limits::default();
    let (_, seg) = seeds("volume")
        .into_iter()
        .find(|(n, _)| n.ends_with(".dcm"))
        .expect("the SEG seed");
    assert!(read_volume("seg.dcm", &seg, &l).is_ok());
    let mut lied = 0;
    for vr in [&b"OB\0\0"[..], b"OW\0\0", b"SQ\0\0", b"UN\0\0", b"UT\0\0"] {
        let at: Vec<usize> = seg
            .windows(4)
            .enumerate()
            .filter(|(_, w)| *w == vr)
            .map(|(i, _)| i)
            .collect();
        for i in at {
            // An unknown VR has the 4-byte length form, as dicom-parser reads it (UN): the
            // fuzzer's second find was an OB turned into two other letters.
            for (len, unknown) in [
                (0xFFFF_FFF0u32, false),
                (0x7FFF_FFFF, false),
                (seg.len() as u32, false),
                (0xFFFE_0002, true),
            ] {
                let mut bad = seg.clone();
                bad[i + 4..i + 8].copy_from_slice(&len.to_le_bytes());
                if unknown {
                    bad[i..i + 2].copy_from_slice(b"ZQ");
                }
                // What this guards is the allocation: a lying length once made the parser
                // reserve gigabytes. Refused or read, it must come back.
                let r = read_volume("seg.dcm", &bad, &l);
                if let Err(e) = r {
                    assert!(
                        matches!(e.kind.code(), "malformed" | "truncated" | "unsupported"),
                        "{e}"
                    );
                    // The walk's words: it, not the parser, saw the lie.
                    if e.detail.contains("left in its container") {
                        lied += 1;
                    }
                }
            }
        }
    }
    assert!(lied > 10, "only {lied} lying lengths were tried");

    // 200 nested sequences of undefined length in an explicit VR little endian file.
    let mut deep = b"DICM".to_vec();
    let ts = b"1.2.840.10008.1.2.1\0";
    deep.extend_from_slice(&[0x02, 0x00, 0x10, 0x00, b'U', b'I']);
    deep.extend_from_slice(&(ts.len() as u16).to_le_bytes());
    deep.extend_from_slice(ts);
    for _ in 0..200 {
        // (0062,0002) SQ, undefined length, then an item of undefined length.
        deep.extend_from_slice(&[
            0x62, 0x00, 0x02, 0x00, b'S', b'Q', 0, 0, 0xFF, 0xFF, 0xFF, 0xFF,
        ]);
        deep.extend_from_slice(&[0xFE, 0xFF, 0x00, 0xE0, 0xFF, 0xFF, 0xFF, 0xFF]);
    }
    let e = read_volume("deep.dcm", &deep, &l).unwrap_err();
    assert_eq!(e.kind.code(), "malformed", "{e}");
    assert!(e.detail.contains("nest deeper"), "{e}");
}
