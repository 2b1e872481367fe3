//! Weights: the parameter inventory of a configuration (names and shapes, read from the model
//! constructor itself so it cannot drift), exact parameter counts, the seeded deterministic
//! initialisation matching the official initialisers, safetensors save, and loading of
//! safetensors and PyTorch / Lightning checkpoints (`.ckpt` / `.pth`, read with candle's
//! pickle reader) with the official key names, the `agent._transfuser_model.` prefix stripped,
//! and clear errors for missing, mis-shaped and unexpected tensors.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Mutex;

use anyhow::{Context, Result, anyhow};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::VarBuilder;
use candle_nn::var_builder::SimpleBackend;
use sha2::{Digest, Sha256};

use crate::model::config::ModelConfig;
use crate::model::{BatchNormMode, DramaModel};

/// Prefixes stripped from checkpoint keys: the Lightning module's `agent._transfuser_model.`
/// (and `_transfuser_model.` for a checkpoint saved from the agent).
pub const CHECKPOINT_PREFIXES: &[&str] = &["agent._transfuser_model.", "_transfuser_model."];

pub use crate::prng::Prng;

fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

// ---------------------------------------------------------------------------------------------
// Parameter inventory.

/// A `SimpleBackend` that records every tensor the constructor asks for and hands back a
/// zero-strided zero tensor (no allocation), so building the inventory of the full model is
/// free.
struct Recorder {
    seen: Mutex<Vec<(String, Vec<usize>)>>,
}

impl SimpleBackend for Recorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.seen.lock().unwrap().push((name.to_string(), s.dims().to_vec()));
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("recorder: unchecked get of {name}")
    }
    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// One entry of the inventory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// Official state_dict key (without the checkpoint prefix).
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// `true` for learnable parameters, `false` for buffers (BN running statistics).
    pub is_parameter: bool,
}

/// BatchNorm buffers are state but not parameters; `num_batches_tracked` is not even read.
fn is_buffer(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var") || name.ends_with(".num_batches_tracked")
}

/// Every tensor the model reads, in construction order, with shapes.
pub fn tensor_specs(cfg: &ModelConfig) -> Result<Vec<TensorSpec>> {
    let rec = std::sync::Arc::new(Recorder { seen: Mutex::new(Vec::new()) });
    struct Shared(std::sync::Arc<Recorder>);
    impl SimpleBackend for Shared {
        fn get(&self, s: Shape, n: &str, h: candle_nn::Init, d: DType, dev: &Device) -> candle_core::Result<Tensor> {
            self.0.get(s, n, h, d, dev)
        }
        fn get_unchecked(&self, n: &str, d: DType, dev: &Device) -> candle_core::Result<Tensor> {
            self.0.get_unchecked(n, d, dev)
        }
        fn contains_tensor(&self, n: &str) -> bool {
            self.0.contains_tensor(n)
        }
    }
    let vb = VarBuilder::from_backend(Box::new(Shared(rec.clone())), DType::F32, Device::Cpu);
    DramaModel::new_with_bn(cfg, vb, BatchNormMode::Unfolded)?;
    let seen = rec.seen.lock().unwrap().clone();
    let mut out: Vec<TensorSpec> = Vec::with_capacity(seen.len());
    let mut idx = HashMap::new();
    for (name, shape) in seen {
        if idx.contains_key(&name) {
            continue;
        }
        idx.insert(name.clone(), out.len());
        out.push(TensorSpec { is_parameter: !is_buffer(&name), name, shape });
    }
    Ok(out)
}

/// Exact number of learnable parameters of `cfg` (BatchNorm running statistics excluded, as
/// in PyTorch's `sum(p.numel() for p in model.parameters())`).
pub fn parameter_count(cfg: &ModelConfig) -> Result<u64> {
    Ok(tensor_specs(cfg)?.iter().filter(|s| s.is_parameter).map(|s| s.shape.iter().product::<usize>() as u64).sum())
}

// ---------------------------------------------------------------------------------------------
// Seeded initialisation.

