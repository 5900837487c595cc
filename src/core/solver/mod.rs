//! R and t from the network's outputs, inlier labels, and the optional refinement.
//!
//! Two estimators. `Network` is the paper's (docs/design.md#network): the network gives the
//! translation, the rotation is the weighted SVD of the centred coordinates with weights
//! `tanh(ReLU(L))`, then the translation is mapped back (`t = t' + c_y - R c_x`). `Consensus`
//! (the default) first verifies that estimate: polished on its inliers (as below), it is the
//! answer without any search where its MSAC support is at least 15% of the correspondences
//! and the scans' overlap under it at least 0.4 (a repeated object's motion has the support,
//! not the overlap). Otherwise it searches, using the network's ranking rather than its
//! translation. On the generated
//! validation pairs the logits rank inliers several times above their base rate while the
//! translation is often off by a metre (training/README.md). Hypotheses come from rigidity: a
//! rigid motion keeps distances, so inliers are pairwise *compatible* and form a clique among
//! the candidates (half the highest-scored, half spread over the rest), while outliers are
//! compatible only by chance. Each seed is fitted together with the compatible candidates
//! that share the most compatible candidates with it (second-order compatibility, as in
//! SC^2-PCR); every hypothesis is scored over all correspondences by a truncated quadratic
//! (MSAC), which prefers the tighter of two fits explaining the same points. The best few
//! distinct hypotheses are polished on a shrinking inlier radius and re-ranked by MSAC times
//! the overlap of the scans they imply (`overlap`): a wrong motion can gather more support than
//! the true one (a box matched to its twin, a symmetric room turned by 90 degrees), but it
//! leaves the rest of the scene apart. It is deterministic (ties break by rank) and mirrored
//! line for line by `training/consensus.py`, which the golden files pin. Everything runs in
//! f64 except the compatibility test, which is f32 like the coordinates as sent. An answer the
//! data cannot determine is reported as `valid = false` with a reason instead of as noise, and
//! never contains NaN.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

use crate::core::pair::{Centre, Correspondences};

mod columns;
mod compatibility;
mod consensus;
pub mod evidence;
mod fit;
mod overlap;

use consensus::{CONSENSUS_OVERLAP_RADIUS, consensus};
use fit::{refine, weighted_rotation};
use overlap::Overlap;

pub use consensus::{CONSENSUS_CANDIDATES, CONSENSUS_SEEDS, Search};
pub use evidence::{Evidence, Rival};

/// Consensus and refinement label by residual; without a threshold in the request or the
/// model card they use the indoor inlier label distance (docs/design.md#data-protocol).
const DEFAULT_INLIER_THRESHOLD: f32 = 0.1;
/// The inlier thresholds accepted from a request or a model card, in metres: from a
/// millimetre-scale object scan to a coarse outdoor one. Beyond it every row of a room-sized
/// scene is an inlier of any motion; the solver is safe for any value in it. As the API states
/// them, the bounds a JSON number is checked against as it is spelled...
pub const INLIER_THRESHOLD_BOUNDS: std::ops::RangeInclusive<f64> = 1.0e-4..=10.0;
/// ...and the floats nearest them, which a protobuf float or a card's value is checked against.
pub const INLIER_THRESHOLD_RANGE: std::ops::RangeInclusive<f32> =
    (*INLIER_THRESHOLD_BOUNDS.start() as f32)..=(*INLIER_THRESHOLD_BOUNDS.end() as f32);
const REFINE_ITERATIONS: usize = 10;
const MIN_INLIERS: usize = 3;
/// Below this total weight no correspondence is trusted and R is undetermined.
const MIN_WEIGHT_SUM: f64 = 1e-6;
/// Second singular value below this fraction of the first: rank < 2, R undetermined.
const RANK_TOLERANCE: f64 = 1e-6;

/// How R and t are estimated from the network's outputs (see the module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Estimator {
    /// The paper's: the network's translation, the rotation by weighted SVD.
    Network,
    /// Hypothesise-and-verify over the highest-scored correspondences.
    #[default]
    Consensus,
}

