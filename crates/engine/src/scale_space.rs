//! Scale-space curvature (section 2.4, Eq. 1-3): at every point and scale d, one cubic
//! polynomial piece fitted by weighted least squares to the 2d+1 points around it; its
//! curvature vector at the centre, signed by the sign vector (Eq. 2).

use crate::fracture_line::FractureLine;
use crate::params::{Params, SignVector};
use nalgebra::{Matrix4, Vector3, Vector4};

/// The signed curvature of one fracture line at every scale: `k[s][i]` is K(p_i, `scales[s]`).
#[derive(Debug, Clone)]
pub struct ScaleSpace {
    /// The scales d.
    pub scales: Vec<usize>,
    /// Signed curvature per scale and point (1/mm).
    pub k: Vec<Vec<f64>>,
    /// Peak indices per scale (section 2.5.1), strongest first.
    pub peaks: Vec<Vec<usize>>,
}

/// Weight of window position j (1-based, j = 1..2d+1) at scale d (Eq. 1's weights).
pub fn weight(j: usize, d: usize) -> f64 {
    let c = d + 1;
    match j.cmp(&c) {
        std::cmp::Ordering::Less => (j * j) as f64,
        std::cmp::Ordering::Equal => (c as f64).powi(4),
        std::cmp::Ordering::Greater => {
            let m = 2 * d + 2 - j;
            (m * m) as f64
        }
    }
}

/// Coefficients turning window points into the first and second derivative at the centre
/// of the weighted cubic fit, for offsets `lo..=hi` (centre 0). `None` if singular.
fn derivative_filters(lo: isize, hi: isize, d: usize) -> Option<(Vec<f64>, Vec<f64>)> {
    let mut a = Matrix4::zeros();
    let rows: Vec<(Vector4<f64>, f64)> = (lo..=hi)
        .map(|s| {
            let j = (s + d as isize + 1) as usize;
            let sf = s as f64;
            (Vector4::new(1.0, sf, sf * sf, sf * sf * sf), weight(j, d))
        })
        .collect();
    for (x, w) in &rows {
        a += x * x.transpose() * *w;
    }
    let inv = a.try_inverse()?;
    let mut c1 = Vec::with_capacity(rows.len());
    let mut c2 = Vec::with_capacity(rows.len());
    for (x, w) in &rows {
        let c = inv * x * *w;
        c1.push(c[1]);
        c2.push(2.0 * c[2]);
    }
    Some((c1, c2))
}

/// Curvature vector k = (r'' - (r''·T)T) / |r'|² from the derivatives at the centre.
#[inline]
pub fn curvature_vector(d1: Vector3<f64>, d2: Vector3<f64>) -> Vector3<f64> {
    let sp2 = d1.norm_squared();
    if sp2 < 1e-18 {
        return Vector3::zeros();
    }
    let t = d1 / sp2.sqrt();
    (d2 - t * d2.dot(&t)) / sp2
}

/// Signed curvature from the curvature vector and the sign vector (Eq. 2, or its conormal
/// projection k·v, found better; see docs/method.md).
#[inline]
fn signed(k: Vector3<f64>, v: Vector3<f64>, mode: SignVector) -> f64 {
    match mode {
        SignVector::Conormal => k.dot(&v),
        SignVector::SurfaceNormal => {
            let s = k.dot(&v);
            if s == 0.0 {
                0.0
            } else {
                k.norm() * s.signum()
            }
        }
    }
}

impl ScaleSpace {
    /// Compute the scale space of `line` at `params.scales`, with its peaks.
    pub fn new(line: &FractureLine, params: &Params) -> ScaleSpace {
        let n = line.len();
        let mut k = Vec::with_capacity(params.scales.len());
        for &d in &params.scales {
            let mut ks = vec![0.0; n];
            let di = d as isize;
            let full = derivative_filters(-di, di, d);
            for (i, out) in ks.iter_mut().enumerate() {
                let (lo, hi) = if line.closed {
                    (-di, di)
                } else {
                    // Shrink the window near the ends: never read outside the line.
                    (-(di.min(i as isize)), di.min((n - 1 - i) as isize))
                };
                if line.closed && 2 * d + 1 > n {
                    continue;
                }
                if hi - lo + 1 < 5 {
                    continue;
                }
                let own;
                let (c1, c2) = if lo == -di && hi == di {
                    match &full {
                        Some(f) => (&f.0, &f.1),
                        None => continue,
                    }
                } else {
                    own = derivative_filters(lo, hi, d);
                    match &own {
                        Some(f) => (&f.0, &f.1),
                        None => continue,
                    }
                };
                let mut d1 = Vector3::zeros();
                let mut d2 = Vector3::zeros();
                for (w, s) in (lo..=hi).enumerate() {
                    let p = line.points[line.wrap(i as isize + s)].coords;
                    d1 += p * c1[w];
                    d2 += p * c2[w];
                }
                *out = signed(
                    curvature_vector(d1, d2),
                    line.sign_vector[i],
                    params.sign_vector,
                );
            }
            k.push(ks);
        }
        let peaks = k
            .iter()
            .map(|ks| {
                find_peaks(
                    ks,
                    line.closed,
                    params.peak_fraction,
                    params.peak_reference_percentile,
                )
            })
            .collect();
        ScaleSpace {
            scales: params.scales.clone(),
            k,
            peaks,
        }
    }
}

