//! Episodes → raw latents, once, before training: the observation encoder is frozen, so the
//! planner trains on fixed latents exactly as it does on states.
//!
//! For `efficientnet_lite0` this is also where the encoder's weights enter the parameter store:
//! the pretrained backbone from its file (`obs_encoder.backbone.*`, so the checkpoint carries
//! them) and the PCA projection fitted on these very features (`obs_encoder.projection.*`); for
//! `lorel_cnn` the CNN is first trained on the demonstrations (`encoder_pretrain.rs`).

use super::config::TrainConfig;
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
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// Frames encoded per forward pass.
const CHUNK: usize = 64;
/// At most this many frames (evenly spaced) enter the PCA.
const PCA_ROWS: usize = 40_000;

/// Raw latents `T × D` of each episode in `chosen` (images encoded on `tcfg.threads` threads),
/// filling `obs_encoder.*` in `store` first.
pub fn encode_episodes(
    ds: &Dataset,
    chosen: &[usize],
    cfg: &ModelConfig,
    store: &ParamStore,
    pretrained: &Path,
    tcfg: &TrainConfig,
    quiet: bool,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let threads = tcfg.threads;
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
                pretrain_cnn(ds, chosen, img, pretrain_steps, store, tcfg.seed, quiet)?;
            }
            let enc = ObservationEncoder::new(&cfg.observation, vb)?;
            encode_all(ds, chosen, cfg, threads, quiet, |x| {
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
            let features =
                encode_all(ds, chosen, cfg, threads, quiet, |x| Ok(net.forward_u8(&x)?))?;
            let (h, w, c) = efficientnet::feature_shape(img.height, img.width, blocks);
            project_with_pca(features, h * w * c, img.latent_dim, store, quiet)
        }
    }
}

/// Fits a PCA to `latent_dim` on (at most `PCA_ROWS` evenly spaced) frames of `f` features,
/// stores it as `obs_encoder.projection.*`, and returns every episode's projected latents.
fn project_with_pca(
    features: Vec<Vec<f32>>,
    f: usize,
    latent_dim: usize,
    store: &ParamStore,
    quiet: bool,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let vb = store.var_builder().pp(names::OBS_ENCODER);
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
    let (mean, weight, kept) = fit_pca(&rows, f, latent_dim, 0)?;
    store.insert(&names::under(names::OBS_ENCODER, "projection.mean"), &mean)?;
    store.insert(
        &names::under(names::OBS_ENCODER, "projection.weight"),
        &weight,
    )?;
    if !quiet {
        eprintln!(
            "PCA {f} → {} on {} frames in {:.1} s: {:.1}% of the variance kept",
            latent_dim,
            rows.len() / f,
            t0.elapsed().as_secs_f64(),
            100.0 * kept
        );
    }
    let proj = Projection::new(f, latent_dim, vb.pp("projection"))?;
    features
        .into_iter()
        .map(|v| {
            let n = v.len() / f;
            let x = Tensor::from_vec(v, (n, f), &Device::Cpu)?;
            Ok(proj.forward(&x)?.flatten_all()?.to_vec1::<f32>()?)
        })
        .collect()
}

/// Runs `encode` over every chosen episode's frames in chunks, the episodes split into
/// `threads` contiguous runs encoded side by side (each frame's latent does not depend on the
/// split), with progress on stderr.
fn encode_all(
    ds: &Dataset,
    chosen: &[usize],
    cfg: &ModelConfig,
    threads: usize,
    quiet: bool,
    encode: impl Fn(Tensor) -> anyhow::Result<Tensor> + Sync,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let frames: usize = chosen.iter().map(|&i| ds.manifest.episodes[i].length).sum();
    let progress = Progress {
        t0: Instant::now(),
        done: AtomicUsize::new(0),
        frames,
        quiet,
    };
    let per_thread = chosen.len().div_ceil(threads.max(1)).max(1);
    let parts: Vec<anyhow::Result<Vec<Vec<f32>>>> = std::thread::scope(|s| {
        let handles: Vec<_> = chosen
            .chunks(per_thread)
            .enumerate()
            .map(|(t, part)| {
                let (encode, progress) = (&encode, &progress);
                s.spawn(move || encode_part(ds, part, cfg, t == 0, progress, encode))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| bail!("an encoding thread panicked"))
            })
            .collect()
    });
    let mut out = Vec::with_capacity(chosen.len());
    for part in parts {
        out.extend(part?);
    }
    progress.report();
    Ok(out)
}

/// Frames encoded so far, shared by the encoding threads.
struct Progress {
    t0: Instant,
    done: AtomicUsize,
    frames: usize,
    quiet: bool,
}

impl Progress {
    fn report(&self) {
        if self.quiet {
            return;
        }
        let (done, s) = (
            self.done.load(Ordering::Relaxed),
            self.t0.elapsed().as_secs_f64(),
        );
        eprintln!(
            "encoded {done}/{} frames ({:.0} frames/s, {:.0} s left)",
            self.frames,
            done as f64 / s,
            (self.frames - done) as f64 / (done as f64 / s)
        );
    }
}

/// One thread's run of episodes; the thread that `reports` prints progress every 100 episodes.
fn encode_part(
    ds: &Dataset,
    part: &[usize],
    cfg: &ModelConfig,
    reports: bool,
    progress: &Progress,
    encode: &impl Fn(Tensor) -> anyhow::Result<Tensor>,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let shape = cfg.observation.shape();
    let frame: usize = shape.iter().product();
    let mut out = Vec::with_capacity(part.len());
    for (k, &i) in part.iter().enumerate() {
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
            progress.done.fetch_add(n, Ordering::Relaxed);
        }
        out.push(latents);
        if reports && k % 100 == 99 {
            progress.report();
        }
    }
    Ok(out)
}
