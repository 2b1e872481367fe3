//! The NHWC path against candle's NCHW operations, layer by layer and for whole small models.

use std::sync::Arc;

use candle_core::{Device, Module, Tensor};

use super::*;
use crate::kernels::{self, Bf16, Isa};
use crate::model::layers::Conv2d;
use crate::model::weights::{self, Prng};
use crate::model::{BatchNormMode, ModelConfig};

fn uniform(n: usize, seed: u64, lo: f64, hi: f64) -> Vec<f32> {
    let mut r = Prng::new(seed);
    (0..n).map(|_| (lo + (hi - lo) * r.uniform()) as f32).collect()
}

/// max |a − b| / max |b|.
fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

fn round_bf16(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| Bf16::from_f32(x).to_f32()).collect()
}

/// One convolution (+ bias, + residual, ReLU) on the NHWC path against candle's conv2d.
/// `winograd` packs the 3×3 stride-1 convolution in the Winograd form.
fn check_conv<T: Elem>(
    isa: Isa,
    dims: (usize, usize, usize, usize),
    (cout, k, stride, pad): (usize, usize, usize, usize),
    winograd: bool,
) {
    let (b, cin, h, w) = dims;
    let gather = pad > 1;
    let dev = Device::Cpu;
    let seed = (cin * 31 + cout * 7 + k * 3 + stride) as u64;
    let mut x = uniform(b * cin * h * w, seed, -1.0, 1.0);
    let mut wt = uniform(cout * cin * k * k, seed + 1, -0.3, 0.3);
    let bias = uniform(cout, seed + 2, -0.5, 0.5);
    if T::PRECISION == Precision::Bf16 {
        // Compare on the values the bf16 kernel sees.
        x = round_bf16(&x);
        wt = round_bf16(&wt);
    }
    let xt = Tensor::from_vec(x.clone(), dims, &dev).unwrap();
    let conv = Conv2d::from_tensors(
        Tensor::from_vec(wt.clone(), (cout, cin, k, k), &dev).unwrap(),
        Some(Tensor::from_vec(bias.clone(), cout, &dev).unwrap()),
        stride,
        pad,
    );
    let y = conv.forward(&xt).unwrap();
    let (_, _, ho, wo) = y.dims4().unwrap();
    let res = uniform(b * cout * ho * wo, seed + 3, -1.0, 1.0);
    let res = if T::PRECISION == Precision::Bf16 { round_bf16(&res) } else { res };
    let rt = Tensor::from_vec(res.clone(), (b, cout, ho, wo), &dev).unwrap();
    let want = (y + rt).unwrap().relu().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();

    let pool = Arc::new(ActPool::new());
    let packed = if winograd {
        PackedConv::<T>::winograd(&wt, &bias, (cout, cin))
    } else {
        PackedConv::<T>::new(&wt, &bias, (cout, cin, k), stride, pad, gather, isa)
    };
    assert_eq!(packed.is_winograd(), winograd);
    let cs_in = if gather { cin } else { padded_channels(cin) };
    let xa = Act::<T>::from_nchw(Some(&pool), &x, dims, cs_in, if gather { pad } else { 1 });
    let ra = Act::<T>::from_nchw(Some(&pool), &res, (b, cout, ho, wo), padded_channels(cout), 1);
    let out = packed.forward(isa, &xa, Some(&ra), true, Some(&pool));
    assert_eq!((out.h(), out.w(), out.c()), (ho, wo, cout));
    let got = out.to_nchw();
    // bf16 rounds the output once more (half an ulp of 2^-8).
    let tol = if T::PRECISION == Precision::Bf16 { 8e-3 } else { 2e-5 };
    let e = rel_err(&got, &want);
    assert!(e <= tol, "{isa:?} {dims:?}->{cout} k{k} s{stride} p{pad} winograd {winograd}: rel err {e}");
    // The border and the padded channels stay zero.
    let data = out.data();
    for bi in 0..b {
        for xx in 0..wo + 2 {
            let p = bi * out.plane() + xx * out.cs();
            assert!(data[p..p + out.cs()].iter().all(|v| v.to_f32() == 0.0), "top border");
        }
        for y in 0..ho {
            let p = out.pixel(bi, y, 0);
            assert!(data[p + cout..p + out.cs()].iter().all(|v| v.to_f32() == 0.0), "padded channels");
            let l = p - out.cs();
            assert!(data[l..p].iter().all(|v| v.to_f32() == 0.0), "left border");
        }
    }
}

