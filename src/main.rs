//! `detarnet` binary: parses the command line, sets up logging, and runs the library's server
//! or one of its offline commands.

use std::process::ExitCode;

use clap::Parser;
use detarnet::cli::{Cli, Command};
use tracing_subscriber::EnvFilter;

/// A failure to start or to shut down cleanly is one line on stderr and exit status 1, never a
/// backtrace, whatever `RUST_BACKTRACE` says: it is an operator's message, not a crash.
#[tokio::main]
async fn main() -> ExitCode {
    let args = match Cli::parse().command {
        Command::Serve(args) => args,
        Command::Register(args) => return offline(detarnet::offline::register(&args)),
        Command::Correspondences(args) => {
            return offline(detarnet::offline::correspondences(&args));
        }
        Command::Features(args) => return offline(detarnet::offline::features(&args)),
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let logs = tracing_subscriber::fmt().with_env_filter(filter);
    if args.log_format == "json" {
        logs.json().init();
    } else {
        logs.init();
    }
    match serve(&args).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // `{e}`, not the chain `{e:#}`: each error's own message already names its cause
            // (`i/o: {0}`), so the chain would print the cause twice.
            eprintln!("detarnet: {e}");
            ExitCode::FAILURE
        }
    }
}

/// An offline command's failure: its error chain on one line (which file, then why).
fn offline(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("detarnet: {e:#}");
            ExitCode::FAILURE
        }
    }
}

async fn serve(args: &detarnet::cli::ServeArgs) -> anyhow::Result<()> {
    let running = detarnet::server::start(args).await?;
    running.run_until_signal().await?;
    Ok(())
}
