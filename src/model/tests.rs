//! Model-level tests (small configs of the same code; the full-size model only for the
//! allocation-free inventory).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::model::layers::max_abs_diff;
use crate::model::weights::{self, Prng, WeightsMismatch};
use crate::model::{BatchNormMode, DramaModel, ModelConfig, ModelOutput};

/// A seeded tensor of normal values times `scale` plus `offset` (shared by the training ops' tests).
pub(crate) fn normal_tensor(rng: &mut Prng, dims: &[usize], scale: f64, offset: f64) -> Tensor {
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| (rng.normal() * scale + offset) as f32).collect();
    Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
}

/// The largest `|a − b|` over the largest `|b|`, in f32.
pub(crate) fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
    let (a, b) = (a.to_dtype(DType::F32).unwrap(), b.to_dtype(DType::F32).unwrap());
    let d = (&a - &b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    let s = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    d / s.max(1e-6)
}

#[test]
fn parameter_counts_exact() {
    let expect = [
        ("transfuser", 55_970_149u64),
        ("t-fsd", 55_970_149),
        ("t-mf", 49_903_029),
        ("t-mt", 56_494_597),
        ("drama", 50_427_477),
    ];
    for (v, n) in expect {
        let cfg = ModelConfig::variant(v).unwrap();
        assert_eq!(weights::parameter_count(&cfg).unwrap(), n, "{v}");
    }
    // MSC is a reconstruction fitted to the paper's rounded figures.
    let tmsc = weights::parameter_count(&ModelConfig::variant("t-msc").unwrap()).unwrap();
    let dmsc = weights::parameter_count(&ModelConfig::variant("drama-msc").unwrap()).unwrap();
    assert_eq!((tmsc as f64 / 1e5).round(), 562.0, "t-msc {tmsc}");
    assert_eq!((dmsc as f64 / 1e5).round(), 506.0, "drama-msc {dmsc}");
    assert_eq!(tmsc, 56_172_133);
    assert_eq!(dmsc, 50_629_461);
}

fn inputs(cfg: &ModelConfig, b: usize, seed: u64) -> (Tensor, Tensor, Tensor) {
    let mut rng = Prng::new(seed);
    let mut u = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.uniform() as f32).collect() };
    let dev = Device::Cpu;
    let cam = Tensor::from_vec(
        u(b * 3 * cfg.camera_height * cfg.camera_width),
        (b, 3, cfg.camera_height, cfg.camera_width),
        &dev,
    )
    .unwrap();
    let lid = Tensor::from_vec(
        u(b * cfg.lidar_channels * cfg.lidar_height * cfg.lidar_width),
        (b, cfg.lidar_channels, cfg.lidar_height, cfg.lidar_width),
        &dev,
    )
    .unwrap();
    let st = Tensor::from_vec(u(b * cfg.status_dim), (b, cfg.status_dim), &dev).unwrap();
    (cam, lid, st)
}

/// Init with BN statistics and bn2 weights perturbed so that BN is not the identity and
/// residual branches are live (the official init zeroes bn2.weight).
fn live_tensors(cfg: &ModelConfig, seed: u64) -> HashMap<String, Tensor> {
    let mut t = weights::init(cfg, seed).unwrap();
    let mut rng = Prng::new(seed + 100);
    for (k, v) in t.iter_mut() {
        let n = v.elem_count();
        let r = |rng: &mut Prng, lo: f64, hi: f64| -> Tensor {
            Tensor::from_vec(
                (0..n).map(|_| (lo + (hi - lo) * rng.uniform()) as f32).collect::<Vec<_>>(),
                v.dims(),
                &Device::Cpu,
            )
            .unwrap()
        };
        if k.ends_with(".running_mean") || (k.contains("_encoder.") && k.ends_with(".bias")) {
            *v = r(&mut rng, -0.2, 0.2);
        } else if k.ends_with(".running_var") {
            *v = r(&mut rng, 0.5, 2.0);
        } else if k.ends_with(".bn2.weight") || (k.contains("_encoder.") && k.contains("bn") && k.ends_with(".weight"))
        {
            *v = r(&mut rng, 0.3, 1.2);
        } else if k.contains(".pos_emb") {
            *v = r(&mut rng, -0.1, 0.1);
        }
    }
    t
}

