//! # boneset-eval
//!
//! The offline tools of the `boneset` binary: [`synth_cmd`] (`boneset synth`) and the
//! evaluation (`boneset eval`). A crate of its own so that the service library does not carry
//! the generator, the scorer and the progress bar.
//!
//! `boneset eval`: how accurate is the engine, and how long does it take?
//!
//! Generates suites of synthetic fractures (the phantom and any given humerus meshes, through
//! `boneset-synth`), runs the engine on each case, scores the best solution against the ground
//! truth and prints tables by fragment count, noise and condition, beside the paper's figures.
//! The same suite for the same seed, so a run can be repeated and compared.

#![warn(missing_docs)]

pub mod conditions;
pub mod floors;
pub mod inputs;
pub mod memory;
mod report;
pub mod synth_cmd;

use boneset_engine::{reconstruct, CancelToken, NoProgress, Params, WarningCode};
use boneset_synth::score::{FragmentScore, Scorer};
use boneset_synth::{generate, AnnotationSpec, Bone, MeshKind, Source, SynthCase, SynthSpec};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

pub use report::{markdown, Summary};

/// What to evaluate.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Cases per fragment count (2 to 5) in the main table.
    #[arg(long, default_value_t = 10)]
    pub per_count: usize,
    /// Fragment counts of the main table.
    #[arg(long, value_delimiter = ',', default_value = "2,3,4,5")]
    pub counts: Vec<usize>,
    /// Humerus meshes to break besides the phantom (STL/PLY/OBJ, mm), used in turn.
    #[arg(long = "source")]
    pub sources: Vec<PathBuf>,
    /// Fracture line noise of the main table, mm.
    #[arg(long, default_value_t = 0.3)]
    pub noise: f64,
    /// Also run the sweeps: line noise 0 / 0.25 / 0.5 / 1.0 mm, 1 mm bone loss, a missing
    /// fragment.
    #[arg(long)]
    pub sweep: bool,
    /// Also run the ablation: each of the engine's departures from the paper switched back.
    #[arg(long)]
    pub ablation: bool,
    /// Parameter overrides (JSON object) for every run.
    #[arg(long)]
    pub params: Option<String>,
    /// Seed of the first case.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write the tables as markdown here.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// Write every case's figures and the summaries as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Run the conditions suite instead of the main table: the clean
    /// baseline, each imperfection, each mesh kind; success, errors, warnings as a classifier,
    /// uncertainty coverage, time and memory by fragment count.
    #[arg(long)]
    pub conditions: bool,
    /// Cases per condition of the conditions suite.
    #[arg(long, default_value_t = 10)]
    pub per_condition: usize,
    /// Only the conditions whose key contains one of these (comma separated), e.g.
    /// `lost,gaps,solid`; the keys are listed by --list-conditions.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Print the conditions' keys and what each does, then stop.
    #[arg(long)]
    pub list_conditions: bool,
    /// Break only the given --source meshes, not the phantom too.
    #[arg(long)]
    pub no_phantom: bool,
    /// With --conditions, whose fracture lines the engine gets: `clicked` (the generator's
    /// annotation, as a user clicks), `found` (none: the engine finds them on the meshes), or
    /// `both` (every case twice, the rows side by side).
    #[arg(long, value_enum, default_value_t = Lines::Clicked)]
    pub lines: Lines,
    /// With --conditions: compare every row with the floors in this file (e.g.
    /// crates/eval/floors.json: successes and warning misses, never time) and fail when one
    /// is below, or when the run's inputs are not the ones the floors were measured on.
    #[arg(long)]
    pub floors: Option<PathBuf>,
}

/// Whose fracture lines the engine gets (`--lines`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Lines {
    /// The generator's annotation.
    Clicked,
    /// None: found by the engine on the meshes.
    Found,
    /// Each case both ways.
    Both,
}

/// The group suffix of a case run with the lines found by the engine.
pub const FOUND_SUFFIX: &str = "+found";

