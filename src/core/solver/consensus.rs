//! The consensus estimator (the algorithm is described in the module docs of `solver`):
//! candidates, seeded hypotheses, MSAC, and the re-ranking by the scans' overlap.

use super::columns::Columns;
use super::compatibility::Compatibility;
use super::evidence::{
    RIVAL_DEGREES, RIVAL_THRESHOLDS, Rival, degrees_between, metres_between, source_centroid,
};
use super::fit::fit;
use super::overlap::Overlap;
use super::{Invalid, MIN_INLIERS, Motion, Source};
use crate::core::dispatch::{in_parts, with_fastest_instructions};
use crate::core::pair::Correspondences;
use nalgebra::{Matrix3, Vector3};
use std::sync::atomic::{AtomicU64, Ordering};

/// Consensus: seeds and their neighbours come from this many candidates, half of them the
/// highest logits and half spread over the rest...
pub const CONSENSUS_CANDIDATES: usize = 1024;
/// ...the first this many of them (half of each kind) each seed one hypothesis...
pub const CONSENSUS_SEEDS: usize = 256;
/// ...fitted to the seed and up to this many compatible candidates...
pub(super) const CONSENSUS_NEIGHBOURS: usize = 20;
/// ...the best this many distinct ones (`distinct`) are re-fitted to their inliers within
/// these fractions of the threshold...
pub(super) const CONSENSUS_RERANKED: usize = 10;
pub(super) const CONSENSUS_DISTINCT_DEGREES: f64 = 2.0;
pub(super) const CONSENSUS_POLISH_RADII: [f64; 6] = [1.0, 1.0, 0.8, 0.6, 0.5, 0.5];
/// ...and re-ranked by MSAC times the scans' overlap within this fraction of the threshold.
pub(super) const CONSENSUS_OVERLAP_RADIUS: f64 = 0.3;
/// The network's own estimate, polished like a pick, is the answer without any search where
/// its MSAC support is at least this share of the correspondences...
pub(super) const CONSENSUS_SKIP_SUPPORT: f64 = 0.15;
/// ...and the scans coincide under it at least this much (the mean of `overlap`'s two shares):
/// a repeated object's motion can have the support, not the overlap.
pub(super) const CONSENSUS_SKIP_OVERLAP: f64 = 0.4;

/// How wide the consensus searches: how many candidates, how many of them seed a hypothesis,
/// and whether the network's estimate may be the answer without any search.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Search {
    pub candidates: usize,
    pub seeds: usize,
    pub may_skip: bool,
}

impl Search {
    /// Every request's first search.
    pub const FIRST: Search = Search {
        candidates: CONSENSUS_CANDIDATES,
        seeds: CONSENSUS_SEEDS,
        may_skip: true,
    };
    /// The second, where the first answer is not valid (`core::answer`): every correspondence
    /// of the network's N a candidate, four times the seeds, and the network's estimate only as
    /// a contender. Low-inlier pairs are where the first misses: their few inliers rank low.
    pub const WIDE: Search = Search {
        candidates: 2560,
        seeds: 1024,
        may_skip: false,
    };
}

/// The consensus's answer: the motion, the hypothesis it came from, whether the search ran
/// (false where the network's estimate verified first), and the best rival it scored
/// (`evidence::Rival`).
pub(super) type Found = (Motion, Source, bool, Option<Rival>);
/// Hypothesise-and-verify over the highest logits, hypotheses from rigidity (see the module
/// docs), unless the network's estimate verifies on its own. Fails when no seed has two
/// compatible neighbours (too few inliers at this threshold) or none of their sets is a proper
/// triangle (degenerate geometry).
///
/// The three loops that dominate its time (compatibility rows, seeds, re-ranking) split over
/// `threads` threads, the caller's and scoped helpers; the parts are merged in the order one
/// thread would have visited them, so every thread count gives the same answer.
pub(super) fn consensus(
    pair: &Correspondences,
    logits: &[f32],
    threshold: f64,
    threads: usize,
    network: Option<Motion>,
    overlap: &Overlap,
    search: Search,
) -> Result<Found, Invalid> {
    with_fastest_instructions(
        #[inline(always)]
        || consensus_portable(pair, logits, threshold, threads, network, overlap, search),
    )
}

/// One seed's hypothesis: its MSAC score, the seed's rank, the fit.
pub(super) struct Hypothesis {
    pub(super) score: f64,
    pub(super) seed: usize,
    pub(super) rotation: Matrix3<f64>,
    pub(super) translation: Vector3<f64>,
}

