//! The crate map's direction, checked from `cargo metadata`: each crate knows less than the one
//! above it (ARCHITECTURE.md). A dependency that points the wrong way fails here, naming the
//! crate, the dependency and the path it came by.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

use serde_json::Value;

/// Normal (non-dev, non-build) dependencies of every package in the lock file's graph, by
/// package name.
fn graph() -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    // This machine's platform only, so nothing that the build did not download is needed.
    let rustc = Command::new(std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into()))
        .arg("-vV")
        .output()
        .expect("rustc -vV runs");
    let host = String::from_utf8_lossy(&rustc.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("host: ").map(str::to_owned))
        .expect("rustc -vV names the host");
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--offline", "--locked"])
        .args(["--filter-platform", &host])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let name_of: BTreeMap<&str, &str> = v["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_str().unwrap(), p["name"].as_str().unwrap()))
        .collect();
    let mut g = BTreeMap::new();
    for node in v["resolve"]["nodes"].as_array().unwrap() {
        let from = name_of[node["id"].as_str().unwrap()].to_owned();
        let deps: BTreeSet<String> = node["deps"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k["kind"].is_null())
            })
            .map(|d| name_of[d["pkg"].as_str().unwrap()].to_owned())
            .collect();
        g.entry(from).or_insert_with(BTreeSet::new).extend(deps);
    }
    g
}

/// The path from `from` to `to` through normal dependencies, if there is one.
fn path(g: &BTreeMap<String, BTreeSet<String>>, from: &str, to: &str) -> Option<Vec<String>> {
    let mut seen = BTreeSet::new();
    let mut stack = vec![vec![from.to_owned()]];
    while let Some(p) = stack.pop() {
        let last = p.last().unwrap();
        if last == to {
            return Some(p);
        }
        if !seen.insert(last.clone()) {
            continue;
        }
        for d in g.get(last).into_iter().flatten() {
            let mut next = p.clone();
            next.push(d.clone());
            stack.push(next);
        }
    }
    None
}

