//! A static k-d tree: exact nearest-neighbour and hybrid (k nearest within a radius) searches
//! over points that do not change once built: 3-D for the scans, 33-D for FPFH descriptors.
//!
//! Our own rather than a crate's: `kiddo` pulls a thread pool and a coroutine library, and the
//! answer must be the same set *in the same order* on every CPU and thread count, which needs a
//! total order on ties. Neighbours are ranked by `(squared distance, index)`, so a result never
//! depends on how the tree happened to split: it is what a brute-force scan sorted the same way
//! would return.

use std::cmp::{Ordering, Reverse};
use std::collections::BinaryHeap;

/// Points per leaf: in 3-D small enough that leaves are scanned in a few cache lines; in many
/// dimensions larger, so that a bounded walk (`nearest_within_checks`) spends its budget on
/// points rather than on the branches between leaves.
const fn leaf<const D: usize>() -> usize {
    if D > BOUNDED_FROM { 32 } else { 8 }
}

#[derive(Debug, Clone)]
enum Node {
    /// `order[start..end]` are the leaf's points.
    Leaf { start: u32, end: u32 },
    /// Points with `p[axis] <= value` are on the left (ties may sit on either side; searches
    /// visit both sides whenever the splitting plane is within the current bound).
    Split {
        axis: u8,
        value: f64,
        left: u32,
        right: u32,
    },
}

/// A neighbour: the point's index in the cloud the tree was built on and its squared distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub index: usize,
    pub distance2: f64,
}

impl Neighbour {
    /// By squared distance, then index. A squared distance is never negative, and the bits of
    /// non-negative floats order as the floats do.
    fn rank(&self, other: &Self) -> Ordering {
        (self.distance2.to_bits(), self.index).cmp(&(other.distance2.to_bits(), other.index))
    }
}

#[derive(Debug, Clone)]
pub struct KdTree<const D: usize = 3> {
    points: Vec<[f64; D]>,
    /// Indices into `points`, permuted so that each leaf's points are contiguous.
    order: Vec<u32>,
    /// `points` again, in `order`: a search reads each leaf's points from one run of memory
    /// rather than from as many scattered places as it has points. A second copy of the
    /// points, for a third less time in the bounded walk over FPFH descriptors.
    by_leaf: Vec<[f64; D]>,
    nodes: Vec<Node>,
    /// The dimensions by falling spread over the points (ties by index): the order in which a
    /// many-dimensional search bounds a point's distance before it computes it (in order, and
    /// unread, below `BOUNDED_FROM` dimensions).
    widest_first: [usize; D],
}

impl<const D: usize> KdTree<D> {
    /// Builds the tree over a copy of `points` (see [`KdTree::from_vec`]).
    pub fn new(points: &[[f64; D]]) -> Self {
        Self::from_vec(points.to_vec())
    }

    /// Builds the tree over `points` (finite coordinates; at most `u32::MAX` points), which it
    /// keeps in their order (`points`), and a copy in the leaves' order for its searches.
    pub fn from_vec(points: Vec<[f64; D]>) -> Self {
        let n = points.len();
        let widest_first = if D > BOUNDED_FROM {
            widest_first(&points)
        } else {
            std::array::from_fn(|k| k)
        };
        let mut tree = Self {
            points,
            order: (0..n as u32).collect(),
            by_leaf: Vec::new(),
            nodes: Vec::with_capacity(2 * n / leaf::<D>() + 1),
            widest_first,
        };
        if n > 0 {
            tree.build(0, n);
        }
        tree.by_leaf = tree
            .order
            .iter()
            .map(|&i| tree.points[i as usize])
            .collect();
        tree
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The points the tree was built on, in their original order.
    pub fn points(&self) -> &[[f64; D]] {
        &self.points
    }

    fn build(&mut self, start: usize, end: usize) -> u32 {
        let id = self.nodes.len() as u32;
        if end - start <= leaf::<D>() {
            self.nodes.push(Node::Leaf {
                start: start as u32,
                end: end as u32,
            });
            return id;
        }
        let axis = self.widest_axis(start, end);
        let mid = start + (end - start) / 2;
        let points = &self.points;
        // A total order (coordinate, then index) makes the split, and so the tree, the same
        // on every run.
        self.order[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
            points[a as usize][axis]
                .total_cmp(&points[b as usize][axis])
                .then(a.cmp(&b))
        });
        let value = points[self.order[mid] as usize][axis];
        self.nodes.push(Node::Leaf { start: 0, end: 0 });
        let left = self.build(start, mid);
        let right = self.build(mid, end);
        self.nodes[id as usize] = Node::Split {
            axis: axis as u8,
            value,
            left,
            right,
        };
        id
    }

