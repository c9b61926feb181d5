//! The shape of the source tree, read from the code's own imports: in every folder, the
//! rooms (its files and sub-folders, each sub-folder taken as a whole) import one another
//! without a circle, so they can be stacked with every import pointing down; and no
//! source file is longer than a reader can hold, tests aside.
//!
//! A module's imports are its `use` declarations and every `crate::` / `super::` /
//! `self::` path in its code (attributes and macro bodies included), each resolved to the
//! module that defines the item, through `pub use` re-exports. A folder's own `mod.rs`
//! is its front door: what it re-exports is not counted as the folder importing itself.
//! Test modules (`#[cfg(test)]`) are left out: a test may import whatever it checks.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use proc_macro2::{TokenStream, TokenTree};
use quote::ToTokens;
use syn::visit::Visit;

type ModPath = Vec<String>;

/// Lines a source file may have outside its test module.
const MAX_LINES: usize = 450;

#[derive(Default)]
struct Tree {
    /// Module -> the file it lives in (inline modules share their file).
    files: BTreeMap<ModPath, PathBuf>,
    /// Module -> its child modules.
    children: BTreeMap<ModPath, Vec<ModPath>>,
    /// Module -> name -> the path a `pub use` gives that name.
    reexports: HashMap<ModPath, HashMap<String, ModPath>>,
    /// Module -> the absolute paths it names.
    paths: BTreeMap<ModPath, Vec<ModPath>>,
}

fn is_cfg_test(attrs: &[syn::Attribute]) -> bool {
    attrs.iter().any(|a| {
        a.path().is_ident("cfg")
            && a.meta.to_token_stream().to_string().replace(' ', "") == "cfg(test)"
    })
}

fn path_attr(attrs: &[syn::Attribute]) -> Option<String> {
    attrs.iter().find_map(|a| match &a.meta {
        syn::Meta::NameValue(nv) if nv.path.is_ident("path") => match &nv.value {
            syn::Expr::Lit(syn::ExprLit {
                lit: syn::Lit::Str(s),
                ..
            }) => Some(s.value()),
            _ => None,
        },
        _ => None,
    })
}

/// The absolute form of `segs` named in module `here`, or None for paths outside the
/// crate (std, dependencies, local names).
fn absolute(here: &ModPath, segs: &[String], tree: &Tree) -> Option<ModPath> {
    let first = segs.first()?;
    let mut base: ModPath;
    let mut rest = segs;
    match first.as_str() {
        "crate" => {
            base = vec![];
            rest = &segs[1..];
        }
        "super" | "self" => {
            base = here.clone();
            while let Some(s) = rest.first() {
                match s.as_str() {
                    "super" => {
                        base.pop();
                    }
                    "self" => {}
                    _ => break,
                }
                rest = &rest[1..];
            }
        }
        // A child module named without a prefix (`use child::Item` in edition 2018+).
        name => {
            let mut child = here.clone();
            child.push(name.to_string());
            if !tree.files.contains_key(&child) {
                return None;
            }
            base = here.clone();
        }
    }
    base.extend(rest.iter().cloned());
    Some(base)
}

fn use_leaves(prefix: &mut Vec<String>, t: &syn::UseTree, out: &mut Vec<(Vec<String>, String)>) {
    match t {
        syn::UseTree::Path(p) => {
            prefix.push(p.ident.to_string());
            use_leaves(prefix, &p.tree, out);
            prefix.pop();
        }
        syn::UseTree::Name(n) => {
            let name = n.ident.to_string();
            let mut full = prefix.clone();
            if name != "self" {
                full.push(name.clone());
            }
            let last = full.last().cloned().unwrap_or_default();
            out.push((full, last));
        }
        syn::UseTree::Rename(r) => {
            let mut full = prefix.clone();
            if r.ident != "self" {
                full.push(r.ident.to_string());
            }
            out.push((full, r.rename.to_string()));
        }
        syn::UseTree::Glob(_) => out.push((prefix.clone(), "*".into())),
        syn::UseTree::Group(g) => {
            for t in &g.items {
                use_leaves(prefix, t, out);
            }
        }
    }
}

