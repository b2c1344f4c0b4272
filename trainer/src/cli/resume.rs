//! `sdvt-train resume RUN_DIR`: continue a run exactly from its newest complete checkpoint.

use super::{build_trainer, print_outcome, run_options, RunFlags};
use crate::run::run_training;
use crate::run_dir::RunDir;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct ResumeArgs {
    run_dir: PathBuf,
    #[command(flatten)]
    run: RunFlags,
}

pub fn run(args: ResumeArgs) -> anyhow::Result<()> {
    let (run, info) = RunDir::open(&args.run_dir)?;
    let mut trainer = build_trainer(&info, &args.run, None)?;
    let iteration = trainer.restore(&run)?;
    eprintln!("resuming {} at iteration {iteration} ({} frames)", args.run_dir.display(), trainer.counters().1);
    let report = run_training(trainer.as_mut(), &run, &info, &run_options(&args.run))?;
    print_outcome(&run, report);
    Ok(())
}
