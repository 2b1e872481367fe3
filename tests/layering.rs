//! The module boundaries, checked: the core (`scene`, `features`, `model`, `kernels`, `pdm`, `render`) never reaches up
//! into the planners, the wire layer (`api`), the server (`serve`), the command's glue (`cli`) or its
//! configuration (`config`); the planners never reach the wire layer, the server or the command. A `use` or a
//! path in code (doc comments may point anywhere) that crosses a boundary fails here with its file and line.

use std::path::{Path, PathBuf};

/// Each layer and what it must not name.
const RULES: &[(&str, &[&str])] = &[
    ("scene", &["planner", "api", "serve", "cli", "config"]),
    ("features", &["planner", "api", "serve", "cli", "config"]),
    ("model", &["planner", "api", "serve", "cli", "config"]),
    ("kernels", &["planner", "api", "serve", "cli", "config", "model"]),
    ("pdm", &["planner", "api", "serve", "cli", "config", "features", "model"]),
    ("render", &["planner", "api", "serve", "cli", "config", "model"]),
    ("planner", &["api", "serve", "cli"]),
    ("train", &["api", "serve", "cli", "config"]),
    ("synth", &["planner", "api", "serve", "cli", "config", "model"]),
    ("api", &["serve", "cli"]),
    ("serve", &["cli"]),
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let p = entry.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The ways a line names a top-level module: `crate::x::`, `crate::x;`, `crate::{x` (the items of a
/// multi-line `use crate::{...}` are checked by the caller).
fn names(line: &str, module: &str) -> bool {
    line.contains(&format!("crate::{module}::"))
        || line.contains(&format!("crate::{module};"))
        || line.contains(&format!("crate::{{{module}"))
}

#[test]
fn the_core_does_not_reach_up() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut crossings = Vec::new();
    for (layer, forbidden) in RULES {
        let root = src.join(layer);
        let mut files = Vec::new();
        if root.is_dir() {
            rust_files(&root, &mut files);
        }
        let single = src.join(format!("{layer}.rs"));
        if single.is_file() {
            files.push(single);
        }
        assert!(!files.is_empty(), "src/{layer} exists");
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            let mut in_use_list = false;
            for (i, line) in text.lines().enumerate() {
                let code = line.trim_start();
                if code.starts_with("//") {
                    continue;
                }
                // items of a multi-line `use crate::{ ... };`
                if code.starts_with("use crate::{") && !code.contains('}') {
                    in_use_list = true;
                }
                for m in *forbidden {
                    let list_item =
                        in_use_list && (code.starts_with(&format!("{m}::")) || code.starts_with(&format!("{m},")));
                    if names(line, m) || list_item {
                        crossings.push(format!("{}:{}: {layer} names {m}: {code}", f.display(), i + 1));
                    }
                }
                if in_use_list && code.starts_with("};") {
                    in_use_list = false;
                }
            }
        }
    }
    assert!(crossings.is_empty(), "layer boundaries crossed:\n{}", crossings.join("\n"));
}
