//! `boneset eval --conditions --floors FILE`: the conditions table against floors written in
//! the repository (`crates/eval/floors.json`), for CI.
//!
//! Per row: at least `min_successes` cases within 5 mm and 10 degrees, and at most
//! `max_misses` wrong results without any warning (a silent wrong pose is the worst output
//! the engine has). Never time. Floors hold only for the inputs they were measured on: the
//! file names the cases per condition, the seed, whether the phantom is broken, and every
//! source mesh by its SHA-256; a run with other inputs, other parameters or without some
//! row is refused instead of compared (a table of other meshes is not a regression).

use crate::conditions::{ConditionSummary, Summary};
use crate::inputs::Inputs;
use crate::EvalArgs;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// One row's floor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Floor {
    /// Cases within the clinical cut-off, at least.
    pub min_successes: usize,
    /// Wrong results with no warning (informational codes aside), at most.
    pub max_misses: usize,
}

/// A source mesh the floors were measured on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FloorSource {
    /// File name.
    pub file: String,
    /// SHA-256, lowercase hex.
    pub sha256: String,
}

/// The floors file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Floors {
    /// What the file is (free text, for the reader).
    #[serde(default)]
    pub about: Vec<String>,
    /// `--per-condition` of the run they hold for.
    pub per_condition: usize,
    /// `--seed`.
    pub seed: u64,
    /// Whether the phantom is broken too.
    pub phantom: bool,
    /// The `--source` meshes, in order.
    pub sources: Vec<FloorSource>,
    /// By condition key.
    pub rows: BTreeMap<String, Floor>,
}

impl Floors {
    /// Read a floors file.
    pub fn read(path: &std::path::Path) -> Result<Floors, String> {
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        serde_json::from_slice(&bytes).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// The outcome of a floor check.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Check {
    /// Why the run cannot be compared with the floors (other inputs), if so.
    pub refused: Vec<String>,
    /// Rows below their floor (or without one, or missing).
    pub violations: Vec<String>,
    /// Rows checked.
    pub rows_checked: usize,
}

impl Check {
    /// Nothing refused, nothing violated.
    pub fn passed(&self) -> bool {
        self.refused.is_empty() && self.violations.is_empty()
    }

