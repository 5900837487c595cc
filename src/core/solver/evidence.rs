//! What the data says for and against an answer, measured once it is chosen: the verifier
//! (`core::verdict`) turns it into a confidence, and the reason of an invalid answer quotes it.
//!
//! Each measure reads only what the solver already has (the pair, the logits, the hypotheses
//! the consensus scored, the network's own estimate), so it costs a few passes over the
//! correspondences and one k-d tree of their source points (`observability`).
//! `training/consensus.py::evidence` is its twin; the golden twin pairs pin both
//! (`consensus_matches_its_python_twin_*`). docs/design.md#verdict says why each is there.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

use super::Motion;
use super::overlap::Overlap;
use crate::core::pair::Correspondences;
use crate::core::scan::{self, kdtree::KdTree};

/// A hypothesis is a rival of the answer when it is a grossly different motion (nearer ones are
/// the answer's own basin, fitted less well): it turns the scene over this many degrees more...
pub const RIVAL_DEGREES: f64 = 10.0;
/// ...or moves the correspondences' source centroid this many inlier thresholds further.
pub const RIVAL_THRESHOLDS: f64 = 3.0;
/// The inliers' surface directions (`observability`): each of at most this many inliers, evenly
/// strided, takes the plane of its this many nearest source points (itself included).
const OBSERVED_INLIERS: usize = 256;
const SURFACE_NEIGHBOURS: usize = 10;

/// The evidence of one answer (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evidence {
    /// Correspondences within the threshold of the answer, and all of them.
    pub inliers: usize,
    pub correspondences: usize,
    /// The inlier threshold the answer was labelled with, in metres.
    pub threshold: f64,
    /// The best rival hypothesis the search scored (`RIVAL_DEGREES`): its MSAC support as a share
    /// of the answer's, and how far it is from the answer. `None` where no rival was scored (the
    /// search did not run, or found none).
    pub rival: Option<Rival>,
    /// The mean of the overlap's two shares under the answer (`core::overlap`), in [0, 1].
    pub overlap: f64,
    /// The inliers' source points: the square root of the smallest over the largest eigenvalue of
    /// their covariance (0 on one plane), and of the largest (their spread, metres).
    pub flatness: f64,
    pub spread: f64,
    /// How well the inliers' surfaces pin a translation down, in [0, 1] (`observability`): 0
    /// where every surface normal lies in one plane (a floor and one wall: a slide along both
    /// moves no surface off another), 1 for normals in every direction alike.
    pub observability: f64,
    /// The angle between the network's own estimate and the answer, in degrees; 180 where the
    /// network gave none.
    pub network_degrees: f64,
    /// The mean logit of the inliers less the mean logit of the rest; 0 where either is empty.
    pub logit_gap: f64,
    /// RMS residual of the inliers over the threshold, in [0, 1); 1 without inliers.
    pub rmse_share: f64,
    /// Whether the consensus searched (false where the network's estimate verified first, or the
    /// paper's estimator answered).
    pub searched: bool,
    /// The share of one scan that the answer puts in space the other scan's sensor saw through
    /// (`core::clouds::free_space`), in [0, 1]; `None` over correspondences alone, which carry
    /// no sensor.
    pub free_space: Option<f64>,
}

/// The best-supported hypothesis that is a distinct motion from the answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rival {
    /// Its MSAC support over the answer's.
    pub support: f64,
    pub degrees: f64,
    /// How far it moves the source centroid from where the answer puts it, in metres.
    pub metres: f64,
}

/// The angle of the rotation between two, in degrees.
pub fn degrees_between(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    // trace(A^T B) = 1 + 2 cos(angle between them)
    let cos = 0.5 * (a.component_mul(b).sum() - 1.0);
    cos.clamp(-1.0, 1.0).acos().to_degrees()
}

/// How far `b` moves the point `at` from where `a` puts it.
pub fn metres_between(a: &Motion, b: &Motion, at: &Vector3<f64>) -> f64 {
    ((a.0 * at + a.1) - (b.0 * at + b.1)).norm()
}

/// The inputs of `measure` beyond the pair: the answer, its inliers, what the solver scored.
pub struct Measured<'a> {
    pub answer: Motion,
    pub inliers: &'a [u32],
    pub rmse: Option<f64>,
    pub threshold: f64,
    pub logits: &'a [f32],
    pub network: Option<&'a Motion>,
    pub rival: Option<Rival>,
    pub searched: bool,
    pub overlap: &'a Overlap,
}

