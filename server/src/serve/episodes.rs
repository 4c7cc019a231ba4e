//! The episode store: per-episode planner state, with a size limit and an idle TTL.
//!
//! A step *checks out* its episode's state, computes without holding the lock, and *commits*
//! the new state; if the request is dropped midway (the client went away), the guard puts the
//! old state back, so an abandoned step never corrupts or wedges its episode. Time is tokio's,
//! so tests can pause it.
//!
//! Ending or restarting an episode does not wait for a step in flight: it wins, and the step,
//! whose result belongs to an episode that no longer exists, fails to commit (`ABORTED`). Each
//! start of an id is a new *generation*, so a step checked out of the old episode can never
//! write into the new one, nor a stream end an episode that was restarted under it.
//!
//! Episodes are kept by [`EpisodeKey`]: the id *and* its owner. A caller only ever names its own
//! episodes; another owner's episode under the same id is simply a different key, so naming it
//! finds nothing (NOT_FOUND, the same message as for an id nobody uses), starting it starts an
//! episode of the caller's own, and nothing a caller does can reach or reveal another's.

use super::error::ServeError;
use super::owner::Owner;
use crate::policy::EpisodeState;
use crate::policy::language::InstructionEmbedding;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::time::Instant;

/// How many evicted ids are remembered, to say "evicted" instead of "not found".
const EVICTED_MEMORY: usize = 16_384;

/// An episode's name in the store: who owns it and the id it was started under.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct EpisodeKey {
    /// Whose it is.
    pub owner: Owner,
    /// The id the client chose (or the server generated).
    pub id: String,
}

impl EpisodeKey {
    /// `owner`'s episode `id`.
    pub fn new(owner: Owner, id: impl Into<String>) -> Self {
        Self {
            owner,
            id: id.into(),
        }
    }
}

struct Entry {
    /// `None` while a step has it checked out.
    state: Option<EpisodeState>,
    /// Steps committed so far (known even while a step is out).
    steps: u64,
    /// Which start of this id the entry is.
    generation: u64,
    instruction: String,
    embedding: Arc<InstructionEmbedding>,
    last_used: Instant,
}

#[derive(Default)]
struct Inner {
    live: HashMap<EpisodeKey, Entry>,
    evicted: HashSet<EpisodeKey>,
    evicted_order: VecDeque<EpisodeKey>,
    next_generation: u64,
}

impl Inner {
    fn evict(&mut self, key: &EpisodeKey) {
        self.live.remove(key);
        if self.evicted.insert(key.clone()) {
            self.evicted_order.push_back(key.clone());
        }
        while self.evicted_order.len() > EVICTED_MEMORY {
            if let Some(old) = self.evicted_order.pop_front() {
                self.evicted.remove(&old);
            }
        }
    }