fn build(cfg: &ModelConfig, t: &HashMap<String, Tensor>, mode: BatchNormMode) -> DramaModel {
    weights::model_from_tensors(cfg, t, mode, &Device::Cpu).unwrap()
}

fn outputs_close(a: &ModelOutput, b: &ModelOutput, tol: f32) {
    let pairs = [
        ("trajectory", &a.trajectory, &b.trajectory),
        ("agent_states", &a.agent_states, &b.agent_states),
        ("agent_labels", &a.agent_labels, &b.agent_labels),
        ("bev_semantic_map", &a.bev_semantic_map, &b.bev_semantic_map),
    ];
    for (n, x, y) in pairs {
        assert_eq!(x.dims(), y.dims(), "{n}");
        let e = max_abs_diff(x, y).unwrap();
        assert!(e <= tol, "{n}: max abs diff {e} > {tol}");
    }
}

#[test]
fn small_forward_shapes_all_variants() {
    for v in ModelConfig::variant_names() {
        let cfg = ModelConfig::small(v).unwrap();
        let t = live_tensors(&cfg, 1);
        let m = build(&cfg, &t, BatchNormMode::Unfolded);
        let (c, l, s) = inputs(&cfg, 2, 5);
        let o = m.forward(&c, &l, &s).unwrap();
        assert_eq!(o.trajectory.dims(), &[2, 8, 3], "{v}");
        assert_eq!(o.agent_states.dims(), &[2, 30, 5]);
        assert_eq!(o.agent_labels.dims(), &[2, 30]);
        assert_eq!(o.bev_semantic_map.dims(), &[2, 7, 32, 64]);
        let h = o
            .trajectory
            .narrow(2, 2, 1)
            .unwrap()
            .abs()
            .unwrap()
            .max_keepdim(1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(h.iter().all(|x| *x <= std::f32::consts::PI && x.is_finite()));
        let xy = o
            .agent_states
            .narrow(2, 0, 2)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(xy <= 32.0);
    }
}

#[test]
fn batch_consistency() {
    for v in ["transfuser", "drama-msc"] {
        let cfg = ModelConfig::small(v).unwrap();
        let t = live_tensors(&cfg, 2);
        let m = build(&cfg, &t, BatchNormMode::Folded);
        let (c, l, s) = inputs(&cfg, 8, 6);
        let all = m.forward(&c, &l, &s).unwrap();
        for i in [0usize, 3, 7] {
            let one = m
                .forward(&c.narrow(0, i, 1).unwrap(), &l.narrow(0, i, 1).unwrap(), &s.narrow(0, i, 1).unwrap())
                .unwrap();
            let sl = |x: &Tensor| x.narrow(0, i, 1).unwrap();
            let sub = ModelOutput {
                trajectory: sl(&all.trajectory),
                agent_states: sl(&all.agent_states),
                agent_labels: sl(&all.agent_labels),
                bev_semantic_map: sl(&all.bev_semantic_map),
            };
            outputs_close(&one, &sub, 1e-4);
        }
    }
}

#[test]
fn determinism_same_seed_same_output() {
    let cfg = ModelConfig::small("drama").unwrap();
    let a = weights::init(&cfg, 42).unwrap();
    let b = weights::init(&cfg, 42).unwrap();
    let c = weights::init(&cfg, 43).unwrap();
    let mut differs = false;
    for (k, t) in &a {
        let u = &b[k];
        assert_eq!(t.dtype(), u.dtype());
        if t.dtype() == DType::F32 {
            assert_eq!(max_abs_diff(t, u).unwrap(), 0.0, "{k}");
            if t.elem_count() > 1 && max_abs_diff(t, &c[k]).unwrap() > 0.0 {
                differs = true;
            }
        }
    }
    assert!(differs, "different seeds must give different weights");
    let (x, l, s) = inputs(&cfg, 2, 7);
    let o1 = build(&cfg, &a, BatchNormMode::Folded).forward(&x, &l, &s).unwrap();
    let o2 = build(&cfg, &b, BatchNormMode::Folded).forward(&x, &l, &s).unwrap();
    outputs_close(&o1, &o2, 0.0);
    let o3 = build(&cfg, &a, BatchNormMode::Folded).forward(&x, &l, &s).unwrap();
    outputs_close(&o1, &o3, 0.0);
}

#[test]
fn bn_folded_equals_unfolded_eval() {
    for v in ["transfuser", "drama"] {
        let cfg = ModelConfig::small(v).unwrap();
        let t = live_tensors(&cfg, 3);
        let (c, l, s) = inputs(&cfg, 2, 8);
        let a = build(&cfg, &t, BatchNormMode::Unfolded).forward(&c, &l, &s).unwrap();
        let b = build(&cfg, &t, BatchNormMode::Folded).forward(&c, &l, &s).unwrap();
        outputs_close(&a, &b, 2e-4);
        // Eval-mode forward_t equals forward.
        let e = build(&cfg, &t, BatchNormMode::Unfolded).forward_t(&c, &l, &s, false).unwrap();
        outputs_close(&a, &e, 0.0);
    }
}

#[test]
fn fsd_is_noop_in_eval_and_active_in_training() {
    let cfg = ModelConfig::small("t-fsd").unwrap();
    let base = ModelConfig::small("transfuser").unwrap();
    let t = live_tensors(&cfg, 4);
    let (c, l, s) = inputs(&cfg, 4, 9);
    // Same weights, FSD on vs off: identical at inference (FSD has no parameters).
    let a = build(&cfg, &t, BatchNormMode::Unfolded).forward(&c, &l, &s).unwrap();
    let b = build(&base, &t, BatchNormMode::Unfolded).forward(&c, &l, &s).unwrap();
    outputs_close(&a, &b, 0.0);
    let m = build(&cfg, &t, BatchNormMode::Unfolded);
    let mask = m.decoder.fsd_mask(64, 64, true, &Device::Cpu).unwrap().unwrap();
    let v = mask.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let masked = v.iter().filter(|x| x.is_infinite()).count();
    assert!(masked > 0 && masked < v.len() / 2, "masked {masked} of {}", v.len());
    assert!(m.decoder.fsd_mask(4, 64, false, &Device::Cpu).unwrap().is_none());
    // Training-mode forward runs (dropout, FSD, batch-stat BN) and stays finite.
    let o = m.forward_t(&c, &l, &s, true).unwrap();
    let sum = o.trajectory.sum_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(sum.is_finite());
}

#[test]
fn save_load_roundtrip_exact() {
    let cfg = ModelConfig::small("drama-msc").unwrap();
    let t = weights::init(&cfg, 11).unwrap();
    let dir = std::env::temp_dir().join(format!("drama-model-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("w.safetensors");
    weights::save(&t, &p).unwrap();
    let back = weights::read_tensors(&p).unwrap();
    assert_eq!(back.len(), t.len());
    for (k, v) in &t {
        let w = &back[k];
        assert_eq!(v.dtype(), w.dtype(), "{k}");
        assert_eq!(v.dims(), w.dims(), "{k}");
        if v.dtype() == DType::F32 {
            let a = v.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "{k}");
        }
    }
    // Save again from the loaded map: byte-identical file.
    let p2 = dir.join("w2.safetensors");
    weights::save(&back, &p2).unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(&p2).unwrap());
    let loaded = weights::load(&cfg, &p, &Device::Cpu).unwrap();
    assert_eq!(loaded.parameters, weights::parameter_count(&cfg).unwrap());
    assert_eq!(loaded.sha256.len(), 64);
    let (c, l, s) = inputs(&cfg, 1, 3);
    let o1 = loaded.model.forward(&c, &l, &s).unwrap();
    let o2 = build(&cfg, &t, BatchNormMode::Folded).forward(&c, &l, &s).unwrap();
    outputs_close(&o1, &o2, 0.0);
    std::fs::remove_dir_all(&dir).ok();
}

/// A checkpoint laid out as the official Lightning one: `agent._transfuser_model.` prefix,
/// int64 `num_batches_tracked` buffers, official key names.
fn official_style(t: &HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    t.iter().map(|(k, v)| (format!("agent._transfuser_model.{k}"), v.clone())).collect()
}

#[test]
fn loads_official_key_names_and_reports_clear_errors() {
    let cfg = ModelConfig::small("drama").unwrap();
    let t = live_tensors(&cfg, 12);
    // Spot-check some official names.
    for k in [
        "_backbone.image_encoder.conv1.weight",
        "_backbone.image_encoder.layer2.0.downsample.0.weight",
        "_backbone.image_encoder.layer2.0.downsample.1.running_var",
        "_backbone.lidar_encoder.bn1.num_batches_tracked",
        "_backbone.transformers.3.blocks.in_proj.weight",
        "_backbone.transformers.0.blocks.A_log",
        "_backbone.transformers.0.pos_emb",
        "_backbone.lidar_channel_to_img.2.bias",
        "_backbone.c5_conv.weight",
        "_tf_decoder.layers.2._mamba2.dt_bias",
        "_tf_decoder.layers.0.multihead_attn.in_proj_weight",
        "_tf_decoder.layers.0.norm3.bias",
        "_keyval_embedding.weight",
        "_agent_head._mlp_label.0.weight",
        "_trajectory_head._mlp.2.bias",
        "_bev_semantic_head.2.weight",
    ] {
        assert!(t.contains_key(k), "missing official key {k}");
    }
    assert_eq!(t["_backbone.lidar_encoder.bn1.num_batches_tracked"].dtype(), DType::I64);
    let dir = std::env::temp_dir().join(format!("drama-model-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("official.safetensors");
    weights::save(&official_style(&t), &p).unwrap();
    let loaded = weights::load(&cfg, &p, &Device::Cpu).unwrap();
    let (c, l, s) = inputs(&cfg, 1, 4);
    let o1 = loaded.model.forward(&c, &l, &s).unwrap();
    let o2 = build(&cfg, &t, BatchNormMode::Unfolded).forward(&c, &l, &s).unwrap();
    outputs_close(&o1, &o2, 2e-4);

    let err_of = |m: HashMap<String, Tensor>| -> WeightsMismatch {
        let p = dir.join("bad.safetensors");
        weights::save(&m, &p).unwrap();
        let e = weights::load(&cfg, &p, &Device::Cpu).unwrap_err();
        let msg = format!("{e:#}");
        e.chain()
            .find_map(|c| c.downcast_ref::<WeightsMismatch>())
            .cloned()
            .unwrap_or_else(|| panic!("not a mismatch: {msg}"))
    };
    // Missing.
    let mut m = official_style(&t);
    m.remove("agent._transfuser_model._tf_decoder.layers.1.linear1.weight");
    let e = err_of(m);
    assert_eq!(e.missing, vec!["_tf_decoder.layers.1.linear1.weight".to_string()]);
    assert!(e.to_string().contains("_tf_decoder.layers.1.linear1.weight"));
    // Mis-shaped.
    let mut m = official_style(&t);
    m.insert(
        "agent._transfuser_model._status_encoding.weight".into(),
        Tensor::zeros((32, 7), DType::F32, &Device::Cpu).unwrap(),
    );
    let e = err_of(m);
    assert_eq!(e.mis_shaped.len(), 1);
    assert_eq!(e.mis_shaped[0].0, "_status_encoding.weight");
    assert!(e.to_string().contains("expected [32, 8], found [32, 7]"), "{e}");
    // Unexpected (but unused buffers are fine).
    let mut m = official_style(&t);
    m.insert(
        "agent._transfuser_model._backbone.extra.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    m.insert(
        "agent._transfuser_model._backbone.foo.num_batches_tracked".into(),
        Tensor::new(0i64, &Device::Cpu).unwrap(),
    );
    let e = err_of(m);
    assert_eq!(e.unexpected, vec!["_backbone.extra.weight".to_string()]);
    assert!(e.missing.is_empty() && e.mis_shaped.is_empty());
    // A checkpoint of another variant names its problems too.
    let tf = weights::init(&ModelConfig::small("transfuser").unwrap(), 1).unwrap();
    let e = err_of(official_style(&tf));
    assert!(e.missing.iter().any(|k| k.ends_with("blocks.in_proj.weight")));
    assert!(e.unexpected.iter().any(|k| k.ends_with("self_attn.in_proj_weight")));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn init_matches_official_initialisers() {
    let cfg = ModelConfig::small("drama").unwrap();
    let t = weights::init(&cfg, 5).unwrap();
    let v = |k: &str| t[k].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // zero_init_last, BN 1/0, running stats 0/1.
    assert!(v("_backbone.image_encoder.layer1.0.bn2.weight").iter().all(|x| *x == 0.0));
    assert!(v("_backbone.image_encoder.layer1.0.bn1.weight").iter().all(|x| *x == 1.0));
    assert!(v("_backbone.image_encoder.bn1.running_var").iter().all(|x| *x == 1.0));
    // Mamba: D = 1, A = -exp(A_log) in [-16, -1], softplus(dt_bias) in [1e-3, 1e-1].
    assert!(v("_backbone.transformers.1.blocks.D").iter().all(|x| *x == 1.0));
    assert!(v("_backbone.transformers.1.blocks.A_log").iter().all(|x| x.exp() >= 1.0 && x.exp() <= 16.0));
    for x in v("_tf_decoder.layers.0._mamba2.dt_bias") {
        let dt = (x.exp() as f64).ln_1p();
        assert!((1e-3 * 0.999..=0.1 * 1.001).contains(&dt), "dt {dt}");
    }
    // Decoder layers are deep copies of one layer.
    assert_eq!(
        max_abs_diff(&t["_tf_decoder.layers.0.linear1.weight"], &t["_tf_decoder.layers.2.linear1.weight"]).unwrap(),
        0.0
    );
    // GPT/Mamba fusion Linears re-initialised N(0, 0.02); pos_emb zero.
    let w = v("_backbone.transformers.3.blocks.in_proj.weight");
    let std = (w.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
    assert!((std - 0.02).abs() < 0.002, "std {std}");
    assert!(v("_backbone.transformers.0.pos_emb").iter().all(|x| *x == 0.0));
}

#[test]
fn model_is_send_sync() {
    fn ok<T: Send + Sync>() {}
    ok::<DramaModel>();
    ok::<weights::LoadedModel>();
}

#[test]
fn varmap_from_init_builds_model() {
    let cfg = ModelConfig::small("t-mf").unwrap();
    let t = weights::init(&cfg, 3).unwrap();
    let vm = weights::to_varmap(&t, &Device::Cpu).unwrap();
    let m = DramaModel::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let (c, l, s) = inputs(&cfg, 1, 2);
    let a = m.forward(&c, &l, &s).unwrap();
    let b = build(&cfg, &t, BatchNormMode::Unfolded).forward(&c, &l, &s).unwrap();
    // Variables take the training path's convolution (its own summation order), constants candle's:
    // equal to rounding, where a misnamed or missing tensor would differ by far more.
    outputs_close(&a, &b, 1e-5);
}

#[test]
fn vb_from_recorder_matches_init_names() {
    // Building from the init map through VarBuilder must find every tensor (no name drift).
    let cfg = ModelConfig::small("drama-msc").unwrap();
    let t = weights::init(&cfg, 0).unwrap();
    let vb = VarBuilder::from_tensors(t, DType::F32, &Device::Cpu);
    DramaModel::new(&cfg, vb).unwrap();
}

#[test]
fn bilinear_matches_pytorch_reference() {
    // torch.nn.functional.interpolate(arange(4.).view(1,1,1,4), size=(1,8), mode="bilinear",
    // align_corners=False) = [0, .25, .75, 1.25, 1.75, 2.25, 2.75, 3].
    let x = Tensor::arange(0f32, 4f32, &Device::Cpu).unwrap().reshape((1, 1, 1, 4)).unwrap();
    let y = crate::model::layers::resize_bilinear(&x, 1, 8).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(y, vec![0.0, 0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3.0]);
    // And agrees with candle's own op on a 2-D upsample.
    let mut rng = Prng::new(1);
    let x = Tensor::from_vec(
        (0..2 * 3 * 5 * 7).map(|_| rng.normal() as f32).collect::<Vec<_>>(),
        (2, 3, 5, 7),
        &Device::Cpu,
    )
    .unwrap();
    let a = crate::model::layers::resize_bilinear(&x, 16, 20).unwrap();
    let b = x.upsample_bilinear2d(16, 20, false).unwrap();
    assert!(max_abs_diff(&a, &b).unwrap() < 1e-5);
}

#[test]
fn maxpool_train_path_equals_eval_path() {
    let mut rng = Prng::new(2);
    let x = Tensor::from_vec(
        (0..2 * 3 * 9 * 12).map(|_| rng.uniform() as f32).collect::<Vec<_>>(),
        (2, 3, 9, 12),
        &Device::Cpu,
    )
    .unwrap();
    let a = crate::model::layers::maxpool_3x3_s2(&x, false).unwrap();
    let b = crate::model::layers::maxpool_3x3_s2(&x, true).unwrap();
    assert_eq!(a.dims(), b.dims());
    assert_eq!(max_abs_diff(&a, &b).unwrap(), 0.0);
}

#[test]
fn softplus_accurate() {
    let x = Tensor::new(&[-30f32, -10.0, -4.0, 0.0, 3.0, 25.0], &Device::Cpu).unwrap();
    let y = crate::model::layers::softplus(&x).unwrap().to_vec1::<f32>().unwrap();
    for (xi, yi) in [-30f64, -10.0, -4.0, 0.0, 3.0, 25.0].iter().zip(y) {
        let r = if *xi > 20.0 { *xi } else { xi.exp().ln_1p() };
        assert!(((yi as f64) - r).abs() <= 1e-6 * r.abs().max(1e-30) + 1e-12, "{xi}: {yi} vs {r}");
    }
}

#[test]
fn flops_match_spec_table() {
    // Counted from the official layer shapes: TransFuser ≈ 54.8 GFLOP, DRAMA ≈ 50.6 GFLOP per sample.
    let tf = crate::model::flops::flops_per_sample(&ModelConfig::variant("transfuser").unwrap()) / 1e9;
    let dr = crate::model::flops::flops_per_sample(&ModelConfig::variant("drama").unwrap()) / 1e9;
    assert!((tf - 54.8).abs() < 1.0, "transfuser {tf}");
    assert!((dr - 50.6).abs() < 1.0, "drama {dr}");
}

#[test]
fn variants_and_errors() {
    assert_eq!(ModelConfig::variant_names().len(), 7);
    let e = ModelConfig::variant("nope").unwrap_err().to_string();
    assert!(e.contains("drama-msc"));
    let cfg = ModelConfig::variant("drama").unwrap();
    let j = serde_json::to_string(&cfg).unwrap();
    let back: ModelConfig = serde_json::from_str(&j).unwrap();
    assert_eq!(back, cfg);
    assert_eq!(weights::parameter_count(&cfg).unwrap(), 50_427_477);
}

// ---------------------------------------------------------------------------------------------
// A minimal writer of PyTorch's zip checkpoint format (what `torch.save` writes: a zip with
// `archive/data.pkl`, a protocol-2 pickle using `torch._utils._rebuild_tensor_v2` and
// persistent storage ids, and one raw little-endian file per storage under `archive/data/`),
// so the test can build an official-style Lightning `.ckpt` without torch.

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

fn write_zip_stored(path: &std::path::Path, files: &[(String, Vec<u8>)]) {
    let mut out: Vec<u8> = Vec::new();
    let mut central: Vec<u8> = Vec::new();
    let le16 = |v: &mut Vec<u8>, x: u16| v.extend_from_slice(&x.to_le_bytes());
    let le32 = |v: &mut Vec<u8>, x: u32| v.extend_from_slice(&x.to_le_bytes());
    for (name, data) in files {
        let off = out.len() as u32;
        let crc = crc32(data);
        le32(&mut out, 0x0403_4b50);
        le16(&mut out, 20);
        le16(&mut out, 0);
        le16(&mut out, 0);
        le16(&mut out, 0);
        le16(&mut out, 33);
        le32(&mut out, crc);
        le32(&mut out, data.len() as u32);
        le32(&mut out, data.len() as u32);
        le16(&mut out, name.len() as u16);
        le16(&mut out, 0);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        le32(&mut central, 0x0201_4b50);
        le16(&mut central, 20);
        le16(&mut central, 20);
        le16(&mut central, 0);
        le16(&mut central, 0);
        le16(&mut central, 0);
        le16(&mut central, 33);
        le32(&mut central, crc);
        le32(&mut central, data.len() as u32);
        le32(&mut central, data.len() as u32);
        le16(&mut central, name.len() as u16);
        le16(&mut central, 0);
        le16(&mut central, 0);
        le16(&mut central, 0);
        le16(&mut central, 0);
        le32(&mut central, 0);
        le32(&mut central, off);
        central.extend_from_slice(name.as_bytes());
    }
    let cd_off = out.len() as u32;
    let cd_len = central.len() as u32;
    out.extend_from_slice(&central);
    le32(&mut out, 0x0605_4b50);
    le16(&mut out, 0);
    le16(&mut out, 0);
    le16(&mut out, files.len() as u16);
    le16(&mut out, files.len() as u16);
    le32(&mut out, cd_len);
    le32(&mut out, cd_off);
    le16(&mut out, 0);
    std::fs::write(path, out).unwrap();
}

struct Pickle(Vec<u8>);
impl Pickle {
    fn global(&mut self, m: &str, n: &str) {
        self.0.push(b'c');
        self.0.extend_from_slice(format!("{m}\n{n}\n").as_bytes());
    }
    fn unicode(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.0.extend_from_slice(s.as_bytes());
    }
    fn int(&mut self, v: usize) {
        self.0.push(b'J');
        self.0.extend_from_slice(&(v as i32).to_le_bytes());
    }
    fn ordered_dict(&mut self) {
        self.global("collections", "OrderedDict");
        self.0.push(b')');
        self.0.push(b'R');
    }
    fn tensor(&mut self, key: &str, t: &Tensor) {
        let storage = match t.dtype() {
            DType::F32 => "FloatStorage",
            DType::I64 => "LongStorage",
            d => panic!("unsupported {d:?}"),
        };
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.0.push(b'(');
        self.0.push(b'(');
        self.unicode("storage");
        self.global("torch", storage);
        self.unicode(key);
        self.unicode("cpu");
        self.int(t.elem_count());
        self.0.push(b't');
        self.0.push(b'Q');
        self.int(0);
        self.0.push(b'(');
        for d in t.dims() {
            self.int(*d);
        }
        self.0.push(b't');
        self.0.push(b'(');
        let dims = t.dims();
        for i in 0..dims.len() {
            self.int(dims[i + 1..].iter().product());
        }
        self.0.push(b't');
        self.0.push(0x89);
        self.ordered_dict();
        self.0.push(b't');
        self.0.push(b'R');
    }
}

/// Writes `tensors` as `torch.save(obj)` would, with `obj` a Lightning checkpoint
/// (`{"epoch": .., "state_dict": OrderedDict(...), "global_step": ..}`) when `lightning`, else
/// a plain state_dict.
fn write_torch_checkpoint(path: &std::path::Path, tensors: &HashMap<String, Tensor>, lightning: bool) {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let mut p = Pickle(vec![0x80, 0x02]);
    if lightning {
        p.0.push(b'}');
        p.0.push(b'(');
        p.unicode("epoch");
        p.int(29);
    }
    if lightning {
        p.unicode("state_dict");
    }
    p.ordered_dict();
    p.0.push(b'(');
    let mut files = Vec::new();
    for (i, n) in names.iter().enumerate() {
        let key = i.to_string();
        p.unicode(n);
        p.tensor(&key, &tensors[*n]);
        let t = &tensors[*n];
        let bytes: Vec<u8> = match t.dtype() {
            DType::F32 => {
                t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().flat_map(|x| x.to_le_bytes()).collect()
            }
            DType::I64 => {
                t.flatten_all().unwrap().to_vec1::<i64>().unwrap().iter().flat_map(|x| x.to_le_bytes()).collect()
            }
            _ => unreachable!(),
        };
        files.push((format!("archive/data/{key}"), bytes));
    }
    p.0.push(b'u');
    if lightning {
        p.unicode("global_step");
        p.int(1234);
        p.0.push(b'u');
    }
    p.0.push(b'.');
    let mut all = vec![("archive/data.pkl".to_string(), p.0)];
    all.extend(files);
    all.push(("archive/version".to_string(), b"3\n".to_vec()));
    write_zip_stored(path, &all);
}

#[test]
fn loads_pytorch_lightning_checkpoint() {
    let cfg = ModelConfig::small("drama").unwrap();
    let t = live_tensors(&cfg, 21);
    let dir = std::env::temp_dir().join(format!("drama-model-pth-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c, l, s) = inputs(&cfg, 1, 4);
    let reference = build(&cfg, &t, BatchNormMode::Unfolded).forward(&c, &l, &s).unwrap();
    // Lightning .ckpt with the agent prefix and int64 num_batches_tracked buffers.
    let ckpt = dir.join("epoch=29.ckpt");
    write_torch_checkpoint(&ckpt, &official_style(&t), true);
    let back = weights::read_tensors(&ckpt).unwrap();
    assert_eq!(back.len(), t.len());
    assert_eq!(back["_backbone.image_encoder.bn1.num_batches_tracked"].dtype(), DType::I64);
    for (k, v) in &t {
        if v.dtype() == DType::F32 {
            assert_eq!(max_abs_diff(v, &back[k]).unwrap(), 0.0, "{k}");
        }
    }
    let loaded = weights::load(&cfg, &ckpt, &Device::Cpu).unwrap();
    outputs_close(&loaded.model.forward(&c, &l, &s).unwrap(), &reference, 2e-4);
    // A plain state_dict .pth without prefix.
    let pth = dir.join("model.pth");
    write_torch_checkpoint(&pth, &t, false);
    let loaded = weights::load(&cfg, &pth, &Device::Cpu).unwrap();
    outputs_close(&loaded.model.forward(&c, &l, &s).unwrap(), &reference, 2e-4);
    // And a wrong one is a clear error.
    let mut bad = official_style(&t);
    bad.remove("agent._transfuser_model._backbone.fpn_missing.weight");
    bad.remove("agent._transfuser_model._backbone.c5_conv.bias");
    write_torch_checkpoint(&ckpt, &bad, true);
    let e = format!("{:#}", weights::load(&cfg, &ckpt, &Device::Cpu).unwrap_err());
    assert!(e.contains("1 missing tensor(s): _backbone.c5_conv.bias"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn training_forward_is_differentiable() {
    // Every parameter must receive a gradient through the training path (no fused op without
    // backward, no op whose backward bails).
    for v in ["drama-msc", "transfuser"] {
        let cfg = ModelConfig::small(v).unwrap();
        let t = live_tensors(&cfg, 31);
        let mut vars = HashMap::new();
        let mut ts = HashMap::new();
        for (k, x) in &t {
            if x.dtype() != DType::F32 {
                continue;
            }
            let var = candle_core::Var::from_tensor(x).unwrap();
            ts.insert(k.clone(), var.as_tensor().clone());
            vars.insert(k.clone(), var);
        }
        let m = DramaModel::new(&cfg, VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu)).unwrap();
        let (c, l, s) = inputs(&cfg, 2, 1);
        let o = m.forward_t(&c, &l, &s, true).unwrap();
        let loss = (o.trajectory.sqr().unwrap().sum_all().unwrap()
            + o.agent_states.sqr().unwrap().sum_all().unwrap()
            + o.agent_labels.sum_all().unwrap()
            + o.bev_semantic_map.sqr().unwrap().mean_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let mut without = Vec::new();
        for (k, var) in &vars {
            if k.ends_with(".running_mean") || k.ends_with(".running_var") {
                continue;
            }
            match grads.get(var.as_tensor()) {
                Some(_) => {}
                None => without.push(k.clone()),
            }
        }
        without.sort();
        assert!(without.is_empty(), "{v}: parameters without gradient: {without:?}");
    }
}
