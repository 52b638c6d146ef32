//! The learner's replay log: every acknowledged transition batch, on disk, exactly once.
//!
//! - **Format**: a folder of append-only segments `segment-<n>.log` (n from 1, 16 digits). A
//!   record is `[len: u32 LE][crc32 of payload: u32 LE][payload]`, the payload a protobuf
//!   `hexgait.v1.TransitionBatch`. A segment is closed at [`LogOptions::segment_bytes`] and a new
//!   one opened.
//! - **Group commit**: [`ReplayLog::append`] writes any number of records and one `fsync` makes them
//!   durable together; the learner acknowledges a batch only after the `fsync` that covers it.
//! - **Exactly once**: the log keeps the `(actor_id, incarnation, sequence)` of every record with its
//!   payload's checksum; a batch seen before is not written again ([`Appended::Duplicate`]), and
//!   one whose key was used for other content is refused ([`Appended::Reused`]).
//! - **Recovery** ([`ReplayLog::open`]): every segment is read in order; a record cut short or
//!   with a wrong checksum at the end of the last segment, with no valid record after it, is a
//!   write a crash interrupted (it was never acknowledged, since its `fsync` did not return) and
//!   is truncated away. Damage anywhere else, a bad record of the last segment that valid records
//!   follow included, is an error that names the segment and offset, and nothing is changed.
//!
//! Retention: segments are kept (the dedup keys of old records must survive restarts); a run's
//! log is as large as the transitions it received (about 1.6 kB per Hybrid-MASAC transition).

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use prost::Message;

use hexgait_proto::v1 as pb;

/// Settings of the log.
#[derive(Debug, Clone)]
pub struct LogOptions {
    /// Size at which a segment is closed [bytes].
    pub segment_bytes: u64,
    /// Call `fsync` (off only for benchmarks of everything else).
    pub sync: bool,
}

impl Default for LogOptions {
    fn default() -> Self {
        Self {
            segment_bytes: 256 << 20,
            sync: true,
        }
    }
}

