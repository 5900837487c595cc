//! Invariants of the source tree itself, checked by reading it: the layering that
//! ARCHITECTURE.md promises, and a repository that cites nothing a clone lacks.

use std::path::{Path, PathBuf};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// Every file under `dir` (relative to the root) whose name ends with one of `extensions`,
/// with its text; build outputs, git and the fuzz corpus are skipped.
fn files(dir: &str, extensions: &[&str]) -> Vec<(PathBuf, String)> {
    fn walk(path: &Path, extensions: &[&str], out: &mut Vec<(PathBuf, String)>) {
        let skip = [
            "target",
            ".git",
            "corpus",
            "artifacts",
            "__pycache__",
            ".venv",
        ];
        for entry in std::fs::read_dir(path).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            if path.is_dir() {
                if !skip.contains(&name.as_str()) {
                    walk(&path, extensions, out);
                }
            } else if extensions.iter().any(|e| name.ends_with(e)) {
                out.push((path.clone(), std::fs::read_to_string(&path).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(&Path::new(ROOT).join(dir), extensions, &mut out);
    assert!(!out.is_empty(), "no {extensions:?} files under {dir}");
    out
}

/// A Rust file's code outside its unit tests (which may read fixtures and spawn what they like),
/// without its comment lines (which may name what the code does not use).
fn outside_tests(text: &str) -> String {
    let code = text.split("#[cfg(test)]").next().unwrap();
    let lines = code.lines().filter(|l| !l.trim_start().starts_with("//"));
    lines.collect::<Vec<_>>().join("\n")
}

#[test]
fn core_knows_no_transport_no_async_and_no_service() {
    let forbidden = [
        "tokio",
        "axum",
        "tonic",
        "prost",
        "hyper",
        "crate::error",
        "crate::service",
        "crate::api",
        "crate::http",
        "crate::grpc",
        "crate::server",
    ];
    for (path, text) in files("src/core", &[".rs"]) {
        for word in forbidden {
            assert!(
                !outside_tests(&text).contains(word),
                "{} names {word}",
                path.display()
            );
        }
    }
}

#[test]
fn core_reads_files_only_to_load_models_and_keeps_no_threads() {
    for (path, text) in files("src/core", &[".rs"]) {
        let code = outside_tests(&text);
        // model.rs loads the models; golden.rs is the unit tests' reader of tests/golden/.
        if !path.ends_with("model.rs") && !path.ends_with("golden.rs") {
            assert!(
                !code.contains("std::fs"),
                "{} does file I/O",
                path.display()
            );
        }
        // Scoped helpers end with the call that borrowed them; nothing outlives it.
        assert!(
            !code.contains("thread::spawn"),
            "{} spawns a thread",
            path.display()
        );
        assert!(
            !code.contains("thread::Builder"),
            "{} spawns a thread",
            path.display()
        );
    }
}

#[test]
fn nothing_cites_a_document_outside_the_repository() {
    let extensions = [
        ".rs", ".py", ".md", ".sh", ".toml", ".proto", ".yaml", ".lua",
    ];
    let mut checked = 0;
    for dir in [
        "src",
        "tests",
        "training",
        "bench",
        "criterion",
        "docker",
        "docs",
        "fuzz",
        "scripts",
        "proto",
    ] {
        for (path, text) in files(dir, &extensions) {
            if path.ends_with("tidy.rs") {
                continue; // names what it looks for
            }
            for cited in ["DESIGN.md", "shared/paper"] {
                assert!(!text.contains(cited), "{} cites {cited}", path.display());
            }
            checked += 1;
        }
    }
    for top in ["README.md", "ARCHITECTURE.md", "BENCHMARKS.md"] {
        let text = std::fs::read_to_string(Path::new(ROOT).join(top)).unwrap();
        for cited in ["DESIGN.md", "shared/paper"] {
            assert!(!text.contains(cited), "{top} cites {cited}");
        }
        checked += 1;
    }
    assert!(checked > 50, "only {checked} files read");
}

/// The module a Rust file under `src/` is (`["core", "solver"]` for `src/core/solver/mod.rs`,
/// `[]` for the crate root).
fn module_of(path: &Path) -> Vec<String> {
    let relative = path.strip_prefix(Path::new(ROOT).join("src")).unwrap();
    let mut parts: Vec<String> = relative
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let file = parts.pop().unwrap();
    let stem = file.trim_end_matches(".rs");
    if !["mod", "lib", "main"].contains(&stem) {
        parts.push(stem.to_string());
    }
    parts
}

/// Every path a Rust file's code names from `crate::`, `super::` or `self::`, as absolute
/// segments, with `use` groups (`super::{a, b::c}`) expanded.
fn paths_named(code: &str, module: &[String]) -> Vec<Vec<String>> {
    fn tree(chars: &[char], mut i: usize, prefix: &[String], out: &mut Vec<Vec<String>>) -> usize {
        let mut path = prefix.to_vec();
        loop {
            if chars.get(i) == Some(&'{') {
                i += 1;
                loop {
                    while chars.get(i).is_some_and(|c| c.is_whitespace() || *c == ',') {
                        i += 1;
                    }
                    if chars.get(i).is_none_or(|c| *c == '}') {
                        return i + 1;
                    }
                    i = tree(chars, i, &path, out);
                }
            }
            let start = i;
            while chars
                .get(i)
                .is_some_and(|c| c.is_alphanumeric() || *c == '_')
            {
                i += 1;
            }
            if i == start {
                out.push(path);
                return i;
            }
            path.push(chars[start..i].iter().collect());
            if chars.get(i) == Some(&':') && chars.get(i + 1) == Some(&':') {
                i += 2;
            } else {
                out.push(path);
                return i;
            }
        }
    }
    let chars: Vec<char> = code.chars().collect();
    let mut out = Vec::new();
    let word_start = |i: usize| i == 0 || !(chars[i - 1].is_alphanumeric() || chars[i - 1] == '_');
    let mut i = 0;
    while i < chars.len() {
        let rest: String = chars[i..chars.len().min(i + 7)].iter().collect();
        if !word_start(i) {
            i += 1;
            continue;
        }
        let mut base: Vec<String> = module.to_vec();
        let mut j = i;
        if rest.starts_with("crate::") {
            base.clear();
            j += 7;
        } else if rest.starts_with("self::") {
            j += 6;
        } else if rest.starts_with("super::") {
            // A `mod.rs` is its directory's module (`module_of`): its `super` is the one above.
            while chars[j..].starts_with(&['s', 'u', 'p', 'e', 'r', ':', ':']) {
                base.pop();
                j += 7;
            }
        } else {
            i += 1;
            continue;
        }
        i = tree(&chars, j, &base, &mut out).max(i + 1);
    }
    out
}

/// Sibling modules of `src/` that name each other, directly or round a longer circle: each
/// module's subtree counts as one node among its siblings, and a parent may name its children
/// (and they their parent's items) without making a circle.
#[test]
fn no_module_of_src_names_a_sibling_that_names_it_back() {
    let sources = files("src", &[".rs"]);
    let modules: std::collections::BTreeSet<Vec<String>> =
        sources.iter().map(|(path, _)| module_of(path)).collect();
    // Edges between siblings, keyed by their parent.
    let mut edges: std::collections::BTreeMap<
        Vec<String>,
        std::collections::BTreeSet<(String, String)>,
    > = Default::default();
    for (path, text) in &sources {
        let from = module_of(path);
        for named in paths_named(&outside_tests(text), &from) {
            // The module the path ends in: its longest prefix that is a file of src/.
            let Some(to) = (0..=named.len())
                .rev()
                .map(|n| named[..n].to_vec())
                .find(|m| modules.contains(m))
            else {
                continue;
            };
            let common = from.iter().zip(&to).take_while(|(a, b)| a == b).count();
            if common < from.len() && common < to.len() {
                edges
                    .entry(from[..common].to_vec())
                    .or_default()
                    .insert((from[common].clone(), to[common].clone()));
            }
        }
    }
    assert!(
        edges.values().map(|e| e.len()).sum::<usize>() > 20,
        "the reader found too few names to judge: {edges:?}"
    );
    for (parent, siblings) in &edges {
        // A circle exists where some module reaches itself again by following edges.
        for (start, _) in siblings {
            let mut reached = vec![start.clone()];
            let mut trail: Vec<String> = Vec::new();
            while let Some(at) = reached.pop() {
                for (_, next) in siblings.iter().filter(|(a, _)| *a == at) {
                    assert!(
                        next != start,
                        "a circle among the modules of crate::{}: {start} -> .. -> {at} -> {start} (edges {siblings:?})",
                        parent.join("::")
                    );
                    if !trail.contains(next) {
                        trail.push(next.clone());
                        reached.push(next.clone());
                    }
                }
            }
        }
    }
}
