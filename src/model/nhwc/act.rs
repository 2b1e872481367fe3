//! Zero-bordered NHWC activation buffers and the pool that recycles them.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use rayon::prelude::*;

use super::Elem;

/// Zero pixels after each image plane: a block's last rows (up to 15 pixels past the row's
/// end) and its taps may read past the bottom-right border; they read zeros or other pixels,
/// never outside the buffer, and those rows are discarded.
pub const SLACK_PIXELS: usize = 64;

/// Alignment of every buffer's first element: tile rows (64 bytes) and vector loads then never
/// straddle two cache lines.
pub const ALIGN_BYTES: usize = 64;

/// A zeroed slice of `len` elements whose first element is [`ALIGN_BYTES`]-aligned, carved out
/// of a slightly longer `Vec` (no unsafe: the offset is computed from the address).
#[derive(Debug, Default)]
pub struct AlignedBuf<T> {
    vec: Vec<T>,
    off: usize,
    len: usize,
}

impl<T: Copy + Default> Clone for AlignedBuf<T> {
    /// A fresh allocation, aligned on its own (copying the `Vec` would keep a stale offset).
    fn clone(&self) -> Self {
        let mut c = Self::zeroed(self.len);
        c.as_mut_slice().copy_from_slice(self.as_slice());
        c
    }
}

impl<T: Copy + Default> AlignedBuf<T> {
    /// `len` default (zero) elements.
    pub fn zeroed(len: usize) -> Self {
        let size = std::mem::size_of::<T>().max(1);
        let vec = vec![T::default(); len + ALIGN_BYTES / size];
        let misalign = (vec.as_ptr() as usize) % ALIGN_BYTES;
        let off = if misalign == 0 { 0 } else { (ALIGN_BYTES - misalign) / size };
        Self { vec, off, len }
    }

    /// An aligned copy of `v`.
    pub fn from_slice(v: &[T]) -> Self {
        let mut b = Self::zeroed(v.len());
        b.as_mut_slice().copy_from_slice(v);
        b
    }

    /// The aligned elements.
    pub fn as_slice(&self) -> &[T] {
        &self.vec[self.off..self.off + self.len]
    }

    /// The aligned elements, mutably.
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        &mut self.vec[self.off..self.off + self.len]
    }
}

/// Free buffers kept per shape.
const POOL_DEPTH: usize = 8;

/// The shape of a buffer, which is also its pool key.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Shape {
    b: usize,
    h: usize,
    w: usize,
    cs: usize,
    pad: usize,
}

impl Shape {
    fn plane(&self) -> usize {
        ((self.h + 2 * self.pad) * (self.w + 2 * self.pad) + SLACK_PIXELS) * self.cs
    }
}

/// Recycles activation buffers across layers and requests, so that the forward pass neither
/// allocates nor page-faults in the steady state. Buffers go back when their [`Act`] drops.
///
/// Recycling keeps the zero border without re-zeroing, because every writer of an [`Act`]
/// writes interior pixels only, and all `cs` channels of each (padded channels as zeros).
#[derive(Debug, Default)]
pub struct ActPool<T> {
    free: Mutex<HashMap<Shape, Vec<AlignedBuf<T>>>>,
}

impl<T> ActPool<T> {
    /// An empty pool.
    pub fn new() -> Self {
        Self { free: Mutex::new(HashMap::new()) }
    }

    fn take(&self, shape: Shape) -> Option<AlignedBuf<T>> {
        self.free.lock().ok()?.get_mut(&shape)?.pop()
    }

    fn give(&self, shape: Shape, data: AlignedBuf<T>) {
        if let Ok(mut free) = self.free.lock() {
            let list = free.entry(shape).or_default();
            if list.len() < POOL_DEPTH {
                list.push(data);
            }
        }
    }
}

/// A batch of NHWC feature maps: for each image, `(h + 2·pad) × (w + 2·pad)` pixels of `cs`
/// channels (the logical `c` rounded up; the rest are zeros), a zero border of `pad` pixels, and
/// [`SLACK_PIXELS`] zero pixels after the plane.
#[derive(Debug)]
pub struct Act<T: Elem> {
    shape: Shape,
    c: usize,
    data: AlignedBuf<T>,
    pool: Option<Arc<ActPool<T>>>,
}

impl<T: Elem> Drop for Act<T> {
    fn drop(&mut self) {
        if let Some(pool) = self.pool.take() {
            pool.give(self.shape, std::mem::take(&mut self.data));
        }
    }
}

impl<T: Elem> Act<T> {
    /// A zeroed buffer (from `pool` when it has one of this shape).
    pub fn zeros(
        pool: Option<&Arc<ActPool<T>>>,
        b: usize,
        h: usize,
        w: usize,
        c: usize,
        cs: usize,
        pad: usize,
    ) -> Self {
        assert!(cs >= c, "stored channels {cs} < logical channels {c}");
        let shape = Shape { b, h, w, cs, pad };
        let data = pool.and_then(|p| p.take(shape)).unwrap_or_else(|| AlignedBuf::zeroed(b * shape.plane()));
        Self { shape, c, data, pool: pool.cloned() }
    }

