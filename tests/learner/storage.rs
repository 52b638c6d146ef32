//! The run folder and the replay log: one learner a folder, a clean stop nobody watches, old
//! segments removed once checkpointed, a full disk refused clearly and survived.

use super::*;

#[test]
fn a_second_learner_on_the_same_out_is_refused_and_the_first_goes_on() {
    let d = root("two-on-one-out");
    let mut first = Learner::start(&d, false, &[]);
    // The second, on the same folder (with --resume, so it is not refused for a run that is
    // there already): told the folder is in use, and it changes nothing.
    let o = common::learner_command(&d, "127.0.0.1:0", true, &[])
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("is in use by another learner") && err.contains(".learner.lock"),
        "{err}"
    );
    assert!(first.alive(), "the first learner is untouched");
    rt().block_on(async {
        let mut c = client(&first.addr).await;
        let (acks, err) = push(&mut c, vec![batch("a", 0, 10)]).await;
        assert!(err.is_none() && acks.len() == 1, "{err:?}");
    });
    // Once the first is gone (however it ends), the folder is free again.
    first.kill9();
    let mut again = Learner::start(&d, true, &[]);
    assert!(again.alive());
}

#[test]
fn a_learner_whose_output_nobody_reads_stops_cleanly_on_sigterm() {
    // As when the `hexgait up` that started it was killed: its stdout and stderr are pipes with
    // no reader. The lines it writes then are dropped; it must not die of a panic.
    let d = root("closed-output");
    let mut child = common::learner_command(&d, "127.0.0.1:0", false, &[])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Reading its address takes stdout and drops it: both pipes are now closed.
    let _addr = common::listening_address(&mut child);
    drop(child.stderr.take());
    std::thread::sleep(std::time::Duration::from_secs(2));
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}: not a clean stop");
    // It saved its checkpoint on the way out.
    assert!(d.join("run").join("checkpoint.json").exists());
}

#[test]
fn a_scratch_folder_is_removed_after_a_passing_test_and_kept_after_a_failing_one() {
    let passed = common::Scratch::new("scratch-pass");
    let path = passed.to_path_buf();
    std::fs::write(path.join("f"), b"x").unwrap();
    drop(passed);
    assert!(!path.exists(), "{} is left behind", path.display());
    let kept = std::panic::catch_unwind(|| {
        let failing = common::Scratch::new("scratch-fail");
        let path = failing.to_path_buf();
        std::panic::panic_any(path);
    })
    .unwrap_err()
    .downcast::<std::path::PathBuf>()
    .unwrap();
    assert!(kept.exists(), "{} was removed", kept.display());
    std::fs::remove_dir_all(*kept).unwrap();
}

/// A run folder whose agent.json has a replay buffer of `buffer` transitions and checkpoints
/// every half second.
fn small_buffer_root(name: &str, buffer: usize) -> common::Scratch {
    let d = common::Scratch::new(&format!("learner-{name}"));
    std::fs::write(
        d.join("agent.json"),
        format!(
            r#"{{"sac": {{"hidden": 16, "features": 8, "attention": 4, "batch_size": 32}},
                "train": {{"envs": 2, "warmup": 64, "update_ratio": 0.05, "buffer_size": {buffer},
                          "torch_threads": 1, "tfm_threads": 1, "checkpoint_secs": 0.5}}}}"#
        ),
    )
    .unwrap();
    d
}

fn segment_files(run: &Path) -> usize {
    std::fs::read_dir(run.join("replay"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with("segment-")
        })
        .count()
}

