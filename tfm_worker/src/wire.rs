//! The bytes a TFM worker and its clients exchange over iceoryx2 (little-endian, versioned by a
//! magic number). Every decoder checks lengths and tags and returns [`WireError`] on anything it
//! does not understand: a malformed message is answered with an error, never a panic.
//!
//! Requests:
//! - `Configure { fingerprint, spec, wake }`: the robot and TFM parameters as JSON ([`TfmSpec`]);
//!   the worker builds the model once and keys it by the fingerprint (FNV-1a of the JSON). `wake`
//!   names the client's own event service, which the worker notifies after each reply to that
//!   client (empty: none; the client then polls);
//! - `Check { fingerprint, mode, transitions }`: one batch, answered in order.
//!
//! Replies: `Configured`, `Answers`, `UnknownConfig` (the worker does not hold that model: it
//! restarted, or evicted it; configure again) and `Error` (a message that says what was wrong).
//!
//! Numbers cross as their exact `f64` bits, so an answer from a worker equals the in-process one.

use hexgait_core::error::TfmError;
use hexgait_core::robot::{BodyPose, LegId, RobotParams, LEGS};
use hexgait_core::tfm::{
    Check, GaitMode, KinStage, Margins, Stance, TfmParams, Transition, Verdict,
};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// First four bytes of every message ("HGT1").
pub const MAGIC: u32 = u32::from_le_bytes(*b"HGT1");
/// Bytes of one encoded transition: 66 numbers and one byte of support bits.
pub const TRANSITION_BYTES: usize = 66 * 8 + 1;
/// The most transitions one request may carry (a documented bound; larger batches are split).
pub const MAX_REQUEST_TRANSITIONS: usize = 4096;
/// The longest configuration document a worker accepts [bytes].
pub const MAX_SPEC_BYTES: usize = 1 << 20;

/// What a worker needs to build the model: the robot and the TFM parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TfmSpec {
    /// Robot geometry, limits, mass.
    pub robot: RobotParams,
    /// Feasibility model parameters.
    pub tfm: TfmParams,
}

impl TfmSpec {
    /// The JSON sent to workers and its fingerprint.
    pub fn encoded(&self) -> (String, u64) {
        let json = serde_json::to_string(self).expect("parameters serialise");
        let fp = fingerprint(json.as_bytes());
        (json, fp)
    }
}

/// FNV-1a, 64 bits: stable across builds and machines.
pub fn fingerprint(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x100_0000_01b3)
    })
}

/// A message that could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("malformed TFM message: {0}")]
pub struct WireError(pub String);

fn bad(msg: impl Into<String>) -> WireError {
    WireError(msg.into())
}

/// A request to a worker.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Build (or keep) the model described by `spec`.
    Configure {
        /// FNV-1a of `spec`.
        fingerprint: u64,
        /// [`TfmSpec`] as JSON.
        spec: String,
        /// The client's wake-up event service (empty: none).
        wake: String,
    },
    /// Check a batch with the model `fingerprint`.
    Check {
        /// Which configured model.
        fingerprint: u64,
        /// Free or fixed gait.
        mode: GaitMode,
        /// The batch.
        transitions: Vec<Transition>,
    },
}

/// A worker's reply.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// The model `fingerprint` is ready.
    Configured(u64),
    /// One answer per transition, in order.
    Answers(Vec<Result<Verdict, TfmError>>),
    /// The worker holds no model with this fingerprint: configure it first.
    UnknownConfig(u64),
    /// The request was refused or the solve failed; what happened.
    Error(String),
}

const REQ_CONFIGURE: u8 = 1;
const REQ_CHECK: u8 = 2;
const REP_CONFIGURED: u8 = 1;
const REP_ANSWERS: u8 = 2;
const REP_UNKNOWN: u8 = 3;
const REP_ERROR: u8 = 4;

struct Writer(Vec<u8>);

