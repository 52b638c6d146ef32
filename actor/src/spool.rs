//! The spool: each batch written to disk (atomically, fsync) before it is sent, kept until the learner acknowledges it, read back by a restarted actor.

use super::*;
use hexgait_agents::durable;

fn spool_err(path: &Path) -> impl FnOnce(std::io::Error) -> ActorError + '_ {
    move |source| ActorError::Spool {
        path: path.to_path_buf(),
        source,
    }
}

/// A durable write of the spool that failed ([`hexgait_agents::durable`]), as the actor's error.
fn written(e: durable::WriteError) -> ActorError {
    ActorError::Spool {
        path: e.path,
        source: e.source,
    }
}

/// The spool's subfolder for batch files that cannot be read (kept, never sent).
pub const DAMAGED_DIR: &str = "damaged";

/// The batches written and not yet acknowledged, on disk and in memory.
#[derive(Debug)]
pub struct Spool {
    dir: PathBuf,
    pending: BTreeMap<u64, pb::TransitionBatch>,
    next: u64,
    incarnation: u64,
}

/// A new spool's incarnation: from the clock and the process, never 0 (0 is "not said").
fn new_incarnation() -> u64 {
    hexgait_agents::checkpoint::clock_id().max(1)
}

impl Spool {
    /// Opens `dir`, reading the batches a previous run left.
    pub fn open(dir: &Path) -> Result<Self, ActorError> {
        std::fs::create_dir_all(dir).map_err(spool_err(dir))?;
        let mut pending = BTreeMap::new();
        // A missing `next` is a new spool; an unreadable one must not restart the numbering
        // (the learner would take the new batches for duplicates).
        let next_path = dir.join("next");
        let mut next = match std::fs::read_to_string(&next_path) {
            Ok(t) => t.trim().parse::<u64>().map_err(|e| ActorError::Spool {
                path: next_path.clone(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
            Err(e) => return Err(spool_err(&next_path)(e)),
        };
        for e in std::fs::read_dir(dir).map_err(spool_err(dir))? {
            let e = e.map_err(spool_err(dir))?;
            let name = e.file_name().to_string_lossy().to_string();
            let Some(seq) = name
                .strip_prefix("batch-")
                .and_then(|s| s.strip_suffix(".pb"))
                .and_then(|s| s.parse::<u64>().ok())
            else {
                continue;
            };
            let bytes = std::fs::read(e.path()).map_err(spool_err(&e.path()))?;
            // Its number is taken either way: a new batch under it would be other content under
            // a sequence the learner may have seen.
            next = next.max(seq + 1);
            match pb::TransitionBatch::decode(bytes.as_slice()) {
                Ok(b) if b.sequence == seq => {
                    pending.insert(seq, b);
                }
                // A file cut short by a crash before its rename cannot be here (renamed only
                // when complete); anything else unreadable is moved aside, kept for whoever
                // wants to look, and not read again at every start.
                _ => {
                    let aside = dir.join(DAMAGED_DIR);
                    std::fs::create_dir_all(&aside).map_err(spool_err(&aside))?;
                    let to = aside.join(&name);
                    std::fs::rename(e.path(), &to).map_err(spool_err(&e.path()))?;
                    tracing::warn!(
                        "spool file {} is unreadable; moved to {} and not sent",
                        e.path().display(),
                        to.display()
                    );
                }
            }
        }
        // Batches moved aside keep their numbers taken.
        if let Ok(aside) = std::fs::read_dir(dir.join(DAMAGED_DIR)) {
            for e in aside.flatten() {
                let name = e.file_name().to_string_lossy().to_string();
                if let Some(seq) = name
                    .strip_prefix("batch-")
                    .and_then(|s| s.strip_suffix(".pb"))
                    .and_then(|s| s.parse::<u64>().ok())
                {
                    next = next.max(seq + 1);
                }
            }
        }
        // The incarnation: a new spool draws one (so an actor whose spool was lost does not
        // reuse the numbers of its previous life); a spool from before incarnations keeps 0.
        let inc_path = dir.join("incarnation");
        let incarnation = match std::fs::read_to_string(&inc_path) {
            Ok(t) => t.trim().parse::<u64>().map_err(|e| ActorError::Spool {
                path: inc_path.clone(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                if next == 0 && pending.is_empty() {
                    let n = new_incarnation();
                    durable::write_atomic(&inc_path, n.to_string().as_bytes()).map_err(written)?;
                    n
                } else {
                    0
                }
            }
            Err(e) => return Err(spool_err(&inc_path)(e)),
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            pending,
            next,
            incarnation,
        })
    }

    /// The spool's incarnation (0: a spool from before incarnations).
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// The next sequence number.
    pub fn next_sequence(&self) -> u64 {
        self.next
    }

    /// Batches waiting.
    pub fn len(&self) -> usize {
        self.pending.len()
    }

    /// Whether nothing waits.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// Writes a sealed batch (its sequence is the next one) durably.
    pub fn add(&mut self, b: pb::TransitionBatch) -> Result<(), ActorError> {
        let seq = b.sequence;
        let path = self.dir.join(format!("batch-{seq:016}.pb"));
        durable::replace_file(&path, &b.encode_to_vec()).map_err(written)?;
        self.next = seq + 1;
        let next = self.dir.join("next");
        durable::replace_file(&next, self.next.to_string().as_bytes()).map_err(written)?;
        // Both names durable with one `fsync` of the folder.
        durable::sync_dir(&self.dir).map_err(written)?;
        self.pending.insert(seq, b);
        Ok(())
    }

    /// Drops an acknowledged batch.
    pub fn acknowledged(&mut self, seq: u64) -> Result<(), ActorError> {
        if self.pending.remove(&seq).is_some() {
            let path = self.dir.join(format!("batch-{seq:016}.pb"));
            std::fs::remove_file(&path).map_err(spool_err(&path))?;
        }
        Ok(())
    }

    /// The waiting batches in order.
    pub fn batches(&self) -> impl Iterator<Item = &pb::TransitionBatch> {
        self.pending.values()
    }
}
