//! The two ResNet trunks on the NHWC path, built from the candle trunks' (folded) weights.

use std::sync::Arc;

use candle_core::{Result, Tensor};

use super::{Act, ActPool, Elem, FastMsc, PackedConv, Precision, maxpool_3x3_s2};
use crate::kernels::{self, Bf16, Isa};
use crate::model::layers::ConvBn;
use crate::model::msc::Msc;
use crate::model::resnet::ResNet;

/// One `BasicBlock` with packed weights.
#[derive(Debug)]
struct FastBlock<T> {
    conv1: PackedConv<T>,
    conv2: PackedConv<T>,
    downsample: Option<PackedConv<T>>,
}

/// A ResNet trunk (stem, then four stages) on the NHWC path, with its buffer pool.
#[derive(Debug)]
pub struct FastResNet<T> {
    stem: PackedConv<T>,
    stem_pad: usize,
    layers: Vec<Vec<FastBlock<T>>>,
    isa: Isa,
    winograd: bool,
    pool: Arc<ActPool<T>>,
}

/// Packs one folded convolution: in the Winograd form when `winograd` and it is a 3×3, stride-1,
/// padding-1 convolution of an fp32 trunk.
fn pack<T: Elem>(c: &ConvBn, gather: bool, isa: Isa, winograd: bool) -> Result<PackedConv<T>> {
    let (w, b, stride, pad) = c.folded()?;
    let (cout, cin, k, _) = w.dims4()?;
    let w = w.flatten_all()?.to_vec1::<f32>()?;
    let b = b.to_vec1::<f32>()?;
    if winograd && T::PRECISION == Precision::Fp32 && !gather && (k, stride, pad) == (3, 1, 1) {
        return Ok(PackedConv::winograd(&w, &b, (cout, cin)));
    }
    Ok(PackedConv::new(&w, &b, (cout, cin, k), stride, pad, gather, isa))
}

