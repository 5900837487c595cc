//! How well the two scans coincide under a rigid motion: the consensus estimator's last word
//! between well-supported hypotheses (`solver`; `training/consensus.py` is the twin).
//!
//! The correspondences' endpoints sample both scans. Under the true motion the scans coincide
//! where they overlap, while a motion that is wrong but well supported (a box matched to its
//! twin, a symmetric room turned by 90 or 180 degrees) leaves the rest of the scene apart. The
//! score is the share of distinct source points that land within `radius` of a distinct target
//! point, plus the same share the other way round, so it lies in [0, 2].
//!
//! Neighbours are looked up in a dense grid whose cells are at least twice the radius wide: a
//! ball of that radius then meets only the 8 cells on the side of its centre's octant. Cells
//! grow until there are at most `CELLS_PER_POINT` per point: scans are surfaces, so a grid at
//! the radius would be mostly empty cells and cache misses, and spread-out input cannot make it
//! large. Bigger cells cost comparisons, never correctness.

use nalgebra::{Matrix3, Vector3};

use crate::core::pair::Correspondences;

const CELLS_PER_POINT: usize = 8;

pub struct Overlap {
    source: Grid,
    target: Grid,
}

impl Overlap {
    pub fn new(pair: &Correspondences, radius: f64) -> Self {
        let endpoints =
            |offset: usize| (0..pair.len()).map(move |i| &pair.row(i)[offset..offset + 3]);
        Overlap {
            source: Grid::new(distinct(endpoints(0)), radius),
            target: Grid::new(distinct(endpoints(3)), radius),
        }
    }

    /// The share of source points that land near a target point under `y = R x + t`, in [0, 1].
    #[inline(always)]
    pub fn forward(&self, r: &Matrix3<f64>, t: &Vector3<f64>) -> f64 {
        self.target
            .share_within(self.source.points.iter().map(|p| r * p + t))
    }

    /// The same share the other way round, target points mapped back by the inverse motion.
    #[inline(always)]
    pub fn backward(&self, r: &Matrix3<f64>, t: &Vector3<f64>) -> f64 {
        let r_inverse = r.transpose();
        self.source
            .share_within(self.target.points.iter().map(|q| r_inverse * (q - t)))
    }

    /// The overlap of the scans under `y = R x + t`, in [0, 2].
    #[cfg(test)]
    fn score(&self, r: &Matrix3<f64>, t: &Vector3<f64>) -> f64 {
        self.forward(r, t) + self.backward(r, t)
    }
}

/// The distinct points among `rows` (x, y, z each), in f64; `-0.0` and `0.0` are one point.
/// Only the set matters, so they are sorted by their bit patterns, not by value.
fn distinct<'a>(rows: impl Iterator<Item = &'a [f32]>) -> Vec<Vector3<f64>> {
    let bits = |v: f32| u128::from((v + 0.0).to_bits());
    let mut keys: Vec<u128> = rows
        .map(|p| bits(p[0]) << 64 | bits(p[1]) << 32 | bits(p[2]))
        .collect();
    keys.sort_unstable();
    keys.dedup();
    let value = |key: u128, shift: u32| f64::from(f32::from_bits((key >> shift) as u32));
    keys.iter()
        .map(|&key| Vector3::new(value(key, 64), value(key, 32), value(key, 0)))
        .collect()
}

/// Points bucketed by cell, compressed-row style: cell `c` holds `points[starts[c]..starts[c + 1]]`.
struct Grid {
    points: Vec<Vector3<f64>>,
    origin: Vector3<f64>,
    cell: f64,
    dims: [usize; 3],
    starts: Vec<u32>,
    radius_squared: f64,
}

