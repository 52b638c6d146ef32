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
//! - **Retention** ([`ReplayLog::retire`]): a segment is removed once (a) the newest durable
//!   checkpoint counts all its records and (b) the segments after it hold at least the replay
//!   buffer's capacity of transitions, so a resume refills the same buffer and counts only what
//!   the checkpoint does not. Before any segment goes, `retired.json` records what went: the
//!   last segment index removed, the records and transitions removed (so record indices keep
//!   their meaning), and the removed batches' keys as sequence ranges per (actor, incarnation),
//!   so an old batch sent again is still a duplicate. A crash between writing that file and
//!   removing the segments is finished at [`ReplayLog::open`]. The disk a run uses is therefore
//!   about the buffer's capacity, one segment and what arrived since the last checkpoint, plus
//!   the ranges (a few bytes per actor incarnation and gap).
//! - **A write that fails** (a full disk) is undone: the segment is cut back to where the append
//!   began and synced, and [`LogError::NotWritten`] says nothing of it was stored; later appends
//!   may succeed (once there is room). A failed `fsync` leaves the file's state unknown: every
//!   later append then fails too.

use std::collections::{HashMap, HashSet};
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use prost::Message;
use serde::{Deserialize, Serialize};

use hexgait_proto::v1 as pb;

/// Settings of the log.
#[derive(Debug, Clone)]
pub struct LogOptions {
    /// Size at which a segment is closed [bytes]: the append that finds the segment this large
    /// opens a new one first.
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
    /// A write failed and was undone: nothing of this append is in the log, which is as it was
    /// before it (later appends may succeed, e.g. once a full disk has room again).
    #[error("{path}: {source}; nothing of these batches was stored")]
    NotWritten {
        /// The segment.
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
    /// The same actor and sequence are already in the log with the same content (or in a
    /// retired segment, whose content is no longer kept); nothing written.
    Duplicate,
    /// The same actor and sequence are in the log with other content (a sequence number used
    /// twice: a second process with the same id, or a spool lost); nothing written.
    Reused,
}

/// One segment on disk.
#[derive(Debug, Clone)]
struct Segment {
    index: u64,
    path: PathBuf,
    records: u64,
    transitions: u64,
    bytes: u64,
}

/// The file of what retention removed.
pub const RETIRED_FILE: &str = "retired.json";

/// What retention has removed, as `retired.json` holds it.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct RetiredFile {
    /// Every segment up to this index is gone.
    through_segment: u64,
    /// Records removed (the first live record's index).
    records: u64,
    /// Transitions removed.
    transitions: u64,
    /// The removed batches' keys.
    keys: Vec<RetiredKeys>,
}

/// One actor incarnation's retired sequences, as inclusive ranges in order.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RetiredKeys {
    actor: String,
    incarnation: u64,
    ranges: Vec<(u64, u64)>,
}

/// Sorted, merged, inclusive ranges of sequence numbers.
#[derive(Debug, Clone, Default)]
struct Ranges(Vec<(u64, u64)>);

impl Ranges {
    fn contains(&self, s: u64) -> bool {
        let i = self.0.partition_point(|r| r.1 < s);
        self.0.get(i).is_some_and(|r| r.0 <= s)
    }

    fn insert(&mut self, s: u64) {
        if self.contains(s) {
            return;
        }
        let i = self.0.partition_point(|r| r.1 < s);
        let joins_left = i > 0 && self.0[i - 1].1 + 1 == s;
        let joins_right = i < self.0.len() && s + 1 == self.0[i].0;
        match (joins_left, joins_right) {
            (true, true) => {
                self.0[i - 1].1 = self.0[i].1;
                self.0.remove(i);
            }
            (true, false) => self.0[i - 1].1 = s,
            (false, true) => self.0[i].0 = s,
            (false, false) => self.0.insert(i, (s, s)),
        }
    }
}

/// What one [`ReplayLog::retire`] removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RetiredNow {
    /// Segments removed.
    pub segments: u64,
    /// Records removed.
    pub records: u64,
    /// Transitions removed.
    pub transitions: u64,
}

