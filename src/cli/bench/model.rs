//! Forward-pass benchmarks (`drama bench model`, `bench trunks`, `bench kernels`), reported against the
//! analytic FLOP count of [`crate::model::flops`].

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor};
use serde_json::json;

use crate::model::config::ModelConfig;
use crate::model::flops::{flops_per_sample, trunk_flops_per_sample};
use crate::model::weights::{self, Prng};
use crate::model::{BatchNormMode, ConvBackend, Precision};

fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Seeded uniform inputs of batch `b` (camera, LiDAR, status).
pub(crate) fn random_inputs(cfg: &ModelConfig, b: usize, seed: u64, dev: &Device) -> Result<(Tensor, Tensor, Tensor)> {
    let mut rng = Prng::new(seed);
    let mut u = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.uniform() as f32).collect() };
    let cam = Tensor::from_vec(
        u(b * 3 * cfg.camera_height * cfg.camera_width),
        (b, 3, cfg.camera_height, cfg.camera_width),
        dev,
    )?;
    let lid = Tensor::from_vec(
        u(b * cfg.lidar_channels * cfg.lidar_height * cfg.lidar_width),
        (b, cfg.lidar_channels, cfg.lidar_height, cfg.lidar_width),
        dev,
    )?;
    let st = Tensor::from_vec(u(b * cfg.status_dim), (b, cfg.status_dim), dev)?;
    Ok((cam, lid, st))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Peak resident set of this process so far (`VmHWM`), in MiB, where the OS reports it.
fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// One configuration of the benchmark: which trunk implementation at which precision.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrunkSetting {
    /// Convolution implementation.
    pub backend: ConvBackend,
    /// Requested precision (the candle path is fp32 only).
    pub precision: Precision,
}

/// The settings of `backends × precisions` (candle once, in fp32), candle first so that the
/// others can be compared with it.
pub fn settings(backends: &[ConvBackend], precisions: &[Precision]) -> Vec<TrunkSetting> {
    let mut out = Vec::new();
    if backends.contains(&ConvBackend::Candle) {
        out.push(TrunkSetting { backend: ConvBackend::Candle, precision: Precision::Fp32 });
    }
    if backends.contains(&ConvBackend::Nhwc) {
        for &p in precisions {
            out.push(TrunkSetting { backend: ConvBackend::Nhwc, precision: p });
        }
    }
    out
}

/// Runs each named configuration at each batch size and trunk setting: one warm-up, then `iterations`
/// timed forwards of all outputs (eval, BN folded, seeded init) and as many of the
/// trajectory-only pass that serving runs. Reports ms per sample (median), achieved GFLOP/s
/// from [`flops_per_sample`], a per-part breakdown of one extra forward, the peak RSS so far,
/// and each output's largest difference from the first setting's (the candle path when it is
/// included).
pub fn run(
    configs: &[(String, ModelConfig)],
    batch_sizes: &[usize],
    iterations: usize,
    settings: &[TrunkSetting],
) -> Result<serde_json::Value> {
    in_worker_pool(|| {
        let dev = Device::Cpu;
        let iterations = iterations.max(1);
        let mut results = Vec::new();
        for (v, cfg) in configs {
            let cfg = cfg.clone();
            let t = weights::init(&cfg, 0)?;
            let base = weights::model_from_tensors(&cfg, &t, BatchNormMode::Folded, &dev)?;
            drop(t);
            let flops = flops_per_sample(&cfg);
            for &b in batch_sizes {
                let (cam, lid, st) = random_inputs(&cfg, b, 1, &dev)?;
                let mut reference: Option<(String, crate::model::ModelOutput)> = None;
                for s in settings {
                    let model = base.clone().with_conv_backend(s.backend, s.precision)?;
                    let rt = model.trunk_runtime();
                    let label = format!("{}-{}", rt.conv_backend, rt.precision);
                    let out = model.forward(&cam, &lid, &st)?; // warm-up
                    let mut ms = Vec::with_capacity(iterations);
                    let mut ms_traj = Vec::with_capacity(iterations);
                    for _ in 0..iterations {
                        let t0 = Instant::now();
                        let o = model.forward(&cam, &lid, &st)?;
                        let _ = o.trajectory.sum_all()?.to_scalar::<f32>()?;
                        ms.push(t0.elapsed().as_secs_f64() * 1e3);
                        let t0 = Instant::now();
                        let tr = model.forward_trajectory(&cam, &lid, &st)?;
                        let _ = tr.sum_all()?.to_scalar::<f32>()?;
                        ms_traj.push(t0.elapsed().as_secs_f64() * 1e3);
                    }
                    let (_, parts) = model.forward_timed(&cam, &lid, &st)?;
                    let median_ms = median(ms);
                    let traj_ms = median(ms_traj);
                    let diff = match &reference {
                        None => serde_json::Value::Null,
                        Some((name, r)) => {
                            let mut d = serde_json::Map::new();
                            d.insert("against".into(), json!(name));
                            for (n, x, y) in [
                                ("trajectory", &out.trajectory, &r.trajectory),
                                ("agent_states", &out.agent_states, &r.agent_states),
                                ("bev_semantic_map", &out.bev_semantic_map, &r.bev_semantic_map),
                            ] {
                                let e = crate::model::layers::max_abs_diff(x, y)?;
                                let scale = y.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
                                d.insert(
                                    n.into(),
                                    json!({"max_abs": e, "max_rel": e / scale.max(1e-12), "scale": scale}),
                                );
                            }
                            serde_json::Value::Object(d)
                        }
                    };
                    if reference.is_none() {
                        reference = Some((label.clone(), out));
                    }
                    results.push(json!({
                        "variant": v,
                        "batch": b,
                        "setting": label,
                        "conv_backend": rt.conv_backend,
                        "precision": rt.precision,
                        "isa": rt.isa,
                        "conv3x3": rt.conv3x3,
                        "iterations": iterations,
                        "ms_per_batch_median": median_ms,
                        "ms_per_sample": median_ms / b as f64,
                        "trajectory_only_ms_per_sample": traj_ms / b as f64,
                        "gflop_per_sample": flops / 1e9,
                        "gflop_per_s": flops * b as f64 / (median_ms / 1e3) / 1e9,
                        "peak_rss_mib_so_far": peak_rss_mib(),
                        "difference": diff,
                        "breakdown_ms_per_batch": parts.iter().map(|(n, t)| json!({"part": n, "ms": t})).collect::<Vec<_>>(),
                    }));
                }
            }
        }
        Ok(json!({
            "threads": rayon::current_num_threads(),
            "avx512f": avx512(),
            "amx_bf16": crate::kernels::caps().amx_bf16,
            "batchnorm": "folded",
            "results": results,
        }))
    })
}

