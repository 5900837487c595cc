//! Voxel-grid downsampling: one point per occupied voxel, the centroid of the points in it
//! (Open3D's `voxel_down_sample`, docs/design.md#data-protocol).

use std::collections::HashMap;

/// The grid's origin is half a voxel below the cloud's minimum corner, as Open3D places it, so
/// the same cloud falls into the same voxels. Points are accumulated in input order within a
/// voxel (Open3D's summation order) and voxels are returned in lexicographic order of their
/// integer coordinates, which, unlike a hash map's order, is the same on every run.
/// Memory: one entry per occupied voxel besides the input.
pub fn downsample(points: &[[f64; 3]], voxel: f64) -> Vec<[f64; 3]> {
    if points.is_empty() {
        return Vec::new();
    }
    let mut min = [f64::INFINITY; 3];
    for p in points {
        for k in 0..3 {
            min[k] = min[k].min(p[k]);
        }
    }
    let origin = min.map(|m| m - voxel * 0.5);
    // Every point is above the origin, so its cell's indices are the truncated quotients (no
    // libm `floor`); coordinates within the accepted range (`Cloud`) and a voxel within
    // `VOXEL_RANGE` keep each below 2^28, so the three pack into one key whose order is their
    // lexicographic order.
    let cell = |p: &[f64; 3]| -> u128 {
        let [i, j, k] = std::array::from_fn(|a| ((p[a] - origin[a]) / voxel) as u32 as u128);
        (i << 64) | (j << 32) | k
    };
    // Sums per voxel in input order (Open3D's order); the map's own order is then replaced by
    // the keys' sorted order. foldhash, not SipHash: hashing was most of the grid's time, and
    // its per-process random seed still keeps a crafted cloud from choosing which cells
    // collide.
    let mut voxels: HashMap<u128, ([f64; 3], usize), foldhash::fast::RandomState> =
        HashMap::default();
    // A scan arrives in its sensor's order (a depth frame row by row, a LiDAR ring by ring),
    // so consecutive points mostly share a voxel: each run of them is summed in a local copy of
    // its voxel's sum, looked up once as the run starts and stored back as it ends, which
    // adds the same values in the same order as a lookup per point.
    let mut run: Option<(u128, [f64; 3], usize)> = None;
    for p in points {
        let key = cell(p);
        let (_, sum, count) = match &mut run {
            Some(current) if current.0 == key => current,
            _ => {
                if let Some((key, sum, count)) = run {
                    voxels.insert(key, (sum, count));
                }
                let (sum, count) = voxels.get(&key).copied().unwrap_or(([0.0; 3], 0));
                run.insert((key, sum, count))
            }
        };
        for k in 0..3 {
            sum[k] += p[k];
        }
        *count += 1;
    }
    if let Some((key, sum, count)) = run {
        voxels.insert(key, (sum, count));
    }
    let mut voxels: Vec<_> = voxels.into_iter().collect();
    voxels.sort_unstable_by_key(|(key, _)| *key);
    voxels
        .into_iter()
        .map(|(_, (sum, count))| sum.map(|s| s / count as f64))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_centroid_per_occupied_voxel_in_grid_order() {
        // Origin: min - v/2 = (-0.05, -0.05, -0.05), so cells are [-0.05, 0.05), [0.05, 0.15), ...
        let points = [
            [0.12, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [0.04, 0.02, 0.0],
            [0.08, 0.0, 0.0],
        ];
        let out = downsample(&points, 0.1);
        assert_eq!(out.len(), 2);
        assert!((out[0][0] - 0.02).abs() < 1e-12 && (out[0][1] - 0.01).abs() < 1e-12);
        assert!((out[1][0] - 0.10).abs() < 1e-12);
        assert!(downsample(&[], 0.1).is_empty());
    }

    #[test]
    fn runs_of_points_in_one_voxel_sum_as_a_lookup_per_point_does() {
        use rand::{Rng, SeedableRng, rngs::StdRng};
        // A sweep that leaves voxels and comes back to them, as the rows of a depth frame do.
        let mut rng = StdRng::seed_from_u64(5);
        let points: Vec<[f64; 3]> = (0..20_000)
            .map(|i| {
                let (row, col) = ((i / 200) as f64, (i % 200) as f64);
                [
                    col * 0.003,
                    row * 0.004,
                    1.0 + rng.random_range(-0.02..0.02),
                ]
            })
            .collect();
        let voxel = 0.05;
        let min = (0..3).map(|k| points.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min));
        let origin: Vec<f64> = min.map(|m| m - voxel * 0.5).collect();
        let mut sums: std::collections::BTreeMap<[u32; 3], ([f64; 3], usize)> = Default::default();
        for p in &points {
            let key = std::array::from_fn(|a| ((p[a] - origin[a]) / voxel) as u32);
            let (sum, count) = sums.entry(key).or_insert(([0.0; 3], 0));
            for k in 0..3 {
                sum[k] += p[k];
            }
            *count += 1;
        }
        let expected: Vec<[f64; 3]> = sums
            .into_values()
            .map(|(sum, count)| sum.map(|s| s / count as f64))
            .collect();
        assert!(expected.len() > 100);
        assert_eq!(downsample(&points, voxel), expected);
    }
}
