//! Bounded top-k selection over a stream of scored `(ref, src)` pairs, the flat top-k of
//! superpoint matching (facts §5.3) in `O(k)` memory.
//!
//! Order (a total order, so the result never depends on the stream's history): descending
//! score, ties by ascending `(ref, src)` — the row-major flat index. A NaN score ranks below
//! every number, and `−0` equals `+0`.

use core::cmp::Ordering;

/// `a` before `b` in the selection order.
#[inline]
fn before(a: (f32, u32, u32), b: (f32, u32, u32)) -> bool {
    rank(a.0, b.0)
        .then_with(|| (b.1, b.2).cmp(&(a.1, a.2)))
        .is_gt()
}

/// Score comparison with NaN lowest.
#[inline]
fn rank(x: f32, y: f32) -> Ordering {
    match (x.is_nan(), y.is_nan()) {
        (false, false) => {
            if x > y {
                Ordering::Greater
            } else if x < y {
                Ordering::Less
            } else {
                Ordering::Equal
            }
        }
        (true, true) => Ordering::Equal,
        (true, false) => Ordering::Less,
        (false, true) => Ordering::Greater,
    }
}

/// The best `k` entries seen so far, in a binary heap with the worst kept entry at the root.
/// Capacity is the shortest of the three slices.
#[derive(Debug)]
pub struct TopK<'a> {
    score: &'a mut [f32],
    ref_index: &'a mut [u32],
    src_index: &'a mut [u32],
    cap: usize,
    len: usize,
}

impl<'a> TopK<'a> {
    /// An empty selection keeping at most `min` of the slice lengths entries.
    pub fn new(score: &'a mut [f32], ref_index: &'a mut [u32], src_index: &'a mut [u32]) -> Self {
        let cap = score.len().min(ref_index.len()).min(src_index.len());
        TopK {
            score,
            ref_index,
            src_index,
            cap,
            len: 0,
        }
    }

    /// Entries kept so far.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is kept.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn at(&self, i: usize) -> (f32, u32, u32) {
        (self.score[i], self.ref_index[i], self.src_index[i])
    }

    fn set(&mut self, i: usize, e: (f32, u32, u32)) {
        self.score[i] = e.0;
        self.ref_index[i] = e.1;
        self.src_index[i] = e.2;
    }

    fn swap(&mut self, i: usize, j: usize) {
        self.score.swap(i, j);
        self.ref_index.swap(i, j);
        self.src_index.swap(i, j);
    }

    /// Offers one entry; it is kept if fewer than `k` are kept or it beats the worst.
    #[inline]
    pub fn push(&mut self, score: f32, ref_index: u32, src_index: u32) {
        let e = (score, ref_index, src_index);
        if self.len < self.cap {
            let mut i = self.len;
            self.set(i, e);
            self.len += 1;
            // Sift up: a parent must not come before its child.
            while i > 0 {
                let parent = (i - 1) / 2;
                if before(self.at(parent), self.at(i)) {
                    self.swap(parent, i);
                    i = parent;
                } else {
                    break;
                }
            }
        } else if self.cap > 0 && before(e, self.at(0)) {
            self.set(0, e);
            self.sift_down(0, self.len);
        }
    }

    /// Restores the heap below `i` within the first `end` entries.
    fn sift_down(&mut self, mut i: usize, end: usize) {
        loop {
            let (l, r) = (2 * i + 1, 2 * i + 2);
            let mut worst = i;
            if l < end && before(self.at(worst), self.at(l)) {
                worst = l;
            }
            if r < end && before(self.at(worst), self.at(r)) {
                worst = r;
            }
            if worst == i {
                return;
            }
            self.swap(i, worst);
            i = worst;
        }
    }

    /// Sorts the kept entries best first in place and returns their count.
    pub fn finish(mut self) -> usize {
        let n = self.len;
        for end in (1..n).rev() {
            self.swap(0, end);
            self.sift_down(0, end);
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_best_sorted_with_ties_by_index() {
        let mut s = [0f32; 4];
        let mut r = [0u32; 4];
        let mut c = [0u32; 4];
        let mut t = TopK::new(&mut s, &mut r, &mut c);
        let stream = [
            (0.5, 0, 0),
            (f32::NAN, 0, 1),
            (0.7, 0, 2),
            (0.5, 1, 0),
            (0.9, 1, 1),
            (-0.0, 1, 2),
            (0.5, 2, 0),
            (0.7, 2, 1),
        ];
        for (x, i, j) in stream {
            t.push(x, i, j);
        }
        assert_eq!(t.finish(), 4);
        assert_eq!(s, [0.9, 0.7, 0.7, 0.5]);
        assert_eq!(r, [1, 0, 2, 0]);
        assert_eq!(c, [1, 2, 1, 0]);
    }

    #[test]
    fn nan_ranks_last_and_short_streams_keep_everything() {
        let mut s = [0f32; 5];
        let mut r = [0u32; 5];
        let mut c = [0u32; 5];
        let mut t = TopK::new(&mut s, &mut r, &mut c);
        t.push(f32::NAN, 0, 0);
        t.push(0.0, 0, 1);
        t.push(-1.0, 0, 2);
        assert_eq!(t.finish(), 3);
        assert_eq!(&c[..3], &[1, 2, 0]);
        assert!(s[2].is_nan());
        let mut t = TopK::new(&mut [], &mut [], &mut []);
        t.push(1.0, 0, 0);
        assert_eq!(t.finish(), 0);
    }
}
