//! The rules of the code that cargo cannot check by itself (docs/architecture.md). Inside each crate no two
//! modules use each other, directly or through others. A module may use its ancestors (a
//! child reads its parent's shared types) and its descendants; any other path that leads back
//! to where it started is a cycle. The crates themselves are acyclic because cargo refuses
//! anything else. And no source file runs past 500 lines.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The library crates of the workspace: their source roots.
const CRATES: &[&str] = &[
    "src",
    "crates/trestle-core/src",
    "crates/trestle-vision/src",
    "crates/trestle-lab/src",
];

/// Module path of a source file under its crate root: `jobs/pairing.rs` is `jobs::pairing`,
/// `jobs/mod.rs` is `jobs`, `lib.rs` is the crate root (empty).
fn module_of(root: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(root).unwrap();
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib")) {
        parts.pop();
    }
    parts
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The module paths a source text names: `crate::a::b::Item` and `super::Item` (resolved from
/// `module`), each as far as it reads, before the longest-known-module prefix is taken.
fn named_paths(text: &str, module: &[String]) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let bytes = text.as_bytes();
    let ident = |c: u8| c.is_ascii_alphanumeric() || c == b'_';
    let mut i = 0;
    while i < bytes.len() {
        let rest = &bytes[i..];
        let starts_word = i == 0 || !ident(bytes[i - 1]);
        let base: Option<(Vec<String>, usize)> = if !starts_word {
            None
        } else if rest.starts_with(b"crate::") {
            Some((Vec::new(), "crate::".len()))
        } else if rest.starts_with(b"super::") {
            // In `a/b.rs` and in `a/b/mod.rs` (both module a::b) `super` is `a`.
            let mut m = module.to_vec();
            let mut len = 0;
            while bytes[i + len..].starts_with(b"super::") {
                m.pop();
                len += "super::".len();
            }
            Some((m, len))
        } else {
            None
        };
        let Some((mut path, skip)) = base else {
            i += 1;
            continue;
        };
        let mut j = i + skip;
        loop {
            let start = j;
            while j < bytes.len() && ident(bytes[j]) {
                j += 1;
            }
            if start == j {
                break;
            }
            path.push(text[start..j].to_string());
            if bytes[j..].starts_with(b"::") {
                j += 2;
            } else {
                break;
            }
        }
        out.push(path);
        i = j.max(i + 1);
    }
    out
}

/// Every cycle of the crate's module graph, one per strongly connected set, as a path.
fn cycles(root: &Path) -> Vec<String> {
    let mut files = Vec::new();
    rust_files(root, &mut files);
    files.retain(|f| f.file_name().is_some_and(|n| n != "main.rs"));
    let modules: BTreeSet<Vec<String>> = files.iter().map(|f| module_of(root, f)).collect();
    let mut edges: BTreeMap<Vec<String>, BTreeSet<Vec<String>>> = BTreeMap::new();
    for file in &files {
        let from = module_of(root, file);
        let text = std::fs::read_to_string(file).unwrap();
        for path in named_paths(&text, &from) {
            // The longest prefix that is a module file.
            let to = (0..=path.len())
                .rev()
                .map(|n| path[..n].to_vec())
                .find(|p| modules.contains(p))
                .unwrap_or_default();
            let related = to.starts_with(&from) || from.starts_with(&to);
            if !related {
                edges.entry(from.clone()).or_default().insert(to);
            }
        }
    }
    // A module that can reach itself again lies on a cycle; report the shortest way back.
    let mut found = Vec::new();
    let mut reported: BTreeSet<Vec<String>> = BTreeSet::new();
    for start in &modules {
        if reported.contains(start) {
            continue;
        }
        let mut previous: BTreeMap<Vec<String>, Vec<String>> = BTreeMap::new();
        let mut frontier = vec![start.clone()];
        let mut back = None;
        'search: while !frontier.is_empty() {
            let mut next = Vec::new();
            for m in &frontier {
                for to in edges.get(m).into_iter().flatten() {
                    if to == start {
                        back = Some(m.clone());
                        break 'search;
                    }
                    if !previous.contains_key(to) {
                        previous.insert(to.clone(), m.clone());
                        next.push(to.clone());
                    }
                }
            }
            frontier = next;
        }
        if let Some(last) = back {
            // Walked back from the last module before `start`: every module found on the way
            // was reached from the one before it, the first from `start` itself.
            let mut way = vec![start.clone()];
            let mut m = last;
            while &m != start {
                way.push(m.clone());
                m = previous.get(&m).unwrap_or(start).clone();
            }
            way.push(start.clone());
            way.reverse();
            reported.extend(way.iter().cloned());
            let name = |m: &Vec<String>| {
                if m.is_empty() {
                    "crate".to_string()
                } else {
                    m.join("::")
                }
            };
            found.push(way.iter().map(name).collect::<Vec<_>>().join(" -> "));
        }
    }
    found
}

#[test]
fn no_module_of_a_crate_uses_another_that_uses_it_back() {
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut all = Vec::new();
    for krate in CRATES {
        for cycle in cycles(&workspace.join(krate)) {
            all.push(format!("{krate}: {cycle}"));
        }
    }
    assert!(all.is_empty(), "module cycles:\n{}", all.join("\n"));
}