/// What went wrong with the log.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LogError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A record inside the log (not at its end) is damaged.
    #[error("{path} is damaged at byte {offset}: {why}")]
    Damaged {
        /// The segment.
        path: PathBuf,
        /// Where.
        offset: u64,
        /// What.
        why: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LogError + '_ {
    move |source| LogError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What happened to one batch given to [`ReplayLog::append`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Appended {
    /// Written (durable once `append` returns).
    New,
    /// The same actor and sequence are already in the log with the same content; nothing
    /// written.
    Duplicate,
    /// The same actor and sequence are in the log with other content (a sequence number used
    /// twice: a second process with the same id, or a spool lost); nothing written.
    Reused,
}

/// The log, open for appending.
#[derive(Debug)]
pub struct ReplayLog {
    dir: PathBuf,
    opts: LogOptions,
    file: File,
    path: PathBuf,
    index: u64,
    len: u64,
    /// Every record's key, with its payload's CRC-32.
    seen: HashMap<Key, u32>,
    records: u64,
    /// Set by the first failed write: the file's state is unknown, so every later append fails
    /// too (nothing may be acknowledged after a write that did not reach the disk).
    failed: Option<String>,
}

/// What a batch is known by: its actor, the actor's incarnation and its sequence.
type Key = (String, u64, u64);

fn key_of(b: &pb::TransitionBatch) -> Key {
    (b.actor_id.clone(), b.incarnation, b.sequence)
}

fn segment_path(dir: &Path, index: u64) -> PathBuf {
    dir.join(format!("segment-{index:016}.log"))
}

fn segments(dir: &Path) -> Result<Vec<(u64, PathBuf)>, LogError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(io(dir))? {
        let e = e.map_err(io(dir))?;
        let name = e.file_name();
        let name = name.to_string_lossy();
        if let Some(n) = name
            .strip_prefix("segment-")
            .and_then(|s| s.strip_suffix(".log"))
            .and_then(|s| s.parse::<u64>().ok())
        {
            out.push((n, e.path()));
        }
    }
    out.sort();
    Ok(out)
}

impl ReplayLog {
    /// Opens (or creates) the log in `dir`, calling `each` with every stored batch in order, and
    /// truncates an interrupted last record.
    pub fn open(
        dir: &Path,
        opts: LogOptions,
        mut each: impl FnMut(pb::TransitionBatch),
    ) -> Result<Self, LogError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let segs = segments(dir)?;
        let mut seen = HashMap::new();
        let mut records = 0;
        let last = segs.len().saturating_sub(1);
        let mut tail: Option<(u64, PathBuf, u64)> = None;
        for (k, (index, path)) in segs.iter().enumerate() {
            let mut bytes = Vec::new();
            File::open(path)
                .and_then(|mut f| f.read_to_end(&mut bytes))
                .map_err(io(path))?;
            let mut at = 0usize;
            let good_end = loop {
                if at == bytes.len() {
                    break at;
                }
                let damaged = |why: &str| LogError::Damaged {
                    path: path.clone(),
                    offset: at as u64,
                    why: why.into(),
                };
                let rest = &bytes[at..];
                let parsed = (rest.len() >= 8)
                    .then(|| {
                        let len = u32::from_le_bytes(rest[0..4].try_into().expect("4 bytes"));
                        let crc = u32::from_le_bytes(rest[4..8].try_into().expect("4 bytes"));
                        (len as usize, crc)
                    })
                    // A record is never empty (a batch has an actor id): zeros are no record.
                    .filter(|(len, _)| *len > 0 && rest.len() >= 8 + len)
                    .filter(|(len, crc)| crc32fast::hash(&rest[8..8 + len]) == *crc);
                let Some((len, crc)) = parsed else {
                    if k == last && valid_record_after(&bytes, at).is_none() {
                        // A write the crash interrupted (nothing valid after it): never
                        // acknowledged.
                        break at;
                    }
                    return Err(damaged(if k == last {
                        "a record fails its checksum and valid records follow it (damage, not an interrupted write)"
                    } else {
                        "a record is cut short or fails its checksum"
                    }));
                };
                let batch = pb::TransitionBatch::decode(&rest[8..8 + len])
                    .map_err(|e| damaged(&format!("undecodable record: {e}")))?;
                seen.insert(key_of(&batch), crc);
                records += 1;
                each(batch);
                at += 8 + len;
            };
            if k == last {
                tail = Some((*index, path.clone(), good_end as u64));
            }
        }
        let (index, path, len) = match tail {
            Some((i, p, good)) => {
                let f = OpenOptions::new().write(true).open(&p).map_err(io(&p))?;
                f.set_len(good).map_err(io(&p))?;
                f.sync_all().map_err(io(&p))?;
                (i, p, good)
            }
            None => (1, segment_path(dir, 1), 0),
        };
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        if len == 0 {
            sync_dir(dir)?;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            opts,
            file,
            path,
            index,
            len,
            seen,
            records,
            failed: None,
        })
    }

    /// Records in the log.
    pub fn records(&self) -> u64 {
        self.records
    }

    /// Whether this actor's batch (of its incarnation `incarnation`) is in the log.
    pub fn contains(&self, actor: &str, incarnation: u64, sequence: u64) -> bool {
        self.seen
            .contains_key(&(actor.to_string(), incarnation, sequence))
    }

    /// Writes the batches not yet in the log and makes them durable with one `fsync`; one answer
    /// per batch, in order. A batch repeated within `batches` is written once.
    pub fn append(&mut self, batches: &[pb::TransitionBatch]) -> Result<Vec<Appended>, LogError> {
        if let Some(why) = &self.failed {
            return Err(LogError::Io {
                path: self.path.clone(),
                source: std::io::Error::other(format!("an earlier write failed: {why}")),
            });
        }
        let r = self.append_inner(batches);
        if let Err(e) = &r {
            self.failed = Some(e.to_string());
        }
        r
    }

    fn append_inner(&mut self, batches: &[pb::TransitionBatch]) -> Result<Vec<Appended>, LogError> {
        let mut out = Vec::with_capacity(batches.len());
        let mut buf = Vec::new();
        // Keys become "seen" only once their write is durable.
        let mut new_keys: HashMap<Key, u32> = HashMap::new();
        for b in batches {
            let key = key_of(b);
            if let Some(&had) = self.seen.get(&key).or_else(|| new_keys.get(&key)) {
                let crc = crc32fast::hash(&b.encode_to_vec());
                out.push(if crc == had {
                    Appended::Duplicate
                } else {
                    Appended::Reused
                });
                continue;
            }
            let len = b.encoded_len();
            if self.len > 0 && self.len + 8 + len as u64 > self.opts.segment_bytes {
                self.flush(&mut buf)?;
                self.rotate()?;
            }
            // Header, then the message encoded in place; the checksum is filled in after.
            let at = buf.len();
            buf.reserve(8 + len);
            buf.extend_from_slice(&(len as u32).to_le_bytes());
            buf.extend_from_slice(&[0; 4]);
            b.encode(&mut buf).expect("the buffer grows as needed");
            let crc = crc32fast::hash(&buf[at + 8..]);
            buf[at + 4..at + 8].copy_from_slice(&crc.to_le_bytes());
            self.len += 8 + len as u64;
            new_keys.insert(key, crc);
            out.push(Appended::New);
        }
        self.flush(&mut buf)?;
        if !new_keys.is_empty() && self.opts.sync {
            self.file.sync_data().map_err(io(&self.path))?;
        }
        self.records += new_keys.len() as u64;
        self.seen.extend(new_keys);
        Ok(out)
    }

    fn flush(&mut self, buf: &mut Vec<u8>) -> Result<(), LogError> {
        if !buf.is_empty() {
            self.file.write_all(buf).map_err(io(&self.path))?;
            buf.clear();
        }
        Ok(())
    }

    fn rotate(&mut self) -> Result<(), LogError> {
        if self.opts.sync {
            self.file.sync_data().map_err(io(&self.path))?;
        }
        self.index += 1;
        self.path = segment_path(&self.dir, self.index);
        self.file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .map_err(io(&self.path))?;
        self.len = 0;
        if self.opts.sync {
            sync_dir(&self.dir)?;
        }
        Ok(())
    }
}