/// `crate::a::b` / `super::a` / `self::a` paths written inside token streams
/// (attributes, macro bodies).
fn token_paths(ts: TokenStream, out: &mut Vec<Vec<String>>) {
    let tokens: Vec<TokenTree> = ts.into_iter().collect();
    let mut i = 0;
    while i < tokens.len() {
        if let TokenTree::Group(g) = &tokens[i] {
            token_paths(g.stream(), out);
            i += 1;
            continue;
        }
        // A path in a string: `#[serde(deserialize_with = "crate::a::f")]`.
        if let TokenTree::Literal(l) = &tokens[i] {
            let text = l.to_string();
            let inner = text.trim_matches('"');
            if text.starts_with('"')
                && ["crate::", "super::", "self::"]
                    .iter()
                    .any(|p| inner.starts_with(p))
            {
                out.push(inner.split("::").map(str::to_string).collect());
            }
            i += 1;
            continue;
        }
        let start = matches!(&tokens[i], TokenTree::Ident(id) if id == "crate" || id == "super" || id == "self");
        if !start {
            i += 1;
            continue;
        }
        let mut segs = vec![tokens[i].to_string()];
        let mut j = i + 1;
        while j + 2 < tokens.len() + 1 {
            let colons = matches!((tokens.get(j), tokens.get(j + 1)),
                (Some(TokenTree::Punct(a)), Some(TokenTree::Punct(b))) if a.as_char() == ':' && b.as_char() == ':');
            match (colons, tokens.get(j + 2)) {
                (true, Some(TokenTree::Ident(id))) => {
                    segs.push(id.to_string());
                    j += 3;
                }
                _ => break,
            }
        }
        if segs.len() > 1 {
            out.push(segs);
        }
        i = j.max(i + 1);
    }
}

/// Every path a module's code names, outside its use declarations and test modules.
#[derive(Default)]
struct PathCollector {
    paths: Vec<Vec<String>>,
}