impl Grid {
    fn new(points: Vec<Vector3<f64>>, radius: f64) -> Self {
        let (lower, upper) = points.iter().fold(
            (
                Vector3::repeat(f64::INFINITY),
                Vector3::repeat(f64::NEG_INFINITY),
            ),
            |(lo, hi), p| (lo.inf(p), hi.sup(p)),
        );
        let (origin, extent) = if points.is_empty() {
            (Vector3::zeros(), Vector3::zeros())
        } else {
            (lower, upper - lower)
        };
        // Counted in f64, where no extent or radius can overflow; once the product is within
        // `most_cells`, every count is a small integer and converts exactly. A radius of zero,
        // or one too small to double, starts from the smallest positive cell.
        let dims_at = |cell: f64| extent.map(|e| (e / cell).floor() + 1.0);
        let most_cells = (CELLS_PER_POINT * points.len()).max(1) as f64;
        let mut cell = (2.0 * radius).max(f64::MIN_POSITIVE);
        while dims_at(cell).product() > most_cells {
            cell *= 1.25;
        }
        let dims = dims_at(cell).map(|d| d as usize);
        let mut grid = Grid {
            points: Vec::new(),
            origin,
            cell,
            dims: [dims[0], dims[1], dims[2]],
            starts: vec![0; dims.iter().product::<usize>() + 1],
            radius_squared: radius * radius,
        };
        let cells: Vec<usize> = points
            .iter()
            .map(|p| {
                let [i, j, k] = grid.cell_of(p);
                grid.index(i, j, k)
            })
            .collect();
        for &c in &cells {
            grid.starts[c + 1] += 1;
        }
        for c in 1..grid.starts.len() {
            grid.starts[c] += grid.starts[c - 1];
        }
        let mut next = grid.starts.clone();
        let mut placed = vec![Vector3::zeros(); points.len()];
        for (p, &c) in points.iter().zip(&cells) {
            placed[next[c] as usize] = *p;
            next[c] += 1;
        }
        grid.points = placed;
        grid
    }

    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.dims[1] + j) * self.dims[2] + k
    }

    /// The cell of a point of the grid's own set (at or above `origin`, so the cast floors).
    fn cell_of(&self, p: &Vector3<f64>) -> [usize; 3] {
        std::array::from_fn(|a| ((p[a] - self.origin[a]) / self.cell) as usize)
    }

    /// The share of `queries` with a grid point closer than the radius.
    #[inline(always)]
    fn share_within(&self, queries: impl ExactSizeIterator<Item = Vector3<f64>>) -> f64 {
        let count = queries.len();
        if count == 0 {
            return 0.0;
        }
        let hits = queries.filter(|q| self.has_point_near(q)).count();
        hits as f64 / count as f64
    }

    #[inline(always)]
    fn has_point_near(&self, q: &Vector3<f64>) -> bool {
        // Per axis the centre's cell and its neighbour on the side of the centre's half, as a
        // range clamped to the grid; along the last axis the cells of one (i, j) are adjacent,
        // so their points are one slice.
        let mut range = [(0usize, 0usize); 3];
        for (a, span) in range.iter_mut().enumerate() {
            // In cells, shifted by one so that every cell that can matter is at >= 0 and a
            // truncating cast is the floor (`f64::floor` is a libm call on baseline x86-64).
            let f = (q[a] - self.origin[a]) / self.cell + 1.0;
            let last = self.dims[a] as isize - 1;
            if !(f >= 0.0 && f < (last + 3) as f64) {
                return false;
            }
            let c = f as isize - 1;
            let (lo, hi) = if f - (c + 1) as f64 >= 0.5 {
                (c, c + 1)
            } else {
                (c - 1, c)
            };
            let (lo, hi) = (lo.max(0), hi.min(last));
            if lo > hi {
                return false;
            }
            *span = (lo as usize, hi as usize);
        }
        let [(i0, i1), (j0, j1), (k0, k1)] = range;
        for i in i0..=i1 {
            for j in j0..=j1 {
                let from = self.starts[self.index(i, j, k0)] as usize;
                let to = self.starts[self.index(i, j, k1) + 1] as usize;
                let near = self.points[from..to].iter().any(|p| {
                    let d = q - p;
                    d.x * d.x + d.y * d.y + d.z * d.z < self.radius_squared
                });
                if near {
                    return true;
                }
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    fn pair_of(rows: &[[f32; 6]]) -> Correspondences {
        Correspondences::new(rows.iter().flatten().copied().collect()).unwrap()
    }

    /// The share of `queries` within `radius` of `points`, by brute force.
    fn brute_share(queries: &[Vector3<f64>], points: &[Vector3<f64>], radius: f64) -> f64 {
        let hits = queries
            .iter()
            .filter(|q| {
                points
                    .iter()
                    .any(|p| (*q - p).norm_squared() < radius * radius)
            })
            .count();
        hits as f64 / queries.len() as f64
    }

    #[test]
    fn grid_lookup_agrees_with_brute_force() {
        let mut rng = StdRng::seed_from_u64(5);
        for (radius, spread) in [(0.03, 2.0), (0.1, 0.5), (0.03, 500.0)] {
            let points: Vec<Vector3<f64>> = (0..800)
                .map(|_| Vector3::from_fn(|_, _| rng.random_range(-spread..spread)))
                .collect();
            // Queries near the points, near cell borders and far outside the box.
            let queries: Vec<Vector3<f64>> = (0..2000)
                .map(|q| {
                    let p = points[q % points.len()];
                    p + Vector3::from_fn(|_, _| rng.random_range(-radius..radius))
                        * if q % 7 == 0 { 1e3 } else { 1.0 }
                })
                .collect();
            let grid = Grid::new(points.clone(), radius);
            assert!(grid.dims.iter().product::<usize>() <= CELLS_PER_POINT * points.len());
            let share = grid.share_within(queries.iter().copied());
            assert_eq!(share, brute_share(&queries, &points, radius));
            assert!(share > 0.1 && share < 0.9, "{share}");
        }
    }

    #[test]
    fn extreme_but_finite_input_is_scored_like_brute_force() {
        // Spreads and radii far outside what a request may carry: the grid must stay small
        // and exact for every finite value the core could ever be handed.
        let mut rng = StdRng::seed_from_u64(17);
        let radii = [0.0, f64::MIN_POSITIVE, 1e-19, 1e-4, 0.1, 10.0, 1e30];
        let spreads = [0.0, 1e-6, 1.0, 1e5, 1e19, f64::from(f32::MAX)];
        for (case, (&radius, &spread)) in radii
            .iter()
            .flat_map(|r| spreads.iter().map(move |s| (r, s)))
            .enumerate()
        {
            let n = 1 + case % 40;
            let points: Vec<Vector3<f64>> = (0..n)
                .map(|_| Vector3::from_fn(|_, _| rng.random_range(-1.0..=1.0) * spread))
                .collect();
            let queries: Vec<Vector3<f64>> = points
                .iter()
                .map(|p| p + Vector3::from_fn(|_, _| rng.random_range(-1.0..=1.0) * radius))
                .chain([Vector3::repeat(f64::from(f32::MAX)), Vector3::zeros()])
                .collect();
            let grid = Grid::new(points.clone(), radius);
            assert!(
                grid.dims.iter().product::<usize>() <= CELLS_PER_POINT * n,
                "case {case}"
            );
            assert_eq!(
                grid.share_within(queries.iter().copied()),
                brute_share(&queries, &points, radius),
                "radius {radius}, spread {spread}"
            );
        }
    }

    #[test]
    fn aligned_scans_overlap_fully_and_a_wrong_motion_does_not() {
        let mut rng = StdRng::seed_from_u64(9);
        let rotation = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        let translation = Vector3::new(0.5, -0.2, 1.0);
        let rows: Vec<[f32; 6]> = (0..500)
            .map(|_| {
                let x = Vector3::from_fn(|_, _| rng.random_range(-2.0..2.0));
                let y = rotation * x + translation;
                [x.x, x.y, x.z, y.x, y.y, y.z].map(|v| v as f32)
            })
            .collect();
        let overlap = Overlap::new(&pair_of(&rows), 0.03);
        let r = rotation.into_inner();
        assert_eq!(overlap.score(&r, &translation), 2.0);
        let turned = Rotation3::from_euler_angles(0.0, 0.0, 0.5).into_inner() * r;
        assert!(overlap.score(&turned, &translation) < 0.2);
    }

    #[test]
    fn repeated_endpoints_count_once() {
        // Three correspondences share one target point; the two others are distinct.
        let rows = [
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0, -0.0, 0.0, 0.0],
            [3.0, 0.0, 0.0, 3.0, 0.0, 0.0],
        ];
        let overlap = Overlap::new(&pair_of(&rows), 0.1);
        assert_eq!(overlap.target.points.len(), 2);
        // Identity: source 0 and 3 land on targets (2 of 4); both targets land on sources.
        assert_eq!(
            overlap.score(&Matrix3::identity(), &Vector3::zeros()),
            0.5 + 1.0
        );
    }
}
