//! `boneset eval --conditions`: the engine on imperfect cases (the imperfections of a real
//! annotation) and on every mesh kind, beside the clean baseline.
//!
//! Per condition: success (every fragment within 5 mm and 10 degrees), engine errors, rotation
//! and displacement errors, time, the warnings as a classifier of wrong results, and the
//! coverage of the per-fragment uncertainty bound when results carry one. Then time and peak
//! memory by fragment count over every case run.
//!
//! Case `k` of every condition uses seed `--seed + k`, the same source mesh and (within a
//! table) the same fragment count, so conditions are compared on paired fractures: the
//! annotation conditions draw from a stream of their own and leave the fracture, the poses
//! and the meshes as they are.

use crate::{CaseResult, CaseSpec, EvalArgs, Lines, FOUND_SUFFIX};
use boneset_engine::{Role, Solution, WarningCode};
use boneset_synth::{AnnotationSpec, MeshKind};
use serde::Serialize;
use std::collections::BTreeMap;

/// Warning codes that describe the input rather than doubt the result: not counted as alarms
/// by "any warning" (still listed per code).
pub const INFORMATIONAL: &[WarningCode] = &[WarningCode::RoleInferred];

/// A fragment's reported uncertainty bound.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bound {
    /// Rotation bound, degrees.
    pub rotation_deg: Option<f64>,
    /// Displacement bound, mm.
    pub displacement_mm: Option<f64>,
}

/// The best solution's per-fragment uncertainty bounds (the engine's `uncertainty`); None when
/// the solution has none.
pub fn bounds_of(best: &Solution) -> Option<BTreeMap<String, Bound>> {
    bounds_from_value(&serde_json::to_value(best).ok()?)
}

/// [`bounds_of`] on a solution's JSON.
pub fn bounds_from_value(v: &serde_json::Value) -> Option<BTreeMap<String, Bound>> {
    let u = v.get("uncertainty").or_else(|| v.get("uncertainties"))?;
    let obj = u.as_object()?;
    let mut out = BTreeMap::new();
    for (id, b) in obj {
        let Some(fields) = b.as_object() else {
            continue;
        };
        let pick = |keys: &[&str]| {
            fields.iter().find_map(|(k, x)| {
                let k = k.to_lowercase();
                (keys.iter().any(|w| k.contains(w)))
                    .then(|| x.as_f64())
                    .flatten()
            })
        };
        let rotation_deg = pick(&["rot", "angle", "deg"]);
        let displacement_mm = pick(&["disp", "trans", "pos", "mm"]);
        if rotation_deg.is_some() || displacement_mm.is_some() {
            out.insert(
                id.clone(),
                Bound {
                    rotation_deg,
                    displacement_mm,
                },
            );
        }
    }
    (!out.is_empty()).then_some(out)
}

/// Which table a condition belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Table {
    Imperfection,
    Kind,
}

/// One condition: a key for `--only`, a name for the table, what it does, and how it changes
/// case `k`'s spec.
struct Condition {
    key: &'static str,
    name: &'static str,
    what: &'static str,
    table: Table,
    counts: &'static [usize],
    apply: fn(&mut CaseSpec, usize),
}

const CLEAN_COUNTS: &[usize] = &[2, 3, 4, 5];
const IMPERFECT_COUNTS: &[usize] = &[3, 4, 5];
const COMMINUTED_COUNTS: &[usize] = &[6, 7, 8];
/// CT voxel sizes and point spreads cycled through the CT-like cases.
const VOXELS: [f64; 4] = [0.6, 0.8, 0.4, 1.0];
const SPREADS: [f64; 3] = [0.0, 0.5, 0.3];
/// Band widths (mm per side) cycled through the bone-loss range: the estimate must not
/// hold only at the 1 mm of the main condition.
const BONE_LOSS_RANGE: [f64; 5] = [0.25, 0.5, 0.75, 1.25, 1.5];

fn ct(s: &mut CaseSpec, k: usize, kind: MeshKind) {
    s.kind = kind;
    s.voxel_size_mm = VOXELS[k % VOXELS.len()];
    s.point_spread_mm = SPREADS[k % SPREADS.len()];
}

