//! Voxel-grid downsampling: one point per occupied voxel, the centroid of the points in it
//! (Open3D's `voxel_down_sample`, docs/design.md#data-protocol).

/// The grid's origin is half a voxel below the cloud's minimum corner, as Open3D places it, so
/// the same cloud falls into the same voxels. Points are accumulated in input order within a
/// voxel (Open3D's summation order) and voxels are returned in lexicographic order of their
/// integer coordinates, which, unlike a hash map's order, is the same on every run.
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
    // Coordinates within the accepted range and a voxel within its range keep every cell index
    // far inside i64.
    let cell = |p: &[f64; 3]| -> [i64; 3] {
        std::array::from_fn(|k| ((p[k] - origin[k]) / voxel).floor() as i64)
    };
    let mut keyed: Vec<([i64; 3], u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| (cell(p), i as u32))
        .collect();
    keyed.sort_unstable();
    let mut out = Vec::new();
    let mut i = 0;
    while i < keyed.len() {
        let key = keyed[i].0;
        let mut sum = [0.0f64; 3];
        let mut count = 0usize;
        while i < keyed.len() && keyed[i].0 == key {
            let p = points[keyed[i].1 as usize];
            for k in 0..3 {
                sum[k] += p[k];
            }
            count += 1;
            i += 1;
        }
        out.push(sum.map(|s| s / count as f64));
    }
    out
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
}
