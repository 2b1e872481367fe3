//! A convolution with BatchNorm folded in and weights packed once, run as shifted-GEMM blocks.

use std::cell::RefCell;
use std::sync::Arc;

use rayon::prelude::*;

use super::{Act, ActPool, AlignedBuf, Elem, Precision, padded_channels};
use crate::kernels::winograd::{self, POINTS};
use crate::kernels::{self, Bf16, BlockA, HALF, Isa, K_ALIGN, MB, NB};

/// Packed weights in the layout of the kernel they were packed for.
#[derive(Debug)]
enum Panels<T> {
    /// `T` panels for [`Elem::block`].
    Native(AlignedBuf<T>),
    /// bf16 pairs for [`kernels::split_block`] (fp32 on [`Isa::AmxBf16x3`]).
    Split(AlignedBuf<Bf16>),
}

thread_local! {
    /// The split (bf16-pair) copy of the current layer's input, reused across layers and
    /// requests by the thread that runs them.
    static SPLIT_INPUT: RefCell<AlignedBuf<Bf16>> = RefCell::new(AlignedBuf::default());
    /// The Winograd form's scratch of the thread that runs a chunk: one tile group's transformed
    /// input (`16 × 32 × cin_s`) and the 16 block products of one output-channel block.
    static WINOGRAD_SCRATCH: RefCell<(Vec<f32>, Vec<[f32; MB * NB]>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// Pixels per parallel chunk of the input split.
const SPLIT_CHUNK_PIXELS: usize = 256;

/// How the rows of the A operand are found.
#[derive(Clone, Debug)]
enum Rows {
    /// Read in place from an input with a 1-pixel border: one tap per kernel position, each
    /// `cin_s` long (3×3 and 1×1 convolutions with padding ≤ 1).
    Shifted,
    /// Gathered per block into a scratch buffer: one tap of `k·k·cin` (rounded up to 32) values
    /// per output pixel (the 7×7 stem, whose input carries a border of `pad` pixels).
    Gathered { kdim: usize },
    /// Transformed per group of 32 output tiles of 2 × 2 pixels into Winograd's F(2×2, 3×3)
    /// domain (3×3, stride 1, padding 1, f32 only): 16 taps, one per point of the domain, each a
    /// block GEMM of its own ([`kernels::winograd`]).
    Winograd,
}

/// A packed convolution (square kernel `k`, stride, symmetric padding, bias).
#[derive(Debug)]
pub struct PackedConv<T> {
    cin: usize,
    cin_s: usize,
    cout: usize,
    cout_s: usize,
    k: usize,
    stride: usize,
    pad: usize,
    rows: Rows,
    taps: usize,
    /// `cout_s / 32` panels, each `taps × kdim × 32` weights in the kernel's layout.
    panels: Panels<T>,
    bias: Vec<f32>,
}

impl<T: Elem> PackedConv<T> {
    /// Packs `weight` (`[cout, cin, k, k]`, PyTorch layout) and `bias` (`[cout]`).
    /// `gather` selects the gathered form (for inputs stored without channel padding). `isa`
    /// is the kernel the layer will run on: fp32 on [`Isa::AmxBf16x3`] packs split panels.
    pub fn new(
        weight: &[f32],
        bias: &[f32],
        (cout, cin, k): (usize, usize, usize),
        stride: usize,
        pad: usize,
        gather: bool,
        isa: Isa,
    ) -> Self {
        assert_eq!(weight.len(), cout * cin * k * k, "conv weight size");
        assert_eq!(bias.len(), cout, "conv bias size");
        assert!(gather || pad <= 1, "in-place rows need padding <= 1 (got {pad})");
        let cout_s = padded_channels(cout);
        let (rows, taps, kdim, cin_s) = if gather {
            let kdim = (k * k * cin).div_ceil(K_ALIGN) * K_ALIGN;
            (Rows::Gathered { kdim }, 1, kdim, cin)
        } else {
            let cin_s = padded_channels(cin);
            (Rows::Shifted, k * k, cin_s, cin_s)
        };
        // [tap][kk][co] row-major, zeros in the padding.
        let mut w = vec![0f32; taps * kdim * cout_s];
        for co in 0..cout {
            for ci in 0..cin {
                for kh in 0..k {
                    for kw in 0..k {
                        let v = weight[((co * cin + ci) * k + kh) * k + kw];
                        let (t, kk) = if gather { (0, (kh * k + kw) * cin + ci) } else { (kh * k + kw, ci) };
                        w[(t * kdim + kk) * cout_s + co] = v;
                    }
                }
            }
        }
        let mut b = vec![0f32; cout_s];
        b[..cout].copy_from_slice(bias);
        let panels = if T::PRECISION == Precision::Fp32 && isa == Isa::AmxBf16x3 {
            Panels::Split(AlignedBuf::from_slice(&kernels::pack_split(&w, taps, kdim, cout_s)))
        } else {
            Panels::Native(AlignedBuf::from_slice(&T::pack(&w, taps, kdim, cout_s)))
        };
        Self { cin, cin_s, cout, cout_s, k, stride, pad, rows, taps, panels, bias: b }
    }

    /// Packs a 3×3, stride-1, padding-1 convolution in Winograd's F(2×2, 3×3) form (`weight`
    /// `[cout, cin, 3, 3]`, `bias` `[cout]`): 2.25 times fewer multiplies than the shifted GEMMs, for
    /// the f32 FMA kernels (on [`Isa::AmxBf16x3`] its GEMMs run on AVX-512 FMAs). Its results are close
    /// to the direct form's: the transforms only add, subtract and halve, but they cancel and grow the
    /// weights up to 2.25 times, so the error is a few times f32 rounding (tested to 2e-5 relative).
    pub fn winograd(weight: &[f32], bias: &[f32], (cout, cin): (usize, usize)) -> Self {
        assert!(T::PRECISION == Precision::Fp32, "the Winograd form runs on f32");
        assert_eq!(bias.len(), cout, "conv bias size");
        let (cin_s, cout_s) = (padded_channels(cin), padded_channels(cout));
        let u = winograd::transform_weights(weight, (cout, cin), cin_s, cout_s);
        let mut b = vec![0f32; cout_s];
        b[..cout].copy_from_slice(bias);
        let panels = Panels::Native(AlignedBuf::from_slice(&T::pack(&u, POINTS, cin_s, cout_s)));
        Self { cin, cin_s, cout, cout_s, k: 3, stride: 1, pad: 1, rows: Rows::Winograd, taps: POINTS, panels, bias: b }
    }

    /// Whether this convolution runs in the Winograd form.
    pub fn is_winograd(&self) -> bool {
        matches!(self.rows, Rows::Winograd)
    }

    /// Output channels.
    pub fn cout(&self) -> usize {
        self.cout
    }

    fn kdim(&self) -> usize {
        match self.rows {
            Rows::Shifted | Rows::Winograd => self.cin_s,
            Rows::Gathered { kdim } => kdim,
        }
    }

    /// Output size for an input of `h × w`.
    pub fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        ((h + 2 * self.pad - self.k) / self.stride + 1, (w + 2 * self.pad - self.k) / self.stride + 1)
    }

    /// `act(conv(x) + bias + residual)` into a new buffer with a 1-pixel border. `act` is ReLU
    /// when `relu`. `residual`, when given, has the output's shape.
    pub fn forward(
        &self,
        isa: Isa,
        x: &Act<T>,
        residual: Option<&Act<T>>,
        relu: bool,
        pool: Option<&Arc<ActPool<T>>>,
    ) -> Act<T> {
        match self.rows {
            Rows::Shifted | Rows::Winograd => assert!(x.pad() == 1 && x.cs() == self.cin_s, "conv input layout"),
            Rows::Gathered { .. } => assert!(x.pad() == self.pad && x.cs() == self.cin, "stem input layout"),
        }
        assert_eq!(x.c(), self.cin, "conv input channels");
        let (ho, wo) = self.out_hw(x.h(), x.w());
        let mut out = Act::zeros(pool, x.b(), ho, wo, self.cout, self.cout_s, 1);
        if let Some(r) = residual {
            assert!(
                (r.b(), r.h(), r.w(), r.cs(), r.pad()) == (x.b(), ho, wo, self.cout_s, 1),
                "residual shape differs from the output's"
            );
        }
        if let Rows::Winograd = self.rows {
            self.forward_winograd(isa, x, residual, relu, &mut out);
            return out;
        }
        let kdim = self.kdim();
        let (stride, cs_in, wp_in, plane_in) = (self.stride, x.cs(), x.wp(), x.plane());
        // Element offset of each tap relative to the input pixel of tap (0, 0); input pixel
        // (y·s + dy − pad) is padded pixel (y·s + dy − pad + 1).
        let taps: Vec<usize> = match self.rows {
            Rows::Shifted => (0..self.k * self.k)
                .map(|t| ((t / self.k + 1 - self.pad) * wp_in + (t % self.k + 1 - self.pad)) * cs_in)
                .collect(),
            Rows::Gathered { .. } | Rows::Winograd => vec![0],
        };
        let wp_out = wo + 2;
        let n_blocks = self.cout_s / NB;
        let gathered = matches!(self.rows, Rows::Gathered { .. });
        // The split kernel reads a bf16-pair copy of the input (each pixel's `cs` high parts,
        // then its `cs` low parts), so every element offset doubles. The stem splits its
        // gathered rows instead.
        let mut split_in = match (&self.panels, gathered) {
            (Panels::Split(_), false) => Some(split_input(x)),
            _ => None,
        };
        let emit = |pair: &[(usize, usize)], nb: usize, acc: &[f32; MB * NB], rows: &mut [T], y0: usize, bi: usize| {
            for (h, &(y, x0)) in pair.iter().enumerate() {
                for i in 0..HALF.min(wo - x0) {
                    let x = x0 + i;
                    let o = ((y - y0) * wp_out + x + 1) * self.cout_s + nb * NB;
                    let res = residual.map(|r| {
                        let p = r.pixel(bi, y, x) + nb * NB;
                        &r.data()[p..p + NB]
                    });
                    T::epilogue(
                        &acc[(h * HALF + i) * NB..][..NB],
                        &self.bias[nb * NB..],
                        res,
                        relu,
                        &mut rows[o..o + NB],
                    );
                }
            }
        };
        // One block of output channels `nb`: over `a` with native panels, over its split copy `sa`
        // with split ones.
        let run_block =
            |a: &BlockA<'_, T>, sa: &BlockA<'_, Bf16>, nb: usize, acc: &mut [f32; MB * NB]| match &self.panels {
                Panels::Native(p) => {
                    let plen = kernels::panel_len(self.taps, kdim);
                    T::block(isa, a, &p.as_slice()[nb * plen..(nb + 1) * plen], acc)
                }
                Panels::Split(p) => {
                    let plen = kernels::split_panel_len(self.taps, kdim);
                    kernels::split_block(isa, sa, &p.as_slice()[nb * plen..(nb + 1) * plen], acc)
                }
            };
        let split_taps: Vec<usize> = taps.iter().map(|t| 2 * t).collect();
        let split_data: &[Bf16] = split_in.as_ref().map_or(&[], |b| b.0.as_slice());
        out.par_row_chunks(|bi, y0, y1, rows| {
            // The half-blocks of this chunk: 16 consecutive output pixels of one output row.
            let halves: Vec<(usize, usize)> =
                (y0..y1).flat_map(|y| (0..wo).step_by(HALF).map(move |x0| (y, x0))).collect();
            let mut acc = [0f32; MB * NB];
            if gathered {
                // Gather each block's rows once, then run every panel over it.
                let mut scratch = vec![T::default(); MB * kdim + K_ALIGN];
                let split = matches!(self.panels, Panels::Split(_));
                let mut split_rows = vec![Bf16::default(); if split { 2 * MB * kdim } else { 0 }];
                for pair in halves.chunks(2) {
                    for (h, &(y, x0)) in pair.iter().enumerate() {
                        self.gather_half(x, bi, y, x0, wo, kdim, &mut scratch[h * HALF * kdim..(h + 1) * HALF * kdim]);
                    }
                    let two = pair.len() == 2;
                    let a = BlockA {
                        a: &scratch,
                        base: [0, if two { HALF * kdim } else { 0 }],
                        lda: kdim,
                        taps: &taps,
                        k: kdim,
                    };
                    if split {
                        T::split(&scratch[..MB * kdim], kdim, &mut split_rows);
                    }
                    let sa = BlockA {
                        a: &split_rows,
                        base: [0, if two { 2 * HALF * kdim } else { 0 }],
                        lda: 2 * kdim,
                        taps: &taps,
                        k: kdim,
                    };
                    for nb in 0..n_blocks {
                        run_block(&a, &sa, nb, &mut acc);
                        emit(pair, nb, &acc, rows, y0, bi);
                    }
                }
            } else {
                // Panel-major: each panel stays in cache over all blocks of the chunk.
                let base_of = |y: usize, x0: usize| bi * plane_in + (y * stride * wp_in + x0 * stride) * cs_in;
                for nb in 0..n_blocks {
                    for pair in halves.chunks(2) {
                        let b0 = base_of(pair[0].0, pair[0].1);
                        let b1 = pair.get(1).map_or(b0, |&(y, x0)| base_of(y, x0));
                        let a = BlockA { a: x.data(), base: [b0, b1], lda: stride * cs_in, taps: &taps, k: kdim };
                        let sa = BlockA {
                            a: split_data,
                            base: [2 * b0, 2 * b1],
                            lda: 2 * stride * cs_in,
                            taps: &split_taps,
                            k: kdim,
                        };
                        run_block(&a, &sa, nb, &mut acc);
                        emit(pair, nb, &acc, rows, y0, bi);
                    }
                }
            }
        });
        if let Some(SplitInput(buf)) = split_in.take() {
            SPLIT_INPUT.with(|c| *c.borrow_mut() = buf);
        }
        out
    }

    /// The Winograd form of [`Self::forward`] into `out` (zeroed, the output's shape). The output
    /// is cut into tiles of 2 × 2 pixels and the tiles into groups of 32 (the block GEMM's rows); a
    /// group's 4 × 4 input tiles are transformed once, then for each block of 32 output channels the
    /// 16 points' block GEMMs run and their products are transformed back into the output, with
    /// bias, residual and ReLU. Maps of many tiles run in parallel over chunks of output rows (each
    /// starting on an even row); maps too small to fill a group per core (the last stage of a LiDAR trunk,
    /// 8 × 8 pixels) run in parallel over the blocks of output channels instead, with groups that
    /// span the batch.
    fn forward_winograd(&self, isa: Isa, x: &Act<T>, residual: Option<&Act<T>>, relu: bool, out: &mut Act<T>) {
        let (Some(xd), Panels::Native(p)) = (T::as_f32(x.data()), &self.panels) else {
            panic!("the Winograd form runs on f32 with native panels")
        };
        let run = WinogradRun {
            xd,
            panels: T::as_f32(p.as_slice()).expect("f32 panels"),
            cs: self.cin_s,
            wp: x.wp(),
            plane: x.plane(),
            hp: x.h() + 2,
            zero: vec![0f32; 4 * self.cin_s],
        };
        let (ho, wo) = (out.h(), out.w());
        let (tiles_high, tiles_wide) = (ho.div_ceil(2), wo.div_ceil(2));
        let (n_blocks, wp_out, cout_s) = (self.cout_s / NB, wo + 2, self.cout_s);
        // Output pixels of tile (ty, tx), channel block nb, into the rows y0..y1 of image bi.
        let emit =
            |bi: usize, (y0, y1): (usize, usize), rows: &mut [T], (ty, tx): (usize, usize), nb, y: &[[f32; NB]; 4]| {
                for (pq, yv) in y.iter().enumerate() {
                    let (oy, ox) = (2 * ty + pq / 2, 2 * tx + pq % 2);
                    if oy < y0 || oy >= y1 || ox >= wo {
                        continue;
                    }
                    let o = ((oy - y0) * wp_out + ox + 1) * cout_s + nb * NB;
                    let res = residual.map(|r| {
                        let at = r.pixel(bi, oy, ox) + nb * NB;
                        &r.data()[at..at + NB]
                    });
                    T::epilogue(yv, &self.bias[nb * NB..], res, relu, &mut rows[o..o + NB]);
                }
            };
        let total = x.b() * tiles_high * tiles_wide;
        if n_blocks > 1 && (tiles_high * tiles_wide < MB || total < rayon::current_num_threads() * MB) {
            let tiles: Vec<(usize, usize, usize)> = (0..x.b())
                .flat_map(|bi| (0..tiles_high).flat_map(move |ty| (0..tiles_wide).map(move |tx| (bi, ty, tx))))
                .collect();
            let group_len = POINTS * MB * run.cs;
            let mut v = vec![0f32; tiles.len().div_ceil(MB) * group_len];
            v.par_chunks_mut(group_len).zip(tiles.par_chunks(MB)).for_each(|(vg, group)| {
                for (i, &(bi, ty, tx)) in group.iter().enumerate() {
                    run.transform(bi, (ty, tx), &mut vg[i * run.cs..]);
                }
            });
            // ys[nb][tile]: the tile's four output pixels in channel block nb.
            let ys: Vec<Vec<[[f32; NB]; 4]>> = (0..n_blocks)
                .into_par_iter()
                .map(|nb| {
                    let mut m = vec![[0f32; MB * NB]; POINTS];
                    let mut ys = Vec::with_capacity(tiles.len());
                    for (vg, group) in v.chunks(group_len).zip(tiles.chunks(MB)) {
                        run.products(isa, vg, nb, &mut m);
                        for i in 0..group.len() {
                            let mut y = [[0f32; NB]; 4];
                            winograd::output_tile(&m, i, &mut y);
                            ys.push(y);
                        }
                    }
                    ys
                })
                .collect();
            out.par_row_chunks_aligned(2, ho, |bi, y0, y1, rows| {
                for (t, &(tb, ty, tx)) in tiles.iter().enumerate() {
                    if tb == bi {
                        for (nb, y) in ys.iter().enumerate() {
                            emit(bi, (y0, y1), rows, (ty, tx), nb, &y[t]);
                        }
                    }
                }
            });
            return;
        }
        out.par_row_chunks_aligned(2, 2 * MB.div_ceil(tiles_wide), |bi, y0, y1, rows| {
            let tiles: Vec<(usize, usize)> =
                (y0 / 2..y1.div_ceil(2)).flat_map(|ty| (0..tiles_wide).map(move |tx| (ty, tx))).collect();
            WINOGRAD_SCRATCH.with(|scratch| {
                let (v, m) = &mut *scratch.borrow_mut();
                // Rows of a part-filled group keep an earlier group's values; the GEMM's rows are
                // independent and those rows' products are never read.
                v.resize(POINTS * MB * run.cs, 0.0);
                m.resize(POINTS, [0.0; MB * NB]);
                let mut y = [[0f32; NB]; 4];
                for group in tiles.chunks(MB) {
                    for (i, &tile) in group.iter().enumerate() {
                        run.transform(bi, tile, &mut v[i * run.cs..]);
                    }
                    for nb in 0..n_blocks {
                        run.products(isa, v, nb, m);
                        for (i, &tile) in group.iter().enumerate() {
                            winograd::output_tile(m, i, &mut y);
                            emit(bi, (y0, y1), rows, tile, nb, &y);
                        }
                    }
                }
            });
        });
    }

    /// Gathers the 16 rows of one half-block of the stem: for output pixel `(y, x)`, the
    /// `k × k × cin` input values under the kernel, kernel row by kernel row (each a contiguous
    /// run of `k·cin` values in NHWC), then zeros up to `kdim`.
    #[allow(clippy::too_many_arguments)]
    fn gather_half(&self, x: &Act<T>, bi: usize, y: usize, x0: usize, wo: usize, kdim: usize, dst: &mut [T]) {
        let run = self.k * self.cin;
        let data = x.data();
        for i in 0..HALF {
            let row = &mut dst[i * kdim..(i + 1) * kdim];
            if x0 + i >= wo {
                row.fill(T::default());
                continue;
            }
            for kh in 0..self.k {
                // Padded input pixel (y·s + kh, (x0 + i)·s): the border is `pad` wide.
                let src = bi * x.plane() + ((y * self.stride + kh) * x.wp() + (x0 + i) * self.stride) * self.cin;
                row[kh * run..(kh + 1) * run].copy_from_slice(&data[src..src + run]);
            }
            row[self.k * run..].fill(T::default());
        }
    }
}

/// The bf16-pair copy of a layer input, held for the layer's duration.
struct SplitInput(AlignedBuf<Bf16>);

/// Splits all of `x` (borders and slack included: zeros stay zeros) into the first `2·len`
/// elements of the thread's reused buffer (grown when too short), in parallel over chunks of
/// pixels.
fn split_input<T: Elem>(x: &Act<T>) -> SplitInput {
    let src = x.data();
    let need = 2 * src.len();
    let mut buf = SPLIT_INPUT.with(|c| c.take());
    if buf.as_slice().len() < need {
        buf = AlignedBuf::zeroed(need);
    }
    let cs = x.cs();
    buf.as_mut_slice()[..need]
        .par_chunks_mut(2 * cs * SPLIT_CHUNK_PIXELS)
        .zip(src.par_chunks(cs * SPLIT_CHUNK_PIXELS))
        .for_each(|(d, s)| T::split(s, cs, d));
    SplitInput(buf)
}

/// What the two schedules of the Winograd form share: the input, its layout and the panels.
struct WinogradRun<'a> {
    xd: &'a [f32],
    panels: &'a [f32],
    cs: usize,
    wp: usize,
    plane: usize,
    hp: usize,
    /// A tile row below the input's bottom border (an odd height) reads these zeros. A column past
    /// the right border (an odd width) is the next row's zero left border, or the plane's zero slack.
    zero: Vec<f32>,
}