#[derive(Clone, Copy, Debug)]
enum InitRule {
    Const(f64),
    Normal(f64),
    Uniform(f64),
    /// mamba_ssm dt_bias: inverse softplus of dt ~ logU[1e-3, 1e-1], floored at 1e-4.
    DtBias,
    /// mamba_ssm A_log = log U[1, 16].
    ALog,
}

fn fan_in(shape: &[usize]) -> usize {
    shape.iter().skip(1).product::<usize>().max(1)
}

/// The official initialiser for a tensor, by its name (see the module docs of each part).
fn rule_for(name: &str, shape: &[usize], specs: &HashMap<&str, &[usize]>) -> InitRule {
    let default_bound = |weight_shape: &[usize]| 1.0 / (fan_in(weight_shape) as f64).sqrt();
    let bias_of = |n: &str| -> InitRule {
        // PyTorch default bias: U(±1/√fan_in of the matching weight).
        let w = n.strip_suffix("bias").map(|p| format!("{p}weight")).unwrap_or_default();
        match specs.get(w.as_str()) {
            Some(ws) => InitRule::Uniform(default_bound(ws)),
            None => InitRule::Const(0.0),
        }
    };
    if name.ends_with(".running_mean") {
        return InitRule::Const(0.0);
    }
    if name.ends_with(".running_var") {
        return InitRule::Const(1.0);
    }
    let leaf = name.rsplit('.').next().unwrap_or(name);
    // Mamba2's own parameters (fusion and decoder).
    match leaf {
        "dt_bias" => return InitRule::DtBias,
        "A_log" => return InitRule::ALog,
        "D" => return InitRule::Const(1.0),
        _ => {}
    }
    if name.ends_with("norm.weight") && (name.contains(".blocks.norm") || name.contains("._mamba2.norm")) {
        return InitRule::Const(1.0);
    }
    if name.contains(".conv1d.") {
        // Default Conv1d init, fan_in = 1·d_conv (depthwise).
        let k = specs.get(name.replace(".bias", ".weight").as_str()).map(|s| s[2]).unwrap_or(4);
        return InitRule::Uniform(1.0 / (k as f64).sqrt());
    }
    if name.starts_with("_backbone.image_encoder.") || name.starts_with("_backbone.lidar_encoder.") {
        // timm ResNet: kaiming-normal(fan_out, relu) convs, BN weight 1 / bias 0, and
        // zero_init_last: every BasicBlock's bn2.weight = 0.
        if shape.len() == 4 {
            let fan_out = shape[0] * shape[2] * shape[3];
            return InitRule::Normal((2.0 / fan_out as f64).sqrt());
        }
        if name.ends_with(".bn2.weight") && name.contains(".layer") {
            return InitRule::Const(0.0);
        }
        return InitRule::Const(if leaf == "weight" { 1.0 } else { 0.0 });
    }
    if name.starts_with("_backbone.transformers.") {
        // GPT._init_weights: every nn.Linear (incl. Mamba2's in/out_proj) N(0, 0.02) with
        // zero bias, LayerNorm 1/0; pos_emb zeros.
        if leaf == "pos_emb" {
            return InitRule::Const(0.0);
        }
        if shape.len() == 2 {
            return InitRule::Normal(0.02);
        }
        return InitRule::Const(if leaf == "weight" { 1.0 } else { 0.0 });
    }
    if name == "_keyval_embedding.weight" || name == "_query_embedding.weight" {
        return InitRule::Normal(1.0); // nn.Embedding
    }
    if name.contains("_attn.") || name.contains(".multihead_attn.") {
        // torch MultiheadAttention._reset_parameters: xavier_uniform in_proj, zero biases,
        // out_proj weight keeps the Linear default.
        return match leaf {
            "in_proj_weight" => InitRule::Uniform((6.0 / (shape[0] + shape[1]) as f64).sqrt()),
            "in_proj_bias" => InitRule::Const(0.0),
            "bias" => InitRule::Const(0.0),
            _ => InitRule::Uniform(default_bound(shape)),
        };
    }
    if name.contains(".norm1.") || name.contains(".norm2.") || name.contains(".norm3.") {
        return InitRule::Const(if leaf == "weight" { 1.0 } else { 0.0 });
    }
    // Everything else is a PyTorch default nn.Linear / nn.Conv2d.
    if leaf == "bias" { bias_of(name) } else { InitRule::Uniform(default_bound(shape)) }
}

