//! The architecture of ARCHITECTURE.md, checked on the sources: no import circle among the
//! top-level modules of any crate, and none of the forbidden edges (the engine doing I/O or
//! async, the lifecycle knowing SQL or HTTP, the stores reaching up to the API or the job
//! runner, axum outside the API, ...).
//!
//! Each `.rs` file under a crate's `src/` belongs to a top-level module (`src/store/sqlite/
//! jobs.rs` to `store`). Its code, without comments and string literals, is read as tokens;
//! every path that starts with `crate::` names a top-level module, or an item the crate root
//! re-exports (`crate::Case` is `case::Case`), and every `name::` path at the start of a path
//! names what the file uses of another crate (`axum::`, `std::fs::`, `std::{fs, io}`). That is
//! what a reader (and rustc) sees as the file's dependencies; trait impls used without an
//! import are not, which ARCHITECTURE.md says where it matters.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The workspace's crates: name and source folder.
const CRATES: [(&str, &str); 6] = [
    ("boneset", "src"),
    ("boneset-engine", "crates/engine/src"),
    ("boneset-io", "crates/io/src"),
    ("boneset-synth", "crates/synth/src"),
    ("boneset-eval", "crates/eval/src"),
    ("boneset-testkit", "crates/testkit/src"),
];

// ---- reading the sources -----------------------------------------------------------------

