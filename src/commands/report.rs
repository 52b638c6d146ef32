//! `hexgait report`: the report of recorded runs, or (`--docs`) the figure blocks of Markdown
//! files regenerated or checked.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

/// Write Tables 1, 2 and 5 and the figures for recorded runs, beside the paper's numbers.
#[derive(Args)]
pub struct ReportArgs {
    /// Run folders, or folders holding run folders (two levels deep).
    #[arg(long, required_unless_present = "docs", value_name = "DIR")]
    runs: Vec<PathBuf>,
    /// Instead of a report: rewrite the generated figure blocks of these Markdown files
    /// (`<!-- figures: JSON view=V -->`, docs/cli.md) from the JSON each names.
    #[arg(long, value_name = "FILE", num_args = 1.., conflicts_with = "runs")]
    docs: Vec<PathBuf>,
    /// With --docs: change nothing, list the blocks that differ from their JSON, and fail
    /// if any does.
    #[arg(long, requires = "docs")]
    check: bool,
    /// With --docs: the folder the blocks' JSON paths are relative to.
    #[arg(long, default_value = ".", requires = "docs")]
    root: PathBuf,
    /// A* results (`hexgait astar --json` output or `hexgait run`'s astar.json).
    #[arg(long, value_name = "FILE")]
    astar: Vec<PathBuf>,
    /// The Markdown file to write; figures go next to it.
    #[arg(long, default_value = "report/report.md")]
    out: PathBuf,
    /// A text file with the commands that made the runs, quoted in the report.
    #[arg(long, value_name = "FILE")]
    commands: Option<PathBuf>,
}

impl ReportArgs {
    /// Writes the report, or with `--docs` updates (or checks) the figure blocks.
    pub fn run(self) -> Result<()> {
        if !self.docs.is_empty() {
            return self.update_docs();
        }
        let found = crate::report::collect_runs(&self.runs)?;
        if found.is_empty() {
            anyhow::bail!("no run folders (with checkpoint.json) under the --runs given");
        }
        let cmds = match self.commands {
            Some(p) => {
                std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?
            }
            None => String::new(),
        };
        crate::report::write_report(&found, &self.astar, &self.out, &cmds)?;
        println!("{} runs; report: {}", found.len(), self.out.display());
        Ok(())
    }

    /// `--docs FILE...`: rewrites their figure blocks, or with `--check` lists the stale ones.
    fn update_docs(self) -> Result<()> {
        let mut stale = Vec::new();
        for f in &self.docs {
            if self.check {
                stale.extend(crate::doc_blocks::check(&self.root, f)?);
            } else {
                let n = crate::doc_blocks::update(&self.root, f)?;
                println!("{}: {n} figure blocks from their JSON", f.display());
            }
        }
        if !stale.is_empty() {
            anyhow::bail!(
                "figures differ from their JSON (run `hexgait report --docs FILE` to regenerate):\n{}",
                stale.join("\n")
            );
        }
        Ok(())
    }
}