#[test]
fn the_cycle_check_finds_a_cycle_and_lets_a_child_use_its_parent() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path();
    std::fs::create_dir_all(src.join("jobs")).unwrap();
    std::fs::write(src.join("lib.rs"), "pub mod jobs;\npub mod store;\n").unwrap();
    std::fs::write(
        src.join("jobs/mod.rs"),
        "pub mod a;\npub mod b;\npub use a::X;\n",
    )
    .unwrap();
    // A child using its parent, and the parent its child: allowed.
    std::fs::write(
        src.join("jobs/a.rs"),
        "use super::Shared;\nuse crate::store::Row;\n",
    )
    .unwrap();
    std::fs::write(src.join("store.rs"), "pub struct Row;\n").unwrap();
    assert!(cycles(src).is_empty(), "{:?}", cycles(src));
    // Siblings using each other: a cycle, named.
    std::fs::write(src.join("jobs/b.rs"), "use super::a::X;\n").unwrap();
    std::fs::write(
        src.join("jobs/a.rs"),
        "use super::Shared;\nfn f() { crate::jobs::b::g() }\n",
    )
    .unwrap();
    assert_eq!(
        cycles(src),
        vec!["jobs::a -> jobs::b -> jobs::a".to_string()]
    );
    // Through a third module in another folder.
    std::fs::write(src.join("jobs/a.rs"), "use crate::store::Row;\n").unwrap();
    std::fs::write(src.join("store.rs"), "fn f() { crate::jobs::b::g() }\n").unwrap();
    let found = cycles(src);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(
        found[0].contains("jobs::a") && found[0].contains("store") && found[0].contains("jobs::b")
    );
}

/// One job per file: no source file of a crate runs past this many lines (unit tests, in their
/// own `tests.rs`, aside).
const MAX_LINES: usize = 500;

#[test]
fn no_source_file_runs_past_500_lines() {
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut long = Vec::new();
    for krate in CRATES {
        let mut files = Vec::new();
        rust_files(&workspace.join(krate), &mut files);
        for file in files {
            if file.file_name().is_some_and(|n| n == "tests.rs") {
                continue;
            }
            let lines = std::fs::read_to_string(&file).unwrap().lines().count();
            if lines > MAX_LINES {
                long.push(format!("{}: {lines} lines", file.display()));
            }
        }
    }
    assert!(
        long.is_empty(),
        "over {MAX_LINES} lines:\n{}",
        long.join("\n")
    );
}

/// The storage seam (docs/architecture.md): in the service, only `src/store` names the
/// database engine's crate; everything above it sees `Db`, `Tx` and `StoreError`.
#[test]
fn nothing_above_the_store_names_the_database_engine() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut naming = Vec::new();
    for file in files {
        if file.starts_with(src.join("store")) {
            continue;
        }
        let text = std::fs::read_to_string(&file).unwrap();
        for (n, line) in text.lines().enumerate() {
            if line.contains("sqlx") && !line.trim_start().starts_with("//") {
                naming.push(format!("{}:{}: {}", file.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(
        naming.is_empty(),
        "sqlx above the store:\n{}",
        naming.join("\n")
    );
}

/// Where the service's files lie is the blob store's business: outside `src/store`, only
/// these read or write files themselves (the store hands everything else out by name).
const FILES_OUTSIDE_THE_STORE: &[(&str, &str)] = &[
    (
        "lib.rs",
        "creates the data directory and writes the admin key file",
    ),
    (
        "overlaps/vocabulary.rs",
        "reads and writes the vocabulary, a model file",
    ),
];

#[test]
fn only_the_store_reads_and_writes_the_services_files() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut reaching = Vec::new();
    for file in files {
        let rel = file
            .strip_prefix(&src)
            .unwrap()
            .to_string_lossy()
            .to_string();
        if rel.starts_with("store/")
            || rel.ends_with("tests.rs")
            || FILES_OUTSIDE_THE_STORE.iter().any(|(f, _)| *f == rel)
        {
            continue;
        }
        let text = std::fs::read_to_string(&file).unwrap();
        for (n, line) in text.lines().enumerate() {
            if (line.contains("std::fs") || line.contains("tokio::fs"))
                && !line.trim_start().starts_with("//")
            {
                reaching.push(format!("src/{rel}:{}: {}", n + 1, line.trim()));
            }
        }
    }
    assert!(
        reaching.is_empty(),
        "file access outside the blob store:\n{}",
        reaching.join("\n")
    );
}

/// Thin handlers (docs/architecture.md): `src/api` parses, authorises, calls a service and maps
/// its errors. What a picture shows is assembled in `src/pictures.rs` and drawn by `render`,
/// so no handler names OpenCV.
#[test]
fn no_handler_draws_a_picture_itself() {
    let api = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/api");
    let mut files = Vec::new();
    rust_files(&api, &mut files);
    let mut drawing = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        for (n, line) in text.lines().enumerate() {
            if line.contains("opencv") && !line.trim_start().starts_with("//") {
                drawing.push(format!("{}:{}: {}", file.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(
        drawing.is_empty(),
        "OpenCV in the handlers:\n{}",
        drawing.join("\n")
    );
}