/// The code of a Rust file with comments, string and character literals blanked out (so
/// that `crate::` in a doc comment or a message is no import).
fn code_only(text: &str) -> String {
    let c: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let ident = |ch: char| ch.is_alphanumeric() || ch == '_';
    while i < c.len() {
        let next = c.get(i + 1).copied();
        if c[i] == '/' && next == Some('/') {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if c[i] == '/' && next == Some('*') {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
            out.push(' ');
        } else if c[i] == 'r'
            && (i == 0 || !ident(c[i - 1]) || (c[i - 1] == 'b' && (i < 2 || !ident(c[i - 2]))))
            && matches!(next, Some('#') | Some('"'))
        {
            // A raw string r"..." / r#"..."# (or an identifier starting with r).
            let mut j = i + 1;
            let mut hashes = 0;
            while c.get(j) == Some(&'#') {
                hashes += 1;
                j += 1;
            }
            if c.get(j) != Some(&'"') {
                out.push(c[i]);
                i += 1;
                continue;
            }
            j += 1;
            loop {
                if j >= c.len() {
                    break;
                }
                if c[j] == '"' && (0..hashes).all(|k| c.get(j + 1 + k) == Some(&'#')) {
                    j += 1 + hashes;
                    break;
                }
                j += 1;
            }
            out.push_str("\"\"");
            i = j;
        } else if c[i] == '"' {
            i += 1;
            while i < c.len() && c[i] != '"' {
                if c[i] == '\\' {
                    i += 1;
                }
                i += 1;
            }
            i += 1;
            out.push_str("\"\"");
        } else if c[i] == '\'' {
            // A character literal ('a', '\n', '\u{1F600}') or a lifetime ('a).
            if next == Some('\\') {
                i += 2;
                while i < c.len() && c[i] != '\'' {
                    i += 1;
                }
                i += 1;
                out.push_str("' '");
            } else if c.get(i + 2) == Some(&'\'') {
                i += 3;
                out.push_str("' '");
            } else {
                out.push('\'');
                i += 1;
            }
        } else {
            out.push(c[i]);
            i += 1;
        }
    }
    out
}

/// Identifiers, `::` and single punctuation characters.
fn tokens(code: &str) -> Vec<String> {
    let c: Vec<char> = code.chars().collect();
    let mut t = Vec::new();
    let mut i = 0;
    while i < c.len() {
        if c[i].is_alphanumeric() || c[i] == '_' {
            let s = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            t.push(c[s..i].iter().collect());
        } else if c[i] == ':' && c.get(i + 1) == Some(&':') {
            t.push("::".to_string());
            i += 2;
        } else {
            if !c[i].is_whitespace() {
                t.push(c[i].to_string());
            }
            i += 1;
        }
    }
    t
}

/// The first segments of every path that starts with `root::`: `crate::a::b` and
/// `crate::{a, b::{c, d}}` give `a` and `b`.
fn after(tokens: &[String], root: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    for i in 0..tokens.len() {
        let starts = tokens[i] == root
            && tokens.get(i + 1).map(String::as_str) == Some("::")
            && (i == 0 || tokens[i - 1] != "::");
        if !starts {
            continue;
        }
        match tokens.get(i + 2).map(String::as_str) {
            Some("{") => {
                let mut depth = 0;
                let mut element_start = true;
                for t in &tokens[i + 2..] {
                    match t.as_str() {
                        "{" => {
                            depth += 1;
                            element_start = depth == 1;
                        }
                        "}" => {
                            depth -= 1;
                            if depth == 0 {
                                break;
                            }
                        }
                        "," if depth == 1 => element_start = true,
                        name if depth == 1 && element_start => {
                            if name != "self" && name != "*" {
                                found.insert(name.to_string());
                            }
                            element_start = false;
                        }
                        _ => {}
                    }
                }
            }
            Some(name) if name != "*" => {
                found.insert(name.to_string());
            }
            _ => {}
        }
    }
    found
}

/// Whether the tokens use the crate `name` (a path `name::...`, or `use name;`).
fn uses_crate(tokens: &[String], name: &str) -> bool {
    !after(tokens, name).is_empty()
        || tokens
            .windows(3)
            .any(|w| w[0] == "use" && w[1] == name && (w[2] == ";" || w[2] == "as"))
}

/// One source file.
struct Source {
    /// Its path in the repository.
    path: String,
    /// Its module path in the crate (empty for the crate root).
    module: Vec<String>,
    tokens: Vec<String>,
}

impl Source {
    /// Its top-level module, `None` for the crate root.
    fn top(&self) -> Option<&str> {
        self.module.first().map(String::as_str)
    }
}

fn rs_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rs_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The library sources of a crate (a binary's `main.rs` is above every module: left out).
fn sources(src: &str) -> Vec<Source> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = root.join(src);
    let mut files = Vec::new();
    rs_files(&dir, &mut files);
    files
        .into_iter()
        .filter(|p| !(p.parent() == Some(dir.as_path()) && p.ends_with("main.rs")))
        .map(|p| {
            let rel = p.strip_prefix(&dir).unwrap().with_extension("");
            let mut module: Vec<String> = rel
                .iter()
                .map(|s| s.to_string_lossy().into_owned())
                .collect();
            if matches!(module.last().map(String::as_str), Some("mod" | "lib")) {
                module.pop();
            }
            let text = std::fs::read_to_string(&p).unwrap();
            Source {
                path: p.strip_prefix(root).unwrap().display().to_string(),
                module,
                tokens: tokens(&code_only(&text)),
            }
        })
        .collect()
}

/// The import graph among a crate's top-level modules, each edge with a file that makes it.
type Graph = BTreeMap<String, BTreeMap<String, String>>;

/// The top-level modules of a crate and the edges between them. `crate::Name` for a name
/// the crate root re-exports (`pub use module::{Name, ...}`) is an edge to that module.
fn graph(sources: &[Source]) -> (BTreeSet<String>, Graph) {
    let modules: BTreeSet<String> = sources
        .iter()
        .filter_map(|s| s.top().map(str::to_string))
        .collect();
    let mut reexports: BTreeMap<String, String> = BTreeMap::new();
    if let Some(root) = sources.iter().find(|s| s.module.is_empty()) {
        let t = &root.tokens;
        for i in 0..t.len() {
            if t[i] == "pub" && t.get(i + 1).map(String::as_str) == Some("use") {
                let Some(m) = t.get(i + 2).filter(|m| modules.contains(*m)) else {
                    continue;
                };
                let end = t[i..]
                    .iter()
                    .position(|x| x == ";")
                    .map_or(t.len(), |e| i + e);
                for name in &t[i + 3..end] {
                    if name.chars().next().is_some_and(|c| c.is_alphabetic()) {
                        reexports.entry(name.clone()).or_insert_with(|| m.clone());
                    }
                }
            }
        }
    }
    let mut edges = Graph::new();
    for s in sources {
        let Some(from) = s.top() else { continue };
        for name in after(&s.tokens, "crate") {
            let to = if modules.contains(&name) {
                Some(&name)
            } else {
                reexports.get(&name)
            };
            if let Some(to) = to.filter(|to| to.as_str() != from) {
                edges
                    .entry(from.to_string())
                    .or_default()
                    .entry(to.clone())
                    .or_insert_with(|| s.path.clone());
            }
        }
    }
    (modules, edges)
}

/// The import circles: each strongly connected set of two or more modules, as one closed
/// path through it (`a -> b -> c -> a`).
fn circles(modules: &BTreeSet<String>, edges: &Graph) -> Vec<Vec<String>> {
    // Tarjan's algorithm, recursive (a few dozen modules).
    struct T<'a> {
        edges: &'a Graph,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        sets: Vec<Vec<&'a str>>,
    }
    fn visit<'a>(t: &mut T<'a>, v: &'a str) {
        let n = t.index.len();
        t.index.insert(v, n);
        t.low.insert(v, n);
        t.stack.push(v);
        if let Some(next) = t.edges.get(v) {
            for w in next.keys() {
                let w = w.as_str();
                if !t.index.contains_key(w) {
                    visit(t, w);
                    let lw = t.low[w];
                    let lv = t.low.get_mut(v).unwrap();
                    *lv = (*lv).min(lw);
                } else if t.stack.contains(&w) {
                    let iw = t.index[w];
                    let lv = t.low.get_mut(v).unwrap();
                    *lv = (*lv).min(iw);
                }
            }
        }
        if t.low[v] == t.index[v] {
            let mut set = Vec::new();
            while let Some(w) = t.stack.pop() {
                set.push(w);
                if w == v {
                    break;
                }
            }
            if set.len() > 1 {
                t.sets.push(set);
            }
        }
    }
    let mut t = T {
        edges,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        sets: Vec::new(),
    };
    for m in modules {
        if !t.index.contains_key(m.as_str()) {
            visit(&mut t, m);
        }
    }
    // One closed path per set: breadth-first from its smallest member back to itself.
    t.sets
        .iter()
        .map(|set| {
            let inside: BTreeSet<&str> = set.iter().copied().collect();
            let start = *inside.iter().next().unwrap();
            let mut prev: BTreeMap<&str, &str> = BTreeMap::new();
            let mut queue = std::collections::VecDeque::from([start]);
            let mut last = start;
            'search: while let Some(v) = queue.pop_front() {
                for w in edges.get(v).into_iter().flat_map(|e| e.keys()) {
                    let w = w.as_str();
                    if !inside.contains(w) {
                        continue;
                    }
                    if w == start {
                        last = v;
                        break 'search;
                    }
                    if !prev.contains_key(w) {
                        prev.insert(w, v);
                        queue.push_back(w);
                    }
                }
            }
            let mut path = vec![start.to_string()];
            let mut v = last;
            while v != start {
                path.push(v.to_string());
                v = prev[v];
            }
            path.push(start.to_string());
            path.reverse();
            path
        })
        .collect()
}