impl WinogradRun<'_> {
    /// Transforms the 4 × 4 input tile under output tile `(ty, tx)` of image `bi` into row 0 of
    /// `dst`'s 16 points (`32·cs` apart: the group layout the block GEMMs read).
    fn transform(&self, bi: usize, (ty, tx): (usize, usize), dst: &mut [f32]) {
        let cs = self.cs;
        let rows: [&[f32]; 4] = std::array::from_fn(|r| {
            let row = 2 * ty + r;
            if row < self.hp {
                let at = bi * self.plane + (row * self.wp + 2 * tx) * cs;
                &self.xd[at..at + 4 * cs]
            } else {
                &self.zero[..]
            }
        });
        winograd::input_tile(rows, cs, dst, MB * cs);
    }

    /// The 16 points' block GEMMs of one transformed group `v` with output-channel block `nb`.
    fn products(&self, isa: Isa, v: &[f32], nb: usize, m: &mut [[f32; MB * NB]]) {
        let cs = self.cs;
        let plen = kernels::panel_len(POINTS, cs);
        let panel = &self.panels[nb * plen..(nb + 1) * plen];
        for (xi, mx) in m.iter_mut().enumerate() {
            let base = xi * MB * cs;
            let a = BlockA { a: v, base: [base, base + HALF * cs], lda: cs, taps: &[0], k: cs };
            let mx: &mut [f32; MB * NB] = mx;
            kernels::f32_block(isa, &a, &panel[xi * cs * NB..(xi + 1) * cs * NB], mx);
        }
    }
}