/// The name whose random stream a tensor uses. `nn.TransformerDecoder` deep-copies its layer,
/// so all decoder layers start identical: they share layer 0's stream.
fn stream_name(name: &str) -> String {
    if let Some(rest) = name.strip_prefix("_tf_decoder.layers.")
        && let Some((_, tail)) = rest.split_once('.')
    {
        return format!("_tf_decoder.layers.0.{tail}");
    }
    name.to_string()
}

fn gen_values(rule: InitRule, n: usize, rng: &mut Prng) -> Vec<f32> {
    match rule {
        InitRule::Const(c) => vec![c as f32; n],
        InitRule::Normal(s) => (0..n).map(|_| (s * rng.normal()) as f32).collect(),
        InitRule::Uniform(b) => (0..n).map(|_| (b * (2.0 * rng.uniform() - 1.0)) as f32).collect(),
        InitRule::DtBias => (0..n)
            .map(|_| {
                let (lo, hi) = (1e-3f64.ln(), 1e-1f64.ln());
                let dt = (lo + rng.uniform() * (hi - lo)).exp().max(1e-4);
                (dt + (-(-dt).exp_m1()).ln()) as f32
            })
            .collect(),
        InitRule::ALog => (0..n).map(|_| (1.0 + 15.0 * rng.uniform()).ln() as f32).collect(),
    }
}

/// The seeded deterministic initialisation of `cfg` with the official initialisers: every
/// tensor the model reads, plus an int64 `num_batches_tracked` (= 0) per BatchNorm so the file
/// is a complete PyTorch state_dict. Each tensor draws from its own stream (seed, name), so the
/// values do not depend on construction order.
///
/// The image ResNet is initialised like the LiDAR one (timm from scratch): the official
/// TransFuser starts it from ImageNet weights, which are not available here.
pub fn init(cfg: &ModelConfig, seed: u64) -> Result<HashMap<String, Tensor>> {
    let specs = tensor_specs(cfg)?;
    let shapes: HashMap<&str, &[usize]> = specs.iter().map(|s| (s.name.as_str(), s.shape.as_slice())).collect();
    let mut out = HashMap::with_capacity(specs.len() * 5 / 4);
    for s in &specs {
        let rule = rule_for(&s.name, &s.shape, &shapes);
        let n: usize = s.shape.iter().product();
        let mut rng = Prng::new(seed ^ fnv1a(&stream_name(&s.name)).rotate_left(17));
        let v = gen_values(rule, n, &mut rng);
        out.insert(s.name.clone(), Tensor::from_vec(v, s.shape.as_slice(), &Device::Cpu)?);
        if let Some(p) = s.name.strip_suffix(".running_mean") {
            out.insert(format!("{p}.num_batches_tracked"), Tensor::new(0i64, &Device::Cpu)?);
        }
    }
    Ok(out)
}

