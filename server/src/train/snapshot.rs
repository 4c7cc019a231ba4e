//! Snapshots of a training run: the checkpoint (config.json + model.safetensors) plus what
//! `--resume` needs under `training/` (optimiser moments, step, generator state).

use super::adamw::AdamW;
use super::config::TrainConfig;
use crate::policy::ModelConfig;
use crate::policy::checkpoint::{self, CheckpointConfig, EncoderIdentity, Provenance};
use crate::policy::language::{ENCODER_NAME, LanguageEncoder};
use crate::policy::params::ParamStore;
use crate::policy::rng::Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Serialize, Deserialize)]
struct TrainerState {
    pub(crate) step: u64,
    pub(crate) rng: [u64; 4],
    pub(crate) main_t: u64,
    pub(crate) inverse_t: u64,
}

pub(crate) fn training_dir(out: &Path) -> PathBuf {
    out.join("training")
}

pub(crate) struct CheckpointMeta<'a> {
    pub(crate) model: &'a ModelConfig,
    pub(crate) training: &'a TrainConfig,
    pub(crate) spec: &'a crate::policy::spec::DataSpec,
    pub(crate) fingerprint: &'a str,
    pub(crate) encoder: &'a LanguageEncoder,
    pub(crate) instructions: &'a [String],
}

pub(crate) fn save_all(
    out: &Path,
    m: &CheckpointMeta,
    store: &ParamStore,
    main: &AdamW,
    inv: &AdamW,
    step: u64,
    rng: &Rng,
) -> anyhow::Result<()> {
    let cfg = CheckpointConfig {
        format_version: checkpoint::FORMAT_VERSION,
        model: m.model.clone(),
        provenance: Provenance {
            training: serde_json::to_value(m.training)?,
            data: m.spec.clone(),
            dataset_fingerprint: m.fingerprint.to_owned(),
            code_revision: option_env!("SKILLDIFFUSER_GIT_REV")
                .unwrap_or("unknown")
                .to_owned(),
            language_encoder: EncoderIdentity {
                name: ENCODER_NAME.into(),
                sha256: m.encoder.sha256().to_owned(),
            },
            steps: step,
            instructions: m.instructions.to_vec(),
        },
    };
    checkpoint::save(out, &cfg, store)?;
    let tdir = training_dir(out);
    main.save(&tdir.join("optimizer-main.safetensors"))?;
    inv.save(&tdir.join("optimizer-inverse.safetensors"))?;
    let st = TrainerState {
        step,
        rng: rng.state(),
        main_t: main.t,
        inverse_t: inv.t,
    };
    std::fs::write(tdir.join("state.json"), serde_json::to_string(&st)?)?;
    Ok(())
}

/// Copies the checkpoint just written to `training/checkpoints/step-N/`.
pub(crate) fn keep_checkpoint(out: &Path, step: u64) -> anyhow::Result<()> {
    let dir = training_dir(out)
        .join("checkpoints")
        .join(format!("step-{step}"));
    std::fs::create_dir_all(&dir)?;
    for path in [checkpoint::config_path(out), checkpoint::weights_path(out)] {
        let name = path.file_name().expect("checkpoint files have names");
        std::fs::copy(&path, dir.join(name))?;
    }
    Ok(())
}

/// Restores a run saved by [`save_all`] in `out`: the weights into `store`, both optimisers'
/// moments and counters; returns the step reached and the generator.
pub(crate) fn load_resume(
    out: &Path,
    store: &ParamStore,
    main: &mut AdamW,
    inv: &mut AdamW,
) -> anyhow::Result<(u64, Rng)> {
    let tdir = training_dir(out);
    store.load(&checkpoint::weights_path(out), &[])?;
    main.load(&tdir.join("optimizer-main.safetensors"))?;
    inv.load(&tdir.join("optimizer-inverse.safetensors"))?;
    let st: TrainerState =
        serde_json::from_str(&std::fs::read_to_string(tdir.join("state.json"))?)?;
    (main.t, inv.t) = (st.main_t, st.inverse_t);
    Ok((st.step, Rng::from_state(st.rng)))
}
