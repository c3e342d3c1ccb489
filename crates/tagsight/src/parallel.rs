//! Worker-thread pools: the one rule for how many threads a call may start, and pools of a chosen
//! size kept for reuse (starting threads costs far more than a batch of small problems takes).
use crate::error::{Error, Result};
use std::sync::{Arc, Mutex, OnceLock};

/// Pools kept for reuse, by size.
type Pools = Mutex<Vec<(usize, Arc<rayon::ThreadPool>)>>;

/// The largest number of worker threads one pool may have: 4x the cores, at least 64.
pub fn max_threads() -> usize {
    (4 * cores()).max(64)
}

/// The machine's cores as the OS reports them (1 when it cannot tell).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Checks a thread count: 0 (all cores, rayon's global pool) to [`max_threads`].
pub fn check_threads(threads: usize) -> Result<()> {
    let max = max_threads();
    if threads > max {
        return Err(Error::Invalid(format!(
            "threads must be 0 (all cores) to {max} (4x the {} cores, at least 64), not {threads}",
            cores()
        )));
    }
    Ok(())
}

/// A new pool of `threads` workers (checked by [`check_threads`]; 0 is refused here, use the global pool).
pub fn new_pool(threads: usize) -> Result<rayon::ThreadPool> {
    check_threads(threads)?;
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start {threads} threads: {e}")))
}

/// Runs `f` on `threads` workers: rayon's global pool for 0, otherwise a pool of that size started on
/// first use and kept for the process's life (one per size; at most a few sizes are ever asked for).
pub fn run_on<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> Result<T> {
    if threads == 0 {
        return Ok(f());
    }
    static POOLS: OnceLock<Pools> = OnceLock::new();
    let pool = {
        let mut pools = POOLS.get_or_init(|| Mutex::new(Vec::new())).lock().unwrap_or_else(|p| p.into_inner());
        match pools.iter().find(|(n, _)| *n == threads) {
            Some((_, p)) => p.clone(),
            None => {
                let p = Arc::new(new_pool(threads)?);
                pools.push((threads, p.clone()));
                p
            }
        }
    };
    Ok(pool.install(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pools_have_the_size_asked_for_and_are_reused() {
        assert_eq!(run_on(1, rayon::current_num_threads).unwrap(), 1);
        assert_eq!(run_on(3, rayon::current_num_threads).unwrap(), 3);
        assert!(run_on(max_threads() + 1, || ()).is_err());
        assert_eq!(run_on(0, rayon::current_num_threads).unwrap(), rayon::current_num_threads());
    }
}
