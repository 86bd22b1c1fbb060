//! The dependency direction of `docs/architecture.md` holds in the crates' manifests: every crate depends on
//! exactly the calico crates the map lists for it, the listed graph has no cycle, and no dev-dependency closes a
//! cycle (a crate's tests may use a crate beside or above it only if that crate does not depend on it).

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

type Graph = BTreeMap<String, BTreeSet<String>>;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the workspace root")
        .to_path_buf()
}

/// `(name, calico dependencies, calico dev-dependencies)` of every workspace member's manifest.
fn manifests(root: &Path) -> Vec<(String, BTreeSet<String>, BTreeSet<String>)> {
    let mut dirs: Vec<PathBuf> = fs::read_dir(root.join("crates"))
        .expect("crates/ exists")
        .flatten()
        .map(|e| e.path())
        .collect();
    dirs.push(root.join("xtask"));
    dirs.sort();
    let calico = |t: Option<&toml::Value>| -> BTreeSet<String> {
        t.and_then(toml::Value::as_table)
            .map(|t| t.keys().filter(|k| k.starts_with("calico-")).cloned().collect())
            .unwrap_or_default()
    };
    dirs.iter()
        .filter_map(|d| fs::read_to_string(d.join("Cargo.toml")).ok())
        .map(|text| {
            let m: toml::Table = toml::from_str(&text).expect("a manifest parses");
            let name = m["package"]["name"].as_str().expect("a package name").to_string();
            (
                name,
                calico(m.get("dependencies")),
                calico(m.get("dev-dependencies")),
            )
        })
        .collect()
}

/// The `crate ──► dep, dep` lines of the code block under `## Dependency direction` (`(none)` for none).
fn documented(architecture: &str) -> Graph {
    let section = architecture
        .split("## Dependency direction")
        .nth(1)
        .expect("docs/architecture.md has a `## Dependency direction` section");
    let block = section
        .split("```")
        .nth(1)
        .expect("the section holds a code block");
    block
        .lines()
        .filter_map(|line| line.split_once("──►"))
        .map(|(name, deps)| {
            let deps = deps.split('(').next().unwrap_or_default();
            let set = deps
                .split(',')
                .map(str::trim)
                .filter(|d| !d.is_empty())
                .map(str::to_string)
                .collect();
            (name.trim().to_string(), set)
        })
        .collect()
}

/// A crate of `graph` on a cycle, if there is one.
fn on_a_cycle(graph: &Graph) -> Option<String> {
    let reaches = |from: &str| -> BTreeSet<String> {
        let mut seen = BTreeSet::new();
        let mut stack: Vec<String> = graph.get(from).into_iter().flatten().cloned().collect();
        while let Some(n) = stack.pop() {
            if seen.insert(n.clone()) {
                stack.extend(graph.get(&n).into_iter().flatten().cloned());
            }
        }
        seen
    };
    graph.keys().find(|k| reaches(k).contains(*k)).cloned()
}

/// Everything `from` depends on, directly or not.
fn closure(graph: &Graph, from: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut stack = vec![from.to_string()];
    while let Some(n) = stack.pop() {
        for d in graph.get(&n).into_iter().flatten() {
            if seen.insert(d.clone()) {
                stack.push(d.clone());
            }
        }
    }
    seen
}

/// Every way the manifests disagree with the documented graph.
fn disagreements(docs: &Graph, crates: &[(String, BTreeSet<String>, BTreeSet<String>)]) -> Vec<String> {
    let mut out = Vec::new();
    let actual: Graph = crates.iter().map(|(n, d, _)| (n.clone(), d.clone())).collect();
    for (name, deps) in &actual {
        match docs.get(name) {
            None => out.push(format!(
                "{name} is not in docs/architecture.md's dependency direction"
            )),
            Some(listed) if listed != deps => out.push(format!(
                "{name} depends on {deps:?} but docs/architecture.md lists {listed:?}"
            )),
            Some(_) => {}
        }
    }
    for name in docs.keys().filter(|n| !actual.contains_key(*n)) {
        out.push(format!("docs/architecture.md lists {name}, which is not a crate"));
    }
    if let Some(c) = on_a_cycle(docs) {
        out.push(format!("the documented graph has a cycle through {c}"));
    }
    for (name, _, dev) in crates {
        for d in dev.iter().filter(|d| closure(&actual, d).contains(name)) {
            out.push(format!("{name}'s dev-dependency {d} depends on {name}: a cycle"));
        }
    }
    out
}

#[test]
fn the_manifests_follow_the_documented_dependency_direction() {
    let root = workspace_root();
    let architecture = fs::read_to_string(root.join("docs/architecture.md")).expect("the map exists");
    let problems = disagreements(&documented(&architecture), &manifests(&root));
    assert!(problems.is_empty(), "{problems:#?}");
}

#[test]
fn a_reversed_arrow_or_a_cycle_is_caught() {
    let doc = "## Dependency direction\n```text\na ──► b\nb ──► (none)\nc ──► a, b\n```\n";
    let set = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<BTreeSet<String>>();
    let ok = vec![
        ("a".to_string(), set(&["b"]), set(&[])),
        ("b".to_string(), set(&[]), set(&["c"])),
        ("c".to_string(), set(&["a", "b"]), set(&[])),
    ];
    let docs = documented(doc);
    assert_eq!(docs["c"], set(&["a", "b"]));
    let found = disagreements(&docs, &ok);
    assert_eq!(found.len(), 1, "b's tests use c, which depends on b: {found:?}");
    let mut reversed = ok.clone();
    reversed[1].2.clear();
    assert!(disagreements(&docs, &reversed).is_empty());
    reversed[0].1 = set(&[]);
    reversed[1].1 = set(&["a"]);
    let found = disagreements(&docs, &reversed);
    assert_eq!(found.len(), 2, "{found:?}");
    let cyclic = documented("## Dependency direction\n```\na ──► b\nb ──► a\n```");
    assert!(on_a_cycle(&cyclic).is_some());
}
