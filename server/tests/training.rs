//! `skilldiffuser train` behaviour: reproducible, resumable, and strict about its inputs.

mod common;

use common::job;
use skilldiffuser::train::train;
use std::path::Path;

fn config(dir: &Path, steps: u64, extra_model: &str) -> std::path::PathBuf {
    let mut v: serde_json::Value = serde_json::from_str(common::TINY_CONFIG).unwrap();
    v["training"]["steps"] = steps.into();
    v["training"]["ema_start"] = 30.into();
    v["training"]["log_every"] = 20.into();
    if !extra_model.is_empty() {
        let extra: serde_json::Value = serde_json::from_str(extra_model).unwrap();
        for (k, x) in extra.as_object().unwrap() {
            v["model"][k] = x.clone();
        }
    }
    let p = dir.join(format!("config-{steps}-{}.json", extra_model.len()));
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

#[test]
fn resuming_gives_exactly_the_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::write_left_right(&data, 4, 8);
    let cfg = config(tmp.path(), 60, "");
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let enc = common::encoder();
    train(&job(&data, Some(cfg.clone()), &a, false, None), &enc).unwrap();
    train(&job(&data, Some(cfg), &b, false, Some(40)), &enc).unwrap();
    train(&job(&data, None, &b, true, Some(60)), &enc).unwrap();
    let wa = std::fs::read(a.join("model.safetensors")).unwrap();
    let wb = std::fs::read(b.join("model.safetensors")).unwrap();
    assert!(
        wa == wb,
        "40 steps + resume to 60 must equal 60 steps, bit for bit"
    );
}

#[test]
fn a_config_that_contradicts_the_dataset_is_refused_naming_the_field() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::write_left_right(&data, 2, 5);
    let enc = common::encoder();
    let refusal = |cfg: Option<std::path::PathBuf>| {
        let j = job(&data, cfg, &tmp.path().join("m"), false, None);
        format!("{:#}", train(&j, &enc).expect_err("training must refuse"))
    };
    for (model, needle) in [
        (
            r#"{"observation": {"kind": "state", "dim": 39}}"#,
            "observation.shape is [2]",
        ),
        (
            r#"{"action_dim": 3, "action_low": [-1,-1,-1], "action_high": [1,1,1]}"#,
            "action_dim",
        ),
        (r#"{"horizon": 5}"#, "horizon 5"),
    ] {
        let err = refusal(Some(config(tmp.path(), 5, model)));
        assert!(err.contains(needle), "{model}: {err}");
    }
    // A manifest that lies about an episode's length.
    let m = data.join("manifest.json");
    let text = std::fs::read_to_string(&m)
        .unwrap()
        .replacen("\"length\": 5", "\"length\": 6", 1);
    std::fs::write(&m, text).unwrap();
    let err = refusal(None);
    assert!(
        err.contains("episodes[0]") && err.contains("observations have shape"),
        "{err}"
    );
}
