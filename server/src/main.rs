//! `pmg`: the PMG motion generation server and command-line generator.

use clap::Parser;
use pmg_server::cli::{self, Cli, Command, LogFormat};
use std::process::ExitCode;
use tracing_subscriber::EnvFilter;

fn main() -> ExitCode {
    let args = Cli::parse();
    init_logging(args.log_format);
    match args.command {
        Command::Serve(serve) => {
            let outcome = match tokio::runtime::Runtime::new() {
                Ok(runtime) => {
                    let outcome = runtime.block_on(cli::serve(serve));
                    // A start-up still loading the model must not hold the exit.
                    runtime.shutdown_timeout(std::time::Duration::from_secs(1));
                    outcome
                }
                Err(e) => Err(cli::CliError::Failed(format!(
                    "cannot start the tokio runtime: {e}"
                ))),
            };
            // A server's failure belongs in its log stream.
            outcome.map_or_else(
                |err| {
                    tracing::error!("{err}");
                    err.exit_code()
                },
                |()| ExitCode::SUCCESS,
            )
        }
        // In-process and blocking: no runtime needed. Errors are for a person
        // at a terminal: one plain line.
        Command::Generate(generate) => cli::generate(generate).map_or_else(
            |err| {
                eprintln!("pmg: {err}");
                err.exit_code()
            },
            |()| ExitCode::SUCCESS,
        ),
    }
}

/// Logs to stderr (stdout stays free for output), filtered by RUST_LOG
/// (default `info`).
fn init_logging(format: LogFormat) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Json => builder
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .init(),
        LogFormat::Text => builder.init(),
    }
}