#[test]
fn each_crate_knows_less_than_the_one_above_it() {
    let g = graph();
    let forbidden: &[(&str, &[&str])] = &[
        // Pure crates: no file system formats, no devices, no service.
        (
            "allphotons-config",
            &[
                "allphotons-recon",
                "allphotons-drivers",
                "allphotons-sim-devices",
                "allphotons-files",
                "allphotons-runstore",
                "allphotons-engine",
            ],
        ),
        (
            "allphotons-recon",
            &[
                "allphotons-drivers",
                "allphotons-files",
                "allphotons-runstore",
                "allphotons-engine",
                "tokio",
                "clap",
            ],
        ),
        (
            "allphotons-drivers",
            &[
                "allphotons-recon",
                "allphotons-files",
                "allphotons-runstore",
                "allphotons-engine",
                "tokio",
                "clap",
            ],
        ),
        (
            "allphotons-files",
            &[
                "allphotons-drivers",
                "allphotons-recon",
                "allphotons-sim-devices",
                "allphotons-runstore",
                "allphotons-engine",
                "tokio",
                "clap",
            ],
        ),
        (
            "allphotons-runstore",
            &[
                "allphotons-drivers",
                "allphotons-recon",
                "allphotons-sim-devices",
                "allphotons-engine",
                "tokio",
                "clap",
            ],
        ),
        // The engine runs the rig: no HTTP, no async runtime, no command line; and its errors
        // are typed (thiserror enums per module), so `anyhow` stays with the command line.
        (
            "allphotons-engine",
            &[
                "anyhow",
                "axum",
                "hyper",
                "tokio",
                "clap",
                "ureq",
                "tower",
                "allphotons-service",
            ],
        ),
        // The service serves the engine: no command line.
        ("allphotons-service", &["clap", "allphotons-daemon"]),
        // The studies are built on the engine and the numerics, never on the service or the
        // command line (their clap structs live in the daemon's `bench` command).
        (
            "allphotons-studies",
            &[
                "clap",
                "allphotons-daemon",
                "allphotons-service",
                "axum",
                "hyper",
                "tokio",
                "ureq",
            ],
        ),
        // The Python package is a door into the engine beside the command line: no command
        // line, service or daemon, no async or HTTP crates (its daemon client is pure Python),
        // no studies.
        (
            "allphotons-python",
            &[
                "clap",
                "anyhow",
                "allphotons-daemon",
                "allphotons-service",
                "allphotons-studies",
                "axum",
                "hyper",
                "tokio",
                "ureq",
            ],
        ),
    ];
    // Nothing below the command line depends on the studies: only `allphotons bench` calls them.
    let below_the_cli = [
        "allphotons-config",
        "allphotons-recon",
        "allphotons-drivers",
        "allphotons-sim-devices",
        "allphotons-files",
        "allphotons-runstore",
        "allphotons-engine",
        "allphotons-service",
        "allphotons-pf32-sim",
    ];
    let studies: &[&str] = &["allphotons-studies"];
    // No other crate depends on the Python package, nor on PyO3: Python stays in python/.
    let python: &[&str] = &["allphotons-python", "pyo3", "numpy"];
    let forbidden: Vec<(&str, &[&str])> = forbidden
        .iter()
        .copied()
        .chain(below_the_cli.iter().map(|k| (*k, studies)))
        .chain(
            below_the_cli
                .iter()
                .chain(&["allphotons-studies", "allphotons-daemon"])
                .map(|k| (*k, python)),
        )
        .collect();
    let mut wrong = Vec::new();
    for (krate, not) in &forbidden {
        assert!(
            g.contains_key(*krate),
            "{krate} is not in the workspace graph"
        );
        for dep in *not {
            if let Some(p) = path(&g, krate, dep) {
                wrong.push(format!("{krate} depends on {dep}: {}", p.join(" -> ")));
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "crate direction broken:\n{}",
        wrong.join("\n")
    );
    // And the daemon binary is built on the engine and the store, not beside them.
    for dep in [
        "allphotons-engine",
        "allphotons-service",
        "allphotons-runstore",
        "allphotons-files",
        "allphotons-studies",
    ] {
        assert!(
            g["allphotons-daemon"].contains(dep),
            "daemon does not use {dep}"
        );
    }
}

/// Every `.rs` file under `dir`, recursively.
fn rust_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let p = entry.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The device registry (`allphotons_config::registry`) is the only list of driver names: no
/// library or binary source outside it spells a real driver's name as a string literal (tests
/// write rig.toml text with names in it, and the emulators' own labels name protocols, not
/// drivers; comments are prose). Driver names elsewhere are the typed `DriverName`.
#[test]
fn driver_names_live_only_in_the_registry() {
    use allphotons_config::registry::DriverName;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut files = Vec::new();
    for krate in [
        "config",
        "recon",
        "drivers",
        "sim-devices",
        "files",
        "runstore",
        "engine",
        "service",
        "studies",
        "daemon",
        "pf32-sim",
    ] {
        rust_files(&root.join(krate).join("src"), &mut files);
    }
    let exempt = |p: &std::path::Path| {
        let s = p.to_string_lossy().replace('\\', "/");
        s.ends_with("config/src/registry.rs")
            || s.ends_with("/tests.rs")
            || s.contains("/tests/")
            || s.contains("sim-devices/src/emu/")
    };
    let mut found = Vec::new();
    for f in files.iter().filter(|f| !exempt(f)) {
        let text = std::fs::read_to_string(f).unwrap();
        // Stop at a file's unit-test module: it holds rig.toml text like tests/ does.
        let body = text.split("#[cfg(test)]").next().unwrap_or("");
        for (i, line) in body.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            // A cargo feature of the same name is a build switch, not a driver name.
            if code.trim_start().starts_with("#[cfg(feature") {
                continue;
            }
            for name in DriverName::ALL
                .into_iter()
                .filter(|n| *n != DriverName::Sim)
            {
                if code.contains(&format!("\"{name}\"")) {
                    found.push(format!("{}:{}: {}", f.display(), i + 1, line.trim()));
                }
            }
        }
    }
    assert!(
        !files.is_empty() && found.is_empty(),
        "driver names outside the registry:\n{}",
        found.join("\n")
    );
}