impl Writer {
    fn new(kind: u8, capacity: usize) -> Self {
        let mut v = Vec::with_capacity(capacity + 5);
        v.extend_from_slice(&MAGIC.to_le_bytes());
        v.push(kind);
        Self(v)
    }
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn opt_f64(&mut self, v: Option<f64>) {
        self.u8(u8::from(v.is_some()));
        self.f64(v.unwrap_or(0.0));
    }
    fn text(&mut self, s: &str) {
        // Cut at a character boundary, so what is sent is still UTF-8.
        let mut end = s.len().min(u16::MAX as usize);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let b = &s.as_bytes()[..end];
        self.u16(b.len() as u16);
        self.0.extend_from_slice(b);
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    /// Checks the magic number; returns the reader and the message kind.
    fn open(bytes: &'a [u8]) -> Result<(Self, u8), WireError> {
        let mut r = Self { bytes, at: 0 };
        let magic = r.u32()?;
        if magic != MAGIC {
            return Err(bad(format!(
                "bad magic {magic:#010x} (want {MAGIC:#010x}: is the peer a hexgait TFM worker of this version?)"
            )));
        }
        let kind = r.u8()?;
        Ok((r, kind))
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        let end = self.at.checked_add(n).filter(|e| *e <= self.bytes.len());
        let Some(end) = end else {
            return Err(bad(format!(
                "truncated: wanted {n} bytes at offset {}, the message has {}",
                self.at,
                self.bytes.len()
            )));
        };
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, WireError> {
        Ok(u16::from_le_bytes(
            self.take(2)?.try_into().expect("2 bytes"),
        ))
    }
    fn u32(&mut self) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn f64(&mut self) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn opt_f64(&mut self) -> Result<Option<f64>, WireError> {
        let has = self.flag("optional number")?;
        let v = self.f64()?;
        Ok(has.then_some(v))
    }
    fn flag(&mut self, what: &str) -> Result<bool, WireError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            t => Err(bad(format!("{what}: flag {t} is neither 0 nor 1"))),
        }
    }
    fn text(&mut self) -> Result<String, WireError> {
        let n = self.u16()? as usize;
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| bad("a text is not UTF-8"))
    }
    fn end(&self) -> Result<(), WireError> {
        if self.at != self.bytes.len() {
            return Err(bad(format!(
                "{} bytes left over after the message",
                self.bytes.len() - self.at
            )));
        }
        Ok(())
    }
}

fn put_stance(w: &mut Writer, s: &Stance) {
    let p = &s.pose;
    for v in [
        p.position.x,
        p.position.y,
        p.position.z,
        p.roll,
        p.pitch,
        p.yaw,
    ] {
        w.f64(v);
    }
    for f in &s.feet {
        w.f64(f.x);
        w.f64(f.y);
        w.f64(f.z);
    }
}

fn get_stance(r: &mut Reader<'_>) -> Result<Stance, WireError> {
    let position = Point3::new(r.f64()?, r.f64()?, r.f64()?);
    let (roll, pitch, yaw) = (r.f64()?, r.f64()?, r.f64()?);
    let mut feet = [Point3::origin(); LEGS];
    for f in &mut feet {
        *f = Point3::new(r.f64()?, r.f64()?, r.f64()?);
    }
    Ok(Stance {
        pose: BodyPose {
            position,
            roll,
            pitch,
            yaw,
        },
        feet,
    })
}

impl Request {
    /// The message's bytes.
    pub fn encode(&self) -> Vec<u8> {
        match self {
            Self::Configure {
                fingerprint,
                spec,
                wake,
            } => {
                let mut w = Writer::new(REQ_CONFIGURE, 14 + spec.len() + wake.len());
                w.u64(*fingerprint);
                w.u32(spec.len() as u32);
                w.0.extend_from_slice(spec.as_bytes());
                w.text(wake);
                w.0
            }
            Self::Check {
                fingerprint,
                mode,
                transitions,
            } => encode_check(*fingerprint, *mode, transitions),
        }
    }

