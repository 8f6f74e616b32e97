//! The `storm` binary: parse the command line, run it, print the error once, on one line.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = storm::cli::Cli::parse();
    let verbose = cli.verbose;
    // candle attaches a captured backtrace to its errors (`Error::bt`) whenever RUST_BACKTRACE or
    // RUST_LIB_BACKTRACE asks for one, and prints it as part of the message: a 19-frame trace
    // under a one-line error. std reads RUST_LIB_BACKTRACE first and only once, at the first
    // capture, so deciding here (before any work) turns capturing off for every error unless
    // --verbose asks for the detail. Panics still follow RUST_BACKTRACE (the panic hook does not
    // read RUST_LIB_BACKTRACE).
    if !verbose {
        std::env::set_var("RUST_LIB_BACKTRACE", "0");
    } else if std::env::var_os("RUST_LIB_BACKTRACE").is_none() {
        std::env::set_var("RUST_LIB_BACKTRACE", "1");
    }
    match storm::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprint!("{}", storm::cli::error_report(&e, verbose));
            std::process::ExitCode::from(1)
        }
    }
}