/// One case to generate and run.
#[derive(Debug, Clone, Serialize)]
pub struct CaseSpec {
    /// Which table the case belongs to.
    pub group: String,
    /// Fragments before any is dropped.
    pub fragments: usize,
    /// "phantom" or the mesh file name.
    pub source: String,
    /// Shell or open patches.
    pub kind: MeshKind,
    /// Line noise, mm.
    pub line_noise: f64,
    /// Bone loss, mm.
    pub bone_loss: f64,
    /// One fragment left out of the upload.
    pub drop_fragment: bool,
    /// Mesh noise, mm.
    pub mesh_noise: f64,
    /// How the lines are annotated.
    pub annotation: AnnotationSpec,
    /// Voxel edge of the CT-like kinds, mm.
    pub voxel_size_mm: f64,
    /// Point spread of the CT-like kinds, mm.
    pub point_spread_mm: f64,
    /// Generator seed.
    pub seed: u64,
    /// Engine parameter overrides of this run (ablation variants).
    pub params: serde_json::Value,
    /// Every fragment uploaded without its lines: the engine finds them.
    pub found_lines: bool,
    #[serde(skip)]
    source_index: Option<usize>,
}

/// The outcome of one case.
#[derive(Debug, Clone, Serialize)]
pub struct CaseResult {
    /// What was run.
    pub spec: CaseSpec,
    /// Engine wall time, ms.
    pub elapsed_ms: f64,
    /// Why it failed (generation or engine), if it did.
    pub error: Option<String>,
    /// Per fragment figures (the reference included, at zero error).
    pub fragments: Vec<FragmentScore>,
    /// Every present fragment within the clinical cut-off.
    pub acceptable: bool,
    /// frem of the best solution, mm.
    pub frem: f64,
    /// Warning codes of the result (the result's and the best solution's, each once).
    pub warnings: Vec<WarningCode>,
    /// Why the engine failed, when it did (a generation failure is not the engine's).
    pub engine_error: bool,
    /// Fragments given to the engine.
    pub fragments_given: usize,
    /// Triangles given to the engine, in all.
    pub triangles: usize,
    /// The process's peak resident memory during the engine run, MiB (Linux; None elsewhere).
    pub peak_rss_mib: Option<f64>,
    /// Per fragment, the best solution's reported uncertainty bound (rotation degrees,
    /// displacement mm) when the result carries one.
    pub bounds: Option<std::collections::BTreeMap<String, conditions::Bound>>,
    /// The best solution's contacts (length, RMS and gap across each), to see what the
    /// bounds and warnings were made from.
    pub contacts: Vec<boneset_engine::Contact>,
    /// The bone loss the result assumed (stated or estimated).
    pub bone_loss: boneset_engine::BoneLoss,
}

impl CaseResult {
    /// The incomplete-reconstruction warning fired (unmatched line, or the paper's sphere
    /// test when enabled).
    pub fn incomplete_warned(&self) -> bool {
        self.warnings
            .contains(&WarningCode::IncompleteReconstruction)
    }
    /// The ambiguity warning fired.
    pub fn ambiguity_warned(&self) -> bool {
        self.warnings.contains(&WarningCode::AmbiguousSolution)
    }
}

/// The suite for `args`.
pub fn plan(args: &EvalArgs, source_names: &[String], base: &serde_json::Value) -> Vec<CaseSpec> {
    let mut p = Planner {
        out: Vec::new(),
        source_names,
        next_seed: args.seed,
    };
    let main = Group {
        name: "main".into(),
        noise: args.noise,
        loss: 0.0,
        drop: false,
        params: base,
    };
    for &n in &args.counts {
        for k in 0..args.per_count {
            let seed = p.fresh();
            p.add(&main, n, k, seed);
        }
    }
    let small = (args.per_count / 2).max(2);
    if args.sweep {
        plan_sweeps(&mut p, args, base, small);
    }
    if args.ablation {
        plan_ablation(&mut p, args, base, small);
    }
    p.out
}

