//! The longest discretely convex chain (DAR Stage II, docs/method.md §3.3), solved exactly.
//!
//! Given candidates sorted by x, find the longest subsequence with x strictly increasing,
//! y non-decreasing and secant slopes non-decreasing. The paper's DP keeps one chain per end
//! point and can miss the optimum; here the state is the last *pair* (j, k), which is exact:
//! whether a chain can be extended by l depends only on its last two points. O(M^3) with
//! M <= 2T = 64 candidates: ~40k pair transitions, well under a millisecond.

use super::Anchor;

/// `true` when (a, b) may be consecutive chain points: x strictly increasing, y
/// non-decreasing.
#[inline]
fn pair_ok(a: &Anchor, b: &Anchor) -> bool {
    a.x < b.x && a.y <= b.y
}

/// `true` when slope(a, b) <= slope(b, c), cross-multiplied (all dx > 0).
#[inline]
fn convex_ok(a: &Anchor, b: &Anchor, c: &Anchor) -> bool {
    let (dx1, dy1) = (f64::from(b.x) - f64::from(a.x), f64::from(b.y) - f64::from(a.y));
    let (dx2, dy2) = (f64::from(c.x) - f64::from(b.x), f64::from(c.y) - f64::from(b.y));
    dy1 * dx2 <= dy2 * dx1
}

/// `true` when `chain` (indices into `cands`) satisfies every condition.
pub fn is_convex_chain(cands: &[Anchor], chain: &[usize]) -> bool {
    chain.windows(2).all(|w| pair_ok(&cands[w[0]], &cands[w[1]]))
        && chain.windows(3).all(|w| convex_ok(&cands[w[0]], &cands[w[1]], &cands[w[2]]))
}

/// Reusable buffers for [`longest_convex_chain`], so a stage allocates once.
#[derive(Debug, Default, Clone)]
pub struct ChainScratch {
    len: Vec<u16>,
    prev: Vec<u16>,
}

/// Indices of a longest convex chain of `cands` (which must be sorted by x). Among chains
/// of the same length the one found first in (last, second-to-last) order is returned,
/// which makes the result deterministic.
pub fn longest_convex_chain(cands: &[Anchor], scratch: &mut ChainScratch, out: &mut Vec<usize>) {
    out.clear();
    let m = cands.len();
    if m == 0 {
        return;
    }
    if m == 1 {
        out.push(0);
        return;
    }
    assert!(m < u16::MAX as usize, "too many candidates for the chain DP");
    const NONE: u16 = u16::MAX;
    // len[j * m + k]: length of the longest chain ending with (j, k); 0 = impossible.
    scratch.len.clear();
    scratch.len.resize(m * m, 0);
    scratch.prev.clear();
    scratch.prev.resize(m * m, NONE);
    let (len, prev) = (&mut scratch.len, &mut scratch.prev);
    let mut best = (1u16, 0usize, 0usize);
    for k in 1..m {
        for j in 0..k {
            if !pair_ok(&cands[j], &cands[k]) {
                continue;
            }
            let mut l = 2u16;
            let mut p = NONE;
            for i in 0..j {
                let li = len[i * m + j];
                if li + 1 > l && convex_ok(&cands[i], &cands[j], &cands[k]) {
                    l = li + 1;
                    p = i as u16;
                }
            }
            len[j * m + k] = l;
            prev[j * m + k] = p;
            if l > best.0 {
                best = (l, j, k);
            }
        }
    }
    if best.0 == 1 {
        out.push(0);
        return;
    }
    let (_, mut j, mut k) = best;
    out.push(k);
    out.push(j);
    loop {
        let p = prev[j * m + k];
        if p == NONE {
            break;
        }
        k = j;
        j = p as usize;
        out.push(j);
    }
    out.reverse();
}

