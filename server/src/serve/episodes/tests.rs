//! The store alone, under paused time: TTL, busy episodes, and ends and restarts racing a step.

use super::*;
use candle_core::{DType, Device, Tensor};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Episode `id` of the shared owner.
fn k(id: &str) -> EpisodeKey {
    EpisodeKey::new(Owner::Shared, id)
}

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
    store
        .start(&k("a"), "x".into(), emb(), 1, IfLive::Restart)
        .unwrap();
    store
        .start(&k("b"), "x".into(), emb(), 2, IfLive::Restart)
        .unwrap();
    assert!(matches!(
        store.start(&k("c"), "x".into(), emb(), 3, IfLive::Restart),
        Err(ServeError::TooManyEpisodes(2))
    ));
    tokio::time::advance(Duration::from_secs(6)).await;
    drop(store.checkout(&k("a")).unwrap()); // touching "a" keeps it alive
    tokio::time::advance(Duration::from_secs(6)).await;
    assert_eq!(store.sweep(), 1);
    assert!(matches!(
        store.checkout(&k("b")),
        Err(ServeError::EvictedEpisode(..))
    ));
    assert!(matches!(
        store.checkout(&k("zzz")),
        Err(ServeError::UnknownEpisode(_))
    ));
    assert_eq!(evicted.load(Ordering::SeqCst), 1);
    store
        .start(&k("c"), "x".into(), emb(), 3, IfLive::Restart)
        .unwrap(); // room again
    // A step on an expired episode evicts it on the spot, sweeper or not.
    tokio::time::advance(Duration::from_secs(11)).await;
    assert!(matches!(
        store.checkout(&k("c")),
        Err(ServeError::EvictedEpisode(..))
    ));
    assert_eq!(evicted.load(Ordering::SeqCst), 2);
}

#[tokio::test(start_paused = true)]
async fn a_dropped_step_returns_the_state_and_a_busy_episode_is_refused() {
    let store = EpisodeStore::new(4, Duration::from_secs(10), |_| {});
    store
        .start(&k("a"), "x".into(), emb(), 1, IfLive::Restart)
        .unwrap();
    let co = store.checkout(&k("a")).unwrap();
    assert!(matches!(
        store.checkout(&k("a")),
        Err(ServeError::EpisodeBusy(_))
    ));
    drop(co); // the client went away mid-step
    let co = store.checkout(&k("a")).unwrap();
    let mut s = co.state.clone().unwrap();
    s.step = 5;
    co.commit(s, None).unwrap();
    assert_eq!(store.end(&k("a")).unwrap(), 5);
}

/// Commits `n` steps of `id`, one checkout each.
fn take_steps(store: &Arc<EpisodeStore>, id: &str, n: u64) {
    for _ in 0..n {
        let co = store.checkout(&k(id)).unwrap();
        let mut s = co.state.clone().unwrap();
        s.step += 1;
        co.commit(s, None).unwrap();
    }
}

#[tokio::test(start_paused = true)]
async fn ending_during_a_step_counts_the_committed_steps_and_the_step_fails() {
    let store = EpisodeStore::new(4, Duration::from_secs(10), |_| {});
    store
        .start(&k("e"), "x".into(), emb(), 1, IfLive::Restart)
        .unwrap();
    take_steps(&store, "e", 3);
    let co = store.checkout(&k("e")).unwrap(); // step 3 in flight
    assert_eq!(store.end(&k("e")).unwrap(), 3);
    let mut s = co.state.clone().unwrap();
    s.step += 1;
    assert!(matches!(
        co.commit(s, None),
        Err(ServeError::EpisodeSuperseded(_, "ended"))
    ));
    assert!(matches!(
        store.checkout(&k("e")),
        Err(ServeError::UnknownEpisode(_))
    ));
}

#[tokio::test(start_paused = true)]
async fn a_restart_during_a_step_is_never_overwritten_by_that_step() {
    let store = EpisodeStore::new(4, Duration::from_secs(10), |_| {});
    let old = store
        .start(&k("e"), "x".into(), emb(), 1, IfLive::Restart)
        .unwrap();
    take_steps(&store, "e", 3);
    for finish in [true, false] {
        // The old step either finishes (and must not commit) or is dropped (and must not
        // put the old state back).
        let co = store.checkout(&k("e")).unwrap();
        let new = store
            .start(&k("e"), "y".into(), emb(), 9, IfLive::Restart)
            .unwrap();
        assert_ne!(old, new);
        if finish {
            let s = co.state.clone().unwrap();
            assert!(matches!(
                co.commit(s, None),
                Err(ServeError::EpisodeSuperseded(_, "restarted"))
            ));
        } else {
            drop(co);
        }
        let co = store.checkout(&k("e")).unwrap();
        let s = co.state.clone().unwrap();
        assert_eq!((s.step, s.seed, co.instruction.as_str()), (0, 9, "y"));
    }
}

#[tokio::test(start_paused = true)]
async fn a_refused_start_leaves_the_live_episode_alone_and_generations_guard_ends() {
    let store = EpisodeStore::new(4, Duration::from_secs(10), |_| {});
    let first = store
        .start(&k("e"), "x".into(), emb(), 1, IfLive::Restart)
        .unwrap();
    take_steps(&store, "e", 2);
    assert!(matches!(
        store.start(&k("e"), "y".into(), emb(), 2, IfLive::Refuse),
        Err(ServeError::EpisodeExists(_))
    ));
    let second = store
        .start(&k("e"), "z".into(), emb(), 3, IfLive::Restart)
        .unwrap();
    store.end_generation(&k("e"), first); // not the live episode any more: kept
    assert_eq!(store.end(&k("e")).unwrap(), 0);
    store
        .start(&k("f"), "x".into(), emb(), 1, IfLive::Refuse)
        .unwrap();
    assert!(second > first);
}

#[tokio::test]
async fn owners_never_see_each_others_episodes_under_the_same_id() {
    let store = EpisodeStore::new(4, Duration::from_secs(10), |_| {});
    let (a, b) = (Owner::Key([1; 32]), Owner::Key([2; 32]));
    let (ka, kb) = (EpisodeKey::new(a, "e"), EpisodeKey::new(b, "e"));
    store
        .start(&ka, "x".into(), emb(), 1, IfLive::Restart)
        .unwrap();
    for _ in 0..2 {
        let co = store.checkout(&ka).unwrap();
        let mut s = co.state.clone().unwrap();
        s.step += 1;
        co.commit(s, None).unwrap();
    }
    // B naming "e" finds nothing: the same error as an id nobody uses.
    let unknown = |r: Result<_, ServeError>| match r {
        Err(ServeError::UnknownEpisode(id)) => assert_eq!(id, "e"),
        Err(e) => panic!("{e:?}"),
        Ok(_) => panic!("found another owner's episode"),
    };
    unknown(store.checkout(&kb).map(drop));
    unknown(store.end(&kb).map(drop));
    // B starting "e" (even refusing a live one) starts its own, and A's is untouched.
    store
        .start(&kb, "y".into(), emb(), 2, IfLive::Refuse)
        .unwrap();
    assert_eq!(store.end(&kb).unwrap(), 0);
    assert_eq!(store.end(&ka).unwrap(), 2);
}
