//! The candle EfficientNet-Lite0 against an independent numpy forward pass over the same
//! converted weights, on a committed Meta-World frame (`scripts/efficientnet_reference.py
//! --fixture` wrote the fixture; `scripts/setup-encoder.sh` installs the weights).

use candle_core::{DType, Device, Tensor};
use serde::Deserialize;
use sha2::{Digest, Sha256};
use skilldiffuser::policy::encoders::{EfficientNetLite0, efficientnet};
use skilldiffuser::policy::params::ParamStore;
use std::path::Path;

#[derive(Deserialize)]
struct Fixture {
    weights_sha256: String,
    block_10: Vec<f32>,
    block_15: Vec<f32>,
}

fn fixture_dir() -> &'static Path {
    Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/efficientnet"
    ))
}

/// The fixture frame as `(1, 64, 64, 3)` u8.
fn frame() -> Tensor {
    let file = std::fs::File::open(fixture_dir().join("frame.png")).unwrap();
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(
        (info.width, info.height, info.color_type),
        (64, 64, png::ColorType::Rgb)
    );
    Tensor::from_vec(
        buf[..info.buffer_size()].to_vec(),
        (1, 64, 64, 3),
        &Device::Cpu,
    )
    .unwrap()
}

#[test]
fn converted_weights_give_the_reference_features() {
    let fx: Fixture = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join("features.json")).unwrap(),
    )
    .unwrap();
    let path = efficientnet::default_path();
    let bytes = std::fs::read(&path)
        .unwrap_or_else(|e| panic!("{} ({e}): run scripts/setup-encoder.sh", path.display()));
    let sha: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(
        sha, fx.weights_sha256,
        "installed weights differ from the fixture's"
    );
    let img = frame();
    for (blocks, want) in [(11, &fx.block_10), (16, &fx.block_15)] {
        let store = ParamStore::new(0);
        efficientnet::insert_pretrained(&store, "net", &path, blocks).unwrap();
        let net = EfficientNetLite0::new(blocks, store.var_builder().pp("net")).unwrap();
        let got = net.forward_u8(&img).unwrap().to_dtype(DType::F32).unwrap();
        let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(got.len(), want.len(), "{blocks} blocks");
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let err = got
            .iter()
            .zip(want.iter())
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err <= 1e-4 * scale,
            "{blocks} blocks: max |Δ| {err} vs scale {scale}"
        );
    }
}

#[test]
fn missing_or_wrong_weights_are_clear_errors() {
    let store = ParamStore::new(0);
    let e =
        efficientnet::insert_pretrained(&store, "net", Path::new("/nonexistent.safetensors"), 11)
            .unwrap_err();
    assert!(format!("{e:#}").contains("setup-encoder.sh"), "{e:#}");
    // The fixture's JSON is not a safetensors file.
    let e =
        efficientnet::insert_pretrained(&store, "net", &fixture_dir().join("features.json"), 11)
            .unwrap_err();
    assert!(format!("{e:#}").contains("not a safetensors file"), "{e:#}");
}
