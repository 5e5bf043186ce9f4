//! The scheduling of a running epoch: one coordinator thread walks the epoch plan, keeps
//! [`BATCHES_IN_FLIGHT`] batches' frame tasks queued for the workers, finishes the oldest, and
//! sends it to the consumer through a bounded queue (the prefetch).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use crossbeam_channel::{bounded, Receiver, Sender};

use super::assemble::{submit, PendingBatch};
use super::pool::Task;
use super::{Batch, Shared};
use crate::error::{LoaderError, Result};
use crate::sample::{Cursor, EpochPlan};

/// Batches whose frame tasks are queued at the same time: two, so that workers never idle at
/// the end of a batch, while FIFO order still finishes the older batch first.
pub(super) const BATCHES_IN_FLIGHT: usize = 2;

/// A running epoch: its coordinator thread and the queue of finished batches.
pub(super) struct Running {
    pub(super) rx: Receiver<Result<Batch>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Running {
    /// Starts the coordinator of the epoch `plan` at `cursor`, queueing frame tasks on `tasks`.
    pub(super) fn start(
        shared: Arc<Shared>,
        tasks: Sender<Task>,
        plan: Arc<EpochPlan>,
        cursor: Cursor,
    ) -> Result<Running> {
        // The queue holds what `prefetch` leaves beyond the batches in flight.
        let (tx, rx) = bounded(shared.config.prefetch.saturating_sub(1).max(1));
        let stop = Arc::new(AtomicBool::new(false));
        let stop_flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("compass-loader-coordinator".into())
            .spawn(move || {
                let mut inflight: VecDeque<PendingBatch> = VecDeque::new();
                let mut next = cursor.batch;
                // A batch that could not be queued (its arrays not allocated): reported in its
                // place, after the batches before it.
                let mut unqueued: Option<LoaderError> = None;
                loop {
                    while inflight.len() < BATCHES_IN_FLIGHT
                        && next < plan.batches.len()
                        && unqueued.is_none()
                        && !stop_flag.load(Ordering::Relaxed)
                    {
                        match submit(&shared, &tasks, &plan, next, &stop_flag) {
                            Ok(pending) => inflight.push_back(pending),
                            Err(e) => unqueued = Some(e),
                        }
                        next += 1;
                    }
                    let Some(pending) = inflight.pop_front() else {
                        if let Some(e) = unqueued {
                            let _ = tx.send(Err(e));
                        }
                        return;
                    };
                    let batch = pending.finish(&shared, cursor.epoch, &plan);
                    let failed = batch.is_err();
                    if stop_flag.load(Ordering::Relaxed) || tx.send(batch).is_err() || failed {
                        return;
                    }
                }
            })
            .map_err(|e| LoaderError::config(format!("cannot start the loader thread: {e}")))?;
        Ok(Running {
            rx,
            stop,
            handle: Some(handle),
        })
    }

    /// Stops the coordinator and joins it; batches not yet taken are dropped.
    pub(super) fn shutdown(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Dropping the receiver unblocks a coordinator waiting to send.
        drop(std::mem::replace(&mut self.rx, bounded(0).1));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
