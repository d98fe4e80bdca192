//! One request at a time writes a resumable upload. A tablet whose link dropped mid-`PATCH`
//! comes back on a new connection while the server may still be waiting on the old one's
//! body; the new request asks the old one to let go (tus's lock release): the old one keeps
//! what arrived, answers, and ends, and only then is the offset read and the next bytes taken.
//! Two requests never append to one upload at once.
//!
//! The registry lives in the API process that serves the upload's bytes: one per data folder.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{Notify, OwnedMutexGuard};

#[derive(Default)]
struct Entry {
    lock: Arc<tokio::sync::Mutex<()>>,
    /// Told when another request wants the upload: the holder's.
    release: Arc<Notify>,
}

/// Who writes which upload now.
#[derive(Clone, Default)]
pub struct Writers {
    uploads: Arc<Mutex<HashMap<String, Entry>>>,
}

/// The upload held by one request; let go when dropped.
pub struct Writer {
    id: String,
    guard: Option<OwnedMutexGuard<()>>,
    release: Arc<Notify>,
    writers: Writers,
}

impl Writers {
    /// Holds upload `id` for this request, first asking whoever holds it to let go, and
    /// waiting up to `wait` for that. None if it was not let go in time.
    pub async fn hold(&self, id: &str, wait: Duration) -> Option<Writer> {
        let lock = {
            let mut uploads = self.uploads.lock().unwrap_or_else(|e| e.into_inner());
            let entry = uploads.entry(id.to_string()).or_default();
            match entry.lock.clone().try_lock_owned() {
                Ok(guard) => return Some(self.held(&mut uploads, id, guard)),
                Err(_) => {
                    // A permit stays until the holder looks: it cannot be missed.
                    entry.release.notify_one();
                    entry.lock.clone()
                }
            }
        };
        let guard = tokio::time::timeout(wait, lock.lock_owned()).await;
        let mut uploads = self.uploads.lock().unwrap_or_else(|e| e.into_inner());
        match guard {
            Ok(guard) => Some(self.held(&mut uploads, id, guard)),
            Err(_) => {
                Self::forget_if_idle(&mut uploads, id);
                None
            }
        }
    }

    /// The new holder gets a fresh release signal: a request made of its predecessor is not
    /// taken as made of it.
    fn held(
        &self,
        uploads: &mut HashMap<String, Entry>,
        id: &str,
        guard: OwnedMutexGuard<()>,
    ) -> Writer {
        let release = Arc::new(Notify::new());
        if let Some(entry) = uploads.get_mut(id) {
            entry.release = release.clone();
        }
        Writer {
            id: id.to_string(),
            guard: Some(guard),
            release,
            writers: self.clone(),
        }
    }

    /// Drops the entry of an upload nobody holds or waits for.
    fn forget_if_idle(uploads: &mut HashMap<String, Entry>, id: &str) {
        if uploads
            .get(id)
            .is_some_and(|e| Arc::strong_count(&e.lock) == 1)
        {
            uploads.remove(id);
        }
    }

    /// Uploads held or waited for now.
    #[cfg(test)]
    fn len(&self) -> usize {
        self.uploads.lock().unwrap().len()
    }
}

impl Writer {
    /// Resolves when another request asks for the upload.
    pub async fn asked_to_let_go(&self) {
        self.release.notified().await
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        drop(self.guard.take());
        let mut uploads = self
            .writers
            .uploads
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        Writers::forget_if_idle(&mut uploads, &self.id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_new_request_takes_an_upload_over_from_one_that_hangs() {
        let writers = Writers::default();
        let first = writers.hold("u", Duration::from_secs(1)).await.unwrap();
        // The first request waits on a body that never comes, until it is asked to let go.
        let hung = tokio::spawn(async move {
            first.asked_to_let_go().await;
            drop(first);
        });
        let second = writers.hold("u", Duration::from_secs(5)).await;
        assert!(second.is_some(), "the hung request let go");
        hung.await.unwrap();
        // The new holder is not told to let go by the request made of the old one.
        let second = second.unwrap();
        let told = tokio::time::timeout(Duration::from_millis(50), second.asked_to_let_go()).await;
        assert!(told.is_err());
        drop(second);
        assert_eq!(writers.len(), 0, "nothing is kept for uploads nobody holds");
    }

    #[tokio::test]
    async fn a_holder_that_does_not_let_go_keeps_the_upload() {
        let writers = Writers::default();
        let first = writers.hold("u", Duration::from_secs(1)).await.unwrap();
        assert!(writers.hold("u", Duration::from_millis(50)).await.is_none());
        // Another upload is not held by it.
        assert!(writers.hold("v", Duration::from_millis(50)).await.is_some());
        drop(first);
        assert!(writers.hold("u", Duration::from_millis(50)).await.is_some());
        assert_eq!(writers.len(), 0);
    }
}
