//! The sdvt-server binary (see the crate documentation and `sdvt-server --help`).
use clap::FromArgMatches;
use sdvt_server::config::{self, Cli, Settings};
use std::process::ExitCode;

// Small allocations on the transport path (h2 frames, protobuf messages) are frequent and
// cross threads: with glibc, malloc and free took about 6% of the transport thread at 256
// streaming sessions (an A/B of the whole benchmark stayed within this machine's noise).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    let cli = Cli::from_arg_matches(&config::command().get_matches()).unwrap_or_else(|e| e.exit());
    let settings = match Settings::resolve(cli) {
        Ok(settings) => settings,
        Err(e) => {
            eprintln!("sdvt-server: {e:#}");
            return ExitCode::from(2);
        }
    };
    if let Err(e) = sdvt_server::logging::init(&settings.log) {
        eprintln!("sdvt-server: {e:#}");
        return ExitCode::from(2);
    }
    // Default: one thread per CPU but one, which the inference thread keeps busy.
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    builder.worker_threads(settings.io_threads.unwrap_or(cpus.saturating_sub(1).max(1)));
    let runtime = match builder.enable_all().thread_name("sdvt-io").build() {
        Ok(runtime) => runtime,
        Err(e) => {
            eprintln!("sdvt-server: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(sdvt_server::app::run(settings)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "fatal");
            eprintln!("sdvt-server: {e:#}");
            ExitCode::FAILURE
        }
    }
}
