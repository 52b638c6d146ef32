//! Fixtures shared by the integration tests.
#![allow(dead_code)]

use hexgait_core::robot::{BodyPose, LegId, LEGS};
use hexgait_core::tfm::{GaitMode, Stance, Tfm, Transition};
use hexgait_core::ModelConfig;
use nalgebra::{Point3, Vector3};

/// The default free-gait model.
pub fn tfm(mode: GaitMode) -> Tfm {
    ModelConfig::default().build_tfm(mode).unwrap()
}

/// The nominal stance with the body at `(x, y)` over flat ground at height 0.
pub fn nominal_stance(tfm: &Tfm, x: f64, y: f64) -> Stance {
    let pose = BodyPose::level(Point3::new(x, y, tfm.robot().nominal_height()), 0.0);
    let feet = std::array::from_fn(|i| pose.to_world(&tfm.robot().nominal_foot(LegId(i as u8))));
    Stance { pose, feet }
}

/// A transition from `from` where the swing legs move by `swing` and the body by `body`.
pub fn transition(
    from: Stance,
    support: [bool; LEGS],
    body: Vector3<f64>,
    swing: Vector3<f64>,
) -> Transition {
    let mut to = from;
    to.pose.position += body;
    for i in 0..LEGS {
        if !support[i] {
            to.feet[i] += swing;
        }
    }
    Transition {
        from,
        to,
        support,
        normals: [Vector3::z(); LEGS],
    }
}
