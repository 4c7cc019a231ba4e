//! The episode store: per-episode planner state, with a size limit and an idle TTL.
//!
//! A step *checks out* its episode's state, computes without holding the lock, and *commits*
//! the new state; if the request is dropped midway (the client went away), the guard puts the
//! old state back, so an abandoned step never corrupts or wedges its episode. Time is tokio's,
//! so tests can pause it.

use super::error::ServeError;
use crate::policy::EpisodeState;
use crate::policy::language::InstructionEmbedding;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::time::Instant;

/// How many evicted ids are remembered, to say "evicted" instead of "not found".
const EVICTED_MEMORY: usize = 16_384;

struct Entry {
    state: Option<EpisodeState>,
    instruction: String,
    embedding: Arc<InstructionEmbedding>,
    last_used: Instant,
}

#[derive(Default)]
struct Inner {
    live: HashMap<String, Entry>,
    evicted: HashSet<String>,
    evicted_order: VecDeque<String>,
}

impl Inner {
    fn evict(&mut self, id: &str) {
        self.live.remove(id);
        if self.evicted.insert(id.to_owned()) {
            self.evicted_order.push_back(id.to_owned());
        }
        while self.evicted_order.len() > EVICTED_MEMORY {
            if let Some(old) = self.evicted_order.pop_front() {
                self.evicted.remove(&old);
            }
        }
    }
}

/// All live episodes.
pub struct EpisodeStore {
    inner: Mutex<Inner>,
    max: usize,
    ttl: Duration,
    on_evict: Box<dyn Fn(usize) + Send + Sync>,
}

/// A checked-out episode: its state is lent to one step.
pub struct Checkout {
    store: Arc<EpisodeStore>,
    id: String,
    /// The state before the step.
    pub state: Option<EpisodeState>,
    /// The episode's instruction.
    pub instruction: String,
    /// Its encoding.
    pub embedding: Arc<InstructionEmbedding>,
}

