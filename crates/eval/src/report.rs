//! Tables of an evaluation run, as data (JSON) and as markdown.

use super::CaseResult;
use boneset_engine::Role;
use serde::Serialize;

/// Aggregate figures of a group of cases.
#[derive(Debug, Clone, Serialize)]
pub struct GroupSummary {
    /// Group name (fragment count, condition, variant).
    pub name: String,
    /// Cases run.
    pub cases: usize,
    /// Cases that failed to generate or reconstruct.
    pub failed: usize,
    /// Cases with every fragment within 5 mm and 10 degrees.
    pub acceptable: usize,
    /// Median and maximum rotation error over non-reference fragments, degrees.
    pub rotation_median_deg: f64,
    /// See `rotation_median_deg`.
    pub rotation_max_deg: f64,
    /// Median and maximum mean displacement over non-reference fragments, mm.
    pub displacement_median_mm: f64,
    /// See `displacement_median_mm`.
    pub displacement_max_mm: f64,
    /// The paper's distance measure for head fragments: mean and SD, mm.
    pub head_distance: (f64, f64),
    /// The same for intermediate fragments (neither head nor shaft).
    pub intermediate_distance: (f64, f64),
    /// Median and maximum engine wall time, seconds.
    pub time_median_s: f64,
    /// See `time_median_s`.
    pub time_max_s: f64,
    /// Cases where an incompleteness warning fired.
    pub incomplete_warned: usize,
    /// Cases where it was right (fired with a fragment missing, silent without).
    pub incomplete_right: usize,
    /// Cases where the ambiguity warning fired.
    pub ambiguity_warned: usize,
    /// Cases where it was right (fired on a wrong best solution, silent on a right one).
    pub ambiguity_right: usize,
}

/// Everything a run reports.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// The machine it ran on.
    pub machine: String,
    /// Wall time of the whole run, seconds.
    pub total_seconds: f64,
    /// Main suite by fragment count.
    pub by_count: Vec<GroupSummary>,
    /// Main suite by mesh kind and source.
    pub by_kind: Vec<GroupSummary>,
    /// The main suite as a whole.
    pub main: Option<GroupSummary>,
    /// Sweeps and conditions.
    pub conditions: Vec<GroupSummary>,
    /// Ablation variants.
    pub ablation: Vec<GroupSummary>,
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
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::max)
}

/// Pooled mean and SD of per-fragment (mean, SD) pairs, each fragment weighted equally.
fn pooled(parts: &[(f64, f64)]) -> (f64, f64) {
    if parts.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = parts.len() as f64;
    let m = parts.iter().map(|p| p.0).sum::<f64>() / n;
    let var = parts
        .iter()
        .map(|p| p.1 * p.1 + (p.0 - m).powi(2))
        .sum::<f64>()
        / n;
    (m, var.sqrt())
}

/// Aggregate `cases` under `name`.
pub fn group(name: &str, cases: &[&CaseResult]) -> GroupSummary {
    let mut rot = Vec::new();
    let mut disp = Vec::new();
    let mut head = Vec::new();
    let mut inter = Vec::new();
    let mut times = Vec::new();
    let mut g = GroupSummary {
        name: name.to_string(),
        cases: cases.len(),
        failed: 0,
        acceptable: 0,
        rotation_median_deg: 0.0,
        rotation_max_deg: 0.0,
        displacement_median_mm: 0.0,
        displacement_max_mm: 0.0,
        head_distance: (0.0, 0.0),
        intermediate_distance: (0.0, 0.0),
        time_median_s: 0.0,
        time_max_s: 0.0,
        incomplete_warned: 0,
        incomplete_right: 0,
        ambiguity_warned: 0,
        ambiguity_right: 0,
    };
    for c in cases {
        if c.error.is_some() {
            g.failed += 1;
            continue;
        }
        times.push(c.elapsed_ms / 1000.0);
        g.acceptable += c.acceptable as usize;
        for f in &c.fragments {
            if f.role == Role::Shaft || (f.rotation_deg == 0.0 && f.displacement_mm == 0.0) {
                continue;
            }
            rot.push(f.rotation_deg);
            disp.push(f.displacement_mm);
            if f.role == Role::Head {
                head.push((f.distance_mean_mm, f.distance_sd_mm));
            } else {
                inter.push((f.distance_mean_mm, f.distance_sd_mm));
            }
        }
        let inc = c.incomplete_warned();
        g.incomplete_warned += inc as usize;
        g.incomplete_right += (inc == c.spec.drop_fragment) as usize;
        let amb = c.ambiguity_warned();
        g.ambiguity_warned += amb as usize;
        g.ambiguity_right += (amb != c.acceptable) as usize;
    }
    g.rotation_max_deg = max(&rot);
    g.rotation_median_deg = median(&mut rot);
    g.displacement_max_mm = max(&disp);
    g.displacement_median_mm = median(&mut disp);
    g.head_distance = pooled(&head);
    g.intermediate_distance = pooled(&inter);
    g.time_max_s = max(&times);
    g.time_median_s = median(&mut times);
    g
}