impl<'ast> Visit<'ast> for PathCollector {
    fn visit_path(&mut self, p: &'ast syn::Path) {
        let segs: Vec<String> = p.segments.iter().map(|s| s.ident.to_string()).collect();
        if segs.len() > 1 {
            self.paths.push(segs);
        }
        syn::visit::visit_path(self, p);
    }
    fn visit_attribute(&mut self, a: &'ast syn::Attribute) {
        token_paths(a.meta.to_token_stream(), &mut self.paths);
    }
    fn visit_macro(&mut self, m: &'ast syn::Macro) {
        token_paths(m.tokens.clone(), &mut self.paths);
        syn::visit::visit_macro(self, m);
    }
    // Modules and uses are walked by `load_items`.
    fn visit_item_mod(&mut self, _: &'ast syn::ItemMod) {}
    fn visit_item_use(&mut self, _: &'ast syn::ItemUse) {}
}

struct RawUse {
    module: ModPath,
    public: bool,
    leaves: Vec<(Vec<String>, String)>,
}

fn load_items(
    tree: &mut Tree,
    uses: &mut Vec<RawUse>,
    raw_paths: &mut Vec<(ModPath, Vec<String>)>,
    module: &ModPath,
    file: &Path,
    items: &[syn::Item],
    dir: &Path,
) {
    for item in items {
        match item {
            syn::Item::Mod(m) if is_cfg_test(&m.attrs) => {}
            syn::Item::Mod(m) => {
                let mut child = module.clone();
                child.push(m.ident.to_string());
                tree.children
                    .entry(module.clone())
                    .or_default()
                    .push(child.clone());
                match &m.content {
                    Some((_, inner)) => {
                        tree.files.insert(child.clone(), file.to_path_buf());
                        let d = dir.join(m.ident.to_string());
                        load_items(tree, uses, raw_paths, &child, file, inner, &d);
                    }
                    None => {
                        let path = match path_attr(&m.attrs) {
                            Some(p) => file.parent().unwrap().join(p),
                            None => {
                                let flat = dir.join(format!("{}.rs", m.ident));
                                if flat.exists() {
                                    flat
                                } else {
                                    dir.join(m.ident.to_string()).join("mod.rs")
                                }
                            }
                        };
                        load_file(tree, uses, raw_paths, &child, &path);
                    }
                }
            }
            syn::Item::Use(u) => {
                let mut leaves = Vec::new();
                use_leaves(&mut vec![], &u.tree, &mut leaves);
                uses.push(RawUse {
                    module: module.clone(),
                    public: !matches!(u.vis, syn::Visibility::Inherited),
                    leaves,
                });
            }
            other => {
                let mut c = PathCollector::default();
                c.visit_item(other);
                raw_paths.extend(c.paths.into_iter().map(|p| (module.clone(), p)));
            }
        }
    }
}

fn load_file(
    tree: &mut Tree,
    uses: &mut Vec<RawUse>,
    raw_paths: &mut Vec<(ModPath, Vec<String>)>,
    module: &ModPath,
    path: &Path,
) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let parsed = syn::parse_file(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    tree.files.insert(module.clone(), path.to_path_buf());
    // A file's child modules live in the folder of its name (`a.rs` -> `a/`), or beside
    // it for `mod.rs` and the crate root.
    let stem = path.file_stem().unwrap().to_str().unwrap();
    let dir = match stem {
        "mod" | "lib" | "main" => path.parent().unwrap().to_path_buf(),
        _ => path.parent().unwrap().join(stem),
    };
    // Children are registered before paths are resolved, so files go first.
    load_items(tree, uses, raw_paths, module, path, &parsed.items, &dir);
}

impl Tree {
    fn read(root: &Path) -> Tree {
        let mut tree = Tree::default();
        let mut uses = Vec::new();
        let mut raw_paths = Vec::new();
        load_file(
            &mut tree,
            &mut uses,
            &mut raw_paths,
            &vec![],
            &root.join("lib.rs"),
        );
        for u in &uses {
            for (segs, name) in &u.leaves {
                if let Some(abs) = absolute(&u.module, segs, &tree) {
                    if u.public && name != "*" {
                        tree.reexports
                            .entry(u.module.clone())
                            .or_default()
                            .insert(name.clone(), abs.clone());
                    }
                    tree.paths.entry(u.module.clone()).or_default().push(abs);
                }
            }
        }
        for (m, segs) in raw_paths {
            if let Some(abs) = absolute(&m, &segs, &tree) {
                tree.paths.entry(m).or_default().push(abs);
            }
        }
        tree
    }

    /// The module that defines what `path` names: its longest prefix that is a module,
    /// followed through that module's `pub use` of the next name.
    fn defining_module(&self, path: &[String], hops: usize) -> ModPath {
        let mut m: ModPath = vec![];
        let mut i = 0;
        while i < path.len() {
            let mut next = m.clone();
            next.push(path[i].clone());
            if !self.files.contains_key(&next) {
                break;
            }
            m = next;
            i += 1;
        }
        if i < path.len() && hops < 16 {
            if let Some(target) = self.reexports.get(&m).and_then(|r| r.get(&path[i])) {
                let mut t = target.clone();
                t.extend(path[i + 1..].iter().cloned());
                return self.defining_module(&t, hops + 1);
            }
        }
        m
    }

    /// module -> the modules it imports (itself excluded).
    fn imports(&self) -> BTreeMap<ModPath, BTreeSet<ModPath>> {
        let mut out: BTreeMap<ModPath, BTreeSet<ModPath>> = BTreeMap::new();
        for (m, paths) in &self.paths {
            for p in paths {
                let t = self.defining_module(p, 0);
                if &t != m {
                    out.entry(m.clone()).or_default().insert(t);
                }
            }
        }
        out
    }
}

fn name(m: &[String]) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        m.join("::")
    }
}