impl Estimator {
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "network" => Some(Estimator::Network),
            "consensus" => Some(Estimator::Consensus),
            _ => None,
        }
    }

    /// The source an answer of this estimator names when no hypothesis was found.
    fn source(self) -> Source {
        match self {
            Estimator::Network => Source::Network,
            Estimator::Consensus => Source::Consensus,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveOptions {
    /// Label inliers by residual below this many metres instead of by `logit > 0` (the
    /// consensus estimator always labels by residual, with the default distance if unset).
    pub inlier_threshold: Option<f32>,
    /// Re-estimate R and t by reweighted Kabsch on the residual inliers.
    pub refine: bool,
    pub estimator: Estimator,
    /// Threads the consensus may split over, the caller's included (the service gives it the
    /// cores its network just ran on); the answer does not depend on it. 1 by default.
    pub threads: usize,
    /// The confidence at which the answer is `valid` (`core::verdict`); the card's when `None`.
    pub min_confidence: Option<f64>,
    /// How wide the consensus searches.
    pub search: Search,
    /// Where the answer is not valid, search once more with `Search::WIDE` (`core::answer`).
    pub second_pass: bool,
}

impl Default for SolveOptions {
    fn default() -> Self {
        SolveOptions {
            inlier_threshold: None,
            refine: false,
            estimator: Estimator::default(),
            threads: 1,
            min_confidence: None,
            search: Search::FIRST,
            second_pass: true,
        }
    }
}

impl SolveOptions {
    /// Whether inliers are labelled by residual (so a threshold is needed) rather than by logit.
    pub fn labels_by_residual(&self) -> bool {
        self.inlier_threshold.is_some() || self.refine || self.estimator == Estimator::Consensus
    }

    /// The inlier threshold in metres, the one rule of every caller: the request's, else the
    /// one the model was trained with (`trained`, its card's), else `DEFAULT_INLIER_THRESHOLD`.
    pub fn threshold(&self, trained: Option<f32>) -> f32 {
        self.inlier_threshold
            .or(trained)
            .unwrap_or(DEFAULT_INLIER_THRESHOLD)
    }
}

/// Why an answer is not valid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Invalid {
    TooFewCorrespondences,
    /// All weights `tanh(ReLU(L))` are (nearly) zero: the network trusts no correspondence.
    ZeroWeight,
    /// The weighted source points are collinear or coincident: rotation about their line is
    /// not observable.
    DegenerateGeometry,
    /// `H` has rank < 2.
    RankDeficient,
    TooFewInliers,
    NonFinite,
    /// The network's output for the pair holds NaN or infinity: nothing it said is usable.
    NetworkNonFinite,
    // The verifier's reasons (`core::verdict`): the answer exists but its confidence is below
    // the operating point, and this is the evidence that weighs most against it.
    LowSupport,
    /// A distinct motion has nearly the support of the answer.
    Ambiguous,
    LowOverlap,
    PlanarInliers,
    /// The inliers' surfaces leave a direction of translation unconstrained.
    UnconstrainedSlide,
    SceneSmallerThanThreshold,
    NetworkDisagrees,
    NetworkDistrustsInliers,
    LooseFit,
    /// The answer puts part of one scan in space the other scan's sensor saw through.
    ContradictsFreeSpace,
    LowConfidence,
    /// The model's card has no verifier: nothing says how far to trust the answer.
    Unverified,
}

impl Invalid {
    pub fn as_str(self) -> &'static str {
        match self {
            Invalid::TooFewCorrespondences => "too_few_correspondences",
            Invalid::ZeroWeight => "zero_weight",
            Invalid::DegenerateGeometry => "degenerate_geometry",
            Invalid::RankDeficient => "rank_deficient",
            Invalid::TooFewInliers => "too_few_inliers",
            Invalid::NonFinite => "non_finite",
            Invalid::NetworkNonFinite => "network_non_finite",
            Invalid::LowSupport => "low_support",
            Invalid::Ambiguous => "ambiguous",
            Invalid::LowOverlap => "low_overlap",
            Invalid::PlanarInliers => "planar_inliers",
            Invalid::UnconstrainedSlide => "unconstrained_slide",
            Invalid::SceneSmallerThanThreshold => "scene_smaller_than_threshold",
            Invalid::NetworkDisagrees => "network_disagrees",
            Invalid::NetworkDistrustsInliers => "network_distrusts_inliers",
            Invalid::LooseFit => "loose_fit",
            Invalid::ContradictsFreeSpace => "contradicts_free_space",
            Invalid::LowConfidence => "low_confidence",
            Invalid::Unverified => "unverified",
        }
    }

    /// Every reason, in the order of their codes' listing (`/openapi.json`, `/metrics`).
    pub const ALL: [Invalid; 19] = [
        Invalid::TooFewCorrespondences,
        Invalid::ZeroWeight,
        Invalid::DegenerateGeometry,
        Invalid::RankDeficient,
        Invalid::TooFewInliers,
        Invalid::NonFinite,
        Invalid::NetworkNonFinite,
        Invalid::LowSupport,
        Invalid::Ambiguous,
        Invalid::LowOverlap,
        Invalid::PlanarInliers,
        Invalid::UnconstrainedSlide,
        Invalid::SceneSmallerThanThreshold,
        Invalid::NetworkDisagrees,
        Invalid::NetworkDistrustsInliers,
        Invalid::LooseFit,
        Invalid::ContradictsFreeSpace,
        Invalid::LowConfidence,
        Invalid::Unverified,
    ];

    /// Whether the reason is the verifier's (an answer exists) rather than the solver's (none
    /// could be determined).
    pub fn is_verdict(self) -> bool {
        !matches!(
            self,
            Invalid::TooFewCorrespondences
                | Invalid::ZeroWeight
                | Invalid::DegenerateGeometry
                | Invalid::RankDeficient
                | Invalid::TooFewInliers
                | Invalid::NonFinite
                | Invalid::NetworkNonFinite
        )
    }
}

/// A rigid motion `y = R x + t`.
type Motion = (Matrix3<f64>, Vector3<f64>);

/// Which hypothesis gave the answer: the network's own estimate (the paper's), or one of the
/// consensus search's. The consensus re-ranks the network's, polished on its inliers, beside
/// its own under the same MSAC x overlap rule, so a pair the network solves keeps its answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    Network,
    Consensus,
}

impl Source {
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Network => "network",
            Source::Consensus => "consensus",
        }
    }
}

/// The rigid transform `y ≈ R x + t` and the labels that come with it.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    /// Indices of the inliers, ascending.
    pub inliers: Vec<u32>,
    /// RMS of `|R x + t - y|` over the inliers; `None` without inliers.
    pub rmse: Option<f64>,
    /// `None` when the answer is valid.
    pub invalid: Option<Invalid>,
    /// The hypothesis the answer came from.
    pub source: Source,
    /// The consensus took the network's estimate without searching (it verified on its own).
    pub search_skipped: bool,
    /// What the data says for and against the answer; `None` where there is no answer
    /// (`invalid` says why).
    pub evidence: Option<Evidence>,
}

impl Solution {
    /// No answer: the identity, no inliers, and why.
    fn unanswered(reason: Invalid, source: Source) -> Self {
        Solution {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
            inliers: Vec::new(),
            rmse: None,
            invalid: Some(reason),
            source,
            search_skipped: false,
            evidence: None,
        }
    }

    /// The answer for a pair whose network output is not finite (see `Invalid`).
    pub fn network_non_finite(options: &SolveOptions) -> Self {
        Self::unanswered(Invalid::NetworkNonFinite, options.estimator.source())
    }
}