impl EpisodeStore {
    /// A store of at most `max` episodes, each evicted after `ttl` idle; `on_evict(n)` is told
    /// of every eviction (for metrics).
    pub fn new(
        max: usize,
        ttl: Duration,
        on_evict: impl Fn(usize) + Send + Sync + 'static,
    ) -> Arc<Self> {
        Arc::new(Self {
            inner: Mutex::default(),
            max,
            ttl,
            on_evict: Box::new(on_evict),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner
            .lock()
            .expect("episode store poisoned: this is a bug")
    }

    /// Live episodes.
    pub fn len(&self) -> usize {
        self.lock().live.len()
    }

    /// True when no episode is live.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Starts `id` afresh (an existing episode of that id is reset).
    pub fn start(
        &self,
        id: &str,
        instruction: String,
        embedding: Arc<InstructionEmbedding>,
        seed: u64,
    ) -> Result<(), ServeError> {
        self.sweep();
        let mut inner = self.lock();
        if !inner.live.contains_key(id) && inner.live.len() >= self.max {
            return Err(ServeError::TooManyEpisodes(self.max));
        }
        inner.evicted.remove(id);
        let entry = Entry {
            state: Some(EpisodeState::new(seed)),
            instruction,
            embedding,
            last_used: Instant::now(),
        };
        inner.live.insert(id.to_owned(), entry);
        Ok(())
    }

    /// Ends `id`, returning how many steps it took.
    pub fn end(&self, id: &str) -> Result<u64, ServeError> {
        let mut inner = self.lock();
        match inner.live.remove(id) {
            Some(e) => Ok(e.state.map_or(0, |s| s.step)),
            None if inner.evicted.contains(id) => {
                Err(ServeError::EvictedEpisode(id.into(), self.ttl))
            }
            None => Err(ServeError::UnknownEpisode(id.into())),
        }
    }

    /// Lends `id`'s state to one step. Only this episode's expiry is checked here (the step path
    /// stays O(1)); the background sweeper evicts the others.
    pub fn checkout(self: &Arc<Self>, id: &str) -> Result<Checkout, ServeError> {
        let mut inner = self.lock();
        let expired = inner
            .live
            .get(id)
            .is_some_and(|e| e.state.is_some() && e.last_used.elapsed() > self.ttl);
        if expired {
            inner.evict(id);
            drop(inner);
            (self.on_evict)(1);
            return Err(ServeError::EvictedEpisode(id.into(), self.ttl));
        }
        let Some(e) = inner.live.get_mut(id) else {
            return Err(if inner.evicted.contains(id) {
                ServeError::EvictedEpisode(id.into(), self.ttl)
            } else {
                ServeError::UnknownEpisode(id.into())
            });
        };
        let state = e
            .state
            .take()
            .ok_or_else(|| ServeError::EpisodeBusy(id.into()))?;
        e.last_used = Instant::now();
        Ok(Checkout {
            store: self.clone(),
            id: id.to_owned(),
            state: Some(state),
            instruction: e.instruction.clone(),
            embedding: e.embedding.clone(),
        })
    }

    /// Evicts every episode idle for longer than the TTL (checked-out ones are not idle).
    pub fn sweep(&self) -> usize {
        let now = Instant::now();
        let mut inner = self.lock();
        let expired: Vec<String> = inner
            .live
            .iter()
            .filter(|(_, e)| e.state.is_some() && now.duration_since(e.last_used) > self.ttl)
            .map(|(k, _)| k.clone())
            .collect();
        for id in &expired {
            inner.evict(id);
        }
        drop(inner);
        if !expired.is_empty() {
            (self.on_evict)(expired.len());
        }
        expired.len()
    }
}

impl Checkout {
    /// Returns the new state (and, if the step changed it, the new instruction) to the store.
    pub fn commit(
        mut self,
        state: EpisodeState,
        instruction: Option<(String, Arc<InstructionEmbedding>)>,
    ) {
        self.state = None;
        let mut inner = self.store.lock();
        if let Some(e) = inner.live.get_mut(&self.id) {
            e.state = Some(state);
            e.last_used = Instant::now();
            if let Some((text, emb)) = instruction {
                e.instruction = text;
                e.embedding = emb;
            }
        }
    }
}

impl Drop for Checkout {
    fn drop(&mut self) {
        if let Some(old) = self.state.take() {
            let mut inner = self.store.lock();
            if let Some(e) = inner.live.get_mut(&self.id) {
                e.state.get_or_insert(old);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor};
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn emb() -> Arc<InstructionEmbedding> {
        Arc::new(InstructionEmbedding {
            tokens: Tensor::zeros((1, 4), DType::F32, &Device::Cpu).unwrap(),
            pooled: vec![],
        })
    }

    #[tokio::test(start_paused = true)]
    async fn idle_episodes_are_evicted_after_the_ttl_and_reported_as_evicted() {
        let evicted = Arc::new(AtomicUsize::new(0));
        let counter = evicted.clone();
        let store = EpisodeStore::new(2, Duration::from_secs(10), move |n| {
            counter.fetch_add(n, Ordering::SeqCst);
        });
        store.start("a", "x".into(), emb(), 1).unwrap();
        store.start("b", "x".into(), emb(), 2).unwrap();
        assert!(matches!(
            store.start("c", "x".into(), emb(), 3),
            Err(ServeError::TooManyEpisodes(2))
        ));
        tokio::time::advance(Duration::from_secs(6)).await;
        drop(store.checkout("a").unwrap()); // touching "a" keeps it alive
        tokio::time::advance(Duration::from_secs(6)).await;
        assert_eq!(store.sweep(), 1);
        assert!(matches!(
            store.checkout("b"),
            Err(ServeError::EvictedEpisode(..))
        ));
        assert!(matches!(
            store.checkout("zzz"),
            Err(ServeError::UnknownEpisode(_))
        ));
        assert_eq!(evicted.load(Ordering::SeqCst), 1);
        store.start("c", "x".into(), emb(), 3).unwrap(); // room again
        // A step on an expired episode evicts it on the spot, sweeper or not.
        tokio::time::advance(Duration::from_secs(11)).await;
        assert!(matches!(
            store.checkout("c"),
            Err(ServeError::EvictedEpisode(..))
        ));
        assert_eq!(evicted.load(Ordering::SeqCst), 2);
    }

    #[tokio::test(start_paused = true)]
    async fn a_dropped_step_returns_the_state_and_a_busy_episode_is_refused() {
        let store = EpisodeStore::new(4, Duration::from_secs(10), |_| {});
        store.start("a", "x".into(), emb(), 1).unwrap();
        let co = store.checkout("a").unwrap();
        assert!(matches!(
            store.checkout("a"),
            Err(ServeError::EpisodeBusy(_))
        ));
        drop(co); // the client went away mid-step
        let co = store.checkout("a").unwrap();
        let mut s = co.state.clone().unwrap();
        s.step = 5;
        co.commit(s, None);
        assert_eq!(store.end("a").unwrap(), 5);
    }
}