/// The log, open for appending.
#[derive(Debug)]
pub struct ReplayLog {
    dir: PathBuf,
    opts: LogOptions,
    file: File,
    /// The live segments, oldest first; the last is the one appended to.
    live: Vec<Segment>,
    /// Every live record's key, with its payload's CRC-32 and its segment's index.
    seen: HashMap<Key, (u32, u64)>,
    /// Retired segments' keys, per (actor, incarnation).
    retired_keys: HashMap<(String, u64), Ranges>,
    retired: RetiredFile,
    /// Set by the first failed `fsync`: the file's state is unknown, so every later append
    /// fails too (nothing may be acknowledged after a write that may not have reached the disk).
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

fn read_retired(dir: &Path) -> Result<RetiredFile, LogError> {
    let path = dir.join(RETIRED_FILE);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| LogError::Damaged {
            path,
            offset: 0,
            why: format!("unreadable: {e}"),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(RetiredFile::default()),
        Err(e) => Err(LogError::Io { path, source: e }),
    }
}

impl ReplayLog {
    /// Opens (or creates) the log in `dir`, calling `each` with every stored batch in order and
    /// its record index (counted from the log's first record ever, retired ones included), and
    /// truncates an interrupted last record.
    pub fn open(
        dir: &Path,
        opts: LogOptions,
        mut each: impl FnMut(u64, pb::TransitionBatch),
    ) -> Result<Self, LogError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let retired = read_retired(dir)?;
        let mut retired_keys: HashMap<(String, u64), Ranges> = HashMap::new();
        for k in &retired.keys {
            retired_keys.insert((k.actor.clone(), k.incarnation), Ranges(k.ranges.clone()));
        }
        let mut segs = segments(dir)?;
        // A retirement a crash interrupted: `retired.json` was written, so these are gone.
        let (gone, kept): (Vec<_>, Vec<_>) = segs
            .drain(..)
            .partition(|(i, _)| *i <= retired.through_segment);
        if !gone.is_empty() {
            for (_, p) in &gone {
                std::fs::remove_file(p).map_err(io(p))?;
            }
            sync_dir(dir)?;
        }
        let segs = kept;
        let mut seen = HashMap::new();
        let mut record = retired.records;
        let last = segs.len().saturating_sub(1);
        let mut live = Vec::with_capacity(segs.len());
        for (k, (index, path)) in segs.iter().enumerate() {
            let mut bytes = Vec::new();
            File::open(path)
                .and_then(|mut f| f.read_to_end(&mut bytes))
                .map_err(io(path))?;
            let mut seg = Segment {
                index: *index,
                path: path.clone(),
                records: 0,
                transitions: 0,
                bytes: 0,
            };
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
                seen.insert(key_of(&batch), (crc, *index));
                seg.records += 1;
                seg.transitions += u64::from(batch.count);
                each(record, batch);
                record += 1;
                at += 8 + len;
            };
            if k == last {
                let f = OpenOptions::new()
                    .write(true)
                    .open(path)
                    .map_err(io(path))?;
                f.set_len(good_end as u64).map_err(io(path))?;
                f.sync_all().map_err(io(path))?;
            }
            seg.bytes = good_end as u64;
            live.push(seg);
        }
        if live.is_empty() {
            let index = retired.through_segment + 1;
            live.push(Segment {
                index,
                path: segment_path(dir, index),
                records: 0,
                transitions: 0,
                bytes: 0,
            });
        }
        let cur = live.last().expect("one live segment").clone();
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&cur.path)
            .map_err(io(&cur.path))?;
        if cur.bytes == 0 {
            sync_dir(dir)?;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            opts,
            file,
            live,
            seen,
            retired_keys,
            retired,
            failed: None,
        })
    }

    /// Records in the log since it began, the retired ones included (the next record's index).
    pub fn records(&self) -> u64 {
        self.retired.records + self.live.iter().map(|s| s.records).sum::<u64>()
    }

    /// Records retention has removed (the first live record's index).
    pub fn retired_records(&self) -> u64 {
        self.retired.records
    }

    /// Bytes of the live segments.
    pub fn bytes(&self) -> u64 {
        self.live.iter().map(|s| s.bytes).sum()
    }

    /// Segments on disk.
    pub fn segment_count(&self) -> usize {
        self.live.len()
    }

    /// Whether this actor's batch (of its incarnation `incarnation`) is in the log (or was, in
    /// a retired segment).
    pub fn contains(&self, actor: &str, incarnation: u64, sequence: u64) -> bool {
        self.seen
            .contains_key(&(actor.to_string(), incarnation, sequence))
            || self.retired_contains(actor, incarnation, sequence)
    }

    fn retired_contains(&self, actor: &str, incarnation: u64, sequence: u64) -> bool {
        self.retired_keys
            .get(&(actor.to_string(), incarnation))
            .is_some_and(|r| r.contains(sequence))
    }

    fn current(&mut self) -> &mut Segment {
        self.live.last_mut().expect("one live segment")
    }

    /// Writes the batches not yet in the log and makes them durable with one `fsync`; one answer
    /// per batch, in order. A batch repeated within `batches` is written once. A write that
    /// fails is undone ([`LogError::NotWritten`]); a failed `fsync` fails this and every later
    /// append.
    pub fn append(&mut self, batches: &[pb::TransitionBatch]) -> Result<Vec<Appended>, LogError> {
        if let Some(why) = &self.failed {
            return Err(LogError::Io {
                path: self.live.last().expect("one live segment").path.clone(),
                source: std::io::Error::other(format!("an earlier write failed: {why}")),
            });
        }
        let r = self.append_inner(batches);
        if let Err(e @ LogError::Io { .. }) = &r {
            self.failed = Some(e.to_string());
        }
        r
    }

    fn append_inner(&mut self, batches: &[pb::TransitionBatch]) -> Result<Vec<Appended>, LogError> {
        let mut out = Vec::with_capacity(batches.len());
        let mut buf = Vec::new();
        // Keys become "seen" only once their write is durable.
        let mut new_keys: HashMap<Key, u32> = HashMap::new();
        let mut transitions = 0u64;
        for b in batches {
            let key = key_of(b);
            if let Some(had) = self
                .seen
                .get(&key)
                .map(|s| s.0)
                .or_else(|| new_keys.get(&key).copied())
            {
                let crc = crc32fast::hash(&b.encode_to_vec());
                out.push(if crc == had {
                    Appended::Duplicate
                } else {
                    Appended::Reused
                });
                continue;
            }
            if self.retired_contains(&key.0, key.1, key.2) {
                out.push(Appended::Duplicate);
                continue;
            }
            let len = b.encoded_len();
            // Header, then the message encoded in place; the checksum is filled in after.
            let at = buf.len();
            buf.reserve(8 + len);
            buf.extend_from_slice(&(len as u32).to_le_bytes());
            buf.extend_from_slice(&[0; 4]);
            b.encode(&mut buf).expect("the buffer grows as needed");
            let crc = crc32fast::hash(&buf[at + 8..]);
            buf[at + 4..at + 8].copy_from_slice(&crc.to_le_bytes());
            new_keys.insert(key, crc);
            transitions += u64::from(b.count);
            out.push(Appended::New);
        }
        if buf.is_empty() {
            return Ok(out);
        }
        if self
            .live
            .last()
            .is_some_and(|s| s.bytes >= self.opts.segment_bytes)
        {
            self.rotate()?;
        }
        let start = self.live.last().expect("one live segment").bytes;
        if let Err(e) = self.file.write_all(&buf) {
            // Cut back to where this append began, so the log is as it was.
            let path = self.live.last().expect("one live segment").path.clone();
            return match self
                .file
                .set_len(start)
                .and_then(|()| self.file.sync_data())
            {
                Ok(()) => Err(LogError::NotWritten { path, source: e }),
                Err(undo) => Err(LogError::Io {
                    path,
                    source: std::io::Error::other(format!(
                        "{e}, and cutting the segment back failed: {undo}"
                    )),
                }),
            };
        }
        if self.opts.sync {
            let path = self.live.last().expect("one live segment").path.clone();
            self.file.sync_data().map_err(io(&path))?;
        }
        let index = {
            let seg = self.current();
            seg.bytes += buf.len() as u64;
            seg.records += new_keys.len() as u64;
            seg.transitions += transitions;
            seg.index
        };
        self.seen
            .extend(new_keys.into_iter().map(|(k, crc)| (k, (crc, index))));
        Ok(out)
    }

    /// Opens the next segment (nothing is written by a failed one).
    fn rotate(&mut self) -> Result<(), LogError> {
        let index = self.live.last().expect("one live segment").index + 1;
        let path = segment_path(&self.dir, index);
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|source| LogError::NotWritten {
                path: path.clone(),
                source,
            })?;
        if self.opts.sync {
            let old = self.live.last().expect("one live segment").path.clone();
            self.file.sync_data().map_err(io(&old))?;
            sync_dir(&self.dir)?;
        }
        self.file = file;
        self.live.push(Segment {
            index,
            path,
            records: 0,
            transitions: 0,
            bytes: 0,
        });
        Ok(())
    }

    /// Removes the oldest segments no longer needed: each whose records all come before
    /// `counted` (what a durable checkpoint counts) while the segments after it still hold
    /// `keep_transitions` (the replay buffer's capacity). The segment appended to stays.
    /// `retired.json` is made durable before anything is removed.
    pub fn retire(&mut self, counted: u64, keep_transitions: u64) -> Result<RetiredNow, LogError> {
        let mut after: u64 = self.live.iter().map(|s| s.transitions).sum();
        let mut end = self.retired.records;
        let mut now = RetiredNow::default();
        for s in &self.live[..self.live.len() - 1] {
            if end + s.records > counted || after - s.transitions < keep_transitions {
                break;
            }
            end += s.records;
            after -= s.transitions;
            now.segments += 1;
            now.records += s.records;
            now.transitions += s.transitions;
        }
        if now.segments == 0 {
            return Ok(now);
        }
        let gone: Vec<Segment> = self.live[..now.segments as usize].to_vec();
        let gone_index: HashSet<u64> = gone.iter().map(|s| s.index).collect();
        let moving: Vec<Key> = self
            .seen
            .iter()
            .filter(|(_, (_, seg))| gone_index.contains(seg))
            .map(|(k, _)| k.clone())
            .collect();
        let mut keys = self.retired_keys.clone();
        for (actor, inc, seq) in &moving {
            keys.entry((actor.clone(), *inc)).or_default().insert(*seq);
        }
        let mut file = RetiredFile {
            through_segment: gone.last().expect("a segment").index,
            records: self.retired.records + now.records,
            transitions: self.retired.transitions + now.transitions,
            keys: keys
                .iter()
                .map(|((actor, incarnation), r)| RetiredKeys {
                    actor: actor.clone(),
                    incarnation: *incarnation,
                    ranges: r.0.clone(),
                })
                .collect(),
        };
        file.keys
            .sort_by(|a, b| (&a.actor, a.incarnation).cmp(&(&b.actor, b.incarnation)));
        let path = self.dir.join(RETIRED_FILE);
        let bytes = serde_json::to_vec(&file).expect("plain data serialises");
        write_atomic(&path, &bytes)?;
        // Durable: from here on the segments are gone, whatever happens (open finishes it).
        self.retired = file;
        self.retired_keys = keys;
        for k in &moving {
            self.seen.remove(k);
        }
        self.live.drain(..now.segments as usize);
        for s in &gone {
            if let Err(e) = std::fs::remove_file(&s.path) {
                tracing::warn!("{}: {e} (removed at the next start)", s.path.display());
            }
        }
        let _ = sync_dir(&self.dir);
        Ok(now)
    }
}