#[inline(always)]
pub(super) fn consensus_portable(
    pair: &Correspondences,
    logits: &[f32],
    threshold: f64,
    threads: usize,
    network: Option<Motion>,
    overlap: &Overlap,
    search: Search,
) -> Result<Found, Invalid> {
    let parts = threads.max(1);
    let columns = &Columns::of(pair);
    // The network's estimate, polished and scored once: the answer at once where it verifies
    // on its own, else the last contender of the re-ranking (so that a tie goes to the search's).
    let network = network.map(|(r, t)| {
        let (r, t) = polish(pair, columns, r, t, threshold);
        let support = columns.msac(&r, &t, threshold);
        let shares = overlap.forward(&r, &t) + overlap.backward(&r, &t);
        (r, t, support, shares)
    });
    if let Some((r, t, support, shares)) = network
        && search.may_skip
        && support >= CONSENSUS_SKIP_SUPPORT * pair.len() as f64
        && 0.5 * shares >= CONSENSUS_SKIP_OVERLAP
    {
        return Ok(((r, t), Source::Network, false, None));
    }
    let candidates = &candidates_of(logits, search.candidates);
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
                search.seeds,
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
    for &Hypothesis {
        rotation: r,
        translation: t,
        ..
    } in &hypotheses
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
    if picked.is_empty() && network.is_none() {
        return Err(if degenerate {
            Invalid::DegenerateGeometry
        } else {
            Invalid::TooFewInliers
        });
    }
    let picked = &picked;
    let reached = &AtomicU64::new(0.0f64.to_bits());
    // At least one part even with no pick: the network's estimate may be all there is.
    let reranking_parts = parts.min(picked.len()).max(1);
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
    let mut best: Option<(f64, Matrix3<f64>, Vector3<f64>, Source)> = None;
    let network = network.map(|(r, t, support, shares)| (support * shares, r, t, Source::Network));
    let contenders = winners
        .into_iter()
        .map(|(_, score, r, t)| (score, r, t, Source::Consensus));
    for contender in contenders.chain(network) {
        if best.as_ref().is_none_or(|(most, ..)| contender.0 > *most) {
            best = Some(contender);
        }
    }
    let (_, rotation, translation, source) =
        best.expect("a search's pick or the network's estimate");
    let answer = (rotation, translation);
    let rival = rival_of(pair, columns, &hypotheses, &answer, threshold);
    Ok((answer, source, true, rival))
}

/// The best-scored hypothesis that is a distinct motion from the answer (`evidence::Rival`);
/// `hypotheses` are sorted best first.
fn rival_of(
    pair: &Correspondences,
    columns: &Columns,
    hypotheses: &[Hypothesis],
    answer: &Motion,
    threshold: f64,
) -> Option<Rival> {
    let at = source_centroid(pair);
    hypotheses.iter().find_map(|h| {
        let motion = (h.rotation, h.translation);
        let degrees = degrees_between(&answer.0, &h.rotation);
        let metres = metres_between(answer, &motion, &at);
        (degrees > RIVAL_DEGREES || metres > RIVAL_THRESHOLDS * threshold).then(|| {
            let support = columns.msac(&answer.0, &answer.1, threshold);
            Rival {
                support: h.score / support.max(f64::MIN_POSITIVE),
                degrees,
                metres,
            }
        })
    })
}

/// The hypotheses of seeds `part`, `part + parts`, ... (the first `seeds` candidates): each seed fitted with its best-ranked
/// compatible neighbours, scored by MSAC. Also whether any of their sets was degenerate.
#[inline(always)]
pub(super) fn seed_hypotheses(
    pair: &Correspondences,
    columns: &Columns,
    compatible: &Compatibility,
    candidates: &[usize],
    seeds: usize,
    threshold: f64,
    (part, parts): (usize, usize),
) -> (Vec<Hypothesis>, bool) {
    let seeds = candidates.len().min(seeds);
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
pub(super) fn best_by_overlap(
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
pub(super) fn distinct(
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
pub(super) fn polish(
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

/// Candidate indices in seed order: the best-scored half of `count` (ties by index) interleaved with an even spread over the others (ascending index, every
/// `(L-1)/(M-1)`-th). The spread keeps inliers the network ranks low within reach
/// (training/README.md measures the mix against the best-scored alone).
pub(super) fn candidates_of(logits: &[f32], count: usize) -> Vec<usize> {
    let mut ranked: Vec<usize> = (0..logits.len()).collect();
    ranked.sort_by(|&a, &b| logits[b].total_cmp(&logits[a]).then(a.cmp(&b)));
    let (top, rest) = ranked.split_at_mut(logits.len().min(count / 2));
    rest.sort_unstable();
    let room = count - top.len();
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
