//! The workspace's own Rust sources, as the tree checks read them (`tests/module_graph.rs`,
//! `tests/tree_size.rs`): which files there are, which hold tests only, and their code without
//! comments and string contents.

use std::fs;
use std::path::{Path, PathBuf};

/// The library crates' source directories.
pub const CRATE_SOURCES: &[&str] = &[
    "src",
    "common/src",
    "envs/src",
    "transport/src",
    "actor/src",
    "learner/src",
    "mutate/src",
];

/// Directories of the workspace that hold no source of its own.
const NOT_SOURCES: &[&str] = &["target", "vendor", ".venv", ".git", "studies"];

/// Every `.rs` file under `dir`, but for [`NOT_SOURCES`] at the workspace root.
pub fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut out = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(dir) = pending.pop() {
        for entry in fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                let skipped = path.parent() == Some(root)
                    && NOT_SOURCES.iter().any(|n| path.file_name().unwrap() == *n);
                if !skipped {
                    pending.push(path);
                }
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

/// Whether a file holds tests only (`tests.rs`, `*_tests.rs`, anything under a `tests/`).
pub fn is_test_file(path: &Path) -> bool {
    let name = path.file_name().unwrap().to_string_lossy();
    name == "tests.rs"
        || name.ends_with("_tests.rs")
        || path.components().any(|c| c.as_os_str() == "tests")
}

/// `text` up to its `#[cfg(test)]` test module, if any.
pub fn without_tests(text: &str) -> &str {
    match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => text,
    }
}

/// `code` with its comments removed and its string and character literals emptied, every
/// newline kept: braces and `fn`s in what remains are the code's own.
pub fn code_only(code: &str) -> String {
    let b = code.as_bytes();
    let mut out = String::with_capacity(code.len());
    let newlines = |s: &[u8]| "\n".repeat(s.iter().filter(|&&c| c == b'\n').count());
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            i += b[i..]
                .iter()
                .position(|&c| c == b'\n')
                .unwrap_or(b.len() - i);
        } else if b[i..].starts_with(b"/*") {
            let end = i + 2 + find(&b[i + 2..], b"*/").map_or(b.len() - i - 2, |e| e + 2);
            out += &newlines(&b[i..end]);
            i = end;
        } else if b[i] == b'r' && raw_prefix(b, i) && raw_string_hashes(&b[i + 1..]).is_some() {
            let hashes = raw_string_hashes(&b[i + 1..]).unwrap();
            let start = i + 2 + hashes;
            let close = [b"\"".as_slice(), &vec![b'#'; hashes]].concat();
            let end =
                start + find(&b[start..], &close).map_or(b.len() - start, |e| e + close.len());
            out += "\"\"";
            out += &newlines(&b[i..end]);
            i = end;
        } else if b[i] == b'"' {
            let mut j = i + 1;
            while j < b.len() && b[j] != b'"' {
                j += if b[j] == b'\\' { 2 } else { 1 };
            }
            out += "\"\"";
            out += &newlines(&b[i..j.min(b.len())]);
            i = j + 1;
        } else if b[i] == b'\'' && char_literal_len(&b[i..]).is_some() {
            out += "' '";
            i += char_literal_len(&b[i..]).unwrap();
        } else {
            let len = code[i..].chars().next().unwrap().len_utf8();
            out += &code[i..i + len];
            i += len;
        }
    }
    out
}

/// Where `needle` first occurs in `haystack`.
fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// Whether the `r` at `i` can start a raw string: `r"`, `br"`, not the end of a name.
fn raw_prefix(b: &[u8], i: usize) -> bool {
    let ident = |c: u8| c.is_ascii_alphanumeric() || c == b'_';
    match i {
        0 => true,
        1 => !ident(b[0]) || b[0] == b'b',
        _ => !ident(b[i - 1]) || (b[i - 1] == b'b' && !ident(b[i - 2])),
    }
}

/// The `#`s of a raw string whose `r` came just before `b` (`r"`, `r#"`, ...), if it is one.
fn raw_string_hashes(b: &[u8]) -> Option<usize> {
    let hashes = b.iter().take_while(|&&c| c == b'#').count();
    (b.get(hashes) == Some(&b'"')).then_some(hashes)
}

/// The length of the character literal `b` starts with (`'a'`, `'\n'`, `'\u{7f}'`, `'{'`),
/// if it starts with one rather than a lifetime.
fn char_literal_len(b: &[u8]) -> Option<usize> {
    match b.get(1)? {
        // The escaped character, then the closing quote: `'\''`, `'\n'`, `'\u{7f}'`.
        b'\\' => b.get(3..)?.iter().position(|&c| c == b'\'').map(|e| e + 4),
        _ => {
            let text = std::str::from_utf8(&b[1..b.len().min(6)])
                .unwrap_or_else(|e| std::str::from_utf8(&b[1..1 + e.valid_up_to()]).unwrap());
            let c = text.chars().next()?;
            (text[c.len_utf8()..].starts_with('\'')).then(|| 2 + c.len_utf8())
        }
    }
}

/// A function with a body in some code: its name, its first line (from 1) and its length in
/// lines, from its `fn` to its closing brace.
#[derive(Debug, PartialEq, Eq)]
pub struct Function {
    pub name: String,
    pub line: usize,
    pub lines: usize,
}

/// Every function with a body in `code` (as [`code_only`] leaves it), nested ones included.
pub fn functions(code: &str) -> Vec<Function> {
    let b = code.as_bytes();
    let mut out = Vec::new();
    let mut from = 0;
    while let Some(at) = find(&b[from..], b"fn ").map(|i| i + from) {
        from = at + 3;
        if at > 0 && (b[at - 1].is_ascii_alphanumeric() || b[at - 1] == b'_') {
            continue;
        }
        let name: String = code[at + 3..]
            .trim_start()
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect();
        if name.is_empty() {
            continue;
        }
        // The signature ends at the body's `{`, or at `;` for a declaration without one.
        let Some(open) = b[at..].iter().position(|&c| c == b'{' || c == b';') else {
            continue;
        };
        let open = at + open;
        if b[open] == b';' {
            continue;
        }
        let mut depth = 0;
        let mut close = open;
        for (j, &c) in b[open..].iter().enumerate() {
            match c {
                b'{' => depth += 1,
                b'}' => {
                    depth -= 1;
                    if depth == 0 {
                        close = open + j;
                        break;
                    }
                }
                _ => {}
            }
        }
        let line_of = |i: usize| b[..i].iter().filter(|&&c| c == b'\n').count() + 1;
        let line = line_of(at);
        out.push(Function {
            name,
            line,
            lines: line_of(close) - line + 1,
        });
    }
    out
}
