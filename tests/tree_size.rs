//! Every source file of the workspace is short enough to read whole, and every function short
//! enough to read at once: no file over [`MAX_FILE_LINES`] lines and no function over
//! [`MAX_FUNCTION_LINES`] lines, tests aside (the files `util::source::is_test_file` names and
//! a file's `#[cfg(test)] mod tests`). Benches, examples and build scripts count as sources.

use std::fs;
use std::path::Path;

use util::source::{code_only, functions, is_test_file, rust_files, without_tests, Function};

mod util;

/// The most lines a source file may have.
const MAX_FILE_LINES: usize = 600;

/// The most lines a function may have, from its `fn` to its closing brace.
const MAX_FUNCTION_LINES: usize = 80;

/// Every non-test source file of the workspace, with its path from the root.
fn sources() -> Vec<(String, String)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let files: Vec<(String, String)> = rust_files(root)
        .into_iter()
        .filter(|f| !is_test_file(f.strip_prefix(root).unwrap()))
        .map(|f| {
            let rel = f.strip_prefix(root).unwrap().display().to_string();
            (rel, fs::read_to_string(&f).unwrap())
        })
        .collect();
    // The walk sees the whole workspace, and no vendored or built file.
    let paths: Vec<&str> = files.iter().map(|(p, _)| p.as_str()).collect();
    for expected in [
        "src/main.rs",
        "learner/src/lib.rs",
        "benches/learner.rs",
        "build.rs",
    ] {
        assert!(paths.contains(&expected), "{expected} not among {paths:?}");
    }
    assert!(
        !paths
            .iter()
            .any(|p| p.starts_with("vendor/") || p.starts_with("target/")),
        "{paths:?}"
    );
    files
}

#[test]
fn no_source_file_is_over_600_lines() {
    let long: Vec<String> = sources()
        .iter()
        .map(|(path, text)| (path, text.lines().count()))
        .filter(|(_, lines)| *lines > MAX_FILE_LINES)
        .map(|(path, lines)| format!("{path}: {lines} lines"))
        .collect();
    assert!(
        long.is_empty(),
        "source files over {MAX_FILE_LINES} lines (split them by concern):\n{}",
        long.join("\n")
    );
}

#[test]
fn no_function_is_over_80_lines() {
    let mut long = Vec::new();
    let mut seen = 0;
    for (path, text) in sources() {
        let found = functions(&code_only(without_tests(&text)));
        seen += found.len();
        for f in found.into_iter().filter(|f| f.lines > MAX_FUNCTION_LINES) {
            long.push(format!(
                "{path}:{} fn {}: {} lines",
                f.line, f.name, f.lines
            ));
        }
    }
    assert!(seen > 1000, "the check found only {seen} functions");
    assert!(
        long.is_empty(),
        "functions over {MAX_FUNCTION_LINES} lines (give their parts names of their own):\n{}",
        long.join("\n")
    );
}

#[test]
fn the_check_measures_functions_past_comments_and_literals() {
    let code = r####"
/// A doc comment's fn and { are not code.
pub fn outer(x: u32) -> u32 {
    let s = "a string's } and fn are not code";
    let r = r#"nor a raw string's "} fn"#;
    let c = '}';
    let q = ['\'','{'];
    let b = b'{';
    // } a comment
    /* a block } comment
       over lines */
    fn inner<'a>(y: &'a str) -> &'a str {
        y
    }
    x + 1
}

trait T {
    fn declared(&self);
    fn provided(&self) {}
}
"####;
    let found = functions(&code_only(code));
    let at = |name: &str| found.iter().find(|f| f.name == name).unwrap();
    assert_eq!(
        at("outer"),
        &Function {
            name: "outer".into(),
            line: 3,
            lines: 14
        }
    );
    assert_eq!(at("inner").lines, 3);
    assert_eq!(at("provided").lines, 1);
    assert!(!found.iter().any(|f| f.name == "declared"), "{found:?}");
    assert_eq!(found.len(), 3, "{found:?}");

    let long = format!("fn long() {{\n{}}}\n", "    step();\n".repeat(80));
    assert_eq!(functions(&long)[0].lines, 82);
}
