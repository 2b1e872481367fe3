//! The fuzz runner's smoke run (a few hundred executions of every target, through the real `drama-fuzz`
//! binary with its counting allocator) and the replay of every input it ever found (`tests/data/fuzz/`).

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_drama-fuzz");

#[test]
fn a_short_run_of_every_target_finds_nothing() {
    let findings = tempfile::tempdir().unwrap();
    let out = Command::new(BIN)
        .args(["--iterations", "300", "--seed", "20261215", "--hang-ms", "60000", "--findings"])
        .arg(findings.path())
        .args(["--seeds", concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pdms")])
        .output()
        .unwrap();
    let report: serde_json::Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)));
    assert!(out.status.success(), "{report:#}");
    assert_eq!(report["findings"], 0, "{report:#}");
    let targets = report["targets"].as_array().unwrap();
    assert_eq!(targets.len(), 7);
    for t in targets {
        assert_eq!(t["executions"], 300, "{t}");
        // mutated inputs get through the decoders to the work behind them, not only into their errors
        assert!(t["depth"]["used"].as_u64().unwrap() > 0, "{t}");
        assert!(t["depth"]["undecoded"].as_u64().unwrap() + t["depth"]["decoded"].as_u64().unwrap() > 0, "{t}");
        assert!(t["peak_alloc_mib"].as_f64().unwrap() < 512.0, "{t}");
    }
}

#[test]
fn every_input_ever_found_is_handled() {
    let root = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/fuzz"));
    let mut n = 0;
    for dir in std::fs::read_dir(root).unwrap().flatten().filter(|e| e.path().is_dir()) {
        let target = dir.file_name().to_string_lossy().to_string();
        for file in std::fs::read_dir(dir.path()).unwrap().flatten() {
            let out = Command::new(BIN).args(["--target", &target, "--replay"]).arg(file.path()).output().unwrap();
            assert!(out.status.success(), "{}: {}", file.path().display(), String::from_utf8_lossy(&out.stderr));
            n += 1;
        }
    }
    eprintln!("replayed {n} recorded findings");
}

#[test]
fn seed_corpora_are_written_for_the_cargo_fuzz_targets() {
    let dir = tempfile::tempdir().unwrap();
    let seeds = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pdms");
    let out =
        std::process::Command::new(BIN).arg("--write-seeds").arg(dir.path()).args(["--seeds", seeds]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // one folder per cargo-fuzz target (fuzz/Cargo.toml's names), none empty
    let manifest = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/fuzz/Cargo.toml")).unwrap();
    let names: Vec<&str> =
        manifest.lines().filter_map(|l| l.strip_prefix("name = \"")?.strip_suffix('"')).skip(1).collect();
    assert_eq!(names.len(), 7, "{names:?}");
    for name in names {
        let n = std::fs::read_dir(dir.path().join(name)).map(|d| d.count()).unwrap_or(0);
        assert!(n > 0, "no seeds for {name}");
    }
}
