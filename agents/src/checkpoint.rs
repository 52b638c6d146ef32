//! Checkpoints and runs on disk: what a run is (`checkpoint.json`, [`CheckpointMeta`]), its
//! learning curve, how a new run begins ([`new_run`]), how one is continued ([`resume_run`]), saved
//! ([`save_checkpoint`]) and read back ([`load_checkpoint`], [`read_checkpoint_meta`]). Shared by
//! the single-process trainer, the learner process, the periodic evaluation and exports.
//!
//! **Checkpoint** (a folder): `checkpoint.json` (method, every parameter, the field, counters, the
//! name of the tensor file) and `weights-<updates>.ot` (networks, targets, temperatures, Adam
//! moments). The tensor file is written under a new name first, then `checkpoint.json` is replaced
//! by rename, then older tensor files are removed: a crash at any point leaves a loadable
//! checkpoint. `curve.json` holds one point per finished episode (Fig. 5).

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use hexgait_core::terrain::{FieldFamily, Terrain, TerrainData};
use hexgait_core::ModelConfig;

use crate::config::{AgentConfig, TrainConfig};
use crate::durable;
use crate::error::AgentError;
use crate::sac::Learner;
use crate::spec::Method;

/// Counters kept across resumes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Finished episodes.
    pub episodes: u64,
    /// Transitions collected.
    pub transitions: u64,
    /// Learner updates.
    pub updates: u64,
    /// Seconds spent training, over all invocations.
    pub train_secs: f64,
}

/// One point of the learning curve: a finished episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Episode number (1-based).
    pub episode: u64,
    /// Transitions collected so far.
    pub transitions: u64,
    /// Updates so far.
    pub updates: u64,
    /// Training seconds so far.
    pub secs: f64,
    /// Steps of the episode.
    pub steps: usize,
    /// Reward per step of the episode (AER of one episode).
    pub reward_per_step: f64,
    /// Steps per millimetre of the episode (AES of one episode).
    pub steps_per_mm: f64,
    /// Reached the target.
    pub success: bool,
    /// Distance left to the target centre at the end [mm].
    #[serde(default)]
    pub remaining_mm: f64,
    /// Share of the episode's steps the feasibility model accepted.
    #[serde(default)]
    pub feasible_share: f64,
}

/// Where a run's field came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldInfo {
    /// `e1`, `e2`, `e3` or `custom`.
    pub env: String,
    /// Piles.
    pub piles: usize,
    /// Field seed, when generated.
    pub seed: Option<u64>,
}

impl FieldInfo {
    /// Describes a terrain.
    pub fn of(t: &Terrain) -> Self {
        Self {
            env: t.kind().to_string(),
            piles: t.piles().len(),
            seed: t.data().seed,
        }
    }
}

/// The JSON part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// Format version (1).
    pub version: u32,
    /// The method.
    pub method: Method,
    /// Run seed.
    pub seed: u64,
    /// Model parameters.
    pub model: ModelConfig,
    /// Learner and schedule.
    pub agent: AgentConfig,
    /// The field's description.
    pub field: FieldInfo,
    /// The field itself: with a `family`, its field 0 (the field of the periodic evaluations and
    /// the default of `hexgait eval`).
    pub terrain: TerrainData,
    /// The family of fields the run trains on (`--fields N`), each episode on a field drawn from
    /// it; `None`: the one field `terrain`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub family: Option<FieldFamily>,
    /// Counters.
    pub counters: Counters,
    /// Adam steps of the policy, critic and temperature optimisers.
    pub optimiser_steps: [i64; 3],
    /// Tensor file, relative to the folder.
    pub weights: String,
    /// The checkpoint this run started from, if it was fine-tuned.
    #[serde(default)]
    pub init_from: Option<String>,
    /// The learner process: records of its replay log that the counters and the curve include
    /// (later records are counted again on resume). `None` for `hexgait train`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_log_records: Option<u64>,
    /// The run's id, made when the run is ([`new_run_id`]); a learner stamps it on what it
    /// describes and refuses batches of another run. Empty in checkpoints older than it (the
    /// learner gives such a run one when it opens it).
    #[serde(default)]
    pub run_id: String,
}

/// A number from the clock and the process, for names that must differ between runs and
/// processes (a run's id, an actor spool's incarnation), never for anything random in training:
/// those take the run's seed.
pub fn clock_id() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    (nanos ^ u64::from(std::process::id()).rotate_left(40)).wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

