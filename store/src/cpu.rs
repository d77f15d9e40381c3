//! CPU work off the async runtime, in one place (lance's `spawn_cpu` is the model): one CPU
//! runtime, `touchline-cpu`, with one worker thread per core (or as [`init_cpu_threads`]
//! asks), and at most that many CPU closures running at once whoever starts them.
//!
//! - [`spawn_cpu`] runs a closure (decoding, hashing, aggregating, rendering, an ingest's
//!   reading) on the runtime's blocking threads, one permit per core: a request's CPU work
//!   queues behind the others (first come, first served) instead of taking a thread of the
//!   runtime that serves requests or oversubscribing the cores.
//! - [`spawn_cpu_long`] is [`spawn_cpu`] for work of minutes (an ingest's reading): at most
//!   one fewer at once than the cores (at least one), so that on any machine with two cores
//!   or more a permit stays free for the short tasks a server answers requests with.
//! - [`spawn_cpu_future`] runs a future that mixes reads with CPU work (a store read decodes
//!   its pages as they arrive, the pair sampler assembles a batch) on the runtime's workers.
//! - [`par_map`] splits one CPU task's items over the cores (scoped threads, results in input
//!   order), for work that is already off the serving runtime.
//!
//! Both spawns carry the caller's tracing span, so the work's logs name the request or job
//! it belongs to. One rule keeps the permits from deadlocking: a closure given to
//! [`spawn_cpu`] never waits for another [`spawn_cpu`] closure, directly or by blocking on
//! a future that starts one (store reads start none: they are [`spawn_cpu_future`]s).
//! Pipeline stages that wait on each other (a LeRobot episode's video decoders feeding its
//! writer) are threads of their task, not tasks of their own. The permits bound the
//! closures; the futures run on the runtime's workers beside them, and a closure's own
//! `par_map` or decoders may use every core, so up to about twice the cores' threads can be
//! busy at once.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};

use tracing::Instrument as _;

use crate::error::{Result, StoreError};

static RUNTIME: OnceLock<Option<tokio::runtime::Runtime>> = OnceLock::new();
static THREADS: OnceLock<usize> = OnceLock::new();
static PERMITS: OnceLock<Arc<tokio::sync::Semaphore>> = OnceLock::new();
static LONG_PERMITS: OnceLock<Arc<tokio::sync::Semaphore>> = OnceLock::new();

thread_local! {
    /// Whether this thread is one of the CPU runtime's: a future started here already runs
    /// off the serving runtime, and runs where it is awaited.
    static ON_CPU: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Sizes the CPU pool (before its first use; later calls change nothing). Returns whether
/// this size is the one in effect (also when it was already, by an earlier call or by
/// default).
pub fn init_cpu_threads(threads: usize) -> bool {
    let threads = threads.max(1);
    // The runtime and the permits are both sized from `THREADS` when first used, so the size
    // set here is the one in effect exactly when `THREADS` holds it.
    *THREADS.get_or_init(|| threads) == threads
}

/// The CPU pool's size: CPU tasks that run at once.
pub fn cpu_threads() -> usize {
    *THREADS.get_or_init(|| std::thread::available_parallelism().map_or(1, usize::from))
}

fn permits() -> Arc<tokio::sync::Semaphore> {
    Arc::clone(PERMITS.get_or_init(|| Arc::new(tokio::sync::Semaphore::new(cpu_threads()))))
}

/// Long tasks running at once: one fewer than the cores, at least one.
fn long_permits() -> Arc<tokio::sync::Semaphore> {
    Arc::clone(
        LONG_PERMITS.get_or_init(|| Arc::new(tokio::sync::Semaphore::new(cpu_threads().saturating_sub(1).max(1)))),
    )
}

/// The CPU runtime; `None` if it could not be started (then work runs on the caller's
/// runtime, as it would without this module).
fn runtime() -> Option<&'static tokio::runtime::Runtime> {
    RUNTIME
        .get_or_init(|| {
            tokio::runtime::Builder::new_multi_thread()
                .worker_threads(cpu_threads())
                .thread_name("touchline-cpu")
                .on_thread_start(|| ON_CPU.with(|on| on.set(true)))
                .enable_all()
                .build()
                .ok()
        })
        .as_ref()
}

/// A CPU task's result, awaited where it was started. Dropping it does not stop a closure
/// (it cannot be interrupted; its result is discarded) nor a future spawned on the CPU
/// runtime; a future started on a CPU thread runs in place and stops with the task.
#[must_use = "a CPU task's result is only seen by awaiting it"]
pub struct CpuTask<R> {
    task: &'static str,
    inner: Pin<Box<dyn Future<Output = std::result::Result<R, tokio::task::JoinError>> + Send>>,
}

