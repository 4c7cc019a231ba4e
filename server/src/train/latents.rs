//! Episodes → raw latents, once, before training: the observation encoder is frozen, so the
//! planner trains on fixed latents exactly as it does on states.
//!
//! For `efficientnet_lite0` this is also where the encoder's weights enter the parameter store:
//! the pretrained backbone from its file (`obs_encoder.backbone.*`, so the checkpoint carries
//! them) and the PCA projection fitted on these very features (`obs_encoder.projection.*`); for
//! `lorel_cnn` the CNN is first trained on the demonstrations (`encoder_pretrain.rs`).

use super::dataset::{Dataset, Observations};
use super::encoder_pretrain::pretrain_cnn;
use crate::policy::ModelConfig;
use crate::policy::encoders::{
    EfficientNetLite0, ImageEncoderConfig, ObservationBatch, ObservationConfig, ObservationEncoder,
    Projection, efficientnet, fit_pca,
};
use crate::policy::model::names;
use crate::policy::params::ParamStore;
use anyhow::bail;
use candle_core::{DType, Device, Tensor};
use std::path::Path;
use std::time::Instant;

/// Frames encoded per forward pass.
const CHUNK: usize = 64;
/// At most this many frames (evenly spaced) enter the PCA.
const PCA_ROWS: usize = 40_000;

/// Raw latents `T × D` of each episode in `chosen`, filling `obs_encoder.*` in `store` first.
pub fn encode_episodes(
    ds: &Dataset,
    chosen: &[usize],
    cfg: &ModelConfig,
    store: &ParamStore,
    pretrained: &Path,
    seed: u64,
    quiet: bool,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let img = match &cfg.observation {
        ObservationConfig::State { .. } => {
            return chosen
                .iter()
                .map(|&i| match ds.observations(i)? {
                    Observations::State(v) => Ok(v),
                    Observations::Image(_) => bail!("episode {i} holds images, the config states"),
                })
                .collect();
        }
        ObservationConfig::Image(c) => c,
    };
    let vb = store.var_builder().pp(names::OBS_ENCODER);
    match img.encoder {
        ImageEncoderConfig::LorelCnn { pretrain_steps } => {
            if pretrain_steps > 0 {
                pretrain_cnn(ds, chosen, img, pretrain_steps, store, seed, quiet)?;
            }
            let enc = ObservationEncoder::new(&cfg.observation, vb)?;
            encode_all(ds, chosen, cfg, quiet, |x| {
                Ok(enc.encode(&ObservationBatch::Image(x))?)
            })
        }
        ImageEncoderConfig::EfficientnetLite0 { blocks } => {
            efficientnet::insert_pretrained(
                store,
                &names::under(names::OBS_ENCODER, "backbone"),
                pretrained,
                blocks,
            )?;
            let net = EfficientNetLite0::new(blocks, vb.pp("backbone"))?;
            let features = encode_all(ds, chosen, cfg, quiet, |x| Ok(net.forward_u8(&x)?))?;
            let (h, w, c) = efficientnet::feature_shape(img.height, img.width, blocks);
            let f = h * w * c;
            let t0 = Instant::now();
            let total: usize = features.iter().map(|v| v.len() / f).sum();
            let every = total.div_ceil(PCA_ROWS).max(1);
            let rows: Vec<f32> = features
                .iter()
                .flat_map(|v| v.chunks(f))
                .step_by(every)
                .flatten()
                .copied()
                .collect();
            let (mean, weight, kept) = fit_pca(&rows, f, img.latent_dim, 0)?;
            store.insert(&names::under(names::OBS_ENCODER, "projection.mean"), &mean)?;
            store.insert(
                &names::under(names::OBS_ENCODER, "projection.weight"),
                &weight,
            )?;
            if !quiet {
                eprintln!(
                    "PCA {f} → {} on {} frames in {:.1} s: {:.1}% of the variance kept",
                    img.latent_dim,
                    rows.len() / f,
                    t0.elapsed().as_secs_f64(),
                    100.0 * kept
                );
            }
            let proj = Projection::new(f, img.latent_dim, vb.pp("projection"))?;
            features
                .into_iter()
                .map(|v| {
                    let n = v.len() / f;
                    let x = Tensor::from_vec(v, (n, f), &Device::Cpu)?;
                    Ok(proj.forward(&x)?.flatten_all()?.to_vec1::<f32>()?)
                })
                .collect()
        }
    }
}

/// Runs `encode` over every chosen episode's frames in chunks, with progress on stderr.
fn encode_all(
    ds: &Dataset,
    chosen: &[usize],
    cfg: &ModelConfig,
    quiet: bool,
    encode: impl Fn(Tensor) -> anyhow::Result<Tensor>,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let shape = cfg.observation.shape();
    let frame: usize = shape.iter().product();
    let frames: usize = chosen.iter().map(|&i| ds.manifest.episodes[i].length).sum();
    let (t0, mut done) = (Instant::now(), 0usize);
    let mut out = Vec::with_capacity(chosen.len());
    for (k, &i) in chosen.iter().enumerate() {
        let Observations::Image(bytes) = ds.observations(i)? else {
            bail!("episode {i} holds states, the config images");
        };
        let mut latents = Vec::new();
        for chunk in bytes.chunks(frame * CHUNK) {
            let n = chunk.len() / frame;
            let x = Tensor::from_vec(chunk.to_vec(), (n, shape[0], shape[1], 3), &Device::Cpu)?;
            latents.extend(
                encode(x)?
                    .to_dtype(DType::F32)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
            done += n;
        }
        out.push(latents);
        if !quiet && (k % 100 == 99 || k + 1 == chosen.len()) {
            let s = t0.elapsed().as_secs_f64();
            eprintln!(
                "encoded {done}/{frames} frames ({:.0} frames/s, {:.0} s left)",
                done as f64 / s,
                (frames - done) as f64 / (done as f64 / s)
            );
        }
    }
    Ok(out)
}