/// Runs `f` inside a thread pool of as many threads as the global one, as a serving worker runs
/// the network (`serve::batcher`): parallel sections then start from a pool thread instead of
/// being injected from outside and waited for, which costs a wake-up per section (hundreds per
/// pass, most of the decoder's time at batch 1).
fn in_worker_pool<R>(f: impl FnOnce() -> Result<R> + Send) -> Result<R>
where
    R: Send,
{
    let pool = rayon::ThreadPoolBuilder::new().num_threads(rayon::current_num_threads()).build()?;
    pool.install(f)
}

/// `drama bench trunks`: the two ResNet34 trunks alone (no fusion) of `variant` with the weights
/// in `weights` (or the seeded initialisation), on the NAVSIM-named inputs of `input`
/// (`camera_feature`, `lidar_feature`), for each trunk setting: `iterations` timed passes after
/// one warm-up; the first setting's outputs (`image_features`, `lidar_features`) go to `output`
/// (when given), so that another runtime can be checked against them.
pub fn trunks(
    variant: &str,
    weights_path: Option<&std::path::Path>,
    input: &std::path::Path,
    output: Option<&std::path::Path>,
    iterations: usize,
    settings: &[TrunkSetting],
) -> Result<serde_json::Value> {
    in_worker_pool(|| {
        let dev = Device::Cpu;
        let cfg = ModelConfig::variant(variant)?;
        let base = match weights_path {
            Some(p) => weights::load(&cfg, p, &dev)?.model,
            None => weights::model_from_tensors(&cfg, &weights::init(&cfg, 0)?, BatchNormMode::Folded, &dev)?,
        };
        let inputs = candle_core::safetensors::load(input, &dev)?;
        let get = |name: &str| -> Result<Tensor> {
            inputs.get(name).cloned().ok_or_else(|| anyhow::anyhow!("{} lacks tensor {name:?}", input.display()))
        };
        let (cam, lid) = (get("camera_feature")?, get("lidar_feature")?);
        let b = cam.dim(0)?;
        let flops = trunk_flops_per_sample(&cfg);
        let mut results = Vec::new();
        for (i, s) in settings.iter().enumerate() {
            let model = base.clone().with_conv_backend(s.backend, s.precision)?;
            let rt = model.trunk_runtime();
            let (img, lidf) = model.forward_trunks(&cam, &lid)?;
            if i == 0
                && let Some(out) = output
            {
                let mut m = std::collections::HashMap::new();
                m.insert("image_features".to_string(), img.clone());
                m.insert("lidar_features".to_string(), lidf.clone());
                weights::save(&m, out)?;
            }
            let mut ms = Vec::with_capacity(iterations.max(1));
            for _ in 0..iterations.max(1) {
                let t0 = Instant::now();
                let (a, _) = model.forward_trunks(&cam, &lid)?;
                let _ = a.sum_all()?.to_scalar::<f32>()?;
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            let min = ms.iter().cloned().fold(f64::INFINITY, f64::min);
            let med = median(ms);
            results.push(json!({
                "setting": format!("{}-{}", rt.conv_backend, rt.precision),
                "isa": rt.isa,
                "conv3x3": rt.conv3x3,
                "batch": b,
                "ms_per_sample_median": med / b as f64,
                "ms_per_sample_min": min / b as f64,
                "gflop_per_s": flops * b as f64 / (med / 1e3) / 1e9,
            }));
        }
        Ok(
            json!({ "variant": variant, "threads": rayon::current_num_threads(), "gflop_per_sample": flops / 1e9, "results": results }),
        )
    })
}

/// `drama bench kernels`: the block GEMM alone, one thread, on the 3×3-convolution shapes of the
/// trunks (9 taps of C = 64, 128, 256, 512 input channels, 32 output channels per block), for every
/// kernel this CPU runs: GFLOP/s of the kernel with no epilogue, no memory traffic beyond L2 and no
/// threading, i.e. the ceiling the convolutions work against.
pub fn kernels(iterations: usize) -> Result<serde_json::Value> {
    use crate::kernels::{self as k, Bf16, BlockA, Isa, MB, NB};
    let caps = k::caps();
    // (kernel, operand element): "f32", "bf16", or "split" (f32 as bf16 pairs, three products).
    let mut isas = vec![(Isa::Portable, "f32"), (Isa::Portable, "bf16")];
    if caps.avx512 {
        isas.push((Isa::Avx512, "f32"));
    }
    if caps.avx2 {
        isas.push((Isa::Avx2, "f32"));
    }
    if caps.avx512_bf16 {
        isas.push((Isa::Avx512Bf16, "bf16"));
    }
    if caps.amx_bf16 {
        isas.push((Isa::Amx, "bf16"));
        isas.push((Isa::AmxBf16x3, "split"));
    }
    let mut rows = Vec::new();
    for c in [64usize, 128, 256, 512] {
        let wp = 66;
        let taps: Vec<usize> = (0..9).map(|t| ((t / 3) * wp + t % 3) * c).collect();
        let taps2: Vec<usize> = taps.iter().map(|t| 2 * t).collect();
        let len = taps[8] + 32 * c + c;
        let mut rng = Prng::new(c as u64);
        let af: Vec<f32> = (0..len).map(|_| rng.uniform() as f32 - 0.5).collect();
        let ab: Vec<Bf16> = af.iter().map(|&v| Bf16::from_f32(v)).collect();
        let mut asplit = vec![Bf16::default(); 2 * len];
        k::split_f32(&af, c, &mut asplit);
        let w: Vec<f32> = (0..9 * c * NB).map(|_| rng.uniform() as f32 - 0.5).collect();
        let (pf, pb, ps) = (k::pack_f32(&w, 9, c, NB), k::pack_bf16(&w, 9, c, NB), k::pack_split(&w, 9, c, NB));
        let mut acc = [0f32; MB * NB];
        for &(isa, element) in &isas {
            // The portable kernels are slow: fewer runs.
            let n = if isa == Isa::Portable { (iterations / 50).max(1) } else { iterations.max(1) };
            let mut run = || match element {
                "bf16" => {
                    k::bf16_block(isa, &BlockA { a: &ab, base: [0, 16 * c], lda: c, taps: &taps, k: c }, &pb, &mut acc)
                }
                "split" => k::split_block(
                    isa,
                    &BlockA { a: &asplit, base: [0, 32 * c], lda: 2 * c, taps: &taps2, k: c },
                    &ps,
                    &mut acc,
                ),
                _ => k::f32_block(isa, &BlockA { a: &af, base: [0, 16 * c], lda: c, taps: &taps, k: c }, &pf, &mut acc),
            };
            run();
            let t0 = Instant::now();
            for _ in 0..n {
                run();
            }
            let s = t0.elapsed().as_secs_f64();
            let flops = (n * MB * NB * 9 * c * 2) as f64;
            rows.push(json!({
                "isa": isa.name(),
                "element": element,
                "in_channels": c,
                "blocks": n,
                "gflop_per_s": flops / s / 1e9,
            }));
        }
    }
    Ok(
        json!({ "threads": 1, "amx_bf16": caps.amx_bf16, "avx512_bf16": caps.avx512_bf16, "avx512f": caps.avx512, "results": rows }),
    )
}
