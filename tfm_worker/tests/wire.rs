//! The wire format: exact round trips, and any bytes at all are an error, never a panic.

use std::sync::Arc;

use hexgait_core::error::TfmError;
use hexgait_core::game::sample_transitions;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;
use hexgait_tfm_worker::wire::{Reply, Request};
use proptest::prelude::*;

#[test]
fn requests_and_replies_round_trip_bit_for_bit() {
    let cfg = ModelConfig::default();
    let tfm = cfg.build_tfm(GaitMode::Free).unwrap();
    let terrain = Arc::new(Terrain::generate(EnvKind::E2, 150, 3, &cfg.terrain).unwrap());
    let batch = sample_transitions(&tfm, &terrain, &cfg.game, 60, 3, false).unwrap();
    let req = Request::Check {
        fingerprint: 42,
        mode: GaitMode::Tripod,
        transitions: batch.clone(),
    };
    assert_eq!(Request::decode(&req.encode()).unwrap(), req);
    let mut answers = tfm.check_batch(&batch);
    // Every kind of verdict and error crosses.
    assert!(answers.iter().any(|a| a.as_ref().is_ok_and(|v| v.feasible)));
    assert!(answers
        .iter()
        .any(|a| a.as_ref().is_ok_and(|v| !v.feasible)));
    answers.extend([
        Err(TfmError::NonFinite { field: "normals" }),
        Err(TfmError::SupportFootMoved {
            leg: 5,
            distance: 0.25,
        }),
        Err(TfmError::ZeroNormal { leg: 2 }),
        Err(TfmError::YawChanged {
            from: 0.1,
            to: -0.2,
        }),
    ]);
    let rep = Reply::Answers(answers);
    assert_eq!(Reply::decode(&rep.encode()).unwrap(), rep);
    for r in [
        Reply::Configured(7),
        Reply::UnknownConfig(9),
        Reply::Error("no".into()),
    ] {
        assert_eq!(Reply::decode(&r.encode()).unwrap(), r);
    }
}

#[test]
fn a_batch_over_the_limit_is_refused_before_it_is_read() {
    let mut bytes = Request::Check {
        fingerprint: 1,
        mode: GaitMode::Free,
        transitions: vec![],
    }
    .encode();
    let n = (hexgait_tfm_worker::wire::MAX_REQUEST_TRANSITIONS as u32 + 1).to_le_bytes();
    let at = bytes.len() - 4;
    bytes[at..].copy_from_slice(&n);
    let e = Request::decode(&bytes).unwrap_err();
    assert!(e.to_string().contains("over the limit"), "{e}");
}

proptest! {
    #[test]
    fn arbitrary_bytes_never_panic_the_decoders(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let _ = Request::decode(&bytes);
        let _ = Reply::decode(&bytes);
    }

    #[test]
    fn arbitrary_bodies_behind_a_valid_header_never_panic(kind in 0u8..6, body in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let mut bytes = b"HGT1".to_vec();
        bytes.push(kind);
        bytes.extend(body);
        let _ = Request::decode(&bytes);
        let _ = Reply::decode(&bytes);
    }
}
