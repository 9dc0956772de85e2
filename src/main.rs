//! The `boneset` command line: `serve`, `reconstruct`, `synth`. Each subcommand is one
//! variant of [`Command`] and one function, so new ones (e.g. `eval`) slot in beside them.

use boneset::config::ServeArgs;
use boneset_engine::{CancelToken, Params, ProgressSink, Stage};
use clap::{Parser, Subcommand, ValueEnum};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Mutex;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(
    name = "boneset",
    version,
    about = "Reconstruction of proximal humerus fractures from their fracture lines"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service.
    Serve(Box<ServeArgs>),
    /// Reconstruct a case directory; the result document goes to stdout or --out.
    Reconstruct(ReconstructArgs),
    /// Generate synthetic fractured cases with ground truth.
    Synth(SynthArgs),
    /// Measure accuracy and speed on synthetic cases; prints markdown tables.
    Eval(Box<boneset::eval::EvalArgs>),
}

#[derive(clap::Args)]
struct ReconstructArgs {
    /// The case directory (case.json and its meshes).
    case_dir: PathBuf,
    /// Write the result here instead of stdout.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Parameter overrides as a JSON object, applied over the manifest's.
    #[arg(long)]
    params: Option<String>,
}

#[derive(Clone, Copy, ValueEnum)]
enum Kind {
    /// Closed cortical shells.
    Shell,
    /// Open outer-surface patches.
    Open,
}

#[derive(clap::Args)]
struct SynthArgs {
    /// Output directory; case N is written to OUT/case-NNNN/ (case/, truth.json, original.ply).
    #[arg(long)]
    out: PathBuf,
    /// Number of cases.
    #[arg(long, default_value_t = 1)]
    count: usize,
    /// Fragments per case (2-5).
    #[arg(long, default_value_t = 4)]
    fragments: usize,
    /// Mesh kind.
    #[arg(long, value_enum, default_value = "shell")]
    kind: Kind,
    /// Fracture line annotation noise, mm (standard deviation).
    #[arg(long, default_value_t = 0.3)]
    line_noise: f64,
    /// Mesh vertex noise, mm (standard deviation).
    #[arg(long, default_value_t = 0.1)]
    mesh_noise: f64,
    /// Bone lost along the fracture, mm.
    #[arg(long, default_value_t = 0.0)]
    bone_loss: f64,
    /// Leave one non-shaft fragment out of each case.
    #[arg(long)]
    drop_fragment: bool,
    /// Seed of the first case; case N uses seed + N.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Humerus meshes to break (STL/PLY/OBJ, mm), used in turn; default: the phantom.
    #[arg(long = "source")]
    sources: Vec<PathBuf>,
    /// Attribution copied into truth.json (required by CC BY source meshes).
    #[arg(long)]
    attribution: Option<String>,
}

/// Progress on stderr, at most a few lines a second.
struct StderrProgress {
    last: Mutex<Option<Instant>>,
}

impl ProgressSink for StderrProgress {
    fn start(&self, total: u64) {
        eprintln!("reconstructing: {total} steps");
    }
    fn advance(&self, done: u64, total: u64, stage: Stage) {
        let mut last = self.last.lock().unwrap();
        if done < total && last.is_some_and(|t| t.elapsed() < Duration::from_millis(250)) {
            return;
        }
        *last = Some(Instant::now());
        eprintln!(
            "{:>5.1}% {} ({done}/{total})",
            100.0 * done as f64 / total.max(1) as f64,
            stage.as_str()
        );
    }
}

fn reconstruct(a: ReconstructArgs) -> Result<(), String> {
    let loaded = boneset_io::load_case_dir(&a.case_dir, &boneset_io::Limits::default())
        .map_err(|e| e.to_string())?;
    let mut params = Params::default().with_overrides(&loaded.parameters)?;
    if let Some(p) = &a.params {
        let v: serde_json::Value = serde_json::from_str(p).map_err(|e| format!("--params: {e}"))?;
        params = params.with_overrides(&v)?;
    }
    let sink = StderrProgress {
        last: Mutex::new(None),
    };
    let result = boneset_engine::reconstruct(&loaded.case, &params, &sink, &CancelToken::new())
        .map_err(|e| e.to_string())?;
    let bytes = boneset_io::write_result(&result);
    match &a.out {
        Some(path) => std::fs::write(path, &bytes).map_err(|e| format!("{}: {e}", path.display())),
        None => std::io::stdout()
            .write_all(&bytes)
            .map_err(|e| e.to_string()),
    }
}

fn synth(a: SynthArgs) -> Result<(), String> {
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match cli.command {
        Command::Serve(args) => match tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
        {
            Ok(rt) => rt.block_on(boneset::serve::serve(*args)),
            Err(e) => Err(format!("tokio runtime: {e}")),
        },
        Command::Reconstruct(a) => reconstruct(a),
        Command::Synth(a) => synth(a),
        Command::Eval(a) => boneset::eval::run(*a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("boneset: {e}");
            ExitCode::FAILURE
        }
    }
}