/// Local maxima of |K| (periodic on loops) at or above `fraction` of the line's reference
/// maximum: the `percentile` of |K| (1.0 = the true maximum, as in the paper; a high
/// percentile resists curvature blow-ups). Strongest first, ties by index.
pub fn find_peaks(k: &[f64], closed: bool, fraction: f64, percentile: f64) -> Vec<usize> {
    let n = k.len();
    if n < 3 {
        return Vec::new();
    }
    let mut abs: Vec<f64> = k.iter().map(|v| v.abs()).collect();
    let reference = {
        let mut sorted = abs.clone();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let idx = ((percentile * (n - 1) as f64).round() as usize).min(n - 1);
        sorted[idx]
    };
    let threshold = fraction * reference;
    let mut peaks = Vec::new();
    for i in 0..n {
        let (l, r) = if closed {
            ((i + n - 1) % n, (i + 1) % n)
        } else {
            if i == 0 || i == n - 1 {
                continue;
            }
            (i - 1, i + 1)
        };
        // Strict on the left, non-strict on the right: one peak per plateau.
        if abs[i] > abs[l] && abs[i] >= abs[r] && abs[i] >= threshold && abs[i] > 0.0 {
            peaks.push(i);
        }
    }
    peaks.sort_by(|&a, &b| abs[b].total_cmp(&abs[a]).then(a.cmp(&b)));
    abs.clear();
    peaks
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn line(
        points: Vec<Point3<f64>>,
        closed: bool,
        v: impl Fn(usize, &Point3<f64>) -> Vector3<f64>,
    ) -> FractureLine {
        let n = points.len();
        let sign_vector = points.iter().enumerate().map(|(i, p)| v(i, p)).collect();
        FractureLine {
            points,
            closed,
            outer_normal: vec![Vector3::z(); n],
            sign_vector,
        }
    }

    #[test]
    fn circle_curvature_is_one_over_r_at_every_scale() {
        for r in [8.0, 15.0, 30.0] {
            let n = (std::f64::consts::TAU * r).round() as usize;
            let pts: Vec<_> = (0..n)
                .map(|i| {
                    let t = i as f64 / n as f64 * std::f64::consts::TAU;
                    Point3::new(r * t.cos(), r * t.sin(), 0.0)
                })
                .collect();
            // Outward radial sign vector: the curvature vector points inward, so K = -1/r.
            let l = line(pts, true, |_, p| p.coords.normalize());
            let ss = ScaleSpace::new(&l, &Params::default());
            for (s, ks) in ss.k.iter().enumerate() {
                let d = ss.scales[s];
                if 2 * d + 1 > n {
                    continue;
                }
                // A single cubic over a wide window flattens the circle: that is the scale
                // space. The error grows with (d·κ)²; the value is the same at every point.
                let dk = d as f64 / r;
                for &k in ks {
                    let rel = (k * r + 1.0).abs();
                    assert!(rel < 0.06 * dk * dk + 0.005, "r={r} d={d} k={k}");
                    assert!(
                        (k - ks[0]).abs() < 1e-3 / r,
                        "not rotation invariant: {k} vs {}",
                        ks[0]
                    );
                }
            }
        }
    }

    #[test]
    fn helix_curvature_matches_the_formula() {
        // Helix (a cos t, a sin t, b t): curvature a / (a² + b²).
        let (a, b): (f64, f64) = (12.0, 4.0);
        let speed = (a * a + b * b).sqrt();
        let n = 400;
        let pts: Vec<_> = (0..n)
            .map(|i| {
                let t = i as f64 / speed; // unit arc-length spacing
                Point3::new(a * t.cos(), a * t.sin(), b * t)
            })
            .collect();
        let l = line(pts.clone(), false, |_, p| {
            Vector3::new(p.x, p.y, 0.0).normalize()
        });
        let ss = ScaleSpace::new(&l, &Params::default());
        let expected = a / (a * a + b * b);
        for (s, ks) in ss.k.iter().enumerate() {
            let dk = ss.scales[s] as f64 * expected;
            for &k in &ks[30..n - 30] {
                let rel = (k / expected + 1.0).abs();
                assert!(
                    rel < 0.06 * dk * dk + 0.005,
                    "d={} k={k} expected {}",
                    ss.scales[s],
                    -expected
                );
            }
            // Near the ends the window shrinks but stays sensible.
            // (a lopsided window, so only roughly: within 20 %).
            assert!(
                (ks[3] + expected).abs() < 0.2 * expected,
                "end value {}",
                ks[3]
            );
        }
    }

    #[test]
    fn opposite_sign_vectors_give_opposite_curvature() {
        let pts: Vec<_> = (0..100)
            .map(|i| Point3::new(i as f64, (i as f64 / 10.0).sin() * 5.0, 0.0))
            .collect();
        let a = ScaleSpace::new(
            &line(pts.clone(), false, |_, _| Vector3::y()),
            &Params::default(),
        );
        let b = ScaleSpace::new(&line(pts, false, |_, _| -Vector3::y()), &Params::default());
        for s in 0..a.k.len() {
            for i in 0..100 {
                assert!((a.k[s][i] + b.k[s][i]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn peaks_on_a_constructed_signal() {
        let k = [0.0, 1.0, 0.5, 0.2, -3.0, -0.1, 0.05, 0.06, 0.0, 2.0];
        // Loop: index 9 (2.0) neighbours 8 and 0; index 4 strongest.
        let p = find_peaks(&k, true, 0.1, 1.0);
        assert_eq!(p, vec![4, 9, 1]);
        // 0.06 is a local maximum but below 10 % of 3.0.
        assert!(!p.contains(&7));
        // Open line: the end points are never peaks.
        assert_eq!(find_peaks(&k, false, 0.1, 1.0), vec![4, 1]);
    }

    #[test]
    fn weights_follow_eq_1() {
        let d = 5;
        assert_eq!(weight(1, d), 1.0);
        assert_eq!(weight(5, d), 25.0);
        assert_eq!(weight(6, d), 1296.0);
        assert_eq!(weight(7, d), 25.0);
        assert_eq!(weight(11, d), 1.0);
    }
}
