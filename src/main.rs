//! `pokenet`: human demonstrations of articulated objects to a labelled corpus and a trained
//! model. One command-line tool; every subcommand lives in its own file under `cmd/`.

use std::process::ExitCode;

use clap::Parser;

mod cmd;
mod progress;

/// Demonstrations of articulated objects → labelled corpus → PokeNet.
#[derive(Debug, Parser)]
#[command(name = "pokenet", version, about, long_about = None, propagate_version = true)]
struct Cli {
    /// More log output (-v info, -vv debug, -vvv trace). `RUST_LOG` overrides it.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,

    #[command(subcommand)]
    command: cmd::Command,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let level = match cli.verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or(level))
        .format_timestamp_millis()
        .init();
    match cmd::run(cli.command) {
        Ok(code) => code,
        Err(e) => {
            // A closed pipe (`pokenet inspect … | head`) is not an error.
            if e.chain()
                .filter_map(|c| c.downcast_ref::<std::io::Error>())
                .any(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            {
                return ExitCode::SUCCESS;
            }
            eprintln!("Error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
