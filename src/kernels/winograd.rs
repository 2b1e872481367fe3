//! Winograd F(2×2, 3×3) transforms for the fp32 3×3 stride-1 convolutions.
//!
//! A 2 × 2 tile of output needs the 4 × 4 input pixels under it. Winograd's minimal filtering
//! (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016) computes it as
//! `Y = Aᵀ [Σ_ci (G g Gᵀ) ⊙ (Bᵀ d B)] A`: the input tile `d` and the kernel `g` are carried into a
//! 4 × 4 transformed domain, multiplied point by point and summed over the input channels there
//! (16 independent GEMMs over tiles × channels, the block GEMM's work), and brought back. That is
//! 16 multiplies per output tile and channel pair where the direct form needs 36: 2.25 times fewer.
//! The transforms are additions only (`G` has halves, applied once to the weights at load), and
//! each runs over the channels of a tile, which are contiguous in NHWC.
//!
//! Transformed values are indexed `ξ = 4·r + c` (row `r`, column `c` of the 4 × 4 domain).

use super::NB;

/// Points of the transformed domain (4 × 4).
pub const POINTS: usize = 16;

/// Channels handled per step of the transforms (two ymm, one zmm).
const L: usize = 16;

#[inline(always)]
pub(super) fn input_tile_body(rows: [&[f32]; 4], c: usize, out: &mut [f32], stride: usize) {
    for ch in (0..c).step_by(L) {
        // d[r][q]: pixel q of tile row r, channels ch..ch + 16.
        let mut d = [[[0f32; L]; 4]; 4];
        for (dr, row) in d.iter_mut().zip(rows) {
            for (q, dq) in dr.iter_mut().enumerate() {
                dq.copy_from_slice(&row[q * c + ch..q * c + ch + L]);
            }
        }
        // Down the columns, Bᵀ d with Bᵀ = [[1, 0, −1, 0], [0, 1, 1, 0], [0, −1, 1, 0], [0, 1, 0, −1]] ...
        let mut t = [[[0f32; L]; 4]; 4];
        for q in 0..4 {
            for l in 0..L {
                let (d0, d1, d2, d3) = (d[0][q][l], d[1][q][l], d[2][q][l], d[3][q][l]);
                t[0][q][l] = d0 - d2;
                t[1][q][l] = d1 + d2;
                t[2][q][l] = d2 - d1;
                t[3][q][l] = d1 - d3;
            }
        }
        // ... then along the rows, (Bᵀ d) B.
        let mut v = [[0f32; L]; POINTS];
        for r in 0..4 {
            for l in 0..L {
                let (t0, t1, t2, t3) = (t[r][0][l], t[r][1][l], t[r][2][l], t[r][3][l]);
                v[4 * r][l] = t0 - t2;
                v[4 * r + 1][l] = t1 + t2;
                v[4 * r + 2][l] = t2 - t1;
                v[4 * r + 3][l] = t1 - t3;
            }
        }
        for (xi, vx) in v.iter().enumerate() {
            out[xi * stride + ch..xi * stride + ch + L].copy_from_slice(vx);
        }
    }
}

/// Carries one 4 × 4 input tile into the transformed domain: `rows[r]` holds the tile's row `r`,
/// 4 pixels of `c` channels each (`4·c` values, pixel-major), and `Bᵀ d B` at point `ξ` for
/// channel `j` goes to `out[ξ·stride + j]`. `c` is a multiple of 16. The AVX-512 (else AVX2) build
/// of the same loop runs when the CPU has it.
pub fn input_tile(rows: [&[f32]; 4], c: usize, out: &mut [f32], stride: usize) {
    assert!(c.is_multiple_of(L) && rows.iter().all(|r| r.len() >= 4 * c), "winograd input_tile: bad rows");
    assert!(stride >= c && out.len() >= (POINTS - 1) * stride + c, "winograd input_tile: output too short");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::winograd_input_tile(rows, c, out, stride);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::winograd_input_tile(rows, c, out, stride);
    }
    input_tile_body(rows, c, out, stride)
}

#[inline(always)]
pub(super) fn output_tile_body(m: &[[f32; super::MB * NB]], i: usize, y: &mut [[f32; NB]; 4]) {
    assert!(m.len() == POINTS && i < super::MB);
    let o = i * NB;
    for j in 0..NB {
        // Down the columns, Aᵀ M with Aᵀ = [[1, 1, 1, 0], [0, 1, −1, −1]], then along the rows, (Aᵀ M) A.
        let mut s = [[0f32; 4]; 2];
        for q in 0..4 {
            let (m0, m1, m2, m3) = (m[q][o + j], m[4 + q][o + j], m[8 + q][o + j], m[12 + q][o + j]);
            s[0][q] = m0 + m1 + m2;
            s[1][q] = m1 - m2 - m3;
        }
        for p in 0..2 {
            y[2 * p][j] = s[p][0] + s[p][1] + s[p][2];
            y[2 * p + 1][j] = s[p][1] - s[p][2] - s[p][3];
        }
    }
}

/// Brings row `i` of the 16 transformed-domain block products back: `m[ξ][i·32 + j]` holds `M_ξ`
/// for output channel `j` of tile `i`, and `y[2·p + q][j]` receives output pixel `(p, q)` of the
/// tile, `Aᵀ M A`. The AVX-512 (else AVX2) build of the same loop runs when the CPU has it.
pub fn output_tile(m: &[[f32; super::MB * NB]], i: usize, y: &mut [[f32; NB]; 4]) {
    assert!(m.len() == POINTS && i < super::MB, "winograd output_tile: bad block");
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx512 {
        return super::avx512::winograd_output_tile(m, i, y);
    }
    #[cfg(target_arch = "x86_64")]
    if super::caps().avx2 {
        return super::avx2::winograd_output_tile(m, i, y);
    }
    output_tile_body(m, i, y)
}

