//! `squatwatch`: the one user-facing binary.
//!
//! `up` runs everything on one machine (embedded Postgres unless `DATABASE_URL` is
//! set, local blob folder, the HTTP server, and worker *processes*); `serve` and `work`
//! are the two halves for a real deployment; `db` manages the embedded cluster;
//! `simulate` and `contact` run the WERAN model and the 3D contact solver from files;
//! `synth` writes synthetic trip bundles; `upload` sends a bundle to a server; `train`
//! and `detect` are the detector's offline path (no server); `token` manages API tokens
//! on the database directly.

mod commands;
mod config;
mod detection;
mod study;
mod synth;
mod token;
mod up;
mod upload;

use clap::Parser;

use crate::config::Cli;

fn main() -> std::process::ExitCode {
    // Before any HTTP client is built (the upload CLI, the S3 store).
    blob::install_tls_provider();
    let cli = Cli::parse();
    config::init_logging(&cli.log, cli.log_format);
    match commands::run(cli.command) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.is::<upload::Verdict>() => {
            eprintln!("squatwatch: {e}");
            e.downcast_ref::<upload::Verdict>()
                .map_or(std::process::ExitCode::FAILURE, upload::Verdict::exit_code)
        }
        Err(e) => {
            // A message, not a stack trace: every cause on its own line.
            eprintln!("squatwatch: error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            std::process::ExitCode::FAILURE
        }
    }
}
