//! Bounds on what a case may contain, enforced before anything large is allocated.

use serde::{Deserialize, Serialize};

/// Fewest points a fracture line may have.
pub const MIN_LINE_POINTS: usize = 10;

/// Largest accepted coordinate magnitude, mm (1 km): anything beyond is not a bone in mm,
/// and such values would overflow the engine's areas and distances.
pub const MAX_COORDINATE_MM: f64 = 1e6;

/// Upper bounds on a case, checked by the mesh readers and the manifest parser.
///
/// The HTTP service configures them (and turns a violation into a `413`/`422`); the command
/// line uses [`Limits::default`]. Every violation is a [`crate::CaseError::LimitExceeded`]
/// (or [`crate::MeshErrorKind::LimitExceeded`]) naming the field below and its value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Fragments per case.
    pub max_fragments: usize,
    /// Triangles per mesh (after fan-triangulating polygons). A mesh may also hold at most
    /// three times as many vertices: more could not all be used by its triangles.
    pub max_triangles_per_mesh: usize,
    /// Triangles over all meshes of a case.
    pub max_total_triangles: usize,
    /// Points per fracture line.
    pub max_points_per_line: usize,
    /// Fracture line points over the whole case.
    pub max_total_points: usize,
    /// Size of one mesh or volume file, bytes.
    pub max_mesh_bytes: u64,
    /// Size of `case.json`, bytes.
    pub max_manifest_bytes: u64,
    /// Voxels of a labelled volume (checked on its header, before the voxels are decoded).
    pub max_volume_voxels: u64,
}

/// The default [`Limits::max_volume_voxels`]: a CT of 512 x 512 x 1000 voxels.
pub const DEFAULT_MAX_VOLUME_VOXELS: u64 = 512 * 512 * 1000;

impl Default for Limits {
    /// Generous for real CT segmentations (a fragment is typically 10^4-10^5 triangles and a
    /// fracture line a few hundred points) while keeping one case well under a few GB of RAM.
    fn default() -> Self {
        Limits {
            max_fragments: 32,
            max_triangles_per_mesh: 2_000_000,
            max_total_triangles: 8_000_000,
            max_points_per_line: 100_000,
            max_total_points: 1_000_000,
            max_mesh_bytes: 256 * 1024 * 1024,
            max_manifest_bytes: 64 * 1024 * 1024,
            max_volume_voxels: DEFAULT_MAX_VOLUME_VOXELS,
        }
    }
}

/// The name of one [`Limits`] field, as used in errors and configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LimitName {
    /// [`Limits::max_fragments`].
    MaxFragments,
    /// [`Limits::max_triangles_per_mesh`].
    MaxTrianglesPerMesh,
    /// [`Limits::max_total_triangles`].
    MaxTotalTriangles,
    /// [`Limits::max_points_per_line`].
    MaxPointsPerLine,
    /// [`Limits::max_total_points`].
    MaxTotalPoints,
    /// [`Limits::max_mesh_bytes`].
    MaxMeshBytes,
    /// [`Limits::max_manifest_bytes`].
    MaxManifestBytes,
    /// [`Limits::max_volume_voxels`].
    MaxVolumeVoxels,
}

impl LimitName {
    /// The field name, e.g. `max_fragments`.
    pub fn as_str(self) -> &'static str {
        match self {
            LimitName::MaxFragments => "max_fragments",
            LimitName::MaxTrianglesPerMesh => "max_triangles_per_mesh",
            LimitName::MaxTotalTriangles => "max_total_triangles",
            LimitName::MaxPointsPerLine => "max_points_per_line",
            LimitName::MaxTotalPoints => "max_total_points",
            LimitName::MaxMeshBytes => "max_mesh_bytes",
            LimitName::MaxManifestBytes => "max_manifest_bytes",
            LimitName::MaxVolumeVoxels => "max_volume_voxels",
        }
    }
}