const CONDITIONS: &[Condition] = &[
    Condition {
        key: "clean",
        name: "clean baseline (shells)",
        what: "2-5 fragments, cortical shells, 0.3 mm line noise, 0.1 mm mesh noise, closed loops clicked every 0.6-3 mm",
        table: Table::Imperfection,
        counts: CLEAN_COUNTS,
        apply: |_, _| {},
    },
    Condition {
        key: "lost",
        name: "one fragment lost",
        what: "3-5 fragments, one random non-shaft fragment left out of the case (in the truth as missing)",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| s.drop_fragment = true,
    },
    Condition {
        key: "gaps",
        name: "a quarter of the loop unannotated on half the fragments",
        what: "3-5 fragments; on half of them (rounded, at least one) one stretch of 25 % of the loop is not clicked: an open line",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| {
            s.annotation = AnnotationSpec {
                gap_fragments: 0.5,
                gap_fraction: 0.25,
                ..AnnotationSpec::default()
            }
        },
    },
    Condition {
        key: "multi",
        name: "2-3 open lines per fragment",
        what: "3-5 fragments; every loop clicked as 2-3 open lines with 0.5-3 mm between them",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| {
            s.annotation = AnnotationSpec {
                max_lines_per_fragment: 3,
                ..AnnotationSpec::default()
            }
        },
    },
    Condition {
        key: "unclosed",
        name: "lines that do not close",
        what: "3-5 fragments; every loop clicked round but given as an open line whose ends stay 0.5-3 mm apart",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| {
            s.annotation = AnnotationSpec {
                unclosed: true,
                ..AnnotationSpec::default()
            }
        },
    },
    Condition {
        key: "boneloss",
        name: "bone loss 1 mm on each side",
        what: "3-5 fragments; a 1 mm band removed from every fragment along its fracture (crushed cortex): 2 mm between neighbours",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| s.bone_loss = 1.0,
    },
    Condition {
        key: "boneloss_range",
        name: "bone loss 0.25-1.5 mm on each side",
        what: "3-5 fragments; as bone loss, the band 0.25, 0.5, 0.75, 1.25 or 1.5 mm wide in turn",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, k| s.bone_loss = BONE_LOSS_RANGE[k % BONE_LOSS_RANGE.len()],
    },
    Condition {
        key: "boneloss_ct",
        name: "bone loss 1 mm on each side, solid CT fragments",
        what: "3-5 fragments; as bone loss, on solid fragments voxelised as the CT-like kinds below",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, k| {
            s.bone_loss = 1.0;
            ct(s, k, MeshKind::Solid);
        },
    },
    Condition {
        key: "sparse",
        name: "sparse clicks every 2.5-5 mm, 0.5 mm jitter",
        what: "3-5 fragments; clicks every 2.5-5 mm (log-uniform) with 0.5 mm noise per coordinate",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| {
            s.line_noise = 0.5;
            s.annotation = AnnotationSpec {
                click_spacing_mm: [2.5, 5.0],
                ..AnnotationSpec::default()
            }
        },
    },
    Condition {
        key: "linenoise",
        name: "line noise 0.8 mm",
        what: "3-5 fragments; 0.8 mm noise per coordinate on every click",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| s.line_noise = 0.8,
    },
    Condition {
        key: "meshnoise",
        name: "mesh noise 0.3 mm",
        what: "3-5 fragments; 0.3 mm noise per coordinate on every mesh vertex",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| s.mesh_noise = 0.3,
    },
    Condition {
        key: "combined",
        name: "0.5 mm line noise, 0.15 mm mesh noise, 0.5 mm bone loss",
        what: "3-5 fragments; the three together",
        table: Table::Imperfection,
        counts: IMPERFECT_COUNTS,
        apply: |s, _| {
            s.line_noise = 0.5;
            s.mesh_noise = 0.15;
            s.bone_loss = 0.5;
        },
    },
    Condition {
        key: "comminuted",
        name: "comminuted, 6-8 fragments",
        what: "6-8 fragments: the 5-fragment plan plus a head split, a lesser tuberosity split and a third greater tuberosity piece",
        table: Table::Imperfection,
        counts: COMMINUTED_COUNTS,
        apply: |_, _| {},
    },
    Condition {
        key: "kind_solid",
        name: "solid (CT)",
        what: "2-5 fragments; voxelised at 0.4-1.0 mm, marrow filled, point spread 0-0.5 mm, surface nets per fragment; lines along the fracture edge on the outer surface",
        table: Table::Kind,
        counts: CLEAN_COUNTS,
        apply: |s, k| ct(s, k, MeshKind::Solid),
    },
    Condition {
        key: "kind_ct_shell",
        name: "CT shell",
        what: "2-5 fragments; as solid but only the voxels within the cortical thickness (1.5-3 mm); lines along the cortex centre",
        table: Table::Kind,
        counts: CLEAN_COUNTS,
        apply: |s, k| ct(s, k, MeshKind::CtShell),
    },
    Condition {
        key: "kind_open",
        name: "open patch",
        what: "2-5 fragments; open outer-surface patches whose boundary is the fracture",
        table: Table::Kind,
        counts: CLEAN_COUNTS,
        apply: |s, _| s.kind = MeshKind::Open,
    },
];

