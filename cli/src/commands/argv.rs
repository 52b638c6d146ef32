//! Typed flags back into a command line: how `hexgait up` (and an actor that starts its own TFM
//! workers) gives a child role its flags. A role's flags are its own `XArgs`, the struct its
//! parser fills; [`ToArgv`] is implemented next to it and a test there holds that the parser
//! reads back what `to_argv` wrote ([`parse_back`]).

use std::ffi::OsString;
use std::fmt::Display;
use std::path::Path;

/// Flags that turn back into the command line their parser reads as the same value.
pub trait ToArgv {
    /// The flags, in the form its `clap` parser reads. A secret that travels in the environment
    /// (the token, `HEXGAIT_TOKEN`) is left out: it never stands on a command line.
    fn to_argv(&self) -> Vec<OsString>;
}

/// The flags of a subcommand that `hexgait up` starts as a child process of this binary.
pub trait RoleArgs: ToArgv {
    /// The subcommand (`hexgait SUBCOMMAND FLAGS`).
    const SUBCOMMAND: &'static str;

    /// `SUBCOMMAND FLAGS`, with `--config FILE` (the global flag) when given.
    fn command_line(&self, config: Option<&Path>) -> Vec<OsString> {
        let mut argv = Argv::default();
        argv.0.push(Self::SUBCOMMAND.into());
        argv.extend(self);
        argv.opt_path("--config", config);
        argv.0
    }
}

/// A command line being written, flag by flag.
#[derive(Default)]
pub struct Argv(Vec<OsString>);

impl Argv {
    /// `NAME VALUE`.
    pub fn value(&mut self, name: &str, v: impl Display) -> &mut Self {
        self.0.extend([name.into(), v.to_string().into()]);
        self
    }

    /// `NAME PATH`.
    pub fn path(&mut self, name: &str, p: &Path) -> &mut Self {
        self.0
            .extend([OsString::from(name), p.as_os_str().to_owned()]);
        self
    }

    /// `NAME VALUE` when given.
    pub fn opt(&mut self, name: &str, v: Option<impl Display>) -> &mut Self {
        if let Some(v) = v {
            self.value(name, v);
        }
        self
    }

    /// `NAME PATH` when given.
    pub fn opt_path(&mut self, name: &str, p: Option<&Path>) -> &mut Self {
        if let Some(p) = p {
            self.path(name, p);
        }
        self
    }

    /// `NAME` when `on` (a switch).
    pub fn switch(&mut self, name: &str, on: bool) -> &mut Self {
        if on {
            self.0.push(name.into());
        }
        self
    }

    /// The flags of a group.
    pub fn extend(&mut self, group: &(impl ToArgv + ?Sized)) -> &mut Self {
        self.0.extend(group.to_argv());
        self
    }

    /// The command line.
    pub fn finish(&mut self) -> Vec<OsString> {
        std::mem::take(&mut self.0)
    }
}

/// What `A`'s parser makes of `argv` (flags only, no program name); panics on a refusal. The
/// tests of each [`ToArgv`] hold `parse_back(a.to_argv()) == a`.
#[doc(hidden)]
pub fn parse_back<A: clap::Args + clap::FromArgMatches>(argv: &[OsString]) -> A {
    let cmd = A::augment_args(clap::Command::new("role").no_binary_name(true));
    let m = cmd
        .try_get_matches_from(argv)
        .unwrap_or_else(|e| panic!("{argv:?} does not parse: {e}"));
    A::from_arg_matches(&m).unwrap_or_else(|e| panic!("{argv:?}: {e}"))
}

/// `true` when `argv` holds `s` (for the tests: a token never stands there).
#[doc(hidden)]
pub fn holds(argv: &[OsString], s: &str) -> bool {
    argv.iter().any(|a| a == std::ffi::OsStr::new(s))
}