fn describe(path: &[String], edges: &Graph) -> String {
    path.windows(2)
        .map(|w| format!("{} -> {} ({})", w[0], w[1], edges[&w[0]][&w[1]]))
        .collect::<Vec<_>>()
        .join(", ")
}

// ---- the rules ---------------------------------------------------------------------------

#[test]
fn no_crate_has_an_import_circle_among_its_modules() {
    let mut found = Vec::new();
    let mut counted = 0;
    for (name, src) in CRATES {
        let s = sources(src);
        let (modules, edges) = graph(&s);
        counted += modules.len();
        for c in circles(&modules, &edges) {
            found.push(format!("{name}: {}", describe(&c, &edges)));
        }
    }
    assert!(
        counted > 40,
        "only {counted} modules found: is the layout as expected?"
    );
    assert!(
        found.is_empty(),
        "import circles (each edge with a file that makes it):\n{}",
        found.join("\n")
    );
}

/// `(file's top-level module or "*" for every file, crate or path it must not use)`, per
/// crate. A forbidden `crate::x` is the module `x`; anything else is a path root
/// (`axum`, `std::fs`).
fn forbidden(krate: &str) -> Vec<(&'static str, &'static str, &'static str)> {
    // (module, forbidden, why)
    const IO: [&str; 5] = ["std::fs", "std::net", "std::process", "std::env", "std::io"];
    const ASYNC: [&str; 6] = [
        "tokio",
        "futures",
        "futures_util",
        "async_trait",
        "axum",
        "sqlx",
    ];
    let mut rules = Vec::new();
    match krate {
        "boneset-engine" => {
            for p in IO {
                rules.push(("*", p, "the engine does no I/O"));
            }
            for p in ASYNC {
                rules.push(("*", p, "the engine is not async"));
            }
            for p in [
                "reqwest",
                "boneset_io",
                "boneset_synth",
                "boneset_eval",
                "boneset",
            ] {
                rules.push(("*", p, "the engine is the bottom crate"));
            }
        }
        "boneset-io" => {
            for p in ASYNC {
                rules.push(("*", p, "io reads and writes files, not the service's async"));
            }
            for p in ["boneset_synth", "boneset_eval", "boneset"] {
                rules.push(("*", p, "io sits on the engine only"));
            }
        }
        "boneset-synth" => {
            for p in ["boneset_eval", "boneset", "tokio", "axum", "sqlx"] {
                rules.push(("*", p, "the generator sits on the engine and io only"));
            }
        }
        "boneset-eval" => {
            for p in ["boneset", "tokio", "axum", "sqlx"] {
                rules.push(("*", p, "the offline tools do not use the service"));
            }
        }
        "boneset" => {
            for p in ["boneset_eval", "boneset_synth"] {
                rules.push((
                    "*",
                    p,
                    "the offline tools are for the binary (main.rs), not the service library",
                ));
            }
            for p in [
                "crate::store",
                "crate::api",
                "crate::jobs",
                "crate::problem",
                "crate::cases",
                "crate::config",
                "axum",
                "http",
                "sqlx",
                "reqwest",
                "tokio",
            ] {
                rules.push(("lifecycle", p, "lifecycle: pure, no SQL, no HTTP"));
            }
            for p in [
                "crate::api",
                "crate::jobs",
                "crate::export",
                "crate::cases",
                "crate::serve",
                "crate::metrics",
                "axum",
                "http",
                "reqwest",
            ] {
                rules.push(("store", p, "stores persist, never decide or answer"));
            }
            for p in ["crate::store", "crate::api", "crate::jobs", "axum", "sqlx"] {
                rules.push(("problem", p, "a problem is a document, sent by the API"));
            }
            for m in [
                "cases",
                "config",
                "export",
                "jobs",
                "lifecycle",
                "metrics",
                "problem",
                "store",
                "util",
            ] {
                rules.push((
                    m,
                    "axum",
                    "only api/ (and serve, which starts it) knows HTTP",
                ));
                rules.push((m, "crate::api", "nothing below the API uses it"));
                rules.push((m, "crate::serve", "nothing below serve uses it"));
            }
            for m in [
                "api",
                "cases",
                "config",
                "export",
                "lifecycle",
                "metrics",
                "problem",
            ] {
                rules.push((m, "sqlx", "only the stores know SQL"));
            }
            for m in [
                "api",
                "cases",
                "config",
                "export",
                "lifecycle",
                "metrics",
                "problem",
                "store",
                "util",
            ] {
                rules.push((
                    m,
                    "reqwest",
                    "outbound HTTP (webhooks, DICOMweb pushes) is the job runner's",
                ));
            }
        }
        _ => {}
    }
    rules
}

