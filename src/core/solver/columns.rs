//! The correspondences in a column layout, padded to whole blocks of `LANES`, and the residual
//! loops over it that the consensus scores every hypothesis with.

use crate::core::pair::Correspondences;
use nalgebra::{Matrix3, Vector3};

/// Correspondences per step of the residual loops (8 f64: one AVX-512 or two AVX2 registers).
pub(super) const LANES: usize = 8;

/// Both clouds as f64 columns: the loops over every correspondence for every hypothesis are
/// the consensus's hot path, and in this layout they vectorise, `LANES` correspondences at a time.
pub(super) struct Columns {
    pub(super) source: [Vec<f64>; 3],
    pub(super) target: [Vec<f64>; 3],
}

impl Columns {
    pub(super) fn of(pair: &Correspondences) -> Self {
        let column = |k: usize| (0..pair.len()).map(|i| f64::from(pair.row(i)[k])).collect();
        Columns {
            source: std::array::from_fn(column),
            target: std::array::from_fn(|k| column(k + 3)),
        }
    }

    pub(super) fn len(&self) -> usize {
        self.source[0].len()
    }

    #[inline(always)]
    pub(super) fn squared_residual(&self, r: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> f64 {
        let [x, y, z] = self.source.each_ref().map(|c| c[i]);
        let [u, v, w] = self.target.each_ref().map(|c| c[i]);
        squared_distance(r, t, [x, y, z], [u, v, w])
    }

    /// `squared_residual` of correspondences `base..base + LANES` at once: fixed-size blocks
    /// carry no bounds checks, so the compiler keeps the lanes in vector registers (indexing
    /// the six columns one element at a time did not vectorise).
    #[inline(always)]
    pub(super) fn squared_residuals(
        &self,
        r: &Matrix3<f64>,
        t: &Vector3<f64>,
        base: usize,
    ) -> [f64; LANES] {
        let block = |column: &[f64]| -> [f64; LANES] {
            column[base..base + LANES].try_into().expect("LANES wide")
        };
        let [x, y, z] = self.source.each_ref().map(|c| block(c));
        let [u, v, w] = self.target.each_ref().map(|c| block(c));
        // A plain loop, not `array::from_fn`: that is left a call where this is inlined into
        // the AVX2 copy, and the lanes then leave the vector registers.
        let mut squared = [0.0; LANES];
        for (k, s) in squared.iter_mut().enumerate() {
            *s = squared_distance(r, t, [x[k], y[k], z[k]], [u[k], v[k], w[k]]);
        }
        squared
    }

    /// MSAC score: the sum of `max(0, 1 - residual^2 / threshold^2)`.
    #[inline(always)]
    pub(super) fn msac(&self, r: &Matrix3<f64>, t: &Vector3<f64>, threshold: f64) -> f64 {
        let inverse = 1.0 / (threshold * threshold);
        let n = self.len();
        let whole = n / LANES * LANES;
        let mut lanes = [0.0; LANES];
        for base in (0..whole).step_by(LANES) {
            let squared = self.squared_residuals(r, t, base);
            for (lane, s) in lanes.iter_mut().zip(squared) {
                *lane += (1.0 - s * inverse).max(0.0);
            }
        }
        let tail: f64 = (whole..n)
            .map(|i| (1.0 - self.squared_residual(r, t, i) * inverse).max(0.0))
            .sum();
        lanes.iter().sum::<f64>() + tail
    }

    /// Indices with residual below `radius`, ascending.
    #[inline(always)]
    pub(super) fn within(&self, r: &Matrix3<f64>, t: &Vector3<f64>, radius: f64) -> Vec<usize> {
        let limit = radius * radius;
        let n = self.len();
        let whole = n / LANES * LANES;
        let mut inside = Vec::new();
        for base in (0..whole).step_by(LANES) {
            let squared = self.squared_residuals(r, t, base);
            inside.extend((0..LANES).filter(|&k| squared[k] < limit).map(|k| base + k));
        }
        inside.extend((whole..n).filter(|&i| self.squared_residual(r, t, i) < limit));
        inside
    }
}

/// `|R x + t - y|^2`, the arithmetic every residual loop of the consensus shares.
#[inline(always)]
pub(super) fn squared_distance(
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    x: [f64; 3],
    y: [f64; 3],
) -> f64 {
    let e0 = r[(0, 0)] * x[0] + r[(0, 1)] * x[1] + r[(0, 2)] * x[2] + t[0] - y[0];
    let e1 = r[(1, 0)] * x[0] + r[(1, 1)] * x[1] + r[(1, 2)] * x[2] + t[1] - y[1];
    let e2 = r[(2, 0)] * x[0] + r[(2, 1)] * x[1] + r[(2, 2)] * x[2] + t[2] - y[2];
    e0 * e0 + e1 * e1 + e2 * e2
}