/// The child of `parent` that holds `m` (None: `m` is `parent` or outside it).
fn room_of(m: &[String], parent: &[String]) -> Option<ModPath> {
    (m.len() > parent.len() && m.starts_with(parent)).then(|| m[..parent.len() + 1].to_vec())
}

/// Strongly connected components with more than one room (Tarjan).
fn circles(nodes: &[ModPath], edges: &BTreeMap<ModPath, BTreeSet<ModPath>>) -> Vec<Vec<ModPath>> {
    struct S<'a> {
        edges: &'a BTreeMap<ModPath, BTreeSet<ModPath>>,
        index: HashMap<ModPath, usize>,
        low: HashMap<ModPath, usize>,
        stack: Vec<ModPath>,
        on: BTreeSet<ModPath>,
        out: Vec<Vec<ModPath>>,
    }
    fn connect(s: &mut S, v: &ModPath) {
        let i = s.index.len();
        s.index.insert(v.clone(), i);
        s.low.insert(v.clone(), i);
        s.stack.push(v.clone());
        s.on.insert(v.clone());
        for w in s.edges.get(v).cloned().unwrap_or_default() {
            if !s.index.contains_key(&w) {
                connect(s, &w);
                let l = s.low[v].min(s.low[&w]);
                s.low.insert(v.clone(), l);
            } else if s.on.contains(&w) {
                let l = s.low[v].min(s.index[&w]);
                s.low.insert(v.clone(), l);
            }
        }
        if s.low[v] == s.index[v] {
            let mut comp = Vec::new();
            loop {
                let w = s.stack.pop().unwrap();
                s.on.remove(&w);
                let done = &w == v;
                comp.push(w);
                if done {
                    break;
                }
            }
            if comp.len() > 1 {
                s.out.push(comp);
            }
        }
    }
    let mut s = S {
        edges,
        index: HashMap::new(),
        low: HashMap::new(),
        stack: vec![],
        on: BTreeSet::new(),
        out: vec![],
    };
    for v in nodes {
        if !s.index.contains_key(v) {
            connect(&mut s, v);
        }
    }
    s.out
}

/// Every folder's circles, each with the imports that close it.
fn folder_circles(tree: &Tree) -> Vec<String> {
    let imports = tree.imports();
    let mut found = Vec::new();
    for (parent, kids) in &tree.children {
        let mut edges: BTreeMap<ModPath, BTreeSet<ModPath>> = BTreeMap::new();
        let mut why: BTreeMap<(ModPath, ModPath), BTreeSet<String>> = BTreeMap::new();
        for (m, targets) in &imports {
            let Some(a) = room_of(m, parent) else {
                continue;
            };
            for t in targets {
                let Some(b) = room_of(t, parent) else {
                    continue;
                };
                if a != b {
                    edges.entry(a.clone()).or_default().insert(b.clone());
                    why.entry((a.clone(), b.clone()))
                        .or_default()
                        .insert(format!("{} -> {}", name(m), name(t)));
                }
            }
        }
        for comp in circles(kids, &edges) {
            let rooms: BTreeSet<_> = comp.iter().cloned().collect();
            let mut lines = vec![format!(
                "a circle in `{}` between {:?}:",
                name(parent),
                comp.iter()
                    .map(|r| r.last().unwrap().as_str())
                    .collect::<Vec<_>>()
            )];
            for ((a, b), w) in &why {
                if rooms.contains(a) && rooms.contains(b) {
                    lines.extend(w.iter().map(|l| format!("    {l}")));
                }
            }
            found.push(lines.join("\n"));
        }
    }
    found
}

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