/// The offset of a whole record (length, checksum and a decodable batch with an actor id) that
/// starts after the bad one at `bad`, if any: first where the bad record's own length says the
/// next one starts (damage inside a payload), then at every later offset whose payload opens as
/// a batch does (field 1, the actor id). An interrupted write leaves nothing valid after it.
fn valid_record_after(bytes: &[u8], bad: usize) -> Option<usize> {
    let whole = |at: usize| -> bool {
        let rest = &bytes[at..];
        if rest.len() < 9 || rest[8] != 0x0a {
            return false;
        }
        let len = u32::from_le_bytes(rest[0..4].try_into().expect("4 bytes")) as usize;
        let crc = u32::from_le_bytes(rest[4..8].try_into().expect("4 bytes"));
        // No record is larger than a gRPC message could carry: a longer length is noise, and
        // checking it would hash up to the whole segment at every such offset.
        len > 0
            && len <= hexgait_proto::wire::MAX_MESSAGE_BYTES
            && rest.len() >= 8 + len
            && crc32fast::hash(&rest[8..8 + len]) == crc
            && pb::TransitionBatch::decode(&rest[8..8 + len]).is_ok_and(|b| !b.actor_id.is_empty())
    };
    let claimed = bytes
        .get(bad..bad + 4)
        .map(|h| bad + 8 + u32::from_le_bytes(h.try_into().expect("4 bytes")) as usize);
    if let Some(next) = claimed.filter(|n| *n < bytes.len()) {
        if whole(next) {
            return Some(next);
        }
    }
    (bad + 1..bytes.len().saturating_sub(8)).find(|&at| whole(at))
}

