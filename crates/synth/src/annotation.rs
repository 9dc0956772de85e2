//! How a user clicks a fracture line: the default closed loop of irregular clicks, and the
//! imperfect annotations of a real one (sparse clicks, an unannotated stretch, several lines per
//! fragment, a loop left open).
//!
//! Everything is done on the arc length `s` of the clean loop (length `L`): an annotation is a
//! set of intervals of `[0, L)` (wrapping around), each clicked at random steps and given as
//! one line; [`AnnotationTruth`] records them so tests and evaluations can check what was left
//! out.

use nalgebra::{Point3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// How the fracture lines are annotated. The default is one closed loop per fragment, clicked
/// every 0.6-3 mm (log-uniform), as the generator always did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnnotationSpec {
    /// Arc-length step between clicks, mm, log-uniform in `[lo, hi]` (sparse clicks:
    /// `[2.5, 5.0]`).
    pub click_spacing_mm: [f64; 2],
    /// Fraction of the fragments in the case (rounded, at least one when above 0) whose loop
    /// has one unannotated stretch; their annotation is then open.
    #[serde(default)]
    pub gap_fragments: f64,
    /// Length of that stretch as a fraction of the loop (up to 0.25 in the evaluation).
    #[serde(default)]
    pub gap_fraction: f64,
    /// At most this many lines per fragment (1: one line). With more, each fragment's
    /// annotation is cut into 2 to this many open lines (drawn per fragment), 0.5-3 mm apart.
    #[serde(default = "one")]
    pub max_lines_per_fragment: usize,
    /// A whole-loop annotation given as an open line whose ends stay 0.5-3 mm apart (the user
    /// did not close it), instead of a closed loop.
    #[serde(default)]
    pub unclosed: bool,
}

fn one() -> usize {
    1
}

impl Default for AnnotationSpec {
    fn default() -> Self {
        AnnotationSpec {
            click_spacing_mm: [0.6, 3.0],
            gap_fragments: 0.0,
            gap_fraction: 0.0,
            max_lines_per_fragment: 1,
            unclosed: false,
        }
    }
}

impl AnnotationSpec {
    /// True for the default annotation (one closed loop, clicks every 0.6-3 mm).
    pub fn is_default(&self) -> bool {
        *self == AnnotationSpec::default()
    }

    /// Checks the ranges.
    pub(crate) fn validate(&self) -> Result<(), String> {
        let [lo, hi] = self.click_spacing_mm;
        if !(lo.is_finite() && hi.is_finite() && 0.1 <= lo && lo <= hi && hi <= 20.0) {
            return Err(format!(
                "click spacing must satisfy 0.1 <= lo <= hi <= 20 mm, not [{lo}, {hi}]"
            ));
        }
        if !(0.0..=1.0).contains(&self.gap_fragments) {
            return Err(format!(
                "gap_fragments must be in [0, 1], not {}",
                self.gap_fragments
            ));
        }
        if !(0.0..=0.5).contains(&self.gap_fraction) {
            return Err(format!(
                "gap_fraction must be in [0, 0.5] of the loop, not {}",
                self.gap_fraction
            ));
        }
        if !(1..=6).contains(&self.max_lines_per_fragment) {
            return Err(format!(
                "lines per fragment must be 1 to 6, not {}",
                self.max_lines_per_fragment
            ));
        }
        Ok(())
    }
}

/// One annotated line of a fragment, on the arc length of its clean loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineTruth {
    /// Where the line starts along the loop, mm from the loop's first point.
    pub start_mm: f64,
    /// Its length along the loop, mm (the whole loop for a closed line).
    pub length_mm: f64,
    /// Given as closed.
    pub closed: bool,
    /// Clicks (points) on it.
    pub points: usize,
}

/// How one fragment was annotated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnnotationTruth {
    /// Length of the clean fracture loop, mm.
    pub loop_mm: f64,
    /// The lines, in the order of the fragment's `fracture_lines`.
    pub lines: Vec<LineTruth>,
    /// The deliberate unannotated stretch (an annotation gap), mm; 0 when none.
    pub gap_mm: f64,
}

impl AnnotationTruth {
    /// Loop length covered by lines, mm.
    pub fn annotated_mm(&self) -> f64 {
        self.lines.iter().map(|l| l.length_mm).sum()
    }
}

