//! The candle language encoder against an independent numpy forward pass over the same weights
//! (`scripts/minilm_reference.py` wrote the fixture).

mod common;

use serde::Deserialize;

#[derive(Deserialize)]
struct Sentence {
    text: String,
    token_ids: Vec<u32>,
    last_hidden_state: Vec<Vec<f32>>,
    embedding: Vec<f32>,
}

#[derive(Deserialize)]
struct Fixture {
    model_safetensors_sha256: String,
    sentences: Vec<Sentence>,
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let n = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (n(a) * n(b))
}

#[test]
fn matches_the_numpy_reference() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/minilm_reference.json"
    ))
    .unwrap();
    let fx: Fixture = serde_json::from_str(&text).unwrap();
    let enc = common::encoder();
    assert_eq!(
        enc.sha256(),
        fx.model_safetensors_sha256,
        "the installed weights are the fixture's"
    );
    for s in &fx.sentences {
        let e = enc.encode(&s.text).unwrap();
        let tokens = e.tokens.to_vec2::<f32>().unwrap();
        assert_eq!(
            tokens.len(),
            s.token_ids.len(),
            "{}: token count (padding must be off)",
            s.text
        );
        let c = cosine(&e.pooled, &s.embedding);
        assert!(c > 0.999, "{}: sentence cosine {c}", s.text);
        for (i, (a, b)) in tokens.iter().zip(&s.last_hidden_state).enumerate() {
            let c = cosine(a, b);
            assert!(c > 0.999, "{} token {i}: cosine {c}", s.text);
        }
        // Cached: the same Arc comes back.
        assert!(std::sync::Arc::ptr_eq(&e, &enc.encode(&s.text).unwrap()));
    }
}
