//! The `sfm` command: parse, run, print the error once, exit with its code.

use clap::Parser;

fn main() {
    let cli = sfm::args::Cli::parse();
    if let Err(e) = sfm::run::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(e.exit_code());
    }
}
