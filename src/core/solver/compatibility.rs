//! Pairwise rigidity compatibility of the consensus candidates, one bit per pair, and the
//! second-order counts over it.

use crate::core::dispatch::in_parts;
use crate::core::pair::Correspondences;

/// Which candidate pairs keep their distance within the threshold under the motion, as one
/// bit set per candidate, so counting shared compatible candidates is a popcount.
pub(super) struct Compatibility {
    pub(super) words: usize,
    pub(super) bits: Vec<u64>,
}

impl Compatibility {
    /// `| |x_a - x_b| - |y_a - y_b| | < threshold` without square roots: with squared
    /// distances `p`, `q` and `s = p + q - threshold^2`, it holds iff `s < 0` or
    /// `s^2 < 4 p q`. In f32, the precision of the coordinates themselves, 64 candidates at a
    /// time into one word, so that the test vectorises (NaN padding past the last candidate
    /// fails it); `training/consensus.py` evaluates the same expression. The rows split into
    /// `parts` runs, one a thread (`in_parts`).
    #[inline(always)]
    pub(super) fn new(
        pair: &Correspondences,
        candidates: &[usize],
        threshold: f64,
        parts: usize,
    ) -> Self {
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
    pub(super) fn fill_row(
        c: &[Vec<f32>; 6],
        squared_threshold: f32,
        a: usize,
        words_of_a: &mut [u64],
    ) {
        // Spelled out, not `array::from_fn`, which is left a call in the AVX2 copy's row loop.
        let [ax, ay, az, bx, by, bz] = [c[0][a], c[1][a], c[2][a], c[3][a], c[4][a], c[5][a]];
        for (w, word) in words_of_a.iter_mut().enumerate() {
            let block = |k: usize| -> &[f32; 64] {
                c[k][64 * w..64 * (w + 1)].try_into().expect("64 wide")
            };
            let [x0, x1, x2, y0, y1, y2] =
                [block(0), block(1), block(2), block(3), block(4), block(5)];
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

    pub(super) fn row(&self, a: usize) -> &[u64] {
        &self.bits[a * self.words..(a + 1) * self.words]
    }

    /// The candidates compatible with `a`, ascending.
    #[cfg(test)]
    pub(super) fn neighbours(&self, a: usize) -> Vec<usize> {
        (0..self.bits.len() / self.words)
            .filter(|&b| self.row(a)[b / 64] >> (b % 64) & 1 == 1)
            .collect()
    }

    /// Into `ranked`, one key per candidate compatible with `seed` and sharing at least one
    /// compatible candidate with it: shared count in the high half, the complement of its
    /// index in the low, so that larger keys rank first and ties go to the better logit.
    #[inline(always)]
    pub(super) fn rank_neighbours(&self, seed: usize, ranked: &mut Vec<u64>) {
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
    pub(super) fn shared(&self, a: usize, b: usize) -> u32 {
        self.row(a)
            .iter()
            .zip(self.row(b))
            .map(|(p, q)| (p & q).count_ones())
            .sum()
    }
}

/// Eight 0 / 1 bytes as the low 8 bits, the first byte lowest: the multiplier moves byte `i`
/// to bit `56 + i` without carries.
pub(super) fn pack_flags(eight: &[u8]) -> u64 {
    let bytes: [u8; 8] = eight.try_into().expect("8 flags");
    u64::from_le_bytes(bytes).wrapping_mul(0x0102_0408_1020_4080) >> 56
}