/// The evidence of `m.answer` on `pair`.
pub fn measure(pair: &Correspondences, m: &Measured) -> Evidence {
    let (r, t) = &m.answer;
    let (flatness, spread) = shape(pair, m.inliers);
    let inlier_logits: f64 = m
        .inliers
        .iter()
        .map(|&i| f64::from(m.logits[i as usize]))
        .sum();
    let all_logits: f64 = m.logits.iter().map(|&l| f64::from(l)).sum();
    let outliers = m.logits.len() - m.inliers.len();
    let logit_gap = if m.inliers.is_empty() || outliers == 0 {
        0.0
    } else {
        inlier_logits / m.inliers.len() as f64 - (all_logits - inlier_logits) / outliers as f64
    };
    Evidence {
        inliers: m.inliers.len(),
        correspondences: pair.len(),
        threshold: m.threshold,
        rival: m.rival,
        overlap: 0.5 * (m.overlap.forward(r, t) + m.overlap.backward(r, t)),
        flatness,
        spread,
        observability: observability(pair, m.inliers),
        network_degrees: m.network.map_or(180.0, |(nr, _)| degrees_between(nr, r)),
        logit_gap,
        rmse_share: m.rmse.map_or(1.0, |e| e / m.threshold),
        searched: m.searched,
        free_space: None,
    }
}

/// The flatness and spread of the inliers' source points (`Evidence`); zeros below 3 inliers.
fn shape(pair: &Correspondences, inliers: &[u32]) -> (f64, f64) {
    if inliers.len() < 3 {
        return (0.0, 0.0);
    }
    let covariance = covariance(inliers.iter().map(|&i| pair.source(i as usize)));
    let values = SymmetricEigen::new(covariance).eigenvalues;
    let largest = values.max().max(0.0);
    let smallest = values.min().max(0.0);
    if largest <= 0.0 {
        return (0.0, 0.0);
    }
    ((smallest / largest).sqrt(), largest.sqrt())
}

/// The covariance of at least one point, about their mean, summed in their order.
fn covariance(points: impl Iterator<Item = Vector3<f64>> + Clone) -> Matrix3<f64> {
    let count = points.clone().count() as f64;
    let mean = points.clone().sum::<Vector3<f64>>() / count;
    points
        .map(|p| {
            let d = p - mean;
            d * d.transpose()
        })
        .sum::<Matrix3<f64>>()
        / count
}

/// The smallest over the largest eigenvalue of the mean of the inliers' normals' `n n^T`, each
/// normal from the `SURFACE_NEIGHBOURS` nearest source points of a sampled inlier (ties by
/// index; `surface_normals`); 0 below 3 inliers. A wrong answer that slides along a floor and a
/// wall finds its inliers on those two surfaces only, where the true motion's lie on the
/// scene's structure, whose normals face every way.
fn observability(pair: &Correspondences, inliers: &[u32]) -> f64 {
    let n = inliers.len();
    if n < 3 {
        return 0.0;
    }
    let tree = KdTree::from_vec((0..pair.len()).map(|i| pair.source(i).into()).collect());
    let points = tree.points();
    let samples = n.min(OBSERVED_INLIERS);
    let mut near = Vec::with_capacity(SURFACE_NEIGHBOURS);
    let mut total = Matrix3::zeros();
    for k in scan::stride(n, OBSERVED_INLIERS) {
        let i = inliers[k] as usize;
        tree.hybrid(&points[i], f64::INFINITY, SURFACE_NEIGHBOURS, &mut near);
        let neighbourhood = near.iter().map(|n| Vector3::from(points[n.index]));
        total += surface_normals(&covariance(neighbourhood));
    }
    let values = SymmetricEigen::new(total / samples as f64).eigenvalues;
    let largest = values.max();
    if largest > 0.0 {
        values.min().max(0.0) / largest
    } else {
        0.0
    }
}