    fn widest_axis(&self, start: usize, end: usize) -> usize {
        let mut lo = [f64::INFINITY; D];
        let mut hi = [f64::NEG_INFINITY; D];
        for &i in &self.order[start..end] {
            let p = &self.points[i as usize];
            for k in 0..D {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        (0..D)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])).then(b.cmp(&a)))
            .unwrap_or(0)
    }

    /// The nearest point strictly within `radius` of `query`, if any: `hybrid`'s first with
    /// `max_nn` 1, by a walk that keeps only the best point so far (no list to trim and sort,
    /// which is most of the cost of a one-neighbour search: ICP makes one per scan point and
    /// iteration).
    pub fn nearest(&self, query: &[f64; D], radius: f64) -> Option<Neighbour> {
        if self.points.is_empty() {
            return None;
        }
        let mut nearest = Nearest {
            radius2: radius * radius,
            best: None,
        };
        self.search(0, 0.0, query, &mut [0.0; D], &mut nearest);
        nearest.best
    }

    /// The at most `max_nn` nearest points strictly within `radius` of `query`, nearest first
    /// (ties by index), into `out` (cleared first). `radius` may be infinite. The strict
    /// bound and the order are those of Open3D's `KDTreeSearchParamHybrid`.
    pub fn hybrid(&self, query: &[f64; D], radius: f64, max_nn: usize, out: &mut Vec<Neighbour>) {
        out.clear();
        if self.points.is_empty() || max_nn == 0 {
            return;
        }
        let mut search = Search {
            radius2: radius * radius,
            max_nn,
            found: out,
            worst: None,
        };
        self.search(0, 0.0, query, &mut [0.0; D], &mut search);
        search.trim();
        // `rank`'s order in two steps: distance bits alone, then the rare runs of equal
        // distances by index.
        out.sort_unstable_by_key(|n| n.distance2.to_bits());
        for ties in out.chunk_by_mut(|a, b| a.distance2 == b.distance2) {
            if ties.len() > 1 {
                ties.sort_unstable_by_key(|n| n.index);
            }
        }
    }

    /// Visits `node`, whose region is at least `lower2` (squared) from `query`: the sum of
    /// `offsets`, a lower bound per axis (Arya and Mount's incremental distance, which is what
    /// keeps a 33-D search from visiting most of the tree), offering `keep` every point strictly
    /// within its radius and bound.
    fn search(
        &self,
        node: u32,
        lower2: f64,
        query: &[f64; D],
        offsets: &mut [f64; D],
        keep: &mut impl Keep,
    ) {
        match self.nodes[node as usize] {
            Node::Leaf { start, end } => {
                for j in start as usize..end as usize {
                    let (i, point) = (self.order[j], &self.by_leaf[j]);
                    let Some(distance2) = self.distance2_within(point, query, keep.bound()) else {
                        continue;
                    };
                    if distance2 < keep.radius2() {
                        keep.offer(Neighbour {
                            index: i as usize,
                            distance2,
                        });
                    }
                }
            }
            Node::Split {
                axis,
                value,
                left,
                right,
            } => {
                let axis = axis as usize;
                let diff = query[axis] - value;
                let (near, far) = sides(diff, left, right);
                self.search(near, lower2, query, offsets, keep);
                // The far side lies beyond the splitting plane: along this axis it is at least
                // |diff| away, which replaces the parent's bound there (never smaller, as the
                // query is on the near side). With ties allowed on both sides of the plane,
                // and ties ranked by index, the far side is visited even at equality.
                let old = offsets[axis];
                let far2 = lower2 - old + diff * diff;
                if may_hold(far2, keep.bound()) {
                    offsets[axis] = diff * diff;
                    self.search(far, far2, query, offsets, keep);
                    offsets[axis] = old;
                }
            }
        }
    }
}

