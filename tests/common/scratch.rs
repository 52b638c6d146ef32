//! Scratch folders of the tests, shared by the root crate's tests (`tests/common`), the agents
//! crate's (`agents/tests/common`) and the learner crate's unit tests (which include this file by
//! path): one copy.

use std::path::{Path, PathBuf};

/// A fresh, empty folder `TMP/hexgait-NAME-PID`, removed when it is dropped by a test that
/// passes and kept, its path printed, when the test fails (to be looked at). Declare it before
/// the processes that write into it, so that they are stopped first.
#[derive(Debug)]
pub struct Scratch(PathBuf);

impl Scratch {
    /// Creates the folder, emptying what an earlier run of the same process id left there.
    pub fn new(name: &str) -> Self {
        let d = std::env::temp_dir().join(format!("hexgait-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Self(d)
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("test failed: its files are kept in {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