#[test]
fn old_log_segments_are_removed_once_checkpointed_and_a_resume_after_kill_9_counts_the_same() {
    let dir = small_buffer_root("retention", 200);
    let run = dir.join("run");
    // Segments of about two 10-transition batches each.
    let mut learner = Learner::start(&dir, false, &["--log-segment-bytes", "20000"]);
    let before = rt().block_on(async {
        let mut c = client(&learner.addr).await;
        for s in 0..60 {
            let (acks, err) = push(&mut c, vec![batch("a", s, 10)]).await;
            assert!(err.is_none() && acks.len() == 1, "{err:?}");
        }
        // A checkpoint after the last batch, then the writer's retention.
        let t0 = std::time::Instant::now();
        loop {
            let s = status(&mut c).await;
            if s.replay_log_records_retired >= 30 && segment_files(&run) <= 25 {
                break s;
            }
            assert!(
                t0.elapsed().as_secs() < 30,
                "no retention: {} records retired, {} segments",
                s.replay_log_records_retired,
                segment_files(&run)
            );
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
    });
    assert_eq!(before.transitions_received, 600);
    assert_eq!(before.replay_size, 200);
    // The log holds what the buffer needs (200 transitions, 20 records) and not the whole run.
    let kept = 60 - before.replay_log_records_retired;
    assert!((20..=40).contains(&kept), "{kept} records kept");
    rt().block_on(async {
        // A batch of a removed segment sent again is still a duplicate.
        let mut c = client(&learner.addr).await;
        let (acks, _) = push(&mut c, vec![batch("a", 0, 10)]).await;
        assert!(acks[0].duplicate, "{acks:?}");
    });
    learner.kill9();
    let learner = Learner::start(&dir, true, &["--log-segment-bytes", "20000"]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let s = status_at(&mut c, 200).await;
        assert_eq!(
            s.replay_size, 200,
            "the buffer refilled from the kept segments"
        );
        assert_eq!(
            s.transitions_received, 600,
            "the counters match the whole run"
        );
        assert_eq!(s.episodes, before.episodes);
        let (acks, _) = push(&mut c, vec![batch("a", 1, 10), batch("a", 60, 10)]).await;
        assert!(acks[0].duplicate && !acks[1].duplicate, "{acks:?}");
    });
}

/// A small tmpfs mounted on a folder while it lives (unmounted when dropped).
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    fn mount(at: &Path, size: &str) -> Self {
        std::fs::create_dir_all(at).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "this test mounts a small tmpfs as the run folder and needs root (CAP_SYS_ADMIN): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self(at.to_path_buf())
    }

    /// Fills the disk: a file written until it has no room left.
    fn fill(&self) -> std::path::PathBuf {
        use std::io::Write;
        let path = self.0.join("filler");
        let mut f = std::fs::File::create(&path).unwrap();
        let chunk = vec![1u8; 4096];
        while f.write_all(&chunk).is_ok() {}
        path
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_refuses_batches_with_a_clear_status_keeps_the_checkpoint_and_takes_them_once_there_is_room(
) {
    let dir = small_buffer_root("full-disk", 100_000);
    let run = dir.join("run");
    let disk = SmallDisk::mount(&run, "16m");
    let mut learner = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let (acks, err) = push(&mut c, vec![batch("a", 0, 50)]).await;
        assert!(err.is_none() && !acks[0].duplicate, "{err:?}");
        let filler = disk.fill();
        let (acks, err) = push(&mut c, vec![batch("a", 1, 50)]).await;
        let err = err.expect("refused while the disk is full");
        assert!(acks.is_empty());
        assert_eq!(err.code(), Code::Unavailable, "{err:?}");
        assert!(err.message().contains("space"), "{}", err.message());
        // Status says why, and the checkpoint on disk stays loadable meanwhile.
        let t0 = std::time::Instant::now();
        loop {
            let s = status(&mut c).await;
            if s.storage_error.contains("replay log") && s.storage_error.contains("checkpoint") {
                break;
            }
            assert!(t0.elapsed().as_secs() < 20, "status: {:?}", s.storage_error);
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        let meta = hexgait_agents::checkpoint::read_checkpoint_meta(&run).unwrap();
        assert!(run.join(&meta.weights).exists());
        assert_eq!(status(&mut c).await.transitions_received, 50);
        // Room again: the same batch is taken, and Status clears.
        std::fs::remove_file(filler).unwrap();
        let (acks, err) = push(&mut c, vec![batch("a", 1, 50)]).await;
        assert!(err.is_none() && !acks[0].duplicate, "{err:?}");
        let t0 = std::time::Instant::now();
        while !status(&mut c).await.storage_error.is_empty() {
            assert!(t0.elapsed().as_secs() < 20, "the error stays");
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        assert_eq!(status(&mut c).await.transitions_received, 100);
    });
    assert!(learner.alive());
    learner.kill9();
    let learner = Learner::start(&dir, true, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let s = status_at(&mut c, 100).await;
        assert_eq!((s.replay_size, s.transitions_received), (100, 100));
    });
    drop(learner);
    drop(disk);
}