/// The main suite's cases as they are planned: the sources and the two surface kinds taken
/// in turn, seeds handed out in sequence.
struct Planner<'a> {
    out: Vec<CaseSpec>,
    source_names: &'a [String],
    next_seed: u64,
}

/// What the cases of one table row share.
struct Group<'a> {
    name: String,
    /// Line noise, mm.
    noise: f64,
    /// Bone loss, mm.
    loss: f64,
    /// One fragment left out.
    drop: bool,
    /// Engine parameter overrides.
    params: &'a serde_json::Value,
}

impl Planner<'_> {
    /// The next seed of the sequence.
    fn fresh(&mut self) -> u64 {
        self.next_seed += 1;
        self.next_seed - 1
    }

    /// Case `k` of `group` with `fragments` fragments: its source is the `k`-th in turn (the
    /// phantom first), its kind shells or open patches by round of sources.
    fn add(&mut self, group: &Group, fragments: usize, k: usize, seed: u64) {
        let n_sources = self.source_names.len() + 1;
        let pick = k % n_sources;
        let kind = if (k / n_sources).is_multiple_of(2) {
            MeshKind::Shell
        } else {
            MeshKind::Open
        };
        self.out.push(CaseSpec {
            group: group.name.clone(),
            fragments,
            source: if pick == 0 {
                "phantom".into()
            } else {
                self.source_names[pick - 1].clone()
            },
            kind,
            line_noise: group.noise,
            bone_loss: group.loss,
            drop_fragment: group.drop,
            mesh_noise: 0.1,
            annotation: AnnotationSpec::default(),
            voxel_size_mm: 0.6,
            point_spread_mm: 0.0,
            seed,
            params: group.params.clone(),
            found_lines: false,
            source_index: (pick > 0).then(|| pick - 1),
        });
    }

    /// `count` cases of `group`, their fragment counts cycling from `first` through `cycle`
    /// values, each with the next seed.
    fn add_row(&mut self, group: &Group, count: usize, first: usize, cycle: usize) {
        for k in 0..count {
            let seed = self.fresh();
            self.add(group, first + k % cycle, k, seed);
        }
    }
}

/// `--sweep`: line noise, bone loss, a missing fragment, and the paper's sphere-area warning
/// alone with and without a missing fragment.
fn plan_sweeps(p: &mut Planner, args: &EvalArgs, base: &serde_json::Value, small: usize) {
    let row = |name: String, noise: f64, loss: f64, drop: bool, params| Group {
        name,
        noise,
        loss,
        drop,
        params,
    };
    for noise in [0.0, 0.25, 0.5, 1.0] {
        let g = row(format!("noise {noise:.2} mm"), noise, 0.0, false, base);
        p.add_row(&g, small, 3, 2);
    }
    let g = row("bone loss 1 mm".into(), args.noise, 1.0, false, base);
    p.add_row(&g, small, 3, 2);
    let g = row("one fragment missing".into(), args.noise, 0.0, true, base);
    p.add_row(&g, small * 2, 3, 3);
    // The paper's sphere-area warning alone (the unmatched-line test switched off).
    let mut sphere = base.clone();
    if let Some(o) = sphere.as_object_mut() {
        o.insert("sphere_warning".into(), serde_json::json!(true));
        o.insert("incomplete_warning_mm".into(), serde_json::json!(1e9));
    }
    let name = "paper's sphere warning only, complete";
    let g = row(name.into(), args.noise, 0.0, false, &sphere);
    p.add_row(&g, small * 2, 2, 4);
    let name = "paper's sphere warning only, one fragment missing";
    let g = row(name.into(), args.noise, 0.0, true, &sphere);
    p.add_row(&g, small * 2, 3, 3);
}

