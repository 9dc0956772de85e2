//! `boneset synth`: synthetic fractured cases with ground truth, written in the layout of
//! `shared/examples` (case/, truth.json, original.ply).

use clap::ValueEnum;
use std::path::PathBuf;

/// The mesh kind on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Kind {
    /// Closed cortical shells.
    Shell,
    /// Open outer-surface patches.
    Open,
}

/// The `synth` subcommand's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct SynthArgs {
    /// Output directory; case N is written to OUT/case-NNNN/ (case/, truth.json, original.ply).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of cases.
    #[arg(long, default_value_t = 1)]
    pub count: usize,
    /// Fragments per case (2-5).
    #[arg(long, default_value_t = 4)]
    pub fragments: usize,
    /// Mesh kind.
    #[arg(long, value_enum, default_value = "shell")]
    pub kind: Kind,
    /// Fracture line annotation noise, mm (standard deviation).
    #[arg(long, default_value_t = 0.3)]
    pub line_noise: f64,
    /// Mesh vertex noise, mm (standard deviation).
    #[arg(long, default_value_t = 0.1)]
    pub mesh_noise: f64,
    /// Bone lost along the fracture, mm.
    #[arg(long, default_value_t = 0.0)]
    pub bone_loss: f64,
    /// Leave one non-shaft fragment out of each case.
    #[arg(long)]
    pub drop_fragment: bool,
    /// Seed of the first case; case N uses seed + N.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Humerus meshes to break (STL/PLY/OBJ, mm), used in turn; default: the phantom.
    #[arg(long = "source")]
    pub sources: Vec<PathBuf>,
    /// Attribution copied into truth.json (required by CC BY source meshes).
    #[arg(long)]
    pub attribution: Option<String>,
}

/// Generates and writes the cases.
pub fn run(a: SynthArgs) -> Result<(), String> {
    let mut sources = Vec::new();
    for p in &a.sources {
        let mesh = boneset_io::read_mesh_file(p, &boneset_io::Limits::default())
            .map_err(|e| e.to_string())?;
        // Prepared once per mesh: finding the bone's frame is the slow part.
        let bone =
            boneset_synth::prepare_mesh(&mesh, 2.0).map_err(|e| format!("{}: {e}", p.display()))?;
        sources.push(bone);
    }
    for n in 0..a.count {
        let source = match sources.len() {
            0 => boneset_synth::Source::Phantom,
            k => boneset_synth::Source::Bone(Box::new(sources[n % k].clone())),
        };
        let spec = boneset_synth::SynthSpec {
            source,
            fragments: a.fragments,
            kind: match a.kind {
                Kind::Shell => boneset_synth::MeshKind::Shell,
                Kind::Open => boneset_synth::MeshKind::Open,
            },
            line_noise: a.line_noise,
            mesh_noise: a.mesh_noise,
            bone_loss: a.bone_loss,
            drop_fragment: a.drop_fragment,
            seed: a.seed + n as u64,
            attribution: a.attribution.clone(),
        };
        let case = boneset_synth::generate(&spec).map_err(|e| e.to_string())?;
        let dir = a.out.join(format!("case-{:04}", n + 1));
        case.write(&dir).map_err(|e| e.to_string())?;
        eprintln!("wrote {}", dir.display());
    }
    Ok(())
}