    /// Batch size.
    pub fn b(&self) -> usize {
        self.shape.b
    }
    /// Height (without border).
    pub fn h(&self) -> usize {
        self.shape.h
    }
    /// Width (without border).
    pub fn w(&self) -> usize {
        self.shape.w
    }
    /// Logical channels.
    pub fn c(&self) -> usize {
        self.c
    }
    /// Stored channels per pixel.
    pub fn cs(&self) -> usize {
        self.shape.cs
    }
    /// Border width.
    pub fn pad(&self) -> usize {
        self.shape.pad
    }
    /// Padded width `w + 2·pad`.
    pub fn wp(&self) -> usize {
        self.shape.w + 2 * self.shape.pad
    }
    /// Elements per image.
    pub fn plane(&self) -> usize {
        self.shape.plane()
    }
    /// All elements.
    pub fn data(&self) -> &[T] {
        self.data.as_slice()
    }
    /// Element offset of interior pixel `(y, x)` of image `bi`.
    pub fn pixel(&self, bi: usize, y: usize, x: usize) -> usize {
        bi * self.plane() + ((y + self.pad()) * self.wp() + x + self.pad()) * self.cs()
    }

    /// Runs `f(bi, y0, y1, rows)` over chunks of interior rows in parallel on the current
    /// rayon pool. `rows` spans the padded rows of interior rows `y0..y1` of image `bi`; pixel
    /// `(y, x)` starts at `((y − y0)·wp + x + pad)·cs` in it.
    pub fn par_row_chunks(&mut self, f: impl Fn(usize, usize, usize, &mut [T]) + Sync + Send) {
        self.par_row_chunks_aligned(1, 1, f)
    }

    /// [`Self::par_row_chunks`] with every chunk starting at a multiple of `align` rows and, but for
    /// the last of each image, a multiple of `align` and at least `min_rows` rows long (the Winograd
    /// tiles cover two rows, and a chunk should fill the block GEMM's 32 rows).
    pub fn par_row_chunks_aligned(
        &mut self,
        align: usize,
        min_rows: usize,
        f: impl Fn(usize, usize, usize, &mut [T]) + Sync + Send,
    ) {
        let (b, h, wp, cs, pad) = (self.b(), self.h(), self.wp(), self.cs(), self.pad());
        let plane = self.plane();
        let target = (4 * rayon::current_num_threads()).min(b * h).max(1);
        let per_image = target.div_ceil(b).max(1);
        let rows = h.div_ceil(per_image).max(min_rows).max(1).next_multiple_of(align.max(1));
        let mut chunks: Vec<(usize, usize, usize, &mut [T])> = Vec::new();
        let mut rest: &mut [T] = self.data.as_mut_slice();
        let mut at = 0;
        for bi in 0..b {
            let mut y0 = 0;
            while y0 < h {
                let y1 = (y0 + rows).min(h);
                let start = bi * plane + (y0 + pad) * wp * cs;
                let len = (y1 - y0) * wp * cs;
                let (_, tail) = std::mem::take(&mut rest).split_at_mut(start - at);
                let (mine, tail) = tail.split_at_mut(len);
                rest = tail;
                at = start + len;
                chunks.push((bi, y0, y1, mine));
                y0 = y1;
            }
        }
        chunks.into_par_iter().for_each(|(bi, y0, y1, s)| f(bi, y0, y1, s));
    }

    /// Copies an NCHW f32 batch `[b, c, h, w]` in (rounded to `T`).
    pub fn from_nchw(
        pool: Option<&Arc<ActPool<T>>>,
        src: &[f32],
        dims: (usize, usize, usize, usize),
        cs: usize,
        pad: usize,
    ) -> Self {
        let (b, c, h, w) = dims;
        assert_eq!(src.len(), b * c * h * w, "from_nchw: {} values for {dims:?}", src.len());
        let mut act = Self::zeros(pool, b, h, w, c, cs, pad);
        let wp = act.wp();
        act.par_row_chunks(|bi, y0, y1, rows| {
            for y in y0..y1 {
                // One contiguous source row per channel, scattered `cs` apart into the padded row.
                let dst = &mut rows[((y - y0) * wp + pad) * cs..((y - y0) * wp + pad + w) * cs];
                for ch in 0..c {
                    let srow = &src[((bi * c + ch) * h + y) * w..][..w];
                    for (d, v) in dst.chunks_exact_mut(cs).zip(srow) {
                        d[ch] = T::from_f32(*v);
                    }
                }
            }
        });
        act
    }

    /// The logical channels as an NCHW f32 batch `[b, c, h, w]`.
    pub fn to_nchw(&self) -> Vec<f32> {
        let (b, c, h, w) = (self.b(), self.c(), self.h(), self.w());
        let mut out = vec![0f32; b * c * h * w];
        out.par_chunks_mut(h * w).enumerate().for_each(|(bc, plane)| {
            let (bi, ch) = (bc / c, bc % c);
            for y in 0..h {
                for x in 0..w {
                    plane[y * w + x] = self.data.as_slice()[self.pixel(bi, y, x) + ch].to_f32();
                }
            }
        });
        out
    }
}
