//! Every model parameter in one typed, documented configuration, validated once at the edge.
//!
//! `hexgait config` prints [`ModelConfig::default`] as JSON; `--config FILE` reads a JSON file with
//! any subset of the sections (missing fields take their defaults, unknown fields are an error).

use serde::{Deserialize, Serialize};

use crate::astar::AstarParams;
use crate::error::ConfigError;
use crate::game::GameParams;
use crate::robot::{Robot, RobotParams};
use crate::terrain::TerrainParams;
use crate::tfm::{GaitMode, Tfm, TfmParams};

/// All parameters of the model.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Robot geometry, limits, mass.
    pub robot: RobotParams,
    /// Field generators.
    pub terrain: TerrainParams,
    /// Feasibility model.
    pub tfm: TfmParams,
    /// Markov game, action bounds and reward constants.
    pub game: GameParams,
    /// A* baselines.
    pub astar: AstarParams,
}

impl ModelConfig {
    /// Checks every section.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.robot.validate()?;
        self.terrain.validate()?;
        self.tfm.validate()?;
        self.game.validate()?;
        self.astar.validate()
    }

    /// Parses and validates a JSON document.
    pub fn from_json(text: &str) -> Result<Self, ConfigError> {
        let c: Self = serde_json::from_str(text)
            .map_err(|e| ConfigError::invalid("config", e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// The robot and the feasibility model these parameters describe.
    pub fn build_tfm(&self, mode: GaitMode) -> Result<Tfm, ConfigError> {
        self.validate()?;
        Tfm::new(Robot::new(self.robot.clone())?, self.tfm.clone(), mode)
    }
}

/// Derived robot quantities written next to the parameters, for outside tools.
#[derive(Debug, Clone, Serialize)]
pub struct Derived {
    /// Reachable rectangle of the leg plane.
    pub workspace_box: crate::robot::WorkspaceBox,
    /// Nominal body height above the feet [m].
    pub nominal_height: f64,
    /// Nominal feet in the body frame [m].
    pub nominal_feet: Vec<[f64; 3]>,
    /// Mount points in the body frame [m].
    pub mounts: Vec<[f64; 3]>,
    /// Workspace polyhedra in the body frame: per leg, 12 planes `normal . p <= offset`.
    pub polyhedra: Vec<crate::robot::Polyhedron>,
}

impl Derived {
    /// Derives from a robot.
    pub fn of(robot: &Robot) -> Self {
        use crate::robot::LegId;
        Self {
            workspace_box: robot.workspace_box(),
            nominal_height: robot.nominal_height(),
            nominal_feet: LegId::ALL
                .iter()
                .map(|&l| robot.nominal_foot(l).coords.into())
                .collect(),
            mounts: LegId::ALL
                .iter()
                .map(|&l| robot.mount(l).coords.into())
                .collect(),
            polyhedra: LegId::ALL
                .iter()
                .map(|&l| robot.polyhedron(l).clone())
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_config_round_trips_and_validates() {
        let c = ModelConfig::default();
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(ModelConfig::from_json(&json).unwrap(), c);
    }

    #[test]
    fn bad_config_is_a_clear_error() {
        let err = ModelConfig::from_json(r#"{"tfm": {"friction": -1.0}}"#).unwrap_err();
        assert!(err.to_string().contains("tfm.friction"), "{err}");
        let err = ModelConfig::from_json(r#"{"robot": {"mass": "heavy"}}"#).unwrap_err();
        assert!(err.to_string().contains("config"), "{err}");
        assert!(ModelConfig::from_json(r#"{"nonsense": 1}"#).is_err());
        let partial = ModelConfig::from_json(r#"{"game": {"max_steps": 50}}"#).unwrap();
        assert_eq!(partial.game.max_steps, 50);
        assert_eq!(partial.tfm, TfmParams::default());
    }
}