/// Group the results into the report's tables.
pub fn summarise(results: &[CaseResult], total_seconds: f64, machine: &str) -> Summary {
    let main: Vec<&CaseResult> = results.iter().filter(|r| r.spec.group == "main").collect();
    let mut counts: Vec<usize> = main.iter().map(|r| r.spec.fragments).collect();
    counts.sort_unstable();
    counts.dedup();
    let by_count = counts
        .iter()
        .map(|&n| {
            let v: Vec<&CaseResult> = main
                .iter()
                .copied()
                .filter(|r| r.spec.fragments == n)
                .collect();
            group(&format!("{n} fragments"), &v)
        })
        .collect();
    let mut kinds: Vec<String> = main
        .iter()
        .map(|r| format!("{:?}, {}", r.spec.kind, r.spec.source))
        .collect();
    kinds.sort();
    kinds.dedup();
    let by_kind = kinds
        .iter()
        .map(|k| {
            let v: Vec<&CaseResult> = main
                .iter()
                .copied()
                .filter(|r| &format!("{:?}, {}", r.spec.kind, r.spec.source) == k)
                .collect();
            group(k, &v)
        })
        .collect();
    let mut names: Vec<String> = Vec::new();
    for r in results {
        if r.spec.group != "main" && !names.contains(&r.spec.group) {
            names.push(r.spec.group.clone());
        }
    }
    let mut conditions = Vec::new();
    let mut ablation = Vec::new();
    for n in names {
        let v: Vec<&CaseResult> = results.iter().filter(|r| r.spec.group == n).collect();
        if let Some(variant) = n.strip_prefix("ablation: ") {
            ablation.push(group(variant, &v));
        } else {
            conditions.push(group(&n, &v));
        }
    }
    Summary {
        machine: machine.to_string(),
        total_seconds,
        by_count,
        by_kind,
        main: (!main.is_empty()).then(|| group("all", &main)),
        conditions,
        ablation,
    }
}

fn pct(a: usize, n: usize) -> String {
    if n == 0 {
        "-".into()
    } else {
        format!("{a}/{n} ({:.0} %)", 100.0 * a as f64 / n as f64)
    }
}

fn accuracy_row(g: &GroupSummary) -> String {
    format!(
        "| {} | {} | {} | {:.2} / {:.2} | {:.2} / {:.2} | {:.2} / {:.2} |",
        g.name,
        g.cases - g.failed,
        pct(g.acceptable, g.cases),
        g.rotation_median_deg,
        g.rotation_max_deg,
        g.displacement_median_mm,
        g.displacement_max_mm,
        g.time_median_s,
        g.time_max_s
    )
}

const ACCURACY_HEAD: &str = "| group | cases | within 5 mm and 10° | rotation error median / max (°) | displacement median / max (mm) | time median / max (s) |\n|---|---|---|---|---|---|";

