//! Fracture lines (section 2.3): smoothing, cubic-spline resampling at `r_fl`, consistent
//! orientation and the per-point sign vector of Eq. 2.

use crate::params::{Orientation, Params, SignVector};
use crate::surface::Surface;
use nalgebra::{Point3, Vector3};

/// A resampled fracture line with what the scale space needs at each point.
#[derive(Debug, Clone)]
pub struct FractureLine {
    /// Points at (about) `r_fl` spacing along the line.
    pub points: Vec<Point3<f64>>,
    /// Whether the line is a loop.
    pub closed: bool,
    /// Outward normal of the outer cortex at each point.
    pub outer_normal: Vec<Vector3<f64>>,
    /// Unit vector across the fracture, away from the fragment, at each point (Eq. 2's v).
    pub sign_vector: Vec<Vector3<f64>>,
}

impl FractureLine {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the line has no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Index `i` wrapped onto the line (loops) or clamped (open lines).
    #[inline]
    pub fn wrap(&self, i: isize) -> usize {
        let n = self.points.len() as isize;
        if self.closed {
            wrap_loop(i, n)
        } else {
            i.clamp(0, n - 1) as usize
        }
    }

    /// Unit tangent at point `i` (central difference).
    pub fn tangent(&self, i: usize) -> Vector3<f64> {
        let a = self.points[self.wrap(i as isize - 1)];
        let b = self.points[self.wrap(i as isize + 1)];
        (b - a).try_normalize(1e-12).unwrap_or_else(Vector3::zeros)
    }

    /// Apply a rigid transform to points and vectors.
    pub fn transformed(&self, t: &crate::geometry::Rigid) -> FractureLine {
        FractureLine {
            points: self.points.iter().map(|p| t * p).collect(),
            closed: self.closed,
            outer_normal: self.outer_normal.iter().map(|v| t * v).collect(),
            sign_vector: self.sign_vector.iter().map(|v| t * v).collect(),
        }
    }

    /// Recompute the conormal sign vector v = T x n_o from the current tangents.
    pub fn recompute_conormal(&mut self) {
        for i in 0..self.points.len() {
            let t = self.tangent(i);
            let n = self.outer_normal[i];
            self.sign_vector[i] = t
                .cross(&n)
                .try_normalize(1e-12)
                .unwrap_or_else(Vector3::zeros);
        }
    }

    /// The line reversed in direction (vectors kept; the conormal must be recomputed).
    pub fn reversed(&self) -> FractureLine {
        let mut l = self.clone();
        l.points.reverse();
        l.outer_normal.reverse();
        l.sign_vector.reverse();
        l
    }
}

/// `i.rem_euclid(n)` (panics for n = 0 as it does), without the integer division for the
/// indices within one lap of the loop that the matching walks: a division was a third of the
/// pairwise reduction's own time.
#[inline]
pub fn wrap_loop(i: isize, n: isize) -> usize {
    if (0..n).contains(&i) {
        i as usize
    } else if i < 0 && i >= -n {
        (i + n) as usize
    } else if i >= n && i - n < n {
        (i - n) as usize
    } else {
        i.rem_euclid(n) as usize
    }
}

/// Remove consecutive duplicates (and the closing duplicate of a loop).
pub fn dedup(points: &[Point3<f64>], closed: bool) -> Vec<Point3<f64>> {
    let mut out: Vec<Point3<f64>> = Vec::with_capacity(points.len());
    for p in points {
        if out.last().is_none_or(|q| (q - p).norm() > 1e-6) {
            out.push(*p);
        }
    }
    if closed && out.len() > 2 && (out[0] - out[out.len() - 1]).norm() <= 1e-6 {
        out.pop();
    }
    out
}

/// Arc-length parameters of a polyline (and its total length, closing segment included for
/// loops).
fn arc_lengths(points: &[Point3<f64>], closed: bool) -> (Vec<f64>, f64) {
    let mut s = Vec::with_capacity(points.len());
    let mut acc = 0.0;
    for i in 0..points.len() {
        if i > 0 {
            acc += (points[i] - points[i - 1]).norm();
        }
        s.push(acc);
    }
    if closed && points.len() > 1 {
        acc += (points[0] - points[points.len() - 1]).norm();
    }
    (s, acc)
}

