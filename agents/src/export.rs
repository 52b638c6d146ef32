//! Policy-only exports: a trained policy and the game it plays, without critics, target critics,
//! temperatures or optimiser state, small enough to commit (`hexgait export`).
//!
//! An export is a folder of two files: [`EXPORT_FILE`] (`policy.json`: [`PolicyExport`], the
//! method, the model configuration, the networks' widths, which weights were kept, what the
//! policy trained on) and its tensors (`policy.ot`, the policy network's variables in libtorch's
//! format, named as [`crate::policy::ActingPolicy::load_weights`] takes them). `hexgait serve`
//! loads an export or a checkpoint folder alike ([`ActingPolicy::from_dir`], defined here with
//! [`ActingPolicy::from_checkpoint`] and [`ActingPolicy::from_export`]: `policy` knows nothing of
//! files).

use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use hexgait_core::terrain::FieldFamily;
use hexgait_core::ModelConfig;

use crate::checkpoint::{
    load_checkpoint, plain_file_name, read_checkpoint_meta, Counters, FieldInfo,
};
use crate::durable::write_atomic;
use crate::policy::ActingPolicy;
use crate::rollout::EvalWeights;
use crate::sac::SacConfig;
use crate::{AgentError, Method};

/// Name of an export's description.
pub const EXPORT_FILE: &str = "policy.json";
/// Name of an export's tensors.
pub const EXPORT_TENSORS: &str = "policy.ot";
/// Format version of [`PolicyExport`].
pub const EXPORT_VERSION: u32 = 1;

/// `policy.json` of an export.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyExport {
    /// [`EXPORT_VERSION`].
    pub version: u32,
    /// The method.
    pub method: Method,
    /// The model the policy plays (robot, terrain parameters, game: observation, foothold rule).
    pub model: ModelConfig,
    /// The learner's settings; only the networks' widths matter to the policy.
    pub sac: SacConfig,
    /// Which of the run's weights were kept.
    pub weights: EvalWeights,
    /// What the policy trained on (`e3/150 seeds 1-1000`, or one field).
    pub trained_on: String,
    /// The training family, when it had one.
    #[serde(default)]
    pub family: Option<FieldFamily>,
    /// The checkpoint's field (with a family, its field 0; without, the one field it trained
    /// on). `None` in exports written before this was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<FieldInfo>,
    /// The run's counters when exported.
    pub counters: Counters,
    /// The checkpoint folder it came from, as given.
    pub source: String,
    /// The tensor file, relative to the folder.
    pub tensors: String,
}

/// Whether `dir` holds an export (its `policy.json`) rather than a checkpoint.
pub fn is_export(dir: &Path) -> bool {
    dir.join(EXPORT_FILE).is_file()
}

/// Reads and checks an export's `policy.json` (no tensors).
pub fn read_export(dir: &Path) -> Result<PolicyExport, AgentError> {
    let path = dir.join(EXPORT_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| AgentError::io(&path, e))?;
    let e: PolicyExport = serde_json::from_str(&text)
        .map_err(|err| AgentError::Checkpoint(format!("{}: {err}", path.display())))?;
    if e.version != EXPORT_VERSION {
        return Err(AgentError::Checkpoint(format!(
            "{}: export version {} is not supported ({EXPORT_VERSION} is)",
            path.display(),
            e.version
        )));
    }
    e.model.validate()?;
    e.sac.validate()?;
    plain_file_name("tensor file", &e.tensors)?;
    Ok(e)
}

/// Writes the policy of the checkpoint in `from` (the `weights` it names) into the folder `out`
/// as an export; the tensors first, then `policy.json` by rename.
pub fn export_policy(
    from: &Path,
    weights: EvalWeights,
    out: &Path,
) -> Result<PolicyExport, AgentError> {
    let l = load_checkpoint(from, tch::Device::Cpu)?;
    std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;
    let bytes = l.learner.policy_weights_of(weights)?;
    write_atomic(&out.join(EXPORT_TENSORS), &bytes)?;
    let e = PolicyExport {
        version: EXPORT_VERSION,
        method: l.meta.method,
        model: l.meta.model.clone(),
        sac: l.meta.agent.sac.clone(),
        weights,
        trained_on: l.meta.trained_on(),
        family: l.meta.family.clone(),
        field: Some(l.meta.field.clone()),
        counters: l.meta.counters,
        source: from.display().to_string(),
        tensors: EXPORT_TENSORS.into(),
    };
    let json = serde_json::to_string_pretty(&e)
        .map_err(|err| AgentError::Checkpoint(format!("serialising the export: {err}")))?;
    write_atomic(&out.join(EXPORT_FILE), json.as_bytes())?;
    Ok(e)
}

/// Loading an acting policy from a folder on disk (a checkpoint or an export): here rather than
/// in `policy`, which knows nothing of checkpoints.
impl ActingPolicy {
    /// The policy of a checkpoint's tensor file (`var.policy.*`), without loading critics.
    pub fn from_checkpoint(dir: &Path, device: Device) -> Result<Self, AgentError> {
        let meta = read_checkpoint_meta(dir)?;
        let mut sut = Self::new(
            meta.method.net_shape(&meta.model.game),
            &meta.agent.sac,
            device,
        )?;
        let wpath = dir.join(&meta.weights);
        let tensors = Tensor::load_multi(&wpath)
            .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", wpath.display())))?;
        // Versions count as the learner's broadcast does: 1 + the updates behind the weights.
        sut.load_named(meta.counters.updates + 1, tensors, "var.policy.")
            .map_err(|e| AgentError::Checkpoint(format!("{}: {e}", wpath.display())))?;
        Ok(sut)
    }

    /// The policy of an export folder ([`crate::export`]); its version is 1 + the updates behind
    /// it, as for a checkpoint.
    pub fn from_export(dir: &Path, device: Device) -> Result<Self, AgentError> {
        let e = read_export(dir)?;
        let mut sut = Self::new(e.method.net_shape(&e.model.game), &e.sac, device)?;
        let path = dir.join(&e.tensors);
        let bytes = std::fs::read(&path).map_err(|err| AgentError::io(&path, err))?;
        sut.load_weights(e.counters.updates + 1, &bytes)
            .map_err(|err| AgentError::Checkpoint(format!("{}: {err}", path.display())))?;
        Ok(sut)
    }

    /// The policy of a folder that holds an export or a checkpoint, with the method and model it
    /// plays.
    pub fn from_dir(
        dir: &Path,
        device: Device,
    ) -> Result<(Self, Method, hexgait_core::ModelConfig), AgentError> {
        if is_export(dir) {
            let e = read_export(dir)?;
            Ok((Self::from_export(dir, device)?, e.method, e.model))
        } else {
            let meta = read_checkpoint_meta(dir)?;
            Ok((Self::from_checkpoint(dir, device)?, meta.method, meta.model))
        }
    }
}
