//! An image model end to end in the server: trained here on rendered frames of the left/right
//! task (the real pretrained EfficientNet-Lite0 + PCA), served on 127.0.0.1:0, fed RGB8 and PNG
//! images — and every malformed image refused with `INVALID_ARGUMENT` while the episode goes on.

mod common;

use common::server::{Server, start_episode};
use skilldiffuser::policy::spec::{ActionSpec, Dtype, ObservationKind, ObservationSpec};
use skilldiffuser::serve::pb::{self, observation::Kind};
use skilldiffuser::train::dataset::{self, EpisodeData, EpisodeMeta, Observations};
use std::path::Path;
use tonic::Code;

const SIDE: usize = 32;

/// A gray frame with a white 6×6 square centred at x ∈ [−1, 1] (left to right).
fn render(x: f32) -> Vec<u8> {
    let cx = ((x + 1.0) / 2.0 * (SIDE - 7) as f32).round() as usize + 3;
    let mut img = vec![90u8; SIDE * SIDE * 3];
    for r in SIDE / 2 - 3..SIDE / 2 + 3 {
        for c in cx - 3..cx + 3 {
            img[(r * SIDE + c) * 3..][..3].copy_from_slice(&[250, 250, 250]);
        }
    }
    img
}

/// The left/right task seen as images: the square moves 0.1 per step in the instructed way.
fn write_image_left_right(dir: &Path) {
    let mut rng = skilldiffuser::policy::rng::Rng::new(5);
    let eps = (0..16)
        .map(|e| {
            let dir_x = if e % 2 == 0 { -1.0f32 } else { 1.0 };
            let mut x = (rng.uniform() - 0.5) as f32;
            let (mut obs, mut act) = (Vec::new(), Vec::new());
            for _ in 0..6 {
                obs.extend(render(x));
                act.extend([dir_x, 0.0]);
                x += 0.1 * dir_x;
            }
            EpisodeData {
                meta: EpisodeMeta {
                    shard: 0,
                    key: String::new(),
                    instruction: if dir_x < 0.0 {
                        common::LEFT
                    } else {
                        common::RIGHT
                    }
                    .into(),
                    task: "left-right".into(),
                    length: 6,
                    success: true,
                },
                observations: Observations::Image(obs),
                actions: act,
            }
        })
        .collect();
    let obs = ObservationSpec {
        kind: ObservationKind::Image,
        shape: vec![SIDE, SIDE, 3],
        dtype: Dtype::Uint8,
    };
    let act = ActionSpec {
        shape: vec![2],
        dtype: Dtype::Float32,
        low: vec![-1.0; 2],
        high: vec![1.0; 2],
    };
    dataset::write(dir, "synthetic-images", obs, act, eps).unwrap();
}

const IMAGE_CONFIG: &str = r#"{
  "model": {
    "horizon": 4, "replan_every": 3,
    "observation": {"kind": "image", "height": 32, "width": 32, "latent_dim": 8},
    "skill_predictor": {"dim": 32, "heads": 4, "mlp_dim": 64, "context": 4, "skill_dim": 32, "dropout": 0.0},
    "vq": {"num_codes": 8, "code_dim": 8},
    "unet": {"dim": 32, "dim_mults": [1, 2], "groups": 8},
    "diffusion": {"schedule": {"timesteps": 20}, "sampler": {"kind": "ddim", "steps": 4}},
    "inverse_dynamics": {"hidden_dim": 64}
  },
  "training": {"steps": 60, "batch_size": 16, "lr": 1e-3, "warmup_steps": 10, "ema_start": 30,
               "checkpoint_every": 0, "log_every": 100, "seed": 3}
}"#;

fn image(data: Vec<u8>, side: u32, encoding: pb::image::Encoding) -> Option<pb::Observation> {
    Some(pb::Observation {
        kind: Some(Kind::Image(pb::Image {
            data,
            width: side,
            height: side,
            encoding: encoding as i32,
        })),
    })
}

fn png_of(rgb: &[u8], side: u32) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, side, side);
    enc.set_color(png::ColorType::Rgb);
    enc.write_header().unwrap().write_image_data(rgb).unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn image_model_serves_rgb8_and_png_and_refuses_bad_images() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("images");
    write_image_left_right(&data);
    let ck = common::train_on(tmp.path(), "image-model", IMAGE_CONFIG, data);
    let server = Server::start_with(ck, |_| {}).await;
    let mut c = server.client().await;
    let info = c
        .get_policy_info(pb::GetPolicyInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    let spec = info.observation.unwrap();
    assert_eq!(
        (spec.kind.as_str(), spec.shape, spec.dtype.as_str()),
        ("image", vec![32, 32, 3], "uint8")
    );
    assert_eq!(spec.encoder, "efficientnet_lite0[11 blocks]+pca");
    assert_eq!(info.planner, "skill_diffuser");
    let id = start_episode(&mut c, "img", common::LEFT, 1).await;
    let frame = render(0.0);
    let plan = |obs| pb::PlanRequest {
        episode_id: id.clone(),
        observation: obs,
        ..Default::default()
    };
    let r = c
        .plan(plan(image(frame.clone(), 32, pb::image::Encoding::Rgb8)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.action.len(), 2);
    assert_eq!(r.planned_latents.unwrap().shape, vec![4, 8]);
    let r = c
        .plan(plan(image(
            png_of(&frame, 32),
            32,
            pb::image::Encoding::Png,
        )))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.step, 1, "a PNG frame is a step like any other");
    let mut corrupt = png_of(&frame, 32);
    corrupt.truncate(corrupt.len() / 2);
    let cases = [
        (
            "wrong size",
            image(
                render(0.0)[..16 * 16 * 3].to_vec(),
                16,
                pb::image::Encoding::Rgb8,
            ),
            "is 16x16, the model needs 32x32",
        ),
        (
            "wrong byte count",
            image(frame[..100].to_vec(), 32, pb::image::Encoding::Rgb8),
            "has 100 bytes, 32x32 RGB8 needs 3072",
        ),
        (
            "corrupt PNG",
            image(corrupt, 32, pb::image::Encoding::Png),
            "not a valid PNG",
        ),
        (
            "not a PNG",
            image(frame.clone(), 32, pb::image::Encoding::Png),
            "not a valid PNG",
        ),
        (
            "PNG of another size",
            image(
                png_of(&render(0.0)[..16 * 16 * 3], 16),
                32,
                pb::image::Encoding::Png,
            ),
            "PNG is 16x16",
        ),
        (
            "state to an image model",
            common::server::state(0.0, 0.0),
            "takes image observations",
        ),
    ];
    for (what, obs, needle) in cases {
        let err = c.plan(plan(obs)).await.unwrap_err();
        assert_eq!(
            err.code(),
            Code::InvalidArgument,
            "{what}: {}",
            err.message()
        );
        assert!(err.message().contains(needle), "{what}: {}", err.message());
    }
    // Nothing was lost: the episode continues from step 2.
    let r = c
        .plan(plan(image(frame, 32, pb::image::Encoding::Rgb8)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.step, 2);
    server.stop().await;
}