/// `--ablation`: each of the engine's departures from the paper switched back, every variant
/// on the same cases.
fn plan_ablation(p: &mut Planner, args: &EvalArgs, base: &serde_json::Value, small: usize) {
    let variants: [(&str, serde_json::Value); 8] = [
        ("boneset (default)", serde_json::json!({})),
        (
            "paper: no line smoothing",
            serde_json::json!({"line_smoothing": 0.0}),
        ),
        (
            "paper: surface-normal sign",
            serde_json::json!({"sign_vector": "surface_normal"}),
        ),
        ("paper: λ >= 10", serde_json::json!({"min_interval": 10})),
        (
            "paper: true maximum for peaks",
            serde_json::json!({"peak_reference_percentile": 1.0}),
        ),
        (
            "paper: both directions",
            serde_json::json!({"orientation": "both_directions"}),
        ),
        ("no final refinement", serde_json::json!({"refine": false})),
        (
            "no interpenetration pruning",
            serde_json::json!({"interpenetration_pruning": false}),
        ),
    ];
    // The same cases for every variant.
    let ablation_seed = p.fresh() + 10_000;
    for (name, v) in variants {
        let mut params = base.clone();
        if let (Some(params), Some(v)) = (params.as_object_mut(), v.as_object()) {
            for (k, x) in v {
                params.insert(k.clone(), x.clone());
            }
        }
        let g = Group {
            name: format!("ablation: {name}"),
            noise: args.noise,
            loss: 0.0,
            drop: false,
            params: &params,
        };
        for k in 0..small * 2 {
            p.add(&g, 3 + k % 2, k, ablation_seed + k as u64);
        }
    }
}

/// Generate the case of a planned spec (`bones`: the prepared `--source` meshes, see
/// [`load_sources`]) and its engine parameters; the error says which failed.
pub fn generate_case(spec: &CaseSpec, bones: &[Bone]) -> Result<(SynthCase, Params), String> {
    let source = match spec.source_index {
        None => Source::Phantom,
        Some(i) => Source::Bone(Box::new(bones[i].clone())),
    };
    let synth = SynthSpec {
        source,
        fragments: spec.fragments,
        kind: spec.kind,
        line_noise: spec.line_noise,
        bone_loss: spec.bone_loss,
        drop_fragment: spec.drop_fragment,
        mesh_noise: spec.mesh_noise,
        annotation: spec.annotation.clone(),
        voxel_size_mm: spec.voxel_size_mm,
        point_spread_mm: spec.point_spread_mm,
        seed: spec.seed,
        ..SynthSpec::default()
    };
    let mut case = generate(&synth).map_err(|e| format!("generation: {e}"))?;
    if spec.found_lines {
        for f in &mut case.case.fragments {
            f.fracture_lines.clear();
        }
    }
    let params = Params::default().with_overrides(&spec.params)?;
    Ok((case, params))
}

/// Read and prepare the `--source` meshes: the bones to break and their file names.
pub fn load_sources(paths: &[PathBuf]) -> Result<(Vec<Bone>, Vec<String>), String> {
    let mut bones = Vec::new();
    let mut names = Vec::new();
    for p in paths {
        let mesh = boneset_io::read_mesh_file(p, &boneset_io::Limits::default())
            .map_err(|e| e.to_string())?;
        bones.push(
            boneset_synth::prepare_mesh(&mesh, 2.0).map_err(|e| format!("{}: {e}", p.display()))?,
        );
        names.push(p.file_name().map_or_else(
            || p.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        ));
    }
    Ok((bones, names))
}

