//! The documentation's links: every relative link (and image) in README.md, ARCHITECTURE.md,
//! docs/, the reports' index and the run records points at a file or folder that exists.

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The Markdown files a reader follows links in.
fn documents() -> Vec<PathBuf> {
    let r = root();
    let mut out = vec![
        r.join("README.md"),
        r.join("ARCHITECTURE.md"),
        r.join("reports/README.md"),
        r.join("results/README.md"),
    ];
    let mut dirs = vec![r.join("docs")];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "md") {
                out.push(p);
            }
        }
    }
    for e in std::fs::read_dir(r.join("results")).unwrap().flatten() {
        let p = e.path().join("README.md");
        if p.is_file() {
            out.push(p);
        }
    }
    out
}

/// The targets of `[text](target)` and `![alt](target)` links in `md`, outside code spans
/// and fenced blocks.
pub fn link_targets(md: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut fenced = false;
    for line in md.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            continue;
        }
        // Drop inline code spans.
        let mut text = String::new();
        for (i, part) in line.split('`').enumerate() {
            if i % 2 == 0 {
                text.push_str(part);
            }
        }
        let mut rest = text.as_str();
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(end) = after.find(')') else { break };
            let target = after[..end].split_whitespace().next().unwrap_or_default();
            out.push(target.to_string());
            rest = &after[end..];
        }
    }
    out
}

#[test]
fn link_targets_reads_links_and_images_and_skips_code() {
    let md = "See [a](docs/a.md) and ![b](img/b.png \"title\").\n`[c](not/this)`\n```\n[d](nor/this)\n```\n[e](f.md#part)\n";
    assert_eq!(link_targets(md), ["docs/a.md", "img/b.png", "f.md#part"]);
}

#[test]
fn every_relative_link_in_the_docs_points_at_a_file() {
    let mut broken = Vec::new();
    let mut checked = 0;
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).unwrap();
        for t in link_targets(&text) {
            if t.is_empty() || t.starts_with('#') || t.contains("://") || t.starts_with("mailto:") {
                continue;
            }
            let path = t.split('#').next().unwrap();
            checked += 1;
            if !doc.parent().unwrap().join(path).exists() {
                broken.push(format!("{}: {t}", doc.strip_prefix(root()).unwrap_or(&doc).display()));
            }
        }
    }
    assert!(checked > 20, "only {checked} links found");
    assert!(broken.is_empty(), "links to nothing:\n{}", broken.join("\n"));
}
