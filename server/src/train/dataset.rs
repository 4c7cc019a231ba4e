//! The dataset format shared with the Python collector (`docs/dataset.md`).
//!
//! A directory with `manifest.json` and safetensors shards. Each episode `key` has
//! `<key>.observations` `(T, *obs_shape)` (float32 states or uint8 HWC images) and
//! `<key>.actions` `(T, A)` float32, where action t was taken at observation t. Shards are
//! memory-mapped, so an episode is read only when it is asked for.

use crate::policy::spec::{ActionSpec, DataSpec, Dtype, ObservationKind, ObservationSpec};
use anyhow::{Context, ensure};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The manifest's `format` value.
pub const FORMAT: &str = "skilldiffuser-dataset";
/// The manifest version this build reads and writes.
pub const VERSION: u32 = 1;

/// One episode's entry in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Index into `shards`.
    pub shard: usize,
    /// Tensor name prefix inside the shard.
    pub key: String,
    /// The language instruction.
    pub instruction: String,
    /// Task name (e.g. `reach-v3`).
    pub task: String,
    /// Number of steps T.
    pub length: usize,
    /// Whether the episode achieved its task.
    pub success: bool,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// Benchmark suite.
    pub suite: String,
    /// Observation spec.
    pub observation: ObservationSpec,
    /// Action spec.
    pub action: ActionSpec,
    /// Shard file names, relative to the directory.
    pub shards: Vec<String>,
    /// The episodes.
    pub episodes: Vec<EpisodeMeta>,
}

impl Manifest {
    /// The data spec models are checked against.
    pub fn spec(&self) -> DataSpec {
        DataSpec {
            suite: self.suite.clone(),
            observation: self.observation.clone(),
            action: self.action.clone(),
        }
    }
}

/// One episode's observations.
#[derive(Debug, Clone)]
pub enum Observations {
    /// `T × dim` floats.
    State(Vec<f32>),
    /// `T × H × W × 3` bytes.
    Image(Vec<u8>),
}

/// An opened dataset.
pub struct Dataset {
    /// Its directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
    shards: Vec<Shard>,
    fingerprint: String,
}

/// One mapped shard with its safetensors header parsed once: a shard holds ~1000 episodes, and
/// parsing its header for every tensor read made opening a 20k-episode dataset take minutes.
struct Shard {
    bytes: memmap2::Mmap,
    /// Where the tensor data starts (after the 8-byte length and the JSON header).
    data_start: usize,
    header: safetensors::tensor::Metadata,
}

impl Shard {
    fn open(path: &Path) -> anyhow::Result<Self> {
        let f = std::fs::File::open(path)
            .with_context(|| format!("opening shard {}", path.display()))?;
        // SAFETY: shards are written once by the collector and only read here.
        let bytes = unsafe { memmap2::Mmap::map(&f) }
            .with_context(|| format!("mapping {}", path.display()))?;
        let corrupt = |err: String| {
            anyhow::anyhow!("shard {} is truncated or corrupt: {err}", path.display())
        };
        let (n, header) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|err| corrupt(err.to_string()))?;
        let data_start = 8 + n;
        if bytes.len() != data_start + header.data_len() {
            return Err(corrupt(format!(
                "{} bytes, the header describes {}",
                bytes.len(),
                data_start + header.data_len()
            )));
        }
        Ok(Self {
            bytes,
            data_start,
            header,
        })
    }

    fn tensor(&self, name: &str) -> Option<safetensors::tensor::TensorView<'_>> {
        let info = self.header.info(name)?;
        let (start, end) = info.data_offsets;
        let data = &self.bytes[self.data_start + start..self.data_start + end];
        safetensors::tensor::TensorView::new(info.dtype, info.shape.clone(), data).ok()
    }
}

impl Dataset {
    /// Opens `dir` and checks the manifest against every shard's tensor names and shapes.
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        let mpath = dir.join("manifest.json");
        let bytes =
            std::fs::read(&mpath).with_context(|| format!("reading {}", mpath.display()))?;
        let manifest: Manifest = serde_json::from_slice(&bytes)
            .with_context(|| format!("{} is not a valid manifest", mpath.display()))?;
        ensure!(
            manifest.format == FORMAT,
            "manifest.json: format is {:?}, expected {FORMAT:?}",
            manifest.format
        );
        ensure!(
            manifest.version == VERSION,
            "manifest.json: version {} (this build reads {VERSION})",
            manifest.version
        );
        let obs = &manifest.observation;
        let rank = match obs.kind {
            ObservationKind::State => 1,
            ObservationKind::Image => 3,
        };
        ensure!(
            obs.dtype == obs.kind.dtype() && obs.shape.len() == rank,
            "manifest.json: observation {{kind {}, dtype {}, shape {:?}}} is not supported (state/float32/[D] or image/uint8/[H,W,3])",
            obs.kind.name(),
            obs.dtype.name(),
            obs.shape
        );
        ensure!(
            obs.kind != ObservationKind::Image || obs.shape[2] == 3,
            "manifest.json: observation.shape must end in 3 (RGB)"
        );
        let a = &manifest.action;
        ensure!(
            a.shape.len() == 1 && a.dtype == Dtype::Float32,
            "manifest.json: action must be float32 [A]"
        );
        ensure!(
            a.low.len() == a.shape[0] && a.high.len() == a.shape[0],
            "manifest.json: action.low/high need {} values",
            a.shape[0]
        );
        let shards = manifest
            .shards
            .iter()
            .map(|s| Shard::open(&dir.join(s)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let ds = Self {
            dir: dir.to_path_buf(),
            fingerprint: crate::policy::language::hex(&Sha256::digest(&bytes)),
            manifest,
            shards,
        };
        for i in 0..ds.manifest.episodes.len() {
            ds.check_episode(i)?;
        }
        Ok(ds)
    }

    /// sha256 of `manifest.json`.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    fn tensor(&self, i: usize, what: &str) -> anyhow::Result<safetensors::tensor::TensorView<'_>> {
        let e = &self.manifest.episodes[i];
        let shard = self.shards.get(e.shard).with_context(|| {
            format!(
                "manifest.json: episodes[{i}].shard {} does not exist",
                e.shard
            )
        })?;
        let name = format!("{}.{what}", e.key);
        shard.tensor(&name).ok_or_else(|| {
            anyhow::anyhow!(
                "shard {} has no tensor {name} (episodes[{i}])",
                self.manifest.shards[e.shard]
            )
        })
    }

