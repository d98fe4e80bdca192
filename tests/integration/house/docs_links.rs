//! The README and the docs link only to files that exist: moving a report or renaming a page
//! cannot leave a reader at a dead link.

use std::path::{Path, PathBuf};

/// The pages a reader follows: the README, docs/*.md, the bench indexes and the model cards.
fn pages(root: &Path) -> Vec<PathBuf> {
    let mut out = vec![
        root.join("README.md"),
        root.join("docs/bench/README.md"),
        root.join("docs/bench/history/README.md"),
    ];
    for dir in ["docs", "models"] {
        for entry in std::fs::read_dir(root.join(dir)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "md") {
                out.push(path);
            }
        }
    }
    out
}

/// The relative targets of a page's markdown links, `[text](target)`, without `#anchors`.
fn relative_links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(at) = rest.find("](") {
        rest = &rest[at + 2..];
        let Some(end) = rest.find(')') else { break };
        let target = rest[..end].split('#').next().unwrap_or("").trim();
        let external = target.contains("://") || target.starts_with("mailto:");
        if !target.is_empty() && !external && !target.contains(' ') {
            out.push(target.to_string());
        }
        rest = &rest[end..];
    }
    out
}

#[test]
fn every_relative_link_of_the_docs_reaches_a_file() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut dead = Vec::new();
    let mut checked = 0;
    for page in pages(root) {
        let text = std::fs::read_to_string(&page).unwrap();
        for target in relative_links(&text) {
            checked += 1;
            let path = page.parent().unwrap().join(&target);
            if !path.exists() {
                dead.push(format!(
                    "{}: {target}",
                    page.strip_prefix(root).unwrap().display()
                ));
            }
        }
    }
    assert!(
        checked > 100,
        "only {checked} links found: is the parser still reading them?"
    );
    assert!(dead.is_empty(), "dead links:\n{}", dead.join("\n"));
}

#[test]
fn the_link_reader_finds_relative_links_and_skips_others() {
    let text = "See [a](docs/a.md#part), [b](../b.json) and [web](https://example.org), \
                [top](#top), [mail](mailto:x@y.z).";
    assert_eq!(relative_links(text), vec!["docs/a.md", "../b.json"]);
}