/// `(input dims, cout, kernel, stride, padding)`.
type ConvShape = ((usize, usize, usize, usize), usize, usize, usize, usize);

fn conv_shapes() -> Vec<ConvShape> {
    vec![
        ((2, 64, 12, 40), 64, 3, 1, 1), // layer1-like
        ((1, 32, 10, 20), 64, 3, 2, 1), // stride-2 first conv of a stage
        ((1, 32, 10, 20), 64, 1, 2, 0), // downsample
        ((1, 8, 9, 7), 16, 3, 1, 1),    // channel padding (8 → 32), odd sizes, partial blocks
        ((2, 3, 16, 40), 64, 7, 2, 3),  // camera stem
        ((1, 2, 16, 16), 64, 7, 2, 3),  // LiDAR stem with the ground plane
        ((1, 96, 4, 6), 128, 3, 1, 1),  // tiny maps (blocks mostly past the row end)
    ]
}

/// The fp32 kernels this CPU runs, the portable reference first.
fn f32_isas() -> Vec<Isa> {
    let mut isas = vec![Isa::Portable];
    if kernels::caps().avx512 {
        isas.push(Isa::Avx512);
    }
    if kernels::caps().avx2 {
        isas.push(Isa::Avx2);
    }
    // Without AMX the split panels run on the portable split kernel: still the split path.
    isas.push(Isa::AmxBf16x3);
    isas
}

#[test]
fn fp32_convolutions_match_candle() {
    for isa in f32_isas() {
        for (dims, cout, k, s, p) in conv_shapes() {
            check_conv::<f32>(isa, dims, (cout, k, s, p), false);
        }
    }
}

/// The Winograd form of the 3×3 stride-1 convolutions against candle, on every fp32 kernel (the
/// split ISA runs its GEMMs on the FMA kernel): odd sizes (a last tile row and column half
/// outside the map), several tile groups per chunk, channel padding, cin ≠ cout, and maps too
/// small to fill a group (run over channel blocks, with groups that span the batch).
#[test]
fn fp32_winograd_convolutions_match_candle() {
    let shapes = [
        (2, 64, 12, 40, 64),
        (1, 8, 9, 7, 16),
        (1, 32, 7, 9, 64),
        (1, 96, 4, 6, 128),
        (3, 32, 1, 1, 32),
        (1, 64, 40, 70, 32),
        (3, 64, 5, 7, 64),
        (2, 64, 16, 16, 96),
    ];
    for isa in f32_isas() {
        for (b, cin, h, w, cout) in shapes {
            check_conv::<f32>(isa, (b, cin, h, w), (cout, 3, 1, 1), true);
        }
    }
}

#[test]
fn bf16_convolutions_match_candle_on_bf16_values() {
    let mut isas = vec![Isa::Portable];
    if kernels::caps().amx_bf16 {
        isas.push(Isa::Amx);
    } else {
        eprintln!("no AMX here: the AMX kernel is not checked");
    }
    if kernels::caps().avx512_bf16 {
        isas.push(Isa::Avx512Bf16);
    } else {
        eprintln!("no AVX-512 BF16 here: that kernel is not checked");
    }
    for isa in isas {
        for (dims, cout, k, s, p) in conv_shapes() {
            check_conv::<Bf16>(isa, dims, (cout, k, s, p), false);
        }
    }
}

