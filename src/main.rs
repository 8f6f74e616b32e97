//! The `storm` binary: parse the command line, run it, print the error chain once.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = storm::cli::Cli::parse();
    match storm::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            std::process::ExitCode::from(1)
        }
    }
}
