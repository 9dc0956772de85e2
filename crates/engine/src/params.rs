//! The method's parameters. Defaults are the paper's values where the paper gives one, and
//! our measured improvements where the paper's choice failed on the benchmark; every such
//! improvement has a switch back to the paper's variant so the difference stays measurable.

use serde::{Deserialize, Serialize};

/// Largest bone-loss width per side a job may state (`bone_loss_mm`), mm.
pub const MAX_BONE_LOSS_MM: f64 = 3.0;

/// How merge orders are searched (section 2.7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SearchMode {
    /// Dynamic programming over fragment subsets, with deduplication and pruning.
    Subsets,
    /// The paper's enumeration of every binary merge tree, `b_max` candidates per reduction.
    Exhaustive,
}

/// How fracture line directions are paired (section 2.3; the departure is in docs/method.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    /// Orient every loop consistently; one pairing per fragment pair.
    Consistent,
    /// The paper: match one line against the other in both directions.
    BothDirections,
}

/// Which vector gives the sign of the curvature (Eq. 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SignVector {
    /// v = T x n_o: perpendicular to the outer-surface normal, pointing across the break.
    Conormal,
    /// The paper: the normal of the nearest mesh triangle.
    SurfaceNormal,
}

/// How complete assemblies are ranked (section 2.7.1 and beyond).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ranking {
    /// By contact: mm of fracture line with a partner, weighted by how close it is. A stretch
    /// with no partner (a lost piece, an annotation gap) costs nothing.
    Contact,
    /// The paper: smallest frem (Eq. 6) over every line point.
    Frem,
}

/// All parameters of a reconstruction. Unknown keys are rejected when deserialised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Scales d of the scale space (section 2.4.1).
    pub scales: Vec<usize>,
    /// Candidates kept per fragment pair (section 2.7).
    pub b_max: usize,
    /// Fracture line resampling distance, mm (section 2.3).
    pub r_fl: f64,
    /// Minimum OBB area of a fragment, mm² (section 3.2).
    pub min_fragment_area: f64,
    /// Merge-order search.
    pub search: SearchMode,
    /// Line direction pairing.
    pub orientation: Orientation,
    /// Curvature sign vector.
    pub sign_vector: SignVector,
    /// Gaussian smoothing of the input line along its length before resampling, mm
    /// (0 = the paper: interpolate the noisy points).
    pub line_smoothing: f64,
    /// Bone lost along every fracture line (crushed cortex, impaction), mm per side: the
    /// width of the band between the clicked line and where the break ran. `null` (the
    /// default): estimated from how the contacts fit (`bone_loss.rs`); a number: as
    /// stated, e.g. read off the CT; 0: none.
    pub bone_loss_mm: Option<f64>,
    /// Minimum matching interval length λ, points (paper: 10).
    pub min_interval: usize,
    /// Peaks below this fraction of the line's maximum |K| are dropped (paper: 0.1).
    pub peak_fraction: f64,
    /// Percentile used as the line's "maximum" |K| (1.0 = the paper's true maximum).
    pub peak_reference_percentile: f64,
    /// Candidate assemblies kept per fragment subset in the subset search.
    pub subset_beam: usize,
    /// From 6 fragments on, the subset search keeps only this many subsets of each size, the
    /// best by contact (0: 4 per fragment).
    pub subsets_per_size: usize,
    /// Refine each solution over all its contacts (beyond the paper).
    pub refine: bool,
    /// Reject reductions whose fragments interpenetrate (beyond the paper).
    pub interpenetration_pruning: bool,
    /// Fraction of a fragment's surface samples allowed behind the other fragment's surface.
    pub interpenetration_tolerance: f64,
    /// Number of ranked solutions returned.
    pub max_solutions: usize,
    /// Two solutions are "the same" when every fragment agrees within these (mm, degrees).
    pub same_pose_mm: f64,
    /// See `same_pose_mm`.
    pub same_pose_deg: f64,
    /// Line points farther than this from any other fragment's line count as unmatched, mm.
    pub unmatched_distance: f64,
    /// Warn that a piece is missing when at least this much fracture line (mm) has neither a
    /// partner line nor another fragment's surface near it in the best solution.
    pub incomplete_warning_mm: f64,
    /// How complete assemblies are ranked.
    pub ranking: Ranking,
    /// Also raise the paper's incomplete-reconstruction warning (2.7.1: the head's fitted
    /// sphere has at least twice the area of all fragments but the shaft). Off by default: on
    /// the benchmark it fired on every complete 2-fragment case and on 1 of 10 cases with a
    /// fragment missing, where the unmatched-line test fired on 10 of 10 and on no complete
    /// case.
    pub sphere_warning: bool,
    /// Where the fragments lie in place (lines found among neighbours that face each other,
    /// as a segmentation leaves them), rank solutions that turn no fragment further than a
    /// fracture in place is displaced (90 degrees) before those that do: a line loop matches
    /// nearly as well turned half round, and the CT's own poses tell the two apart. The poses
    /// where the fragments lie are then also tried as start poses.
    pub prefer_plausible_reduction: bool,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            scales: vec![5, 10, 15, 20, 25],
            b_max: 20,
            r_fl: 1.0,
            min_fragment_area: 195.0,
            search: SearchMode::Subsets,
            orientation: Orientation::Consistent,
            sign_vector: SignVector::Conormal,
            line_smoothing: 1.5,
            bone_loss_mm: None,
            min_interval: 20,
            peak_fraction: 0.1,
            peak_reference_percentile: 0.95,
            subset_beam: 12,
            subsets_per_size: 0,
            refine: true,
            interpenetration_pruning: true,
            interpenetration_tolerance: 0.05,
            max_solutions: 10,
            same_pose_mm: 5.0,
            same_pose_deg: 10.0,
            unmatched_distance: 2.5,
            incomplete_warning_mm: 15.0,
            ranking: Ranking::Contact,
            sphere_warning: false,
            prefer_plausible_reduction: true,
        }
    }
}

