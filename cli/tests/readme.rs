//! The README as a newcomer reads it: every `sh` code block runs as written (the synthetic
//! main job, and the shared KITTI drive laid out as "your vehicle"), every file and link it
//! names exists, it stays short, and it names no development history. Bugs caught: a README
//! command that no longer parses or fails, a walkthrough whose layout the reader refuses, a
//! link to a moved file, and a README that grows back into a lab notebook.

#[path = "../../tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::Command;

fn readme() -> String {
    std::fs::read_to_string(common::repo_root().join("README.md")).unwrap()
}

/// The bodies of the code blocks fenced as `lang`.
fn blocks(text: &str, lang: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut current: Option<String> = None;
    for line in text.lines() {
        match (&mut current, line.trim_start().strip_prefix("```")) {
            (None, Some(tag)) if tag.trim() == lang => current = Some(String::new()),
            (Some(body), Some(_)) => {
                out.push(std::mem::take(body));
                current = None;
            }
            (Some(body), None) => {
                body.push_str(line);
                body.push('\n');
            }
            (None, _) => {}
        }
    }
    out
}

/// A README block as run here: `cargo run --release --` is the binary under test, and the
/// shared data and the repository's own files are found wherever the test runs.
fn localised(block: &str, data: &Path) -> String {
    let root = common::repo_root();
    block
        .replace("cargo run --release --", env!("CARGO_BIN_EXE_dstcalib"))
        .replace("../shared/data", &data.display().to_string())
        .replace("../shared/models", &data.join("../models").display().to_string())
        .replace("tests/fixtures/", &format!("{}/tests/fixtures/", root.display()))
}

/// The targets of `text`'s Markdown links (not web addresses, not anchors) that do not exist
/// from `base`.
fn missing_links(text: &str, base: &Path) -> Vec<String> {
    let mut missing = Vec::new();
    for (i, _) in text.match_indices("](") {
        let rest = &text[i + 2..];
        let target = &rest[..rest.find(')').unwrap_or(rest.len())];
        let path = target.split('#').next().unwrap_or("");
        if !path.is_empty() && !path.starts_with("http") && !base.join(path).exists() {
            missing.push(target.to_string());
        }
    }
    missing
}

#[test]
fn every_sh_block_of_the_readme_runs_as_written() {
    let Some(data) = common::data_dir("every_sh_block_of_the_readme_runs_as_written") else { return };
    let text = readme();
    let runnable = blocks(&text, "sh");
    assert!(runnable.len() >= 2, "the README lost its runnable blocks (the main job, your vehicle)");
    let dir = tempfile::tempdir().unwrap();
    for (k, block) in runnable.iter().enumerate() {
        let script = localised(block, &data);
        let o = Command::new("bash")
            .arg("-euo")
            .arg("pipefail")
            .arg("-c")
            .arg(&script)
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "README block {k} failed ({:?}):\n{block}\nstdout:\n{}\nstderr:\n{}",
            o.status,
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    }
    // The walkthrough's promises: a converged result with its files, and a second overlay.
    let result = dir.path().join("my_rig/result");
    for f in ["result.json", "result.yaml", "overlay.png"] {
        assert!(result.join(f).is_file(), "the walkthrough wrote no {f}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(result.join("result.json")).unwrap()).unwrap();
    assert_eq!(json["verdict"], "converged", "{json}");
    assert!(dir.path().join("my_rig/check.png").is_file());
}

#[test]
fn the_readme_is_short_names_no_history_and_every_path_in_it_exists() {
    let text = readme();
    let lines = text.lines().count();
    assert!(lines <= 150, "the README has {lines} lines: numbers go to BENCHMARKS.md, details to docs/");
    let lower = text.to_lowercase();
    for word in ["issue ", "session ", "method §"] {
        assert!(!lower.contains(word), "the README names {word:?}: history goes to the notes, not to users");
    }
    let root = common::repo_root();
    let mut missing = missing_links(&text, &root);
    // Files of the repository named in backticks.
    for (i, _) in text.match_indices('`') {
        let rest = &text[i + 1..];
        let Some(end) = rest.find('`') else { break };
        let word = &rest[..end];
        let dirs = ["deploy/", "capi/", "docs/", "models/", "tools/", "tests/", "ipc_schemas/", ".ci/"];
        if dirs.iter().any(|d| word.starts_with(d)) && !word.contains(' ') && !root.join(word).exists() {
            missing.push(word.to_string());
        }
    }
    missing.sort();
    missing.dedup();
    assert!(missing.is_empty(), "the README points to files that do not exist: {missing:?}");
    // Every anchor of the contents list is a heading.
    for (i, _) in text.match_indices("](#") {
        let rest = &text[i + 3..];
        let anchor = &rest[..rest.find(')').unwrap()];
        let found = text.lines().filter_map(|l| l.strip_prefix("## ")).any(|h| {
            let slug: String = h
                .to_lowercase()
                .chars()
                .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-')
                .map(|c| if c == ' ' { '-' } else { c })
                .collect();
            slug == anchor
        });
        assert!(found, "the contents list links #{anchor}, which is no heading");
    }
}

/// The other documents the README sends a reader to point at files that exist, too.
#[test]
fn the_docs_the_readme_points_to_link_to_files_that_exist() {
    let root = common::repo_root();
    for doc in ["docs/method.md", "docs/sources.md", "deploy/README.md"] {
        let text = std::fs::read_to_string(root.join(doc)).unwrap();
        let missing = missing_links(&text, root.join(doc).parent().unwrap());
        assert!(missing.is_empty(), "{doc} links files that do not exist: {missing:?}");
    }
}
