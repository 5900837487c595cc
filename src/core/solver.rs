//! R and t from the network's outputs, inlier labels, and the optional refinement.
//!
//! Two estimators. `Network` is the paper's (docs/design.md#network): the network gives the
//! translation, the rotation is the weighted SVD of the centred coordinates with weights
//! `tanh(ReLU(L))`, then the translation is mapped back (`t = t' + c_y - R c_x`). `Consensus`
//! (the default) uses the network's ranking rather than its translation. On the generated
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

use std::sync::atomic::{AtomicU64, Ordering};

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

use crate::core::overlap::Overlap;
use crate::core::pair::{Centre, Correspondences};

/// Consensus and refinement label by residual; without a threshold in the request or the
/// model card they use the indoor inlier label distance (docs/design.md#data-protocol).
pub const DEFAULT_INLIER_THRESHOLD: f32 = 0.1;
/// The inlier thresholds accepted from a request or a model card, in metres: from a
/// millimetre-scale object scan to a coarse outdoor one. Beyond it every row of a room-sized
/// scene is an inlier of any motion; the solver is safe for any value in it.
pub const INLIER_THRESHOLD_RANGE: std::ops::RangeInclusive<f32> = 1.0e-4..=10.0;
const REFINE_ITERATIONS: usize = 10;
const MIN_INLIERS: usize = 3;
/// Below this total weight no correspondence is trusted and R is undetermined.
const MIN_WEIGHT_SUM: f64 = 1e-6;
/// Second singular value below this fraction of the first: rank < 2, R undetermined.
const RANK_TOLERANCE: f64 = 1e-6;

/// Consensus: seeds and their neighbours come from this many candidates, half of them the
/// highest logits and half spread over the rest...
pub const CONSENSUS_CANDIDATES: usize = 1024;
/// ...the first this many of them (half of each kind) each seed one hypothesis...
pub const CONSENSUS_SEEDS: usize = 256;
/// ...fitted to the seed and up to this many compatible candidates...
const CONSENSUS_NEIGHBOURS: usize = 20;
/// ...the best this many distinct ones (`distinct`) are re-fitted to their inliers within
/// these fractions of the threshold...
const CONSENSUS_RERANKED: usize = 10;
const CONSENSUS_DISTINCT_DEGREES: f64 = 2.0;
const CONSENSUS_POLISH_RADII: [f64; 6] = [1.0, 1.0, 0.8, 0.6, 0.5, 0.5];
/// ...and re-ranked by MSAC times the scans' overlap within this fraction of the threshold.
const CONSENSUS_OVERLAP_RADIUS: f64 = 0.3;
/// Correspondences per step of the residual loops (8 f64: one AVX-512 or two AVX2 registers).
const LANES: usize = 8;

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
}

impl Default for SolveOptions {
    fn default() -> Self {
        SolveOptions {
            inlier_threshold: None,
            refine: false,
            estimator: Estimator::default(),
            threads: 1,
        }
    }
}

impl SolveOptions {
    /// Whether inliers are labelled by residual (so a threshold is needed) rather than by logit.
    pub fn labels_by_residual(&self) -> bool {
        self.inlier_threshold.is_some() || self.refine || self.estimator == Estimator::Consensus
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
        }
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
    let residual_threshold =
        f64::from(options.inlier_threshold.unwrap_or(DEFAULT_INLIER_THRESHOLD));
    let threshold = options.labels_by_residual().then_some(residual_threshold);
    let estimate = if pair.len() < MIN_INLIERS {
        Err(Invalid::TooFewCorrespondences)
    } else {
        let network = network_estimate(pair, centre, net_translation, logits);
        match options.estimator {
            Estimator::Network => network.map(|fit| (fit, Source::Network)),
            Estimator::Consensus => consensus(
                pair,
                logits,
                residual_threshold,
                options.threads,
                network.ok(),
            ),
        }
    };
    let (mut rotation, mut translation, mut invalid, source) = match estimate {
        Ok(((r, t), source)) => (r, t, None, source),
        Err(reason) => (
            Matrix3::identity(),
            net_translation + centre.target - centre.source,
            Some(reason),
            options.estimator.source(),
        ),
    };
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