/// Solves the rotation for one pair.
///
/// `centre` is what the network input was shifted by, `net_translation` the network's `t'`
/// in that shifted frame, `logits` one per correspondence.
pub fn solve(
    pair: &Correspondences,
    centre: &Centre,
    net_translation: &Vector3<f64>,
    logits: &[f32],
    options: &SolveOptions,
) -> Solution {
    debug_assert_eq!(pair.len(), logits.len());
    // Labelling by residual needs a threshold even when the request gave none.
    let residual_threshold = f64::from(options.threshold(None));
    let threshold = options.labels_by_residual().then_some(residual_threshold);
    let overlap = &Overlap::new(pair, CONSENSUS_OVERLAP_RADIUS * residual_threshold);
    let mut network = None;
    let estimate = if pair.len() < MIN_INLIERS {
        Err(Invalid::TooFewCorrespondences)
    } else {
        let estimated = network_estimate(pair, centre, net_translation, logits);
        network = estimated.ok();
        match options.estimator {
            Estimator::Network => estimated.map(|fit| (fit, Source::Network, false, None)),
            Estimator::Consensus => consensus(
                pair,
                logits,
                residual_threshold,
                options.threads,
                network,
                overlap,
                options.search,
            ),
        }
    };
    let (mut rotation, mut translation, mut invalid, source, searched, rival) = match estimate {
        Ok(((r, t), source, searched, rival)) => (r, t, None, source, searched, rival),
        Err(reason) => (
            Matrix3::identity(),
            net_translation + centre.target - centre.source,
            Some(reason),
            options.estimator.source(),
            false,
            None,
        ),
    };
    let search_skipped =
        invalid.is_none() && options.estimator == Estimator::Consensus && !searched;
    if let (true, None, Some(threshold)) = (options.refine, invalid, threshold) {
        (rotation, translation) = refine(pair, rotation, translation, threshold);
    }
    let inliers: Vec<u32> = match threshold {
        None => (0..pair.len()).filter(|&i| logits[i] > 0.0).collect(),
        Some(threshold) => inliers_of(pair, &rotation, &translation, threshold),
    }
    .into_iter()
    .map(|i| i as u32)
    .collect();

    let rmse = rmse_of(pair, &rotation, &translation, &inliers);
    if invalid.is_none() && inliers.len() < MIN_INLIERS {
        invalid = Some(Invalid::TooFewInliers);
    }
    let finite = rotation
        .iter()
        .chain(translation.iter())
        .all(|v| v.is_finite())
        && rmse.is_none_or(f64::is_finite);
    if !finite {
        return Solution::unanswered(Invalid::NonFinite, source);
    }
    let evidence = invalid.is_none().then(|| {
        evidence::measure(
            pair,
            &evidence::Measured {
                answer: (rotation, translation),
                inliers: &inliers,
                rmse,
                threshold: residual_threshold,
                logits,
                network: network.as_ref(),
                rival,
                searched,
                overlap,
            },
        )
    });
    Solution {
        rotation,
        translation,
        inliers,
        rmse,
        invalid,
        source,
        search_skipped,
        evidence,
    }
}

/// The paper's estimate: weighted SVD on the centred frame with the network's `t'`.
fn network_estimate(
    pair: &Correspondences,
    centre: &Centre,
    net_translation: &Vector3<f64>,
    logits: &[f32],
) -> Result<(Matrix3<f64>, Vector3<f64>), Invalid> {
    let source = |i: usize| pair.source(i) - centre.source;
    let target = |i: usize| pair.target(i) - centre.target - net_translation;
    let weight = |i: usize| f64::from(logits[i].max(0.0)).tanh();
    let rotation = weighted_rotation((0..pair.len()).map(|i| (weight(i), source(i), target(i))))?;
    Ok((
        rotation,
        net_translation + centre.target - rotation * centre.source,
    ))
}

/// Indices of the correspondences within `threshold` of `y = R x + t`, ascending: the one
/// labelling of inliers, the solver's and the scans' refinement's (`core::clouds`).
pub(crate) fn inliers_of(
    pair: &Correspondences,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    threshold: f64,
) -> Vec<usize> {
    (0..pair.len())
        .filter(|&i| residual(pair, r, t, i) < threshold)
        .collect()
}

/// RMS of `|R x + t - y|` over `inliers`; `None` without inliers.
pub(crate) fn rmse_of(
    pair: &Correspondences,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    inliers: &[u32],
) -> Option<f64> {
    (!inliers.is_empty()).then(|| {
        let sum: f64 = inliers
            .iter()
            .map(|&i| residual(pair, r, t, i as usize).powi(2))
            .sum();
        (sum / inliers.len() as f64).sqrt()
    })
}

