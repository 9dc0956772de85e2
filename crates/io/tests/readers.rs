//! Mesh readers on small hand-made files of every variant, and every reader error.

mod common;

use boneset_engine::Mesh;
use boneset_io::{
    detect_format, read_mesh, read_mesh_file, Limits, MeshError, MeshErrorKind, MeshFormat, Place,
};
use common::stl_bytes;

fn read(name: &str, bytes: &[u8]) -> Result<Mesh, MeshError> {
    read_mesh(name, bytes, &Limits::default())
}

fn err(name: &str, bytes: &[u8]) -> MeshError {
    match read(name, bytes) {
        Ok(m) => panic!(
            "{name}: expected an error, got {} triangles",
            m.triangles.len()
        ),
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains(name), "message must name the file: {msg}");
            e
        }
    }
}

const SQUARE: [[[f32; 3]; 3]; 2] = [
    [[0., 0., 0.], [10., 0., 0.], [10., 10., 0.]],
    [[0., 0., 0.], [10., 10., 0.], [0., 10., 0.]],
];

// ---------- binary STL ----------

#[test]
fn binary_stl_merges_vertices() {
    let m = read("a.stl", &stl_bytes(b"boneset", &SQUARE)).unwrap();
    assert_eq!(m.triangles.len(), 2);
    assert_eq!(m.vertices.len(), 4, "shared corners are merged");
    assert_eq!(m.triangles[0][0], m.triangles[1][0]);
    assert!((m.area() - 100.0).abs() < 1e-9);
}

#[test]
fn binary_stl_merges_negative_zero() {
    let mut t = SQUARE;
    t[1][0] = [-0.0, -0.0, 0.0];
    let m = read("a.stl", &stl_bytes(b"", &t)).unwrap();
    assert_eq!(m.vertices.len(), 4);
}

#[test]
fn weld_exact_merges_like_the_reader_and_drops_collapsed_triangles() {
    // The soup the generator hands over: one vertex per corner, -0 on one side of the
    // shared edge, plus a triangle that collapses once its corners are merged.
    let p = |x: f64, y: f64| nalgebra::Point3::new(x, y, 0.0);
    let soup = Mesh {
        vertices: vec![
            p(0.0, 0.0),
            p(10.0, 0.0),
            p(10.0, 10.0),
            p(-0.0, -0.0),
            p(10.0, 10.0),
            p(0.0, 10.0),
            p(0.0, 10.0),
            p(-0.0, 10.0),
            p(10.0, 0.0),
        ],
        triangles: vec![[0, 1, 2], [3, 4, 5], [6, 7, 8]],
    };
    let m = boneset_io::weld_exact(&soup);
    assert_eq!(m.vertices.len(), 4, "+0 and -0 are one position");
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    let mut t = SQUARE;
    t[1][0] = [-0.0, -0.0, 0.0];
    let read = read("a.stl", &stl_bytes(b"", &t)).unwrap();
    assert_eq!(read.vertices.len(), m.vertices.len());
    assert_eq!(read.triangles, m.triangles);
}

#[test]
fn binary_stl_with_solid_header_is_binary() {
    let b = stl_bytes(b"solid exported by a CAD tool", &SQUARE);
    assert_eq!(detect_format("a.stl", &b).unwrap(), MeshFormat::StlBinary);
    assert_eq!(read("a.stl", &b).unwrap().triangles.len(), 2);
    // Also when the extension says nothing.
    assert_eq!(detect_format("a.bin", &b).unwrap(), MeshFormat::StlBinary);
}

#[test]
fn binary_stl_huge_count_is_an_error_not_an_allocation() {
    let mut b = stl_bytes(b"", &SQUARE);
    b[80..84].copy_from_slice(&1_000_000_000u32.to_le_bytes());
    let e = err("huge.stl", &b);
    assert_eq!(e.kind, MeshErrorKind::Truncated);
    assert_eq!(e.place, Place::Byte(80));
    assert!(e.detail.contains("1000000000 triangles"), "{e}");
}