/// [`hexgait_agents::durable::write_atomic`], its error the log's.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), LogError> {
    hexgait_agents::durable::write_atomic(path, bytes).map_err(|e| LogError::Io {
        path: e.path,
        source: e.source,
    })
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

/// Makes a new file's directory entry durable ([`hexgait_agents::durable::sync_dir`]).
fn sync_dir(dir: &Path) -> Result<(), LogError> {
    hexgait_agents::durable::sync_dir(dir).map_err(|e| LogError::Io {
        path: e.path,
        source: e.source,
    })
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
        let log = ReplayLog::open(d, opts, |_, b| got.push((b.actor_id, b.sequence))).unwrap();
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
        let err = ReplayLog::open(&d, LogOptions::default(), |_, _| {}).unwrap_err();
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
        let err = ReplayLog::open(&d, opts, |_, _| {}).unwrap_err();
        assert!(err.to_string().contains("damaged"), "{err}");
        let after: Vec<u64> = segs
            .iter()
            .map(|(_, p)| std::fs::metadata(p).unwrap().len())
            .collect();
        assert_eq!(sizes, after);
    }

    #[test]
    fn sequence_ranges_merge_whatever_order_they_come_in() {
        let mut r = Ranges::default();
        for s in [5, 3, 4, 9, 1, 2, 8, 4] {
            r.insert(s);
        }
        assert_eq!(r.0, vec![(1, 5), (8, 9)]);
        assert!(r.contains(1) && r.contains(5) && r.contains(8) && !r.contains(6));
        assert!(!r.contains(0) && !r.contains(10));
        r.insert(7);
        r.insert(6);
        assert_eq!(r.0, vec![(1, 9)]);
    }

    /// A log of ten one-record segments, batches "a" 0..10 of 5 transitions.
    fn ten_segments(d: &Path) -> LogOptions {
        let opts = LogOptions {
            segment_bytes: 1,
            sync: true,
        };
        let (mut sut, _) = reopen(d, opts.clone());
        for s in 0..10 {
            sut.append(&[batch("a", s, 5)]).unwrap();
        }
        assert_eq!(sut.segment_count(), 10);
        opts
    }

    #[test]
    fn retired_segments_are_the_counted_ones_beyond_the_buffer_and_indices_keep_their_meaning() {
        let d = dir("retire");
        let opts = ten_segments(&d);
        let (mut sut, _) = reopen(&d, opts.clone());
        // The checkpoint counts 6 records; the buffer needs the newest 15 transitions.
        let now = sut.retire(6, 15).unwrap();
        assert_eq!(
            now,
            RetiredNow {
                segments: 6,
                records: 6,
                transitions: 30
            }
        );
        assert_eq!((sut.records(), sut.retired_records()), (10, 6));
        assert_eq!(segments(&d).unwrap().len(), 4);
        drop(sut);
        let mut indices = Vec::new();
        let mut sut =
            ReplayLog::open(&d, opts.clone(), |i, b| indices.push((i, b.sequence))).unwrap();
        assert_eq!(indices, vec![(6, 6), (7, 7), (8, 8), (9, 9)]);
        assert_eq!((sut.records(), sut.retired_records()), (10, 6));
        // A retired batch sent again is still known: a duplicate, not stored.
        assert!(sut.contains("a", 0, 2));
        assert_eq!(
            sut.append(&[batch("a", 2, 5), batch("a", 10, 5)]).unwrap(),
            vec![Appended::Duplicate, Appended::New]
        );
        // The buffer's newest 15 transitions stay whatever the checkpoint counts.
        assert_eq!(sut.retire(u64::MAX, 15).unwrap().segments, 2);
        assert_eq!(sut.retire(u64::MAX, 15).unwrap().segments, 0);
        assert_eq!(sut.records(), 11);
    }

    #[test]
    fn the_segment_appended_to_and_uncounted_records_are_never_retired() {
        let d = dir("retire-keep");
        let opts = ten_segments(&d);
        let (mut sut, _) = reopen(&d, opts);
        assert_eq!(sut.retire(0, 0).unwrap().segments, 0, "nothing counted");
        assert_eq!(sut.retire(u64::MAX, 0).unwrap().segments, 9);
        assert_eq!(sut.segment_count(), 1);
        assert_eq!(sut.records(), 10);
    }

    #[test]
    fn a_retirement_a_crash_interrupted_is_finished_when_the_log_opens() {
        let d = dir("retire-torn");
        let opts = ten_segments(&d);
        let segs = segments(&d).unwrap();
        let first = std::fs::read(&segs[0].1).unwrap();
        let (mut sut, _) = reopen(&d, opts.clone());
        sut.retire(3, 0).unwrap();
        drop(sut);
        // As if the crash came after retired.json and before the removal.
        std::fs::write(&segs[0].1, &first).unwrap();
        let mut indices = Vec::new();
        let sut = ReplayLog::open(&d, opts, |i, _| indices.push(i)).unwrap();
        assert_eq!(indices, (3..10).collect::<Vec<_>>());
        assert!(!segs[0].1.exists());
        assert_eq!(sut.records(), 10);
    }
}
