//! ARCHITECTURE.md's codemap against the tree: every workspace member is in the codemap,
//! every crate section names each of its crate's modules, and no module table names a
//! module that is not there.

use std::collections::BTreeSet;
use std::path::Path;

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

fn members() -> Vec<String> {
    let manifest = std::fs::read_to_string(root().join("Cargo.toml")).unwrap();
    let line = manifest
        .lines()
        .find(|l| l.trim_start().starts_with("members"))
        .expect("a members line");
    line.split('"')
        .skip(1)
        .step_by(2)
        .map(str::to_string)
        .collect()
}

/// The module names of a crate: `src/*.rs` files and `src/*/` folders, but its root.
fn modules(member: &str) -> BTreeSet<String> {
    let src = root().join(member).join("src");
    std::fs::read_dir(&src)
        .unwrap()
        .filter_map(|e| {
            let e = e.unwrap();
            let name = e.file_name().to_string_lossy().to_string();
            if e.file_type().unwrap().is_dir() {
                Some(name)
            } else {
                name.strip_suffix(".rs").map(str::to_string)
            }
        })
        .filter(|m| m != "lib" && m != "main")
        .collect()
}

/// The sections `### \`path\` ...`, by path, each with its text up to the next heading.
fn sections(text: &str) -> Vec<(String, String)> {
    text.split("\n### ")
        .skip(1)
        .filter_map(|s| {
            let (head, body) = s.split_once('\n')?;
            let path = head.strip_prefix('`')?.split('`').next()?.to_string();
            let body = body.split("\n## ").next().unwrap_or(body);
            Some((path, body.to_string()))
        })
        .collect()
}

/// Every name in backticks, with `x.rs`, `x/...` and `x::...` read as `x` too.
fn named(body: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for t in body.split('`').skip(1).step_by(2) {
        let t = t.trim().trim_end_matches('/');
        out.insert(t.to_string());
        out.insert(t.trim_end_matches(".rs").to_string());
        out.insert(
            t.split('/')
                .next()
                .unwrap_or(t)
                .trim_end_matches(".rs")
                .to_string(),
        );
        out.insert(t.split("::").next().unwrap_or(t).to_string());
    }
    out
}

#[test]
fn the_codemap_names_every_crate_and_module() {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let codemap = text
        .split("## Codemap")
        .nth(1)
        .and_then(|t| t.split("```text").nth(1))
        .and_then(|t| t.split("```").next())
        .expect("a codemap block");
    let members = members();
    assert!(members.len() > 10, "{members:?}");
    for m in &members {
        assert!(
            codemap.lines().any(|l| l.starts_with(&format!("{m}/"))),
            "ARCHITECTURE.md's codemap has no line for {m}/"
        );
    }
    let mut checked = 0;
    for (path, body) in &sections(&text) {
        assert!(
            members.contains(path),
            "ARCHITECTURE.md has a section for {path}, which is not a workspace member"
        );
        let modules = modules(path);
        let named = named(body);
        for m in &modules {
            assert!(
                named.contains(m),
                "ARCHITECTURE.md's section {path} does not name its module `{m}`"
            );
        }
        // A module table's rows name modules that exist (or the crate root, or a file of
        // the project such as the Python package's).
        for row in body.lines().filter(|l| l.starts_with("| `")) {
            let name = row[3..].split('`').next().unwrap();
            let exists = name == "lib"
                || modules.contains(name.split('/').next().unwrap().trim_end_matches(".rs"))
                || root().join(path).join("src").join(name).exists()
                || root().join(name).exists();
            assert!(
                exists,
                "ARCHITECTURE.md's section {path} has a row for `{name}`, which is not there"
            );
        }
        checked += 1;
    }
    assert!(checked >= 10, "{checked} sections checked");
}
