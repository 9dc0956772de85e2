//! Clinical robustness: the engine on imperfect cases, 10 per condition, from the
//! phantom and the real humerus meshes of `shared/data/humerus` (when present), every
//! fragment moved by a random rigid transform:
//! - clean (0.3 mm line noise), noisy (0.5 mm line, 0.15 mm mesh noise, 0.5 mm bone loss),
//!   one fragment lost, a quarter of the loop not annotated on half of the fragments, 1 mm bone
//!   loss on each side, sparse clicks every 2.5-5 mm with 0.5 mm jitter, comminuted fractures
//!   of 6-8 fragments;
//! - at least 90 % within 5 mm and 10 degrees for every condition;
//! - on complete cases with at most 0.5 mm line noise, at most 5 % of correct results carry
//!   `ambiguous_solution` or `low_margin`;
//! - `incomplete_reconstruction` fires on at least 90 % of the cases with a piece lost and on
//!   at most 5 % of the complete ones;
//! - at least 90 % of the wrong results (any fragment beyond 5 mm or 10 degrees) carry a
//!   warning;
//! - the true error lies within the reported per-fragment bound for at least 90 % of fragments,
//!   in every condition and over all;
//! - with 1 mm of bone lost per side the width is estimated within 0.5 mm and the fragments
//!   are not pulled into the gap; on clean cases no loss is estimated.

mod common;

use boneset_engine::WarningCode;
use boneset_synth::{generate, MeshKind, Source, SynthCase, SynthSpec};
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Condition {
    Clean,
    Noisy,
    Lost,
    AnnotationGaps,
    BoneLoss,
    SparseClicks,
    Comminuted,
}

/// A quarter of each loop left unannotated on half of the fragments (the lines become open).
fn annotation_gaps(c: &mut SynthCase, rng: &mut ChaCha8Rng) {
    let n = c.case.fragments.len();
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    for &f in order.iter().take(n.div_ceil(2)) {
        for line in &mut c.case.fragments[f].fracture_lines {
            let m = line.points.len();
            let cut = m / 4;
            let start = rng.random_range(0..m);
            line.points = (0..m - cut)
                .map(|k| line.points[(start + cut + k) % m])
                .collect();
            line.closed = false;
        }
    }
}

/// Re-annotate every line by clicks every 2.5-5 mm along it, each off by N(0, 0.5²) mm.
fn sparse_clicks(c: &mut SynthCase, rng: &mut ChaCha8Rng) {
    for f in &mut c.case.fragments {
        for line in &mut f.fracture_lines {
            let p = &line.points;
            let m = p.len();
            let segs = if line.closed { m } else { m - 1 };
            let mut out: Vec<Point3<f64>> = Vec::new();
            let mut next = 0.0;
            let mut walked = 0.0;
            for k in 0..segs {
                let (a, b) = (p[k], p[(k + 1) % m]);
                let len = (b - a).norm();
                while next <= walked + len {
                    let t = if len > 0.0 {
                        (next - walked) / len
                    } else {
                        0.0
                    };
                    let jitter = Vector3::from_fn(|_, _| {
                        let u: f64 = rng.random_range(-1.0..1.0);
                        let v: f64 = rng.random_range(-1.0..1.0);
                        // Irwin-Hall-like bell, sd about 0.5 mm.
                        (u + v) * 0.61
                    });
                    out.push(a + (b - a) * t + jitter);
                    next += rng.random_range(2.5..5.0);
                }
                walked += len;
            }
            line.points = out;
        }
    }
}