/// Whether a file's tokens use `what` (`crate::x`, `std::fs`, `axum`).
fn file_uses(tokens: &[String], what: &str) -> bool {
    match what.split_once("::") {
        Some((root, name)) => after(tokens, root).contains(name),
        None => uses_crate(tokens, what),
    }
}

#[test]
fn no_module_uses_what_its_layer_must_not() {
    let mut broken = Vec::new();
    for (krate, src) in CRATES {
        let rules = forbidden(krate);
        for s in sources(src) {
            for (module, what, why) in &rules {
                let applies = *module == "*" || s.top() == Some(*module);
                if applies && file_uses(&s.tokens, what) {
                    broken.push(format!("{}: uses {what} ({why})", s.path));
                }
            }
            if krate == "boneset-engine" {
                for kw in ["async", "await"] {
                    if s.tokens.iter().any(|t| t == kw) {
                        broken.push(format!("{}: `{kw}` (the engine is not async)", s.path));
                    }
                }
            }
        }
    }
    assert!(broken.is_empty(), "forbidden edges:\n{}", broken.join("\n"));
}

/// The engine's dependencies in its Cargo.toml: nothing that does I/O or async.
#[test]
fn the_engine_depends_on_no_io_or_async_crate() {
    let toml = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/engine/Cargo.toml"),
    )
    .unwrap();
    let deps: Vec<&str> = toml
        .split("\n[")
        .find(|s| s.starts_with("dependencies]"))
        .expect("crates/engine/Cargo.toml has [dependencies]")
        .lines()
        .skip(1)
        .filter_map(|l| l.split(['=', '.', ' ']).next())
        .filter(|n| !n.is_empty() && !n.starts_with('#'))
        .collect();
    assert!(deps.contains(&"nalgebra"), "{deps:?}");
    for bad in [
        "tokio",
        "futures",
        "axum",
        "hyper",
        "tower",
        "sqlx",
        "reqwest",
        "boneset-io",
        "boneset-synth",
        "boneset-eval",
        "boneset",
    ] {
        assert!(
            !deps
                .iter()
                .any(|d| *d == bad || d.starts_with(&format!("{bad}-"))),
            "the engine depends on {bad}"
        );
    }
}

