//! The `sfm` command: parse, run, print the error once, exit with its code.

use clap::Parser;

// The pipeline allocates and frees many large image-sized buffers from several threads; glibc's allocator
// returns them to the kernel each time (measured: SIFT spent more time in page faults than computing).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let cli = sfm::args::Cli::parse();
    if let Err(e) = sfm::run::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(e.exit_code());
    }
}