impl<T: Elem> FastResNet<T> {
    /// Packs `trunk` (BatchNorm folded on the way if it is not already) for kernel `isa`, its 3×3
    /// stride-1 convolutions in the Winograd form when `winograd` (fp32 only).
    pub fn from_resnet(trunk: &ResNet, isa: Isa, winograd: bool) -> Result<Self> {
        let (_, _, _, stem_pad) = trunk.stem_conv().folded()?;
        let stem = pack(trunk.stem_conv(), true, isa, false)?;
        let layers = trunk
            .blocks()
            .iter()
            .map(|stage| {
                stage
                    .iter()
                    .map(|b| {
                        let (c1, c2, ds) = b.convs();
                        Ok(FastBlock {
                            conv1: pack(c1, false, isa, winograd)?,
                            conv2: pack(c2, false, isa, winograd)?,
                            downsample: ds.map(|d| pack(d, false, isa, false)).transpose()?,
                        })
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<Vec<_>>>()?;
        let winograd = layers.iter().flatten().any(|b| b.conv2.is_winograd());
        Ok(Self { stem, stem_pad, layers, isa, winograd, pool: Arc::new(ActPool::new()) })
    }

    /// Whether the 3×3 stride-1 convolutions run in the Winograd form.
    pub fn winograd(&self) -> bool {
        self.winograd
    }

    /// The kernel the trunk runs on.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Stem: NCHW f32 input `[B, C, H, W]` → conv 7×7/2 + BN + ReLU, NHWC.
    pub fn stem(&self, x: &Tensor) -> Result<Act<T>> {
        let dims = x.dims4()?;
        let v = x.flatten_all()?.to_vec1::<f32>()?;
        let input = Act::from_nchw(Some(&self.pool), &v, dims, dims.1, self.stem_pad);
        Ok(self.stem.forward(self.isa, &input, None, true, Some(&self.pool)))
    }

    /// Stage `i` (0-based): stage 0 is the max-pool then layer1; stages 1..3 are layer2..4.
    pub fn stage(&self, i: usize, x: Act<T>) -> Act<T> {
        let pool = Some(&self.pool);
        let mut x = if i == 0 { maxpool_3x3_s2(&x, pool) } else { x };
        for b in &self.layers[i] {
            let y = b.conv1.forward(self.isa, &x, None, true, pool);
            x = match &b.downsample {
                Some(d) => {
                    let sc = d.forward(self.isa, &x, None, false, pool);
                    b.conv2.forward(self.isa, &y, Some(&sc), true, pool)
                }
                None => b.conv2.forward(self.isa, &y, Some(&x), true, pool),
            };
        }
        x
    }

    /// The buffer pool (the fusion stages allocate from it too).
    pub fn pool(&self) -> &Arc<ActPool<T>> {
        &self.pool
    }
}

/// The image and LiDAR trunks of one model at one precision.
#[derive(Debug)]
pub struct TrunkPair<T> {
    /// Camera trunk.
    pub image: FastResNet<T>,
    /// LiDAR trunk.
    pub lidar: FastResNet<T>,
    /// The MSC blocks after layer1 (variants `*-msc`).
    pub msc: Option<(FastMsc<T>, FastMsc<T>)>,
}

impl<T: Elem> TrunkPair<T> {
    fn new(image: &ResNet, lidar: &ResNet, msc: Option<(&Msc, &Msc)>, isa: Isa, winograd: bool) -> Result<Self> {
        Ok(Self {
            image: FastResNet::from_resnet(image, isa, winograd)?,
            lidar: FastResNet::from_resnet(lidar, isa, winograd)?,
            msc: msc
                .map(|(i, l)| Ok::<_, candle_core::Error>((FastMsc::from_msc(i, isa)?, FastMsc::from_msc(l, isa)?)))
                .transpose()?,
        })
    }
}

/// Both trunks, at the precision that runs.
#[derive(Debug)]
pub enum FastTrunks {
    /// f32 (AVX-512 or portable kernels).
    F32(TrunkPair<f32>),
    /// bf16 on AMX tiles.
    Bf16(TrunkPair<Bf16>),
}

impl FastTrunks {
    /// Packs both trunks at `precision`. bf16 runs on AMX, else on AVX-512 BF16; without either the
    /// f32 path is built and a warning says so.
    pub fn build(image: &ResNet, lidar: &ResNet, msc: Option<(&Msc, &Msc)>, precision: Precision) -> Result<Self> {
        let isa = match precision {
            Precision::Fp32 => kernels::f32_isa(),
            Precision::Bf16 => kernels::bf16_isa().unwrap_or_else(|| {
                tracing::warn!(
                    "bf16 requested but this CPU or kernel offers neither AMX tiles nor AVX-512 BF16: the trunks \
                     run in fp32 ({})",
                    kernels::f32_isa().name()
                );
                kernels::f32_isa()
            }),
        };
        let precision = if matches!(isa, Isa::Amx | Isa::Avx512Bf16) { Precision::Bf16 } else { Precision::Fp32 };
        let winograd = precision == Precision::Fp32 && super::winograd_for(isa);
        Self::build_for(image, lidar, msc, precision, isa, winograd)
    }

    /// Packs both trunks at `precision` for kernel `isa` ([`Isa::Portable`] serves both; an ISA the
    /// CPU lacks runs the portable kernels), the fp32 trunks' 3×3 stride-1 convolutions in the
    /// Winograd form when `winograd`. A kernel of the other precision is an error.
    pub fn build_for(
        image: &ResNet,
        lidar: &ResNet,
        msc: Option<(&Msc, &Msc)>,
        precision: Precision,
        isa: Isa,
        winograd: bool,
    ) -> Result<Self> {
        match (precision, isa) {
            (Precision::Bf16, Isa::Amx | Isa::Avx512Bf16 | Isa::Portable) => {
                Ok(Self::Bf16(TrunkPair::new(image, lidar, msc, isa, false)?))
            }
            (Precision::Fp32, Isa::Avx512 | Isa::Avx2 | Isa::AmxBf16x3 | Isa::Portable) => {
                Ok(Self::F32(TrunkPair::new(image, lidar, msc, isa, winograd)?))
            }
            _ => candle_core::bail!("kernel {} does not run {precision}", isa.name()),
        }
    }

    /// The precision that runs.
    pub fn precision(&self) -> Precision {
        match self {
            Self::F32(_) => Precision::Fp32,
            Self::Bf16(_) => Precision::Bf16,
        }
    }

    /// The kernel that runs.
    pub fn isa(&self) -> Isa {
        match self {
            Self::F32(p) => p.image.isa(),
            Self::Bf16(p) => p.image.isa(),
        }
    }

    /// How the 3×3 stride-1 convolutions run.
    pub fn conv3x3(&self) -> super::Conv3x3 {
        match self {
            Self::F32(p) if p.image.winograd() => super::Conv3x3::Winograd,
            _ => super::Conv3x3::Direct,
        }
    }
}
