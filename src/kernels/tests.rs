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

#[test]
fn f32_kernel_matches_the_reference() {
    let isa = f32_isa();
    if isa == Isa::Portable {
        eprintln!("no AVX-512 on this CPU: only the portable f32 kernel exists here");
    }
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
            assert!(max_rel(&got, &want) < 1e-5, "k={k} lda={lda}: {}", max_rel(&got, &want));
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