/// A new run's id: [`clock_id`] in 16 hexadecimal digits (not from the run's seed: two runs of
/// one seed are two runs). It names the run; nothing random in training depends on it.
pub fn new_run_id() -> String {
    format!("{:016x}", clock_id())
}

impl CheckpointMeta {
    /// What the run trains on: its family's label (`e3/150 seeds 1-1000`), or its one field
    /// (`e3/150 seed 1`).
    pub fn trained_on(&self) -> String {
        match (&self.family, self.field.seed) {
            (Some(f), _) => f.label(),
            (None, Some(s)) => format!("{}/{} seed {s}", self.field.env, self.field.piles),
            (None, None) => format!(
                "{}/{} (a field of its own)",
                self.field.env, self.field.piles
            ),
        }
    }

    /// Whether the field of `seed` has a layout the run trains on (layouts depend on the seed
    /// alone: docs/results/protocol.md).
    pub fn trains_on_layout(&self, seed: u64) -> bool {
        trains_on_layout(self.family.as_ref(), self.field.seed, seed)
    }
}

/// Whether a policy trained on `family` (or, without one, on the one field of `field_seed`)
/// trained on the layout of the field of `seed`: the one rule for checkpoints, exports and
/// many-field evaluations.
pub fn trains_on_layout(family: Option<&FieldFamily>, field_seed: Option<u64>, seed: u64) -> bool {
    match family {
        Some(f) => f.holds_layout(seed),
        None => field_seed == Some(seed),
    }
}

