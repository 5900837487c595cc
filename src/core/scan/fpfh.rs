//! Fast Point Feature Histograms (Rusu et al. 2009) exactly as Open3D 0.20's
//! `compute_fpfh_feature` computes them (docs/design.md#data-protocol): 33 bins, three
//! 11-bin histograms of the angles between each point's normal and its neighbours'.

use super::kdtree::Neighbour;
use super::neighbourhoods::Neighbourhoods;
use super::normals::{cross, dot, norm};

pub const BINS: usize = 33;

/// The FPFH of every point from its neighbourhood in `hoods` (FPFH's radius and count). A
/// point with no neighbour but itself gets the zero histogram. Both passes split the points
/// into `parts` runs; each histogram depends only on the cloud, never on the split.
pub fn compute(
    hoods: &Neighbourhoods,
    normals: &[[f64; 3]],
    parts: usize,
    abandoned: super::Abandoned,
) -> Option<Vec<[f64; BINS]>> {
    let points = hoods.tree().points();
    let spfh: Vec<[f64; BINS]> = super::in_runs(points.len(), parts, abandoned, |range| {
        let mut scratch = Vec::new();
        range
            .map(|i| simplified(points, normals, i, hoods.of(i, &mut scratch)))
            .collect()
    })?;
    super::in_runs(points.len(), parts, abandoned, |range| {
        let mut scratch = Vec::new();
        range
            .map(|i| {
                let nb = hoods.of(i, &mut scratch);
                let mut feature = [0.0f64; BINS];
                if nb.len() <= 1 {
                    return feature;
                }
                let mut sums = [0.0f64; 3];
                // The first neighbour is the point itself (distance zero, the lowest index
                // among any duplicates), as Open3D assumes.
                for n in &nb[1..] {
                    if n.distance2 == 0.0 {
                        continue;
                    }
                    let spfh = &spfh[n.index];
                    // One histogram at a time, so that each running sum stays in a register;
                    // the order of the additions is Open3D's.
                    for (k, sum) in sums.iter_mut().enumerate() {
                        let mut total = *sum;
                        for j in 11 * k..11 * (k + 1) {
                            let v = spfh[j] / n.distance2;
                            total += v;
                            feature[j] += v;
                        }
                        *sum = total;
                    }
                }
                let scale = sums.map(|s| if s != 0.0 { 100.0 / s } else { 0.0 });
                for (j, bin) in feature.iter_mut().enumerate() {
                    *bin = *bin * scale[j / 11] + spfh[i][j];
                }
                feature
            })
            .collect()
    })
}

/// The simplified histogram (SPFH) of point `i` over its neighbours `nb` (itself first): each
/// pair adds 100 / (neighbours) to one bin of each of the three angle histograms.
fn simplified(
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    i: usize,
    nb: &[Neighbour],
) -> [f64; BINS] {
    let mut h = [0.0f64; BINS];
    if nb.len() <= 1 {
        return h;
    }
    let increment = 100.0 / (nb.len() - 1) as f64;
    let bin = |v: f64| (v.floor() as i64).clamp(0, 10) as usize;
    for n in &nb[1..] {
        let f = pair_features(&points[i], &normals[i], &points[n.index], &normals[n.index]);
        h[bin(11.0 * (f[0] + std::f64::consts::PI) / (2.0 * std::f64::consts::PI))] += increment;
        h[11 + bin(11.0 * (f[1] + 1.0) * 0.5)] += increment;
        h[22 + bin(11.0 * (f[2] + 1.0) * 0.5)] += increment;
    }
    h
}

