//! Each voxel's neighbourhood, searched once for the whole preprocessing: the normals' (2
//! voxels, at most 30) is the nearest-first prefix of FPFH's (5 voxels, at most 100), and both
//! FPFH passes read FPFH's.

use super::kdtree::{KdTree, Neighbour};

/// Most neighbour entries kept between the stages (16 bytes each: 64 MiB); a scan with more
/// searches again at each use.
const KEPT_NEIGHBOURS: usize = 1 << 22;

/// Every point's at most `max_nn` nearest within `radius` (itself first), nearest first, ties
/// by index: `KdTree::hybrid` for each point of the tree, kept when they fit.
pub(super) struct Neighbourhoods<'t> {
    tree: &'t KdTree,
    radius: f64,
    max_nn: usize,
    kept: Option<Vec<Vec<Neighbour>>>,
}

impl<'t> Neighbourhoods<'t> {
    /// Searches every point's neighbourhood now where they fit in `KEPT_NEIGHBOURS`; `None`
    /// once `abandoned` says so.
    pub fn search(
        tree: &'t KdTree,
        radius: f64,
        max_nn: usize,
        parts: usize,
        abandoned: super::Abandoned,
    ) -> Option<Self> {
        let points = tree.points();
        let kept = if points.len().saturating_mul(max_nn) <= KEPT_NEIGHBOURS {
            Some(super::in_runs(points.len(), parts, abandoned, |range| {
                let mut found = Vec::with_capacity(2 * max_nn);
                range
                    .map(|i| {
                        tree.hybrid(&points[i], radius, max_nn, &mut found);
                        found.clone()
                    })
                    .collect()
            })?)
        } else {
            None
        };
        Some(Neighbourhoods {
            tree,
            radius,
            max_nn,
            kept,
        })
    }

    pub fn tree(&self) -> &'t KdTree {
        self.tree
    }

    /// Point `i`'s neighbourhood (`scratch` holds it when it was not kept): a kept one whole,
    /// since the search kept exactly that, with no cut to look for.
    pub fn of<'a>(&'a self, i: usize, scratch: &'a mut Vec<Neighbour>) -> &'a [Neighbour] {
        match &self.kept {
            Some(kept) => &kept[i],
            None => self.within(i, self.radius, self.max_nn, scratch),
        }
    }

    /// Point `i`'s at most `max_nn` nearest strictly within `radius`, exactly as
    /// `KdTree::hybrid` would find them. Within the searched neighbourhood's bounds that is
    /// its prefix: the neighbourhood holds the `self.max_nn` nearest within `self.radius`, so
    /// either every point within `radius` or at least `self.max_nn >= max_nn` of them, the
    /// nearest first, with the same squared distances as a new search would compute.
    pub fn within<'a>(
        &'a self,
        i: usize,
        radius: f64,
        max_nn: usize,
        scratch: &'a mut Vec<Neighbour>,
    ) -> &'a [Neighbour] {
        match &self.kept {
            Some(kept) if radius <= self.radius && max_nn <= self.max_nn => {
                let all = &kept[i];
                let radius2 = radius * radius;
                let end = all.partition_point(|n| n.distance2 < radius2).min(max_nn);
                &all[..end]
            }
            _ => {
                self.tree
                    .hybrid(&self.tree.points()[i], radius, max_nn, scratch);
                scratch
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::scan::never_abandoned as never;

    #[test]
    fn a_smaller_neighbourhood_is_what_its_own_search_finds() {
        // A lattice with exact distance ties, dense enough that 100 neighbours fill 5 voxels.
        let points: Vec<[f64; 3]> = (0..4000)
            .map(|i| {
                let (x, y, z) = (i % 20, (i / 20) % 20, i / 400);
                [
                    x as f64 * 0.05,
                    y as f64 * 0.05,
                    z as f64 * 0.05 + 0.001 * (x % 3) as f64,
                ]
            })
            .collect();
        let tree = KdTree::new(&points);
        let hoods = Neighbourhoods::search(&tree, 0.25, 100, 2, &never).unwrap();
        assert!(hoods.kept.is_some());
        let (mut scratch, mut expected) = (Vec::new(), Vec::new());
        for i in (0..points.len()).step_by(7) {
            for (radius, max_nn) in [(0.1, 30), (0.25, 100), (0.12, 100), (0.25, 5), (0.3, 30)] {
                tree.hybrid(&points[i], radius, max_nn, &mut expected);
                assert_eq!(hoods.within(i, radius, max_nn, &mut scratch), &expected[..]);
            }
            tree.hybrid(&points[i], 0.25, 100, &mut expected);
            assert_eq!(hoods.of(i, &mut scratch), &expected[..]);
        }
    }
}