#[test]
fn no_folder_has_an_import_circle() {
    let tree = Tree::read(&src());
    // The reader sees the tree it is checking: a crate this size has dozens of modules.
    assert!(
        tree.files.len() > 80,
        "only {} modules read",
        tree.files.len()
    );
    let found = folder_circles(&tree);
    assert!(found.is_empty(), "\n{}", found.join("\n"));
}

/// The check itself, on a tree written for it: two rooms importing each other are found,
/// through a `pub use` re-export, in code, attributes and strings; a front door re-exporting
/// its rooms is not.
#[test]
fn the_check_finds_a_circle_through_reexports_and_attributes() {
    let dir = tempfile::tempdir().unwrap();
    let write = |p: &str, s: &str| {
        let path = dir.path().join(p);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, s).unwrap();
    };
    write("lib.rs", "pub mod a;\npub mod b;\n");
    write(
        "a/mod.rs",
        "mod low;\nmod high;\npub use low::Low;\npub use high::High;\n",
    );
    write("a/low.rs", "pub struct Low;\n");
    write("a/high.rs", "use super::low::Low;\npub struct High(Low);\n");
    write(
        "b.rs",
        "#[cfg(test)]\nmod tests { use crate::a::High; }\npub fn f() -> crate::a::Low { crate::a::Low }\n",
    );
    let tree = Tree::read(dir.path());
    assert!(
        folder_circles(&tree).is_empty(),
        "{:?}",
        folder_circles(&tree)
    );
    let imports = tree.imports();
    assert_eq!(
        imports[&vec!["b".to_string()]],
        BTreeSet::from([vec!["a".to_string(), "low".to_string()]]),
        "through the re-export, test modules left out"
    );

    // Now `low` names `high` back: a circle inside `a` (and `b` -> `a` is not part of
    // it), whether the path is in code, in an attribute's tokens or in a string.
    for low in [
        "pub struct Low;\nfn g() -> usize { std::mem::size_of::<crate::a::High>() }\n",
        "#[arg(value_parser = crate::a::high::parse)]\npub struct Low;\n",
        "pub struct Low {\n#[serde(deserialize_with = \"crate::a::high::parse\")]\nx: u8,\n}\n",
    ] {
        write("a/low.rs", low);
        let tree = Tree::read(dir.path());
        let found = folder_circles(&tree);
        assert_eq!(found.len(), 1, "{low}: {found:?}");
        assert!(found[0].contains("a circle in `a`"), "{}", found[0]);
        assert!(found[0].contains("a::low -> a::high"), "{}", found[0]);
        assert!(found[0].contains("a::high -> a::low"), "{}", found[0]);
    }
}

/// Lines before a file's inline test module (`#[cfg(test)] mod tests { … }` at its end).
fn lines_outside_tests(text: &str) -> usize {
    let lines: Vec<&str> = text.lines().collect();
    let opens_test_module = |i: usize| {
        lines[i] == "#[cfg(test)]"
            && lines[i + 1..]
                .iter()
                .find(|l| !l.starts_with("#["))
                .is_some_and(|l| l.starts_with("mod ") && l.ends_with('{'))
    };
    (0..lines.len())
        .rev()
        .find(|&i| opens_test_module(i))
        .unwrap_or(lines.len())
}

#[test]
fn no_source_file_is_too_long_to_read() {
    let tree = Tree::read(&src());
    let mut long = Vec::new();
    let files: BTreeSet<&PathBuf> = tree.files.values().collect();
    for f in files {
        let n = lines_outside_tests(&std::fs::read_to_string(f).unwrap());
        if n > MAX_LINES {
            long.push(format!(
                "{} ({n} lines)",
                f.strip_prefix(src()).unwrap().display()
            ));
        }
    }
    assert!(
        long.is_empty(),
        "over {MAX_LINES} lines outside tests: {}",
        long.join(", ")
    );
}