fn residual(pair: &Correspondences, r: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> f64 {
    (r * pair.source(i) + t - pair.target(i)).norm()
}

#[cfg(test)]
mod tests {
    use super::compatibility::{Compatibility, pack_flags};
    use super::consensus::{Found, candidates_of, consensus_portable};
    use super::*;
    use crate::core::pair::Centering;
    use nalgebra::{Rotation3, Unit};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    struct Case {
        pair: Correspondences,
        logits: Vec<f32>,
        rotation: Matrix3<f64>,
        translation: Vector3<f64>,
        inliers: Vec<u32>,
    }

    /// `n` correspondences, the first `n - outliers` exact under a random transform, the rest
    /// random; logits +4 for inliers and -4 for outliers, as from a perfect classifier.
    fn case(rng: &mut StdRng, n: usize, outliers: usize) -> Case {
        let axis = Unit::new_normalize(Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ));
        let rotation = *Rotation3::from_axis_angle(&axis, rng.random_range(-3.1..3.1)).matrix();
        let translation = Vector3::new(
            rng.random_range(-5.0..5.0),
            rng.random_range(-5.0..5.0),
            rng.random_range(-5.0..5.0),
        );
        let offset = Vector3::new(3.0, -2.0, 1.0);
        let mut values = Vec::with_capacity(6 * n);
        let mut logits = Vec::with_capacity(n);
        for i in 0..n {
            let x = offset
                + Vector3::new(
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                );
            let x = x.map(|v: f64| f64::from(v as f32));
            let y = if i < n - outliers {
                rotation * x + translation
            } else {
                offset.map(|v| v + rng.random_range(-8.0..8.0))
            };
            values.extend(x.iter().chain(y.iter()).map(|v| *v as f32));
            logits.push(if i < n - outliers { 4.0 } else { -4.0 });
        }
        Case {
            pair: Correspondences::new(values).unwrap(),
            logits,
            rotation,
            translation,
            inliers: (0..(n - outliers) as u32).collect(),
        }
    }

    /// The first consensus search with the overlap `solve` gives it.
    fn search(
        pair: &Correspondences,
        logits: &[f32],
        threshold: f64,
        threads: usize,
        network: Option<Motion>,
    ) -> Result<Found, Invalid> {
        search_with(pair, logits, threshold, threads, network, Search::FIRST)
    }

    fn search_with(
        pair: &Correspondences,
        logits: &[f32],
        threshold: f64,
        threads: usize,
        network: Option<Motion>,
        breadth: Search,
    ) -> Result<Found, Invalid> {
        let overlap = Overlap::new(pair, CONSENSUS_OVERLAP_RADIUS * threshold);
        consensus(pair, logits, threshold, threads, network, &overlap, breadth)
    }

    const ESTIMATORS: [Estimator; 2] = [Estimator::Network, Estimator::Consensus];

    fn with(estimator: Estimator) -> SolveOptions {
        SolveOptions {
            estimator,
            ..SolveOptions::default()
        }
    }

    /// The network's `t'` for a perfect prediction: `t = t' + c_y - R c_x`.
    fn perfect_net_translation(case: &Case, c: &Centre) -> Vector3<f64> {
        case.translation - c.target + case.rotation * c.source
    }

    fn assert_recovered(solution: &Solution, case: &Case, tol: f64) {
        assert_eq!(solution.invalid, None);
        let r_err = (solution.rotation - case.rotation).abs().max();
        let t_err = (solution.translation - case.translation).abs().max();
        assert!(r_err < tol, "rotation error {r_err}");
        assert!(t_err < tol, "translation error {t_err}");
        assert_eq!(solution.inliers, case.inliers);
    }

    #[test]
    fn recovers_transform_from_0_to_90_percent_outliers() {
        let mut rng = StdRng::seed_from_u64(7);
        for percent in [0, 10, 30, 50, 70, 90] {
            for _ in 0..5 {
                let n = 400;
                let case = case(&mut rng, n, n * percent / 100);
                for centering in [
                    Centering::PerCloudMean,
                    Centering::MeanOfBothClouds,
                    Centering::None,
                ] {
                    let c = case.pair.centre(centering);
                    let t = perfect_net_translation(&case, &c);
                    for estimator in ESTIMATORS {
                        let s = solve(&case.pair, &c, &t, &case.logits, &with(estimator));
                        assert_recovered(&s, &case, 1e-5);
                        assert!(s.rmse.unwrap() < 1e-5);
                    }
                }
            }
        }
    }

    #[test]
    fn threshold_labels_by_residual() {
        let mut rng = StdRng::seed_from_u64(3);
        let mut case = case(&mut rng, 300, 150);
        // Every outlier has a (barely) positive logit; residuals still separate them.
        case.logits.iter_mut().for_each(|l| *l = l.max(1e-4));
        let c = case.pair.centre(Centering::MeanOfBothClouds);
        let t = perfect_net_translation(&case, &c);
        let opts = SolveOptions {
            inlier_threshold: Some(0.05),
            ..with(Estimator::Network)
        };
        let s = solve(&case.pair, &c, &t, &case.logits, &opts);
        assert_eq!(s.inliers, case.inliers);
    }

    #[test]
    fn refine_recovers_from_a_rough_network_translation() {
        let mut rng = StdRng::seed_from_u64(11);
        for percent in [0, 50, 80] {
            let case = case(&mut rng, 500, 500 * percent / 100);
            let c = case.pair.centre(Centering::MeanOfBothClouds);
            let t = perfect_net_translation(&case, &c) + Vector3::new(0.03, -0.02, 0.01);
            let plain = solve(&case.pair, &c, &t, &case.logits, &with(Estimator::Network));
            let plain_err = (plain.translation - case.translation).norm();
            assert!(plain_err > 1e-3, "the rough start must be off: {plain_err}");
            let opts = SolveOptions {
                inlier_threshold: Some(0.2),
                refine: true,
                ..with(Estimator::Network)
            };
            let s = solve(&case.pair, &c, &t, &case.logits, &opts);
            assert_recovered(&s, &case, 1e-5);
        }
    }

    fn assert_invalid(s: &Solution, reason: Invalid) {
        assert_eq!(s.invalid, Some(reason));
        assert!(
            s.rotation
                .iter()
                .chain(s.translation.iter())
                .all(|v| v.is_finite())
        );
        assert!(s.rmse.is_none_or(f64::is_finite));
    }

    #[test]
    fn collinear_points_are_degenerate() {
        let values: Vec<f32> = (0..50)
            .flat_map(|k| {
                let s = k as f32 * 0.25;
                [s, 2.0 * s, -s, s + 1.0, 2.0 * s, -s]
            })
            .collect();
        let pair = Correspondences::new(values).unwrap();
        let c = pair.centre(Centering::MeanOfBothClouds);
        for estimator in ESTIMATORS {
            let t = Vector3::new(1.0, 0.0, 0.0);
            let s = solve(&pair, &c, &t, &[3.0; 50], &with(estimator));
            assert_invalid(&s, Invalid::DegenerateGeometry);
            let opts = SolveOptions {
                inlier_threshold: Some(0.1),
                refine: true,
                ..with(estimator)
            };
            assert_invalid(
                &solve(&pair, &c, &Vector3::zeros(), &[3.0; 50], &opts),
                Invalid::DegenerateGeometry,
            );
        }
    }

    #[test]
    fn all_weights_zero_is_invalid() {
        let mut rng = StdRng::seed_from_u64(5);
        let case = case(&mut rng, 100, 0);
        let c = case.pair.centre(Centering::MeanOfBothClouds);
        let s = solve(
            &case.pair,
            &c,
            &Vector3::zeros(),
            &[-1.0; 100],
            &with(Estimator::Network),
        );
        assert_invalid(&s, Invalid::ZeroWeight);
        assert!(s.inliers.is_empty());
        assert_eq!(s.rmse, None);
    }

    #[test]
    fn fewer_than_three_correspondences_is_invalid() {
        let pair = Correspondences::new(vec![
            0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 2.0, 1.0, 1.0,
        ])
        .unwrap();
        let s = solve(
            &pair,
            &pair.centre(Centering::None),
            &Vector3::zeros(),
            &[5.0, 5.0],
            &SolveOptions::default(),
        );
        assert_invalid(&s, Invalid::TooFewCorrespondences);
    }

    #[test]
    fn too_few_inliers_is_invalid_even_when_solvable() {
        let mut rng = StdRng::seed_from_u64(9);
        let case = case(&mut rng, 50, 0);
        let c = case.pair.centre(Centering::MeanOfBothClouds);
        let t = perfect_net_translation(&case, &c);
        // f32 coordinates leave residuals far above 1e-12 m: nothing passes the threshold.
        for estimator in ESTIMATORS {
            let opts = SolveOptions {
                inlier_threshold: Some(1e-12),
                ..with(estimator)
            };
            let s = solve(&case.pair, &c, &t, &case.logits, &opts);
            assert!(s.inliers.is_empty());
            assert_invalid(&s, Invalid::TooFewInliers);
        }
    }

    #[test]
    fn extreme_logits_and_coordinates_stay_finite() {
        let mut rng = StdRng::seed_from_u64(13);
        let mut case = case(&mut rng, 64, 10);
        case.logits[0] = f32::MAX;
        case.logits[1] = f32::MIN;
        let c = case.pair.centre(Centering::MeanOfBothClouds);
        let t = Vector3::new(1e30, -1e30, 0.0);
        for estimator in ESTIMATORS {
            let opts = SolveOptions {
                refine: true,
                ..with(estimator)
            };
            let s = solve(&case.pair, &c, &t, &case.logits, &opts);
            assert!(
                s.rotation
                    .iter()
                    .chain(s.translation.iter())
                    .all(|v| v.is_finite())
            );
        }
    }

    #[test]
    fn any_input_within_the_accepted_ranges_is_answered_without_a_panic() {
        // Coordinates and thresholds at and inside the edges of what decoding lets through
        // (`MAX_ABS_COORDINATE`, the request's threshold range), mixed within one pair.
        use crate::core::pair::MAX_ABS_COORDINATE;
        let mut rng = StdRng::seed_from_u64(21);
        let scales = [0.0, 1e-6, 1.0, 1e3, f64::from(MAX_ABS_COORDINATE)];
        for round in 0..40 {
            let n = [3, 7, 64, 300][round % 4];
            let values: Vec<f32> = (0..6 * n)
                .map(|_| {
                    let scale = scales[rng.random_range(0..scales.len())];
                    (rng.random_range(-1.0..=1.0) * scale) as f32
                })
                .collect();
            let pair = Correspondences::new(values).unwrap();
            let logits: Vec<f32> = (0..n).map(|_| rng.random_range(-50.0..50.0)).collect();
            let threshold = [1e-4f32, 0.1, 10.0][round % 3];
            let c = pair.centre(Centering::PerCloudMean);
            for estimator in ESTIMATORS {
                let opts = SolveOptions {
                    inlier_threshold: Some(threshold),
                    refine: round % 2 == 0,
                    ..with(estimator)
                };
                let s = solve(&pair, &c, &Vector3::zeros(), &logits, &opts);
                assert!(
                    s.rotation
                        .iter()
                        .chain(s.translation.iter())
                        .all(|v| v.is_finite()),
                    "round {round}"
                );
                assert!(s.inliers.iter().all(|&i| (i as usize) < n));
            }
        }
    }

    #[test]
    fn consensus_recovers_with_a_weak_classifier_and_a_wrong_translation() {
        // 75% outliers, logits that only lean towards the inliers (N(1, 1) vs N(0, 1)), and a
        // network translation 2 m off: the network estimator fails, consensus does not.
        let mut rng = StdRng::seed_from_u64(21);
        for _ in 0..5 {
            let mut case = case(&mut rng, 1000, 750);
            for (i, l) in case.logits.iter_mut().enumerate() {
                let noise: f32 = rng.random_range(-1.7..1.7);
                *l = noise + if i < 250 { 1.0 } else { 0.0 };
            }
            let c = case.pair.centre(Centering::PerCloudMean);
            let t = perfect_net_translation(&case, &c) + Vector3::new(2.0, 0.0, 0.0);
            let s = solve(
                &case.pair,
                &c,
                &t,
                &case.logits,
                &with(Estimator::Consensus),
            );
            assert_recovered(&s, &case, 1e-5);
            let paper = solve(&case.pair, &c, &t, &case.logits, &with(Estimator::Network));
            assert!((paper.translation - case.translation).norm() > 0.5);
        }
    }

    #[test]
    fn compatibility_is_distance_preservation() {
        let mut rng = StdRng::seed_from_u64(25);
        let case = case(&mut rng, 70, 0);
        let all: Vec<usize> = (0..70).collect();
        let exact = Compatibility::new(&case.pair, &all, 0.1, 1);
        // Rows computed in three runs (three threads) are the same rows.
        assert_eq!(
            Compatibility::new(&case.pair, &all, 0.1, 3).bits,
            exact.bits
        );
        for a in 0..70 {
            let expected: Vec<usize> = (0..70).filter(|&b| b != a).collect();
            assert_eq!(exact.neighbours(a), expected);
        }
        assert_eq!(exact.shared(3, 69), 68);
        let mut values: Vec<f32> = (0..70).flat_map(|i| case.pair.row(i).to_vec()).collect();
        values[3] += 5.0; // the first target point moves 5 m
        let moved = Compatibility::new(&Correspondences::new(values).unwrap(), &all, 0.1, 2);
        let of_moved = moved.neighbours(0);
        assert!(of_moved.len() < 10);
        assert!((1..70).all(|b| moved.neighbours(b).contains(&0) == of_moved.contains(&b)));
        assert_eq!(moved.shared(3, 69), 67);
    }

    #[test]
    fn consensus_finds_few_inliers_by_rigidity_alone() {
        // 4% inliers and logits that carry no information: only distance preservation can
        // single the inliers out.
        let mut rng = StdRng::seed_from_u64(27);
        for _ in 0..3 {
            let mut case = case(&mut rng, 1000, 960);
            for l in case.logits.iter_mut() {
                *l = rng.random_range(-1.0..1.0);
            }
            let c = case.pair.centre(Centering::PerCloudMean);
            let s = solve(
                &case.pair,
                &c,
                &Vector3::zeros(),
                &case.logits,
                &SolveOptions::default(),
            );
            assert_recovered(&s, &case, 1e-5);
        }
    }

    #[test]
    fn consensus_matches_its_python_twin_on_hard_pairs() {
        // Written by training/export.py (consensus_case); pytest checks the Python side. The
        // second case is the twin-box scene, where MSAC alone picks a motion 2 m off and the
        // network's hypothesis is that motion; in the third only the network's hypothesis can
        // find the inliers.
        let cases = assert_same_as_python_twin("consensus.json");
        assert_eq!(cases, 3);
    }

    #[test]
    fn consensus_matches_its_python_twin_on_generated_held_out_pairs() {
        // Written by `training.export --twin-pairs` (twin_pairs): fragment pairs, pairs 50
        // frames apart and adjacent frames, with the shipped model's logits and its own estimate.
        let cases = assert_same_as_python_twin("twin-pairs.json");
        assert!(cases >= 24, "{cases} pairs");
    }

    /// Runs every case of the golden file `name` through `consensus` on 1 and 2 threads and
    /// asserts the file's answer: the source, R and t within its tolerance, the very inliers,
    /// and, where the file states the truth, an answer near it. Returns the number of cases.
    fn assert_same_as_python_twin(name: &str) -> usize {
        let golden = crate::core::golden::read(name);
        let numbers = crate::core::golden::numbers;
        let threshold = golden["inlier_threshold_m"].as_f64().unwrap() as f32;
        let tolerance = golden["tolerance"].as_f64().unwrap();
        let cases = golden["cases"].as_array().unwrap();
        for (case, threads) in cases.iter().flat_map(|case| [(case, 1), (case, 2)]) {
            let values = numbers(&case["correspondences"])
                .iter()
                .map(|&v| v as f32)
                .collect();
            let pair = Correspondences::new(values).unwrap();
            let logits: Vec<f32> = numbers(&case["logits"]).iter().map(|&v| v as f32).collect();
            let network = (!case["network"].is_null()).then(|| {
                (
                    Matrix3::from_row_slice(&numbers(&case["network"]["rotation"])),
                    Vector3::from_column_slice(&numbers(&case["network"]["translation"])),
                )
            });
            let threshold = f64::from(threshold);
            let overlap = Overlap::new(&pair, CONSENSUS_OVERLAP_RADIUS * threshold);
            let ((r, t), source, searched, rival) = consensus(
                &pair,
                &logits,
                threshold,
                threads,
                network,
                &overlap,
                Search::FIRST,
            )
            .unwrap();
            assert_eq!(source.as_str(), case["source"].as_str().unwrap());
            let rotation = Matrix3::from_row_slice(&numbers(&case["rotation"]));
            let translation = Vector3::from_column_slice(&numbers(&case["translation"]));
            assert!((r - rotation).abs().max() < tolerance);
            assert!((t - translation).abs().max() < tolerance);
            let inliers: Vec<u32> = numbers(&case["inliers"])
                .iter()
                .map(|&i| i as u32)
                .collect();
            let found: Vec<u32> = inliers_of(&pair, &r, &t, threshold)
                .into_iter()
                .map(|i| i as u32)
                .collect();
            assert_eq!(found, inliers);
            let rmse = rmse_of(&pair, &r, &t, &found);
            let measured = evidence::measure(
                &pair,
                &evidence::Measured {
                    answer: (r, t),
                    inliers: &found,
                    rmse,
                    threshold,
                    logits: &logits,
                    network: network.as_ref(),
                    rival,
                    searched,
                    overlap: &overlap,
                },
            );
            assert_same_evidence(&measured, &case["evidence"]);
            if !case["truth"].is_null() {
                let truth = Matrix3::from_row_slice(&numbers(&case["truth"]["rotation"]));
                assert!((r - truth).abs().max() < 1e-2);
            }
        }
        cases.len()
    }

    /// The evidence `measured` against the Python twin's (`consensus.evidence`), to 1e-6.
    fn assert_same_evidence(measured: &Evidence, twin: &serde_json::Value) {
        let close = |what: &str, a: f64, b: &serde_json::Value| {
            let b = b.as_f64().unwrap();
            assert!(
                (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                "{what}: {a} against the twin's {b}"
            );
        };
        assert_eq!(measured.inliers as u64, twin["inliers"].as_u64().unwrap());
        assert_eq!(measured.searched, twin["searched"].as_bool().unwrap());
        assert_eq!(measured.rival.is_some(), !twin["rival"].is_null());
        if let Some(rival) = measured.rival {
            close("rival support", rival.support, &twin["rival"]["support"]);
            close("rival degrees", rival.degrees, &twin["rival"]["degrees"]);
            close("rival metres", rival.metres, &twin["rival"]["metres"]);
        }
        for (what, value) in [
            ("overlap", measured.overlap),
            ("flatness", measured.flatness),
            ("spread", measured.spread),
            ("observability", measured.observability),
            ("network_degrees", measured.network_degrees),
            ("logit_gap", measured.logit_gap),
            ("rmse_share", measured.rmse_share),
        ] {
            close(what, value, &twin[what]);
        }
    }

    #[test]
    fn candidates_interleave_the_best_with_a_spread_over_the_rest() {
        // Logits rising with the index: the best are the last 512 indices.
        let logits: Vec<f32> = (0..3000).map(|i| i as f32).collect();
        let order = candidates_of(&logits, CONSENSUS_CANDIDATES);
        assert_eq!(order.len(), CONSENSUS_CANDIDATES);
        assert_eq!(&order[..4], &[2999, 0, 2998, 4]); // 4 = 1 * 2487 / 511
        assert_eq!(order[CONSENSUS_CANDIDATES - 1], 2487);
        let mut unique = order.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), order.len());
        // Fewer correspondences than candidates: every one, the best first.
        let small = candidates_of(&logits[..600], CONSENSUS_CANDIDATES);
        assert_eq!(small.len(), 600);
        assert_eq!(&small[..3], &[599, 0, 598]);
        // The spread (indices 0..88) runs out first; the best-scored continue alone.
        assert_eq!((small[176], small[599]), (511, 88));
    }

    #[test]
    fn flags_pack_into_bits_first_lowest() {
        for byte in 0..=255u8 {
            let flags: Vec<u8> = (0..8).map(|i| byte >> i & 1).collect();
            assert_eq!(pack_flags(&flags), u64::from(byte));
        }
    }

    /// `case`'s pair with logits that only lean towards the inliers (`lean` x the perfect
    /// classifier's, plus noise in [-1, 1)), so that every stage of the consensus has work to do.
    fn poorly_ranked(rng: &mut StdRng, n: usize, outliers: usize, lean: f32) -> (Case, Vec<f32>) {
        let case = case(rng, n, outliers);
        let logits = case
            .logits
            .iter()
            .map(|l| lean * l + rng.random_range(-1.0..1.0))
            .collect();
        (case, logits)
    }

    #[test]
    fn consensus_is_the_same_on_every_cpu() {
        // The dispatched build (AVX2 where this CPU has it) against the baseline one, bit for
        // bit, on pairs where the ranking is poor, so every stage has work to do.
        let mut rng = StdRng::seed_from_u64(31);
        for (n, outliers) in [(600, 400), (2560, 2400)] {
            let (case, logits) = poorly_ranked(&mut rng, n, outliers, 0.2);
            for breadth in [Search::FIRST, Search::WIDE] {
                let dispatched = search_with(&case.pair, &logits, 0.1, 1, None, breadth);
                assert!(dispatched.is_ok());
                assert_eq!(
                    dispatched,
                    consensus_portable(
                        &case.pair,
                        &logits,
                        0.1,
                        1,
                        None,
                        &Overlap::new(&case.pair, CONSENSUS_OVERLAP_RADIUS * 0.1),
                        breadth,
                    )
                );
            }
        }
    }

    #[test]
    fn consensus_is_the_same_on_any_number_of_threads() {
        // Poor rankings and few inliers, so that many seeds score alike and the re-ranking's
        // parts each find a winner: the merge order is what is under test.
        let mut rng = StdRng::seed_from_u64(37);
        for (n, outliers) in [(5, 0), (600, 500), (2560, 2460)] {
            let (case, logits) = poorly_ranked(&mut rng, n, outliers, 0.1);
            // With and without the network's hypothesis (here the truth, a little off).
            let network = Some((case.rotation, case.translation + Vector3::repeat(0.01)));
            for (network, breadth) in [None, network]
                .into_iter()
                .flat_map(|n| [(n, Search::FIRST), (n, Search::WIDE)])
            {
                let alone = search_with(&case.pair, &logits, 0.1, 1, network, breadth);
                assert!(alone.is_ok());
                for threads in [2, 3, 8] {
                    let parted = search_with(&case.pair, &logits, 0.1, threads, network, breadth);
                    assert_eq!(parted, alone);
                }
            }
        }
    }

    #[test]
    fn the_networks_estimate_wins_where_only_it_is_right() {
        // 7 inliers among 2560 (indices 0-6), ranked last by the classifier: the candidates'
        // even spread over the low-ranked takes every 4th of them by index, so the search holds
        // two inliers, never the three a fit needs, while the network's own estimate (here the
        // truth, 3 cm off) is polished onto all seven.
        let mut rng = StdRng::seed_from_u64(41);
        let case = case(&mut rng, 2560, 2553);
        let logits: Vec<f32> = case
            .logits
            .iter()
            .map(|&l| {
                if l > 0.0 {
                    -10.0
                } else {
                    rng.random_range(-1.0..1.0)
                }
            })
            .collect();
        let right = |(r, t): &(Matrix3<f64>, Vector3<f64>)| {
            (r - case.rotation).abs().max() < 1e-6 && (t - case.translation).norm() < 1e-6
        };
        let alone = search(&case.pair, &logits, 0.1, 1, None);
        assert!(alone.as_ref().is_ok_and(|(fit, ..)| !right(fit)) || alone.is_err());
        let network = (
            case.rotation,
            case.translation + Vector3::new(0.03, 0.0, 0.0),
        );
        let (fit, source, ..) = search(&case.pair, &logits, 0.1, 1, Some(network)).unwrap();
        assert_eq!(source, Source::Network);
        assert!(right(&fit), "polished onto its inliers: {fit:?}");
    }

    #[test]
    fn the_wide_search_finds_the_inliers_the_first_misses() {
        // 25 inliers among 2560, ranked below every outlier, at indices 1, 5, 9, ...; the 512
        // best-scored are the last 512 rows, so the first search's even spread over the rest
        // takes rows 0, 4, 8, ... and not one inlier. The wide search holds every row and seeds
        // from the low-ranked half too, so a seed's neighbours are its fellow inliers.
        let mut rng = StdRng::seed_from_u64(41);
        let n = 2560;
        let case = case(&mut rng, n, n - 25);
        let inlier_at = |k: usize| 4 * k + 1;
        let mut order: Vec<usize> = (25..n).collect();
        for k in 0..25 {
            order.insert(inlier_at(k), k);
        }
        let rows: Vec<f32> = order
            .iter()
            .flat_map(|&i| case.pair.row(i).to_vec())
            .collect();
        let pair = Correspondences::new(rows).unwrap();
        let logits: Vec<f32> = (0..n)
            .map(|i| match i {
                _ if order[i] < 25 => -10.0,
                _ if i >= n - 512 => rng.random_range(2.0..3.0),
                _ => rng.random_range(-1.0..1.0),
            })
            .collect();
        let right = |(r, t): &(Matrix3<f64>, Vector3<f64>)| {
            (r - case.rotation).abs().max() < 1e-6 && (t - case.translation).norm() < 1e-6
        };
        let first = search(&pair, &logits, 0.1, 1, None);
        assert!(first.as_ref().is_ok_and(|(fit, ..)| !right(fit)) || first.is_err());
        let (fit, source, searched, _) =
            search_with(&pair, &logits, 0.1, 1, None, Search::WIDE).unwrap();
        assert_eq!((source, searched), (Source::Consensus, true));
        assert!(right(&fit), "{fit:?}");
    }

    #[test]
    fn the_wide_search_searches_even_where_the_networks_estimate_verifies() {
        let mut rng = StdRng::seed_from_u64(47);
        let case = case(&mut rng, 600, 300);
        let network = Some((case.rotation, case.translation));
        let (.., searched, _) =
            search_with(&case.pair, &case.logits, 0.1, 1, network, Search::WIDE).unwrap();
        assert!(searched);
    }

    #[test]
    fn the_networks_estimate_that_verifies_is_the_answer_without_a_search() {
        // Half the pair inliers, and the network's estimate the truth 2 cm off: polished onto
        // its inliers it has the support and the overlap, so nothing is searched.
        let mut rng = StdRng::seed_from_u64(47);
        let case = case(&mut rng, 600, 300);
        let network = (
            case.rotation,
            case.translation + Vector3::new(0.02, 0.0, 0.0),
        );
        let ((r, t), source, searched, _) =
            search(&case.pair, &case.logits, 0.1, 1, Some(network)).unwrap();
        assert_eq!((source, searched), (Source::Network, false));
        assert!((r - case.rotation).abs().max() < 1e-6 && (t - case.translation).norm() < 1e-6);
        // Without the network's estimate the search runs and finds the same motion.
        let ((r_s, _), source, searched, _) =
            search(&case.pair, &case.logits, 0.1, 1, None).unwrap();
        assert_eq!((source, searched), (Source::Consensus, true));
        assert!((r_s - r).abs().max() < 1e-6);
        // Through `solve`, with the network's translation exact in the centred frame.
        let c = case.pair.centre(Centering::PerCloudMean);
        let t = perfect_net_translation(&case, &c);
        let run = |estimator| solve(&case.pair, &c, &t, &case.logits, &with(estimator));
        let default = run(Estimator::Consensus);
        assert_eq!(
            (default.source, default.search_skipped),
            (Source::Network, true)
        );
        assert!(!run(Estimator::Network).search_skipped);
    }

    #[test]
    fn the_searchs_answer_wins_where_the_networks_is_wrong() {
        let mut rng = StdRng::seed_from_u64(43);
        let case = case(&mut rng, 600, 400);
        let wrong = (Matrix3::identity(), Vector3::zeros());
        let (fit, source, searched, _) =
            search(&case.pair, &case.logits, 0.1, 1, Some(wrong)).unwrap();
        assert!(searched);
        assert_eq!(source, Source::Consensus);
        assert!((fit.0 - case.rotation).abs().max() < 1e-6);
        // Through `solve`, with the network estimator the answer is always the network's.
        let c = case.pair.centre(Centering::PerCloudMean);
        let t = Vector3::zeros();
        let network = solve(&case.pair, &c, &t, &case.logits, &with(Estimator::Network));
        assert_eq!(network.source, Source::Network);
        let default = solve(
            &case.pair,
            &c,
            &t,
            &case.logits,
            &with(Estimator::Consensus),
        );
        assert_eq!(default.source, Source::Consensus);
        assert!(!default.search_skipped);
    }

    #[test]
    fn consensus_is_deterministic() {
        let mut rng = StdRng::seed_from_u64(23);
        let case = case(&mut rng, 600, 400);
        let c = case.pair.centre(Centering::PerCloudMean);
        let run = || {
            solve(
                &case.pair,
                &c,
                &Vector3::zeros(),
                &case.logits,
                &SolveOptions::default(),
            )
        };
        assert_eq!(run(), run());
    }
}
