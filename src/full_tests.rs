//! Unit tests of the binary's command line (`src/full.rs`, the `hexgait-full` binary): the roles' command lines that
//! `hexgait up` makes parse back through the real [`Cli`].

use std::ffi::OsString;
use std::path::Path;

use clap::Parser;
use hexgait_cli::commands::argv::RoleArgs;

use super::{Cli, Command, LightCommand};

/// `hexgait` and the command line that `hexgait up` gives a role.
fn parse(flags: &impl RoleArgs) -> Cli {
    let mut argv = vec![OsString::from("hexgait")];
    argv.extend(flags.command_line(Some(Path::new("model.json"))));
    let cli = Cli::try_parse_from(&argv).unwrap_or_else(|e| panic!("{argv:?}: {e}"));
    assert_eq!(cli.config.as_deref(), Some(Path::new("model.json")));
    cli
}

/// What `hexgait ARGS` parses to.
fn command(args: &[&str]) -> Command {
    let argv = [&["hexgait"], args].concat();
    Cli::try_parse_from(&argv).expect("flags").command
}

#[test]
fn a_role_command_line_names_its_subcommand() {
    let Command::Learner(learner) = command(&["learner", "--out", "run"]) else {
        panic!("not a learner")
    };
    assert!(matches!(parse(&learner).command, Command::Learner(b) if b == learner));
    let Command::Actor(actor) = command(&["actor", "--id", "a"]) else {
        panic!("not an actor")
    };
    assert!(matches!(parse(&actor).command, Command::Actor(b) if b == actor));
    let worker = hexgait_cli::commands::tfm_worker::worker_args("g", 2);
    let same = |b: &hexgait_tfm_worker::cli::WorkerArgs| format!("{b:?}") == format!("{worker:?}");
    assert!(
        matches!(parse(&worker).command, Command::Light(LightCommand::TfmWorker(b)) if same(&b))
    );
}

#[test]
fn the_roles_options_print_whether_a_token_is_set_never_the_token() {
    let (write, read) = ("wr1te-t0ken-wr1te-t0ken", "r3ad-t0ken-r3ad-t0ken");
    let Command::Learner(learner) = command(&[
        "learner",
        "--out",
        "run",
        "--token",
        write,
        "--read-token",
        read,
    ]) else {
        panic!("not a learner")
    };
    let Command::Actor(actor) = command(&["actor", "--id", "a", "--token", write]) else {
        panic!("not an actor")
    };
    for shown in [format!("{learner:?}"), format!("{actor:?}")] {
        assert!(
            !shown.contains(write) && !shown.contains(read),
            "a token in {shown}"
        );
        assert!(shown.contains("token: <set>"), "{shown}");
    }
}
