//! `sdvt-train`: meta-train an SDVT agent (or a baseline), resume a run, evaluate a
//! checkpoint, or write an untrained checkpoint of any shape. The subcommands are in
//! `sdvt_trainer::cli`.

use clap::Parser;
use sdvt_trainer::{cli, metaworld};

fn main() -> anyhow::Result<()> {
    // Workers skip argument parsing: they only serve frames.
    if std::env::args().nth(1).as_deref() == Some("metaworld-worker") {
        return metaworld::worker::worker_main();
    }
    cli::run(cli::Cli::parse())
}
