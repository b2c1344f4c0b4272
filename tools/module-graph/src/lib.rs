//! The import graph between the top-level modules of a crate (docs/design.md, "Module
//! graph"): a cycle means two modules that can only be understood, and changed, together.
//!
//! The graph is read from the sources as text: a file under `src/NAME.rs` or `src/NAME/`
//! belongs to module NAME, and every `crate::OTHER` path in its code (a `use`, a `crate::{..}`
//! group or an inline path), and every `super::OTHER` that climbs from a top-level file to the
//! crate root, is an edge NAME -> OTHER. Comments and string literals are skipped.
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Each top-level module and the top-level modules it names.
pub type Graph = BTreeMap<String, BTreeSet<String>>;

/// The crate's code with comments, string and char literals blanked out.
pub fn code_only(text: &str) -> String {
    let bytes = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < bytes.len() {
        let rest = &text[i..];
        if rest.starts_with("//") {
            i += rest.find('\n').unwrap_or(rest.len());
        } else if rest.starts_with("/*") {
            i += rest.find("*/").map_or(rest.len(), |end| end + 2);
        } else if rest.starts_with("r\"") || rest.starts_with("r#\"") {
            let hashes = rest[1..].find('"').unwrap();
            let close = format!("\"{}", "#".repeat(hashes));
            i += 2 + hashes + rest[2 + hashes..].find(&close).unwrap() + close.len();
            out.push_str("\"\"");
        } else if rest.starts_with('"') {
            let mut j = 1;
            while bytes[i + j] != b'"' {
                j += if bytes[i + j] == b'\\' { 2 } else { 1 };
            }
            i += j + 1;
            out.push_str("\"\"");
        } else if let Some(len) = char_literal_len(rest) {
            i += len;
            out.push_str("' '");
        } else {
            let c = rest.chars().next().unwrap();
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

/// The length of the char literal `text` starts with (`'x'`, `'\n'`, `'\''`); None for
/// anything else, a lifetime (`'a`) included.
fn char_literal_len(text: &str) -> Option<usize> {
    let mut chars = text.char_indices();
    (chars.next()?.1 == '\'').then_some(())?;
    let (_, first) = chars.next()?;
    if first == '\\' {
        chars.next()?;
        return chars.find(|&(_, c)| c == '\'').map(|(at, _)| at + 1);
    }
    let (at, close) = chars.next()?;
    (close == '\'').then_some(at + 1)
}

fn ident(text: &str) -> &str {
    let end = text.find(|c: char| !(c.is_alphanumeric() || c == '_')).unwrap_or(text.len());
    &text[..end]
}

/// The first path segment of each item of a `{a::b, c, d::{e, f}}` group.
fn group_heads(group: &str) -> Vec<&str> {
    let (mut depth, mut start, mut heads) = (0, 1, Vec::new());
    for (i, c) in group.char_indices() {
        match c {
            '{' => depth += 1,
            '}' | ',' if depth == 1 => {
                heads.push(ident(group[start..i].trim_start()));
                start = i + 1;
                if c == '}' {
                    break;
                }
            }
            '}' => depth -= 1,
            _ => {}
        }
    }
    heads
}

/// The top-level modules a piece of code names through `prefix` (`crate::` or `super::`).
pub fn named_modules<'a>(code: &'a str, prefix: &str) -> Vec<&'a str> {
    let mut names = Vec::new();
    for (at, _) in code.match_indices(prefix) {
        let before = code[..at].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$' || c == ':') {
            continue;
        }
        let rest = &code[at + prefix.len()..];
        if rest.starts_with('{') {
            names.extend(group_heads(rest));
        } else {
            names.push(ident(rest));
        }
    }
    names
}

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The modules a crate root declares, in a file (`mod a;`) or inline (`pub mod a { .. }`).
fn declared_modules(root: &str) -> BTreeSet<String> {
    root.match_indices("mod ")
        .filter(|(at, _)| !root[..*at].chars().next_back().is_some_and(|c| c.is_alphanumeric() || c == '_'))
        .filter_map(|(at, _)| {
            let name = ident(root[at + 4..].trim_start());
            let after = root[at + 4..].trim_start()[name.len()..].trim_start();
            (!name.is_empty() && (after.starts_with(';') || after.starts_with('{'))).then(|| name.to_string())
        })
        .collect()
}

/// Edges between the top-level modules of the library whose root is `src/lib.rs`.
pub fn module_graph(src: &Path) -> Graph {
    let root = code_only(&std::fs::read_to_string(src.join("lib.rs")).unwrap());
    let modules = declared_modules(&root);
    let mut graph = Graph::new();
    for module in &modules {
        let mut files = Vec::new();
        if src.join(module).is_dir() {
            rust_files(&src.join(module), &mut files);
        }
        files.push(src.join(format!("{module}.rs")));
        let edges = graph.entry(module.clone()).or_default();
        for file in files.iter().filter(|f| f.is_file()) {
            let code = code_only(&std::fs::read_to_string(file).unwrap());
            let mut named = named_modules(&code, "crate::");
            // `super::` in src/NAME.rs or src/NAME/mod.rs climbs to the crate root.
            if file.parent() == Some(src) || file.ends_with(format!("{module}/mod.rs")) {
                named.extend(named_modules(&code, "super::"));
            }
            edges.extend(named.into_iter().filter(|n| n != module && modules.contains(*n)).map(str::to_owned));
        }
    }
    graph
}

fn reachable(graph: &Graph, from: &str) -> BTreeSet<String> {
    let (mut seen, mut todo) = (BTreeSet::new(), vec![from.to_string()]);
    while let Some(module) = todo.pop() {
        todo.extend(graph[&module].iter().filter(|next| seen.insert(next.to_string())).cloned());
    }
    seen
}

/// The groups of modules that import each other round a cycle (the strongly connected
/// components with more than one module).
pub fn cycles(graph: &Graph) -> BTreeSet<BTreeSet<String>> {
    let reach: BTreeMap<&String, BTreeSet<String>> = graph.keys().map(|m| (m, reachable(graph, m))).collect();
    reach
        .iter()
        .filter(|(m, to)| to.contains(m.as_str()))
        .map(|(m, to)| to.iter().filter(|n| reach[n].contains(m.as_str())).cloned().collect())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reader_sees_paths_in_code_only() {
        let code = code_only(
            "use crate::{env::{A, B}, eval};\n// crate::logging\nlet s = \"crate::plots\"; let c = '{';\n\
             fn f<'a>(x: &'a str) { crate::run::go(); super::ppo::step(); }",
        );
        assert_eq!(named_modules(&code, "crate::"), ["env", "eval", "run"]);
        assert_eq!(named_modules(&code, "super::"), ["ppo"]);
        let graph = [("a", &["b"][..]), ("b", &["c"]), ("c", &["a"]), ("d", &["a"])]
            .map(|(m, to)| (m.to_string(), to.iter().map(|t| t.to_string()).collect()))
            .into();
        assert_eq!(cycles(&graph), [["a", "b", "c"].map(String::from).into()].into());
        let root = code_only(
            "pub mod a;\nmod b;\npub mod proto {\n    x!(\"\");\n}\npub(crate) mod c;\nfn f() { let model = 1; }",
        );
        assert_eq!(declared_modules(&root), ["a", "b", "c", "proto"].map(String::from).into());
    }
}