/// Arc-length parametrisation of a closed polyline.
struct Loop<'a> {
    line: &'a [Point3<f64>],
    cum: Vec<f64>,
}

impl<'a> Loop<'a> {
    fn new(line: &'a [Point3<f64>]) -> Self {
        let n = line.len();
        let mut cum = vec![0.0; n + 1];
        for i in 0..n {
            cum[i + 1] = cum[i] + (line[(i + 1) % n] - line[i]).norm();
        }
        Loop { line, cum }
    }
    fn total(&self) -> f64 {
        self.cum[self.line.len()]
    }
    fn at(&self, s: f64) -> Point3<f64> {
        let n = self.line.len();
        let s = s.rem_euclid(self.total());
        let k = self.cum.partition_point(|&x| x <= s).clamp(1, n) - 1;
        let seg = (self.cum[k + 1] - self.cum[k]).max(1e-12);
        let t = ((s - self.cum[k]) / seg).clamp(0.0, 1.0);
        self.line[k] + (self.line[(k + 1) % n] - self.line[k]) * t
    }
}

fn jitter<R: Rng>(p: Point3<f64>, normal: &Normal<f64>, noise: f64, rng: &mut R) -> Point3<f64> {
    if noise > 0.0 {
        p + Vector3::new(normal.sample(rng), normal.sample(rng), normal.sample(rng))
    } else {
        p
    }
}

/// The generator's original annotation: one closed loop resampled at irregular arc-length
/// steps (log-uniform 0.6-3 mm, like clicks by hand), Gaussian noise on every point. Kept
/// draw for draw, so cases with the default annotation are the ones they always were.
pub(crate) fn annotate_closed<R: Rng>(
    line: &[Point3<f64>],
    noise: f64,
    rng: &mut R,
) -> Vec<Point3<f64>> {
    let lp = Loop::new(line);
    let total = lp.total();
    let normal = Normal::new(0.0, noise.max(0.0)).expect("finite sigma");
    let s0 = rng.random_range(0.0..total.min(3.0));
    let mut s = s0;
    let mut out = Vec::new();
    while s < s0 + total - 0.6 {
        out.push(jitter(lp.at(s), &normal, noise, rng));
        s += libm::exp(rng.random_range(libm::log(0.6)..libm::log(3.0)));
    }
    out
}

/// Clicks along `[start, start + len]` of the loop: the first click at `start`, then random
/// steps, the last click at the end (a user clicks where the line stops).
fn click_interval<R: Rng>(
    lp: &Loop<'_>,
    start: f64,
    len: f64,
    spec: &AnnotationSpec,
    normal: &Normal<f64>,
    noise: f64,
    rng: &mut R,
) -> Vec<Point3<f64>> {
    let [lo, hi] = spec.click_spacing_mm;
    let step = |rng: &mut R| {
        if hi > lo {
            libm::exp(rng.random_range(libm::log(lo)..libm::log(hi)))
        } else {
            lo
        }
    };
    let mut out = vec![jitter(lp.at(start), normal, noise, rng)];
    let mut s = start + step(rng);
    // Stop a step short of the end only when the end click would crowd the last one.
    while s < start + len - 0.5 * lo {
        out.push(jitter(lp.at(s), normal, noise, rng));
        s += step(rng);
    }
    out.push(jitter(lp.at(start + len), normal, noise, rng));
    out
}

/// Annotated lines: points and whether the line is closed.
pub(crate) type Lines = Vec<(Vec<Point3<f64>>, bool)>;

/// Annotates one fragment's clean loop under `spec`: returns the lines (points, closed) and
/// what was done. `gapped`: this fragment gets the unannotated stretch.
pub(crate) fn annotate<R: Rng>(
    line: &[Point3<f64>],
    noise: f64,
    spec: &AnnotationSpec,
    gapped: bool,
    rng: &mut R,
) -> (Lines, AnnotationTruth) {
    let lp = Loop::new(line);
    let total = lp.total();
    let normal = Normal::new(0.0, noise.max(0.0)).expect("finite sigma");
    let start = rng.random_range(0.0..total);
    let n_lines = if spec.max_lines_per_fragment >= 2 {
        rng.random_range(2..=spec.max_lines_per_fragment)
    } else {
        1
    };
    let gap_mm = if gapped {
        spec.gap_fraction * total
    } else {
        0.0
    };
    let clicking = Clicking {
        lp: &lp,
        spec,
        normal: &normal,
        noise,
        start,
    };
    if n_lines == 1 && gap_mm == 0.0 && !spec.unclosed {
        return clicking.closed_loop(rng);
    }
    clicking.open_lines(n_lines, gap_mm, rng)
}