/// Gaussian smoothing along the line's length (sigma in mm), weighted by the length each
/// point stands for so irregular hand-annotation spacing does not bias it. Beyond the paper:
/// an interpolating spline through noisy points zigzags (docs/method.md).
pub fn smooth(points: &[Point3<f64>], closed: bool, sigma: f64) -> Vec<Point3<f64>> {
    let n = points.len();
    if sigma <= 0.0 || n < 3 {
        return points.to_vec();
    }
    let (s, total) = arc_lengths(points, closed);
    // Length each point represents: half of each adjacent segment.
    let seg = |i: usize| -> f64 {
        if closed {
            (points[(i + 1) % n] - points[i]).norm()
        } else if i + 1 < n {
            (points[i + 1] - points[i]).norm()
        } else {
            0.0
        }
    };
    let dens: Vec<f64> = (0..n)
        .map(|i| {
            let prev = if i > 0 {
                seg(i - 1)
            } else if closed {
                seg(n - 1)
            } else {
                0.0
            };
            ((prev + seg(i)) / 2.0).max(1e-6)
        })
        .collect();
    let reach = 3.0 * sigma;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut acc = Vector3::zeros();
        let mut wsum = 0.0;
        let mut add = |j: usize, ds: f64| {
            let w = libm::exp(-(ds * ds) / (2.0 * sigma * sigma)) * dens[j];
            acc += points[j].coords * w;
            wsum += w;
        };
        add(i, 0.0);
        // Walk both ways until the kernel is negligible (or the loop is covered).
        for dir in [1isize, -1] {
            let mut k = 1usize;
            while k < n {
                let j = if closed {
                    (i as isize + dir * k as isize).rem_euclid(n as isize) as usize
                } else {
                    let j = i as isize + dir * k as isize;
                    if j < 0 || j >= n as isize {
                        break;
                    }
                    j as usize
                };
                let mut ds = (s[j] - s[i]).abs();
                if closed {
                    ds = ds.min(total - ds);
                }
                if ds > reach || (closed && 2 * k >= n + (dir < 0) as usize) {
                    break;
                }
                add(j, ds);
                k += 1;
            }
        }
        out.push(Point3::from(acc / wsum));
    }
    out
}