#[test]
fn binary_stl_truncated_and_trailing() {
    let b = stl_bytes(b"", &SQUARE);
    let e = err("t.stl", &b[..b.len() - 7]);
    assert_eq!(e.kind, MeshErrorKind::Truncated);
    let e = err("t.stl", &b[..40]);
    assert_eq!(e.kind, MeshErrorKind::Truncated);
    assert!(e.to_string().contains("84-byte header"), "{e}");
    let mut long = b.clone();
    long.extend_from_slice(b"junk");
    let e = err("t.stl", &long);
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert_eq!(e.place, Place::Byte(80));
}

#[test]
fn binary_stl_solid_header_with_wrong_size_reports_size() {
    let b = stl_bytes(b"solid x\0\0", &SQUARE);
    let e = err("s.stl", &b[..b.len() - 1]);
    assert_eq!(e.kind, MeshErrorKind::Truncated, "{e}");
}

#[test]
fn binary_stl_nan_and_inf_name_the_byte() {
    let mut t = SQUARE;
    t[1][2][1] = f32::NAN;
    let e = err("nan.stl", &stl_bytes(b"", &t));
    assert_eq!(e.kind, MeshErrorKind::NonFinite);
    // triangle 1, vertex 3 (k = 2), y: 84 + 50 + 12 + 24 + 4
    assert_eq!(e.place, Place::Byte(84 + 50 + 12 + 24 + 4));
    assert!(e.to_string().contains("byte 174"), "{e}");
    t[1][2][1] = f32::INFINITY;
    assert_eq!(
        err("inf.stl", &stl_bytes(b"", &t)).kind,
        MeshErrorKind::NonFinite
    );
    t[1][2][1] = 3e7;
    assert_eq!(
        err("far.stl", &stl_bytes(b"", &t)).kind,
        MeshErrorKind::OutOfRange
    );
}

#[test]
fn binary_stl_empty_and_zero_area() {
    let e = err("e.stl", &stl_bytes(b"", &[]));
    assert_eq!(e.kind, MeshErrorKind::Empty);
    let flat = [[[1., 1., 1.], [1., 1., 1.], [1., 1., 1.]]; 3];
    let e = err("z.stl", &stl_bytes(b"", &flat));
    assert_eq!(e.kind, MeshErrorKind::ZeroArea);
    assert_eq!(e.kind.code(), "zero_area");
    let collinear = [[[0., 0., 0.], [1., 0., 0.], [2., 0., 0.]]];
    assert_eq!(
        err("c.stl", &stl_bytes(b"", &collinear)).kind,
        MeshErrorKind::ZeroArea
    );
}

#[test]
fn binary_stl_triangle_limit() {
    let limits = Limits {
        max_triangles_per_mesh: 1,
        ..Limits::default()
    };
    let e = read_mesh("l.stl", &stl_bytes(b"", &SQUARE), &limits).unwrap_err();
    assert_eq!(
        e.kind,
        MeshErrorKind::LimitExceeded {
            limit: boneset_io::LimitName::MaxTrianglesPerMesh,
            max: 1
        }
    );
    assert!(e.to_string().contains("max_triangles_per_mesh = 1"), "{e}");
}

#[test]
fn mesh_byte_limit_and_bad_limits() {
    let b = stl_bytes(b"", &SQUARE);
    let limits = Limits {
        max_mesh_bytes: 100,
        ..Limits::default()
    };
    let e = read_mesh("big.stl", &b, &limits).unwrap_err();
    assert_eq!(e.kind.code(), "limit_exceeded");
    assert!(e.to_string().contains("max_mesh_bytes = 100"), "{e}");
    let bad = Limits {
        max_triangles_per_mesh: 0,
        ..Limits::default()
    };
    let e = read_mesh("x.stl", &b, &bad).unwrap_err();
    assert_eq!(e.kind, MeshErrorKind::BadLimits);
    assert!(e.to_string().contains("max_triangles_per_mesh"), "{e}");
}

// ---------- ASCII STL ----------

const ASCII_STL: &str = "solid square
  facet normal 0 0 1
    outer loop
      vertex 0 0 0
      vertex 10 0 0
      vertex 10 10 0
    endloop
  endfacet
  facet normal 0 0 1
    outer loop
      vertex 0 0 0
      vertex 10 10 0
      vertex 0 10 0
    endloop
  endfacet
