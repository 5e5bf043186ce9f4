//! The worker threads: one FIFO queue of tasks that they drain; and, beside them, one helper
//! thread that fills half of a large batch array while the coordinator fills the other half.

use std::sync::Arc;
use std::thread::JoinHandle;

use crossbeam_channel::{unbounded, Sender};

use crate::error::{LoaderError, Result};

/// A unit of work for a worker thread.
pub(super) type Task = Box<dyn FnOnce() + Send>;

/// Worker threads draining one FIFO queue of tasks, and the fill helper. Dropping it closes the
/// queue and joins the threads once the queued tasks are done, the helper's too.
pub(super) struct WorkerPool {
    tasks: Option<Sender<Task>>,
    threads: Vec<JoinHandle<()>>,
    /// The fill helper and the thread it runs on (none with one worker).
    fill: Option<(Arc<FillHelper>, JoinHandle<()>)>,
}

/// A persistent thread that fills part of a batch array (`Scatter::gather`).
///
/// It used to be a scoped thread started for each large array. Linux often starts a new thread
/// on its parent's core and does not move it within the few hundred microseconds that half an
/// array takes, so in epochs served from the decoded cache (where copying is all the loader
/// does) the two halves ran one after the other on one core about half the time while the
/// other core idled (`benches/perf_bins.py` over a profile of `benches/cache_epochs.py`). A
/// sleeping thread that is woken goes to an idle core.
pub(super) type FillHelper = rayon_core::ThreadPool;

impl WorkerPool {
    pub(super) fn new(count: usize) -> Result<WorkerPool> {
        let (tx, rx) = unbounded::<Task>();
        let mut threads = Vec::with_capacity(count);
        for i in 0..count {
            let rx = rx.clone();
            let handle = std::thread::Builder::new()
                .name(format!("compass-loader-{i}"))
                .spawn(move || {
                    while let Ok(task) = rx.recv() {
                        task();
                    }
                })
                .map_err(|e| LoaderError::config(format!("cannot start worker thread {i}: {e}")))?;
            threads.push(handle);
        }
        // With one worker, batches are filled by the coordinator alone (the second core, if
        // any, is the training step's). No helper to be had: the same, with a thread fewer.
        let fill = (count > 1)
            .then(start_fill_helper)
            .flatten()
            .map(|(pool, thread)| (Arc::new(pool), thread));
        Ok(WorkerPool {
            tasks: Some(tx),
            threads,
            fill,
        })
    }

    pub(super) fn sender(&self) -> Option<Sender<Task>> {
        self.tasks.clone()
    }

    /// The helper that fills half of a large array, if the pool has more than one worker.
    pub(super) fn fill_helper(&self) -> Option<Arc<FillHelper>> {
        self.fill.as_ref().map(|(pool, _)| pool.clone())
    }
}

/// The fill helper and its thread, started here rather than by rayon so that closing a loader
/// can join it (a rayon pool's threads exit on their own after it is dropped).
fn start_fill_helper() -> Option<(FillHelper, JoinHandle<()>)> {
    let mut thread = None;
    let pool = rayon_core::ThreadPoolBuilder::new()
        .num_threads(1)
        .spawn_handler(|worker| {
            thread = Some(
                std::thread::Builder::new()
                    .name("compass-loader-fill".into())
                    .spawn(|| worker.run())?,
            );
            Ok(())
        })
        .build()
        .ok()?;
    Some((pool, thread?))
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        self.tasks = None;
        for handle in self.threads.drain(..) {
            let _ = handle.join();
        }
        // The coordinator, which borrows the helper, has stopped before the pool is dropped: this
        // is its last handle, and dropping it lets the thread finish. Were it not the last, the
        // thread could not finish yet, and is left to end with the pool's last user.
        if let Some((pool, thread)) = self.fill.take() {
            if let Some(pool) = Arc::into_inner(pool) {
                drop(pool);
                let _ = thread.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fill_helper_only_beside_more_than_one_worker() {
        assert!(WorkerPool::new(1).unwrap().fill_helper().is_none());
        let pool = WorkerPool::new(2).unwrap();
        let helper = pool.fill_helper().unwrap();
        // It runs work on its own thread, not the caller's.
        let caller = std::thread::current().id();
        let mut on = None;
        helper.in_place_scope(|s| s.spawn(|_| on = Some(std::thread::current().id())));
        assert!(on.is_some_and(|id| id != caller));
    }
}