impl Params {
    /// The paper's method as published (for comparison on the benchmark).
    pub fn paper() -> Self {
        Params {
            search: SearchMode::Exhaustive,
            orientation: Orientation::BothDirections,
            sign_vector: SignVector::SurfaceNormal,
            line_smoothing: 0.0,
            bone_loss_mm: Some(0.0),
            min_interval: 10,
            peak_reference_percentile: 1.0,
            refine: false,
            interpenetration_pruning: false,
            sphere_warning: true,
            ranking: Ranking::Frem,
            prefer_plausible_reduction: false,
            ..Params::default()
        }
    }

    /// Apply a JSON object of overrides (manifest or job `parameters`) on top of `self`.
    /// Unknown keys and wrongly typed values are an error naming the key.
    pub fn with_overrides(&self, overrides: &serde_json::Value) -> Result<Params, String> {
        let serde_json::Value::Object(map) = overrides else {
            return Err("parameters must be a JSON object".into());
        };
        let mut base = serde_json::to_value(self).map_err(|e| e.to_string())?;
        let obj = base
            .as_object_mut()
            .expect("Params serialises to an object");
        for (k, v) in map {
            if !obj.contains_key(k) {
                return Err(format!(
                    "unknown parameter `{k}`; known parameters: {}",
                    obj.keys().cloned().collect::<Vec<_>>().join(", ")
                ));
            }
            obj.insert(k.clone(), integral_as_integer(v));
        }
        let p: Params = serde_json::from_value(base).map_err(|e| format!("parameters: {e}"))?;
        p.validate()?;
        Ok(p)
    }

