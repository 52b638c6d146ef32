//! `hexgait`: the user-facing binary. It runs the commands that need no libtorch (`terrain`,
//! `tfm`, `astar`, `plan`, `status`, `health`, `config`, `tfm-worker`) itself, in milliseconds,
//! and hands every other command to `hexgait-full` beside it ([`hexgait_cli::front`]). It links
//! `hexgait-cli` only, never libtorch.

fn main() -> anyhow::Result<()> {
    hexgait_cli::front::main()
}