/// A neighbourhood's adjugate covariance over its trace: `n n^T` for points on one plane of
/// normal `n`, the two directions across a line shared between them, `I / 3` for a blob; zero
/// where the trace is (coincident or collinear points). A polynomial in the covariance, unlike
/// its eigenvectors, which are ill-conditioned on a line: so the twin agrees to rounding.
fn surface_normals(c: &Matrix3<f64>) -> Matrix3<f64> {
    let (a, b, cc, d, e, f) = (
        c[(0, 0)],
        c[(0, 1)],
        c[(0, 2)],
        c[(1, 1)],
        c[(1, 2)],
        c[(2, 2)],
    );
    let adjugate = Matrix3::new(
        d * f - e * e,
        cc * e - b * f,
        b * e - cc * d,
        cc * e - b * f,
        a * f - cc * cc,
        b * cc - a * e,
        b * e - cc * d,
        b * cc - a * e,
        a * d - b * b,
    );
    let trace = adjugate.trace();
    if trace > 0.0 {
        adjugate / trace
    } else {
        Matrix3::zeros()
    }
}

/// The source points' centroid, where two motions are compared (`metres_between`).
pub fn source_centroid(pair: &Correspondences) -> Vector3<f64> {
    (0..pair.len())
        .map(|i| pair.source(i))
        .sum::<Vector3<f64>>()
        / pair.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn pair_of(points: &[[f32; 3]], shift: f32) -> Correspondences {
        let rows = points
            .iter()
            .flat_map(|p| [p[0], p[1], p[2], p[0] + shift, p[1], p[2]])
            .collect();
        Correspondences::new(rows).unwrap()
    }

    #[test]
    fn a_plane_is_flat_and_a_box_is_not() {
        let grid: Vec<[f32; 3]> = (0..100)
            .map(|k| [(k % 10) as f32 * 0.2, (k / 10) as f32 * 0.2, 0.0])
            .collect();
        let inliers: Vec<u32> = (0..100).collect();
        let (flat, spread) = shape(&pair_of(&grid, 0.0), &inliers);
        assert!(flat < 1e-6, "{flat}");
        assert!((spread - (0.33f64).sqrt()).abs() < 0.01, "{spread}");
        let cube: Vec<[f32; 3]> = (0..125)
            .map(|k| [(k % 5) as f32, (k / 5 % 5) as f32, (k / 25) as f32])
            .collect();
        let inliers: Vec<u32> = (0..125).collect();
        let (flat, _) = shape(&pair_of(&cube, 0.0), &inliers);
        assert!((flat - 1.0).abs() < 1e-9, "{flat}");
        assert_eq!(shape(&pair_of(&cube, 0.0), &inliers[..2]), (0.0, 0.0));
    }

    #[test]
    fn a_floor_and_a_wall_leave_a_slide_along_both_unobserved_and_a_corner_does_not() {
        // A 5 cm grid on the floor (z = 0) and on a wall (x = 0), 1 m wide along y.
        let along = |k: usize| (k % 20) as f32 * 0.05;
        let across = |k: usize| (k / 20) as f32 * 0.05;
        let mut points: Vec<[f32; 3]> = (0..400)
            .flat_map(|k| {
                [
                    [0.05 + across(k), along(k), 0.0],
                    [0.0, along(k), 0.05 + across(k)],
                ]
            })
            .collect();
        let all: Vec<u32> = (0..points.len() as u32).collect();
        let slide = observability(&pair_of(&points, 0.0), &all);
        assert!(slide < 0.01, "{slide}");
        // A second wall (y = 0) closes the corner: normals along all three axes.
        points.extend((0..400).map(|k| [0.05 + across(k), 0.0, 0.05 + along(k)]));
        let all: Vec<u32> = (0..points.len() as u32).collect();
        let corner = observability(&pair_of(&points, 0.0), &all);
        assert!(corner > 0.5, "{corner}");
        assert_eq!(observability(&pair_of(&points, 0.0), &all[..2]), 0.0);
    }

    #[test]
    fn angles_and_distances_between_motions() {
        let a = *Rotation3::from_euler_angles(0.1, 0.2, 0.3).matrix();
        let b = *Rotation3::from_euler_angles(0.1, 0.2, 0.3 + 40f64.to_radians()).matrix();
        assert!((degrees_between(&a, &a)).abs() < 1e-4);
        assert!((degrees_between(&a, &b) - 40.0).abs() < 1e-6);
        let at = Vector3::new(1.0, 2.0, 3.0);
        let shifted = (a, Vector3::new(0.0, 0.3, 0.4));
        assert!((metres_between(&(a, Vector3::zeros()), &shifted, &at) - 0.5).abs() < 1e-12);
    }
}