/// Every condition's key, in table order.
pub fn keys() -> impl Iterator<Item = &'static str> {
    CONDITIONS.iter().map(|c| c.key)
}

/// The conditions' keys, names and what each does, for `--list-conditions`.
pub fn describe() -> String {
    let mut o = String::from("key | condition | what it does\n---|---|---\n");
    for c in CONDITIONS {
        o.push_str(&format!("{} | {} | {}\n", c.key, c.name, c.what));
    }
    o.push_str("\nThe mesh-kind table's `shell` row is the clean baseline.\n");
    o
}

/// The conditions suite for `args`: `--per-condition` cases of each selected condition.
pub fn plan(
    args: &EvalArgs,
    source_names: &[String],
    base: &serde_json::Value,
) -> Result<Vec<CaseSpec>, String> {
    let mut sources: Vec<(String, Option<usize>)> = Vec::new();
    if !args.no_phantom {
        sources.push(("phantom".into(), None));
    }
    for (i, n) in source_names.iter().enumerate() {
        sources.push((n.clone(), Some(i)));
    }
    if sources.is_empty() {
        return Err("--no-phantom needs at least one --source mesh".into());
    }
    let selected: Vec<&Condition> = CONDITIONS
        .iter()
        .filter(|c| args.only.is_empty() || args.only.iter().any(|o| c.key.contains(o.as_str())))
        .collect();
    if selected.is_empty() {
        return Err(format!(
            "--only {} selects no condition; the keys are: {}",
            args.only.join(","),
            CONDITIONS
                .iter()
                .map(|c| c.key)
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    let mut out = Vec::new();
    for c in selected {
        for k in 0..args.per_condition {
            let (source, source_index) = sources[k % sources.len()].clone();
            let mut s = CaseSpec {
                group: c.key.to_string(),
                fragments: c.counts[k % c.counts.len()],
                source,
                kind: MeshKind::Shell,
                line_noise: 0.3,
                bone_loss: 0.0,
                drop_fragment: false,
                mesh_noise: 0.1,
                annotation: AnnotationSpec::default(),
                voxel_size_mm: 0.6,
                point_spread_mm: 0.0,
                seed: args.seed + k as u64,
                params: base.clone(),
                found_lines: false,
                source_index,
            };
            (c.apply)(&mut s, k);
            if args.lines != Lines::Found {
                out.push(s.clone());
            }
            if args.lines != Lines::Clicked {
                // The same case (seed, fracture, poses, meshes) without its lines.
                s.group = format!("{}{FOUND_SUFFIX}", c.key);
                s.found_lines = true;
                out.push(s);
            }
        }
    }
    Ok(out)
}

/// The warnings of a group as a classifier of wrong results.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Alarms {
    /// Warned, and some fragment beyond 5 mm or 10 degrees.
    pub true_alarms: usize,
    /// Warned, and every fragment within 5 mm and 10 degrees.
    pub false_alarms: usize,
    /// Not warned, and some fragment beyond.
    pub misses: usize,
    /// Not warned and right.
    pub quiet_right: usize,
}

impl Alarms {
    fn add(&mut self, warned: bool, right: bool) {
        match (warned, right) {
            (true, false) => self.true_alarms += 1,
            (true, true) => self.false_alarms += 1,
            (false, false) => self.misses += 1,
            (false, true) => self.quiet_right += 1,
        }
    }
}

/// The figures of one condition.
#[derive(Debug, Clone, Serialize)]
pub struct ConditionSummary {
    /// Its key.
    pub key: String,
    /// Its name.
    pub name: String,
    /// Cases planned.
    pub cases: usize,
    /// Cases the generator could not make (not the engine's fault; left out of the rest).
    pub not_generated: usize,
    /// Cases where the engine returned an error (counted as not successful).
    pub engine_errors: usize,
    /// Cases scored within 5 mm and 10 degrees for every fragment.
    pub successes: usize,
    /// Median and maximum rotation error of the non-reference fragments, degrees.
    pub rotation_deg: (f64, f64),
    /// Median and maximum displacement of the non-reference fragments, mm.
    pub displacement_mm: (f64, f64),
    /// Median engine time, seconds.
    pub time_median_s: f64,
    /// Any warning (but the informational ones) as a classifier.
    pub any_warning: Alarms,
    /// Per warning code.
    pub per_code: BTreeMap<WarningCode, Alarms>,
    /// Fragments with a reported bound, and among them those whose true errors lie within it.
    pub bounded_fragments: usize,
    /// See `bounded_fragments`.
    pub covered_fragments: usize,
    /// Non-reference fragments scored.
    pub scored_fragments: usize,
    /// The distinct engine (and generation) error messages, with their counts.
    pub errors: BTreeMap<String, usize>,
}

/// Time and memory of the cases with a given number of fragments given to the engine.
#[derive(Debug, Clone, Serialize)]
pub struct SizeSummary {
    /// Fragments given to the engine.
    pub fragments: usize,
    /// Cases run (engine errors included).
    pub cases: usize,
    /// Median and maximum triangles per case.
    pub triangles: (f64, f64),
    /// Median and maximum engine time, seconds.
    pub time_s: (f64, f64),
    /// Median and maximum peak resident memory of the process during the run, MiB.
    pub peak_rss_mib: (f64, f64),
}

/// Everything `--conditions` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// The machine.
    pub machine: String,
    /// Wall time of the run, seconds.
    pub total_seconds: f64,
    /// The imperfection table (the clean baseline first).
    pub imperfections: Vec<ConditionSummary>,
    /// The mesh-kind table (the clean baseline is its shell row).
    pub kinds: Vec<ConditionSummary>,
    /// Over every case run, by fragments given.
    pub by_size: Vec<SizeSummary>,
    /// Whether the peak memory was reset before each run (else the peaks are cumulative).
    pub memory_per_run: bool,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::max)
}