/// Run one planned case.
pub fn run_case(spec: &CaseSpec, bones: &[Bone]) -> CaseResult {
    let mut result = CaseResult {
        spec: spec.clone(),
        elapsed_ms: 0.0,
        error: None,
        fragments: Vec::new(),
        acceptable: false,
        frem: f64::NAN,
        warnings: Vec::new(),
        engine_error: false,
        fragments_given: 0,
        triangles: 0,
        peak_rss_mib: None,
        bounds: None,
        contacts: Vec::new(),
        bone_loss: Default::default(),
    };
    let (case, params) = match generate_case(spec, bones) {
        Ok(c) => c,
        Err(e) => {
            result.error = Some(e);
            return result;
        }
    };
    result.fragments_given = case.case.fragments.len();
    result.triangles = case
        .case
        .fragments
        .iter()
        .map(|f| f.mesh.triangles.len())
        .sum();
    memory::reset_peak();
    let t = Instant::now();
    let res = reconstruct(&case.case, &params, &NoProgress, &CancelToken::new());
    result.elapsed_ms = t.elapsed().as_secs_f64() * 1000.0;
    result.peak_rss_mib = memory::peak_mib();
    let res = match res {
        Ok(r) => r,
        Err(e) => {
            result.error = Some(format!("engine: {e}"));
            result.engine_error = true;
            return result;
        }
    };
    let Some(best) = res.solutions.first() else {
        result.error = Some("engine: a result without solutions".into());
        result.engine_error = true;
        return result;
    };
    for w in res.warnings.iter().chain(&best.warnings) {
        if !result.warnings.contains(&w.code) {
            result.warnings.push(w.code);
        }
    }
    result.bounds = conditions::bounds_of(best);
    result.contacts = best.contacts.clone();
    result.bone_loss = res.bone_loss.clone();
    result.frem = best.frem;
    match Scorer::from_synth(&case).score(&best.transforms) {
        Ok(s) => {
            result.acceptable = s.clinically_acceptable;
            result.fragments = s.fragments;
        }
        Err(e) => result.error = Some(format!("scoring: {e}")),
    }
    result
}