    let rmse = (!inliers.is_empty()).then(|| {
        let sum: f64 = inliers
            .iter()
            .map(|&i| residual(pair, &rotation, &translation, i as usize).powi(2))
            .sum();
        (sum / inliers.len() as f64).sqrt()
    });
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
    Solution {
        rotation,
        translation,
        inliers,
        rmse,
        invalid,
        source,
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

/// Least-squares rigid fit (Kabsch, equal weights) to the correspondences `indices`.
#[inline(always)]
fn fit(pair: &Correspondences, indices: &[usize]) -> Result<(Matrix3<f64>, Vector3<f64>), Invalid> {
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

/// Indices of the correspondences within `threshold` of `y = R x + t`, ascending.
fn inliers_of(
    pair: &Correspondences,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    threshold: f64,
) -> Vec<usize> {
    (0..pair.len())
        .filter(|&i| residual(pair, r, t, i) < threshold)
        .collect()
}

/// Hypothesise-and-verify over the highest logits, hypotheses from rigidity (see the module
/// docs). Fails when no seed has two compatible neighbours (too few inliers at this threshold)
/// or none of their sets is a proper triangle (degenerate geometry).
///
/// The three loops that dominate its time (compatibility rows, seeds, re-ranking) split over
/// `threads` threads, the caller's and scoped helpers; the parts are merged in the order one
/// thread would have visited them, so every thread count gives the same answer.
fn consensus(
    pair: &Correspondences,
    logits: &[f32],
    threshold: f64,
    threads: usize,
    network: Option<Motion>,
) -> Result<(Motion, Source), Invalid> {
    with_fastest_instructions(
        #[inline(always)]
        || consensus_portable(pair, logits, threshold, threads, network),
    )
}

/// Runs `work` compiled for x86-64-v3 (AVX2, POPCNT, BMI1: every x86 server CPU since 2013)
/// where the CPU has it, else as built for the baseline target: 4-wide f64 and 8-wide f32
/// vectors for the residual and compatibility loops, one instruction per popcount for
/// second-order compatibility. `work` and the helpers it calls are `#[inline(always)]` so that
/// they compile into the AVX2 copy. Only instruction selection differs: the hot loops are
/// independent IEEE operations in a fixed order, and Rust never fuses a multiply and an add on
/// its own, so both give the same bits (`consensus_is_the_same_on_every_cpu`).
#[inline(always)]
#[allow(unsafe_code)]
fn with_fastest_instructions<T>(work: impl FnOnce() -> T) -> T {
    #[cfg(target_arch = "x86_64")]
    if avx2_available() {
        // SAFETY: `with_avx2` needs the features `avx2_available` has just checked.
        return unsafe { with_avx2(work) };
    }
    work()
}

#[cfg(target_arch = "x86_64")]
fn avx2_available() -> bool {
    std::is_x86_feature_detected!("avx2")
        && std::is_x86_feature_detected!("popcnt")
        && std::is_x86_feature_detected!("bmi1")
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt,bmi1")]
fn with_avx2<T>(work: impl FnOnce() -> T) -> T {
    work()
}

/// `work(part)` for each of `parts` parts, in part order: part 0 on this thread, the others on
/// scoped helper threads. Each part runs through `with_fastest_instructions` again, since a
/// closure that `std::thread` calls is compiled on its own, outside the caller's AVX2 copy.
#[inline(always)]
fn in_parts<T: Send>(parts: usize, work: impl Fn(usize) -> T + Sync) -> Vec<T> {
    if parts <= 1 {
        return vec![work(0)];
    }
    let part_of = |part: usize| {
        with_fastest_instructions(
            #[inline(always)]
            || work(part),
        )
    };
    std::thread::scope(|scope| {
        let part_of = &part_of;
        let helpers: Vec<_> = (1..parts)
            .map(|part| scope.spawn(move || part_of(part)))
            .collect();
        let mut results = vec![part_of(0)];
        results.extend(helpers.into_iter().map(|helper| {
            helper
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
        }));
        results
    })
}

/// One seed's hypothesis: its MSAC score, the seed's rank, the fit.
struct Hypothesis {
    score: f64,
    seed: usize,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
}

#[inline(always)]
fn consensus_portable(
    pair: &Correspondences,
    logits: &[f32],
    threshold: f64,
    threads: usize,
    network: Option<Motion>,
) -> Result<(Motion, Source), Invalid> {
    let parts = threads.max(1);
    let candidates = &candidates_of(logits);
    let columns = &Columns::of(pair);
    let compatible = &Compatibility::new(pair, candidates, threshold, parts);
    let shares = in_parts(
        parts,
        #[inline(always)]
        |part| {
            seed_hypotheses(
                pair,
                columns,
                compatible,
                candidates,
                threshold,
                (part, parts),
            )
        },
    );
    let degenerate = shares.iter().any(|(_, degenerate)| *degenerate);
    let mut hypotheses: Vec<Hypothesis> = shares.into_iter().flat_map(|(h, _)| h).collect();
    // Equal scores keep seed order, as one thread's stable sort would.
    hypotheses.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.seed.cmp(&b.seed)));
    let mut picked: Vec<(Matrix3<f64>, Vector3<f64>)> = Vec::with_capacity(CONSENSUS_RERANKED);
    for Hypothesis {
        rotation: r,
        translation: t,
        ..
    } in hypotheses
    {
        if picked
            .iter()
            .all(|(r_b, t_b)| distinct((&r, &t), (r_b, t_b), threshold))
        {
            picked.push((r, t));
            if picked.len() == CONSENSUS_RERANKED {
                break;
            }
        }
    }
    // The network's own estimate competes last, so that a tie goes to the search's.
    let searched = picked.len();
    picked.extend(network);
    if picked.is_empty() {
        return Err(if degenerate {
            Invalid::DegenerateGeometry
        } else {
            Invalid::TooFewInliers
        });
    }
    let overlap = &Overlap::new(pair, CONSENSUS_OVERLAP_RADIUS * threshold);
    let picked = &picked;
    let reached = &AtomicU64::new(0.0f64.to_bits());
    let reranking_parts = parts.min(picked.len());
    let winners = in_parts(
        reranking_parts,
        #[inline(always)]
        |part| {
            best_by_overlap(
                pair,
                columns,
                overlap,
                picked,
                threshold,
                (part, reranking_parts),
                reached,
            )
        },
    );
    // Each part's winner is the first of its best; the first of theirs is one thread's winner.
    let mut winners: Vec<_> = winners.into_iter().flatten().collect();
    winners.sort_by_key(|(index, ..)| *index);
    let mut best: Option<(usize, f64, Matrix3<f64>, Vector3<f64>)> = None;
    for (index, score, r, t) in winners {
        if best.as_ref().is_none_or(|(_, most, ..)| score > *most) {
            best = Some((index, score, r, t));
        }
    }
    let (index, _, rotation, translation) = best.expect("at least one hypothesis was picked");
    let source = if index < searched {
        Source::Consensus
    } else {
        Source::Network
    };
    Ok(((rotation, translation), source))
}

/// The hypotheses of seeds `part`, `part + parts`, ...: each seed fitted with its best-ranked
/// compatible neighbours, scored by MSAC. Also whether any of their sets was degenerate.
#[inline(always)]
fn seed_hypotheses(
    pair: &Correspondences,
    columns: &Columns,
    compatible: &Compatibility,
    candidates: &[usize],
    threshold: f64,
    (part, parts): (usize, usize),
) -> (Vec<Hypothesis>, bool) {
    let seeds = candidates.len().min(CONSENSUS_SEEDS);
    let mut hypotheses = Vec::with_capacity(seeds.div_ceil(parts));
    let mut degenerate = false;
    let mut ranked = Vec::with_capacity(candidates.len());
    let mut members = Vec::with_capacity(CONSENSUS_NEIGHBOURS + 1);
    for seed in (part..seeds).step_by(parts) {
        compatible.rank_neighbours(seed, &mut ranked);
        let top = ranked.len().min(CONSENSUS_NEIGHBOURS);
        if top > 0 && top < ranked.len() {
            ranked.select_nth_unstable_by(top - 1, |a, b| b.cmp(a));
        }
        ranked[..top].sort_unstable_by(|a, b| b.cmp(a));
        members.clear();
        members.push(candidates[seed]);
        members.extend(
            ranked[..top]
                .iter()
                .map(|&key| candidates[!(key as u32) as usize]),
        );
        if members.len() < MIN_INLIERS {
            continue;
        }
        match fit(pair, &members) {
            Ok((rotation, translation)) => hypotheses.push(Hypothesis {
                score: columns.msac(&rotation, &translation, threshold),
                seed,
                rotation,
                translation,
            }),
            Err(_) => degenerate = true,
        }
    }
    (hypotheses, degenerate)
}

/// Of the picked hypotheses `part`, `part + parts`, ..., each polished, the first with the
/// highest MSAC x overlap: its index among the picked, its score and its fit.
///
/// Each share of the overlap is at most 1, so a fit whose bound cannot beat a score already
/// reached is measured no further: this part's earlier fits (ties go to them) and any part's
/// score so far, `reached` (the bits of a non-negative f64, ordered like the values), which
/// must be beaten outright, since a tie with a later fit must still go to an earlier one.
/// Which fits the shared bound skips depends on timing; the winner does not.
#[inline(always)]
fn best_by_overlap(
    pair: &Correspondences,
    columns: &Columns,
    overlap: &Overlap,
    picked: &[(Matrix3<f64>, Vector3<f64>)],
    threshold: f64,
    (part, parts): (usize, usize),
    reached: &AtomicU64,
) -> Option<(usize, f64, Matrix3<f64>, Vector3<f64>)> {
    let mut best: Option<(usize, f64, Matrix3<f64>, Vector3<f64>)> = None;
    for (index, &(r, t)) in picked.iter().enumerate().skip(part).step_by(parts) {
        let (r, t) = polish(pair, columns, r, t, threshold);
        let cannot_win = |bound: f64| {
            bound < f64::from_bits(reached.load(Ordering::Relaxed))
                || best.as_ref().is_some_and(|(_, most, ..)| bound <= *most)
        };
        let support = columns.msac(&r, &t, threshold);
        if cannot_win(2.0 * support) {
            continue;
        }
        let forward = overlap.forward(&r, &t);
        if cannot_win(support * (forward + 1.0)) {
            continue;
        }
        let score = support * (forward + overlap.backward(&r, &t));
        reached.fetch_max(score.to_bits(), Ordering::Relaxed);
        if best.as_ref().is_none_or(|(_, most, ..)| score > *most) {
            best = Some((index, score, r, t));
        }
    }
    best
}

/// Two hypotheses are distinct if their rotations are over 2 degrees apart or their
/// translations over half the threshold.
fn distinct(
    a: (&Matrix3<f64>, &Vector3<f64>),
    b: (&Matrix3<f64>, &Vector3<f64>),
    threshold: f64,
) -> bool {
    // trace(R_a^T R_b) = 1 + 2 cos(angle between them)
    let trace = a.0.component_mul(b.0).sum();
    trace < 1.0 + 2.0 * CONSENSUS_DISTINCT_DEGREES.to_radians().cos()
        || (a.1 - b.1).norm_squared() > (0.5 * threshold).powi(2)
}

/// Re-fits to the inliers within shrinking fractions of the threshold; keeps the last proper fit.
#[inline(always)]
fn polish(
    pair: &Correspondences,
    columns: &Columns,
    mut rotation: Matrix3<f64>,
    mut translation: Vector3<f64>,
    threshold: f64,
) -> (Matrix3<f64>, Vector3<f64>) {
    for radius in CONSENSUS_POLISH_RADII {
        let inliers = columns.within(&rotation, &translation, radius * threshold);
        if inliers.len() < MIN_INLIERS {
            break;
        }
        match fit(pair, &inliers) {
            Ok((r, t)) => (rotation, translation) = (r, t),
            Err(_) => break,
        }
    }
    (rotation, translation)
}

/// Candidate indices in seed order: the best-scored half of `CONSENSUS_CANDIDATES` (ties by
/// index) interleaved with an even spread over the others (ascending index, every
/// `(L-1)/(M-1)`-th). The spread keeps inliers the network ranks low within reach (on val4 the
/// top 1024 alone gave recall 0.941, this mix 0.945; training/README.md).
fn candidates_of(logits: &[f32]) -> Vec<usize> {
    let mut ranked: Vec<usize> = (0..logits.len()).collect();
    ranked.sort_by(|&a, &b| logits[b].total_cmp(&logits[a]).then(a.cmp(&b)));
    let (top, rest) = ranked.split_at_mut(logits.len().min(CONSENSUS_CANDIDATES / 2));
    rest.sort_unstable();
    let room = CONSENSUS_CANDIDATES - top.len();
    let spread: Vec<usize> = if rest.len() > room {
        (0..room)
            .map(|k| rest[k * (rest.len() - 1) / (room - 1)])
            .collect()
    } else {
        rest.to_vec()
    };
    let mut order = Vec::with_capacity(top.len() + spread.len());
    for i in 0..top.len().max(spread.len()) {
        order.extend(top.get(i).into_iter().chain(spread.get(i)));
    }
    order
}

/// Both clouds as f64 columns: the loops over every correspondence for every hypothesis are
/// the consensus's hot path, and in this layout they vectorise, `LANES` correspondences at a time.
struct Columns {
    source: [Vec<f64>; 3],
    target: [Vec<f64>; 3],
}

impl Columns {
    fn of(pair: &Correspondences) -> Self {
        let column = |k: usize| (0..pair.len()).map(|i| f64::from(pair.row(i)[k])).collect();
        Columns {
            source: std::array::from_fn(column),
            target: std::array::from_fn(|k| column(k + 3)),
        }
    }

    fn len(&self) -> usize {
        self.source[0].len()
    }

    #[inline(always)]
    fn squared_residual(&self, r: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> f64 {
        let [x, y, z] = self.source.each_ref().map(|c| c[i]);
        let [u, v, w] = self.target.each_ref().map(|c| c[i]);
        squared_distance(r, t, [x, y, z], [u, v, w])
    }

    /// `squared_residual` of correspondences `base..base + LANES` at once: fixed-size blocks
    /// carry no bounds checks, so the compiler keeps the lanes in vector registers (indexing
    /// the six columns one element at a time did not vectorise).
    #[inline(always)]
    fn squared_residuals(&self, r: &Matrix3<f64>, t: &Vector3<f64>, base: usize) -> [f64; LANES] {
        let block = |column: &[f64]| -> [f64; LANES] {
            column[base..base + LANES].try_into().expect("LANES wide")
        };
        let [x, y, z] = self.source.each_ref().map(|c| block(c));
        let [u, v, w] = self.target.each_ref().map(|c| block(c));
        std::array::from_fn(|k| squared_distance(r, t, [x[k], y[k], z[k]], [u[k], v[k], w[k]]))
    }

    /// MSAC score: the sum of `max(0, 1 - residual^2 / threshold^2)`.
    #[inline(always)]
    fn msac(&self, r: &Matrix3<f64>, t: &Vector3<f64>, threshold: f64) -> f64 {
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
    fn within(&self, r: &Matrix3<f64>, t: &Vector3<f64>, radius: f64) -> Vec<usize> {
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
fn squared_distance(r: &Matrix3<f64>, t: &Vector3<f64>, x: [f64; 3], y: [f64; 3]) -> f64 {
    let e0 = r[(0, 0)] * x[0] + r[(0, 1)] * x[1] + r[(0, 2)] * x[2] + t[0] - y[0];
    let e1 = r[(1, 0)] * x[0] + r[(1, 1)] * x[1] + r[(1, 2)] * x[2] + t[1] - y[1];
    let e2 = r[(2, 0)] * x[0] + r[(2, 1)] * x[1] + r[(2, 2)] * x[2] + t[2] - y[2];
    e0 * e0 + e1 * e1 + e2 * e2
}

/// Which candidate pairs keep their distance within the threshold under the motion, as one
/// bit set per candidate, so counting shared compatible candidates is a popcount.
struct Compatibility {
    words: usize,
    bits: Vec<u64>,
}

impl Compatibility {
    /// `| |x_a - x_b| - |y_a - y_b| | < threshold` without square roots: with squared
    /// distances `p`, `q` and `s = p + q - threshold^2`, it holds iff `s < 0` or
    /// `s^2 < 4 p q`. In f32, the precision of the coordinates themselves, 64 candidates at a
    /// time into one word, so that the test vectorises (NaN padding past the last candidate
    /// fails it); `training/consensus.py` evaluates the same expression. The rows split into
    /// `parts` runs, one a thread (`in_parts`).
    #[inline(always)]
    fn new(pair: &Correspondences, candidates: &[usize], threshold: f64, parts: usize) -> Self {
        let m = candidates.len();
        let words = m.div_ceil(64);
        let coordinate = |k: usize| -> Vec<f32> {
            let mut column: Vec<f32> = candidates.iter().map(|&i| pair.row(i)[k]).collect();
            column.resize(64 * words, f32::NAN);
            column
        };
        let c: [Vec<f32>; 6] = std::array::from_fn(coordinate);
        let squared_threshold = (threshold * threshold) as f32;
        let rows_per_part = m.div_ceil(parts.max(1)).max(1);
        let rows = in_parts(
            m.div_ceil(rows_per_part),
            #[inline(always)]
            |part: usize| -> Vec<u64> {
                let first = (part * rows_per_part).min(m);
                let mut bits = vec![0u64; (m.min(first + rows_per_part) - first) * words];
                for (row, words_of_a) in bits.chunks_mut(words).enumerate() {
                    Self::fill_row(&c, squared_threshold, first + row, words_of_a);
                }
                bits
            },
        );
        let bits = rows.concat();
        Compatibility { words, bits }
    }

    /// Candidate `a`'s row: bit `b` of `words_of_a` set when `a` and `b` are compatible, `c`
    /// the six coordinate columns padded with NaN to whole words.
    #[inline(always)]
    fn fill_row(c: &[Vec<f32>; 6], squared_threshold: f32, a: usize, words_of_a: &mut [u64]) {
        let [ax, ay, az, bx, by, bz] = std::array::from_fn(|k| c[k][a]);
        for (w, word) in words_of_a.iter_mut().enumerate() {
            let block = |k: usize| -> &[f32; 64] {
                c[k][64 * w..64 * (w + 1)].try_into().expect("64 wide")
            };
            let [x0, x1, x2, y0, y1, y2] = std::array::from_fn(block);
            let mut on = [0u8; 64];
            for (j, flag) in on.iter_mut().enumerate() {
                let (dx, dy, dz) = (x0[j] - ax, x1[j] - ay, x2[j] - az);
                let (ex, ey, ez) = (y0[j] - bx, y1[j] - by, y2[j] - bz);
                let p = dx * dx + dy * dy + dz * dz;
                let q = ex * ex + ey * ey + ez * ez;
                let s = p + q - squared_threshold;
                *flag = u8::from((s < 0.0) | (s * s < 4.0 * p * q));
            }
            *word = on
                .chunks_exact(8)
                .enumerate()
                .fold(0, |acc, (g, eight)| acc | (pack_flags(eight) << (8 * g)));
        }
        words_of_a[a / 64] &= !(1 << (a % 64)); // not compatible with itself
    }

    fn row(&self, a: usize) -> &[u64] {
        &self.bits[a * self.words..(a + 1) * self.words]
    }

    /// The candidates compatible with `a`, ascending.
    #[cfg(test)]
    fn neighbours(&self, a: usize) -> Vec<usize> {
        (0..self.bits.len() / self.words)
            .filter(|&b| self.row(a)[b / 64] >> (b % 64) & 1 == 1)
            .collect()
    }

    /// Into `ranked`, one key per candidate compatible with `seed` and sharing at least one
    /// compatible candidate with it: shared count in the high half, the complement of its
    /// index in the low, so that larger keys rank first and ties go to the better logit.
    #[inline(always)]
    fn rank_neighbours(&self, seed: usize, ranked: &mut Vec<u64>) {
        ranked.clear();
        let row = self.row(seed);
        for (w, &word) in row.iter().enumerate() {
            let mut rest = word;
            while rest != 0 {
                let j = 64 * w + rest.trailing_zeros() as usize;
                rest &= rest - 1;
                let shared = self.shared(seed, j);
                if shared > 0 {
                    ranked.push((u64::from(shared) << 32) | u64::from(!(j as u32)));
                }
            }
        }
    }

    /// How many candidates are compatible with both `a` and `b`.
    #[inline(always)]
    fn shared(&self, a: usize, b: usize) -> u32 {
        self.row(a)
            .iter()
            .zip(self.row(b))
            .map(|(p, q)| (p & q).count_ones())
            .sum()
    }
}

/// Eight 0 / 1 bytes as the low 8 bits, the first byte lowest: the multiplier moves byte `i`
/// to bit `56 + i` without carries.
fn pack_flags(eight: &[u8]) -> u64 {
    let bytes: [u8; 8] = eight.try_into().expect("8 flags");
    u64::from_le_bytes(bytes).wrapping_mul(0x0102_0408_1020_4080) >> 56
}

fn residual(pair: &Correspondences, r: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> f64 {
    (r * pair.source(i) + t - pair.target(i)).norm()
}

/// The rotation minimising `sum w |R x - y|^2`: `H = sum w y x^T = U S V^T`,
/// `R = U diag(1, 1, sign det(U V^T)) V^T`.
fn weighted_rotation(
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

fn has_rank_two(singular: Vector3<f64>) -> bool {
    let mut s = [singular[0], singular[1], singular[2]];
    s.sort_by(|a, b| b.total_cmp(a));
    s.iter().all(|v| v.is_finite()) && s[0] > 0.0 && s[1] > RANK_TOLERANCE * s[0]
}

/// Iteratively reweighted Kabsch on the correspondences within `threshold` of the current
/// transform, with Tukey biweights, until the inlier set stops changing. Keeps the previous
/// transform whenever a step would be undetermined.
fn refine(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::Centering;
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
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/consensus.json");
        let golden: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let numbers = |value: &serde_json::Value| -> Vec<f64> {
            let flat = value.as_array().unwrap().iter();
            flat.flat_map(|v| match v.as_array() {
                Some(row) => row.iter().map(|x| x.as_f64().unwrap()).collect(),
                None => vec![v.as_f64().unwrap()],
            })
            .collect()
        };
        let threshold = golden["inlier_threshold_m"].as_f64().unwrap() as f32;
        let tolerance = golden["tolerance"].as_f64().unwrap();
        let cases = golden["cases"].as_array().unwrap();
        assert_eq!(cases.len(), 3);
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
            let ((r, t), source) =
                consensus(&pair, &logits, threshold.into(), threads, network).unwrap();
            assert_eq!(source.as_str(), case["source"].as_str().unwrap());
            let rotation = Matrix3::from_row_slice(&numbers(&case["rotation"]));
            let translation = Vector3::from_column_slice(&numbers(&case["translation"]));
            assert!((r - rotation).abs().max() < tolerance);
            assert!((t - translation).abs().max() < tolerance);
            let inliers: Vec<u32> = numbers(&case["inliers"])
                .iter()
                .map(|&i| i as u32)
                .collect();
            let found: Vec<u32> = inliers_of(&pair, &r, &t, threshold.into())
                .into_iter()
                .map(|i| i as u32)
                .collect();
            assert_eq!(found, inliers);
            let truth = Matrix3::from_row_slice(&numbers(&case["truth"]["rotation"]));
            assert!((r - truth).abs().max() < 1e-2);
        }
    }

    #[test]
    fn candidates_interleave_the_best_with_a_spread_over_the_rest() {
        // Logits rising with the index: the best are the last 512 indices.
        let logits: Vec<f32> = (0..3000).map(|i| i as f32).collect();
        let order = candidates_of(&logits);
        assert_eq!(order.len(), CONSENSUS_CANDIDATES);
        assert_eq!(&order[..4], &[2999, 0, 2998, 4]); // 4 = 1 * 2487 / 511
        assert_eq!(order[CONSENSUS_CANDIDATES - 1], 2487);
        let mut unique = order.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), order.len());
        // Fewer correspondences than candidates: every one, the best first.
        let small = candidates_of(&logits[..600]);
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
            let dispatched = consensus(&case.pair, &logits, 0.1, 1, None);
            assert!(dispatched.is_ok());
            assert_eq!(
                dispatched,
                consensus_portable(&case.pair, &logits, 0.1, 1, None)
            );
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
            for network in [None, network] {
                let alone = consensus(&case.pair, &logits, 0.1, 1, network);
                assert!(alone.is_ok());
                for threads in [2, 3, 8] {
                    assert_eq!(consensus(&case.pair, &logits, 0.1, threads, network), alone);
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
        let alone = consensus(&case.pair, &logits, 0.1, 1, None);
        assert!(alone.as_ref().is_ok_and(|(fit, _)| !right(fit)) || alone.is_err());
        let network = (
            case.rotation,
            case.translation + Vector3::new(0.03, 0.0, 0.0),
        );
        let (fit, source) = consensus(&case.pair, &logits, 0.1, 1, Some(network)).unwrap();
        assert_eq!(source, Source::Network);
        assert!(right(&fit), "polished onto its inliers: {fit:?}");
    }

    #[test]
    fn the_searchs_answer_wins_where_the_networks_is_wrong() {
        let mut rng = StdRng::seed_from_u64(43);
        let case = case(&mut rng, 600, 400);
        let wrong = (Matrix3::identity(), Vector3::zeros());
        let (fit, source) = consensus(&case.pair, &case.logits, 0.1, 1, Some(wrong)).unwrap();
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