#[test]
fn pooling_and_upsampling_match_candle() {
    let dev = Device::Cpu;
    let (b, c, h, w) = (2, 40, 16, 24);
    // Max-pool follows a ReLU: non-negative inputs.
    let x = uniform(b * c * h * w, 9, 0.0, 2.0);
    let xt = Tensor::from_vec(x.clone(), (b, c, h, w), &dev).unwrap();
    let pool = Arc::new(ActPool::<f32>::new());
    let xa = Act::from_nchw(Some(&pool), &x, (b, c, h, w), padded_channels(c), 1);
    let want =
        crate::model::layers::maxpool_3x3_s2(&xt, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let got = maxpool_3x3_s2(&xa, Some(&pool)).to_nchw();
    assert_eq!(got, want);

    let want = xt.avg_pool2d_with_stride((4, 3), (4, 3)).unwrap().permute((0, 2, 3, 1)).unwrap();
    let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let got = avg_pool_to(&xa, 4, 8);
    assert!(rel_err(&got, &want) < 1e-6);

    let small = uniform(b * 4 * 8 * c, 10, -1.0, 1.0);
    let st = Tensor::from_vec(small.clone(), (b, 4, 8, c), &dev).unwrap().permute((0, 3, 1, 2)).unwrap();
    let up = crate::model::layers::resize_bilinear(&st.contiguous().unwrap(), h, w).unwrap();
    let want = (xt + up).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut xa = xa;
    add_upsampled(&mut xa, &small, 4, 8);
    assert!(rel_err(&xa.to_nchw(), &want) < 1e-6);
}

#[test]
fn recycled_buffers_keep_their_zero_border() {
    let pool = Arc::new(ActPool::<f32>::new());
    for round in 0..3 {
        // Same shapes each round: the second and third get the first round's buffers.
        check_conv_with_pool(&pool, round);
    }
}

fn check_conv_with_pool(pool: &Arc<ActPool<f32>>, round: u64) {
    let (b, cin, h, w, cout) = (1, 32, 6, 10, 32);
    let x = uniform(b * cin * h * w, 20 + round, -1.0, 1.0);
    let wt = uniform(cout * cin * 9, 30, -0.3, 0.3);
    let bias = vec![0.1; cout];
    let packed = PackedConv::<f32>::new(&wt, &bias, (cout, cin, 3), 1, 1, false, Isa::Portable);
    let xa = Act::from_nchw(Some(pool), &x, (b, cin, h, w), cin, 1);
    let y1 = packed.forward(Isa::Portable, &xa, None, true, Some(pool));
    let y2 = packed.forward(Isa::Portable, &y1, None, true, Some(pool));
    let dev = Device::Cpu;
    let conv = Conv2d::from_tensors(
        Tensor::from_vec(wt, (cout, cin, 3, 3), &dev).unwrap(),
        Some(Tensor::from_vec(bias, cout, &dev).unwrap()),
        1,
        1,
    );
    let xt = Tensor::from_vec(x, (b, cin, h, w), &dev).unwrap();
    let want = conv.forward(&conv.forward(&xt).unwrap().relu().unwrap()).unwrap().relu().unwrap();
    let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(rel_err(&y2.to_nchw(), &want) < 2e-5, "round {round}");
}

fn small_inputs(cfg: &ModelConfig, b: usize) -> (Tensor, Tensor, Tensor) {
    let dev = Device::Cpu;
    let cam = uniform(b * 3 * cfg.camera_height * cfg.camera_width, 1, 0.0, 1.0);
    let lid = uniform(b * cfg.lidar_channels * cfg.lidar_height * cfg.lidar_width, 2, 0.0, 1.0);
    let st = uniform(b * cfg.status_dim, 3, -1.0, 1.0);
    (
        Tensor::from_vec(cam, (b, 3, cfg.camera_height, cfg.camera_width), &dev).unwrap(),
        Tensor::from_vec(lid, (b, cfg.lidar_channels, cfg.lidar_height, cfg.lidar_width), &dev).unwrap(),
        Tensor::from_vec(st, (b, cfg.status_dim), &dev).unwrap(),
    )
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Every variant (small config, batch 2): fp32 NHWC equals the candle path on all four outputs
/// (relative error ≤ 1e-4), and the trajectory-only pass equals the full pass.
#[test]
fn fp32_model_equals_candle_path_every_variant() {
    for v in ModelConfig::variant_names() {
        let mut cfg = ModelConfig::small(v).unwrap();
        if *v == "transfuser" {
            cfg.lidar_channels = 2; // the ground-plane raster too
        }
        let t = weights::init(&cfg, 3).unwrap();
        let candle = weights::model_from_tensors(&cfg, &t, BatchNormMode::Folded, &Device::Cpu).unwrap();
        let fast = candle.clone().with_conv_backend(ConvBackend::Nhwc, Precision::Fp32).unwrap();
        assert_eq!(fast.trunk_runtime().conv_backend, ConvBackend::Nhwc);
        assert_eq!(candle.trunk_runtime().conv_backend, ConvBackend::Candle);
        let (c, l, s) = small_inputs(&cfg, 2);
        let a = candle.forward(&c, &l, &s).unwrap();
        let b = fast.forward(&c, &l, &s).unwrap();
        for (name, x, y) in [
            ("trajectory", &b.trajectory, &a.trajectory),
            ("agent_states", &b.agent_states, &a.agent_states),
            ("agent_labels", &b.agent_labels, &a.agent_labels),
            ("bev_semantic_map", &b.bev_semantic_map, &a.bev_semantic_map),
        ] {
            let e = rel_err(&flat(x), &flat(y));
            assert!(e <= 1e-4, "{v} {name}: rel err {e}");
        }
        let traj = fast.forward_trajectory(&c, &l, &s).unwrap();
        assert_eq!(flat(&traj), flat(&b.trajectory), "{v}: trajectory-only pass");
        // Every fp32 kernel, not only the one this CPU picks by default.
        for isa in f32_isas() {
            for winograd in [false, true] {
                let mut m = fast.clone();
                let msc = m.image_msc.as_ref().zip(m.lidar_msc.as_ref());
                let trunks =
                    FastTrunks::build_for(&m.image_encoder, &m.lidar_encoder, msc, Precision::Fp32, isa, winograd)
                        .unwrap();
                let form = if winograd { Conv3x3::Winograd } else { Conv3x3::Direct };
                assert_eq!(trunks.conv3x3(), form);
                m.fast = Some(Arc::new(trunks));
                let out = m.forward(&c, &l, &s).unwrap();
                for (name, x, y) in [
                    ("trajectory", &out.trajectory, &a.trajectory),
                    ("bev", &out.bev_semantic_map, &a.bev_semantic_map),
                ] {
                    let e = rel_err(&flat(x), &flat(y));
                    assert!(e <= 1e-4, "{v} {isa:?} {form} {name}: rel err {e}");
                }
            }
        }
    }
}

/// bf16 trunks (AMX where present, else the fp32 fallback) stay close to fp32 on a small
/// model; the full-size error is measured by `drama bench model` and recorded in the README.
#[test]
fn bf16_model_stays_close_to_fp32() {
    let cfg = ModelConfig::small("drama").unwrap();
    let t = weights::init(&cfg, 4).unwrap();
    let base = weights::model_from_tensors(&cfg, &t, BatchNormMode::Folded, &Device::Cpu).unwrap();
    let f32m = base.clone().with_conv_backend(ConvBackend::Nhwc, Precision::Fp32).unwrap();
    let bf16m = base.with_conv_backend(ConvBackend::Nhwc, Precision::Bf16).unwrap();
    let expect = if kernels::bf16_isa().is_some() { Precision::Bf16 } else { Precision::Fp32 };
    assert_eq!(bf16m.trunk_runtime().precision, expect);
    let (c, l, s) = small_inputs(&cfg, 1);
    let a = flat(&f32m.forward_trajectory(&c, &l, &s).unwrap());
    let b = flat(&bf16m.forward_trajectory(&c, &l, &s).unwrap());
    let e = rel_err(&b, &a);
    assert!(e <= 0.05, "bf16 trajectory rel err {e}");
    assert!(b.iter().all(|v| v.is_finite()));
    // Every bf16 kernel (the AVX-512 BF16 fallback and the portable reference too) gives the same
    // network to f32 rounding: they multiply the same bf16 values.
    let mut reference: Option<Vec<f32>> = None;
    for isa in [Isa::Portable, Isa::Amx, Isa::Avx512Bf16] {
        let mut m = f32m.clone();
        m.fast = Some(Arc::new(
            FastTrunks::build_for(&m.image_encoder, &m.lidar_encoder, None, Precision::Bf16, isa, false).unwrap(),
        ));
        assert_eq!(m.trunk_runtime().precision, Precision::Bf16);
        let out = flat(&m.forward_trajectory(&c, &l, &s).unwrap());
        match &reference {
            None => reference = Some(out),
            Some(r) => assert!(rel_err(&out, r) <= 1e-4, "{isa:?}: {}", rel_err(&out, r)),
        }
    }
    assert!(
        FastTrunks::build_for(&f32m.image_encoder, &f32m.lidar_encoder, None, Precision::Fp32, Isa::Amx, false)
            .is_err()
    );
}

/// The host self-attention (GPT fusion at inference) against candle's attention, on a sequence
/// that is not a whole number of blocks and heads narrower than a block.
#[test]
fn host_self_attention_matches_candle_attention() {
    let dev = Device::Cpu;
    for (b, t, d, heads) in [(2, 45, 64, 4), (1, 70, 96, 2)] {
        let qkv = uniform(b * t * 3 * d, 50 + t as u64, -2.0, 2.0);
        let all = Tensor::from_vec(qkv.clone(), (b, t, 3 * d), &dev).unwrap();
        let part = |i: usize| all.narrow(2, i * d, d).unwrap().contiguous().unwrap();
        let want = crate::model::layers::attention(&part(0), &part(1), &part(2), heads, None, 0.0, false).unwrap();
        let got = self_attention(&qkv, b, t, d, heads);
        let e = rel_err(&got, &flat(&want));
        assert!(e <= 1e-5, "b{b} t{t} d{d} h{heads}: rel err {e}");
    }
}