fn med_max(mut v: Vec<f64>) -> (f64, f64) {
    let m = max(&v);
    (median(&mut v), m)
}

fn summarise_group(key: &str, name: &str, cases: &[&CaseResult]) -> ConditionSummary {
    let mut g = ConditionSummary {
        key: key.into(),
        name: name.into(),
        cases: cases.len(),
        not_generated: 0,
        engine_errors: 0,
        successes: 0,
        rotation_deg: (f64::NAN, f64::NAN),
        displacement_mm: (f64::NAN, f64::NAN),
        time_median_s: f64::NAN,
        any_warning: Alarms::default(),
        per_code: BTreeMap::new(),
        bounded_fragments: 0,
        covered_fragments: 0,
        scored_fragments: 0,
        errors: BTreeMap::new(),
    };
    let (mut rot, mut disp, mut times) = (Vec::new(), Vec::new(), Vec::new());
    let mut codes: Vec<WarningCode> = cases
        .iter()
        .flat_map(|c| c.warnings.iter().copied())
        .collect();
    codes.sort();
    codes.dedup();
    for c in cases {
        if let Some(e) = &c.error {
            *g.errors.entry(e.clone()).or_default() += 1;
        }
        if c.error.is_some() && !c.engine_error {
            if c.error
                .as_deref()
                .is_some_and(|e| e.starts_with("generation"))
            {
                g.not_generated += 1;
            } else {
                // Scoring failed on an engine result: the engine's answer was unusable.
                g.engine_errors += 1;
            }
            continue;
        }
        times.push(c.elapsed_ms / 1000.0);
        if c.engine_error {
            g.engine_errors += 1;
            continue;
        }
        let right = c.acceptable;
        g.successes += right as usize;
        let warned = c.warnings.iter().any(|w| !INFORMATIONAL.contains(w));
        g.any_warning.add(warned, right);
        for code in &codes {
            g.per_code
                .entry(*code)
                .or_default()
                .add(c.warnings.contains(code), right);
        }
        for f in &c.fragments {
            if f.role == Role::Shaft {
                continue;
            }
            g.scored_fragments += 1;
            rot.push(f.rotation_deg);
            disp.push(f.displacement_mm);
            if let Some(b) = c.bounds.as_ref().and_then(|b| b.get(&f.id)) {
                g.bounded_fragments += 1;
                let ok_r = b.rotation_deg.is_none_or(|r| f.rotation_deg <= r);
                let ok_d = b.displacement_mm.is_none_or(|d| f.displacement_mm <= d);
                g.covered_fragments += (ok_r && ok_d) as usize;
            }
        }
    }
    g.rotation_deg = med_max(rot);
    g.displacement_mm = med_max(disp);
    g.time_median_s = median(&mut times);
    g
}