    /// Check ranges; the message names the parameter and the allowed range.
    pub fn validate(&self) -> Result<(), String> {
        let bad = |k: &str, why: &str| Err(format!("parameter `{k}` {why}"));
        if self.scales.is_empty() || self.scales.iter().any(|&d| !(2..=100).contains(&d)) {
            return bad("scales", "must be a non-empty list of integers in 2..=100");
        }
        if !(1..=200).contains(&self.b_max) {
            return bad("b_max", "must be in 1..=200");
        }
        if !(self.r_fl.is_finite() && (0.1..=10.0).contains(&self.r_fl)) {
            return bad("r_fl", "must be in 0.1..=10 mm");
        }
        if !(self.min_fragment_area.is_finite() && self.min_fragment_area >= 0.0) {
            return bad("min_fragment_area", "must be a non-negative number of mm²");
        }
        if !(self.line_smoothing.is_finite() && (0.0..=20.0).contains(&self.line_smoothing)) {
            return bad("line_smoothing", "must be in 0..=20 mm");
        }
        if let Some(mm) = self.bone_loss_mm {
            if !(mm.is_finite() && (0.0..=MAX_BONE_LOSS_MM).contains(&mm)) {
                return bad(
                    "bone_loss_mm",
                    "must be null (estimate it) or in 0..=3 mm per side",
                );
            }
        }
        if !(3..=1000).contains(&self.min_interval) {
            return bad("min_interval", "must be in 3..=1000 points");
        }
        if !(0.0..1.0).contains(&self.peak_fraction) {
            return bad("peak_fraction", "must be in [0, 1)");
        }
        if !(self.peak_reference_percentile > 0.0 && self.peak_reference_percentile <= 1.0) {
            return bad("peak_reference_percentile", "must be in (0, 1]");
        }
        if self.subsets_per_size > 10_000 {
            return bad("subsets_per_size", "must be at most 10000 (0: automatic)");
        }
        if !(1..=200).contains(&self.subset_beam) {
            return bad("subset_beam", "must be in 1..=200");
        }
        if !(0.0..=1.0).contains(&self.interpenetration_tolerance) {
            return bad("interpenetration_tolerance", "must be in [0, 1]");
        }
        if !(1..=1000).contains(&self.max_solutions) {
            return bad("max_solutions", "must be in 1..=1000");
        }
        for (k, v) in [
            ("same_pose_mm", self.same_pose_mm),
            ("same_pose_deg", self.same_pose_deg),
            ("unmatched_distance", self.unmatched_distance),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(k, "must be a positive number");
            }
        }
        if !(self.incomplete_warning_mm.is_finite() && self.incomplete_warning_mm >= 0.0) {
            return bad(
                "incomplete_warning_mm",
                "must be a non-negative number of mm",
            );
        }
        Ok(())
    }
}

/// `144.0` as `144`: JSON (and JSON Schema's `integer`) does not tell the two apart, serde's
/// integer fields do. Floats with a fraction, and integers, are left as they are.
fn integral_as_integer(v: &serde_json::Value) -> serde_json::Value {
    use serde_json::Value;
    match v {
        Value::Number(n) if n.is_f64() => match n.as_f64() {
            Some(f) if f.fract() == 0.0 && f.abs() < 9.0e15 => Value::from(f as i64),
            _ => v.clone(),
        },
        Value::Array(items) => Value::Array(items.iter().map(integral_as_integer).collect()),
        _ => v.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_apply_and_unknown_keys_fail() {
        let p = Params::default()
            .with_overrides(&serde_json::json!({"b_max": 7, "search": "exhaustive"}))
            .unwrap();
        assert_eq!(p.b_max, 7);
        assert_eq!(p.search, SearchMode::Exhaustive);
        let e = Params::default()
            .with_overrides(&serde_json::json!({"bmax": 7}))
            .unwrap_err();
        assert!(e.contains("unknown parameter `bmax`"), "{e}");
        let p = Params::default()
            .with_overrides(&serde_json::json!({"b_max": 7.0, "scales": [5.0, 10], "r_fl": 2}))
            .unwrap();
        assert_eq!((p.b_max, p.scales, p.r_fl), (7, vec![5, 10], 2.0));
        let e = Params::default()
            .with_overrides(&serde_json::json!({"b_max": 7.5}))
            .unwrap_err();
        assert!(e.contains("b_max") || e.contains("usize"), "{e}");
        let e = Params::default()
            .with_overrides(&serde_json::json!({"b_max": 0}))
            .unwrap_err();
        assert!(e.contains("b_max"), "{e}");
    }

    #[test]
    fn bone_loss_is_estimated_unless_stated_within_range() {
        assert_eq!(Params::default().bone_loss_mm, None);
        let p = Params::default()
            .with_overrides(&serde_json::json!({"bone_loss_mm": 1.0}))
            .unwrap();
        assert_eq!(p.bone_loss_mm, Some(1.0));
        let p = p
            .with_overrides(&serde_json::json!({"bone_loss_mm": null}))
            .unwrap();
        assert_eq!(p.bone_loss_mm, None);
        for bad in [-0.5, 3.5] {
            let e = Params::default()
                .with_overrides(&serde_json::json!({ "bone_loss_mm": bad }))
                .unwrap_err();
            assert!(e.contains("bone_loss_mm"), "{e}");
        }
    }
}