impl<R> std::fmt::Debug for CpuTask<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CpuTask")
            .field("task", &self.task)
            .finish_non_exhaustive()
    }
}

impl<R> Future for CpuTask<R> {
    type Output = Result<R>;

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Result<R>> {
        let task = self.task;
        self.inner.as_mut().poll(cx).map(|joined| {
            joined.map_err(|e| StoreError::CpuTask {
                task,
                reason: if e.is_panic() {
                    "it panicked (the panic is in the log)".into()
                } else {
                    "the CPU runtime shut down".into()
                },
            })
        })
    }
}

/// Runs `work` on the CPU pool once one of its permits is free (first come, first served),
/// inside the caller's tracing span; it starts at once, awaited or not. `task` names it in
/// the error if it panics. Outside a tokio runtime it needs the CPU runtime (which exists
/// unless a runtime could not be built).
pub fn spawn_cpu<R, F>(task: &'static str, work: F) -> CpuTask<R>
where
    R: Send + 'static,
    F: FnOnce() -> R + Send + 'static,
{
    spawn_with(task, None, work)
}

/// [`spawn_cpu`] for work that holds its permit for minutes (an ingest's reading): it first
/// waits for one of `cores - 1` long-task permits (at least one), so that long tasks never
/// hold every core's permit and a request's short CPU task finds one free.
pub fn spawn_cpu_long<R, F>(task: &'static str, work: F) -> CpuTask<R>
where
    R: Send + 'static,
    F: FnOnce() -> R + Send + 'static,
{
    spawn_with(task, Some(long_permits()), work)
}

fn spawn_with<R, F>(task: &'static str, long: Option<Arc<tokio::sync::Semaphore>>, work: F) -> CpuTask<R>
where
    R: Send + 'static,
    F: FnOnce() -> R + Send + 'static,
{
    let span = tracing::Span::current();
    let permits = permits();
    // Started at once (its permit is awaited on the CPU runtime, not by the caller), so the
    // work goes on whether or not the task is awaited.
    let start = async move {
        // The semaphores are never closed, so the acquires cannot fail; a failure would only
        // drop the bound, not the work. A long task takes its long permit first, so that it
        // never holds a core's permit while it waits.
        let long_permit = match long {
            Some(long) => long.acquire_owned().await.ok(),
            None => None,
        };
        let permit = permits.acquire_owned().await.ok();
        let run = move || {
            let _permits = (permit, long_permit);
            let _entered = span.enter();
            work()
        };
        tokio::task::spawn_blocking(run).await
    };
    let handle = match runtime() {
        Some(runtime) => runtime.spawn(start),
        None => tokio::spawn(start),
    };
    CpuTask {
        task,
        inner: Box::pin(async move { handle.await.and_then(|joined| joined) }),
    }
}

/// Runs `future` on the CPU runtime's workers, inside the caller's tracing span (it starts
/// at once; awaiting the task gives its output). Started on a thread of the CPU runtime, it
/// runs where it is awaited instead (no second hop).
pub fn spawn_cpu_future<F>(task: &'static str, future: F) -> CpuTask<F::Output>
where
    F: Future + Send + 'static,
    F::Output: Send + 'static,
{
    let future = future.instrument(tracing::Span::current());
    if ON_CPU.with(std::cell::Cell::get) {
        return CpuTask {
            task,
            inner: Box::pin(async move { Ok(future.await) }),
        };
    }
    let handle = match runtime() {
        Some(runtime) => runtime.spawn(future),
        None => tokio::spawn(future),
    };
    CpuTask {
        task,
        inner: Box::pin(handle),
    }
}

/// `f` over every item, on up to [`cpu_threads`] threads, in order.
pub fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    par_map_on(items, cpu_threads(), f)
}

/// [`par_map`] on exactly `threads` threads (at least one). Each thread takes the next item
/// as it finishes one, so a few long items do not leave the other threads idle behind a
/// fixed split, and the items start in their order (the simulator puts its longest first).
pub fn par_map_on<T: Sync, R: Send>(items: &[T], threads: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(f).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let (f, next) = (&f, &next);
    let span = tracing::Span::current();
    let span = &span;
    let mut done: Vec<(usize, R)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(move || {
                    let _entered = span.enter();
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The tests that hold the shared pool's permits on purpose run one at a time: each
    /// counts how many of its own tasks run at once.
    static POOL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

    #[test]
    fn results_keep_input_order_on_any_thread_count() {
        let items: Vec<u64> = (0..1001).collect();
        let expected: Vec<u64> = items.iter().map(|x| x * x).collect();
        for threads in [1, 2, 3, 8, 2000] {
            assert_eq!(par_map_on(&items, threads, |x| x * x), expected, "{threads} threads");
        }
        assert!(par_map_on(&[] as &[u8], 4, |x| *x).is_empty());
    }

    #[tokio::test(flavor = "current_thread")]
    async fn long_tasks_leave_a_core_for_short_ones() {
        let _serial = POOL.lock().await;
        use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
        let cores = cpu_threads();
        let allowed = cores.saturating_sub(1).max(1);
        let release = Arc::new(AtomicBool::new(false));
        let (running, most) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
        let longs: Vec<_> = (0..cores + 2)
            .map(|_| {
                let (release, running, most) = (Arc::clone(&release), Arc::clone(&running), Arc::clone(&most));
                spawn_cpu_long("test long", move || {
                    let now = running.fetch_add(1, Ordering::SeqCst) + 1;
                    most.fetch_max(now, Ordering::SeqCst);
                    // Held until released (a bound in case the test fails before that).
                    let until = std::time::Instant::now() + std::time::Duration::from_secs(20);
                    while !release.load(Ordering::SeqCst) && std::time::Instant::now() < until {
                        std::thread::sleep(std::time::Duration::from_millis(1));
                    }
                    running.fetch_sub(1, Ordering::SeqCst);
                })
            })
            .collect();
        let until = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while running.load(Ordering::SeqCst) < allowed && std::time::Instant::now() < until {
            tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        }
        assert_eq!(running.load(Ordering::SeqCst), allowed, "{cores} cores");
        if cores >= 2 {
            // Every long permit is held, and still a short task runs.
            assert_eq!(spawn_cpu("test short", || 7).await.unwrap(), 7);
            assert_eq!(
                running.load(Ordering::SeqCst),
                allowed,
                "the long tasks still hold theirs"
            );
        }
        release.store(true, Ordering::SeqCst);
        for long in longs {
            long.await.unwrap();
        }
        assert_eq!(most.load(Ordering::SeqCst), allowed);
    }

    #[test]
    fn sizing_the_pool_says_whether_the_size_asked_for_is_in_effect() {
        let size = cpu_threads();
        assert!(init_cpu_threads(size), "the size in effect, asked for again");
        assert!(!init_cpu_threads(size + 1), "a later call changes nothing");
        assert_eq!(cpu_threads(), size);
    }

    #[tokio::test(flavor = "current_thread")]
    async fn cpu_tasks_run_on_the_cpu_pool_and_never_more_than_its_size_at_once() {
        let _serial = POOL.lock().await;
        let running = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let most = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let tasks: Vec<_> = (0..4 * cpu_threads() + 3)
            .map(|k| {
                let (running, most) = (Arc::clone(&running), Arc::clone(&most));
                spawn_cpu("test", move || {
                    let now = running.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
                    most.fetch_max(now, std::sync::atomic::Ordering::SeqCst);
                    // Held until the pool has run two at once (or 2 s passed), so that the
                    // check does not depend on how fast a loaded machine starts threads.
                    let until = std::time::Instant::now() + std::time::Duration::from_secs(2);
                    while most.load(std::sync::atomic::Ordering::SeqCst) < cpu_threads().min(2)
                        && std::time::Instant::now() < until
                    {
                        std::thread::sleep(std::time::Duration::from_millis(1));
                    }
                    running.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
                    (k, std::thread::current().name().map(str::to_owned))
                })
            })
            .collect();
        for (k, task) in tasks.into_iter().enumerate() {
            let (got, thread) = task.await.unwrap();
            assert_eq!(got, k);
            assert_eq!(thread.as_deref(), Some("touchline-cpu"));
        }
        // Every task was queued at once: the pool ran as many as it has permits, no more.
        let most = most.load(std::sync::atomic::Ordering::SeqCst);
        assert!(most <= cpu_threads(), "{most} at once on {} threads", cpu_threads());
        assert!(
            most >= cpu_threads().min(2),
            "{most} at once on {} threads",
            cpu_threads()
        );
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_panicking_task_is_an_error_naming_it() {
        let task = spawn_cpu("the doomed task", || -> u8 { panic!("on purpose") });
        let error = task.await.unwrap_err();
        assert!(error.to_string().contains("the doomed task"), "{error}");
        // The pool goes on serving.
        assert_eq!(spawn_cpu("after", || 7).await.unwrap(), 7);
    }

    #[tokio::test(flavor = "current_thread")]
    async fn futures_run_on_the_cpu_runtime() {
        let thread = spawn_cpu_future("test", async { std::thread::current().name().map(str::to_owned) })
            .await
            .unwrap();
        assert_eq!(thread.as_deref(), Some("touchline-cpu"));
    }
}