/// Groups the results of a conditions run into its tables.
pub fn summarise(results: &[CaseResult], total_seconds: f64, machine: &str) -> Summary {
    let of = |key: &str| -> Vec<&CaseResult> {
        results.iter().filter(|r| r.spec.group == key).collect()
    };
    let mut imperfections = Vec::new();
    let mut kinds = Vec::new();
    for c in CONDITIONS {
        // Each row as clicked, then the same cases with the lines found by the engine.
        let found_key = format!("{}{FOUND_SUFFIX}", c.key);
        let found_name = format!("{}, lines found by the engine", c.name);
        for (key, name) in [(c.key, c.name), (found_key.as_str(), found_name.as_str())] {
            let v = of(key);
            if v.is_empty() {
                continue;
            }
            match c.table {
                Table::Imperfection => imperfections.push(summarise_group(key, name, &v)),
                Table::Kind => kinds.push(summarise_group(key, name, &v)),
            }
            if c.key == "clean" {
                let baseline = if key == c.key {
                    "shell (the clean baseline)".to_string()
                } else {
                    "shell (the clean baseline), lines found by the engine".to_string()
                };
                kinds.push(summarise_group(key, &baseline, &v));
            }
        }
    }
    let mut sizes: Vec<usize> = results
        .iter()
        .filter(|r| r.fragments_given > 0 && (r.error.is_none() || r.engine_error))
        .map(|r| r.fragments_given)
        .collect();
    sizes.sort_unstable();
    sizes.dedup();
    let by_size = sizes
        .iter()
        .map(|&n| {
            let v: Vec<&CaseResult> = results
                .iter()
                .filter(|r| r.fragments_given == n && (r.error.is_none() || r.engine_error))
                .collect();
            SizeSummary {
                fragments: n,
                cases: v.len(),
                triangles: med_max(v.iter().map(|r| r.triangles as f64).collect()),
                time_s: med_max(v.iter().map(|r| r.elapsed_ms / 1000.0).collect()),
                peak_rss_mib: med_max(v.iter().filter_map(|r| r.peak_rss_mib).collect()),
            }
        })
        .collect();
    Summary {
        machine: machine.into(),
        total_seconds,
        imperfections,
        kinds,
        by_size,
        memory_per_run: crate::memory::resets_work(),
    }
}

fn frac(a: usize, n: usize) -> String {
    if n == 0 {
        "-".into()
    } else {
        format!("{a}/{n} ({:.0} %)", 100.0 * a as f64 / n as f64)
    }
}

fn num(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{x:.digits$}")
    } else {
        "-".into()
    }
}

const HEAD: &str = "| condition | cases | within 5 mm and 10° | engine errors | rotation median / max (°) | displacement median / max (mm) | time median (s) | any warning: true alarms / false alarms / misses | bound coverage |\n|---|---|---|---|---|---|---|---|---|\n";

fn row(g: &ConditionSummary) -> String {
    let ran = g.cases - g.not_generated;
    let coverage = if g.bounded_fragments == 0 {
        "n/a".to_string()
    } else {
        format!(
            "{}; {} of {} fragments bounded",
            frac(g.covered_fragments, g.bounded_fragments),
            g.bounded_fragments,
            g.scored_fragments
        )
    };
    let not_gen = if g.not_generated > 0 {
        format!(" ({} not generated)", g.not_generated)
    } else {
        String::new()
    };
    format!(
        "| {} | {ran}{not_gen} | {} | {} | {} / {} | {} / {} | {} | {} / {} / {} | {coverage} |\n",
        g.name,
        frac(g.successes, ran),
        g.engine_errors,
        num(g.rotation_deg.0, 2),
        num(g.rotation_deg.1, 1),
        num(g.displacement_mm.0, 2),
        num(g.displacement_mm.1, 1),
        num(g.time_median_s, 2),
        g.any_warning.true_alarms,
        g.any_warning.false_alarms,
        g.any_warning.misses,
    )
}

