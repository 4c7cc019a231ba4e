//! The instruction-embedding cache: least recently used first out, bounded by bytes.
//!
//! An embedding's size depends on its instruction's token count (`tokens × 384` floats, up to
//! ~100 KB), so a bound on the number of entries bounds nothing useful: 4,000 distinct long
//! instructions once held ~450 MB. The budget counts every byte the cache keeps alive.

use super::InstructionEmbedding;
use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

/// Bookkeeping per entry (the key twice, the map and the order), counted against the budget.
const ENTRY_OVERHEAD: usize = 128;

/// What the cache holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Instructions cached.
    pub entries: usize,
    /// Bytes they take (embeddings, keys, bookkeeping).
    pub bytes: usize,
    /// The budget `bytes` stays within.
    pub budget: usize,
}

struct Slot {
    embedding: Arc<InstructionEmbedding>,
    bytes: usize,
    used: u64,
}

/// Embeddings by instruction, within a byte budget.
pub struct EmbeddingCache {
    budget: usize,
    bytes: usize,
    clock: u64,
    slots: HashMap<String, Slot>,
    /// Last use → key, oldest first: what to evict next.
    order: BTreeMap<u64, String>,
}

impl EmbeddingCache {
    /// An empty cache that keeps at most `budget` bytes.
    pub fn new(budget: usize) -> Self {
        Self {
            budget,
            bytes: 0,
            clock: 0,
            slots: HashMap::new(),
            order: BTreeMap::new(),
        }
    }

    /// The embedding of `text`, if cached (it becomes the most recently used).
    pub fn get(&mut self, text: &str) -> Option<Arc<InstructionEmbedding>> {
        self.clock += 1;
        let slot = self.slots.get_mut(text)?;
        self.order.remove(&slot.used);
        slot.used = self.clock;
        self.order.insert(self.clock, text.to_owned());
        Some(slot.embedding.clone())
    }

    /// Caches `embedding` for `text`, evicting the least recently used until it fits; one larger
    /// than the whole budget is not kept.
    pub fn insert(&mut self, text: &str, embedding: Arc<InstructionEmbedding>) {
        let bytes = size_of(text, &embedding);
        if bytes > self.budget {
            return;
        }
        self.remove(text);
        while self.bytes + bytes > self.budget {
            let Some((_, oldest)) = self.order.pop_first() else {
                break;
            };
            if let Some(s) = self.slots.remove(&oldest) {
                self.bytes -= s.bytes;
            }
        }
        self.clock += 1;
        self.order.insert(self.clock, text.to_owned());
        let used = self.clock;
        self.slots.insert(
            text.to_owned(),
            Slot {
                embedding,
                bytes,
                used,
            },
        );
        self.bytes += bytes;
    }

    fn remove(&mut self, text: &str) {
        if let Some(s) = self.slots.remove(text) {
            self.order.remove(&s.used);
            self.bytes -= s.bytes;
        }
    }

    /// Entries, bytes and budget.
    pub fn stats(&self) -> CacheStats {
        CacheStats {
            entries: self.slots.len(),
            bytes: self.bytes,
            budget: self.budget,
        }
    }
}

/// Bytes an entry keeps alive.
fn size_of(text: &str, e: &InstructionEmbedding) -> usize {
    let floats = e.tokens.elem_count() + e.pooled.len();
    floats * std::mem::size_of::<f32>() + 2 * text.len() + ENTRY_OVERHEAD
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor};

    /// An embedding of `tokens` tokens of width 4: 16 bytes a token.
    fn emb(tokens: usize) -> Arc<InstructionEmbedding> {
        Arc::new(InstructionEmbedding {
            tokens: Tensor::zeros((tokens, 4), DType::F32, &Device::Cpu).unwrap(),
            pooled: vec![0.0; 4],
        })
    }

    #[test]
    fn stays_within_its_byte_budget_evicting_the_least_recently_used() {
        // Each entry: 10 tokens × 16 B + 16 B pooled + 2 × 2 B key + overhead = 308 B.
        let one = size_of("i0", &emb(10));
        assert_eq!(one, 308);
        let mut c = EmbeddingCache::new(3 * one);
        for i in 0..3 {
            c.insert(&format!("i{i}"), emb(10));
        }
        assert!(c.get("i0").is_some()); // i1 is now the least recently used
        c.insert("i3", emb(10));
        assert!(c.get("i1").is_none());
        for k in ["i0", "i2", "i3"] {
            assert!(c.get(k).is_some(), "{k}");
        }
        assert_eq!(
            c.stats(),
            CacheStats {
                entries: 3,
                bytes: 3 * one,
                budget: 3 * one
            }
        );
        // Thousands of distinct instructions later the cache still holds its budget, no more.
        for i in 0..5_000 {
            c.insert(&format!("i{i:04}"), emb(1 + i % 20));
            assert!(c.stats().bytes <= c.stats().budget);
        }
        assert_eq!(c.slots.len(), c.order.len());
        // A big embedding evicts as many as it needs; one over the budget is not kept.
        c.insert("big", emb(40));
        assert!(c.get("big").is_some() && c.stats().bytes <= c.stats().budget);
        c.insert("huge", emb(1000));
        assert!(c.get("huge").is_none());
        // Re-inserting a key replaces it, counted once.
        let before = c.stats();
        c.insert("big", emb(40));
        assert_eq!(c.stats(), before);
    }
}
