//! No import cycle between the top-level modules of any sdvt crate (docs/design.md, "Module
//! graph").
use sdvt_module_graph::{cycles, module_graph, Graph};
use std::collections::BTreeSet;
use std::path::Path;

/// The crate's sources in this checkout. The path is read when the test runs (cargo sets
/// CARGO_MANIFEST_DIR for it), not baked in at compile time: a test binary another checkout
/// built into a shared target folder, which cargo may reuse here, still reads these sources.
fn graph_of(krate: &str) -> Graph {
    let package = std::env::var_os("CARGO_MANIFEST_DIR").expect("run by cargo test");
    module_graph(&Path::new(&package).join("../..").join(krate).join("src"))
}

#[test]
fn the_trainer_modules_import_each_other_without_a_cycle() {
    let graph = graph_of("trainer");
    assert!(graph.contains_key("env") && graph["run"].contains("eval"), "the graph reads the crate: {graph:?}");
    assert_eq!(cycles(&graph), BTreeSet::new(), "modules that import each other round a cycle; graph: {graph:?}");
}

#[test]
fn the_core_modules_import_each_other_without_a_cycle() {
    let graph = graph_of("core");
    assert!(
        graph["protocol"].contains("dense") && graph["dense"].contains("nets"),
        "the graph reads the crate: {graph:?}"
    );
    assert_eq!(cycles(&graph), BTreeSet::new(), "modules that import each other round a cycle; graph: {graph:?}");
}

#[test]
fn the_server_modules_import_each_other_without_a_cycle() {
    let graph = graph_of("server");
    assert!(graph.contains_key("metrics") && graph["rest"].contains("service"), "the graph reads the crate: {graph:?}");
    assert_eq!(cycles(&graph), BTreeSet::new(), "modules that import each other round a cycle; graph: {graph:?}");
}

#[test]
fn the_native_modules_import_each_other_without_a_cycle() {
    let graph = graph_of("native");
    assert!(
        graph["env"].contains("world") && graph["record"].contains("oracle"),
        "the graph reads the crate: {graph:?}"
    );
    assert_eq!(cycles(&graph), BTreeSet::new(), "modules that import each other round a cycle; graph: {graph:?}");
}
