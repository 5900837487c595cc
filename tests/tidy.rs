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
        if !path.ends_with("model.rs") {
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