impl<const D: usize> KdTree<D> {
    /// The nearest point among those a best-bin-first walk measures (Beis and Lowe): the
    /// query's own leaf first, then always the unvisited branch nearest the query, until the
    /// next is farther than the best point found (the answer is then exact, ties by index
    /// included) or `checks` points have been measured (the answer is then a near one; the
    /// last leaf is finished). Its cost is bounded whatever the points, where an exact search
    /// in many dimensions, or among near-identical points, visits most of the tree. Branches
    /// are ranked by `(bound, node)`, so the walk and its answer are the same on every run.
    /// `walk` holds the walk's state, kept between lookups so that they allocate nothing.
    #[inline(always)]
    pub fn nearest_within_checks(
        &self,
        query: &[f64; D],
        checks: usize,
        walk: &mut Walk,
    ) -> Option<Neighbour> {
        if self.points.is_empty() {
            return None;
        }
        let Walk { links, branches } = walk;
        links.clear();
        branches.clear();
        branches.push(Reverse((0u64, 0u32, NO_LINK)));
        let mut best: Option<Neighbour> = None;
        let mut measured = 0;
        while let Some(Reverse((bound_bits, mut node, link))) = branches.pop() {
            let lower2 = f64::from_bits(bound_bits);
            if measured >= checks || best.is_some_and(|b| !may_hold(lower2, b.distance2)) {
                break;
            }
            loop {
                match self.nodes[node as usize] {
                    Node::Leaf { start, end } => {
                        for j in start as usize..end as usize {
                            let (i, point) = (self.order[j], &self.by_leaf[j]);
                            measured += 1;
                            let limit = best.map_or(f64::INFINITY, |b| b.distance2);
                            let Some(distance2) = self.distance2_within(point, query, limit) else {
                                continue;
                            };
                            let candidate = Neighbour {
                                index: i as usize,
                                distance2,
                            };
                            if best.is_none_or(|b| candidate.rank(&b) == Ordering::Less) {
                                best = Some(candidate);
                            }
                        }
                        break;
                    }
                    Node::Split {
                        axis,
                        value,
                        left,
                        right,
                    } => {
                        let diff = query[axis as usize] - value;
                        let (near, far) = sides(diff, left, right);
                        let far2 = lower2 - offset_on(links, link, axis) + diff * diff;
                        // A branch beyond the best point found so far can hold no nearer one.
                        if best.is_none_or(|b| may_hold(far2, b.distance2)) {
                            links.push(Link {
                                previous: link,
                                axis,
                                offset2: diff * diff,
                            });
                            let far_link = links.len() as u32 - 1;
                            branches.push(Reverse((far2.to_bits(), far, far_link)));
                        }
                        node = near;
                    }
                }
            }
        }
        best
    }
}

/// The child of a split on the query's side (`diff`: the query's coordinate less the split's
/// value), then the other; a query on the plane takes the left, where points on it may lie.
#[inline(always)]
fn sides(diff: f64, left: u32, right: u32) -> (u32, u32) {
    if diff <= 0.0 {
        (left, right)
    } else {
        (right, left)
    }
}

/// Whether a branch whose points are at least `lower2` away (squared) may hold one within
/// `bound`. The slack absorbs the rounding of the running sum, so that a bound which rounds a
/// hair high never hides a point at exactly `bound`, the current worst or best distance.
#[inline(always)]
fn may_hold(lower2: f64, bound: f64) -> bool {
    lower2 * (1.0 - 1e-9) <= bound
}

/// The state of a best-bin-first walk (`KdTree::nearest_within_checks`), reused from one lookup
/// to the next. A branch's bound is the incremental distance of `search`: per axis the query's
/// distance to the last plane crossed on it, summed. Each crossing is a link to the crossing
/// before it (`Link`), so a branch carries one index, not a copy of the sums.
#[derive(Default)]
pub struct Walk {
    links: Vec<Link>,
    /// Unvisited branches by `(bound bits, node)`, nearest first, with their last crossing.
    branches: BinaryHeap<Reverse<(u64, u32, u32)>>,
}

