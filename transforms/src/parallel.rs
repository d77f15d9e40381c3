//! Data parallelism over the machine's cores with scoped threads: results come back in input
//! order, so the output never depends on the number of threads.

/// `f` over every item, on up to `available_parallelism` threads, in order.
pub fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map_or(1, usize::from);
    par_map_on(items, threads, f)
}

/// [`par_map`] on exactly `threads` threads (at least one). Each thread takes the next item
/// as it finishes one, so a few long items do not leave the other threads idle behind a
/// fixed split.
pub fn par_map_on<T: Sync, R: Send>(items: &[T], threads: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(f).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let (f, next) = (&f, &next);
    let mut done: Vec<(usize, R)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(move || {
                    let mut done = Vec::new();
                    loop {
                        let index = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some(item) = items.get(index) else {
                            return done;
                        };
                        done.push((index, f(item)));
                    }
                })
            })
            .collect();
        // A worker only panics if `f` does; re-raise it here rather than lose results.
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    done.sort_unstable_by_key(|(index, _)| *index);
    done.into_iter().map(|(_, r)| r).collect()
}

/// The runtime batch assembly runs on: its own worker threads, so that decoding and copying
/// (CPU work that holds a thread for milliseconds) never occupy the threads of the runtime
/// that serves requests (lance's `spawn_cpu` is the model). Created on first use with one
/// thread per core, or as [`init_cpu_threads`] asked.
static CPU_RUNTIME: std::sync::OnceLock<Option<tokio::runtime::Runtime>> = std::sync::OnceLock::new();
static CPU_THREADS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();

/// Sizes the CPU runtime (before its first use; later calls change nothing). Returns whether
/// this size is the one in effect.
pub fn init_cpu_threads(threads: usize) -> bool {
    let threads = threads.max(1);
    *CPU_THREADS.get_or_init(|| threads) == threads && CPU_RUNTIME.get().is_none()
}

/// A handle to the CPU runtime; `None` if it could not be started (then work runs where
/// it is awaited).
pub(crate) fn cpu_runtime() -> Option<tokio::runtime::Handle> {
    CPU_RUNTIME
        .get_or_init(|| {
            let threads = *CPU_THREADS.get_or_init(|| std::thread::available_parallelism().map_or(1, usize::from));
            tokio::runtime::Builder::new_multi_thread()
                .worker_threads(threads)
                .thread_name("touchline-cpu")
                .enable_all()
                .build()
                .ok()
        })
        .as_ref()
        .map(|runtime| runtime.handle().clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_keep_input_order_on_any_thread_count() {
        let items: Vec<u64> = (0..1001).collect();
        let expected: Vec<u64> = items.iter().map(|x| x * x).collect();
        for threads in [1, 2, 3, 8, 2000] {
            assert_eq!(par_map_on(&items, threads, |x| x * x), expected, "{threads} threads");
        }
        assert!(par_map_on(&[] as &[u8], 4, |x| *x).is_empty());
    }
}
