//! A plan on the wire, both ways: the one codec of the Planner (the learner and `hexgait serve`
//! encode a domain plan into a `PlanReply`'s steps and start) and of its clients (`hexgait plan`
//! and the tests decode a reply back into the domain's start and plan).

use hexgait_core::astar::Plan;
use hexgait_core::game::EpisodeStart;
use hexgait_core::robot::{BodyPose, LEGS};
use hexgait_core::tfm::Stance;
use nalgebra::{Point2, Point3};

use crate::v1 as pb;

fn vec3(p: &Point3<f64>) -> pb::Vec3 {
    pb::Vec3 {
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

fn point(v: &Option<pb::Vec3>) -> Point3<f64> {
    v.as_ref()
        .map_or(Point3::origin(), |v| Point3::new(v.x, v.y, v.z))
}

/// A stance on the wire: the body's position and Euler angles, the six feet.
pub fn stance(s: &Stance) -> pb::Stance {
    pb::Stance {
        com: Some(vec3(&s.pose.position)),
        euler: Some(pb::Euler {
            roll: s.pose.roll,
            pitch: s.pose.pitch,
            yaw: s.pose.yaw,
        }),
        feet: s.feet.iter().map(vec3).collect(),
    }
}

/// The steps of `plan` on the wire: each transition's phases and the stance it ends in (every
/// step of a plan is one the TFM accepted).
pub fn steps(plan: &Plan) -> Vec<pb::PlanStep> {
    plan.phases
        .iter()
        .zip(plan.stances.iter().skip(1))
        .map(|(support, s)| {
            let st = stance(s);
            pb::PlanStep {
                phases: (0..LEGS)
                    .map(|i| {
                        if support[i] {
                            pb::Phase::Support as i32
                        } else {
                            pb::Phase::Swing as i32
                        }
                    })
                    .collect(),
                com: st.com,
                euler: st.euler,
                feet: st.feet,
                feasible: true,
            }
        })
        .collect()
}

/// A stance from the wire; an error unless it has six feet.
pub fn stance_of(
    com: &Option<pb::Vec3>,
    euler: &Option<pb::Euler>,
    feet: &[pb::Vec3],
) -> Result<Stance, String> {
    if feet.len() != LEGS {
        return Err(format!("a stance has {} feet, expected {LEGS}", feet.len()));
    }
    let e = euler.unwrap_or_default();
    let mut pose = BodyPose::level(point(com), e.yaw);
    pose.roll = e.roll;
    pose.pitch = e.pitch;
    Ok(Stance {
        pose,
        feet: std::array::from_fn(|i| point(&Some(feet[i]))),
    })
}

/// A reply as the domain's start (with `target`) and plan, for drawing and checking; an error
/// names what the reply lacks.
pub fn decode(reply: &pb::PlanReply, target: (f64, f64)) -> Result<(EpisodeStart, Plan), String> {
    let s = reply
        .start
        .as_ref()
        .ok_or("the reply has no start stance")?;
    let first = stance_of(&s.com, &s.euler, &s.feet)?;
    let mut plan = Plan {
        stances: vec![first],
        phases: Vec::new(),
    };
    for st in &reply.steps {
        if st.phases.len() != LEGS {
            return Err(format!(
                "a step has {} phases, expected {LEGS}",
                st.phases.len()
            ));
        }
        plan.phases.push(std::array::from_fn(|i| {
            st.phases[i] == pb::Phase::Support as i32
        }));
        plan.stances.push(stance_of(&st.com, &st.euler, &st.feet)?);
    }
    Ok((
        EpisodeStart {
            stance: first,
            target: Point2::new(target.0, target.1),
        },
        plan,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stance_at(x: f64, yaw: f64) -> Stance {
        let mut pose = BodyPose::level(Point3::new(x, 0.5, 0.1), yaw);
        pose.roll = 0.01;
        pose.pitch = -0.02;
        Stance {
            pose,
            feet: std::array::from_fn(|i| Point3::new(x + 0.1 * i as f64, 0.4, 0.0)),
        }
    }

    #[test]
    fn a_plan_encoded_for_the_reply_decodes_to_the_same_plan() {
        let plan = Plan {
            stances: vec![
                stance_at(0.2, 0.0),
                stance_at(0.3, 0.1),
                stance_at(0.4, 0.2),
            ],
            phases: vec![
                [true, false, true, false, true, false],
                [false, true, false, true, false, true],
            ],
        };
        let reply = pb::PlanReply {
            steps: steps(&plan),
            start: Some(stance(&plan.stances[0])),
            ..Default::default()
        };
        let (start, back) = decode(&reply, (0.9, 0.8)).unwrap();
        assert_eq!(back, plan);
        assert_eq!(start.stance, plan.stances[0]);
        assert_eq!(start.target, Point2::new(0.9, 0.8));
    }

    #[test]
    fn a_reply_without_a_start_or_with_five_feet_is_an_error_that_says_so() {
        let plan = Plan {
            stances: vec![stance_at(0.2, 0.0), stance_at(0.3, 0.1)],
            phases: vec![[true; LEGS]],
        };
        let mut reply = pb::PlanReply {
            steps: steps(&plan),
            ..Default::default()
        };
        assert!(decode(&reply, (0.0, 0.0)).unwrap_err().contains("no start"));
        reply.start = Some(stance(&plan.stances[0]));
        reply.steps[0].feet.pop();
        assert!(decode(&reply, (0.0, 0.0)).unwrap_err().contains("5 feet"));
    }
}