/// Name of the JSON file of a checkpoint folder.
pub const CHECKPOINT_FILE: &str = "checkpoint.json";
/// Name of the learning curve file.
pub const CURVE_FILE: &str = "curve.json";

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AgentConfig;
    use crate::Method;
    use hexgait_core::terrain::{EnvKind, Terrain};
    use hexgait_core::ModelConfig;

    #[test]
    fn a_failed_folder_fsync_after_the_rename_leaves_a_checkpoint_that_loads() {
        let dir = std::env::temp_dir().join(format!("hexgait-ckpt-fsync-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let model = ModelConfig::default();
        let terrain = Terrain::generate(EnvKind::E1, 60, 1, &model.terrain).unwrap();
        let (mut meta, learner) = new_run(
            Method::HybridMasac,
            model,
            AgentConfig::default(),
            &terrain,
            1,
        )
        .unwrap();
        save_checkpoint(&dir, &mut meta, &learner, &[]).unwrap();
        let first = meta.weights.clone();
        meta.counters.updates += 10;
        // The first folder fsync of the save is the tensors', the second checkpoint.json's.
        crate::durable::faults::DIR_SYNC_FAILS_AT.with(|n| n.set(2));
        let e = save_checkpoint(&dir, &mut meta, &learner, &[]).unwrap_err();
        crate::durable::faults::DIR_SYNC_FAILS_AT.with(|n| n.set(0));
        assert!(e.to_string().contains("injected"), "{e}");
        let on_disk = read_checkpoint_meta(&dir).unwrap();
        assert_ne!(on_disk.weights, first, "checkpoint.json was renamed");
        assert_eq!(
            meta.weights, on_disk.weights,
            "meta describes what is on disk"
        );
        // Whichever checkpoint.json a power cut leaves, its tensors are there.
        assert!(
            dir.join(&on_disk.weights).is_file(),
            "the new tensors were removed"
        );
        assert!(dir.join(&first).is_file(), "the old tensors were removed");
        load_checkpoint(&dir, tch::Device::Cpu).unwrap();
        // The next save goes through and tidies up.
        meta.counters.updates += 10;
        save_checkpoint(&dir, &mut meta, &learner, &[]).unwrap();
        load_checkpoint(&dir, tch::Device::Cpu).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// A loaded checkpoint: its description and a learner with its weights.
#[derive(Debug)]
pub struct Loaded {
    /// The JSON part.
    pub meta: CheckpointMeta,
    /// The learner, weights and optimiser state restored.
    pub learner: Learner,
    /// The field.
    pub terrain: Arc<Terrain>,
}

impl Loaded {
    /// A run made here rather than loaded ([`new_run`], a fine-tune's): the same three parts.
    pub fn new_run(meta: CheckpointMeta, learner: Learner, terrain: Arc<Terrain>) -> Self {
        Self {
            meta,
            learner,
            terrain,
        }
    }
}

/// Reads and checks a checkpoint's `checkpoint.json` only (no tensors). Every failure is an error
/// naming what is wrong; nothing is changed.
pub fn read_checkpoint_meta(dir: &Path) -> Result<CheckpointMeta, AgentError> {
    let path = dir.join(CHECKPOINT_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| AgentError::io(&path, e))?;
    let meta: CheckpointMeta = serde_json::from_str(&text)
        .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", path.display())))?;
    if meta.version != 1 {
        return Err(AgentError::Checkpoint(format!(
            "version {} is not supported (1 is)",
            meta.version
        )));
    }
    meta.model.validate()?;
    meta.agent.validate()?;
    plain_file_name("weights file", &meta.weights)?;
    Ok(meta)
}

/// A file a description names beside itself (`what`: how to call it in the error) must be a
/// plain name in its folder: no `/`, no `..`.
pub(crate) fn plain_file_name(what: &str, name: &str) -> Result<(), AgentError> {
    if name.contains('/') || name.contains("..") {
        return Err(AgentError::Checkpoint(format!(
            "{what} {name:?} is not a plain name"
        )));
    }
    Ok(())
}

/// Reads a checkpoint folder: its description and the learner with its weights. Every failure is
/// an error naming what is wrong; nothing is changed.
pub fn load_checkpoint(dir: &Path, device: Device) -> Result<Loaded, AgentError> {
    let meta = read_checkpoint_meta(dir)?;
    let terrain = Arc::new(Terrain::from_data(meta.terrain.clone())?);
    let mut learner = Learner::new(
        meta.method.net_shape(&meta.model.game),
        meta.agent.sac.clone(),
        device,
    )?;
    load_weights(dir, &meta, &mut learner)?;
    Ok(Loaded {
        meta,
        learner,
        terrain,
    })
}

/// Loads the tensors `meta` names in `dir` into `learner`: its weights, optimiser state and
/// update count, as the checkpoint holds them.
pub fn load_weights(
    dir: &Path,
    meta: &CheckpointMeta,
    learner: &mut Learner,
) -> Result<(), AgentError> {
    let wpath = dir.join(&meta.weights);
    let tensors = Tensor::load_multi(&wpath)
        .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", wpath.display())))?;
    learner.load_state(tensors, meta.optimiser_steps, true)?;
    learner.updates = meta.counters.updates;
    Ok(())
}

/// The description and fresh learner of a new run of `method` on `terrain` (networks initialised
/// from `seed`, libtorch threads set): shared by `hexgait train` and the learner process.
pub fn new_run(
    method: Method,
    model: ModelConfig,
    agent: AgentConfig,
    terrain: &Terrain,
    seed: u64,
) -> Result<(CheckpointMeta, Learner), AgentError> {
    model.validate()?;
    agent.validate()?;
    threads(&agent.train);
    tch::manual_seed(seed as i64);
    let learner = Learner::new(
        method.net_shape(&model.game),
        agent.sac.clone(),
        crate::device::device(),
    )?;
    let meta = CheckpointMeta {
        version: 1,
        method,
        seed,
        model,
        agent,
        field: FieldInfo::of(terrain),
        terrain: terrain.data().clone(),
        family: None,
        counters: Counters::default(),
        optimiser_steps: [0; 3],
        weights: String::new(),
        init_from: None,
        replay_log_records: None,
        run_id: new_run_id(),
    };
    Ok((meta, learner))
}

/// The fields a run's episodes are played on: its family's, generated (field 0 must be the
/// recorded `terrain`), or the one field `terrain`. The single-process trainer and the actors
/// both take their fields from here.
pub fn training_fields(
    meta: &CheckpointMeta,
    terrain: &Arc<Terrain>,
) -> Result<Vec<Arc<Terrain>>, AgentError> {
    let Some(family) = &meta.family else {
        return Ok(vec![terrain.clone()]);
    };
    family.validate()?;
    let fields = family.generate_all(&meta.model.terrain)?;
    if fields[0].data() != terrain.data() {
        return Err(AgentError::Checkpoint(format!(
            "the run's field is not field 0 of its family {}",
            family.label()
        )));
    }
    Ok(std::iter::once(terrain.clone())
        .chain(fields.into_iter().skip(1).map(Arc::new))
        .collect())
}

/// Writes a checkpoint into `dir` (atomically, see the module docs): the learner's tensors under a
/// new name, then `checkpoint.json` (with `meta`'s counters) by rename, then the older tensor
/// file is removed, then the learning curve is written. A failure before `checkpoint.json` is
/// renamed leaves the previous checkpoint as it was, on disk and in `meta`, and removes what it
/// had written (a full disk is not made fuller); a failure after it (the folder's `fsync`) keeps
/// both tensor files, so either `checkpoint.json` a power cut leaves names tensors that are
/// there. `meta.weights` and `meta.optimiser_steps` are updated.
pub fn save_checkpoint(
    dir: &Path,
    meta: &mut CheckpointMeta,
    learner: &Learner,
    curve: &[CurvePoint],
) -> Result<(), AgentError> {
    let (tensors, steps) = learner.state();
    // Weights that are not finite are never saved over a good checkpoint.
    if let Some((name, _)) = tensors
        .iter()
        .find(|(_, t)| t.isfinite().logical_not().any().int64_value(&[]) != 0)
    {
        return Err(AgentError::Diverged(format!(
            "update {}: {name} is not finite; the checkpoint in {} is kept as it was",
            meta.counters.updates,
            dir.display()
        )));
    }
    let name = format!("weights-{:08}.ot", meta.counters.updates);
    let wpath = dir.join(&name);
    // The tensors durable under their name before the JSON names them, and both before the old
    // tensors go.
    // Serialised in memory, then written: libtorch's own file writer aborts the process when
    // the disk is full (its destructor throws), where a write of ours returns the error.
    let mut bytes = Vec::new();
    Tensor::save_multi_to_stream(&tensors, &mut bytes)?;
    // Nothing names the new file yet: on an error before its rename it goes, and the checkpoint
    // stays as it was.
    durable::write_atomic(&wpath, &bytes)?;
    let old = std::mem::replace(&mut meta.weights, name.clone());
    let old_steps = std::mem::replace(&mut meta.optimiser_steps, steps);
    let json =
        serde_json::to_vec_pretty(&*meta).map_err(|e| AgentError::Checkpoint(e.to_string()))?;
    if let Err(e) = durable::replace_file(&dir.join(CHECKPOINT_FILE), &json) {
        // checkpoint.json still names the old tensors: so does `meta`, and the new ones go.
        if old != name {
            let _ = std::fs::remove_file(&wpath);
        }
        meta.weights = old;
        meta.optimiser_steps = old_steps;
        return Err(e.into());
    }
    // Renamed: checkpoint.json names the new tensors now. If the folder's fsync fails, a power
    // cut may still bring back the old checkpoint.json, which names the old tensors: both stay,
    // `meta` describes the new one, and the error is returned.
    durable::sync_dir(dir)?;
    if !old.is_empty() && old != name {
        let _ = std::fs::remove_file(dir.join(old));
        durable::sync_dir(dir)?;
    }
    let curve = serde_json::to_vec(curve).map_err(|e| AgentError::Checkpoint(e.to_string()))?;
    durable::write_atomic(&dir.join(CURVE_FILE), &curve)?;
    Ok(())
}

/// libtorch's generator for a run continued after `meta.counters.episodes` episodes: the updates'
/// reparameterised draws of a resumed run come from `(seed, episodes)`, whichever process
/// resumes it.
pub fn seed_torch_on_resume(meta: &CheckpointMeta) {
    tch::manual_seed((meta.seed ^ meta.counters.episodes.rotate_left(20)) as i64);
}

/// Opens the run saved in `dir` to continue it: the checkpoint (weights and optimiser state),
/// libtorch's threads, libtorch's generator re-seeded ([`seed_torch_on_resume`], the last draw
/// of libtorch's generator here) and the learning curve so far. The one resume path of
/// `Trainer::resume` and the learner process.
pub fn resume_run(dir: &Path) -> Result<(Loaded, Vec<CurvePoint>), AgentError> {
    let l = load_checkpoint(dir, crate::device::device())?;
    threads(&l.meta.agent.train);
    seed_torch_on_resume(&l.meta);
    let curve = std::fs::read_to_string(dir.join(CURVE_FILE))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    Ok((l, curve))
}

/// Sets libtorch's intra-op threads from the schedule (0: libtorch's default), and the threads
/// of the update's CPU path (`sac.cpu_kernels`: rayon's pool) to as many. Rayon's pool is made
/// once a process; a later call leaves it as it is.
pub(crate) fn threads(cfg: &TrainConfig) {
    if cfg.torch_threads > 0 {
        tch::set_num_threads(cfg.torch_threads as i32);
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.torch_threads)
            .build_global();
    }
}