    /// Reads a request; refuses anything malformed or over the documented sizes.
    pub fn decode(bytes: &[u8]) -> Result<Self, WireError> {
        let (mut r, kind) = Reader::open(bytes)?;
        let req = match kind {
            REQ_CONFIGURE => {
                let fingerprint = r.u64()?;
                let n = r.u32()? as usize;
                if n > MAX_SPEC_BYTES {
                    return Err(bad(format!(
                        "a configuration of {n} bytes is over the limit of {MAX_SPEC_BYTES}"
                    )));
                }
                let spec = String::from_utf8(r.take(n)?.to_vec())
                    .map_err(|_| bad("the configuration is not UTF-8"))?;
                let wake = r.text()?;
                Self::Configure {
                    fingerprint,
                    spec,
                    wake,
                }
            }
            REQ_CHECK => {
                let fingerprint = r.u64()?;
                let mode = match r.u8()? {
                    0 => GaitMode::Free,
                    1 => GaitMode::Tripod,
                    m => return Err(bad(format!("unknown gait mode {m}"))),
                };
                let n = r.u32()? as usize;
                if n > MAX_REQUEST_TRANSITIONS {
                    return Err(bad(format!(
                        "a batch of {n} transitions is over the limit of {MAX_REQUEST_TRANSITIONS}"
                    )));
                }
                if r.bytes.len() - r.at != n * TRANSITION_BYTES {
                    return Err(bad(format!(
                        "{n} transitions need {} bytes, the message carries {}",
                        n * TRANSITION_BYTES,
                        r.bytes.len() - r.at
                    )));
                }
                let mut transitions = Vec::with_capacity(n);
                for _ in 0..n {
                    let from = get_stance(&mut r)?;
                    let to = get_stance(&mut r)?;
                    let mut normals = [Vector3::z(); LEGS];
                    for v in &mut normals {
                        *v = Vector3::new(r.f64()?, r.f64()?, r.f64()?);
                    }
                    let bits = r.u8()?;
                    if bits >> LEGS != 0 {
                        return Err(bad(format!("support bits {bits:#04x} name a seventh leg")));
                    }
                    let support = std::array::from_fn(|i| bits >> i & 1 == 1);
                    transitions.push(Transition {
                        from,
                        to,
                        support,
                        normals,
                    });
                }
                Self::Check {
                    fingerprint,
                    mode,
                    transitions,
                }
            }
            k => return Err(bad(format!("unknown request kind {k}"))),
        };
        r.end()?;
        Ok(req)
    }
}

/// A `Check` request's bytes, from a borrowed batch.
pub fn encode_check(fingerprint: u64, mode: GaitMode, transitions: &[Transition]) -> Vec<u8> {
    let mut w = Writer::new(REQ_CHECK, 13 + transitions.len() * TRANSITION_BYTES);
    w.u64(fingerprint);
    w.u8(match mode {
        GaitMode::Free => 0,
        GaitMode::Tripod => 1,
    });
    w.u32(transitions.len() as u32);
    for t in transitions {
        put_stance(&mut w, &t.from);
        put_stance(&mut w, &t.to);
        for n in &t.normals {
            w.f64(n.x);
            w.f64(n.y);
            w.f64(n.z);
        }
        let bits = (0..LEGS).fold(0u8, |b, i| b | (u8::from(t.support[i]) << i));
        w.u8(bits);
    }
    w.0
}

const CHECKS: [Check; 3] = [Check::Phase, Check::Kinematics, Check::Dynamics];
const STAGES: [KinStage; 3] = [KinStage::Start, KinStage::Path, KinStage::End];
/// The fields [`TfmError::NonFinite`] names, in wire order.
const NON_FINITE_FIELDS: [&str; 3] = ["from", "to", "normals"];

fn put_index<T: PartialEq>(w: &mut Writer, table: &[T], v: Option<&T>) {
    let i = v.and_then(|v| table.iter().position(|t| t == v));
    w.u8(i.map_or(u8::MAX, |i| i as u8));
}

fn get_index<T: Copy>(r: &mut Reader<'_>, table: &[T], what: &str) -> Result<Option<T>, WireError> {
    match r.u8()? {
        u8::MAX => Ok(None),
        i => table
            .get(i as usize)
            .copied()
            .map(Some)
            .ok_or_else(|| bad(format!("unknown {what} {i}"))),
    }
}

fn put_answer(w: &mut Writer, a: &Result<Verdict, TfmError>) {
    match a {
        Ok(v) => {
            w.u8(0);
            w.u8(u8::from(v.feasible));
            put_index(w, &CHECKS, v.failed.as_ref());
            w.u8(v.leg.map_or(u8::MAX, |l| l.0));
            put_index(w, &STAGES, v.stage.as_ref());
            w.f64(v.margin);
            w.f64(v.margins.phase);
            w.opt_f64(v.margins.kinematic);
            w.opt_f64(v.margins.dynamic);
            w.u8(u8::from(v.solver_status.is_some()));
            w.text(v.solver_status.as_deref().unwrap_or(""));
        }
        Err(e) => {
            w.u8(1);
            match e {
                TfmError::NonFinite { field } => {
                    w.u8(1);
                    put_index(w, &NON_FINITE_FIELDS, Some(field));
                }
                TfmError::SupportFootMoved { leg, distance } => {
                    w.u8(2);
                    w.u8(*leg);
                    w.f64(*distance);
                }
                TfmError::ZeroNormal { leg } => {
                    w.u8(3);
                    w.u8(*leg);
                }
                TfmError::YawChanged { from, to } => {
                    w.u8(4);
                    w.f64(*from);
                    w.f64(*to);
                }
                // Refused before encoding (see `Reply::encode`).
                _ => unreachable!("checked by carried()"),
            }
        }
    }
}

