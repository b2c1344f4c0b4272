//! `cargo run -p sdvt-module-graph -- CRATE_SRC_DIR...`: prints each crate's module graph
//! (one `module -> imports` line per module) and the groups that import each other round a
//! cycle; exits 1 when there is one.
use std::path::Path;

fn main() {
    let dirs: Vec<String> = std::env::args().skip(1).collect();
    if dirs.is_empty() {
        eprintln!("usage: sdvt-module-graph CRATE_SRC_DIR...  (e.g. core/src server/src trainer/src)");
        std::process::exit(2);
    }
    let mut any_cycle = false;
    for dir in &dirs {
        let graph = sdvt_module_graph::module_graph(Path::new(dir));
        println!("{dir}:");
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