    /// Why `key` is not live: evicted, or never started (by this owner: another owner's episode
    /// under the same id is a different key, so it reads exactly as an id nobody uses).
    fn missing(&self, key: &EpisodeKey, ttl: Duration) -> ServeError {
        if self.evicted.contains(key) {
            ServeError::EvictedEpisode(key.id.clone(), ttl)
        } else {
            ServeError::UnknownEpisode(key.id.clone())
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

/// What `start` does when the id is already live.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IfLive {
    /// Start it afresh (StartEpisode).
    Restart,
    /// Refuse with `ALREADY_EXISTS` (a stream starts only episodes of its own).
    Refuse,
}

/// A checked-out episode: its state is lent to one step.
pub struct Checkout {
    store: Arc<EpisodeStore>,
    key: EpisodeKey,
    /// The generation it was checked out of (see [`EpisodeStore::start`]).
    pub generation: u64,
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

    /// Starts `key` afresh, or refuses if it is live and `if_live` says so; returns the new
    /// episode's generation. A step in flight on the old episode will fail to commit.
    pub fn start(
        &self,
        key: &EpisodeKey,
        instruction: String,
        embedding: Arc<InstructionEmbedding>,
        seed: u64,
        if_live: IfLive,
    ) -> Result<u64, ServeError> {
        self.sweep();
        let mut inner = self.lock();
        let live = inner.live.contains_key(key);
        if live && if_live == IfLive::Refuse {
            return Err(ServeError::EpisodeExists(key.id.clone()));
        }
        if !live && inner.live.len() >= self.max {
            return Err(ServeError::TooManyEpisodes(self.max));
        }
        inner.evicted.remove(key);
        inner.next_generation += 1;
        let generation = inner.next_generation;
        let entry = Entry {
            state: Some(EpisodeState::new(seed)),
            steps: 0,
            generation,
            instruction,
            embedding,
            last_used: Instant::now(),
        };
        inner.live.insert(key.clone(), entry);
        Ok(generation)
    }

    /// Ends `key`, returning how many steps it committed (a step in flight does not count: it
    /// will fail to commit).
    pub fn end(&self, key: &EpisodeKey) -> Result<u64, ServeError> {
        let mut inner = self.lock();
        match inner.live.remove(key) {
            Some(e) => Ok(e.steps),
            None => Err(inner.missing(key, self.ttl)),
        }
    }

    /// Ends `key` if it is still the episode of `generation` (a stream ending its own episode,
    /// which may have been restarted or ended by someone else meanwhile).
    pub fn end_generation(&self, key: &EpisodeKey, generation: u64) {
        let mut inner = self.lock();
        if inner
            .live
            .get(key)
            .is_some_and(|e| e.generation == generation)
        {
            inner.live.remove(key);
        }
    }

    /// Lends `key`'s state to one step. Only this episode's expiry is checked here (the step path
    /// stays O(1)); the background sweeper evicts the others.
    pub fn checkout(self: &Arc<Self>, key: &EpisodeKey) -> Result<Checkout, ServeError> {
        let mut inner = self.lock();
        let expired = inner
            .live
            .get(key)
            .is_some_and(|e| e.state.is_some() && e.last_used.elapsed() > self.ttl);
        if expired {
            inner.evict(key);
            drop(inner);
            (self.on_evict)(1);
            return Err(ServeError::EvictedEpisode(key.id.clone(), self.ttl));
        }
        let Some(e) = inner.live.get_mut(key) else {
            return Err(inner.missing(key, self.ttl));
        };
        let state = e
            .state
            .take()
            .ok_or_else(|| ServeError::EpisodeBusy(key.id.clone()))?;
        e.last_used = Instant::now();
        Ok(Checkout {
            store: self.clone(),
            key: key.clone(),
            generation: e.generation,
            state: Some(state),
            instruction: e.instruction.clone(),
            embedding: e.embedding.clone(),
        })
    }

    /// Evicts every episode idle for longer than the TTL (checked-out ones are not idle).
    pub fn sweep(&self) -> usize {
        let now = Instant::now();
        let mut inner = self.lock();
        let expired: Vec<EpisodeKey> = inner
            .live
            .iter()
            .filter(|(_, e)| e.state.is_some() && now.duration_since(e.last_used) > self.ttl)
            .map(|(k, _)| k.clone())
            .collect();
        for key in &expired {
            inner.evict(key);
        }
        drop(inner);
        if !expired.is_empty() {
            (self.on_evict)(expired.len());
        }
        expired.len()
    }
}

impl Checkout {
    /// Returns the new state (and, if the step changed it, the new instruction) to the store;
    /// fails if the episode was ended or restarted while the step was out.
    pub fn commit(
        mut self,
        state: EpisodeState,
        instruction: Option<(String, Arc<InstructionEmbedding>)>,
    ) -> Result<(), ServeError> {
        self.state = None;
        let mut inner = self.store.lock();
        let id = &self.key.id;
        let e = match inner.live.get_mut(&self.key) {
            Some(e) if e.generation == self.generation => e,
            Some(_) => return Err(ServeError::EpisodeSuperseded(id.clone(), "restarted")),
            None => return Err(ServeError::EpisodeSuperseded(id.clone(), "ended")),
        };
        e.steps = state.step;
        e.state = Some(state);
        e.last_used = Instant::now();
        if let Some((text, emb)) = instruction {
            e.instruction = text;
            e.embedding = emb;
        }
        Ok(())
    }
}

impl Drop for Checkout {
    /// An uncommitted step puts the old state back, unless its episode is gone or restarted.
    fn drop(&mut self) {
        if let Some(old) = self.state.take() {
            let mut inner = self.store.lock();
            if let Some(e) = inner.live.get_mut(&self.key)
                && e.generation == self.generation
            {
                e.state = Some(old);
            }
        }
    }
}

#[cfg(test)]
mod tests;
