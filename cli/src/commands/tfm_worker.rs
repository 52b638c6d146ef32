//! `hexgait tfm-worker`: the TFM worker role, whose flags ([`WorkerArgs`]) and run are the worker
//! crate's (`hexgait_tfm_worker::cli`); here, how `hexgait up` and an actor pass them on.

use std::ffi::OsString;

use clap::{Args, FromArgMatches};
use hexgait_tfm_worker::cli::WorkerArgs;

use super::argv::{Argv, RoleArgs, ToArgv};

/// Worker `id` of `group`, its other flags at the worker's own defaults (as its parser has them).
pub fn worker_args(group: &str, id: u32) -> WorkerArgs {
    let cmd = WorkerArgs::augment_args(clap::Command::new("tfm-worker").no_binary_name(true));
    let parsed = cmd
        .try_get_matches_from(["--id".to_string(), id.to_string()])
        .and_then(|m| WorkerArgs::from_arg_matches(&m));
    WorkerArgs {
        group: group.to_string(),
        ..parsed.expect("a worker id is all that a worker needs")
    }
}

impl ToArgv for WorkerArgs {
    fn to_argv(&self) -> Vec<OsString> {
        let Self {
            group,
            id,
            max_models,
            spin_us,
            ipc_root,
            stats,
        } = self;
        Argv::default()
            .value("--group", group)
            .value("--id", id)
            .value("--max-models", max_models)
            .value("--spin-us", spin_us)
            .opt_path("--ipc-root", ipc_root.as_deref())
            .opt_path("--stats", stats.as_deref())
            .finish()
    }
}

impl RoleArgs for WorkerArgs {
    const SUBCOMMAND: &'static str = "tfm-worker";
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commands::argv::parse_back;

    #[test]
    fn the_worker_reads_back_its_flags() {
        let w = WorkerArgs {
            ipc_root: Some("/tmp/ipc".into()),
            stats: Some("run/tfm-workers/worker-1.json".into()),
            max_models: 3,
            spin_us: 7,
            ..worker_args("up-9", 1)
        };
        // WorkerArgs (the worker crate's) has no PartialEq: its Debug shows every field.
        let back = parse_back::<WorkerArgs>(&w.to_argv());
        assert_eq!(format!("{back:?}"), format!("{w:?}"));
        let d = worker_args("g", 0);
        assert_eq!((d.group.as_str(), d.id), ("g", 0));
    }
}