/// Initialisation of a lone Mamba2 module (mamba_ssm defaults: default Linear init), for tests.
pub fn init_mamba_for_test(
    d_model: usize,
    cfg: &crate::model::MambaConfig,
    seed: u64,
) -> Result<HashMap<String, Tensor>> {
    let dims = crate::model::mamba2::Mamba2Dims::new(d_model, cfg);
    let mut specs: Vec<(String, Vec<usize>)> = vec![
        ("in_proj.weight".into(), vec![dims.in_proj_dim(), d_model]),
        ("conv1d.weight".into(), vec![dims.conv_dim, 1, dims.d_conv]),
        ("conv1d.bias".into(), vec![dims.conv_dim]),
        ("dt_bias".into(), vec![dims.nheads]),
        ("A_log".into(), vec![dims.nheads]),
        ("D".into(), vec![dims.nheads]),
        ("norm.weight".into(), vec![dims.d_inner]),
        ("out_proj.weight".into(), vec![d_model, dims.d_inner]),
    ];
    let mut out = HashMap::new();
    for (i, (name, shape)) in specs.drain(..).enumerate() {
        let full = format!("_tf_decoder.layers.0._mamba2.{name}");
        let empty = HashMap::new();
        let rule = rule_for(&full, &shape, &empty);
        let mut rng = Prng::new(seed.wrapping_add(i as u64 * 7919));
        let v = gen_values(rule, shape.iter().product(), &mut rng);
        out.insert(name, Tensor::from_vec(v, shape.as_slice(), &Device::Cpu)?);
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Save / read / check / load.

/// Writes `tensors` to a safetensors file (exact: values, dtypes and shapes round-trip).
pub fn save(tensors: &HashMap<String, Tensor>, path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    candle_core::safetensors::save(tensors, path).with_context(|| format!("writing weights to {}", path.display()))
}

/// Reads every tensor of a safetensors file or a PyTorch / Lightning checkpoint (zip pickle;
/// for a Lightning `.ckpt` the `state_dict` entry is used), and strips the checkpoint prefix
/// from the keys. No conversion or checking is done here.
pub fn read_tensors(path: impl AsRef<Path>) -> Result<HashMap<String, Tensor>> {
    let path = path.as_ref();
    let mut magic = [0u8; 4];
    {
        use std::io::Read;
        let mut f = std::fs::File::open(path).with_context(|| format!("opening weights file {}", path.display()))?;
        let _ = f.read(&mut magic)?;
    }
    let raw: Vec<(String, Tensor)> = if &magic == b"PK\x03\x04" {
        // torch.save zip archive (.pth / .ckpt). Lightning nests the weights under "state_dict".
        let nested = candle_core::pickle::read_all_with_key(path, Some("state_dict"));
        match nested {
            Ok(v) if !v.is_empty() => v,
            _ => candle_core::pickle::read_all(path)
                .with_context(|| format!("reading PyTorch checkpoint {}", path.display()))?,
        }
    } else {
        candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("reading safetensors file {}", path.display()))?
            .into_iter()
            .collect()
    };
    let mut out = HashMap::with_capacity(raw.len());
    for (k, t) in raw {
        let k = CHECKPOINT_PREFIXES.iter().find_map(|p| k.strip_prefix(p)).map(str::to_string).unwrap_or(k);
        out.insert(k, t);
    }
    Ok(out)
}

/// A checkpoint that does not fit the configuration: every offending name is listed.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct WeightsMismatch {
    /// Variant the checkpoint was checked against.
    pub variant: String,
    /// Tensors the model needs that the file lacks.
    pub missing: Vec<String>,
    /// (name, expected shape, shape in the file).
    pub mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// Tensors in the file that the model does not use (unused buffers such as
    /// `num_batches_tracked` are not reported).
    pub unexpected: Vec<String>,
}

impl std::fmt::Display for WeightsMismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        const SHOW: usize = 12;
        write!(f, "weights do not match model variant {:?}", self.variant)?;
        let list = |v: &[String]| {
            let mut s = v.iter().take(SHOW).cloned().collect::<Vec<_>>().join(", ");
            if v.len() > SHOW {
                s.push_str(&format!(", … ({} more)", v.len() - SHOW));
            }
            s
        };
        if !self.missing.is_empty() {
            write!(f, "; {} missing tensor(s): {}", self.missing.len(), list(&self.missing))?;
        }
        if !self.mis_shaped.is_empty() {
            let v: Vec<String> =
                self.mis_shaped.iter().map(|(n, e, g)| format!("{n} (expected {e:?}, found {g:?})")).collect();
            write!(f, "; {} mis-shaped tensor(s): {}", v.len(), list(&v))?;
        }
        if !self.unexpected.is_empty() {
            write!(f, "; {} unexpected tensor(s): {}", self.unexpected.len(), list(&self.unexpected))?;
        }
        Ok(())
    }
}

impl std::error::Error for WeightsMismatch {}