/// One fragment's loop as it is clicked: from where, how far apart and how noisy the clicks.
struct Clicking<'a, 'l> {
    lp: &'a Loop<'l>,
    spec: &'a AnnotationSpec,
    normal: &'a Normal<f64>,
    noise: f64,
    /// Arc length of the first click, mm.
    start: f64,
}

impl Clicking<'_, '_> {
    /// One closed loop, clicked from the start round to just before it.
    fn closed_loop<R: Rng>(&self, rng: &mut R) -> (Lines, AnnotationTruth) {
        let (lp, start) = (self.lp, self.start);
        let total = lp.total();
        let [lo, hi] = self.spec.click_spacing_mm;
        let mut pts = Vec::new();
        let mut s = start;
        while s < start + total - 0.5 * lo {
            pts.push(jitter(lp.at(s), self.normal, self.noise, rng));
            s += if hi > lo {
                libm::exp(rng.random_range(libm::log(lo)..libm::log(hi)))
            } else {
                lo
            };
        }
        let truth = AnnotationTruth {
            loop_mm: total,
            lines: vec![LineTruth {
                start_mm: start,
                length_mm: total,
                closed: true,
                points: pts.len(),
            }],
            gap_mm: 0.0,
        };
        (vec![(pts, true)], truth)
    }

    /// `n_lines` open lines over the loop minus the gap of `gap_mm` (or, without one, minus
    /// a small end gap: the loop merely left open or cut into several lines).
    fn open_lines<R: Rng>(
        &self,
        n_lines: usize,
        gap_mm: f64,
        rng: &mut R,
    ) -> (Lines, AnnotationTruth) {
        let start = self.start;
        let total = self.lp.total();
        let end_gap = if gap_mm > 0.0 {
            gap_mm
        } else {
            rng.random_range(0.5..3.0)
        };
        let span = total - end_gap;
        // Cut points between lines, each cut leaving 0.5-3 mm unannotated: near the equal
        // division (within a quarter of a piece), so that no piece is left tiny.
        let piece = span / n_lines as f64;
        let cuts: Vec<f64> = (1..n_lines)
            .map(|k| piece * (k as f64 + rng.random_range(-0.25..0.25)))
            .collect();
        let mut lines = Vec::new();
        let mut truth_lines = Vec::new();
        let mut a = 0.0;
        for cut in cuts.iter().copied().map(Some).chain(std::iter::once(None)) {
            let b = cut.unwrap_or(span);
            let pause = if cut.is_some() {
                rng.random_range(0.5..3.0)
            } else {
                0.0
            };
            let len = b - a;
            if len >= 5.0 {
                let pts = self.interval(start + a, len, rng);
                truth_lines.push(LineTruth {
                    start_mm: (start + a).rem_euclid(total),
                    length_mm: len,
                    closed: false,
                    points: pts.len(),
                });
                lines.push((pts, false));
            }
            a = b + pause;
        }
        if lines.is_empty() {
            // Every piece came out shorter than 5 mm (a tiny loop): one open line instead.
            let pts = self.interval(start, span, rng);
            truth_lines.push(LineTruth {
                start_mm: start,
                length_mm: span,
                closed: false,
                points: pts.len(),
            });
            lines.push((pts, false));
        }
        let truth = AnnotationTruth {
            loop_mm: total,
            lines: truth_lines,
            gap_mm,
        };
        (lines, truth)
    }

    /// [`click_interval`] on this loop.
    fn interval<R: Rng>(&self, from: f64, len: f64, rng: &mut R) -> Vec<Point3<f64>> {
        click_interval(self.lp, from, len, self.spec, self.normal, self.noise, rng)
    }
}