/// Whether the wire carries this error (the enum is non-exhaustive: a new variant is sent as an
/// `Error` reply until the wire learns it).
fn carried(e: &TfmError) -> bool {
    matches!(
        e,
        TfmError::NonFinite { .. }
            | TfmError::SupportFootMoved { .. }
            | TfmError::ZeroNormal { .. }
            | TfmError::YawChanged { .. }
    )
}

fn get_leg(r: &mut Reader<'_>) -> Result<u8, WireError> {
    let l = r.u8()?;
    if l as usize >= LEGS {
        return Err(bad(format!("leg {l} does not exist")));
    }
    Ok(l)
}

fn get_answer(r: &mut Reader<'_>) -> Result<Result<Verdict, TfmError>, WireError> {
    match r.u8()? {
        0 => {
            let feasible = r.flag("feasible")?;
            let failed = get_index(r, &CHECKS, "check")?;
            let leg = match r.u8()? {
                u8::MAX => None,
                l if (l as usize) < LEGS => Some(LegId(l)),
                l => return Err(bad(format!("leg {l} does not exist"))),
            };
            let stage = get_index(r, &STAGES, "kinematic stage")?;
            let margin = r.f64()?;
            let phase = r.f64()?;
            let kinematic = r.opt_f64()?;
            let dynamic = r.opt_f64()?;
            let has_status = r.flag("solver status")?;
            let status = r.text()?;
            Ok(Ok(Verdict {
                feasible,
                failed,
                leg,
                stage,
                margin,
                margins: Margins {
                    phase,
                    kinematic,
                    dynamic,
                },
                solver_status: has_status.then_some(status),
            }))
        }
        1 => {
            let e = match r.u8()? {
                1 => TfmError::NonFinite {
                    field: get_index(r, &NON_FINITE_FIELDS, "field")?.unwrap_or("unknown"),
                },
                2 => TfmError::SupportFootMoved {
                    leg: get_leg(r)?,
                    distance: r.f64()?,
                },
                3 => TfmError::ZeroNormal { leg: get_leg(r)? },
                4 => TfmError::YawChanged {
                    from: r.f64()?,
                    to: r.f64()?,
                },
                c => return Err(bad(format!("unknown TFM error code {c}"))),
            };
            Ok(Err(e))
        }
        t => Err(bad(format!("unknown answer tag {t}"))),
    }
}

impl Reply {
    /// The message's bytes.
    pub fn encode(&self) -> Vec<u8> {
        match self {
            Self::Configured(fp) => {
                let mut w = Writer::new(REP_CONFIGURED, 8);
                w.u64(*fp);
                w.0
            }
            Self::UnknownConfig(fp) => {
                let mut w = Writer::new(REP_UNKNOWN, 8);
                w.u64(*fp);
                w.0
            }
            Self::Error(m) => {
                let mut w = Writer::new(REP_ERROR, 2 + m.len());
                w.text(m);
                w.0
            }
            Self::Answers(a) => {
                if let Some(Err(e)) = a.iter().find(|x| x.as_ref().is_err_and(|e| !carried(e))) {
                    return Self::Error(format!(
                        "the TFM answered with an error this wire version cannot carry: {e}"
                    ))
                    .encode();
                }
                let mut w = Writer::new(REP_ANSWERS, 4 + a.len() * 48);
                w.u32(a.len() as u32);
                for x in a {
                    put_answer(&mut w, x);
                }
                w.0
            }
        }
    }

    /// Reads a reply; refuses anything malformed.
    pub fn decode(bytes: &[u8]) -> Result<Self, WireError> {
        let (mut r, kind) = Reader::open(bytes)?;
        let rep = match kind {
            REP_CONFIGURED => Self::Configured(r.u64()?),
            REP_UNKNOWN => Self::UnknownConfig(r.u64()?),
            REP_ERROR => Self::Error(r.text()?),
            REP_ANSWERS => {
                let n = r.u32()? as usize;
                if n > MAX_REQUEST_TRANSITIONS {
                    return Err(bad(format!(
                        "{n} answers are over the limit of {MAX_REQUEST_TRANSITIONS}"
                    )));
                }
                let mut a = Vec::with_capacity(n);
                for _ in 0..n {
                    a.push(get_answer(&mut r)?);
                }
                Self::Answers(a)
            }
            k => return Err(bad(format!("unknown reply kind {k}"))),
        };
        r.end()?;
        Ok(rep)
    }
}