// ---- the checker on known input ----------------------------------------------------------

fn source(path: &str, module: &[&str], text: &str) -> Source {
    Source {
        path: path.to_string(),
        module: module.iter().map(|s| s.to_string()).collect(),
        tokens: tokens(&code_only(text)),
    }
}

/// The reader finds imports in every form and none in comments or strings, and a circle
/// closed through a root re-export is reported with its edges.
#[test]
fn the_checker_sees_imports_and_circles() {
    let t = tokens(&code_only(
        "use crate::{a::{X, Y}, b, self};\n\
         // use crate::hidden;\n\
         /* crate::block */ let s = \"crate::string\"; let r = r#\"crate::raw\"#;\n\
         let c = '\"'; fn f<'a>(x: &'a str) { crate::c::f(); std::fs::read(x); }\n\
         use std::{io::Write, net};",
    ));
    assert_eq!(after(&t, "crate"), ["a", "b", "c"].map(String::from).into());
    assert_eq!(
        after(&t, "std"),
        ["fs", "io", "net"].map(String::from).into()
    );
    assert!(file_uses(&t, "std::fs") && !file_uses(&t, "std::env") && !file_uses(&t, "axum"));
    let crate_sources = [
        source(
            "lib.rs",
            &[],
            "pub mod a; pub mod b; pub mod c; pub use c::{Thing, Other};",
        ),
        source("a.rs", &["a"], "use crate::b::B;"),
        source("b/mod.rs", &["b"], "use crate::Thing;"),
        source(
            "b/inner.rs",
            &["b", "inner"],
            "use super::B; use crate::b::C;",
        ),
        source("c.rs", &["c"], "fn f() { crate::a::g() }"),
    ];
    let (modules, edges) = graph(&crate_sources);
    assert_eq!(modules.len(), 3);
    let found = circles(&modules, &edges);
    assert_eq!(found, vec![vec!["a", "b", "c", "a"]]);
    assert_eq!(
        describe(&found[0], &edges),
        "a -> b (a.rs), b -> c (b/mod.rs), c -> a (c.rs)"
    );
    let acyclic = [
        source("lib.rs", &[], "pub mod a; pub mod b;"),
        source("a.rs", &["a"], "use crate::b::B;"),
        source("b.rs", &["b"], "// crate::a::A\nfn g() {}"),
    ];
    let (modules, edges) = graph(&acyclic);
    assert!(circles(&modules, &edges).is_empty());
}
