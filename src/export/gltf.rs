//! Binary glTF 2.0 (`.glb`) of one solution, written directly (serde_json for the JSON
//! chunk): a root node scaling millimetres to metres (glTF's unit), under it one node per
//! fragment with its mesh (positions, normals, indices) and the solution's transform as its
//! `matrix` (glTF is column-major; the result document is row-major), a material of its own
//! distinct colour, and its fracture lines as `LINE_LOOP`/`LINE_STRIP` primitives.

use boneset_engine::{FractureLineInput, Mesh};
use serde_json::{json, Value};

/// One fragment of the scene.
pub struct SceneFragment<'a> {
    /// Fragment id (node and mesh name).
    pub id: &'a str,
    /// Its mesh, in uploaded coordinates.
    pub mesh: &'a Mesh,
    /// Its fracture lines, in uploaded coordinates.
    pub lines: &'a [FractureLineInput],
    /// Row-major rigid transform into the reconstructed frame.
    pub transform: [[f64; 4]; 4],
}

const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;
const MODE_LINE_LOOP: u32 = 2;
const MODE_LINE_STRIP: u32 = 3;
const MODE_TRIANGLES: u32 = 4;

#[derive(Default)]
struct Buffers {
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl Buffers {
    fn view(&mut self, bytes: &[u8], target: u32) -> usize {
        // Every element here is 4 bytes wide, so views stay 4-byte aligned.
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        self.views.push(
            json!({"buffer": 0, "byteOffset": offset, "byteLength": bytes.len(), "target": target}),
        );
        self.views.len() - 1
    }

    fn vec3(&mut self, data: &[[f32; 3]]) -> usize {
        let mut min = [f32::INFINITY; 3];
        let mut max = [f32::NEG_INFINITY; 3];
        let mut bytes = Vec::with_capacity(data.len() * 12);
        for v in data {
            for k in 0..3 {
                min[k] = min[k].min(v[k]);
                max[k] = max[k].max(v[k]);
                bytes.extend_from_slice(&v[k].to_le_bytes());
            }
        }
        let view = self.view(&bytes, ARRAY_BUFFER);
        // f32 -> f64 is exact, so min/max match the stored values bit for bit.
        let f = |a: [f32; 3]| a.map(f64::from).to_vec();
        self.accessors.push(json!({"bufferView": view, "componentType": FLOAT, "count": data.len(), "type": "VEC3", "min": f(min), "max": f(max)}));
        self.accessors.len() - 1
    }

    fn indices(&mut self, idx: &[u32]) -> usize {
        let bytes: Vec<u8> = idx.iter().flat_map(|i| i.to_le_bytes()).collect();
        let view = self.view(&bytes, ELEMENT_ARRAY_BUFFER);
        let (min, max) = (
            idx.iter().min().copied().unwrap_or(0),
            idx.iter().max().copied().unwrap_or(0),
        );
        self.accessors.push(json!({"bufferView": view, "componentType": UNSIGNED_INT, "count": idx.len(), "type": "SCALAR", "min": [min], "max": [max]}));
        self.accessors.len() - 1
    }
}

/// A colour per fragment, well apart in hue (golden angle), as linear RGB.
pub fn fragment_colour(i: usize, saturation: f64, value: f64) -> [f64; 3] {
    let h = (i as f64 * 137.507_764) % 360.0 / 60.0;
    let c = value * saturation;
    let x = c * (1.0 - (h % 2.0 - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = value - c;
    // sRGB -> linear, as glTF colour factors are linear.
    [r + m, g + m, b + m].map(|s: f64| {
        if s <= 0.04045 {
            s / 12.92
        } else {
            ((s + 0.055) / 1.055).powf(2.4)
        }
    })
}

/// The engine's area-weighted vertex normals as glTF wants them (f32, unit; +z where a
/// vertex has none, since glTF requires unit normals).
fn vertex_normals(mesh: &Mesh) -> Vec<[f32; 3]> {
    boneset_engine::geometry::vertex_normals(&mesh.vertices, &mesh.triangles)
        .iter()
        .map(|n| {
            if n.norm_squared() > 0.0 {
                [n.x as f32, n.y as f32, n.z as f32]
            } else {
                [0.0, 0.0, 1.0]
            }
        })
        .collect()
}

fn is_identity(m: &[[f64; 4]; 4]) -> bool {
    (0..4).all(|r| (0..4).all(|c| m[r][c] == if r == c { 1.0 } else { 0.0 }))
}

fn finite_f32(p: &nalgebra::Point3<f64>) -> [f32; 3] {
    [p.x as f32, p.y as f32, p.z as f32]
}

/// The glTF document being built: the binary buffer and the JSON arrays that index into it,
/// grown fragment by fragment so every index is the position an item was pushed at.
struct Scene {
    buf: Buffers,
    nodes: Vec<Value>,
    meshes: Vec<Value>,
    materials: Vec<Value>,
}

impl Scene {
    /// An empty scene under the root node that scales the case's millimetres to metres.
    fn new(case_id: &str, rank: usize, frem: f64) -> Self {
        Scene {
            buf: Buffers::default(),
            nodes: vec![json!({
                "name": "case (mm)",
                "scale": [0.001, 0.001, 0.001],
                "children": [],
                "extras": {"case_id": case_id, "rank": rank, "frem": frem, "units": "mm"},
            })],
            meshes: Vec::new(),
            materials: Vec::new(),
        }
    }

    /// Adds a fragment's mesh and node under the root; a fragment with nothing to draw adds
    /// nothing.
    fn add_fragment(&mut self, i: usize, f: &SceneFragment) {
        let mut primitives = Vec::new();
        if !f.mesh.triangles.is_empty() && !f.mesh.vertices.is_empty() {
            primitives.push(self.surface(i, f));
        }
        self.lines(i, f, &mut primitives);
        if primitives.is_empty() {
            return;
        }
        self.meshes
            .push(json!({"name": f.id, "primitives": primitives}));
        let mut node = json!({"name": f.id, "mesh": self.meshes.len() - 1});
        if !is_identity(&f.transform) {
            let t = &f.transform;
            let col_major: Vec<f64> = (0..4).flat_map(|c| (0..4).map(move |r| t[r][c])).collect();
            node["matrix"] = json!(col_major);
        }
        self.nodes.push(node);
        let child = self.nodes.len() - 1;
        self.nodes[0]["children"]
            .as_array_mut()
            .expect("children is an array")
            .push(json!(child));
    }

    /// The fragment's surface as a triangles primitive, with a material of its own colour.
    fn surface(&mut self, i: usize, f: &SceneFragment) -> Value {
        let positions: Vec<[f32; 3]> = f.mesh.vertices.iter().map(finite_f32).collect();
        let pos = self.buf.vec3(&positions);
        let nrm = self.buf.vec3(&vertex_normals(f.mesh));
        let idx: Vec<u32> = f.mesh.triangles.iter().flatten().copied().collect();
        let ind = self.buf.indices(&idx);
        let c = fragment_colour(i, 0.45, 0.95);
        self.materials.push(json!({
            "name": format!("{} surface", f.id),
            "pbrMetallicRoughness": {"baseColorFactor": [c[0], c[1], c[2], 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.7},
            "doubleSided": true,
        }));
        json!({"attributes": {"POSITION": pos, "NORMAL": nrm}, "indices": ind, "material": self.materials.len() - 1, "mode": MODE_TRIANGLES})
    }

    /// The fragment's fracture lines as line primitives sharing one darker material, which is
    /// only kept when the fragment has a line to draw.
    fn lines(&mut self, i: usize, f: &SceneFragment, primitives: &mut Vec<Value>) {
        let line_material = {
            let c = fragment_colour(i, 0.9, 0.55);
            self.materials.push(json!({
                "name": format!("{} fracture lines", f.id),
                "pbrMetallicRoughness": {"baseColorFactor": [c[0], c[1], c[2], 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0},
            }));
            self.materials.len() - 1
        };
        let mut any_line = false;
        for line in f.lines.iter().filter(|l| l.points.len() >= 2) {
            let pts: Vec<[f32; 3]> = line.points.iter().map(finite_f32).collect();
            let pos = self.buf.vec3(&pts);
            let mode = if line.closed {
                MODE_LINE_LOOP
            } else {
                MODE_LINE_STRIP
            };
            primitives.push(
                json!({"attributes": {"POSITION": pos}, "material": line_material, "mode": mode}),
            );
            any_line = true;
        }
        if !any_line {
            self.materials.pop();
        }
    }

    /// The finished document in its GLB container; an empty scene has no mesh, buffer or
    /// empty `children`, which validators flag.
    fn into_glb(mut self) -> Vec<u8> {
        if self.nodes[0]["children"]
            .as_array()
            .is_some_and(|c| c.is_empty())
        {
            self.nodes[0]
                .as_object_mut()
                .expect("node is an object")
                .remove("children");
        }
        let mut doc = json!({
            "asset": {"version": "2.0", "generator": concat!("boneset ", env!("CARGO_PKG_VERSION"))},
            "scene": 0,
            "scenes": [{"name": "solution", "nodes": [0]}],
            "nodes": self.nodes,
        });
        if !self.meshes.is_empty() {
            doc["meshes"] = json!(self.meshes);
            doc["materials"] = json!(self.materials);
            doc["accessors"] = json!(self.buf.accessors);
            doc["bufferViews"] = json!(self.buf.views);
            doc["buffers"] = json!([{"byteLength": self.buf.bin.len()}]);
        }
        glb(
            &serde_json::to_vec(&doc).expect("JSON serialises"),
            &self.buf.bin,
        )
    }
}

/// The scene of one solution as GLB bytes. Fragments without triangles or lines without
/// two points are left out (the readers refuse them, so this only guards).
pub fn scene_glb(fragments: &[SceneFragment], case_id: &str, rank: usize, frem: f64) -> Vec<u8> {
    let mut scene = Scene::new(case_id, rank, frem);
    for (i, f) in fragments.iter().enumerate() {
        scene.add_fragment(i, f);
    }
    scene.into_glb()
}

/// Assemble the GLB container: 12-byte header, JSON chunk (space-padded), BIN chunk
/// (zero-padded), each chunk 4-byte aligned.
fn glb(json: &[u8], bin: &[u8]) -> Vec<u8> {
    let pad = |n: usize| (4 - n % 4) % 4;
    let json_len = json.len() + pad(json.len());
    let bin_len = bin.len() + pad(bin.len());
    let total = 12 + 8 + json_len + if bin.is_empty() { 0 } else { 8 + bin_len };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json_len as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(json);
    out.resize(out.len() + pad(json.len()), b' ');
    if !bin.is_empty() {
        out.extend_from_slice(&(bin_len as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(bin);
        out.resize(out.len() + pad(bin.len()), 0);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn tetra() -> Mesh {
        Mesh {
            vertices: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(10.0, 0.0, 0.0),
                Point3::new(0.0, 10.0, 0.0),
                Point3::new(0.0, 0.0, 10.0),
            ],
            triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        }
    }

    #[test]
    fn glb_layout_and_column_major_matrix() {
        let mesh = tetra();
        let lines = vec![FractureLineInput {
            points: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(5.0, 0.0, 0.0),
                Point3::new(0.0, 5.0, 0.0),
            ],
            closed: true,
        }];
        let t = [
            [0.0, -1.0, 0.0, 5.0],
            [1.0, 0.0, 0.0, 6.0],
            [0.0, 0.0, 1.0, 7.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let frags = [SceneFragment {
            id: "a",
            mesh: &mesh,
            lines: &lines,
            transform: t,
        }];
        let g = scene_glb(&frags, "c", 1, 0.5);
        assert_eq!(&g[0..4], b"glTF");
        assert_eq!(
            u32::from_le_bytes(g[8..12].try_into().unwrap()) as usize,
            g.len()
        );
        assert_eq!(g.len() % 4, 0);
        let jl = u32::from_le_bytes(g[12..16].try_into().unwrap()) as usize;
        let doc: Value = serde_json::from_slice(&g[20..20 + jl]).unwrap();
        // Column-major: the translation is the last four numbers.
        assert_eq!(
            doc["nodes"][1]["matrix"].as_array().unwrap()[12..15],
            [json!(5.0), json!(6.0), json!(7.0)]
        );
        assert_eq!(
            doc["nodes"][1]["matrix"][1],
            json!(1.0),
            "m[1][0] comes second"
        );
        assert_eq!(
            doc["meshes"][0]["primitives"][1]["mode"],
            json!(MODE_LINE_LOOP)
        );
        assert_eq!(doc["accessors"][0]["max"], json!([10.0, 10.0, 10.0]));
    }

    #[test]
    fn colours_differ() {
        let c: Vec<_> = (0..6).map(|i| fragment_colour(i, 0.45, 0.95)).collect();
        for i in 0..6 {
            for j in 0..i {
                let d: f64 = (0..3).map(|k| (c[i][k] - c[j][k]).abs()).sum();
                assert!(d > 0.05, "{i} {j}");
            }
        }
    }
}