/// One plane a branch of `nearest_within_checks` lies beyond: its axis, the query's squared
/// distance to it, and the crossing before it on the way from the root.
struct Link {
    previous: u32,
    axis: u8,
    offset2: f64,
}

const NO_LINK: u32 = u32::MAX;

/// The squared distance to the last plane crossed on `axis` on the way to `link`, 0 if none.
fn offset_on(links: &[Link], mut link: u32, axis: u8) -> f64 {
    while link != NO_LINK {
        let l = &links[link as usize];
        if l.axis == axis {
            return l.offset2;
        }
        link = l.previous;
    }
    0.0
}

/// What a search (`KdTree::search`) keeps of the points it is offered.
trait Keep {
    /// Points are offered only strictly within this (squared).
    fn radius2(&self) -> f64;
    /// Nor beyond this (squared): the radius, or what is kept already bounds it.
    fn bound(&self) -> f64;
    fn offer(&mut self, candidate: Neighbour);
}

/// `KdTree::nearest`'s: the best point so far.
struct Nearest {
    radius2: f64,
    best: Option<Neighbour>,
}

impl Keep for Nearest {
    fn radius2(&self) -> f64 {
        self.radius2
    }

    fn bound(&self) -> f64 {
        self.best.map_or(self.radius2, |b| b.distance2)
    }

    fn offer(&mut self, candidate: Neighbour) {
        if self
            .best
            .is_none_or(|b| candidate.rank(&b) == Ordering::Less)
        {
            self.best = Some(candidate);
        }
    }
}

/// `KdTree::hybrid`'s: `found` is unsorted; once it has held `max_nn` points it is trimmed to
/// the best `max_nn` whenever it doubles, and `worst`, the last of those, bounds both what is
/// kept and which branches are visited. A selection every `max_nn` insertions is cheaper than a
/// heap's sifting on every one, and surface scans rarely have `max_nn` points within the radius
/// at all.
struct Search<'a> {
    radius2: f64,
    max_nn: usize,
    found: &'a mut Vec<Neighbour>,
    worst: Option<Neighbour>,
}

impl Keep for Search<'_> {
    fn radius2(&self) -> f64 {
        self.radius2
    }

    fn bound(&self) -> f64 {
        self.worst.map_or(self.radius2, |w| w.distance2)
    }

    fn offer(&mut self, candidate: Neighbour) {
        if self
            .worst
            .is_some_and(|w| candidate.rank(&w) != Ordering::Less)
        {
            return;
        }
        self.found.push(candidate);
        if self.found.len() >= self.max_nn.saturating_mul(2) {
            self.trim();
        }
    }
}

impl Search<'_> {
    /// Keeps the best `max_nn` of `found` (in no particular order) and notes the worst of them.
    fn trim(&mut self) {
        if self.found.len() <= self.max_nn {
            return;
        }
        let last = self.max_nn - 1;
        self.found.select_nth_unstable_by(last, Neighbour::rank);
        self.found.truncate(self.max_nn);
        self.worst = Some(self.found[last]);
    }
}

impl<const D: usize> KdTree<D> {
    /// Squared Euclidean distance ([`distance2`]: the same rounding everywhere), or `None`
    /// where it exceeds `limit`. In more than [`BOUNDED_FROM`] dimensions a lower bound comes
    /// first: the partial sum over the widest dimensions, looked at every 4, rejects most points
    /// of a leaf after a few of them. The bound sums in another order than the distance (four
    /// running sums, so that each term does not wait on the last), so it rejects only when it
    /// passes `limit` by far more than the two sums' rounding can differ (33 terms: about 1e-14
    /// relative); what it keeps is summed again, in the distance's order.
    #[inline(always)]
    fn distance2_within(&self, a: &[f64; D], b: &[f64; D], limit: f64) -> Option<f64> {
        if D > BOUNDED_FROM {
            let reject = limit * (1.0 + 1e-9);
            let mut partial = [0.0; LANES];
            for (block, dims) in self.widest_first.chunks(LANES).enumerate() {
                for (lane, &k) in dims.iter().enumerate() {
                    let d = a[k] - b[k];
                    partial[lane] += d * d;
                }
                if block < D / LANES && total(&partial) > reject {
                    return None;
                }
            }
        }
        let sum = distance2(a, b);
        (sum <= limit).then_some(sum)
    }
}