    /// A markdown section saying what was checked and what failed.
    pub fn markdown(&self) -> String {
        let mut o = String::from("\n### Floors (crates/eval/floors.json)\n\n");
        if self.passed() {
            o.push_str(&format!(
                "All {} rows at or above their floors (successes, warning misses).\n",
                self.rows_checked
            ));
        }
        for r in &self.refused {
            o.push_str(&format!("- not comparable: {r}\n"));
        }
        for v in &self.violations {
            o.push_str(&format!("- BELOW FLOOR: {v}\n"));
        }
        o
    }
}

/// Compare a conditions run (its arguments, inputs and summary) with the floors.
pub fn check(floors: &Floors, args: &EvalArgs, inputs: &Inputs, summary: &Summary) -> Check {
    let mut c = Check {
        refused: refusals(floors, args, inputs),
        ..Check::default()
    };
    if !c.refused.is_empty() {
        return c;
    }
    compare_rows(floors, summary, &mut c);
    c
}

/// Why the run's inputs (arguments, phantom, source meshes) are not the ones the floors were
/// measured on: a table of other inputs is not compared at all.
fn refusals(floors: &Floors, args: &EvalArgs, inputs: &Inputs) -> Vec<String> {
    let mut refused = Vec::new();
    if args.per_condition != floors.per_condition {
        refused.push(format!(
            "--per-condition {} (the floors are for {})",
            args.per_condition, floors.per_condition
        ));
    }
    if args.seed != floors.seed {
        refused.push(format!(
            "--seed {} (the floors are for {})",
            args.seed, floors.seed
        ));
    }
    if args.params.is_some() {
        refused.push("--params given (the floors are for the default parameters)".into());
    }
    if !args.only.is_empty() {
        refused.push("--only given (the floors are for the whole suite)".into());
    }
    if inputs.phantom != floors.phantom {
        refused.push(format!(
            "the phantom is {}broken (the floors are for a run that {}breaks it)",
            if inputs.phantom { "" } else { "not " },
            if floors.phantom { "" } else { "never " }
        ));
    }
    let run: Vec<(&str, &str)> = inputs
        .sources
        .iter()
        .map(|s| (s.file.as_str(), s.sha256.as_str()))
        .collect();
    let want: Vec<(&str, &str)> = floors
        .sources
        .iter()
        .map(|s| (s.file.as_str(), s.sha256.as_str()))
        .collect();
    if run != want {
        let show = |v: &[(&str, &str)]| {
            if v.is_empty() {
                "none".to_string()
            } else {
                v.iter()
                    .map(|(f, h)| format!("{f} ({})", &h[..12.min(h.len())]))
                    .collect::<Vec<_>>()
                    .join(", ")
            }
        };
        refused.push(format!(
            "source meshes {} (the floors are for {})",
            show(&run),
            show(&want)
        ));
    }
    refused
}

/// Every floored row against its floor, and every row run against the floors file: a row
/// below its floor, a floor whose row was not run and a row run without a floor all fail.
fn compare_rows(floors: &Floors, summary: &Summary, c: &mut Check) {
    // The clean baseline is in both tables: one row.
    let mut rows: BTreeMap<&str, &ConditionSummary> = BTreeMap::new();
    for g in summary.imperfections.iter().chain(&summary.kinds) {
        rows.entry(g.key.as_str()).or_insert(g);
    }
    for (key, floor) in &floors.rows {
        let Some(g) = rows.get(key.as_str()) else {
            c.violations
                .push(format!("`{key}` has a floor but was not run"));
            continue;
        };
        c.rows_checked += 1;
        if g.successes < floor.min_successes {
            c.violations.push(format!(
                "`{key}` ({}): {} of {} cases within 5 mm and 10 degrees, floor {}",
                g.name, g.successes, g.cases, floor.min_successes
            ));
        }
        if g.any_warning.misses > floor.max_misses {
            c.violations.push(format!(
                "`{key}` ({}): {} wrong results without a warning, at most {} allowed",
                g.name, g.any_warning.misses, floor.max_misses
            ));
        }
    }
    for key in rows.keys() {
        if !floors.rows.contains_key(*key) {
            c.violations.push(format!(
                "`{key}` was run but has no floor: add one to the floors file"
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conditions::Alarms;
    use crate::inputs::SourceInput;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        eval: EvalArgs,
    }

    /// The run of the floors (10 per condition) with `extra`, which may set another count.
    fn args(extra: &[&str]) -> EvalArgs {
        let mut v = vec!["x", "--conditions"];
        if !extra.contains(&"--per-condition") {
            v.extend_from_slice(&["--per-condition", "10"]);
        }
        v.extend_from_slice(extra);
        Cli::parse_from(v).eval
    }

    fn row(key: &str, successes: usize, misses: usize) -> ConditionSummary {
        ConditionSummary {
            key: key.into(),
            name: format!("row {key}"),
            cases: 10,
            not_generated: 0,
            engine_errors: 0,
            successes,
            rotation_deg: (1.0, 2.0),
            displacement_mm: (0.5, 1.0),
            time_median_s: 0.2,
            any_warning: Alarms {
                misses,
                ..Alarms::default()
            },
            per_code: BTreeMap::new(),
            bounded_fragments: 0,
            covered_fragments: 0,
            scored_fragments: 0,
            errors: BTreeMap::new(),
        }
    }

    fn summary(rows: Vec<ConditionSummary>) -> Summary {
        Summary {
            machine: "m".into(),
            total_seconds: 1.0,
            imperfections: rows.clone(),
            kinds: rows.into_iter().filter(|r| r.key == "clean").collect(),
            by_size: vec![],
            memory_per_run: true,
        }
    }

    fn inputs(sha: &str) -> Inputs {
        Inputs {
            commit: "c".into(),
            phantom: true,
            sources: vec![SourceInput {
                file: "bone.stl".into(),
                path: "../bone.stl".into(),
                bytes: 3,
                sha256: sha.into(),
            }],
        }
    }

    fn floors() -> Floors {
        Floors {
            about: vec![],
            per_condition: 10,
            seed: 1,
            phantom: true,
            sources: vec![FloorSource {
                file: "bone.stl".into(),
                sha256: "aa".into(),
            }],
            rows: BTreeMap::from([
                (
                    "clean".to_string(),
                    Floor {
                        min_successes: 10,
                        max_misses: 0,
                    },
                ),
                (
                    "multi".to_string(),
                    Floor {
                        min_successes: 9,
                        max_misses: 0,
                    },
                ),
            ]),
        }
    }

    #[test]
    fn rows_at_their_floors_pass_and_one_below_fails() {
        let f = floors();
        let ok = check(
            &f,
            &args(&[]),
            &inputs("aa"),
            &summary(vec![row("clean", 10, 0), row("multi", 9, 0)]),
        );
        assert!(ok.passed(), "{ok:?}");
        assert_eq!(ok.rows_checked, 2);
        assert!(ok.markdown().contains("All 2 rows"));

        let low = check(
            &f,
            &args(&[]),
            &inputs("aa"),
            &summary(vec![row("clean", 10, 0), row("multi", 8, 0)]),
        );
        assert!(!low.passed());
        assert_eq!(low.violations.len(), 1);
        assert!(low.violations[0].contains("`multi`") && low.violations[0].contains("floor 9"));

        // A wrong result without a warning fails even when the successes hold.
        let silent = check(
            &f,
            &args(&[]),
            &inputs("aa"),
            &summary(vec![row("clean", 10, 0), row("multi", 9, 1)]),
        );
        assert_eq!(silent.violations.len(), 1, "{silent:?}");
        assert!(silent.violations[0].contains("without a warning"));
        assert!(silent.markdown().contains("BELOW FLOOR"));
    }

    #[test]
    fn missing_and_unfloored_rows_fail() {
        let c = check(
            &floors(),
            &args(&[]),
            &inputs("aa"),
            &summary(vec![row("clean", 10, 0), row("gaps", 10, 0)]),
        );
        assert_eq!(c.violations.len(), 2, "{c:?}");
        assert!(c
            .violations
            .iter()
            .any(|v| v.contains("`multi` has a floor but")));
        assert!(c
            .violations
            .iter()
            .any(|v| v.contains("`gaps` was run but has no floor")));
    }

    #[test]
    fn other_inputs_are_refused_not_compared() {
        let rows = || summary(vec![row("clean", 10, 0), row("multi", 9, 0)]);
        let f = floors();
        // Another mesh under the same name (its checksum differs).
        let c = check(&f, &args(&[]), &inputs("bb"), &rows());
        assert!(!c.passed() && c.violations.is_empty(), "{c:?}");
        assert!(c.refused[0].contains("source meshes"));
        // The phantom alone: the run that once seemed to differ by machine.
        let mut none = inputs("aa");
        none.sources.clear();
        let c = check(&f, &args(&[]), &none, &rows());
        assert!(c.refused[0].contains("none"), "{c:?}");
        for extra in [
            &["--seed", "2"][..],
            &["--only", "multi"],
            &["--params", "{}"],
            &["--per-condition", "5"],
        ] {
            let c = check(&f, &args(extra), &inputs("aa"), &rows());
            assert_eq!(c.refused.len(), 1, "{extra:?}: {c:?}");
        }
        let mut no_phantom = inputs("aa");
        no_phantom.phantom = false;
        assert!(!check(&f, &args(&[]), &no_phantom, &rows()).passed());
    }

    #[test]
    fn the_floors_file_of_the_repository_reads_and_covers_every_condition() {
        let f = Floors::read(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("floors.json"))
            .expect("crates/eval/floors.json reads");
        let keys: Vec<&str> = crate::conditions::keys().collect();
        let floored: Vec<&str> = f.rows.keys().map(|k| k.as_str()).collect();
        let mut sorted = keys.clone();
        sorted.sort_unstable();
        assert_eq!(floored, sorted, "one floor per condition key");
        for (k, r) in &f.rows {
            assert!(r.min_successes <= f.per_condition, "{k}");
        }
        assert_eq!(f.sources.len(), 2);
        assert!(f.sources.iter().all(|s| s.sha256.len() == 64));
    }
}