/// The report as markdown.
pub fn markdown(s: &Summary, command: &str) -> String {
    let mut o = String::new();
    o.push_str(&format!(
        "Command: `{command}`  \nMachine: {}; whole run {:.0} s. Errors are of each non-reference fragment relative to the reference fragment (shaft), over the best-ranked solution.\n\n",
        s.machine, s.total_seconds
    ));
    by_count_section(&mut o, s);
    distance_section(&mut o, s);
    o.push_str("### By mesh kind and source\n\n");
    o.push_str(ACCURACY_HEAD);
    o.push('\n');
    for g in &s.by_kind {
        o.push_str(&accuracy_row(g));
        o.push('\n');
    }
    if !s.conditions.is_empty() {
        conditions_section(&mut o, s);
    }
    if let Some(m) = &s.main {
        o.push_str(&format!(
            "\nWarnings on the main suite (all fragments present): incompleteness fired in {} of {} cases (right in {}), ambiguity fired in {} (right in {}).\n",
            m.incomplete_warned, m.cases, m.incomplete_right, m.ambiguity_warned, m.ambiguity_right
        ));
    }
    if !s.ablation.is_empty() {
        o.push_str(
            "\n### Ablation: each departure from the paper switched back (3-4 fragments)\n\n",
        );
        o.push_str(ACCURACY_HEAD);
        o.push('\n');
        for g in &s.ablation {
            o.push_str(&accuracy_row(g));
            o.push('\n');
        }
    }
    o
}

/// The main table by fragment count, with the paper's run times beside boneset's.
fn by_count_section(o: &mut String, s: &Summary) {
    o.push_str("### Accuracy and time by fragment count\n\n");
    o.push_str(ACCURACY_HEAD);
    o.push('\n');
    let paper_time = |n: &str| match n {
        "3 fragments" => "121 s",
        "4 fragments" => "4220 s",
        "5 fragments" => "11 322 s",
        _ => "-",
    };
    for g in &s.by_count {
        o.push_str(&accuracy_row(g));
        o.push('\n');
    }
    if let Some(m) = &s.main {
        o.push_str(&accuracy_row(m));
        o.push('\n');
    }
    o.push_str("\nPaper's MATLAB run times (Table 4): ");
    o.push_str(
        &s.by_count
            .iter()
            .filter(|g| paper_time(&g.name) != "-")
            .map(|g| {
                format!(
                    "{} {} (boneset median {:.2} s)",
                    g.name,
                    paper_time(&g.name),
                    g.time_median_s
                )
            })
            .collect::<Vec<_>>()
            .join("; "),
    );
}

/// The paper's distance measure of this run beside the paper's own figures.
fn distance_section(o: &mut String, s: &Summary) {
    o.push_str(".\n\n### The paper's distance measure (section 3.4)\n\nMean (SD) distance from the reduced fragments' outer cortex to the closest point of the original bone, mm.\n\n| | head | intermediate |\n|---|---|---|\n");
    if let Some(m) = &s.main {
        o.push_str(&format!(
            "| boneset, this run | {:.2} ({:.2}) | {:.2} ({:.2}) |\n",
            m.head_distance.0,
            m.head_distance.1,
            m.intermediate_distance.0,
            m.intermediate_distance.1
        ));
    }
    o.push_str("| paper, cadavers (Table 3) | 1.41 (0.78) | 0.90 (0.56) |\n| reference method, cadavers (Table 3) | 1.23 (0.85) | 0.97 (0.56) |\n\n");
}

/// The sweeps' table, with how often each warning fired and was right.
fn conditions_section(o: &mut String, s: &Summary) {
    o.push_str("\n### Conditions\n\n| condition | cases | within 5 mm and 10° | rotation median / max (°) | displacement median / max (mm) | incompleteness warning fired / right | ambiguity warning fired / right |\n|---|---|---|---|---|---|---|\n");
    for g in &s.conditions {
        o.push_str(&format!(
            "| {} | {} | {} | {:.2} / {:.2} | {:.2} / {:.2} | {} / {} | {} / {} |\n",
            g.name,
            g.cases - g.failed,
            pct(g.acceptable, g.cases),
            g.rotation_median_deg,
            g.rotation_max_deg,
            g.displacement_median_mm,
            g.displacement_max_mm,
            g.incomplete_warned,
            g.incomplete_right,
            g.ambiguity_warned,
            g.ambiguity_right
        ));
    }
}
