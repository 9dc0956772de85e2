//! The `boneset` command line: `serve`, `reconstruct`, `lines`, `synth`, `eval`. Each subcommand is one
//! variant of [`Command`] and one function; `synth` and `eval` live in the `boneset-eval` crate
//! so that the service library does not carry the generator and the evaluation.

use boneset::config::ServeArgs;
use boneset_engine::{CancelToken, Params, ProgressSink, Stage};
use clap::{Parser, Subcommand};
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
    /// Print every fragment's fracture lines as JSON: the given ones, and those the engine
    /// finds on the meshes of fragments given none (the document of
    /// `GET /v1/cases/{id}/fracture-lines`).
    Lines(LinesArgs),
    /// Generate synthetic fractured cases with ground truth.
    Synth(Box<boneset_eval::synth_cmd::SynthArgs>),
    /// Measure accuracy and speed on synthetic cases; prints markdown tables.
    Eval(Box<boneset_eval::EvalArgs>),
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

#[derive(clap::Args)]
struct LinesArgs {
    /// The case directory (case.json and its meshes).
    case_dir: PathBuf,
    /// Write the document here instead of stdout.
    #[arg(long)]
    out: Option<PathBuf>,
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
        let mut last = boneset::util::lock(&self.last);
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
    let started = Instant::now();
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
    let mut result = boneset_engine::reconstruct(&loaded.case, &params, &sink, &CancelToken::new())
        .map_err(|e| e.to_string())?;
    result.frame = Some(loaded.frame());
    let triangles: usize = loaded
        .case
        .fragments
        .iter()
        .map(|f| f.mesh.triangles.len())
        .sum();
    // Reading included: the whole command's wall time and memory peak, for sizing a server.
    eprintln!(
        "done: {} fragments, {triangles} triangles, engine {} ms, wall {} ms, peak memory {}",
        result.stats.fragments,
        result.stats.elapsed_ms,
        started.elapsed().as_millis(),
        boneset::metrics::memory()
            .map(|m| format!("{:.0} MiB", m.peak as f64 / (1024.0 * 1024.0)))
            .unwrap_or_else(|| "unknown".into())
    );
    write_out(a.out.as_deref(), &boneset_io::write_result(&result))
}

fn lines(a: LinesArgs) -> Result<(), String> {
    let loaded = boneset_io::load_case_dir(&a.case_dir, &boneset_io::Limits::default())
        .map_err(|e| e.to_string())?;
    let doc = boneset_engine::fracture_surface::lines_document(&loaded.case);
    let mut bytes = serde_json::to_vec_pretty(&doc).map_err(|e| e.to_string())?;
    bytes.push(b'\n');
    write_out(a.out.as_deref(), &bytes)
}

fn write_out(out: Option<&std::path::Path>, bytes: &[u8]) -> Result<(), String> {
    match out {
        Some(path) => std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display())),
        None => std::io::stdout()
            .write_all(bytes)
            .map_err(|e| e.to_string()),
    }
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
        Command::Lines(a) => lines(a),
        Command::Synth(a) => boneset_eval::synth_cmd::run(*a),
        Command::Eval(a) => boneset_eval::run(*a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("boneset: {e}");
            ExitCode::FAILURE
        }
    }
}