/// The conditions report as markdown.
pub fn markdown(s: &Summary, command: &str) -> String {
    let mut o = format!(
        "Command: `{command}`  \nMachine: {}; whole run {:.0} s. Errors are of each non-reference fragment relative to the shaft, over the best-ranked solution; a case succeeds when every fragment given is within 5 mm (mean displacement) and 10°. An engine error counts as no success and is left out of the warning columns. Warnings: a true alarm is a warning on a result with any fragment beyond 5 mm or 10°, a false alarm one on a correct result, a miss a wrong result without any warning (informational codes: {}). Bound coverage: the fraction of fragments whose true errors lie within the best solution's reported per-fragment bound (n/a: the results carry none).\n\n",
        s.machine,
        s.total_seconds,
        INFORMATIONAL
            .iter()
            .map(|c| c.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    if !s.imperfections.is_empty() {
        o.push_str("### By condition\n\n");
        o.push_str(HEAD);
        for g in &s.imperfections {
            o.push_str(&row(g));
        }
    }
    if !s.kinds.is_empty() {
        o.push_str("\n### By mesh kind\n\n");
        o.push_str(HEAD);
        for g in &s.kinds {
            o.push_str(&row(g));
        }
    }
    let all: Vec<&ConditionSummary> = s
        .imperfections
        .iter()
        .chain(s.kinds.iter().filter(|g| g.key != "clean"))
        .collect();
    warnings_by_code(&mut o, &all);
    errors_section(&mut o, s);
    if !s.by_size.is_empty() {
        size_section(&mut o, s);
    }
    o
}

/// Each warning code as a classifier, per condition (`all`: every row once, the kinds'
/// clean baseline left out) and over all of them; nothing when no code fired.
fn warnings_by_code(o: &mut String, all: &[&ConditionSummary]) {
    let mut codes: Vec<WarningCode> = all
        .iter()
        .flat_map(|g| g.per_code.keys().copied())
        .collect();
    // Columns in the codes' alphabetical order, as they are written.
    codes.sort_by_key(|c| c.as_str());
    codes.dedup();
    if codes.is_empty() {
        return;
    }
    o.push_str("\n### Warnings by code (true alarms / false alarms / misses per condition)\n\n| condition |");
    for c in &codes {
        o.push_str(&format!(" `{c}` |"));
    }
    o.push_str("\n|---|");
    for _ in &codes {
        o.push_str("---|");
    }
    o.push('\n');
    let mut totals: Vec<Alarms> = vec![Alarms::default(); codes.len()];
    for g in all {
        o.push_str(&format!("| {} |", g.name));
        for (i, c) in codes.iter().enumerate() {
            match g.per_code.get(c) {
                Some(a) => {
                    o.push_str(&format!(
                        " {} / {} / {} |",
                        a.true_alarms, a.false_alarms, a.misses
                    ));
                    totals[i].true_alarms += a.true_alarms;
                    totals[i].false_alarms += a.false_alarms;
                    totals[i].misses += a.misses;
                    totals[i].quiet_right += a.quiet_right;
                }
                None => {
                    // Never fired in this condition: every wrong result is a miss.
                    let wrong = g.any_warning.true_alarms + g.any_warning.misses;
                    let right = g.any_warning.false_alarms + g.any_warning.quiet_right;
                    o.push_str(&format!(" 0 / 0 / {wrong} |"));
                    totals[i].misses += wrong;
                    totals[i].quiet_right += right;
                }
            }
        }
        o.push('\n');
    }
    o.push_str("| **all** |");
    for t in &totals {
        let wrong = t.true_alarms + t.misses;
        let right = t.false_alarms + t.quiet_right;
        o.push_str(&format!(
            " {} / {} / {} (fires on {} of wrong, {} of right) |",
            t.true_alarms,
            t.false_alarms,
            t.misses,
            frac(t.true_alarms, wrong),
            frac(t.false_alarms, right)
        ));
    }
    o.push('\n');
}

/// The distinct error messages per condition with their counts (the kinds' clean baseline
/// left out, its errors being the imperfection table's); nothing when there were none.
fn errors_section(o: &mut String, s: &Summary) {
    let errors: Vec<(&str, &String, &usize)> = s
        .imperfections
        .iter()
        .chain(s.kinds.iter().filter(|g| g.key != "clean"))
        .flat_map(|g| g.errors.iter().map(move |(e, n)| (g.name.as_str(), e, n)))
        .collect();
    if !errors.is_empty() {
        o.push_str("\n### Errors\n\n| condition | cases | error |\n|---|---|---|\n");
        for (name, e, n) in errors {
            o.push_str(&format!("| {name} | {n} | {} |\n", e.replace('|', "/")));
        }
    }
}

/// Time and peak memory by fragments given, over every case run.
fn size_section(o: &mut String, s: &Summary) {
    o.push_str(&format!(
        "\n### Time and memory by fragment count (every case above)\n\nPeak memory: the process's resident high-water mark during the engine run (`VmHWM`{}), the generator's bone and case included.\n\n| fragments given | cases | triangles median / max | time median / max (s) | peak memory median / max (MiB) |\n|---|---|---|---|---|\n",
        if s.memory_per_run {
            ", reset before each run"
        } else {
            "; could not be reset, so cumulative"
        }
    ));
    for z in &s.by_size {
        o.push_str(&format!(
            "| {} | {} | {} / {} | {} / {} | {} / {} |\n",
            z.fragments,
            z.cases,
            num(z.triangles.0, 0),
            num(z.triangles.1, 0),
            num(z.time_s.0, 2),
            num(z.time_s.1, 2),
            num(z.peak_rss_mib.0, 0),
            num(z.peak_rss_mib.1, 0)
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use boneset_synth::score::FragmentScore;
    use serde_json::json;

    #[test]
    fn bounds_are_read_whatever_their_field_names_and_absent_when_none() {
        let v = json!({"rank": 1, "uncertainty": {
            "head": {"rotation_deg": 4.0, "translation_mm": 2.5},
            "gt": {"angle_deg": 7.0},
            "lt": "not an object"
        }});
        let b = bounds_from_value(&v).unwrap();
        assert_eq!(b["head"].rotation_deg, Some(4.0));
        assert_eq!(b["head"].displacement_mm, Some(2.5));
        assert_eq!(b["gt"].rotation_deg, Some(7.0));
        assert_eq!(b["gt"].displacement_mm, None);
        assert!(!b.contains_key("lt"));
        assert!(bounds_from_value(&json!({"rank": 1})).is_none());
        assert!(bounds_from_value(&json!({"uncertainty": {}})).is_none());
    }

    fn case(
        acceptable: bool,
        warnings: &[WarningCode],
        rot: f64,
        bound: Option<f64>,
    ) -> CaseResult {
        let spec = CaseSpec {
            group: "x".into(),
            fragments: 2,
            source: "phantom".into(),
            kind: MeshKind::Shell,
            line_noise: 0.3,
            bone_loss: 0.0,
            drop_fragment: false,
            mesh_noise: 0.1,
            annotation: AnnotationSpec::default(),
            voxel_size_mm: 0.6,
            point_spread_mm: 0.0,
            seed: 1,
            params: json!({}),
            found_lines: false,
            source_index: None,
        };
        let frag = |id: &str, role: Role, r: f64| FragmentScore {
            id: id.into(),
            role,
            rotation_deg: r,
            displacement_mm: 1.0,
            distance_mean_mm: 0.0,
            distance_sd_mm: 0.0,
            acceptable: r < 10.0,
        };
        CaseResult {
            spec,
            elapsed_ms: 1000.0,
            error: None,
            fragments: vec![
                frag("shaft", Role::Shaft, 0.0),
                frag("head", Role::Head, rot),
            ],
            acceptable,
            frem: 0.5,
            warnings: warnings.to_vec(),
            engine_error: false,
            fragments_given: 2,
            triangles: 1000,
            peak_rss_mib: Some(50.0),
            bounds: bound.map(|b| {
                BTreeMap::from([(
                    "head".to_string(),
                    Bound {
                        rotation_deg: Some(b),
                        displacement_mm: Some(2.0),
                    },
                )])
            }),
            contacts: Vec::new(),
            bone_loss: Default::default(),
        }
    }

    #[test]
    fn warnings_are_scored_as_a_classifier_and_bounds_by_coverage() {
        let mut err = case(false, &[], 0.0, None);
        err.error = Some("engine: no match".into());
        err.engine_error = true;
        let cases = [
            case(false, &[WarningCode::AmbiguousSolution], 30.0, Some(40.0)), // true alarm, covered
            case(true, &[WarningCode::LowMargin], 2.0, Some(1.0)), // false alarm, not covered
            case(false, &[WarningCode::RoleInferred], 20.0, None), // miss (informational)
            case(true, &[], 1.0, Some(3.0)),                       // quiet, right, covered
            err,
        ];
        let refs: Vec<&CaseResult> = cases.iter().collect();
        let g = summarise_group("x", "x", &refs);
        assert_eq!(g.cases, 5);
        assert_eq!(g.engine_errors, 1);
        assert_eq!(g.successes, 2);
        let a = &g.any_warning;
        assert_eq!(
            (a.true_alarms, a.false_alarms, a.misses, a.quiet_right),
            (1, 1, 1, 1)
        );
        let amb = &g.per_code[&WarningCode::AmbiguousSolution];
        assert_eq!((amb.true_alarms, amb.false_alarms, amb.misses), (1, 0, 1));
        assert_eq!(g.per_code[&WarningCode::RoleInferred].true_alarms, 1);
        assert_eq!((g.bounded_fragments, g.covered_fragments), (3, 2));
        assert_eq!(g.scored_fragments, 4);
        assert_eq!(g.errors["engine: no match"], 1);
        assert_eq!(g.rotation_deg.1, 30.0);
        let md = markdown(
            &Summary {
                machine: "m".into(),
                total_seconds: 1.0,
                imperfections: vec![g],
                kinds: vec![],
                by_size: vec![],
                memory_per_run: true,
            },
            "cmd",
        );
        assert!(md.contains("| x | 5 | 2/5 (40 %) | 1 |"), "{md}");
        assert!(md.contains("2/3 (67 %); 3 of 4 fragments bounded"), "{md}");
        assert!(md.contains("1 / 1 / 1"), "{md}");
    }

    #[test]
    fn every_condition_is_planned_with_paired_seeds_and_selected_by_key() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            eval: EvalArgs,
        }
        let args =
            Cli::parse_from(["x", "--conditions", "--per-condition", "4", "--seed", "7"]).eval;
        let p = plan(&args, &["bone.stl".into()], &json!({})).unwrap();
        assert_eq!(p.len(), 4 * CONDITIONS.len());
        for c in CONDITIONS {
            let v: Vec<&CaseSpec> = p.iter().filter(|s| s.group == c.key).collect();
            assert_eq!(v.len(), 4);
            assert_eq!(v.iter().map(|s| s.seed).collect::<Vec<_>>(), [7, 8, 9, 10]);
            assert_eq!(v[1].source, "bone.stl");
            assert!(v.iter().all(|s| c.counts.contains(&s.fragments)));
        }
        let lost: Vec<&CaseSpec> = p.iter().filter(|s| s.group == "lost").collect();
        assert!(lost.iter().all(|s| s.drop_fragment && s.fragments >= 3));
        let solid: Vec<&CaseSpec> = p.iter().filter(|s| s.group == "kind_solid").collect();
        assert!(solid.iter().all(|s| s.kind == MeshKind::Solid));
        let args = Cli::parse_from(["x", "--conditions", "--only", "gaps,solid"]).eval;
        let p = plan(&args, &[], &json!({})).unwrap();
        let mut keys: Vec<&str> = p.iter().map(|s| s.group.as_str()).collect();
        keys.dedup();
        assert_eq!(keys, ["gaps", "kind_solid"]);
        let args = Cli::parse_from(["x", "--conditions", "--only", "nothing"]).eval;
        assert!(plan(&args, &[], &json!({})).is_err());
        let args = Cli::parse_from(["x", "--conditions", "--no-phantom"]).eval;
        assert!(plan(&args, &[], &json!({})).is_err());
    }
}