/// Interpolating cubic spline through `points` (chord-length parameter; periodic for loops,
/// natural for open lines), sampled at equal arc-length spacing close to `spacing`.
///
/// Written here because the spline crates on crates.io offer Catmull-Rom and B-spline
/// evaluation but not a periodic interpolating cubic through 3D points.
pub fn resample(points: &[Point3<f64>], closed: bool, spacing: f64) -> Vec<Point3<f64>> {
    let n = points.len();
    if n < 3 {
        return points.to_vec();
    }
    let segs = if closed { n } else { n - 1 };
    let h: Vec<f64> = (0..segs)
        .map(|i| (points[(i + 1) % n] - points[i]).norm().max(1e-9))
        .collect();
    let m = spline_second_derivatives(points, &h, closed);
    // Dense evaluation, then equal arc-length picks by linear interpolation.
    const SUB: usize = 8;
    let mut dense = Vec::with_capacity(segs * SUB + 1);
    for i in 0..segs {
        let (p0, p1) = (points[i].coords, points[(i + 1) % n].coords);
        let (m0, m1) = (m[i], m[(i + 1) % n]);
        for k in 0..SUB {
            let t = k as f64 / SUB as f64 * h[i];
            let (a, b) = ((h[i] - t) / h[i], t / h[i]);
            let v = p0 * a
                + p1 * b
                + (m0 * (a * a * a - a) + m1 * (b * b * b - b)) * (h[i] * h[i] / 6.0);
            dense.push(Point3::from(v));
        }
    }
    if !closed {
        dense.push(points[n - 1]);
    }
    let (s, total) = arc_lengths(&dense, closed);
    let count = ((total / spacing).round() as usize).max(if closed { 3 } else { 2 });
    let step = total / count as f64;
    let picks = if closed { count } else { count + 1 };
    let mut out = Vec::with_capacity(picks);
    let mut j = 0usize;
    let dn = dense.len();
    for k in 0..picks {
        let target = (k as f64 * step).min(total);
        while j + 1 < dn && s[j + 1] < target {
            j += 1;
        }
        let (a, b, sa, sb) = if j + 1 < dn {
            (dense[j], dense[j + 1], s[j], s[j + 1])
        } else {
            // Closing segment of a loop.
            (dense[dn - 1], dense[0], s[dn - 1], total)
        };
        let f = if sb > sa {
            ((target - sa) / (sb - sa)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        out.push(a + (b - a) * f);
    }
    out
}

/// Second derivatives of the cubic spline at the knots (tridiagonal system; cyclic for loops,
/// solved with the Sherman-Morrison correction).
fn spline_second_derivatives(points: &[Point3<f64>], h: &[f64], closed: bool) -> Vec<Vector3<f64>> {
    let n = points.len();
    let p = |i: usize| points[i % n].coords;
    if !closed {
        // Natural spline: M_0 = M_{n-1} = 0.
        let mut m = vec![Vector3::zeros(); n];
        if n < 3 {
            return m;
        }
        let k = n - 2;
        let mut diag = vec![0.0; k];
        let mut rhs = vec![Vector3::zeros(); k];
        let mut sub = vec![0.0; k];
        let mut sup = vec![0.0; k];
        for r in 0..k {
            let i = r + 1;
            sub[r] = h[i - 1];
            diag[r] = 2.0 * (h[i - 1] + h[i]);
            sup[r] = h[i];
            rhs[r] = ((p(i + 1) - p(i)) / h[i] - (p(i) - p(i - 1)) / h[i - 1]) * 6.0;
        }
        let x = thomas(&sub, &diag, &sup, &rhs);
        m[1..(k + 1)].copy_from_slice(&x[..k]);
        return m;
    }
    let mut sub = vec![0.0; n];
    let mut diag = vec![0.0; n];
    let mut sup = vec![0.0; n];
    let mut rhs = vec![Vector3::zeros(); n];
    for i in 0..n {
        let hp = h[(i + n - 1) % n];
        let hi = h[i];
        sub[i] = hp;
        diag[i] = 2.0 * (hp + hi);
        sup[i] = hi;
        rhs[i] = ((p(i + 1) - p(i)) / hi - (p(i) - p(i + n - 1)) / hp) * 6.0;
    }
    // Cyclic tridiagonal: A = T + u vᵀ with corner entries moved into u, v.
    let alpha = sup[n - 1]; // A[n-1][0]
    let beta = sub[0]; // A[0][n-1]
    let gamma = -diag[0];
    let mut d2 = diag.clone();
    d2[0] -= gamma;
    d2[n - 1] -= alpha * beta / gamma;
    let x = thomas(&sub, &d2, &sup, &rhs);
    let mut u = vec![Vector3::zeros(); n];
    u[0] = Vector3::repeat(gamma);
    u[n - 1] = Vector3::repeat(alpha);
    let z = thomas(&sub, &d2, &sup, &u);
    // vᵀ = (1, 0, ..., 0, beta/gamma); the same scalar factor per coordinate.
    let mut out = Vec::with_capacity(n);
    let fact = (x[0] + x[n - 1] * (beta / gamma))
        .component_div(&(Vector3::repeat(1.0) + z[0] + z[n - 1] * (beta / gamma)));
    for i in 0..n {
        out.push(x[i] - z[i].component_mul(&fact));
    }
    out
}

/// Thomas algorithm for a tridiagonal system with vector right-hand sides (sub[0] and
/// sup[n-1] are ignored).
fn thomas(sub: &[f64], diag: &[f64], sup: &[f64], rhs: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
    let n = diag.len();
    let mut c = vec![0.0; n];
    let mut d = vec![Vector3::zeros(); n];
    c[0] = sup[0] / diag[0];
    d[0] = rhs[0] / diag[0];
    for i in 1..n {
        let den = diag[i] - sub[i] * c[i - 1];
        c[i] = if i + 1 < n { sup[i] / den } else { 0.0 };
        d[i] = (rhs[i] - d[i - 1] * sub[i]) / den;
    }
    let mut x = vec![Vector3::zeros(); n];
    x[n - 1] = d[n - 1];
    for i in (0..n - 1).rev() {
        x[i] = d[i] - x[i + 1] * c[i];
    }
    x
}

/// Attach normals and sign vectors; in consistent mode reverse the line if needed so that it
/// runs counter-clockwise seen from outside (fragment on the left): T · (n_o x v) > 0.
pub fn orient(
    points: Vec<Point3<f64>>,
    closed: bool,
    surface: &Surface,
    params: &Params,
) -> FractureLine {
    let n = points.len();
    let outer_normal: Vec<_> = points.iter().map(|p| surface.outer_normal(p)).collect();
    let mut line = FractureLine {
        points,
        closed,
        outer_normal,
        sign_vector: vec![Vector3::zeros(); n],
    };
    if params.orientation == Orientation::Consistent {
        let mut vote = 0i64;
        for i in 0..n {
            let away = surface.away_direction(&line.points[i]);
            let s = line.tangent(i).dot(&line.outer_normal[i].cross(&away));
            vote += if s > 0.0 {
                1
            } else if s < 0.0 {
                -1
            } else {
                0
            };
        }
        if vote < 0 {
            line = line.reversed();
        }
    }
    match params.sign_vector {
        SignVector::Conormal => line.recompute_conormal(),
        SignVector::SurfaceNormal => {
            for i in 0..n {
                line.sign_vector[i] = surface.nearest_face_normal(&line.points[i]);
            }
        }
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle(n: usize, r: f64, irregular: bool) -> Vec<Point3<f64>> {
        (0..n)
            .map(|i| {
                let mut t = i as f64 / n as f64 * std::f64::consts::TAU;
                if irregular {
                    t += 0.3 * (t * 3.0).sin() / n as f64 * std::f64::consts::TAU;
                }
                Point3::new(r * t.cos(), r * t.sin(), 0.0)
            })
            .collect()
    }

    #[test]
    fn resampled_loop_has_uniform_spacing_on_the_circle() {
        let pts = circle(37, 20.0, true);
        let out = resample(&pts, true, 1.0);
        let expected = (std::f64::consts::TAU * 20.0).round() as usize;
        assert!(
            (out.len() as isize - expected as isize).abs() <= 1,
            "{}",
            out.len()
        );
        for i in 0..out.len() {
            let d = (out[(i + 1) % out.len()] - out[i]).norm();
            assert!((d - 1.0).abs() < 0.02, "spacing {d} at {i}");
            assert!(
                (out[i].coords.norm() - 20.0).abs() < 0.01,
                "radius {}",
                out[i].coords.norm()
            );
        }
    }

    #[test]
    fn resampled_open_line_keeps_its_ends() {
        let pts: Vec<_> = (0..15)
            .map(|i| Point3::new(i as f64 * 2.3, (i as f64 * 0.4).sin() * 3.0, 0.0))
            .collect();
        let out = resample(&pts, false, 1.0);
        assert!((out[0] - pts[0]).norm() < 1e-9);
        assert!((out[out.len() - 1] - pts[14]).norm() < 1e-6);
    }

    #[test]
    fn smoothing_removes_noise_but_keeps_the_shape() {
        let clean = circle(300, 25.0, false);
        let noisy: Vec<_> = clean
            .iter()
            .enumerate()
            .map(|(i, p)| {
                p + Vector3::new(
                    ((i * 7919) % 13) as f64 / 13.0 - 0.5,
                    ((i * 104729) % 11) as f64 / 11.0 - 0.5,
                    0.0,
                ) * 0.6
            })
            .collect();
        let sm = smooth(&noisy, true, 1.5);
        let err = |ps: &[Point3<f64>]| {
            ps.iter()
                .map(|p| (p.coords.norm() - 25.0).abs())
                .sum::<f64>()
                / ps.len() as f64
        };
        assert!(
            err(&sm) < err(&noisy) * 0.5,
            "{} vs {}",
            err(&sm),
            err(&noisy)
        );
        assert!(err(&sm) < 0.1);
    }
}