/// Dimensions from which a distance is bounded before it is computed (3-D never is).
const BOUNDED_FROM: usize = 8;

/// Running sums of a many-dimensional distance.
const LANES: usize = 4;

/// Squared Euclidean distance. Up to [`BOUNDED_FROM`] dimensions summed in dimension order;
/// beyond, in [`LANES`] running sums (dimension `k` into sum `k % LANES`), added pairwise, then
/// the dimensions past the last full group in order: independent sums that vectorise, in one
/// order fixed by the code, so every CPU gives the same bits.
#[inline(always)]
fn distance2<const D: usize>(a: &[f64; D], b: &[f64; D]) -> f64 {
    if D <= BOUNDED_FROM {
        let mut sum = 0.0;
        for k in 0..D {
            let d = a[k] - b[k];
            sum += d * d;
        }
        return sum;
    }
    let mut lanes = [0.0; LANES];
    let full = D / LANES * LANES;
    for (x, y) in a[..full]
        .chunks_exact(LANES)
        .zip(b[..full].chunks_exact(LANES))
    {
        for lane in 0..LANES {
            let d = x[lane] - y[lane];
            lanes[lane] += d * d;
        }
    }
    let mut sum = total(&lanes);
    for k in full..D {
        let d = a[k] - b[k];
        sum += d * d;
    }
    sum
}

/// The running sums added pairwise, in the one order both the bound and the distance use.
#[inline(always)]
fn total(lanes: &[f64; LANES]) -> f64 {
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3])
}