/// Checks `tensors` against the inventory of `cfg`; `Err(WeightsMismatch)` lists every problem.
pub fn check_tensors(cfg: &ModelConfig, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let specs = tensor_specs(cfg)?;
    let mut m = WeightsMismatch { variant: cfg.variant.clone(), ..Default::default() };
    let known: BTreeMap<&str, &TensorSpec> = specs.iter().map(|s| (s.name.as_str(), s)).collect();
    for s in &specs {
        match tensors.get(&s.name) {
            None => m.missing.push(s.name.clone()),
            Some(t) if t.dims() != s.shape.as_slice() => {
                m.mis_shaped.push((s.name.clone(), s.shape.clone(), t.dims().to_vec()))
            }
            _ => {}
        }
    }
    let mut unexpected: Vec<String> = tensors
        .keys()
        .filter(|k| !known.contains_key(k.as_str()) && !k.ends_with(".num_batches_tracked"))
        .cloned()
        .collect();
    unexpected.sort();
    m.unexpected = unexpected;
    if m.missing.is_empty() && m.mis_shaped.is_empty() && m.unexpected.is_empty() { Ok(()) } else { Err(anyhow!(m)) }
}

/// Builds a model from a name → tensor map (checked first), converting to f32 on `device`.
pub fn model_from_tensors(
    cfg: &ModelConfig,
    tensors: &HashMap<String, Tensor>,
    bn_mode: BatchNormMode,
    device: &Device,
) -> Result<DramaModel> {
    check_tensors(cfg, tensors)?;
    let mut ts = HashMap::with_capacity(tensors.len());
    for (k, t) in tensors {
        if k.ends_with(".num_batches_tracked") {
            continue;
        }
        ts.insert(k.clone(), t.to_dtype(DType::F32)?.to_device(device)?);
    }
    let vb = VarBuilder::from_tensors(ts, DType::F32, device);
    Ok(DramaModel::new_with_bn(cfg, vb, bn_mode)?)
}

/// Wraps the f32 tensors of `tensors` (parameters and BN running statistics; `num_batches_tracked`
/// is skipped) as trainable `Var`s in a `VarMap`, e.g. to train from [`init`] or a checkpoint:
/// `DramaModel::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))`.
pub fn to_varmap(tensors: &HashMap<String, Tensor>, device: &Device) -> Result<candle_nn::VarMap> {
    let vm = candle_nn::VarMap::new();
    {
        let mut data = vm.data().lock().unwrap();
        for (k, t) in tensors {
            if k.ends_with(".num_batches_tracked") {
                continue;
            }
            let t = t.to_dtype(DType::F32)?.to_device(device)?;
            data.insert(k.clone(), candle_core::Var::from_tensor(&t)?);
        }
    }
    Ok(vm)
}

/// A model loaded from a file, with provenance.
#[derive(Clone, Debug)]
pub struct LoadedModel {
    /// The network (BatchNorm folded, for inference).
    pub model: DramaModel,
    /// Path it was read from.
    pub source: String,
    /// Hex SHA-256 of the file.
    pub sha256: String,
    /// Exact parameter count.
    pub parameters: u64,
}

/// Hex SHA-256 of a file, streamed.
pub fn file_sha256(path: impl AsRef<Path>) -> Result<String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path.as_ref())?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// Loads a safetensors file or an official PyTorch / Lightning checkpoint for `cfg`, checks it
/// (missing / mis-shaped / unexpected tensors are one clear error listing the names) and builds
/// the inference model with BatchNorm folded into the convolutions.
pub fn load(cfg: &ModelConfig, path: impl AsRef<Path>, device: &Device) -> Result<LoadedModel> {
    let path = path.as_ref();
    let tensors = read_tensors(path)?;
    let model = model_from_tensors(cfg, &tensors, BatchNormMode::Folded, device)
        .with_context(|| format!("loading weights from {}", path.display()))?;
    Ok(LoadedModel {
        model,
        source: path.display().to_string(),
        sha256: file_sha256(path)?,
        parameters: parameter_count(cfg)?,
    })
}
