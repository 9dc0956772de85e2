//! `boneset synth`: synthetic fractured cases with ground truth, written in the layout of the
//! shared example cases (case/, truth.json, original.ply), with every imperfection of a real
//! annotation and the CT-like mesh kinds as options.

use clap::ValueEnum;
use std::path::PathBuf;

/// The mesh kind on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Kind {
    /// Closed cortical shells (outer surface offset inward, fracture band).
    Shell,
    /// Open outer-surface patches.
    Open,
    /// CT-like solid fragments: voxelised, marrow filled, meshed per fragment.
    Solid,
    /// CT-like cortical shells: the voxels within the cortical thickness, meshed per fragment.
    CtShell,
}

impl From<Kind> for boneset_synth::MeshKind {
    fn from(k: Kind) -> Self {
        match k {
            Kind::Shell => boneset_synth::MeshKind::Shell,
            Kind::Open => boneset_synth::MeshKind::Open,
            Kind::Solid => boneset_synth::MeshKind::Solid,
            Kind::CtShell => boneset_synth::MeshKind::CtShell,
        }
    }
}

/// What a case is written as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// One mesh per fragment (displaced anywhere), with annotated fracture lines.
    Mesh,
    /// A NIfTI-1 label map (labels.nii.gz, case.json naming `volume` and each fragment's
    /// `label`, no lines) of the CT-like kinds, fragments moderately displaced
    /// (--volume-shift, --volume-rotation).
    Volume,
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
    /// Fragments per case (2-8; 6-8 are comminuted: head split, lesser tuberosity split, a
    /// third greater tuberosity piece).
    #[arg(long, default_value_t = 4)]
    pub fragments: usize,
    /// Mesh kind.
    #[arg(long, value_enum, default_value = "shell")]
    pub kind: Kind,
    /// Output format; `volume` needs a CT-like kind (solid, ct-shell).
    #[arg(long, value_enum, default_value = "mesh")]
    pub format: Format,
    /// Largest shift of a fragment of a volume case, mm (each gets 30-100 % of it).
    #[arg(long, default_value_t = 4.0)]
    pub volume_shift: f64,
    /// Largest rotation of a fragment of a volume case, degrees (each gets 30-100 % of it).
    #[arg(long, default_value_t = 8.0)]
    pub volume_rotation: f64,
    /// Voxel edge of the CT-like kinds (solid, ct-shell), mm.
    #[arg(long, default_value_t = 0.6)]
    pub voxel_size: f64,
    /// Gaussian point spread (standard deviation) of the CT-like kinds, mm; 0: none.
    #[arg(long, default_value_t = 0.0)]
    pub point_spread: f64,
    /// Fracture line annotation noise, mm (standard deviation per coordinate of every click).
    #[arg(long, default_value_t = 0.3)]
    pub line_noise: f64,
    /// Mesh vertex noise, mm (standard deviation).
    #[arg(long, default_value_t = 0.1)]
    pub mesh_noise: f64,
    /// Bone lost along the fracture on each fragment (crushed cortex), mm.
    #[arg(long, default_value_t = 0.0)]
    pub bone_loss: f64,
    /// Leave one non-shaft fragment out of each case (marked `missing` in truth.json).
    #[arg(long)]
    pub drop_fragment: bool,
    /// Click spacing along the line, mm: `LO,HI` (log-uniform); sparse clicks: `2.5,5`.
    #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [0.6, 3.0])]
    pub click_spacing: Vec<f64>,
    /// Fraction of the loop left unannotated (one stretch, an open line) on the fragments
    /// chosen by --gap-fragments; e.g. 0.25 for a quarter.
    #[arg(long, default_value_t = 0.0)]
    pub gap_fraction: f64,
    /// Fraction of the fragments that get the --gap-fraction stretch (at least one).
    #[arg(long, default_value_t = 0.5)]
    pub gap_fragments: f64,
    /// Cut every fragment's annotation into 2 to this many open lines (1: one line).
    #[arg(long, default_value_t = 1)]
    pub max_lines: usize,
    /// Give each loop as an open line whose ends stay 0.5-3 mm apart.
    #[arg(long)]
    pub unclosed_lines: bool,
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

impl SynthArgs {
    /// The annotation the flags ask for.
    pub fn annotation(&self) -> Result<boneset_synth::AnnotationSpec, String> {
        let [lo, hi] = self.click_spacing[..] else {
            return Err("--click-spacing takes two numbers, LO,HI".into());
        };
        Ok(boneset_synth::AnnotationSpec {
            click_spacing_mm: [lo, hi],
            gap_fragments: if self.gap_fraction > 0.0 {
                self.gap_fragments
            } else {
                0.0
            },
            gap_fraction: self.gap_fraction,
            max_lines_per_fragment: self.max_lines,
            unclosed: self.unclosed_lines,
        })
    }
}

/// Generates and writes the cases.
pub fn run(a: SynthArgs) -> Result<(), String> {
    let annotation = a.annotation()?;
    if a.format == Format::Volume && !matches!(a.kind, Kind::Solid | Kind::CtShell) {
        return Err("--format volume needs --kind solid or ct-shell".into());
    }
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
            kind: a.kind.into(),
            line_noise: a.line_noise,
            mesh_noise: a.mesh_noise,
            bone_loss: a.bone_loss,
            voxel_size_mm: a.voxel_size,
            point_spread_mm: a.point_spread,
            drop_fragment: a.drop_fragment,
            annotation: annotation.clone(),
            seed: a.seed + n as u64,
            attribution: a.attribution.clone(),
        };
        let case = boneset_synth::generate(&spec).map_err(|e| e.to_string())?;
        let dir = a.out.join(format!("case-{:04}", n + 1));
        match a.format {
            Format::Mesh => {
                case.write(&dir).map_err(|e| e.to_string())?;
                eprintln!("wrote {}", dir.display());
            }
            Format::Volume => {
                let v = case
                    .volume_case(&boneset_synth::VolumeDisplacement {
                        max_shift_mm: a.volume_shift,
                        max_rotation_deg: a.volume_rotation,
                        seed: a.seed + n as u64,
                    })
                    .map_err(|e| e.to_string())?;
                v.write(&dir).map_err(|e| e.to_string())?;
                eprintln!(
                    "wrote {} ({} x {} x {} voxels, {} voxels overlapping)",
                    dir.display(),
                    v.dims[0],
                    v.dims[1],
                    v.dims[2],
                    v.overlap_voxels
                );
            }
        }
    }
    Ok(())
}
