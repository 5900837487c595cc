//! Rigid fits: Kabsch on chosen correspondences, the weighted SVD of the network estimator,
//! and the reweighted refinement.

use super::{Invalid, MIN_INLIERS, MIN_WEIGHT_SUM, RANK_TOLERANCE, REFINE_ITERATIONS, residual};
use crate::core::pair::Correspondences;
use nalgebra::{Matrix3, Vector3};

/// Least-squares rigid fit (Kabsch, equal weights) to the correspondences `indices`.
#[inline(always)]
pub(super) fn fit(
    pair: &Correspondences,
    indices: &[usize],
) -> Result<(Matrix3<f64>, Vector3<f64>), Invalid> {
    let count = indices.len() as f64;
    let mx = indices
        .iter()
        .map(|&i| pair.source(i))
        .sum::<Vector3<f64>>()
        / count;
    let my = indices
        .iter()
        .map(|&i| pair.target(i))
        .sum::<Vector3<f64>>()
        / count;
    let terms = indices
        .iter()
        .map(|&i| (1.0, pair.source(i) - mx, pair.target(i) - my));
    let rotation = weighted_rotation(terms)?;
    Ok((rotation, my - rotation * mx))
}

/// The rotation minimising `sum w |R x - y|^2`: `H = sum w y x^T = U S V^T`,
/// `R = U diag(1, 1, sign det(U V^T)) V^T`.
pub(super) fn weighted_rotation(
    terms: impl Iterator<Item = (f64, Vector3<f64>, Vector3<f64>)> + Clone,
) -> Result<Matrix3<f64>, Invalid> {
    let mut h = Matrix3::zeros();
    let mut weight_sum = 0.0;
    let mut source_sum = Vector3::zeros();
    for (w, x, y) in terms.clone() {
        h += w * y * x.transpose();
        weight_sum += w;
        source_sum += w * x;
    }
    if weight_sum.is_nan() || weight_sum < MIN_WEIGHT_SUM {
        return Err(Invalid::ZeroWeight);
    }
    let mean = source_sum / weight_sum;
    let scatter = terms.fold(Matrix3::zeros(), |acc, (w, x, _)| {
        let d = x - mean;
        acc + w * d * d.transpose()
    });
    if !has_rank_two(scatter.singular_values()) {
        return Err(Invalid::DegenerateGeometry);
    }
    let svd = h.svd(true, true);
    if !has_rank_two(svd.singular_values) {
        return Err(Invalid::RankDeficient);
    }
    let (u, v_t) = (
        svd.u.ok_or(Invalid::NonFinite)?,
        svd.v_t.ok_or(Invalid::NonFinite)?,
    );
    let sign = (u * v_t).determinant().signum();
    Ok(u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign)) * v_t)
}

pub(super) fn has_rank_two(singular: Vector3<f64>) -> bool {
    let mut s = [singular[0], singular[1], singular[2]];
    s.sort_by(|a, b| b.total_cmp(a));
    s.iter().all(|v| v.is_finite()) && s[0] > 0.0 && s[1] > RANK_TOLERANCE * s[0]
}

/// Iteratively reweighted Kabsch on the correspondences within `threshold` of the current
/// transform, with Tukey biweights, until the inlier set stops changing. Keeps the previous
/// transform whenever a step would be undetermined.
pub(super) fn refine(
    pair: &Correspondences,
    mut rotation: Matrix3<f64>,
    mut translation: Vector3<f64>,
    threshold: f64,
) -> (Matrix3<f64>, Vector3<f64>) {
    let mut previous: Vec<usize> = Vec::new();
    for _ in 0..REFINE_ITERATIONS {
        let weighted: Vec<(usize, f64)> = (0..pair.len())
            .filter_map(|i| {
                let r = residual(pair, &rotation, &translation, i) / threshold;
                (r < 1.0).then(|| (i, (1.0 - r * r).powi(2)))
            })
            .collect();
        let inliers: Vec<usize> = weighted.iter().map(|(i, _)| *i).collect();
        if inliers.len() < MIN_INLIERS || inliers == previous {
            break;
        }
        let weight_sum: f64 = weighted.iter().map(|(_, w)| w).sum();
        if weight_sum < MIN_WEIGHT_SUM {
            break;
        }
        let (sx, sy) = weighted
            .iter()
            .fold((Vector3::zeros(), Vector3::zeros()), |(sx, sy), &(i, w)| {
                (sx + w * pair.source(i), sy + w * pair.target(i))
            });
        let (mx, my) = (sx / weight_sum, sy / weight_sum);
        let terms = weighted
            .iter()
            .map(|&(i, w)| (w, pair.source(i) - mx, pair.target(i) - my));
        let Ok(r) = weighted_rotation(terms) else {
            break;
        };
        rotation = r;
        translation = my - r * mx;
        previous = inliers;
    }
    (rotation, translation)
}
