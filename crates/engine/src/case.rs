//! The validated input of a reconstruction: fragments with their meshes and fracture lines.
//!
//! All validation (file formats, NaN, ids, point counts) happens in `boneset-io`; the engine
//! trusts these types but still never panics on degenerate geometry.

use nalgebra::Point3;

/// A triangle surface mesh in millimetres, in the fragment's own (uploaded) coordinates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions.
    pub vertices: Vec<Point3<f64>>,
    /// Triangles as indices into `vertices`, counter-clockwise seen from outside when the
    /// mesh is consistently oriented (the engine does not rely on it).
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Total triangle area in mm².
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.vertices[i as usize]);
                (b - a).cross(&(c - a)).norm() * 0.5
            })
            .sum()
    }
}

/// What a fragment is, anatomically. Absent roles are inferred by the engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// The humeral shaft: the reference fragment when present.
    Shaft,
    /// The humeral head (articular surface); used by the incomplete-reconstruction warning.
    Head,
    /// The greater tuberosity: matched like any other fragment; the clinical measures use it
    /// for the head's height above the tuberosity.
    GreaterTuberosity,
    /// The lesser tuberosity: matched like any other fragment.
    LesserTuberosity,
    /// Any other fragment (tuberosities not named as such, intermediate fragments).
    Other,
}

/// One annotated fracture line: an ordered point sequence along the fracture surface.
#[derive(Debug, Clone, PartialEq)]
pub struct FractureLineInput {
    /// Points in the fragment's mesh coordinates, arbitrary and irregular spacing.
    pub points: Vec<Point3<f64>>,
    /// Whether the last point connects back to the first (a loop).
    pub closed: bool,
}

/// One bone fragment as uploaded.
#[derive(Debug, Clone, PartialEq)]
pub struct Fragment {
    /// Unique id within the case (`[A-Za-z0-9_.-]{1,64}`).
    pub id: String,
    /// Anatomical role, if the client gave one.
    pub role: Option<Role>,
    /// The fragment's cortical surface: a closed shell or an open outer-surface patch.
    pub mesh: Mesh,
    /// One or more fracture lines annotated on the fragment.
    pub fracture_lines: Vec<FractureLineInput>,
}

/// A fractured bone: what the engine reconstructs.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    /// The case id, echoed in the result document.
    pub id: String,
    /// The fragments, in upload order.
    pub fragments: Vec<Fragment>,
}