/// The transformed weights `U = G g Gᵀ` of a 3 × 3 convolution (`weight` `[cout, cin, 3, 3]`,
/// PyTorch layout) as `[ξ][ci][co]` over `cin_s` × `cout_s` (zeros in the padding), computed in
/// f64 and rounded once: the layout [`super::pack_f32`] takes with 16 taps.
pub fn transform_weights(weight: &[f32], (cout, cin): (usize, usize), cin_s: usize, cout_s: usize) -> Vec<f32> {
    assert!(weight.len() == cout * cin * 9 && cin_s >= cin && cout_s >= cout, "winograd weights: bad shape");
    const G: [[f64; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];
    let mut u = vec![0f32; POINTS * cin_s * cout_s];
    // Input channel outer, output channel inner: the 16 rows written are contiguous in `co`.
    for ci in 0..cin {
        for co in 0..cout {
            let g = &weight[(co * cin + ci) * 9..][..9];
            // G g (4 × 3), then (G g) Gᵀ (4 × 4).
            let mut gg = [[0f64; 3]; 4];
            for (r, gr) in G.iter().enumerate() {
                for c in 0..3 {
                    gg[r][c] = gr[0] * f64::from(g[c]) + gr[1] * f64::from(g[3 + c]) + gr[2] * f64::from(g[6 + c]);
                }
            }
            for (r, ggr) in gg.iter().enumerate() {
                for (q, gq) in G.iter().enumerate() {
                    let v = ggr[0] * gq[0] + ggr[1] * gq[1] + ggr[2] * gq[2];
                    u[((4 * r + q) * cin_s + ci) * cout_s + co] = v as f32;
                }
            }
        }
    }
    u
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Uniform values in [−1, 1) from a xorshift generator.
    struct Values(u64);

    impl Values {
        fn next(&mut self) -> f32 {
            let s = &mut self.0;
            *s ^= *s << 13;
            *s ^= *s >> 7;
            *s ^= *s << 17;
            ((*s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
    }

    /// The transforms against the direct 3 × 3 correlation of one tile, in f64.
    #[test]
    fn a_tile_through_the_transforms_is_the_direct_convolution() {
        let mut r = Values(0x9E37_79B9_7F4A_7C15);
        let c = 16;
        let (cin, cout) = (3, 32);
        let d: Vec<f32> = (0..16 * c).map(|_| r.next()).collect();
        let g: Vec<f32> = (0..cout * cin * 9).map(|_| 0.5 * r.next()).collect();
        let rows: [&[f32]; 4] = std::array::from_fn(|k| &d[k * 4 * c..(k + 1) * 4 * c]);
        let mut v = vec![0f32; POINTS * c];
        input_tile(rows, c, &mut v, c);
        let u = transform_weights(&g, (cout, cin), c, NB);
        let mut m = vec![[0f32; super::super::MB * NB]; POINTS];
        for (xi, mx) in m.iter_mut().enumerate() {
            for co in 0..NB {
                mx[co] = (0..cin).map(|ci| v[xi * c + ci] * u[(xi * c + ci) * NB + co]).sum();
            }
        }
        let mut y = [[0f32; NB]; 4];
        output_tile(&m, 0, &mut y);
        for co in 0..cout {
            for p in 0..2 {
                for q in 0..2 {
                    let mut want = 0f64;
                    for ci in 0..cin {
                        for kh in 0..3 {
                            for kw in 0..3 {
                                let x = d[((p + kh) * 4 + q + kw) * c + ci];
                                want += f64::from(x) * f64::from(g[(co * cin + ci) * 9 + kh * 3 + kw]);
                            }
                        }
                    }
                    let got = y[2 * p + q][co];
                    assert!((f64::from(got) - want).abs() < 1e-5, "co {co} ({p},{q}): {got} vs {want}");
                }
            }
        }
    }

    /// The builds this CPU runs (AVX-512, AVX2) compute exactly what the plain loops compute.
    #[test]
    fn the_isa_builds_equal_the_plain_loops() {
        let mut r = Values(0x2545_F491_4F6C_DD1D);
        let c = 96;
        let d: Vec<f32> = (0..16 * c).map(|_| r.next()).collect();
        let rows: [&[f32]; 4] = std::array::from_fn(|k| &d[k * 4 * c..(k + 1) * 4 * c]);
        let stride = c + 7;
        let (mut a, mut b) = (vec![0f32; POINTS * stride], vec![0f32; POINTS * stride]);
        input_tile(rows, c, &mut a, stride);
        input_tile_body(rows, c, &mut b, stride);
        assert_eq!(a, b, "input_tile");
        let m: Vec<[f32; super::super::MB * NB]> = (0..POINTS).map(|_| std::array::from_fn(|_| r.next())).collect();
        for i in [0, 13, 31] {
            let (mut ya, mut yb) = ([[0f32; NB]; 4], [[0f32; NB]; 4]);
            output_tile(&m, i, &mut ya);
            output_tile_body(&m, i, &mut yb);
            assert_eq!(ya, yb, "output_tile row {i}");
            #[cfg(target_arch = "x86_64")]
            if super::super::caps().avx2 {
                let mut y2 = [[0f32; NB]; 4];
                super::super::avx2::winograd_output_tile(&m, i, &mut y2);
                assert_eq!(y2, yb, "AVX2 output_tile row {i}");
            }
        }
        #[cfg(target_arch = "x86_64")]
        if super::super::caps().avx2 {
            let mut a2 = vec![0f32; POINTS * stride];
            super::super::avx2::winograd_input_tile(rows, c, &mut a2, stride);
            assert_eq!(a2, b, "AVX2 input_tile");
        }
    }
}