fn widest_first<const D: usize>(points: &[[f64; D]]) -> [usize; D] {
    let n = points.len().max(1) as f64;
    let mean: [f64; D] = std::array::from_fn(|k| points.iter().map(|p| p[k]).sum::<f64>() / n);
    let spread: [f64; D] =
        std::array::from_fn(|k| points.iter().map(|p| (p[k] - mean[k]).powi(2)).sum::<f64>());
    let mut order: [usize; D] = std::array::from_fn(|k| k);
    order.sort_by(|&a, &b| spread[b].total_cmp(&spread[a]).then(a.cmp(&b)));
    order
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    fn brute<const D: usize>(
        points: &[[f64; D]],
        q: &[f64; D],
        radius: f64,
        max_nn: usize,
    ) -> Vec<Neighbour> {
        let mut all: Vec<Neighbour> = points
            .iter()
            .enumerate()
            .map(|(index, p)| Neighbour {
                index,
                distance2: distance2(p, q),
            })
            .filter(|n| n.distance2 < radius * radius)
            .collect();
        all.sort_by(|a, b| a.rank(b));
        all.truncate(max_nn);
        all
    }

    #[test]
    fn hybrid_search_is_a_sorted_brute_force_scan_ties_included() {
        let mut rng = StdRng::seed_from_u64(7);
        // Points on a coarse lattice: many exact distance ties and coordinates equal to a split.
        let points: Vec<[f64; 3]> = (0..3000)
            .map(|_| {
                [
                    rng.random_range(0..20) as f64 * 0.1,
                    rng.random_range(0..20) as f64 * 0.1,
                    rng.random_range(0..5) as f64 * 0.1,
                ]
            })
            .collect();
        let tree = KdTree::new(&points);
        let mut out = Vec::new();
        for _ in 0..300 {
            let q = [
                rng.random_range(-0.2..2.2),
                rng.random_range(-0.2..2.2),
                rng.random_range(-0.2..0.7),
            ];
            for (radius, k) in [(0.25, 30), (0.5, 100), (f64::INFINITY, 1), (0.05, 5)] {
                tree.hybrid(&q, radius, k, &mut out);
                assert_eq!(out, brute(&points, &q, radius, k));
            }
            for radius in [0.05, 0.1, 0.25, f64::INFINITY] {
                let nearest = tree.nearest(&q, radius);
                assert_eq!(nearest, brute(&points, &q, radius, 1).first().copied());
            }
        }
        // A query on a point finds it first, at distance zero.
        tree.hybrid(&points[17], 0.3, 10, &mut out);
        assert_eq!(out[0].distance2, 0.0);
    }

    #[test]
    fn searches_in_many_dimensions_are_the_brute_force_answer() {
        let mut rng = StdRng::seed_from_u64(3);
        // Histogram-like descriptors: non-negative, mostly in a few bins.
        let mut descriptor = || {
            let mut d = [0.0f64; 33];
            for _ in 0..6 {
                d[rng.random_range(0..33)] += rng.random_range(0.0..50.0f64).round();
            }
            d
        };
        // Repeats among them: equal distances, which the bound must not cut at the limit.
        let mut points: Vec<[f64; 33]> = (0..2000).map(|_| descriptor()).collect();
        points.extend_from_within(..300);
        let tree = KdTree::new(&points);
        let mut out = Vec::new();
        for _ in 0..200 {
            let q = descriptor();
            let got = tree.nearest(&q, f64::INFINITY);
            assert_eq!(got, brute(&points, &q, f64::INFINITY, 1).first().copied());
            tree.hybrid(&q, 60.0, 7, &mut out);
            assert_eq!(out, brute(&points, &q, 60.0, 7));
        }
        tree.hybrid(&points[5], f64::INFINITY, 3, &mut out);
        assert_eq!(out, brute(&points, &points[5], f64::INFINITY, 3));
        assert_eq!((out[0].distance2, out[1].distance2), (0.0, 0.0));
    }

    #[test]
    fn a_bounded_walk_is_exact_within_its_budget_and_near_beyond_it() {
        let mut rng = StdRng::seed_from_u64(11);
        let mut descriptor =
            || -> [f64; 33] { std::array::from_fn(|_| rng.random_range(0.0..10.0f64).round()) };
        let mut points: Vec<[f64; 33]> = (0..3000).map(|_| descriptor()).collect();
        points.extend_from_within(..200);
        let tree = KdTree::new(&points);
        let queries: Vec<[f64; 33]> = (0..200).map(|_| descriptor()).collect();
        let mut found = 0;
        // One walk's state for every lookup, as the matching keeps it.
        let mut walk = Walk::default();
        for q in &queries {
            let exact = brute(&points, q, f64::INFINITY, 1)[0];
            // A budget beyond every point: the exact answer, ties by index.
            assert_eq!(
                tree.nearest_within_checks(q, points.len(), &mut walk),
                Some(exact)
            );
            // A small one: a real point at its real distance, never nearer than the exact one.
            let near = tree.nearest_within_checks(q, 64, &mut walk).unwrap();
            assert_eq!(near.distance2, distance2(&points[near.index], q));
            assert!(near.rank(&exact) != Ordering::Less);
            found += usize::from(near == exact);
        }
        assert!(
            found < queries.len(),
            "64 checks of 3200 find every exact neighbour"
        );
        // Among identical points every one ties: the walk stops at its budget with the first.
        let same = KdTree::new(&vec![[1.0; 33]; 5000]);
        let first = same
            .nearest_within_checks(&[1.0; 33], 64, &mut walk)
            .unwrap();
        assert_eq!(first.distance2, 0.0);
        assert_eq!(
            same.nearest_within_checks(&[1.0; 33], usize::MAX, &mut walk)
                .unwrap()
                .index,
            0
        );
        assert!(
            KdTree::<33>::new(&[])
                .nearest_within_checks(&[0.0; 33], 8, &mut walk)
                .is_none()
        );
    }

    #[test]
    fn empty_and_degenerate_trees_answer_nothing_or_everything() {
        let empty = KdTree::<3>::new(&[]);
        assert!(empty.nearest(&[0.0; 3], f64::INFINITY).is_none());
        let same = KdTree::new(&[[1.0, 2.0, 3.0]; 50]);
        let mut out = Vec::new();
        same.hybrid(&[1.0, 2.0, 3.0], 0.1, 100, &mut out);
        assert_eq!(out.len(), 50);
        assert!(out.windows(2).all(|w| w[0].index < w[1].index));
    }
}
