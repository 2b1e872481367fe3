//! The ISA kernels against the portable reference on the same packed operands.

use super::*;

/// A small deterministic generator (xorshift) for test operands.
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Shapes like the trunk's: 9 taps of a padded 3×3 conv with stride 1 and 2, one tap (1×1),
/// and a longer K.
fn cases() -> Vec<(usize, usize, Vec<usize>)> {
    // (k, lda, tap offsets)
    let wp = 40;
    let three_by_three = |c: usize| (0..9).map(|t| ((t / 3) * wp + t % 3) * c).collect::<Vec<_>>();
    vec![
        (64, 64, three_by_three(64)),
        (64, 128, three_by_three(64)),
        (32, 32, vec![0]),
        (256, 256, vec![(wp + 1) * 256]),
        (160, 160, vec![0]),
    ]
}

fn max_rel(a: &[f32], b: &[f32]) -> f32 {
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

/// The f32 kernels this CPU runs besides the portable one.
fn f32_isas() -> Vec<Isa> {
    let c = caps();
    let isas: Vec<Isa> =
        [(c.avx512, Isa::Avx512), (c.avx2, Isa::Avx2)].into_iter().filter(|p| p.0).map(|p| p.1).collect();
    if isas.is_empty() {
        eprintln!("neither AVX-512 nor AVX2 on this CPU: only the portable f32 kernel exists here");
    }
    isas
}

#[test]
fn f32_kernel_matches_the_reference() {
    for isa in f32_isas() {
        check_f32_kernel(isa);
    }
}

fn check_f32_kernel(isa: Isa) {
    for (k, lda, taps) in cases() {
        let n = 64;
        let len = taps.iter().max().unwrap() + 40 * lda + k + 64;
        let a = values(len, 1);
        let w = values(taps.len() * k * n, 2);
        let packed = pack_f32(&w, taps.len(), k, n);
        let base = [3 * lda, 3 * lda + 16 * lda + 5];
        let blk = BlockA { a: &a, base, lda, taps: &taps, k };
        for nb in 0..n / NB {
            let panel = &packed[nb * panel_len(taps.len(), k)..];
            let mut got = [0f32; MB * NB];
            let mut want = [0f32; MB * NB];
            f32_block(isa, &blk, panel, &mut got);
            portable::f32_block(&blk, panel, &mut want);
            assert!(max_rel(&got, &want) < 1e-5, "{} k={k} lda={lda}: {}", isa.name(), max_rel(&got, &want));
            // The reference itself against a direct sum over the unpacked weights.
            for i in [0, 7, 16, 31] {
                for j in [0, 5, 31] {
                    let mut s = 0f64;
                    for (t, &off) in taps.iter().enumerate() {
                        for kk in 0..k {
                            let av = a[base[i / HALF] + off + (i % HALF) * lda + kk] as f64;
                            s += av * w[(t * k + kk) * n + nb * NB + j] as f64;
                        }
                    }
                    assert!((want[i * NB + j] as f64 - s).abs() < 1e-3, "reference at ({i},{j})");
                }
            }
        }
    }
}

#[test]
fn amx_kernel_matches_the_reference() {
    if !caps().amx_bf16 {
        eprintln!("no AMX bf16 on this CPU or kernel: the AMX kernel is not exercised");
        return;
    }
    check_bf16_kernel(Isa::Amx);
}

#[test]
fn avx512_bf16_kernel_matches_the_reference() {
    if !caps().avx512_bf16 {
        eprintln!("no AVX-512 BF16 on this CPU: that kernel is not exercised");
        return;
    }
    check_bf16_kernel(Isa::Avx512Bf16);
}

fn check_bf16_kernel(isa: Isa) {
    for (k, lda, taps) in cases() {
        let n = 64;
        let len = taps.iter().max().unwrap() + 40 * lda + k + 64;
        let a: Vec<Bf16> = values(len, 3).into_iter().map(Bf16::from_f32).collect();
        let w = values(taps.len() * k * n, 4);
        let packed = pack_bf16(&w, taps.len(), k, n);
        let base = [lda, 2 * lda + 16 * lda];
        let blk = BlockA { a: &a, base, lda, taps: &taps, k };
        for nb in 0..n / NB {
            let panel = &packed[nb * panel_len(taps.len(), k)..];
            let mut got = [0f32; MB * NB];
            let mut want = [0f32; MB * NB];
            bf16_block(isa, &blk, panel, &mut got);
            portable::bf16_block(&blk, panel, &mut want);
            assert!(max_rel(&got, &want) < 1e-5, "{isa:?} k={k} lda={lda}: {}", max_rel(&got, &want));
            // The reference against the unpacked bf16-rounded weights.
            let i = 17;
            let j = 20;
            let mut s = 0f64;
            for (t, &off) in taps.iter().enumerate() {
                for kk in 0..k {
                    let av = a[base[1] + off + lda + kk].to_f32() as f64;
                    s += av * Bf16::from_f32(w[(t * k + kk) * n + nb * NB + j]).to_f32() as f64;
                }
            }
            assert!((want[i * NB + j] as f64 - s).abs() < 1e-3);
        }
    }
}

#[test]
fn kernels_work_on_many_threads() {
    // Each rayon thread configures its own tiles; results must not depend on the thread.
    use rayon::prelude::*;
    let (k, lda, taps) = cases().remove(0);
    let len = taps.iter().max().unwrap() + 40 * lda + k + 64;
    let af = values(len, 5);
    let ab: Vec<Bf16> = af.iter().copied().map(Bf16::from_f32).collect();
    let w = values(taps.len() * k * NB, 6);
    let pf = pack_f32(&w, taps.len(), k, NB);
    let pb = pack_bf16(&w, taps.len(), k, NB);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(4).build().unwrap();
    let bf16_isa = if caps().amx_bf16 { Isa::Amx } else { Isa::Portable };
    let results: Vec<([f32; MB * NB], [f32; MB * NB])> = pool.install(|| {
        (0..16)
            .into_par_iter()
            .map(|_| {
                let mut x = [0f32; MB * NB];
                let mut y = [0f32; MB * NB];
                f32_block(f32_isa(), &BlockA { a: &af, base: [0, 16 * lda], lda, taps: &taps, k }, &pf, &mut x);
                bf16_block(bf16_isa, &BlockA { a: &ab, base: [0, 16 * lda], lda, taps: &taps, k }, &pb, &mut y);
                (x, y)
            })
            .collect()
    });
    for r in &results[1..] {
        assert_eq!(r.0, results[0].0);
        assert_eq!(r.1, results[0].1);
    }
}

#[test]
fn epilogues_match_the_plain_build() {
    let acc = values(40, 7);
    let bias = values(40, 8);
    let res = values(40, 9);
    let resb: Vec<Bf16> = res.iter().copied().map(Bf16::from_f32).collect();
    for relu in [false, true] {
        for with_res in [false, true] {
            // A block row (32 channels, the AVX-512 BF16 conversion where the CPU has it).
            let mut c = vec![Bf16::default(); NB];
            let mut d = vec![Bf16::default(); NB];
            epilogue_bf16(&acc, &bias, with_res.then_some(&resb[..]), relu, &mut c);
            portable::epilogue_bf16(&acc, &bias, with_res.then_some(&resb[..]), relu, &mut d);
            assert_eq!(c, d, "32-channel row, relu {relu}, residual {with_res}");
            let mut a = vec![0f32; 37];
            let mut b = vec![0f32; 37];
            epilogue_f32(&acc, &bias, with_res.then_some(&res[..]), relu, &mut a);
            portable::epilogue_f32(&acc, &bias, with_res.then_some(&res[..]), relu, &mut b);
            assert_eq!(a, b);
            let mut c = vec![Bf16::default(); 37];
            let mut d = vec![Bf16::default(); 37];
            epilogue_bf16(&acc, &bias, with_res.then_some(&resb[..]), relu, &mut c);
            portable::epilogue_bf16(&acc, &bias, with_res.then_some(&resb[..]), relu, &mut d);
            assert_eq!(c, d);
            if relu {
                assert!(a.iter().all(|v| *v >= 0.0));
            }
        }
    }
}

#[test]
#[should_panic(expected = "past the input")]
fn out_of_bounds_blocks_are_refused() {
    let a = vec![0f32; 100];
    let taps = [0usize];
    let panel = vec![0f32; 32 * NB];
    let mut acc = [0f32; MB * NB];
    f32_block(f32_isa(), &BlockA { a: &a, base: [0, 50], lda: 4, taps: &taps, k: 32 }, &panel, &mut acc);
}

#[test]
#[should_panic(expected = "past the input")]
fn split_blocks_check_the_low_parts_too() {
    // 16 rows of 32 high parts fit (15·32 + 32 = 512 elements), their low parts do not.
    let a = vec![Bf16::default(); 520];
    let taps = [0usize];
    let panel = vec![Bf16::default(); split_panel_len(1, 32)];
    let mut acc = [0f32; MB * NB];
    split_block(Isa::AmxBf16x3, &BlockA { a: &a, base: [0, 0], lda: 32, taps: &taps, k: 32 }, &panel, &mut acc);
}

#[test]
fn split_kernel_keeps_fp32_accuracy() {
    if !caps().amx_bf16 {
        eprintln!("no AMX bf16 on this CPU or kernel: only the portable split kernel is exercised");
    }
    for (k, lda, taps) in cases() {
        let n = 64;
        // Pixels of `k` values, so that the split copy keeps each row's parts together.
        let len = (taps.iter().max().unwrap() + 40 * lda + k + 64).div_ceil(k) * k;
        let a = values(len, 11);
        let w = values(taps.len() * k * n, 12);
        let mut sa = vec![Bf16::default(); 2 * len];
        split_f32(&a, k, &mut sa);
        let mut plain = vec![Bf16::default(); 2 * len];
        portable::split_f32(&a, k, &mut plain);
        assert_eq!(sa, plain, "AVX-512 and plain splits differ");
        let pf = pack_f32(&w, taps.len(), k, n);
        let ps = pack_split(&w, taps.len(), k, n);
        let base = [lda, 2 * lda + 16 * lda];
        let blk = BlockA { a: &a, base, lda, taps: &taps, k };
        let taps2: Vec<usize> = taps.iter().map(|t| 2 * t).collect();
        let sblk = BlockA { a: &sa, base: [2 * base[0], 2 * base[1]], lda: 2 * lda, taps: &taps2, k };
        for nb in 0..n / NB {
            let mut want = [0f32; MB * NB];
            let mut reference = [0f32; MB * NB];
            let mut got = [0f32; MB * NB];
            portable::f32_block(&blk, &pf[nb * panel_len(taps.len(), k)..], &mut want);
            let panel = &ps[nb * split_panel_len(taps.len(), k)..];
            portable::split_block(&sblk, panel, &mut reference);
            split_block(Isa::AmxBf16x3, &sblk, panel, &mut got);
            assert!(
                max_rel(&got, &reference) < 1e-6,
                "k={k} lda={lda}: AMX vs reference {}",
                max_rel(&got, &reference)
            );
            // Against the f32 products: about 16 significant bits per product, far from bf16's 8.
            let e = max_rel(&reference, &want);
            assert!(e < 2e-5, "k={k} lda={lda}: split vs f32 {e}");
        }
    }
}

/// One instruction set's builds of the plain loops (and its scan), as function pointers.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::type_complexity)]
struct Builds {
    name: &'static str,
    epilogue_f32: fn(&[f32], &[f32], Option<&[f32]>, bool, &mut [f32]),
    epilogue_bf16: fn(&[f32], &[f32], Option<&[Bf16]>, bool, &mut [Bf16]),
    silu_inplace: fn(&mut [f32]),
    mul_silu: fn(&mut [f32], &[f32]),
    dt_decay: fn(&[f32], &[f32], &[f32], &mut [f32], &mut [f32]),
    mul_acc: fn(&mut [f32], &[f32], &[f32]),
    gate_rms_norm: fn(&mut [f32], &[f32], &[f32], f32),
    layer_norm: fn(&mut [f32], &[f32], &[f32], f32),
    softmax_scaled: fn(&mut [f32], f32),
    max_assign_f32: fn(&mut [f32], &[f32]),
    max_assign_bf16: fn(&mut [Bf16], &[Bf16]),
    ycc_quarter: fn(super::math::YccRows<'_>, usize, &mut [f32], &mut [f32], &mut [f32]),
    scan_block: fn(&super::scan::ScanBlock<'_>, usize, &mut [f32], &mut [f32]),
}

/// The [`Builds`] of ISA module `$m` (`avx2`, `avx512`): the same functions under the same names.
#[cfg(target_arch = "x86_64")]
macro_rules! builds {
    ($m:ident) => {
        Builds {
            name: stringify!($m),
            epilogue_f32: super::$m::epilogue_f32,
            epilogue_bf16: super::$m::epilogue_bf16,
            silu_inplace: super::$m::silu_inplace,
            mul_silu: super::$m::mul_silu,
            dt_decay: super::$m::dt_decay,
            mul_acc: super::$m::mul_acc,
            gate_rms_norm: super::$m::gate_rms_norm,
            layer_norm: super::$m::layer_norm,
            softmax_scaled: super::$m::softmax_scaled,
            max_assign_f32: super::$m::max_assign_f32,
            max_assign_bf16: super::$m::max_assign_bf16,
            ycc_quarter: super::$m::ycc_quarter,
            scan_block: super::$m::scan_block,
        }
    };
}

/// The AVX2 builds of the plain loops compute exactly what the plain build computes (the same
/// operations in the same order, with the features on), and the AVX2 scan the same to rounding, on
/// CPUs with AVX2 whatever else they have.
#[cfg(target_arch = "x86_64")]
#[test]
fn avx2_builds_equal_the_plain_loops() {
    if !caps().avx2 {
        eprintln!("no AVX2 on this CPU: its builds are not exercised");
        return;
    }
    check_builds(&builds!(avx2));
}

/// The same for the AVX-512 builds, on CPUs with AVX-512 (F, BW, VL).
#[cfg(target_arch = "x86_64")]
#[test]
fn avx512_builds_equal_the_plain_loops() {
    if !caps().avx512 {
        eprintln!("no AVX-512 on this CPU: its builds are not exercised");
        return;
    }
    check_builds(&builds!(avx512));
}

#[cfg(target_arch = "x86_64")]
fn check_builds(k: &Builds) {
    use super::{math, scan};
    let isa = k.name;
    let n = 203;
    let (x, y, z) = (values(n, 3), values(n, 4), values(n, 5));
    let to_bf16 = |v: &[f32]| v.iter().map(|&f| Bf16::from_f32(f)).collect::<Vec<_>>();
    for (res, relu) in [(None, false), (Some(&z[..]), true)] {
        let (mut a, mut b) = (vec![0f32; n], vec![0f32; n]);
        (k.epilogue_f32)(&x, &y, res, relu, &mut a);
        portable::epilogue_f32_body(&x, &y, res, relu, &mut b);
        assert_eq!(a, b, "{isa} epilogue_f32");
        let res16 = res.map(to_bf16);
        let (mut a, mut b) = (vec![Bf16::default(); n], vec![Bf16::default(); n]);
        (k.epilogue_bf16)(&x, &y, res16.as_deref(), relu, &mut a);
        portable::epilogue_bf16_body(&x, &y, res16.as_deref(), relu, &mut b);
        assert_eq!(a, b, "{isa} epilogue_bf16");
    }
    let scaled: Vec<f32> = x.iter().map(|v| v * 30.0).collect();
    let (mut a, mut b) = (scaled.clone(), scaled.clone());
    (k.silu_inplace)(&mut a);
    math::silu_inplace_body(&mut b);
    assert_eq!(a, b, "{isa} silu");
    let (mut a, mut b) = (y.clone(), y.clone());
    (k.mul_silu)(&mut a, &scaled);
    math::mul_silu_body(&mut b, &scaled);
    assert_eq!(a, b, "{isa} mul_silu");
    let neg: Vec<f32> = z.iter().map(|v| -0.1 - v.abs()).collect();
    let (mut dt_a, mut dec_a, mut dt_b, mut dec_b) = (vec![0f32; n], vec![0f32; n], vec![0f32; n], vec![0f32; n]);
    (k.dt_decay)(&scaled, &y, &neg, &mut dt_a, &mut dec_a);
    math::dt_decay_body(&scaled, &y, &neg, &mut dt_b, &mut dec_b);
    assert_eq!((dt_a, dec_a), (dt_b, dec_b), "{isa} dt_decay");
    let (mut a, mut b) = (z.clone(), z.clone());
    (k.mul_acc)(&mut a, &x, &y);
    math::mul_acc_body(&mut b, &x, &y);
    assert_eq!(a, b, "{isa} mul_acc");
    let (mut a, mut b) = (x.clone(), x.clone());
    (k.gate_rms_norm)(&mut a, &y, &z, 1e-5);
    math::gate_rms_norm_body(&mut b, &y, &z, 1e-5);
    assert_eq!(a, b, "{isa} gate_rms_norm");
    let (mut a, mut b) = (x.clone(), x.clone());
    (k.layer_norm)(&mut a, &y, &z, 1e-5);
    math::layer_norm_body(&mut b, &y, &z, 1e-5);
    assert_eq!(a, b, "{isa} layer_norm");
    let (mut a, mut b) = (scaled.clone(), scaled.clone());
    (k.softmax_scaled)(&mut a, 0.7);
    math::softmax_scaled_body(&mut b, 0.7);
    assert_eq!(a, b, "{isa} softmax_scaled");
    let mut with_nan = y.clone();
    with_nan[7] = f32::NAN;
    let (mut a, mut b) = (x.clone(), x.clone());
    (k.max_assign_f32)(&mut a, &with_nan);
    math::max_assign_f32_body(&mut b, &with_nan);
    assert_eq!(a, b, "{isa} max_assign_f32");
    let (mut a, mut b) = (to_bf16(&x), to_bf16(&x));
    (k.max_assign_bf16)(&mut a, &to_bf16(&with_nan));
    math::max_assign_bf16_body(&mut b, &to_bf16(&with_nan));
    assert_eq!(a, b, "{isa} max_assign_bf16");

    let bytes =
        |seed: u64, len: usize| values(len, seed).iter().map(|v| ((v + 1.0) * 127.5) as u8).collect::<Vec<u8>>();
    let (y0, y1, cb0, cb1, cr0, cr1) =
        (bytes(6, 1920), bytes(7, 1920), bytes(8, 960), bytes(9, 960), bytes(10, 960), bytes(11, 960));
    let rows = math::YccRows { y: [&y0, &y1], cb: [&cb0, &cb1], cr: [&cr0, &cr1] };
    let (mut a, mut b) =
        ([vec![0f32; 272], vec![0f32; 272], vec![0f32; 272]], [vec![0f32; 272], vec![0f32; 272], vec![0f32; 272]]);
    {
        let [r, g, bl] = &mut a;
        (k.ycc_quarter)(rows, 417, r, g, bl);
        let [r, g, bl] = &mut b;
        math::ycc_quarter_body(rows, 417, r, g, bl);
    }
    assert_eq!(a, b, "{isa} ycc_quarter");

    let (l, states, heads) = (29usize, 10usize, 2usize);
    let stride = scan::LANES + 2 * states + 3;
    let xbc = values(l * stride, 12);
    let dt: Vec<f32> = values(l * heads, 13).iter().map(|v| 0.05 + 0.25 * (v + 1.0)).collect();
    let decay: Vec<f32> = dt.iter().enumerate().map(|(i, &v)| (-v * (0.7 + i as f32 % 2.0)).exp()).collect();
    let mut blk = scan::ScanBlock {
        xbc: &xbc,
        stride,
        x_off: 1,
        width: 13,
        b_off: scan::LANES + 1,
        c_off: scan::LANES + 1 + states,
        dt: &dt,
        dt_stride: heads,
        decay: &decay,
        dt_cols: [0; scan::LANES],
        d: [0.0; scan::LANES],
        n: states,
    };
    for j in 0..scan::LANES {
        (blk.dt_cols[j], blk.d[j]) = ((j / 8).min(heads - 1), 0.3 - j as f32 * 0.1);
    }
    let (mut state, mut a, mut b) =
        (vec![0f32; states * scan::LANES], vec![0f32; l * scan::LANES], vec![0f32; l * scan::LANES]);
    (k.scan_block)(&blk, l, &mut state, &mut a);
    scan::scan_block_body(&blk, l, &mut state, &mut b);
    // the intrinsics fuse the multiply-adds: equal to rounding
    assert!(max_rel(&a, &b) < 1e-5, "{isa} scan_block: {}", max_rel(&a, &b));
    assert!((0..l).all(|t| a[t * scan::LANES + 13..(t + 1) * scan::LANES].iter().all(|&v| v == 0.0)));
}

/// The softmax row kernel against a float64 softmax, on lengths with and without a tail.
#[test]
fn softmax_matches_a_float64_softmax() {
    for n in [1usize, 7, 16, 320, 333] {
        let x: Vec<f32> = values(n, 40 + n as u64).iter().map(|v| v * 9.0).collect();
        let mut got = x.clone();
        super::math::softmax_scaled(&mut got, 0.35);
        let m = x.iter().map(|&v| f64::from(v) * 0.35).fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = x.iter().map(|&v| (f64::from(v) * 0.35 - m).exp()).collect();
        let s: f64 = e.iter().sum();
        for (g, w) in got.iter().zip(&e) {
            assert!((f64::from(*g) - w / s).abs() < 1e-6, "n {n}: {g} vs {}", w / s);
        }
    }
}
