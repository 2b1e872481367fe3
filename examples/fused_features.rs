//! Dumps what the decoder of a trained network reads, for probes outside Rust: for every sample of a
//! directory (as `drama synth --count` writes them), one row of little-endian f32 values holding the fused
//! BEV feature (`C·h·w`, from the trunks in inference mode), the status (8) and the expert's trajectory
//! target (8 × 3). `tools/probe_fused.py` fits linear probes on two such files.
//!
//! `cargo run --release --example fused_features -- CONFIG.json WEIGHTS.safetensors DATA_DIR OUT.f32`

use std::io::Write;
use std::path::Path;

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use drama::model::{ConvBackend, Precision, weights};
use drama::train::data::{load_batch, sample_files};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [config, weights_file, data, out] = args.as_slice() else {
        bail!("usage: fused_features CONFIG.json WEIGHTS.safetensors DATA_DIR OUT.f32");
    };
    let cfg = drama::cli::train::model_config("drama-mini", Some(Path::new(config)))?;
    let model =
        weights::load(&cfg, weights_file, &Device::Cpu)?.model.with_conv_backend(ConvBackend::Nhwc, Precision::Fp32)?;
    let files = sample_files(Path::new(data))?;
    let mut w = std::io::BufWriter::new(std::fs::File::create(out).with_context(|| format!("creating {out}"))?);
    let mut width = 0;
    for chunk in files.chunks(16) {
        let paths: Vec<&Path> = chunk.iter().map(|p| p.as_path()).collect();
        let b = load_batch(&paths, &Device::Cpu)?;
        let fused = model.forward_fused(&b.camera, &b.lidar)?.flatten_from(1)?;
        let rows = Tensor::cat(&[fused, b.status.clone(), b.targets.trajectory.flatten_from(1)?], 1)?;
        for row in rows.to_vec2::<f32>()? {
            width = row.len();
            for x in row {
                w.write_all(&x.to_le_bytes())?;
            }
        }
    }
    w.flush()?;
    println!("{{\"rows\": {}, \"width\": {width}, \"fused\": {}}}", files.len(), width - 8 - 24);
    Ok(())
}
