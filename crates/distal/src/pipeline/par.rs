//! Chunked data parallelism for the pipeline's batched model calls.
//!
//! candle's CPU kernels run on one thread each here (see `main.rs`), so a
//! stage that embeds or scores thousands of frames uses the other cores by
//! running whole chunks side by side on the current rayon pool. Each chunk
//! is computed exactly as it would be alone, and results come back in chunk
//! order, so the output does not depend on the number of threads.

use std::ops::Range;

use anyhow::Result;
use rayon::prelude::*;

/// `f` over the consecutive chunks `0..chunk`, `chunk..2·chunk`, … of
/// `0..n`, in parallel on the current rayon pool, results in chunk order.
///
/// `progress` is called on the calling thread with the number of items
/// done, after each wave of as many chunks as the pool has threads (so the
/// caller's callback need not be thread-safe). The first error (in chunk
/// order) is returned.
pub fn map_chunks<T: Send>(
    n: usize,
    chunk: usize,
    f: impl Fn(Range<usize>) -> Result<T> + Sync,
    progress: &dyn Fn(usize),
) -> Result<Vec<T>> {
    let chunk = chunk.max(1);
    let ranges: Vec<Range<usize>> = (0..n)
        .step_by(chunk)
        .map(|s| s..(s + chunk).min(n))
        .collect();
    let wave = rayon::current_num_threads().max(1);
    let mut out = Vec::with_capacity(ranges.len());
    for group in ranges.chunks(wave) {
        let parts: Vec<Result<T>> = group.par_iter().map(|r| f(r.clone())).collect();
        for p in parts {
            out.push(p?);
        }
        progress(group.last().map_or(0, |r| r.end));
    }
    Ok(out)
}

/// `f` over `0..n` cut into the fewest near-equal consecutive ranges of at
/// most `max_chunk` items (sizes differ by at most one), all in parallel on
/// the current rayon pool, results in range order. The cut depends only on
/// `n` and `max_chunk`, never on the thread count; near-equal pieces keep
/// the cores evenly loaded where fixed-size chunks would leave a remainder.
pub fn map_even_chunks<T: Send>(
    n: usize,
    max_chunk: usize,
    f: impl Fn(Range<usize>) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let ranges = even_ranges(n, max_chunk);
    let parts: Vec<Result<T>> = ranges.par_iter().map(|r| f(r.clone())).collect();
    parts.into_iter().collect()
}

/// The ranges of [`map_even_chunks`].
pub fn even_ranges(n: usize, max_chunk: usize) -> Vec<Range<usize>> {
    if n == 0 {
        return Vec::new();
    }
    let pieces = n.div_ceil(max_chunk.max(1));
    let (base, extra) = (n / pieces, n % pieces);
    let mut out = Vec::with_capacity(pieces);
    let mut start = 0;
    for i in 0..pieces {
        let len = base + usize::from(i < extra);
        out.push(start..start + len);
        start += len;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[test]
    fn even_ranges_are_near_equal_and_cover_in_order() {
        assert!(even_ranges(0, 8).is_empty());
        assert_eq!(even_ranges(5, 8), vec![0..5]);
        assert_eq!(even_ranges(17, 16), vec![0..9, 9..17]);
        assert_eq!(even_ranges(32, 16), vec![0..16, 16..32]);
        for n in 1..100 {
            for max in 1..20 {
                let r = even_ranges(n, max);
                assert_eq!(r.len(), n.div_ceil(max));
                assert_eq!(r[0].start, 0);
                assert_eq!(r.last().unwrap().end, n);
                assert!(r.windows(2).all(|w| w[0].end == w[1].start));
                let lens: Vec<usize> = r.iter().map(|x| x.len()).collect();
                let (lo, hi) = (lens.iter().min().unwrap(), lens.iter().max().unwrap());
                assert!(*hi <= max && hi - lo <= 1, "{n} {max} {lens:?}");
            }
        }
        let got = map_even_chunks(10, 4, |r| Ok(r.collect::<Vec<_>>())).unwrap();
        assert_eq!(got, vec![vec![0, 1, 2, 3], vec![4, 5, 6], vec![7, 8, 9]]);
    }

    #[test]
    fn chunks_cover_in_order_on_any_pool() {
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let seen = Mutex::new(Vec::new());
            let got = pool
                .install(|| {
                    map_chunks(10, 3, |r| Ok(r.collect::<Vec<_>>()), &|d| {
                        seen.lock().unwrap().push(d)
                    })
                })
                .unwrap();
            assert_eq!(
                got,
                vec![vec![0, 1, 2], vec![3, 4, 5], vec![6, 7, 8], vec![9]]
            );
            let seen = seen.into_inner().unwrap();
            assert_eq!(seen.last(), Some(&10));
            assert!(seen.windows(2).all(|w| w[0] < w[1]));
        }
        assert!(map_chunks(0, 4, |_| Ok(()), &|_| {}).unwrap().is_empty());
    }

    #[test]
    fn the_first_error_in_chunk_order_wins() {
        let e = map_chunks(
            9,
            2,
            |r| {
                if r.start >= 4 {
                    anyhow::bail!("chunk at {}", r.start)
                }
                Ok(())
            },
            &|_| {},
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "chunk at 4");
    }
}