    fn check_episode(&self, i: usize) -> anyhow::Result<()> {
        let e = &self.manifest.episodes[i];
        ensure!(e.length >= 1, "manifest.json: episodes[{i}].length is 0");
        let mut want = vec![e.length];
        want.extend(&self.manifest.observation.shape);
        let o = self.tensor(i, "observations")?;
        ensure!(
            o.shape() == want.as_slice(),
            "episodes[{i}] ({}): observations have shape {:?}, the manifest says {:?}",
            e.key,
            o.shape(),
            want
        );
        let dt = match self.manifest.observation.dtype {
            Dtype::Float32 => safetensors::Dtype::F32,
            Dtype::Uint8 => safetensors::Dtype::U8,
        };
        ensure!(
            o.dtype() == dt,
            "episodes[{i}] ({}): observations are {:?}, the manifest says {}",
            e.key,
            o.dtype(),
            self.manifest.observation.dtype.name()
        );
        let a = self.tensor(i, "actions")?;
        let want = [e.length, self.manifest.action.shape[0]];
        ensure!(
            a.shape() == want && a.dtype() == safetensors::Dtype::F32,
            "episodes[{i}] ({}): actions have shape {:?} {:?}, the manifest says {:?} float32",
            e.key,
            a.shape(),
            a.dtype(),
            want
        );
        Ok(())
    }

    /// Episode `i`'s observations.
    pub fn observations(&self, i: usize) -> anyhow::Result<Observations> {
        let t = self.tensor(i, "observations")?;
        Ok(match self.manifest.observation.kind {
            ObservationKind::State => Observations::State(f32s(t.data())),
            ObservationKind::Image => Observations::Image(t.data().to_vec()),
        })
    }

    /// Episode `i`'s simulator states `T' × S` (a training-only extra the image collectors
    /// store; `T'` is `T` or `T + 1`), or `None` if the dataset has none.
    pub fn states(&self, i: usize) -> anyhow::Result<Option<(Vec<f32>, usize)>> {
        let Ok(t) = self.tensor(i, "states") else {
            return Ok(None);
        };
        anyhow::ensure!(
            t.dtype() == safetensors::Dtype::F32 && t.shape().len() == 2,
            "episodes[{i}]: states must be float32 (T, S), got {:?} {:?}",
            t.dtype(),
            t.shape()
        );
        Ok(Some((f32s(t.data()), t.shape()[1])))
    }

    /// Episode `i`'s actions, `T × A`.
    pub fn actions(&self, i: usize) -> anyhow::Result<Vec<f32>> {
        Ok(f32s(self.tensor(i, "actions")?.data()))
    }
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// One episode to write with [`write`].
pub struct EpisodeData {
    /// Its manifest entry (`shard` and `key` are filled in by [`write`]).
    pub meta: EpisodeMeta,
    /// Its observations.
    pub observations: Observations,
    /// Its actions, `T × A`.
    pub actions: Vec<f32>,
}

/// Writes a dataset (one shard) — what the Python collector does, for Rust tests and tools.
pub fn write(
    dir: &Path,
    suite: &str,
    observation: ObservationSpec,
    action: ActionSpec,
    episodes: Vec<EpisodeData>,
) -> anyhow::Result<()> {
    use safetensors::tensor::{Dtype, TensorView};
    std::fs::create_dir_all(dir)?;
    let mut metas = Vec::new();
    let mut bufs: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (i, mut e) in episodes.into_iter().enumerate() {
        e.meta.shard = 0;
        e.meta.key = format!("ep{i:06}");
        let mut shape = vec![e.meta.length];
        shape.extend(&observation.shape);
        let (dt, bytes) = match e.observations {
            Observations::State(v) => {
                (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect())
            }
            Observations::Image(v) => (Dtype::U8, v),
        };
        bufs.push((format!("{}.observations", e.meta.key), dt, shape, bytes));
        let a: Vec<u8> = e.actions.iter().flat_map(|x| x.to_le_bytes()).collect();
        bufs.push((
            format!("{}.actions", e.meta.key),
            Dtype::F32,
            vec![e.meta.length, action.shape[0]],
            a,
        ));
        metas.push(e.meta);
    }
    let views: Vec<(String, TensorView<'_>)> = bufs
        .iter()
        .map(|(n, dt, s, b)| Ok((n.clone(), TensorView::new(*dt, s.clone(), b)?)))
        .collect::<Result<_, safetensors::SafeTensorError>>()?;
    safetensors::tensor::serialize_to_file(views, None, &dir.join("shard-00000.safetensors"))?;
    let manifest = Manifest {
        format: FORMAT.into(),
        version: VERSION,
        suite: suite.into(),
        observation,
        action,
        shards: vec!["shard-00000.safetensors".into()],
        episodes: metas,
    };
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_string_pretty(&manifest)?,
    )?;
    Ok(())
}
