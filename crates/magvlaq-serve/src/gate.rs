//! Admission control: at most `max_concurrent` localisations running and `max_queued`
//! more requests admitted and waiting; anything beyond is refused at once.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Instant;

/// Counts something while alive (requests queued, localisations running).
#[derive(Debug)]
pub(crate) struct CountGuard(Arc<AtomicUsize>);

impl CountGuard {
    fn new(counter: &Arc<AtomicUsize>) -> Self {
        counter.fetch_add(1, Ordering::SeqCst);
        Self(Arc::clone(counter))
    }
}

impl Drop for CountGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A request admitted to the queue (holding one of `max_concurrent + max_queued` slots).
#[derive(Debug)]
pub(crate) struct Admitted {
    slot: OwnedSemaphorePermit,
    queued: CountGuard,
}

/// A request holding a worker: everything it holds is released when this drops, so a
/// localisation keeps its place until the backend returns, even after its request gave up.
#[derive(Debug)]
pub(crate) struct Running {
    _slot: OwnedSemaphorePermit,
    _worker: OwnedSemaphorePermit,
    _in_flight: CountGuard,
}

/// The two bounds and their counters.
#[derive(Debug)]
pub(crate) struct Gate {
    /// `max_concurrent + max_queued` slots: admitted requests, running or waiting.
    slots: Arc<Semaphore>,
    /// `max_concurrent` workers.
    workers: Arc<Semaphore>,
    queued: Arc<AtomicUsize>,
    in_flight: Arc<AtomicUsize>,
}

impl Gate {
    /// A gate for `max_concurrent` (at least 1) running and `max_queued` waiting.
    pub fn new(max_concurrent: usize, max_queued: usize) -> Self {
        let workers = max_concurrent.clamp(1, Semaphore::MAX_PERMITS);
        let slots = workers.saturating_add(max_queued).min(Semaphore::MAX_PERMITS);
        Self {
            slots: Arc::new(Semaphore::new(slots)),
            workers: Arc::new(Semaphore::new(workers)),
            queued: Arc::new(AtomicUsize::new(0)),
            in_flight: Arc::new(AtomicUsize::new(0)),
        }
    }

    /// Admits a request if a slot is free, without waiting.
    pub fn try_admit(&self) -> Option<Admitted> {
        let slot = Arc::clone(&self.slots).try_acquire_owned().ok()?;
        Some(Admitted { slot, queued: CountGuard::new(&self.queued) })
    }

    /// Waits for a worker until `deadline`; `None` when the deadline passed first.
    pub async fn run(&self, admitted: Admitted, deadline: Instant) -> Option<Running> {
        let acquire = Arc::clone(&self.workers).acquire_owned();
        // The worker semaphore is never closed, so an error cannot happen; treat it as a
        // timeout rather than panicking.
        let worker = tokio::time::timeout_at(deadline, acquire).await.ok()?.ok()?;
        let Admitted { slot, queued } = admitted;
        let in_flight = CountGuard::new(&self.in_flight);
        drop(queued);
        Some(Running { _slot: slot, _worker: worker, _in_flight: in_flight })
    }

    /// Requests admitted and not yet running.
    pub fn queued(&self) -> usize {
        self.queued.load(Ordering::SeqCst)
    }

    /// Localisations running (including ones whose request already timed out).
    pub fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn bounds_running_and_waiting() {
        let gate = Gate::new(1, 1);
        let a = gate.try_admit().expect("first slot");
        let b = gate.try_admit().expect("second slot");
        assert!(gate.try_admit().is_none(), "both slots taken");
        assert_eq!(gate.queued(), 2);
        let deadline = Instant::now() + Duration::from_millis(50);
        let running = gate.run(a, deadline).await.expect("a worker is free");
        assert_eq!((gate.queued(), gate.in_flight()), (1, 1));
        assert!(gate.run(b, deadline).await.is_none(), "the only worker is busy");
        assert_eq!((gate.queued(), gate.in_flight()), (0, 1));
        drop(running);
        assert_eq!((gate.queued(), gate.in_flight()), (0, 0));
        assert!(gate.try_admit().is_some());
    }
}