/// Makes a new file's directory entry durable.
fn sync_dir(dir: &Path) -> Result<(), LogError> {
    File::open(dir).and_then(|d| d.sync_all()).map_err(io(dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(actor: &str, seq: u64, n: usize) -> pb::TransitionBatch {
        pb::TransitionBatch {
            actor_id: actor.into(),
            sequence: seq,
            method: "hybrid-masac".into(),
            count: n as u32,
            obs: vec![7u8; n * 12].into(),
            ..Default::default()
        }
    }

    use crate::scratch;

    fn dir(name: &str) -> scratch::Scratch {
        scratch::Scratch::new(&format!("log-{name}"))
    }

    fn reopen(d: &Path, opts: LogOptions) -> (ReplayLog, Vec<(String, u64)>) {
        let mut got = Vec::new();
        let log = ReplayLog::open(d, opts, |b| got.push((b.actor_id, b.sequence))).unwrap();
        (log, got)
    }

    #[test]
    fn appended_batches_come_back_in_order_once_each_across_segments() {
        let d = dir("order");
        let opts = LogOptions {
            segment_bytes: 200,
            sync: true,
        };
        let (mut sut, got) = reopen(&d, opts.clone());
        assert!(got.is_empty());
        let r = sut
            .append(&[batch("a", 0, 5), batch("b", 0, 5), batch("a", 0, 5)])
            .unwrap();
        assert_eq!(r, vec![Appended::New, Appended::New, Appended::Duplicate]);
        for s in 1..6 {
            sut.append(&[batch("a", s, 5)]).unwrap();
        }
        assert_eq!(
            sut.append(&[batch("b", 0, 5)]).unwrap(),
            vec![Appended::Duplicate]
        );
        drop(sut);
        assert!(segments(&d).unwrap().len() > 1, "small segments rotate");
        let (sut, got) = reopen(&d, opts);
        let mut want = vec![("a".to_string(), 0), ("b".to_string(), 0)];
        want.extend((1..6).map(|s| ("a".to_string(), s)));
        assert_eq!(got, want);
        assert_eq!(sut.records(), 7);
        assert!(sut.contains("a", 0, 5) && !sut.contains("a", 0, 6));
    }

    #[test]
    fn a_key_used_again_for_other_content_is_reused_not_a_duplicate_even_after_reopening() {
        let d = dir("reused");
        let (mut sut, _) = reopen(&d, LogOptions::default());
        assert_eq!(
            sut.append(&[batch("a", 0, 4)]).unwrap(),
            vec![Appended::New]
        );
        // The same key with other transitions: in one call and across a reopen.
        assert_eq!(
            sut.append(&[batch("a", 1, 4), batch("a", 1, 5)]).unwrap(),
            vec![Appended::New, Appended::Reused]
        );
        drop(sut);
        let (mut sut, got) = reopen(&d, LogOptions::default());
        assert_eq!(got.len(), 2);
        assert_eq!(
            sut.append(&[batch("a", 0, 5), batch("a", 0, 4)]).unwrap(),
            vec![Appended::Reused, Appended::Duplicate]
        );
        assert_eq!(sut.records(), 2, "nothing written");
    }

    #[test]
    fn an_interrupted_last_record_is_truncated_and_the_rest_kept() {
        let d = dir("torn");
        let (mut sut, _) = reopen(&d, LogOptions::default());
        sut.append(&[batch("a", 0, 4), batch("a", 1, 4)]).unwrap();
        drop(sut);
        let (_, path) = segments(&d).unwrap().pop().unwrap();
        let full = std::fs::metadata(&path).unwrap().len();
        // A crash in the middle of the next write: half a record at the end.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        let p = batch("a", 2, 4).encode_to_vec();
        f.write_all(&(p.len() as u32).to_le_bytes()).unwrap();
        f.write_all(&[1, 2, 3]).unwrap();
        drop(f);
        let (mut sut, got) = reopen(&d, LogOptions::default());
        assert_eq!(got.len(), 2);
        assert_eq!(std::fs::metadata(&path).unwrap().len(), full);
        // The interrupted batch was never acknowledged: sent again, it is new.
        assert_eq!(
            sut.append(&[batch("a", 2, 4)]).unwrap(),
            vec![Appended::New]
        );
        drop(sut);
        assert_eq!(reopen(&d, LogOptions::default()).1.len(), 3);
    }

    #[test]
    fn zeros_at_the_end_are_no_records_and_are_truncated() {
        let d = dir("zeros");
        let (mut sut, _) = reopen(&d, LogOptions::default());
        sut.append(&[batch("a", 0, 4)]).unwrap();
        drop(sut);
        let (_, path) = segments(&d).unwrap().pop().unwrap();
        let full = std::fs::metadata(&path).unwrap().len();
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&[0u8; 64]).unwrap();
        drop(f);
        let (sut, got) = reopen(&d, LogOptions::default());
        assert_eq!(got.len(), 1);
        assert_eq!(sut.records(), 1);
        assert_eq!(std::fs::metadata(&path).unwrap().len(), full);
    }

    #[test]
    fn damage_inside_the_last_segment_with_records_after_it_is_an_error_not_a_truncation() {
        let d = dir("damaged-last");
        let (mut sut, _) = reopen(&d, LogOptions::default());
        for s in 0..10 {
            sut.append(&[batch("a", s, 3)]).unwrap();
        }
        drop(sut);
        let segs = segments(&d).unwrap();
        assert_eq!(segs.len(), 1, "all ten in one (the last) segment");
        let path = &segs[0].1;
        let mut bytes = std::fs::read(path).unwrap();
        // Where record k starts (sequence 0 encodes shorter than the others).
        let start = |k: u64| -> usize { (0..k).map(|i| 8 + batch("a", i, 3).encoded_len()).sum() };
        // Record 2 (the third): flip a byte of its payload.
        let at = start(2);
        bytes[at + 20] ^= 0xff;
        std::fs::write(path, &bytes).unwrap();
        let err = ReplayLog::open(&d, LogOptions::default(), |_| {}).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("segment-")
                && msg.contains(&format!("byte {at}"))
                && msg.contains("valid records follow"),
            "{msg}"
        );
        assert_eq!(
            std::fs::read(path).unwrap(),
            bytes,
            "nothing changed on disk"
        );
        // The same byte flipped in the last record is an interrupted write: truncated.
        let mut torn = std::fs::read(path).unwrap();
        torn[at + 20] ^= 0xff;
        let last = start(9);
        torn[last + 20] ^= 0xff;
        std::fs::write(path, &torn).unwrap();
        let (_, got) = reopen(&d, LogOptions::default());
        assert_eq!(got.len(), 9);
        assert_eq!(std::fs::metadata(path).unwrap().len(), last as u64);
    }

    #[test]
    fn damage_before_the_end_is_an_error_that_changes_nothing() {
        let d = dir("damaged");
        let opts = LogOptions {
            segment_bytes: 100,
            sync: true,
        };
        let (mut sut, _) = reopen(&d, opts.clone());
        for s in 0..4 {
            sut.append(&[batch("a", s, 5)]).unwrap();
        }
        drop(sut);
        let segs = segments(&d).unwrap();
        assert!(segs.len() >= 2);
        let first = &segs[0].1;
        let mut bytes = std::fs::read(first).unwrap();
        bytes[10] ^= 0xff;
        std::fs::write(first, &bytes).unwrap();
        let sizes: Vec<u64> = segs
            .iter()
            .map(|(_, p)| std::fs::metadata(p).unwrap().len())
            .collect();
        let err = ReplayLog::open(&d, opts, |_| {}).unwrap_err();
        assert!(err.to_string().contains("damaged"), "{err}");
        let after: Vec<u64> = segs
            .iter()
            .map(|(_, p)| std::fs::metadata(p).unwrap().len())
            .collect();
        assert_eq!(sizes, after);
    }
}
