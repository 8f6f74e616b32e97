//! The `storm` binary: parse the command line, run it, print the error once.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = storm::cli::Cli::parse();
    let verbose = cli.verbose;
    match storm::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprint!("{}", storm::cli::error_report(&e, verbose));
            std::process::ExitCode::from(1)
        }
    }
}
