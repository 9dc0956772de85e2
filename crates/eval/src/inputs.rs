//! What an evaluation run was made from: the commit the binary was built from and every source
//! mesh by its SHA-256, so that a table says which inputs it belongs to.
//!
//! A conditions table once "differed on another machine": the run there broke only
//! the procedural phantom (the command it quoted had no `--source`), the published one the
//! phantom and both humerus meshes in turn. Its 154 of 160 came out bit for bit here with the
//! same command. Nothing in either table said which meshes it was made of; now the markdown
//! and the JSON do, and a floor check ([`crate::floors`]) refuses a run whose inputs are not
//! the ones its floors were measured on.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

/// The commit of the source tree the binary was built from (`build.rs`): 40 hex digits,
/// `+changes` when the code (crates/, src/, the manifests) differed from it, or `unknown`
/// without git (an image build).
pub const COMMIT: &str = env!("BONESET_COMMIT");

/// One source mesh of the run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceInput {
    /// The file name (what the cases' `source` field says).
    pub file: String,
    /// The path as given.
    pub path: String,
    /// Size, bytes.
    pub bytes: u64,
    /// SHA-256 of the file's bytes, lowercase hex.
    pub sha256: String,
}

/// The inputs of one run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Inputs {
    /// See [`COMMIT`].
    pub commit: String,
    /// Whether the procedural phantom was broken too (not `--no-phantom`).
    pub phantom: bool,
    /// The `--source` meshes, in the order the cases take them.
    pub sources: Vec<SourceInput>,
}

impl Inputs {
    /// The inputs of a run that breaks `paths` (and the phantom when `phantom`).
    pub fn of(paths: &[impl AsRef<Path>], phantom: bool) -> Result<Inputs, String> {
        let mut sources = Vec::new();
        for p in paths {
            let p = p.as_ref();
            let bytes = std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?;
            sources.push(SourceInput {
                file: p.file_name().map_or_else(
                    || p.display().to_string(),
                    |n| n.to_string_lossy().into_owned(),
                ),
                path: p.display().to_string(),
                bytes: bytes.len() as u64,
                sha256: sha256_hex(&bytes),
            });
        }
        Ok(Inputs {
            commit: COMMIT.to_string(),
            phantom,
            sources,
        })
    }

    /// One markdown line: the commit and each mesh with the start of its checksum.
    pub fn markdown_line(&self) -> String {
        let mut meshes: Vec<String> = Vec::new();
        if self.phantom {
            meshes.push("the procedural phantom".into());
        }
        for s in &self.sources {
            meshes.push(format!(
                "`{}` ({} bytes, sha256 {})",
                s.file,
                s.bytes,
                &s.sha256[..16.min(s.sha256.len())]
            ));
        }
        let only_phantom = if self.sources.is_empty() {
            " (no `--source` mesh: not the README's table, which breaks both humerus meshes too)"
        } else {
            ""
        };
        format!(
            "Inputs: commit `{}`; meshes broken in turn: {}{only_phantom}",
            self.commit,
            meshes.join(", ")
        )
    }
}

/// SHA-256 of `bytes`, lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_known_bytes() {
        // FIPS 180-2, appendix B.1.
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn inputs_name_every_mesh_with_its_checksum_and_the_commit() {
        let dir = std::env::temp_dir().join(format!("boneset-inputs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bone.stl");
        std::fs::write(&p, b"abc").unwrap();
        let i = Inputs::of(&[&p], true).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(i.sources.len(), 1);
        assert_eq!(i.sources[0].file, "bone.stl");
        assert_eq!(i.sources[0].bytes, 3);
        assert!(i.sources[0].sha256.starts_with("ba7816bf"));
        assert!(
            i.commit == "unknown"
                || (i.commit.len() >= 40 && i.commit[..40].bytes().all(|c| c.is_ascii_hexdigit())),
            "{}",
            i.commit
        );
        let line = i.markdown_line();
        assert!(
            line.contains("the procedural phantom") && line.contains("sha256 ba7816bf8f01cfea")
        );
        assert!(!line.contains("no `--source`"));
        let phantom_only = Inputs::of(&[] as &[&Path], true).unwrap();
        assert!(phantom_only.markdown_line().contains("no `--source` mesh"));
        assert!(Inputs::of(&[dir.join("missing.stl")], true).is_err());
    }
}
