//! `drama-fuzz`: the stable-toolchain fuzz runner (see `drama::cli::fuzz`). Prints one JSON report; exits 1
//! when it found something (a panic or an allocation past the limit; a hang exits 3 at once).
//!
//!   cargo run --release --bin drama-fuzz -- [--target plan-proto ...] [--iterations N] [--seed S]

use std::{path::PathBuf, process::ExitCode, time::Duration};

use clap::Parser;
use drama::cli::fuzz::{self, FuzzConfig, Target, alloc::Counting};

#[global_allocator]
static ALLOC: Counting = Counting::new();

/// Fuzzes the decoders a client reaches, deterministically from a seed.
#[derive(Parser)]
struct Args {
    /// Targets to run (default: all of them).
    #[arg(long, value_enum)]
    target: Vec<Target>,
    /// Executions per target.
    #[arg(long, default_value_t = 100_000)]
    iterations: usize,
    /// Seed of every random choice (the same seed replays the same run).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Largest input made, in bytes.
    #[arg(long, default_value_t = 1 << 20)]
    max_len: usize,
    /// An execution running longer than this is a hang.
    #[arg(long, default_value_t = 10_000)]
    hang_ms: u64,
    /// Most memory one execution may hold at once, MiB (the feature builder's own buffers, and images up to
    /// `--max-image-pixels`, fit well inside the default).
    #[arg(long, default_value_t = 512)]
    alloc_limit_mib: usize,
    /// Where findings are written.
    #[arg(long, default_value = "target/fuzz-findings")]
    findings: PathBuf,
    /// NAVSIM case files to seed from.
    #[arg(long, default_value = "tests/data/pdms")]
    seeds: PathBuf,
    /// Run the one input in this file (a finding) on the first --target, and say how far it got.
    #[arg(long)]
    replay: Option<PathBuf>,
    /// Write each target's seeds into DIR/<target> (underscored, as the cargo-fuzz targets are named) and
    /// exit: the seed corpora of `cargo fuzz run T DIR/T`.
    #[arg(long)]
    write_seeds: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let targets = if args.target.is_empty() { Target::ALL.to_vec() } else { args.target };
    if let Some(file) = &args.replay {
        return match fuzz::replay(targets[0], file) {
            Ok(depth) => {
                println!("{}", serde_json::json!({"target": targets[0].name(), "depth": format!("{depth:?}")}));
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("{e:#}");
                ExitCode::FAILURE
            }
        };
    }
    if let Some(dir) = &args.write_seeds {
        let from = args.seeds.is_dir().then_some(args.seeds.as_path());
        for t in &targets {
            let out = dir.join(t.name().replace('-', "_"));
            let seeds = fuzz::seeds::seeds(*t, from);
            let written = std::fs::create_dir_all(&out).and_then(|()| {
                seeds.iter().enumerate().try_for_each(|(i, s)| std::fs::write(out.join(format!("seed-{i:04}")), s))
            });
            if let Err(e) = written {
                eprintln!("{}: {e}", out.display());
                return ExitCode::FAILURE;
            }
            println!("{}: {} seeds", out.display(), seeds.len());
        }
        return ExitCode::SUCCESS;
    }
    let cfg = FuzzConfig {
        targets,
        iterations: args.iterations,
        seed: args.seed,
        max_len: args.max_len,
        hang: Duration::from_millis(args.hang_ms),
        alloc_limit: args.alloc_limit_mib << 20,
        findings_dir: args.findings,
        seeds_dir: args.seeds.is_dir().then_some(args.seeds),
    };
    let report = fuzz::run(&cfg, Some(&ALLOC));
    println!("{}", serde_json::to_string_pretty(&report).unwrap_or_default());
    if report["findings"].as_u64() == Some(0) { ExitCode::SUCCESS } else { ExitCode::FAILURE }
}
