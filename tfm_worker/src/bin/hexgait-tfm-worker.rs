//! `hexgait-tfm-worker`: one TFM worker process, without the rest of hexgait (no libtorch).
//! The same as `hexgait tfm-worker`.

use clap::Parser;

#[derive(Parser)]
#[command(version, about = "One hexgait TFM worker over iceoryx2 shared memory")]
struct Cli {
    #[command(flatten)]
    worker: hexgait_tfm_worker::cli::WorkerArgs,
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match hexgait_tfm_worker::cli::run(&Cli::parse().worker) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hexgait-tfm-worker: {e}");
            std::process::ExitCode::from(2)
        }
    }
}