fn suite(cond: Condition, count: usize) -> Vec<(String, SynthCase)> {
    let meshes = common::humerus_meshes().unwrap_or_default();
    let mut out = Vec::new();
    let mut seed = 9000 + 100 * cond as u64;
    while out.len() < count {
        seed += 1;
        let k = out.len();
        let fragments = match cond {
            Condition::Lost => [3, 4, 5][k % 3],
            Condition::Comminuted => [6, 7, 8][k % 3],
            _ => [2, 3, 4, 5][k % 4],
        };
        let source = match k % (meshes.len() + 1) {
            0 => Source::Phantom,
            i => Source::Mesh(meshes[i - 1].clone()),
        };
        let kind = if (k / 2) % 2 == 0 {
            MeshKind::Shell
        } else {
            MeshKind::Open
        };
        let mut spec = SynthSpec {
            source,
            fragments,
            kind,
            line_noise: 0.3,
            seed,
            ..Default::default()
        };
        match cond {
            Condition::Noisy => {
                spec.line_noise = 0.5;
                spec.mesh_noise = 0.15;
                spec.bone_loss = 0.5;
            }
            Condition::Lost => spec.drop_fragment = true,
            Condition::BoneLoss => spec.bone_loss = 1.0,
            _ => {}
        }
        let Ok(mut c) = generate(&spec) else {
            continue;
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        match cond {
            Condition::AnnotationGaps => annotation_gaps(&mut c, &mut rng),
            Condition::SparseClicks => sparse_clicks(&mut c, &mut rng),
            _ => {}
        }
        out.push((format!("{cond:?} n={fragments} {kind:?} seed {seed}"), c));
    }
    out
}

#[derive(Default, Debug)]
struct Tally {
    cases: usize,
    correct: usize,
    /// Correct results of complete cases carrying ambiguous_solution or low_margin.
    ambiguity_false_alarms: usize,
    incomplete_fired: usize,
    wrong: usize,
    wrong_warned: usize,
    fragments: usize,
    covered: usize,
    /// Per case, the bone loss the result assumed (mm per side) and its worst fragment's
    /// displacement (mm).
    widths: Vec<f64>,
    worst_mm: Vec<f64>,
}

fn evaluate(cond: Condition, tally: &mut Tally) -> Tally {
    let mut mine = Tally::default();
    for (label, c) in suite(cond, 10) {
        let (res, score, codes) = common::reconstruct_scored(&c, &label);
        let best = &res.solutions[0];
        let ok = score.clinically_acceptable;
        mine.cases += 1;
        mine.widths.push(res.bone_loss.mm_per_side);
        mine.worst_mm.push(
            score
                .fragments
                .iter()
                .map(|f| f.displacement_mm)
                .fold(0.0, f64::max),
        );
        if ok {
            mine.correct += 1;
            if cond != Condition::Lost
                && codes
                    .iter()
                    .any(|&w| w == WarningCode::AmbiguousSolution || w == WarningCode::LowMargin)
            {
                mine.ambiguity_false_alarms += 1;
            }
        } else {
            mine.wrong += 1;
            if codes.iter().any(|&w| w != WarningCode::RoleInferred) {
                mine.wrong_warned += 1;
            }
        }
        if codes.contains(&WarningCode::IncompleteReconstruction) {
            mine.incomplete_fired += 1;
        }
        let mut line = String::new();
        for f in &score.fragments {
            let Some(u) = best.uncertainty.get(&f.id) else {
                continue;
            };
            mine.fragments += 1;
            let inside = f.displacement_mm <= u.mm && f.rotation_deg <= u.deg;
            mine.covered += inside as usize;
            line.push_str(&format!(
                " {}:{:.1}mm/{:.1}° (bound {:.1}/{:.1}{})",
                f.id,
                f.displacement_mm,
                f.rotation_deg,
                u.mm,
                u.deg,
                if inside { "" } else { " MISSED" }
            ));
        }
        eprintln!(
            "{label}: {} {line} warnings {:?}, bone loss {} mm",
            if ok { "ok " } else { "BAD" },
            codes,
            res.bone_loss.mm_per_side
        );
    }
    eprintln!("{cond:?}: {mine:?}");
    tally.cases += mine.cases;
    tally.correct += mine.correct;
    tally.ambiguity_false_alarms += mine.ambiguity_false_alarms;
    tally.wrong += mine.wrong;
    tally.wrong_warned += mine.wrong_warned;
    tally.fragments += mine.fragments;
    tally.covered += mine.covered;
    mine
}

#[test]
fn imperfect_cases_are_reconstructed_and_their_warnings_are_calibrated() {
    let mut all = Tally::default();
    let mut complete_low_noise_correct = 0;
    let mut complete_low_noise_alarms = 0;
    let mut complete_incomplete_fired = 0;
    let mut complete_cases = 0;
    let mut failures = Vec::new();
    for cond in [
        Condition::Clean,
        Condition::Noisy,
        Condition::Lost,
        Condition::AnnotationGaps,
        Condition::BoneLoss,
        Condition::SparseClicks,
        Condition::Comminuted,
    ] {
        let t = evaluate(cond, &mut all);
        if (t.correct as f64) < 0.9 * t.cases as f64 {
            failures.push(format!(
                "{cond:?}: {}/{} within the cut-off",
                t.correct, t.cases
            ));
        }
        if (t.covered as f64) < 0.9 * t.fragments as f64 {
            failures.push(format!(
                "{cond:?}: the bound holds the true error for {} of {} fragments (at least 90 %)",
                t.covered, t.fragments
            ));
        }
        // Bone loss: the lost band is found (within 0.5 mm of the 1 mm per side) and the
        // fragments are not pulled into the gap (with the lines as clicked the worst
        // fragment's median displacement was 2.9 mm); on clean cases none is found.
        let within = |lo: f64, hi: f64| t.widths.iter().filter(|&&w| w >= lo && w <= hi).count();
        match cond {
            Condition::BoneLoss => {
                if (within(0.5, 1.5) as f64) < 0.8 * t.cases as f64 {
                    failures.push(format!(
                        "bone loss of 1 mm per side estimated as {:?}",
                        t.widths
                    ));
                }
                let mut worst = t.worst_mm.clone();
                worst.sort_by(f64::total_cmp);
                if worst[worst.len() / 2] > 2.0 {
                    failures.push(format!(
                        "bone loss: worst fragments' displacements {worst:?} mm (median at most 2)"
                    ));
                }
            }
            Condition::Clean if (within(0.0, 0.25) as f64) < 0.9 * t.cases as f64 => {
                failures.push(format!(
                    "clean cases estimated with bone loss {:?}",
                    t.widths
                ));
            }
            _ => {}
        }
        match cond {
            Condition::Lost => {
                if (t.incomplete_fired as f64) < 0.9 * t.cases as f64 {
                    failures.push(format!(
                        "incomplete_reconstruction fired on {}/{} cases with a piece lost",
                        t.incomplete_fired, t.cases
                    ));
                }
            }
            _ => {
                complete_cases += t.cases;
                complete_incomplete_fired += t.incomplete_fired;
                if matches!(
                    cond,
                    Condition::Clean | Condition::Noisy | Condition::Comminuted
                ) {
                    complete_low_noise_correct += t.correct;
                    complete_low_noise_alarms += t.ambiguity_false_alarms;
                }
            }
        }
    }
    eprintln!("all conditions: {all:?}");
    if complete_low_noise_alarms as f64 > 0.05 * complete_low_noise_correct as f64 {
        failures.push(format!(
            "ambiguous_solution/low_margin on {complete_low_noise_alarms} of \
             {complete_low_noise_correct} correct complete results (at most 5 %)"
        ));
    }
    if complete_incomplete_fired as f64 > 0.05 * complete_cases as f64 {
        failures.push(format!(
            "incomplete_reconstruction on {complete_incomplete_fired} of {complete_cases} \
             complete cases (at most 5 %)"
        ));
    }
    if all.wrong > 0 && (all.wrong_warned as f64) < 0.9 * all.wrong as f64 {
        failures.push(format!(
            "only {} of {} wrong results carry a warning",
            all.wrong_warned, all.wrong
        ));
    }
    if (all.covered as f64) < 0.9 * all.fragments as f64 {
        failures.push(format!(
            "the bound holds the true error for {} of {} fragments (at least 90 %)",
            all.covered, all.fragments
        ));
    }
    assert!(failures.is_empty(), "{}", failures.join("; "));
}

/// A width the job states is used as given: 1 mm holds the contacts open where the band was
/// lost, 0 turns the estimate off and the fragments close the gap again.
#[test]
fn a_stated_bone_loss_is_used_as_given() {
    let spec = SynthSpec {
        source: Source::Phantom,
        fragments: 4,
        line_noise: 0.3,
        bone_loss: 1.0,
        seed: 9402,
        ..Default::default()
    };
    let c = generate(&spec).expect("generates");
    let worst = |mm: f64| {
        let params = boneset_engine::Params {
            bone_loss_mm: Some(mm),
            ..Default::default()
        };
        let res = boneset_engine::reconstruct(
            &c.case,
            &params,
            &boneset_engine::NoProgress,
            &boneset_engine::CancelToken::new(),
        )
        .expect("reconstructs");
        assert_eq!(res.bone_loss.source, boneset_engine::BoneLossSource::Stated);
        assert_eq!(res.bone_loss.mm_per_side, mm);
        assert!(res.bone_loss.residuals.is_empty());
        // Every contact's gap holds the two stated bands.
        for k in &res.solutions[0].contacts {
            assert!(k.gap_mm >= 2.0 * mm, "{k:?}");
        }
        let score = boneset_synth::score::Scorer::from_synth(&c)
            .score(&res.solutions[0].transforms)
            .expect("scores");
        score
            .fragments
            .iter()
            .map(|f| f.displacement_mm)
            .fold(0.0, f64::max)
    };
    let (held, closed) = (worst(1.0), worst(0.0));
    eprintln!("worst displacement: {held:.2} mm held open, {closed:.2} mm closed");
    assert!(held < 2.0, "held open: {held:.2} mm");
    assert!(
        closed > held + 1.0,
        "closed {closed:.2} mm, held {held:.2} mm"
    );
}

/// A case the search got wrong with the default matching intervals (the proximal group of 5
/// fragments turned 115° on the shaft, a quarter of the loop unannotated where it meets the
/// shaft; `eval --conditions` row "gaps", O35 humerus, seed 9): its best solution left line
/// unexplained, so the engine searched again with shorter intervals and kept the better run.
#[test]
fn a_match_missed_on_lines_with_gaps_is_found_by_the_second_search() {
    let Some(meshes) = common::humerus_meshes() else {
        return;
    };
    let bone = boneset_synth::prepare_mesh(&meshes[0], 2.0).expect("prepares");
    let spec = SynthSpec {
        source: Source::Bone(Box::new(bone)),
        fragments: 5,
        line_noise: 0.3,
        mesh_noise: 0.1,
        annotation: boneset_synth::AnnotationSpec {
            gap_fragments: 0.5,
            gap_fraction: 0.25,
            ..Default::default()
        },
        seed: 9,
        ..Default::default()
    };
    let c = generate(&spec).expect("generates");
    let (res, score, codes) = common::reconstruct_scored(&c, "gaps O35 seed 9");
    for f in &score.fragments {
        eprintln!(
            "{}: {:.1} mm, {:.1}°",
            f.id, f.displacement_mm, f.rotation_deg
        );
    }
    assert!(
        score.clinically_acceptable,
        "wrong again, warnings {codes:?}"
    );
    assert!(
        !codes.contains(&WarningCode::IncompleteReconstruction),
        "{codes:?}"
    );
    assert_eq!(res.bone_loss.mm_per_side, 0.0);
}

/// The three silent wrong results once measured on the phantom alone (`eval --conditions` row "2-3 open lines per
/// fragment", the phantom, seeds 2, 5 and 9): the proximal group turned 153, 113 and 173
/// degrees on the shaft with no warning, because no solution the search returned had it the
/// right way round. The turns about the shaft's line (stage 3b') find it.
#[test]
fn open_lines_on_the_phantom_are_not_turned_on_the_shaft() {
    for (seed, fragments) in [(2, 4), (5, 4), (9, 5)] {
        let spec = SynthSpec {
            source: Source::Phantom,
            fragments,
            line_noise: 0.3,
            mesh_noise: 0.1,
            annotation: boneset_synth::AnnotationSpec {
                max_lines_per_fragment: 3,
                ..Default::default()
            },
            seed,
            ..Default::default()
        };
        let c = generate(&spec).expect("generates");
        let label = format!("multi phantom seed {seed}");
        let (_, score, codes) = common::reconstruct_scored(&c, &label);
        let worst = score
            .fragments
            .iter()
            .map(|f| f.rotation_deg)
            .fold(0.0, f64::max);
        assert!(
            score.clinically_acceptable,
            "{label}: worst rotation {worst:.1} degrees, warnings {codes:?}"
        );
    }
}
