//! `detarnet` binary: parses the command line, sets up logging, and runs the library's server.

use clap::Parser;
use detarnet::cli::{Cli, Command};
use tracing_subscriber::EnvFilter;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let Command::Serve(args) = Cli::parse().command;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let logs = tracing_subscriber::fmt().with_env_filter(filter);
    if args.log_format == "json" {
        logs.json().init();
    } else {
        logs.init();
    }
    let running = detarnet::server::start(&args).await?;
    running.run_until_signal().await?;
    Ok(())
}
