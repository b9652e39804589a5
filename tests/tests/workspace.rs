//! Architecture invariants checked against the manifests, so that a change
//! that breaks the layering of docs/ARCHITECTURE.md fails here, not in review.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Each library crate's name and its dependencies (normal and build, not dev).
fn crates() -> Result<BTreeMap<String, Vec<String>>> {
    let mut out = BTreeMap::new();
    for entry in std::fs::read_dir(root().join("crates"))? {
        let dir = entry?.path();
        let manifest = dir.join("Cargo.toml");
        let text = std::fs::read_to_string(&manifest)
            .with_context(|| format!("reading {}", manifest.display()))?;
        let doc: toml::Table = text
            .parse()
            .with_context(|| format!("parsing {}", manifest.display()))?;
        let name = doc["package"]["name"]
            .as_str()
            .context("package.name")?
            .to_string();
        assert_eq!(
            dir.file_name().and_then(|n| n.to_str()),
            Some(name.as_str()),
            "a crate directory is named like its package"
        );
        let mut deps = Vec::new();
        for table in ["dependencies", "build-dependencies"] {
            if let Some(t) = doc.get(table).and_then(|t| t.as_table()) {
                for (dep, spec) in t {
                    // `x = { package = "y" }` depends on y.
                    let real = spec.get("package").and_then(|p| p.as_str()).unwrap_or(dep);
                    deps.push(real.to_string());
                }
            }
        }
        out.insert(name, deps);
    }
    Ok(out)
}

/// The crate table of DESIGN.md, top to bottom: a crate may depend only on
/// crates above it.
const LAYERS: &[&str] = &[
    "tdfa-radar",
    "tdfa-sim",
    "tdfa-data",
    "tdfa-bev",
    "tdfa-align",
    "tdfa-stpdfa",
    "tdfa-retrieval",
    "tdfa-baselines",
    "tdfa-verify",
    "tdfa-peers",
    "tdfa",
    "tdfa-cli",
];

/// Crates usable without a tensor library.
const NO_CANDLE: &[&str] = &[
    "tdfa-radar",
    "tdfa-sim",
    "tdfa-data",
    "tdfa-retrieval",
    "tdfa-baselines",
    "tdfa-verify",
];

#[test]
fn every_crate_is_in_the_layer_table() -> Result<()> {
    for name in crates()?.keys() {
        assert!(
            LAYERS.contains(&name.as_str()),
            "{name} is not in DESIGN.md's crate table"
        );
    }
    Ok(())
}

#[test]
fn crates_depend_only_on_crates_above_them() -> Result<()> {
    let all = crates()?;
    for (name, deps) in &all {
        let level = LAYERS.iter().position(|c| c == name).context("layer")?;
        for dep in deps.iter().filter(|d| d.starts_with("tdfa")) {
            let dep_level = LAYERS.iter().position(|c| c == dep).context("dep layer")?;
            assert!(
                dep_level < level,
                "{name} depends on {dep}, which is not above it"
            );
        }
    }
    Ok(())
}

#[test]
fn lower_crates_never_depend_on_candle() -> Result<()> {
    let all = crates()?;
    for name in NO_CANDLE {
        if let Some(deps) = all.get(*name) {
            for dep in deps {
                assert!(!dep.starts_with("candle"), "{name} depends on {dep}");
            }
        }
    }
    Ok(())
}

#[test]
fn every_member_inherits_the_workspace_lints() -> Result<()> {
    let mut manifests: Vec<PathBuf> = std::fs::read_dir(root().join("crates"))?
        .map(|e| e.map(|e| e.path().join("Cargo.toml")))
        .collect::<Result<_, _>>()?;
    manifests.push(root().join("xtask/Cargo.toml"));
    manifests.push(root().join("tests/Cargo.toml"));
    for manifest in manifests {
        let doc: toml::Table = std::fs::read_to_string(&manifest)?.parse()?;
        let inherits = doc
            .get("lints")
            .and_then(|l| l.get("workspace"))
            .and_then(|w| w.as_bool())
            == Some(true);
        assert!(
            inherits,
            "{} lacks `[lints] workspace = true`",
            manifest.display()
        );
    }
    Ok(())
}

#[test]
fn dependency_versions_live_in_the_workspace() -> Result<()> {
    // Every dependency of a member is `x.workspace = true`: one version per
    // crate, pinned at the root.
    for entry in std::fs::read_dir(root().join("crates"))? {
        let manifest = entry?.path().join("Cargo.toml");
        let doc: toml::Table = std::fs::read_to_string(&manifest)?.parse()?;
        for table in ["dependencies", "dev-dependencies", "build-dependencies"] {
            if let Some(t) = doc.get(table).and_then(|t| t.as_table()) {
                for (dep, spec) in t {
                    let inherited = spec.get("workspace").and_then(|w| w.as_bool()) == Some(true);
                    assert!(
                        inherited,
                        "{}: {dep} does not use the workspace version",
                        manifest.display()
                    );
                }
            }
        }
    }
    Ok(())
}

/// The Python package is a thin layer over the facade: it may depend on
/// `tdfa` and the binding crates, nothing else of ours (DESIGN.md).
#[test]
fn the_python_package_depends_on_the_facade_only() -> Result<()> {
    let manifest = root().join("python/Cargo.toml");
    let doc: toml::Table = std::fs::read_to_string(&manifest)?.parse()?;
    let deps: Vec<&String> = doc["dependencies"]
        .as_table()
        .context("dependencies")?
        .keys()
        .collect();
    assert_eq!(deps, ["numpy", "pyo3", "tdfa"], "{deps:?}");
    Ok(())
}