/// The Darboux-frame angles (theta, alpha, phi) of two oriented points, with the frame built on
/// the normal that makes the smaller angle with the connecting line (PCL's and Open3D's rule);
/// coincident points or a normal along the line give zeros.
fn pair_features(p1: &[f64; 3], n1: &[f64; 3], p2: &[f64; 3], n2: &[f64; 3]) -> [f64; 3] {
    let mut dp = sub(p2, p1);
    let distance = norm(&dp);
    if distance == 0.0 {
        return [0.0; 3];
    }
    let (mut a, mut b) = (*n1, *n2);
    let angle1 = dot(n1, &dp) / distance;
    let angle2 = dot(n2, &dp) / distance;
    let phi = if frame_on_second(angle1.abs(), angle2.abs()) {
        a = *n2;
        b = *n1;
        dp = dp.map(|v| -v);
        -angle2
    } else {
        angle1
    };
    let v = cross(&dp, &a);
    let v_norm = norm(&v);
    if v_norm == 0.0 {
        return [0.0; 3];
    }
    let v = v.map(|x| x / v_norm);
    let w = cross(&a, &v);
    let alpha = dot(&v, &b);
    let theta = dot(&w, &b).atan2(dot(&a, &b));
    [theta, alpha, phi]
}

/// Open3D's test `acos(|cos1|) > acos(|cos2|)` without two `acos` per pair: acos falls with a
/// slope of at least 1, so cosines further apart than 1e-12 order their angles strictly the
/// other way; only closer ones (where rounding in `acos` could make the angles equal) take the
/// test itself.
fn frame_on_second(cos1: f64, cos2: f64) -> bool {
    if (cos1 - cos2).abs() > 1e-12 {
        cos1 < cos2
    } else {
        cos1.acos() > cos2.acos()
    }
}

fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::scan::kdtree::KdTree;
    use crate::core::scan::never_abandoned as never;

    #[test]
    fn each_histogram_of_a_point_with_neighbours_sums_to_200() {
        // Points on a curved patch: every histogram of the FPFH sums to 100 (the weighted
        // neighbours, renormalised) plus the point's own SPFH's 100.
        let points: Vec<[f64; 3]> = (0..225)
            .map(|i| {
                let (x, y) = ((i % 15) as f64 * 0.02, (i / 15) as f64 * 0.02);
                [x, y, 0.3 * x * x + 0.1 * y]
            })
            .collect();
        let tree = KdTree::new(&points);
        let hoods = Neighbourhoods::search(&tree, 0.1, 100, 2, &never).unwrap();
        let normals =
            super::super::normals::estimate(&hoods, 0.05, 30, [0.0, 0.0, 5.0], 1, &never).unwrap();
        let f = compute(&hoods, &normals, 2, &never).unwrap();
        assert_eq!(f, compute(&hoods, &normals, 1, &never).unwrap());
        for h in &f {
            for k in 0..3 {
                let s: f64 = h[11 * k..11 * (k + 1)].iter().sum();
                assert!((s - 200.0).abs() < 1e-9, "{s}");
            }
        }
        let lonely = KdTree::new(&[[0.0; 3], [5.0, 0.0, 0.0]]);
        let hoods = Neighbourhoods::search(&lonely, 0.1, 100, 1, &never).unwrap();
        let f = compute(&hoods, &[[0.0, 0.0, 1.0]; 2], 1, &never).unwrap();
        assert_eq!(f, vec![[0.0; BINS]; 2]);
    }

    #[test]
    fn pair_features_follow_the_smaller_angle_normal() {
        let f = pair_features(
            &[0.0; 3],
            &[0.0, 0.0, 1.0],
            &[1.0, 0.0, 0.0],
            &[0.0, 0.0, 1.0],
        );
        assert_eq!(f, [0.0, 0.0, 0.0]);
        let f = pair_features(
            &[0.0; 3],
            &[0.0, 0.0, 1.0],
            &[1.0, 0.0, 0.0],
            &[1.0, 0.0, 0.0],
        );
        assert!(f.iter().all(|v| v.is_finite()));
        assert_eq!(
            pair_features(&[1.0; 3], &[0.0, 0.0, 1.0], &[1.0; 3], &[0.0, 0.0, 1.0]),
            [0.0; 3]
        );
    }
}
