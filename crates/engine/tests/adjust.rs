//! The interactive adjustment on a synthetic 3-fragment phantom case: a nudged fragment snaps
//! back onto its contacts, a locked one stays where the surgeon put it, and bad requests are
//! refused with the fragment named.

use boneset_engine::adjust::{adjust, adjust_prepared, PreparedCase};
use boneset_engine::geometry::{from_rows, to_rows, Rigid};
use boneset_engine::{
    reconstruct, CancelToken, Case, EngineError, NoProgress, Params, Reconstruction,
};
use boneset_synth::{generate, MeshKind, Source, SynthSpec};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use std::collections::{BTreeMap, BTreeSet};

/// Edited transforms by fragment id.
type Edits = BTreeMap<String, [[f64; 4]; 4]>;

fn solved() -> (Case, Reconstruction) {
    let case = generate(&SynthSpec {
        source: Source::Phantom,
        fragments: 3,
        kind: MeshKind::Shell,
        seed: 11,
        ..Default::default()
    })
    .expect("phantom case")
    .case;
    let r = reconstruct(&case, &Params::default(), &NoProgress, &CancelToken::new()).unwrap();
    (case, r)
}

/// A fragment of the best solution other than the reference.
fn free_fragment(r: &Reconstruction) -> String {
    r.solutions[0]
        .transforms
        .keys()
        .find(|k| **k != r.reference_fragment)
        .unwrap()
        .clone()
}

/// The solution's transform of `id` moved by `mm` along x and `deg` about an oblique axis
/// through the fragment's frame.
fn nudged(r: &Reconstruction, id: &str, mm: f64, deg: f64) -> [[f64; 4]; 4] {
    let t = from_rows(&r.solutions[0].transforms[id]);
    let step = Rigid::from_parts(
        Translation3::new(mm, 0.0, 0.0),
        UnitQuaternion::from_scaled_axis(
            Vector3::new(0.2, 1.0, 0.3).normalize() * deg.to_radians(),
        ),
    );
    // Rotate about the fragment's own position so the degrees do not swing it far.
    let c = t.translation.vector;
    let about = Rigid::from_parts(Translation3::from(c), UnitQuaternion::identity())
        * step
        * Rigid::from_parts(Translation3::from(-c), UnitQuaternion::identity());
    to_rows(&(about * t))
}

