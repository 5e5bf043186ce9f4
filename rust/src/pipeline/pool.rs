//! The worker threads: one FIFO queue of tasks that they drain.

use std::thread::JoinHandle;

use crossbeam_channel::{unbounded, Sender};

use crate::error::{LoaderError, Result};

/// A unit of work for a worker thread.
pub(super) type Task = Box<dyn FnOnce() + Send>;

/// Worker threads draining one FIFO queue of tasks. Dropping it closes the queue and joins the
/// threads once the queued tasks are done.
pub(super) struct WorkerPool {
    tasks: Option<Sender<Task>>,
    threads: Vec<JoinHandle<()>>,
}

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
        Ok(WorkerPool {
            tasks: Some(tx),
            threads,
        })
    }

    pub(super) fn sender(&self) -> Option<Sender<Task>> {
        self.tasks.clone()
    }
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        self.tasks = None;
        for handle in self.threads.drain(..) {
            let _ = handle.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queued_tasks_run_on_the_workers_and_finish_before_the_drop_returns() {
        let pool = WorkerPool::new(2).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let caller = std::thread::current().id();
        for _ in 0..8 {
            let tx = tx.clone();
            let task: Task = Box::new(move || tx.send(std::thread::current().id()).unwrap());
            pool.sender().unwrap().send(task).unwrap();
        }
        drop((pool, tx));
        let ran: Vec<_> = rx.iter().collect();
        assert!(ran.len() == 8 && ran.iter().all(|&id| id != caller));
    }
}