/// Brute force over all subsets, for tests (M <= ~16).
pub fn longest_convex_chain_brute(cands: &[Anchor]) -> usize {
    let m = cands.len();
    let mut best = 0;
    let mut chain = Vec::with_capacity(m);
    for mask in 1u32..(1u32 << m) {
        let n = mask.count_ones() as usize;
        if n <= best {
            continue;
        }
        chain.clear();
        chain.extend((0..m).filter(|i| mask & (1 << i) != 0));
        if is_convex_chain(cands, &chain) {
            best = n;
        }
    }
    best
}

/// The paper's DP (one chain per end point, O(M^2)); kept to measure what exactness buys.
pub fn paper_convex_chain(cands: &[Anchor]) -> Vec<usize> {
    let m = cands.len();
    if m == 0 {
        return Vec::new();
    }
    let mut len = vec![1usize; m];
    let mut prev = vec![usize::MAX; m];
    for k in 0..m {
        for j in 0..k {
            if !pair_ok(&cands[j], &cands[k]) {
                continue;
            }
            let ok = prev[j] == usize::MAX || convex_ok(&cands[prev[j]], &cands[j], &cands[k]);
            if ok && len[j] + 1 > len[k] {
                len[k] = len[j] + 1;
                prev[k] = j;
            }
        }
    }
    let mut k = (0..m).max_by_key(|&i| (len[i], std::cmp::Reverse(i))).unwrap_or(0);
    let mut out = vec![k];
    while prev[k] != usize::MAX {
        k = prev[k];
        out.push(k);
    }
    out.reverse();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn anchors(pairs: &[(f32, f32)]) -> Vec<Anchor> {
        let mut v: Vec<Anchor> = pairs.iter().map(|&(x, y)| Anchor { x, y, pixel: 0 }).collect();
        v.sort_by(|a, b| a.x.total_cmp(&b.x));
        v
    }

    #[test]
    fn convex_points_form_one_chain() {
        let c = anchors(&[(0.0, 1.0), (0.25, 1.2), (0.5, 2.0), (0.75, 4.0), (1.0, 10.0)]);
        let mut out = Vec::new();
        longest_convex_chain(&c, &mut ChainScratch::default(), &mut out);
        assert_eq!(out, vec![0, 1, 2, 3, 4]);
    }

    /// The paper's greedy one-chain-per-end-point DP is not always optimal; the pair DP is.
    /// Over seeded random candidate sets the greedy DP falls short at least once, the exact
    /// one never.
    #[test]
    fn exact_dp_beats_paper_dp() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (mut paper_short, mut out) = (0, Vec::new());
        for _ in 0..500 {
            let n = rng.gen_range(4..11);
            let pairs: Vec<(f32, f32)> =
                (0..n).map(|i| (i as f32 + rng.gen_range(0.0..0.5), rng.gen_range(0.0..10.0))).collect();
            let c = anchors(&pairs);
            longest_convex_chain(&c, &mut ChainScratch::default(), &mut out);
            let best = longest_convex_chain_brute(&c);
            assert_eq!(out.len(), best);
            let paper = paper_convex_chain(&c);
            assert!(is_convex_chain(&c, &paper));
            paper_short += usize::from(paper.len() < best);
        }
        assert!(paper_short > 0, "expected the greedy DP to miss the optimum sometimes");
    }

    proptest! {
        /// Differential test: the pair DP is as long as the brute-force optimum, and valid.
        #[test]
        fn dp_matches_brute_force(pts in proptest::collection::vec((0u8..40, 0u8..40), 0..13)) {
            let mut seen = std::collections::HashSet::new();
            let pairs: Vec<(f32, f32)> = pts.into_iter()
                .filter(|(x, _)| seen.insert(*x))
                .map(|(x, y)| (f32::from(x) / 40.0, f32::from(y) * 0.5))
                .collect();
            let c = anchors(&pairs);
            let mut out = Vec::new();
            longest_convex_chain(&c, &mut ChainScratch::default(), &mut out);
            prop_assert!(is_convex_chain(&c, &out));
            prop_assert_eq!(out.len(), longest_convex_chain_brute(&c));
        }
    }
}
