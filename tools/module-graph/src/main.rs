//! `sdvt-module-graph CRATE_SRC_DIR...` (`cargo run -p sdvt-module-graph -- --help`): the import
//! graph of each crate's top-level modules and its cycles.
use clap::Parser;
use std::path::PathBuf;

/// Each crate's module graph (one `module -> imports` line per module) and the groups that
/// import each other round a cycle; exits 1 when there is one.
#[derive(Parser)]
#[command(name = "sdvt-module-graph")]
struct Args {
    /// Source folders of the crates, e.g. core/src server/src trainer/src.
    #[arg(required = true, value_name = "CRATE_SRC_DIR")]
    dirs: Vec<PathBuf>,
}

fn main() {
    let Args { dirs } = Args::parse();
    if let Some(missing) = dirs.iter().find(|d| !d.is_dir()) {
        eprintln!("sdvt-module-graph: {} is not a folder", missing.display());
        std::process::exit(2);
    }
    let mut any_cycle = false;
    for dir in &dirs {
        let graph = sdvt_module_graph::module_graph(dir);
        println!("{}:", dir.display());
        for (module, imports) in &graph {
            println!("  {module} -> {}", imports.iter().cloned().collect::<Vec<_>>().join(", "));
        }
        for cycle in sdvt_module_graph::cycles(&graph) {
            any_cycle = true;
            println!("  cycle: {}", cycle.into_iter().collect::<Vec<_>>().join(", "));
        }
    }
    std::process::exit(i32::from(any_cycle));
}