/// Run the evaluation: plan, generate, reconstruct, score, report.
pub fn run(args: EvalArgs) -> Result<(), String> {
    let base: serde_json::Value = match &args.params {
        Some(p) => serde_json::from_str(p).map_err(|e| format!("--params: {e}"))?,
        None => serde_json::json!({}),
    };
    Params::default().with_overrides(&base)?;
    let (bones, names) = load_sources(&args.sources)?;
    if args.lines != Lines::Clicked && !args.conditions {
        return Err("--lines found|both needs --conditions".into());
    }
    if args.list_conditions {
        println!("{}", conditions::describe());
        return Ok(());
    }
    let floors = match &args.floors {
        Some(_) if !args.conditions => return Err("--floors needs --conditions".into()),
        Some(p) => Some(floors::Floors::read(p)?),
        None => None,
    };
    let inputs = inputs::Inputs::of(&args.sources, !args.no_phantom || !args.conditions)?;
    let specs = if args.conditions {
        conditions::plan(&args, &names, &base)?
    } else {
        plan(&args, &names, &base)
    };
    let (results, total) = run_all(&specs, &bones, args.quiet)?;
    let (md, summary, floor_check) = tables(&args, &results, total, floors.as_ref(), &inputs)?;
    let md = with_inputs(&md, &inputs);
    println!("{md}");
    if let Some(p) = &args.markdown {
        std::fs::write(p, &md).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    if let Some(p) = &args.json {
        let doc = serde_json::json!({
            "inputs": inputs,
            "summary": summary,
            "floors": floor_check,
            "cases": results,
        });
        std::fs::write(
            p,
            serde_json::to_vec_pretty(&doc).map_err(|e| e.to_string())?,
        )
        .map_err(|e| format!("{}: {e}", p.display()))?;
    }
    match floor_check {
        Some(c) if !c.passed() => Err(floors_failed(&args, &c)),
        _ => Ok(()),
    }
}

/// Runs every planned case in turn, behind a progress bar unless `quiet`: the results and
/// the wall time of them all, seconds.
fn run_all(
    specs: &[CaseSpec],
    bones: &[Bone],
    quiet: bool,
) -> Result<(Vec<CaseResult>, f64), String> {
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(specs.len() as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} {msg}")
            .map_err(|e| e.to_string())?
            .progress_chars("=> "),
    );
    let started = Instant::now();
    let mut results = Vec::with_capacity(specs.len());
    for s in specs {
        bar.set_message(format!(
            "{} · {} fragments · {}",
            s.group, s.fragments, s.source
        ));
        results.push(run_case(s, bones));
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok((results, started.elapsed().as_secs_f64()))
}

/// The run's report (markdown, then the summary as JSON) and, for a conditions run with
/// `--floors`, the floor check, whose section ends the markdown.
fn tables(
    args: &EvalArgs,
    results: &[CaseResult],
    total: f64,
    floors: Option<&floors::Floors>,
    inputs: &inputs::Inputs,
) -> Result<(String, serde_json::Value, Option<floors::Check>), String> {
    let mut floor_check = None;
    let (md, summary) = if args.conditions {
        let s = conditions::summarise(results, total, &machine());
        let mut md = conditions::markdown(&s, &args_line(args));
        if let Some(f) = floors {
            let c = floors::check(f, args, inputs, &s);
            md.push_str(&c.markdown());
            floor_check = Some(c);
        }
        (md, serde_json::to_value(&s).map_err(|e| e.to_string())?)
    } else {
        let s = report::summarise(results, total, &machine());
        (
            markdown(&s, &args_line(args)),
            serde_json::to_value(&s).map_err(|e| e.to_string())?,
        )
    };
    Ok((md, summary, floor_check))
}

/// The error of a run whose conditions table fails its floors: what was refused or below.
fn floors_failed(args: &EvalArgs, c: &floors::Check) -> String {
    format!(
        "the conditions table fails its floors ({}): {}",
        args.floors
            .as_ref()
            .map_or(String::new(), |p| p.display().to_string()),
        c.refused
            .iter()
            .map(|r| format!("not comparable: {r}"))
            .chain(c.violations.iter().cloned())
            .collect::<Vec<_>>()
            .join("; ")
    )
}

/// The report with the run's inputs (commit, meshes and their checksums) under its first
/// line, the command.
fn with_inputs(md: &str, inputs: &inputs::Inputs) -> String {
    match md.split_once('\n') {
        Some((first, rest)) => format!("{first}\n{}  \n{rest}", inputs.markdown_line()),
        None => format!("{md}\n{}\n", inputs.markdown_line()),
    }
}

/// The main table's fragment counts when `--counts` is not given (as its `default_value`).
const DEFAULT_COUNTS: [usize; 4] = [2, 3, 4, 5];

/// The command that makes the run again, as the report's first line.
fn args_line(a: &EvalArgs) -> String {
    let mut s = format!(
        "boneset eval --per-count {} --noise {} --seed {}",
        a.per_count, a.noise, a.seed
    );
    if a.counts != DEFAULT_COUNTS {
        let counts: Vec<String> = a.counts.iter().map(usize::to_string).collect();
        s.push_str(&format!(" --counts {}", counts.join(",")));
    }
    for p in &a.sources {
        s.push_str(&format!(" --source {}", p.display()));
    }
    if a.sweep {
        s.push_str(" --sweep");
    }
    if a.conditions {
        s.push_str(&format!(
            " --conditions --per-condition {}",
            a.per_condition
        ));
        if !a.only.is_empty() {
            s.push_str(&format!(" --only {}", a.only.join(",")));
        }
    }
    if a.no_phantom {
        s.push_str(" --no-phantom");
    }
    match a.lines {
        Lines::Clicked => {}
        Lines::Found => s.push_str(" --lines found"),
        Lines::Both => s.push_str(" --lines both"),
    }
    if a.ablation {
        s.push_str(" --ablation");
    }
    if let Some(p) = &a.floors {
        s.push_str(&format!(" --floors {}", p.display()));
    }
    if let Some(p) = &a.params {
        s.push_str(&format!(" --params '{p}'"));
    }
    s
}

/// CPU model and core count, for the report.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{cpu}, {cores} cores")
}
