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

/// Grounding with the real encoder: unseen LOReL phrasings snap to their own task's training
/// phrasing (the direction word decides, not the verb), compositions part by part (a comma and
/// "then" separate parts too), and training instructions stay themselves.
#[test]
fn grounding_snaps_unseen_phrasings_to_their_task() {
    use skilldiffuser::policy::grounding::Grounding;
    let enc = common::encoder();
    let training: Vec<String> = [
        "turn faucet left",
        "turn faucet right",
        "open drawer",
        "close drawer",
        "close drawer and turn faucet left",
        "open drawer and turn faucet right",
        "open drawer and turn faucet left",
        "close drawer and turn faucet right",
    ]
    .map(String::from)
    .to_vec();
    let g = Grounding::new(&training, enc.pooled_many(&training).unwrap());
    let ground = |text: &str| g.ground(text, |t| Ok(enc.embed(t)?.pooled)).unwrap();
    assert_eq!(ground("rotate faucet right"), "turn faucet right");
    assert_eq!(ground("rotate the faucet left"), "turn faucet left");
    assert_eq!(ground("shut the drawer"), "close drawer");
    assert_eq!(
        ground("shut drawer and rotate faucet left"),
        "close drawer and turn faucet left"
    );
    assert_eq!(
        ground("slide the drawer closed, then rotate the faucet right"),
        "close drawer and turn faucet right"
    );
    assert_eq!(ground("open drawer"), "open drawer");
}

/// The batched, padded pooling equals one sentence at a time.
#[test]
fn pooled_many_matches_one_at_a_time() {
    let enc = common::encoder();
    let texts: Vec<String> = [
        "open drawer",
        "move the white mug down and turn the faucet left",
        "a",
    ]
    .map(String::from)
    .to_vec();
    for (text, many) in texts.iter().zip(enc.pooled_many(&texts).unwrap()) {
        let one = enc.embed(text).unwrap().pooled;
        assert!(
            cosine(&one, &many) > 0.99999,
            "{text}: {}",
            cosine(&one, &many)
        );
    }
}
