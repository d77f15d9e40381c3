//! Per-frame values a pair sampler has already read and decoded (a stream's image at the
//! spec's side, its embedding, the force fields), so that the epochs after the first do not
//! read, decompress and resize them again. Bounded: past its budget it keeps what it holds
//! and later frames are read as before. The bytes served do not depend on it.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use touchline_store::{EpisodeId, FrameIndex};

/// One frame's decoded values of one table.
#[derive(Debug, Clone)]
pub(crate) enum Cached {
    Bytes(Arc<[u8]>),
    Floats(Arc<[f32]>),
}

/// The element types the cache holds.
pub(crate) trait Cacheable: Copy + 'static {
    fn wrap(values: &[Self]) -> Cached;
    fn unwrap(cached: &Cached) -> Option<&[Self]>;
}

impl Cacheable for u8 {
    fn wrap(values: &[u8]) -> Cached {
        Cached::Bytes(values.into())
    }
    fn unwrap(cached: &Cached) -> Option<&[u8]> {
        match cached {
            Cached::Bytes(values) => Some(values),
            Cached::Floats(_) => None,
        }
    }
}

impl Cacheable for f32 {
    fn wrap(values: &[f32]) -> Cached {
        Cached::Floats(values.into())
    }
    fn unwrap(cached: &Cached) -> Option<&[f32]> {
        match cached {
            Cached::Floats(values) => Some(values),
            Cached::Bytes(_) => None,
        }
    }
}

/// A slot (which table of the batch: a stream's image or embedding, the force fields), the
/// episode and the frame.
type Key = (usize, EpisodeId, u32);

/// What the cache did so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameCacheStats {
    /// Frame values served from the cache.
    pub hits: u64,
    /// Frame values read from the store.
    pub misses: u64,
    /// Bytes held.
    pub bytes: usize,
    /// The budget in bytes (0: off).
    pub budget: usize,
}

#[derive(Debug, Default)]
pub(crate) struct FrameCache {
    budget: AtomicUsize,
    hits: AtomicU64,
    misses: AtomicU64,
    inner: Mutex<Inner>,
}

#[derive(Debug, Default)]
struct Inner {
    bytes: usize,
    map: HashMap<Key, Cached>,
}

impl FrameCache {
    pub(crate) fn set_budget(&self, bytes: usize) {
        self.budget.store(bytes, Ordering::Relaxed);
    }

    fn on(&self) -> bool {
        self.budget.load(Ordering::Relaxed) > 0
    }

    /// Per request, its cached values (`None`: to be read).
    pub(crate) fn lookup<T: Cacheable>(
        &self,
        slot: usize,
        requests: &[(EpisodeId, FrameIndex)],
    ) -> Vec<Option<Cached>> {
        if !self.on() {
            return vec![None; requests.len()];
        }
        // A panic elsewhere while the lock was held leaves whole entries: the map stays usable.
        let inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        let found: Vec<Option<Cached>> = requests
            .iter()
            .map(|(episode, frame)| {
                inner
                    .map
                    .get(&(slot, episode.clone(), frame.0))
                    .filter(|c| T::unwrap(c).is_some())
                    .cloned()
            })
            .collect();
        let hits = found.iter().filter(|f| f.is_some()).count() as u64;
        self.hits.fetch_add(hits, Ordering::Relaxed);
        self.misses.fetch_add(requests.len() as u64 - hits, Ordering::Relaxed);
        found
    }

    /// Keeps `values` (`len` per request of `requests`) while the budget allows.
    pub(crate) fn keep<T: Cacheable>(
        &self,
        slot: usize,
        requests: &[(EpisodeId, FrameIndex)],
        values: &[T],
        len: usize,
    ) {
        if !self.on() || len == 0 {
            return;
        }
        let budget = self.budget.load(Ordering::Relaxed);
        let size = len * std::mem::size_of::<T>();
        let mut inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        for ((episode, frame), values) in requests.iter().zip(values.chunks_exact(len)) {
            if inner.bytes + size > budget {
                break;
            }
            let key = (slot, episode.clone(), frame.0);
            if let std::collections::hash_map::Entry::Vacant(e) = inner.map.entry(key) {
                e.insert(T::wrap(values));
                inner.bytes += size;
            }
        }
    }

    pub(crate) fn stats(&self) -> FrameCacheStats {
        let inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        FrameCacheStats {
            hits: self.hits.load(Ordering::Relaxed),
            misses: self.misses.load(Ordering::Relaxed),
            bytes: inner.bytes,
            budget: self.budget.load(Ordering::Relaxed),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn requests(frames: &[u32]) -> Vec<(EpisodeId, FrameIndex)> {
        let episode = EpisodeId::new("tacumi-000").unwrap();
        frames.iter().map(|&f| (episode.clone(), FrameIndex(f))).collect()
    }

    #[test]
    fn keeps_frames_until_its_budget_and_serves_them_back() {
        let cache = FrameCache::default();
        let asked = requests(&[0, 1, 2]);
        // Off: nothing kept, nothing found.
        cache.keep::<f32>(0, &asked, &[1.0; 6], 2);
        assert!(cache.lookup::<f32>(0, &asked).iter().all(Option::is_none));
        // Room for two frames of two floats.
        cache.set_budget(16);
        cache.keep::<f32>(0, &asked, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2);
        let found = cache.lookup::<f32>(0, &asked);
        let values: Vec<Option<Vec<f32>>> = found
            .iter()
            .map(|c| c.as_ref().and_then(|c| f32::unwrap(c)).map(<[f32]>::to_vec))
            .collect();
        assert_eq!(values, vec![Some(vec![1.0, 2.0]), Some(vec![3.0, 4.0]), None]);
        // Another slot, or another element type under the same key, is not a hit.
        assert!(cache.lookup::<f32>(1, &asked).iter().all(Option::is_none));
        assert!(cache.lookup::<u8>(0, &asked).iter().all(Option::is_none));
        let stats = cache.stats();
        assert_eq!((stats.bytes, stats.budget, stats.hits), (16, 16, 2));
        // Lookups while off count nothing.
        assert_eq!(stats.misses, 1 + 3 + 3);
    }
}
