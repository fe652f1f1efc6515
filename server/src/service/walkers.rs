//! The ray walkers of frames, kept with their tables from frame to frame.

use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::sync::{Mutex, PoisonError};

use tonic::Status;

use super::status;
use crate::map::{RayWalk, ScanUpdate, ScanWalker};

/// A frame's rays walked: the walker (with its tables) and the update it made.
pub(super) type Walked = (ScanWalker, ScanUpdate);

/// Ray walkers kept from frame to frame with their tables (a VLP-16 rotation's are 3 MB):
/// one per frame being walked, up to [`Walkers::KEPT`] kept. A frame is walked on up to
/// [`Walkers::set_threads`] threads (`serve --walk-threads`; see
/// [`super::ServiceConfig::walk_threads`]), on one while a batched query is in flight.
#[derive(Debug)]
pub(crate) struct Walkers {
    walk: RayWalk,
    pub(super) threads: AtomicUsize,
    kept: Mutex<Vec<ScanWalker>>,
}

impl Walkers {
    const KEPT: usize = 4;

    /// Walkers of `walk`, one thread per frame until [`Self::set_threads`].
    pub(crate) fn new(walk: RayWalk) -> Walkers {
        Walkers {
            walk,
            threads: AtomicUsize::new(1),
            kept: Mutex::new(Vec::new()),
        }
    }

    /// Lets each frame's rays be walked on up to `threads` threads (from the next frame).
    pub(crate) fn set_threads(&self, threads: usize) {
        self.threads.store(threads.max(1), Relaxed);
    }

    /// A kept walker, else a new one. Errors: a walk this CPU lacks (`serve` refuses such
    /// a configuration before serving).
    pub(super) fn take(&self) -> Result<ScanWalker, Status> {
        let kept = self
            .kept
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .pop();
        match kept {
            Some(w) => Ok(w),
            None => ScanWalker::new(self.walk).map_err(|e| status::engine("frame", e)),
        }
    }

    /// Keeps `walker`, with the tables of `update`, for a later frame.
    pub(super) fn keep(&self, mut walker: ScanWalker, update: ScanUpdate) {
        walker.recycle(update);
        let mut kept = self.kept.lock().unwrap_or_else(PoisonError::into_inner);
        if kept.len() < Self::KEPT {
            kept.push(walker);
        }
    }
}