endsolid square
";

#[test]
fn ascii_stl_reads_and_merges() {
    assert_eq!(
        detect_format("a.stl", ASCII_STL.as_bytes()).unwrap(),
        MeshFormat::StlAscii
    );
    let m = read("a.stl", ASCII_STL.as_bytes()).unwrap();
    assert_eq!(m.triangles.len(), 2);
    assert_eq!(m.vertices.len(), 4);
    // CRLF, upper case keywords, a BOM, two solids.
    let crlf = format!(
        "\u{feff}{}{}",
        ASCII_STL.replace('\n', "\r\n").to_uppercase(),
        ASCII_STL
    );
    let m = read("a.STL", crlf.as_bytes()).unwrap();
    assert_eq!(m.triangles.len(), 4);
    assert_eq!(m.vertices.len(), 4);
}

#[test]
fn ascii_stl_polygon_facets_are_fanned() {
    let quad =
        "solid q\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 1 1 0\n\
                vertex 0 1 0\nendloop\nendfacet\nendsolid q\n";
    let m = read("q.stl", quad.as_bytes()).unwrap();
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

#[test]
fn ascii_stl_errors_name_the_line() {
    let e = err(
        "t.stl",
        ASCII_STL.replace("endsolid square\n", "").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Truncated);
    let cut: String = ASCII_STL
        .lines()
        .take(5)
        .map(|l| format!("{l}\n"))
        .collect();
    let e = err("t.stl", cut.as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Truncated);
    assert_eq!(e.place, Place::Line(5));

    let e = err(
        "n.stl",
        ASCII_STL
            .replace("vertex 10 0 0", "vertex 10 nan 0")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::NonFinite);
    assert_eq!(e.place, Place::Line(5));
    assert!(e.to_string().contains("line 5"), "{e}");

    let e = err(
        "n.stl",
        ASCII_STL
            .replace("vertex 10 0 0", "vertex 10 inf 0")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::NonFinite);

    let e = err(
        "b.stl",
        ASCII_STL
            .replace("vertex 10 0 0", "vertex 10 zero 0")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert!(e.detail.contains("`zero`"), "{e}");

    let e = err(
        "b.stl",
        ASCII_STL.replace("vertex 10 0 0", "vertex 10 0").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Malformed);

    let e = err("k.stl", ASCII_STL.replace("endloop", "endlop").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert_eq!(e.place, Place::Line(7));

    let mut garbage = ASCII_STL.as_bytes().to_vec();
    garbage.splice(30..30, [0xff, 0xfe, 0x00, 0x81]);
    let e = err("g.stl", &garbage);
    assert_eq!(
        e.kind,
        MeshErrorKind::Truncated,
        "a NUL in a `solid` file means a broken binary STL: {e}"
    );
    let mut garbage = ASCII_STL.as_bytes().to_vec();
    garbage.splice(30..30, [0xff, 0xfe, 0x81]);
    let e = err("g.stl", &garbage);
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert_eq!(e.place, Place::Line(2));

    let two = ASCII_STL.replace(
        "      vertex 10 10 0\n    endloop\n  endfacet\n  facet",
        "    endloop\n  endfacet\n  facet",
    );
    let e = err("two.stl", two.as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert!(e.detail.contains("2 vertices"), "{e}");

    let e = err("e.stl", b"solid empty\nendsolid empty\n");
    assert_eq!(e.kind, MeshErrorKind::Empty);
}

// ---------- PLY ----------

const PLY_ASCII: &str = "ply
format ascii 1.0
comment made by hand
obj_info nothing
element vertex 5
property float x
property float nx
property double y
property uchar red
property list uchar float weights
property float z
element edge 1
property int vertex1
property int vertex2
element face 2
property uchar flags
property list uchar int vertex_indices
property list uchar float texcoord
end_header
0 9 0 255 2 0.5 0.5 0
10 9 0 255 0 0
10 9 10 255 1 1 0
0 9 10 255 3 1 2 3 0
5 9 5 0 0 20
0 1
7 4 0 1 2 3 6 0 0 1 0 1 1
1 3 4 0 1 0
";

#[test]
fn ascii_ply_skips_other_properties_and_elements() {
    assert_eq!(
        detect_format("m.ply", PLY_ASCII.as_bytes()).unwrap(),
        MeshFormat::PlyAscii
    );
    let m = read("m.ply", PLY_ASCII.as_bytes()).unwrap();
    assert_eq!(m.vertices.len(), 5);
    assert_eq!(m.vertices[2].coords.as_slice(), &[10.0, 10.0, 0.0]);
    assert_eq!(m.vertices[4].coords.as_slice(), &[5.0, 5.0, 20.0]);
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [4, 0, 1]]);
    // `vertex_index` is the other common name; CRLF line ends.
    let alt = PLY_ASCII
        .replace("vertex_indices", "vertex_index")
        .replace('\n', "\r\n");
    assert_eq!(read("m.ply", alt.as_bytes()).unwrap().triangles.len(), 3);
}

#[test]
fn ascii_ply_errors() {
    let e = err(
        "i.ply",
        PLY_ASCII.replace("1 3 4 0 1 0", "1 3 4 0 5 0").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::IndexOutOfRange);
    assert_eq!(e.place, Place::Line(27));
    assert!(e.to_string().contains("line 27"), "{e}");
    let e = err(
        "i.ply",
        PLY_ASCII.replace("1 3 4 0 1 0", "1 3 4 -1 1 0").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::IndexOutOfRange);

    let e = err(
        "n.ply",
        PLY_ASCII
            .replace("5 9 5 0 0 20", "5 9 NaN 0 0 20")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::NonFinite);
    assert_eq!(e.place, Place::Line(24));

    let e = err(
        "t.ply",
        PLY_ASCII.replace("1 3 4 0 1 0\n", "1 3 4 0").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Truncated, "{e}");

    let e = err("x.ply", format!("{PLY_ASCII}1 3 0 1 2 0\n").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert!(e.detail.contains("element counts"), "{e}");

    let e = err("w.ply", PLY_ASCII.replace("0 1\n", "0 x\n").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert!(e.detail.contains("`x` is not an integer"), "{e}");

    let e = err(
        "f.ply",
        PLY_ASCII.replace("1 3 4 0 1 0", "1 2 4 0 0").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert!(e.detail.contains("at least 3"), "{e}");
}

#[test]
fn ply_header_errors() {
    let e = err("h.ply", PLY_ASCII.replace("end_header\n", "").as_bytes());
    assert!(
        matches!(e.kind, MeshErrorKind::Malformed | MeshErrorKind::Truncated),
        "{e}"
    );
    let e = err("h.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n");
    assert_eq!(e.kind, MeshErrorKind::Truncated);
    let e = err(
        "h.ply",
        PLY_ASCII
            .replace("property double y", "property real y")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Unsupported);
    assert_eq!(e.place, Place::Line(8));
    let e = err(
        "h.ply",
        PLY_ASCII
            .replace("format ascii 1.0", "format ascii 2.0")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Unsupported);
    let e = err(
        "h.ply",
        PLY_ASCII.replace("format ascii", "format utf8").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Unsupported);
    let e = err(
        "h.ply",
        PLY_ASCII
            .replace("property float z", "property float w")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Unsupported);
    assert!(e.detail.contains("`z`"), "{e}");
    let e = err(
        "h.ply",
        PLY_ASCII.replace("vertex_indices", "corners").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Unsupported);
    let e = err(
        "h.ply",
        PLY_ASCII
            .replace(
                "list uchar int vertex_indices",
                "list uchar float vertex_indices",
            )
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Unsupported);
    let e = err(
        "h.ply",
        PLY_ASCII
            .replace("property uchar red", "colour red")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert_eq!(e.place, Place::Line(9));
    let e = err(
        "h.ply",
        PLY_ASCII
            .replace("element vertex 5", "element vertex five")
            .as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    let e = err("p.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n");
    assert_eq!(e.kind, MeshErrorKind::Empty);
    assert!(e.detail.contains("point cloud"), "{e}");
    let e = err("m.ply", b"PLY\nformat ascii 1.0\n");
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert_eq!(e.place, Place::Byte(0));
}

#[test]
fn ply_counts_are_checked_before_allocating() {
    let huge = PLY_ASCII.replace("element vertex 5", "element vertex 5000000");
    let e = err("c.ply", huge.as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Truncated, "{e}");
    let huger = PLY_ASCII.replace("element vertex 5", "element vertex 18446744073709551615");
    let e = err("c.ply", huger.as_bytes());
    assert_eq!(e.kind.code(), "limit_exceeded", "{e}");
    let faces = PLY_ASCII.replace("element face 2", "element face 3000000");
    let e = err("c.ply", faces.as_bytes());
    assert_eq!(e.kind.code(), "limit_exceeded", "{e}");
    assert!(e.to_string().contains("max_triangles_per_mesh"), "{e}");
    // An element without properties and an absurd count costs nothing.
    let empty_el = PLY_ASCII.replace(
        "element edge 1",
        "element nothing 18446744073709551615\nelement edge 1",
    );
    assert_eq!(
        read("c.ply", empty_el.as_bytes()).unwrap().triangles.len(),
        3
    );
    // Fan triangulation counts against the limit too.
    let limits = Limits {
        max_triangles_per_mesh: 2,
        ..Limits::default()
    };
    let e = read_mesh("c.ply", PLY_ASCII.as_bytes(), &limits).unwrap_err();
    assert_eq!(e.kind.code(), "limit_exceeded", "{e}");
}

/// A binary PLY of the same content as `PLY_ASCII` (minus the edge element's ints), either
/// byte order.
fn ply_binary(big: bool) -> Vec<u8> {
    let fmt = if big {
        "binary_big_endian"
    } else {
        "binary_little_endian"
    };
    let header = format!(
        "ply\nformat {fmt} 1.0\nelement vertex 4\nproperty double x\nproperty short s\n\
         property float y\nproperty list ushort uint extra\nproperty float z\nproperty char c\n\
         element skip 2\nproperty list uchar double d\nelement face 2\nproperty list uchar uint vertex_indices\n\
         property ushort tag\nend_header\n"
    );
    let mut b = header.into_bytes();
    macro_rules! put {
        ($v:expr) => {
            if big {
                b.extend_from_slice(&$v.to_be_bytes())
            } else {
                b.extend_from_slice(&$v.to_le_bytes())
            }
        };
    }
    let verts: [[f64; 3]; 4] = [[0., 0., 0.], [10., 0., 0.], [10., 10., 0.], [0., 10., 5.]];
    for (k, v) in verts.iter().enumerate() {
        put!(v[0]);
        put!(-7i16);
        put!(v[1] as f32);
        put!(k as u16);
        for j in 0..k {
            put!(j as u32);
        }
        put!(v[2] as f32);
        put!(-1i8);
    }
    for n in [2u8, 0] {
        b.push(n);
        for _ in 0..n {
            put!(1.5f64);
        }
    }
    b.push(3);
    for i in [0u32, 1, 2] {
        put!(i);
    }
    put!(9u16);
    b.push(4);
    for i in [0u32, 1, 2, 3] {
        put!(i);
    }
    put!(9u16);
    b
}

#[test]
fn binary_ply_both_byte_orders() {
    for (big, f) in [
        (false, MeshFormat::PlyBinaryLittleEndian),
        (true, MeshFormat::PlyBinaryBigEndian),
    ] {
        let b = ply_binary(big);
        assert_eq!(detect_format("b.ply", &b).unwrap(), f);
        let m = read("b.ply", &b).unwrap();
        assert_eq!(m.vertices.len(), 4);
        assert_eq!(m.vertices[3].coords.as_slice(), &[0.0, 10.0, 5.0]);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 1, 2], [0, 2, 3]]);
    }
}

#[test]
fn binary_ply_errors_name_the_byte() {
    let b = ply_binary(false);
    let body = b.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    // Truncation anywhere in the body.
    for cut in [body + 3, b.len() - 1] {
        let e = err("t.ply", &b[..cut]);
        assert_eq!(e.kind, MeshErrorKind::Truncated, "cut at {cut}: {e}");
        assert!(matches!(e.place, Place::Byte(_)), "{e}");
    }
    // NaN in vertex 1's x (first double after vertex 0's 8+2+4+2+4+1 = 21 bytes).
    let mut nan = b.clone();
    nan[body + 21..body + 29].copy_from_slice(&f64::NAN.to_le_bytes());
    let e = err("n.ply", &nan);
    assert_eq!(e.kind, MeshErrorKind::NonFinite);
    assert_eq!(e.place, Place::Byte((body + 21) as u64));
    // Index out of range in the last face's last index.
    let mut oob = b.clone();
    let at = b.len() - 2 - 4;
    oob[at..at + 4].copy_from_slice(&4u32.to_le_bytes());
    let e = err("o.ply", &oob);
    assert_eq!(e.kind, MeshErrorKind::IndexOutOfRange);
    assert_eq!(e.place, Place::Byte(at as u64));
    assert!(e.to_string().contains(&format!("byte {at}")), "{e}");
    // Trailing bytes.
    let mut long = b.clone();
    long.extend_from_slice(&[0, 0, 0]);
    let e = err("l.ply", &long);
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    // A list length that runs past the end of the file.
    let mut len = b.clone();
    let skip_at = body + 4 * 21 + (0..4).sum::<usize>() * 4;
    len[skip_at] = 200;
    let e = err("s.ply", &len);
    assert!(
        matches!(
            e.kind,
            MeshErrorKind::Truncated | MeshErrorKind::IndexOutOfRange | MeshErrorKind::Malformed
        ),
        "{e}"
    );
}

// ---------- OBJ ----------

const OBJ: &str = "# comment
mtllib m.mtl
o thing
g group
s off
usemtl bone
v 0 0 0
v 10 0 0 1.0
v 10 10 0 0.5 0.5 0.5
v 0 10 0
vt 0 0
vt 1 0
vn 0 0 1
f 1 2 3
f 1/1 3/2 4/1
f -4/1/1 -2/2/1 -1//1 # trailing comment
f 1//1 2//1 3//1 4//1
l 1 2
";

#[test]
fn obj_reads_all_face_forms() {
    assert_eq!(
        detect_format("m.obj", OBJ.as_bytes()).unwrap(),
        MeshFormat::Obj
    );
    assert_eq!(
        detect_format("m.txt", OBJ.as_bytes()).unwrap(),
        MeshFormat::Obj
    );
    let m = read("m.obj", OBJ.as_bytes()).unwrap();
    assert_eq!(m.vertices.len(), 4);
    assert_eq!(
        m.triangles,
        vec![[0, 1, 2], [0, 2, 3], [0, 2, 3], [0, 1, 2], [0, 2, 3]]
    );
    assert_eq!(
        read("m.obj", OBJ.replace('\n', "\r\n").as_bytes())
            .unwrap()
            .triangles
            .len(),
        5
    );
}

#[test]
fn obj_errors_name_the_line() {
    let e = err("z.obj", OBJ.replace("f 1 2 3", "f 0 2 3").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::IndexOutOfRange);
    assert_eq!(e.place, Place::Line(14));
    assert!(e.to_string().contains("line 14"), "{e}");
    let e = err("o.obj", OBJ.replace("f 1 2 3", "f 1 2 5").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::IndexOutOfRange);
    let e = err("o.obj", OBJ.replace("f 1 2 3", "f 1 2 -5").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::IndexOutOfRange);
    let e = err(
        "n.obj",
        OBJ.replace("v 10 0 0 1.0", "v 10 NaN 0").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::NonFinite);
    assert_eq!(e.place, Place::Line(8));
    let e = err(
        "n.obj",
        OBJ.replace("v 10 0 0 1.0", "v 10 -inf 0").as_bytes(),
    );
    assert_eq!(e.kind, MeshErrorKind::NonFinite);
    let e = err("s.obj", OBJ.replace("v 10 0 0 1.0", "v 10 0").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    let e = err("s.obj", OBJ.replace("v 10 0 0 1.0", "v 10 O 0").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    let e = err("f.obj", OBJ.replace("f 1 2 3", "f 1 2").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    let e = err("f.obj", OBJ.replace("f 1 2 3", "f 1 x 3").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    let e = err("f.obj", OBJ.replace("f 1 2 3", "f 1 2/1/1/1 3").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    let e = err("g.obj", OBJ.replace("s off", "%%% junk").as_bytes());
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert_eq!(e.place, Place::Line(5));
    let mut bin = OBJ.as_bytes().to_vec();
    bin.splice(40..40, [0xc3, 0x28]);
    let e = err("b.obj", &bin);
    assert_eq!(e.kind, MeshErrorKind::Malformed);
    assert!(e.detail.contains("binary data"), "{e}");
    let e = err("e.obj", b"# nothing\nv 1 2 3\n");
    assert_eq!(e.kind, MeshErrorKind::Empty);
    let limits = Limits {
        max_triangles_per_mesh: 1,
        ..Limits::default()
    };
    let e = read_mesh("l.obj", OBJ.as_bytes(), &limits).unwrap_err();
    assert_eq!(e.kind.code(), "limit_exceeded");
}

// ---------- detection, files ----------

#[test]
fn unknown_format_and_empty_file() {
    let e = err("x.bin", b"\x00\x01\x02 definitely not a mesh");
    assert_eq!(e.kind, MeshErrorKind::UnknownFormat);
    assert_eq!(e.kind.code(), "unknown_format");
    assert!(e.detail.contains("\\x00\\x01"), "{e}");
    let e = err("x.dat", b"");
    assert_eq!(e.kind, MeshErrorKind::UnknownFormat);
    assert!(e.detail.contains("empty"), "{e}");
    // An empty .stl is a (truncated) binary STL.
    assert_eq!(err("x.stl", b"").kind, MeshErrorKind::Truncated);
    // An empty .obj has no triangles.
    assert_eq!(err("x.obj", b"").kind, MeshErrorKind::Empty);
}

#[test]
fn content_beats_a_wrong_extension() {
    let m = read("really-a-ply.stl", PLY_ASCII.as_bytes()).unwrap();
    assert_eq!(m.triangles.len(), 3);
    let m = read("really-an-stl.obj", &stl_bytes(b"", &SQUARE)).unwrap();
    assert_eq!(m.triangles.len(), 2);
}

#[test]
fn read_mesh_file_names_the_path() {
    let dir = common::temp_dir("read-mesh-file");
    let p = dir.join("square.stl");
    std::fs::write(&p, stl_bytes(b"", &SQUARE)).unwrap();
    assert_eq!(
        read_mesh_file(&p, &Limits::default())
            .unwrap()
            .triangles
            .len(),
        2
    );
    let missing = dir.join("missing.stl");
    let e = read_mesh_file(&missing, &Limits::default()).unwrap_err();
    assert_eq!(e.kind, MeshErrorKind::Io);
    assert!(e.to_string().contains("missing.stl"), "{e}");
    let small = Limits {
        max_mesh_bytes: 10,
        ..Limits::default()
    };
    let e = read_mesh_file(&p, &small).unwrap_err();
    assert_eq!(e.kind.code(), "limit_exceeded");
    std::fs::remove_dir_all(dir).unwrap();
}

/// Every prefix and many corruptions of every format: errors, never panics.
#[test]
fn never_panics_on_damaged_input() {
    let samples: Vec<(&str, Vec<u8>)> = vec![
        ("a.stl", stl_bytes(b"", &SQUARE)),
        ("a.stl", ASCII_STL.as_bytes().to_vec()),
        ("a.ply", PLY_ASCII.as_bytes().to_vec()),
        ("a.ply", ply_binary(false)),
        ("a.ply", ply_binary(true)),
        ("a.obj", OBJ.as_bytes().to_vec()),
    ];
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut rnd = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    for (name, bytes) in &samples {
        for cut in 0..bytes.len() {
            let _ = read(name, &bytes[..cut]);
            let _ = read("noext", &bytes[..cut]);
        }
        for _ in 0..2000 {
            let mut b = bytes.clone();
            for _ in 0..1 + rnd() % 4 {
                let i = (rnd() % b.len() as u64) as usize;
                b[i] = rnd() as u8;
            }
            let _ = read(name, &b);
        }
    }
}