/// How far apart two poses of fragment `id` put it: (mean displacement of its mesh vertices,
/// mm; rotation, degrees).
fn apart(case: &Case, id: &str, a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> (f64, f64) {
    let (a, b) = (from_rows(a), from_rows(b));
    let v = &case
        .fragments
        .iter()
        .find(|f| f.id == id)
        .unwrap()
        .mesh
        .vertices;
    let d = v.iter().map(|p| (a * p - b * p).norm()).sum::<f64>() / v.len() as f64;
    (d, (a.inverse() * b).rotation.angle().to_degrees())
}

#[test]
fn a_nudged_fragment_snaps_back_onto_its_contacts() {
    let (case, r) = solved();
    let id = free_fragment(&r);
    let edits = BTreeMap::from([(id.clone(), nudged(&r, &id, 2.0, 2.0))]);
    let (t0, deg0) = apart(&case, &id, &edits[&id], &r.solutions[0].transforms[&id]);
    assert!(
        t0 > 1.0 && deg0 > 1.5,
        "the nudge moves it ({t0} mm, {deg0}°)"
    );
    let a = adjust(&case, &Params::default(), &r, 1, &edits, &BTreeSet::new()).unwrap();
    let s = &a.solution;
    let (dt, dr) = apart(
        &case,
        &id,
        &s.transforms[&id],
        &r.solutions[0].transforms[&id],
    );
    // Back to a small fraction of the nudge: the contacts pin the position more tightly than
    // the rotation (the engine's own rotation errors are about 1° median).
    eprintln!(
        "nudged {t0:.2} mm {deg0:.2}°, back within {dt:.2} mm {dr:.2}°; uncertainty {:?}",
        a.uncertainty[&id]
    );
    assert!(dt < 0.5 && dr < 1.0, "back within {dt} mm, {dr}°");
    assert!(
        (s.frem - r.solutions[0].frem).abs() < 0.1 * r.solutions[0].frem,
        "frem {} vs {}",
        s.frem,
        r.solutions[0].frem
    );
    // The reference fragment is the identity and held.
    let reference = &s.transforms[&r.reference_fragment];
    assert!(
        apart(
            &case,
            &r.reference_fragment,
            reference,
            &to_rows(&Rigid::identity())
        )
        .0 < 1e-12
    );
    assert!(a.uncertainty[&r.reference_fragment].locked);
    // Every free fragment is held by its contacts, to well under a millimetre.
    for (f, u) in &a.uncertainty {
        if !u.locked {
            let t = u.translation_mm.expect("constrained");
            let d = u.rotation_deg.expect("constrained");
            assert!(
                t > 0.0 && t < 1.0 && d > 0.0 && d < 2.0,
                "{f}: {t} mm, {d}°"
            );
        }
    }
    // Three fragments, each touching the others along tens of millimetres.
    assert!(!a.contacts.is_empty());
    for c in &a.contacts {
        assert!(c.rms_mm <= c.max_mm && c.max_mm <= Params::default().unmatched_distance);
    }
    assert!(a.contacts.iter().any(|c| c.length_mm > 10.0));
    let origin = s.origin.as_ref().unwrap();
    assert_eq!(origin.kind, "adjustment");
    assert_eq!(origin.from_rank, 1);
    assert_eq!(origin.edited, vec![id.clone()]);
    assert_eq!(origin.locked, vec![r.reference_fragment.clone()]);
    assert_eq!(s.rank, r.solutions.len() + 1);
}

#[test]
fn a_locked_fragment_stays_where_the_surgeon_put_it() {
    let (case, r) = solved();
    let id = free_fragment(&r);
    let placed = nudged(&r, &id, 1.5, 1.0);
    let edits = BTreeMap::from([(id.clone(), placed)]);
    let locked = BTreeSet::from([id.clone()]);
    let a = adjust(&case, &Params::default(), &r, 1, &edits, &locked).unwrap();
    let (dt, dr) = apart(&case, &id, &a.solution.transforms[&id], &placed);
    assert!(dt < 1e-9 && dr < 1e-7, "locked moved {dt} mm, {dr}°");
    assert!(a.uncertainty[&id].locked);
    // The third fragment is free: it follows its contacts (it moved from the solution).
    let third = r.solutions[0]
        .transforms
        .keys()
        .find(|k| **k != id && **k != r.reference_fragment)
        .unwrap();
    assert!(!a.uncertainty[third].locked);
    let mut origin_locked = vec![id.clone(), r.reference_fragment.clone()];
    origin_locked.sort();
    assert_eq!(a.solution.origin.unwrap().locked, origin_locked);
}

#[test]
fn bad_adjustments_name_the_fragment() {
    let (case, r) = solved();
    let p = Params::default();
    let none = BTreeSet::new();
    let mut scaled = r.solutions[0].transforms[&free_fragment(&r)];
    scaled[0][0] *= 1.1;
    let cases: Vec<(Edits, BTreeSet<String>, &str)> = vec![
        (
            BTreeMap::from([(r.reference_fragment.clone(), to_rows(&Rigid::identity()))]),
            none.clone(),
            "reference",
        ),
        (
            BTreeMap::from([(free_fragment(&r), scaled)]),
            none.clone(),
            "rotation",
        ),
        (
            BTreeMap::from([("nope".to_string(), to_rows(&Rigid::identity()))]),
            none.clone(),
            "not part of solution",
        ),
        (
            BTreeMap::new(),
            BTreeSet::from(["nope".to_string()]),
            "cannot be locked",
        ),
    ];
    for (edits, locked, says) in cases {
        match adjust(&case, &p, &r, 1, &edits, &locked) {
            Err(EngineError::BadFragment { message, .. }) => {
                assert!(message.contains(says), "{message}")
            }
            other => panic!("expected a refusal saying {says}, got {other:?}"),
        }
    }
    assert!(matches!(
        adjust(&case, &p, &r, 99, &BTreeMap::new(), &none),
        Err(EngineError::BadParameters(_))
    ));
}

#[test]
fn a_prepared_case_gives_the_same_adjustment_bit_for_bit() {
    let (case, r) = solved();
    let id = free_fragment(&r);
    let params = Params::default();
    let prepared = PreparedCase::new(&case, &params, &r).unwrap();
    for (mm, deg) in [(2.0, 2.0), (-1.5, 4.0)] {
        let edits = BTreeMap::from([(id.clone(), nudged(&r, &id, mm, deg))]);
        let fresh = adjust(&case, &params, &r, 1, &edits, &BTreeSet::new()).unwrap();
        let again =
            adjust_prepared(&prepared, &case, &params, &r, 1, &edits, &BTreeSet::new()).unwrap();
        assert_eq!(fresh, again, "nudge {mm} mm, {deg} deg");
    }
    // Prepared with other parameters: not used, the answer is that of those parameters.
    let other = Params {
        r_fl: params.r_fl * 1.5,
        ..Params::default()
    };
    let edits = BTreeMap::from([(id.clone(), nudged(&r, &id, 2.0, 2.0))]);
    assert_eq!(
        adjust_prepared(&prepared, &case, &other, &r, 1, &edits, &BTreeSet::new()).unwrap(),
        adjust(&case, &other, &r, 1, &edits, &BTreeSet::new()).unwrap()
    );
    // Errors are the same as without preparation.
    assert!(adjust_prepared(&prepared, &case, &params, &r, 99, &edits, &BTreeSet::new()).is_err());
}