impl std::fmt::Display for LimitName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Limits that cannot admit any valid case (a zero bound, or one too large for the engine's
/// 32-bit vertex indices).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("limit `{limit}` is {value}, which {why}; configure a value in {range}")]
pub struct BadLimits {
    /// The field of [`Limits`] at fault.
    pub limit: &'static str,
    /// Its configured value.
    pub value: u64,
    /// What is wrong with it.
    pub why: &'static str,
    /// The range of accepted values.
    pub range: String,
}

impl Limits {
    /// Check that these limits can admit a valid case; the service should call this at
    /// start-up. The readers call it too, so degenerate limits are an error, never a panic.
    pub fn validate(&self) -> Result<(), BadLimits> {
        // Vertex indices are u32 and a mesh may hold 3 vertices per triangle.
        let max_tri = u64::from(u32::MAX / 3);
        let checks: [(&'static str, u64, u64, u64); 8] = [
            ("max_fragments", self.max_fragments as u64, 1, u64::MAX),
            (
                "max_triangles_per_mesh",
                self.max_triangles_per_mesh as u64,
                1,
                max_tri,
            ),
            (
                "max_total_triangles",
                self.max_total_triangles as u64,
                1,
                u64::MAX,
            ),
            (
                "max_points_per_line",
                self.max_points_per_line as u64,
                MIN_LINE_POINTS as u64,
                u64::MAX,
            ),
            (
                "max_total_points",
                self.max_total_points as u64,
                MIN_LINE_POINTS as u64,
                u64::MAX,
            ),
            ("max_mesh_bytes", self.max_mesh_bytes, 1, u64::MAX),
            ("max_manifest_bytes", self.max_manifest_bytes, 1, u64::MAX),
            // Labels are decoded into memory: 2 bytes per voxel, indexed by usize.
            ("max_volume_voxels", self.max_volume_voxels, 1, 1 << 36),
        ];
        for (limit, value, lo, hi) in checks {
            if value < lo || value > hi {
                let range = if hi == u64::MAX {
                    format!("{lo}..")
                } else {
                    format!("{lo}..={hi}")
                };
                let why = if value < lo {
                    "admits no valid case"
                } else if limit == "max_volume_voxels" {
                    "is more voxels than one server can hold in memory"
                } else {
                    "exceeds what 32-bit vertex indices can address"
                };
                return Err(BadLimits {
                    limit,
                    value,
                    why,
                    range,
                });
            }
        }
        Ok(())
    }

    /// The largest vertex count a mesh may declare (see `max_triangles_per_mesh`).
    pub(crate) fn max_vertices_per_mesh(&self) -> usize {
        self.max_triangles_per_mesh.saturating_mul(3)
    }
}

/// The detail of a limit error: what was found, the limit and its value, and what to do.
pub(crate) fn limit_detail(
    found: impl std::fmt::Display,
    limit: LimitName,
    max: u64,
    advice: &str,
) -> String {
    format!("{found} exceed the limit {limit} = {max}; {advice}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_zero_is_not() {
        Limits::default().validate().unwrap();
        let e = Limits {
            max_fragments: 0,
            ..Limits::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.limit, "max_fragments");
        assert!(e.to_string().contains("max_fragments"), "{e}");
        let e = Limits {
            max_triangles_per_mesh: usize::MAX,
            ..Limits::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.limit, "max_triangles_per_mesh");
        let e = Limits {
            max_points_per_line: 9,
            ..Limits::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.limit, "max_points_per_line");
    }

    #[test]
    fn limits_deserialise_with_defaults() {
        let l: Limits = serde_json::from_str(r#"{"max_fragments": 4}"#).unwrap();
        assert_eq!(l.max_fragments, 4);
        assert_eq!(l.max_points_per_line, 100_000);
        assert!(serde_json::from_str::<Limits>(r#"{"max_fragment": 4}"#).is_err());
    }
}
