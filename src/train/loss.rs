//! TransFuser's training loss (NAVSIM's `transfuser_loss.py`, which DRAMA keeps unchanged): L1 on the
//! trajectory, the agent loss after Hungarian matching (BCE on the box logits, L1 on the matched boxes)
//! and cross-entropy on the BEV semantic map, weighted 10 / 10 / 1 / 10.
//!
//! Every term is a differentiable candle tensor; the matching itself is computed on detached values,
//! as the official code does under `torch.no_grad()`. Because the loss keeps the predictions in slot
//! order and gathers the ground truth into it, no gradient flows through an index.

use candle_core::{D, DType, Result, Tensor, bail};

use crate::model::ModelOutput;
use crate::train::assignment::linear_sum_assignment;
use crate::train::targets::Targets;

/// Loss weights (TransfuserConfig's defaults in [`Default`]).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    /// `trajectory_weight` (10).
    pub trajectory: f64,
    /// `agent_class_weight` (10); also the weight of the classification cost in the matching.
    pub agent_class: f64,
    /// `agent_box_weight` (1); also the weight of the L1 cost in the matching.
    pub agent_box: f64,
    /// `bev_semantic_weight` (10).
    pub bev_semantic: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { trajectory: 10.0, agent_class: 10.0, agent_box: 1.0, bev_semantic: 10.0 }
    }
}

impl std::str::FromStr for LossWeights {
    type Err = String;

    /// Four comma-separated weights in the order trajectory, agent_class, agent_box, bev_semantic
    /// (`10,10,1,10` is the official recipe). Each is finite and non-negative, and the trajectory's is
    /// positive: a run that does not learn to plan is no run of this planner.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        if parts.len() != 4 {
            return Err(format!(
                "expected 4 comma-separated weights (trajectory,agent_class,agent_box,bev_semantic), got {s:?}"
            ));
        }
        let names = ["trajectory", "agent_class", "agent_box", "bev_semantic"];
        let mut w = [0.0; 4];
        for ((v, part), name) in w.iter_mut().zip(&parts).zip(names) {
            *v = part.parse::<f64>().map_err(|e| format!("{name} weight {part:?}: {e}"))?;
            if !v.is_finite() || *v < 0.0 {
                return Err(format!("{name} weight must be finite and non-negative, got {part}"));
            }
        }
        if w[0] == 0.0 {
            return Err("the trajectory weight must be positive".into());
        }
        Ok(Self { trajectory: w[0], agent_class: w[1], agent_box: w[2], bev_semantic: w[3] })
    }
}

/// What the trajectory term of a training objective measures. NAVSIM's loss, and so `drama model loss`
/// and every reported term, is L1; a run may differentiate the squared error instead.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TrajectoryLoss {
    /// Mean absolute error (official): its minimiser is the conditional median.
    #[default]
    L1,
    /// Mean squared error (`F.mse_loss`): its minimiser is the conditional mean, and each sample's pull
    /// grows with its error.
    L2,
}

/// The objective a training step differentiates: `terms.total` with its L1 trajectory term replaced by
/// `kind`'s at the same weight (`L1` returns the total as it is).
///
/// `x_quantile` (τ in (0, 1)) makes the longitudinal values risk-averse: with L1, each `x` error `e` (target
/// minus prediction) costs the pinball loss `2·max(τ·e, (τ − 1)·e)` instead of `|e|`, whose minimiser is
/// the τ-quantile of the expert's `x` rather than its median. At τ < 0.5 a plan ahead of the expert costs
/// more than one behind it, as it does in the PDM Score, where a plan 10 % too fast loses more
/// (time-to-collision, collisions) than one 10 % too slow (progress). τ = 0.5 is L1 exactly.
pub fn objective(
    terms: &LossTerms,
    trajectory: &Tensor,
    target: &Tensor,
    w: &LossWeights,
    kind: TrajectoryLoss,
    x_quantile: f64,
) -> Result<Tensor> {
    check_objective(kind, x_quantile)?;
    let median = x_quantile == 0.5;
    match kind {
        TrajectoryLoss::L1 if median => Ok(terms.total.clone()),
        TrajectoryLoss::L1 => {
            let err = target.to_dtype(DType::F32)?.sub(trajectory)?;
            let n = err.elem_count() as f64;
            let x = err.narrow(D::Minus1, 0, 1)?;
            // 2·max(τe, (τ−1)e) = 2τe + 2·relu(−e).
            let pinball = (x.affine(2.0 * x_quantile, 0.0)? + x.neg()?.relu()?.affine(2.0, 0.0)?)?.sum_all()?;
            let rest = err.narrow(D::Minus1, 1, err.dim(D::Minus1)? - 1)?.abs()?.sum_all()?;
            let term = (pinball + rest)?.affine(1.0 / n, 0.0)?;
            terms.total.sub(&terms.trajectory.affine(w.trajectory, 0.0)?)? + term.affine(w.trajectory, 0.0)?
        }
        TrajectoryLoss::L2 if median => {
            let mse = trajectory.sub(&target.to_dtype(DType::F32)?)?.sqr()?.mean_all()?;
            terms.total.sub(&terms.trajectory.affine(w.trajectory, 0.0)?)? + mse.affine(w.trajectory, 0.0)?
        }
        TrajectoryLoss::L2 => unreachable!("check_objective refuses a quantile with L2"),
    }
}

/// Refuses an objective [`objective`] cannot build: an x quantile outside (0, 1), or one other than 0.5
/// with L2. A run checks this when it is created, before any step.
pub fn check_objective(kind: TrajectoryLoss, x_quantile: f64) -> Result<()> {
    if !(x_quantile > 0.0 && x_quantile < 1.0) {
        bail!("the x quantile must lie in (0, 1), got {x_quantile}")
    }
    if x_quantile != 0.5 && kind != TrajectoryLoss::L1 {
        bail!("an x quantile other than 0.5 needs the L1 trajectory loss")
    }
    Ok(())
}

/// The loss terms (scalar tensors): each unweighted, as the official code computes it, and the
/// weighted total that training differentiates (unless [`objective`] swaps its trajectory term).
#[derive(Clone, Debug)]
pub struct LossTerms {
    /// Mean L1 over every trajectory element.
    pub trajectory: Tensor,
    /// Mean BCE-with-logits over every box slot, against the matched labels.
    pub agent_class: Tensor,
    /// L1 summed over the 5 box values of matched valid slots, divided by the number of valid boxes
    /// in the batch (at least 1).
    pub agent_box: Tensor,
    /// Mean cross-entropy over every BEV pixel.
    pub bev_semantic: Tensor,
    /// The weighted sum.
    pub total: Tensor,
}

impl LossTerms {
    /// The five values as f64, in the order trajectory, agent_class, agent_box, bev_semantic, total.
    pub fn values(&self) -> Result<[f64; 5]> {
        let f = |t: &Tensor| -> Result<f64> { t.to_dtype(DType::F64)?.to_scalar::<f64>() };
        Ok([f(&self.trajectory)?, f(&self.agent_class)?, f(&self.agent_box)?, f(&self.bev_semantic)?, f(&self.total)?])
    }
}

/// Checks that the targets fit the predictions, naming the first tensor that does not.
fn check_shapes(pred: &ModelOutput, t: &Targets) -> Result<()> {
    check_decoder_shapes(&pred.trajectory, &pred.agent_states, &pred.agent_labels, t)?;
    let (b, _, h, w) = pred.bev_semantic_map.dims4()?;
    if t.bev_semantic_map.dims() != [b, h, w] {
        bail!(
            "target bev_semantic_map has shape {:?}, the network predicts [{b}, {h}, {w}] pixels",
            t.bev_semantic_map.dims()
        );
    }
    Ok(())
}

/// The same for the decoder side's three outputs.
fn check_decoder_shapes(trajectory: &Tensor, states: &Tensor, logits: &Tensor, t: &Targets) -> Result<()> {
    let pairs = [
        ("trajectory", trajectory.dims(), t.trajectory.dims()),
        ("agent_states", states.dims(), t.agent_states.dims()),
        ("agent_labels", logits.dims(), t.agent_labels.dims()),
    ];
    for (name, want, got) in pairs {
        if want != got {
            bail!("target {name} has shape {got:?}, the network predicts {want:?}");
        }
    }
    Ok(())
}

/// `binary_cross_entropy_with_logits` elementwise, in torch's stable form
/// `(1 − y)·x + m + log(exp(−m) + exp(−x − m))` with `m = max(−x, 0)`.
fn bce_with_logits(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let m = x.neg()?.relu()?;
    let one_minus_y = y.affine(-1.0, 1.0)?;
    let log_term = (m.neg()?.exp()? + (x.neg()? - &m)?.exp()?)?.log()?;
    (one_minus_y.mul(x)? + m)? + log_term
}

/// The same expression on one f32 pair, as `_get_ce_cost` evaluates it for the matching.
fn bce_cost(x: f32, y: f32) -> f32 {
    let m = (-x).max(0.0);
    (1.0 - y) * x + m + ((-m).exp() + (-x - m).exp()).ln()
}

/// For each sample, the ground-truth slot matched to each predicted slot (`col[b][p]`) given the predicted
/// boxes `[B, N, 5]` and logits `[B, N]`, from the
/// matching cost `w_class·BCE(logit_p, valid_g) + w_box·valid_g·(|Δx| + |Δy|)` evaluated in f32 like
/// the official code.
pub fn match_agents(states: &Tensor, logits: &Tensor, t: &Targets, w: &LossWeights) -> Result<Vec<Vec<usize>>> {
    let ps: Vec<Vec<Vec<f32>>> = states.to_dtype(DType::F32)?.to_vec3()?;
    let pl: Vec<Vec<f32>> = logits.to_dtype(DType::F32)?.to_vec2()?;
    let gs: Vec<Vec<Vec<f32>>> = t.agent_states.to_dtype(DType::F32)?.to_vec3()?;
    let gv: Vec<Vec<f32>> = t.agent_labels.to_dtype(DType::F32)?.to_vec2()?;
    let (wc, wb) = (w.agent_class as f32, w.agent_box as f32);
    let mut out = Vec::with_capacity(ps.len());
    for b in 0..ps.len() {
        let n = ps[b].len();
        let cost: Vec<Vec<f64>> = (0..n)
            .map(|p| {
                (0..n)
                    .map(|g| {
                        let l1 = gv[b][g] * ((gs[b][g][0] - ps[b][p][0]).abs() + (gs[b][g][1] - ps[b][p][1]).abs());
                        f64::from(wc * bce_cost(pl[b][p], gv[b][g]) + wb * l1)
                    })
                    .collect()
            })
            .collect();
        let pairs =
            linear_sum_assignment(&cost).map_err(|e| candle_core::Error::Msg(format!("agent matching: {e}")))?;
        out.push(pairs.into_iter().map(|(_, g)| g).collect());
    }
    Ok(out)
}

/// The agent terms `(class, box)` given a matching.
fn agent_loss(states: &Tensor, logits: &Tensor, t: &Targets, matching: &[Vec<usize>]) -> Result<(Tensor, Tensor)> {
    let dev = states.device();
    let (b, n, k) = states.dims3()?;
    // Gather the ground truth into the predicted slot order (constants: no gradient needed).
    let flat: Vec<u32> =
        matching.iter().enumerate().flat_map(|(bi, m)| m.iter().map(move |&g| (bi * n + g) as u32)).collect();
    let idx = Tensor::from_vec(flat, b * n, dev)?;
    let gt_states =
        t.agent_states.to_dtype(DType::F32)?.reshape((b * n, k))?.index_select(&idx, 0)?.reshape((b, n, k))?;
    let gt_valid = t.agent_labels.to_dtype(DType::F32)?.reshape(b * n)?.index_select(&idx, 0)?.reshape((b, n))?;
    let num_gt = t.agent_labels.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()?;
    let num_gt = if num_gt > 0.0 { num_gt } else { num_gt + 1.0 };
    let l1 = (states.sub(&gt_states)?.abs()?.sum(D::Minus1)? * &gt_valid)?.sum_all()?;
    let box_loss = (l1 / f64::from(num_gt))?;
    let class_loss = bce_with_logits(logits, &gt_valid)?.mean_all()?;
    Ok((class_loss, box_loss))
}

/// Mean cross-entropy of `[B, C, H, W]` logits against `[B, H, W]` classes, as one op over the logits in
/// their own layout (candle's `cross_entropy` wants `[pixels, classes]`: a transposed copy, and a
/// log-softmax whose backward pass is a strided sum per seven-value row).
fn bev_cross_entropy(logits: &Tensor, classes: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = logits.dims4()?;
    let target: Vec<u32> = classes.to_dtype(DType::U32)?.flatten_all()?.to_vec1()?;
    if let Some(&max) = target.iter().max()
        && max as usize >= c
    {
        bail!("target bev_semantic_map holds class {max}, the network has {c} classes");
    }
    if target.len() != b * h * w {
        bail!("target bev_semantic_map has {} pixels, the network predicts {}", target.len(), b * h * w);
    }
    logits.to_dtype(DType::F32)?.contiguous()?.apply_op1(BevCrossEntropy { target, c, hw: h * w })
}

/// The op: per pixel `logsumexp(x) − x[class]`, averaged (in f64) over the pixels; its gradient is
/// `(softmax(x) − onehot(class)) / pixels`.
struct BevCrossEntropy {
    target: Vec<u32>,
    c: usize,
    hw: usize,
}

impl BevCrossEntropy {
    /// Σ over the pixels of one image's `[C, HW]` logits: the loss, and (when `grad` is given) the
    /// gradient scaled by `scale` written into it.
    fn image(&self, x: &[f32], t: &[u32], mut grad: Option<(&mut [f32], f32)>) -> f64 {
        let (c, hw) = (self.c, self.hw);
        let mut total = 0f64;
        for p in 0..hw {
            let mut m = f32::NEG_INFINITY;
            for k in 0..c {
                m = m.max(x[k * hw + p]);
            }
            let mut z = 0f32;
            for k in 0..c {
                z += (x[k * hw + p] - m).exp();
            }
            let cls = t[p] as usize;
            total += f64::from(m + z.ln() - x[cls * hw + p]);
            if let Some((g, scale)) = grad.as_mut() {
                for k in 0..c {
                    let sm = (x[k * hw + p] - m).exp() / z;
                    g[k * hw + p] = (sm - if k == cls { 1.0 } else { 0.0 }) * *scale;
                }
            }
        }
        total
    }
}

impl candle_core::CustomOp1 for BevCrossEntropy {
    fn name(&self) -> &'static str {
        "bev-cross-entropy"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let candle_core::CpuStorage::F32(v) = s else { bail!("bev cross-entropy: f32 logits only") };
        let Some((a, e)) = l.contiguous_offsets() else { bail!("bev cross-entropy: contiguous logits only") };
        let per = self.c * self.hw;
        let total: f64 =
            v[a..e].par_chunks(per).zip(self.target.par_chunks(self.hw)).map(|(x, t)| self.image(x, t, None)).sum();
        let mean = total / self.target.len().max(1) as f64;
        Ok((candle_core::CpuStorage::F32(vec![mean as f32]), candle_core::Shape::from(())))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        use rayon::prelude::*;
        let scale = grad.to_dtype(DType::F32)?.to_scalar::<f32>()? / self.target.len().max(1) as f32;
        let xv: Vec<f32> = x.flatten_all()?.to_vec1()?;
        let mut g = vec![0f32; xv.len()];
        let per = self.c * self.hw;
        g.par_chunks_mut(per).zip(xv.par_chunks(per)).zip(self.target.par_chunks(self.hw)).for_each(|((g, x), t)| {
            self.image(x, t, Some((g, scale)));
        });
        Ok(Some(Tensor::from_vec(g, x.dims(), x.device())?))
    }
}

/// The full loss of one batch: the matching, then the four terms and their weighted sum.
pub fn transfuser_loss(pred: &ModelOutput, t: &Targets, w: &LossWeights) -> Result<LossTerms> {
    check_shapes(pred, t)?;
    let d = decoder_loss(&pred.trajectory, &pred.agent_states, &pred.agent_labels, t, w)?;
    let bev_semantic = bev_cross_entropy(&pred.bev_semantic_map, &t.bev_semantic_map)?;
    let total = (d.total + bev_semantic.affine(w.bev_semantic, 0.0)?)?;
    Ok(LossTerms { bev_semantic, total, ..d })
}

/// The loss of the decoder side alone (trajectory and agents), for training with frozen trunks: the BEV
/// semantic head reads only the trunks, so its term is a constant there, reported as 0 and left out of
/// `total`. `t.bev_semantic_map` is not read.
pub fn decoder_loss(
    trajectory: &Tensor,
    agent_states: &Tensor,
    agent_labels: &Tensor,
    t: &Targets,
    w: &LossWeights,
) -> Result<LossTerms> {
    check_decoder_shapes(trajectory, agent_states, agent_labels, t)?;
    let traj = trajectory.sub(&t.trajectory.to_dtype(DType::F32)?)?.abs()?.mean_all()?;
    let matching = match_agents(agent_states, agent_labels, t, w)?;
    let (agent_class, agent_box) = agent_loss(agent_states, agent_labels, t, &matching)?;
    let total = ((traj.affine(w.trajectory, 0.0)? + agent_class.affine(w.agent_class, 0.0)?)?
        + agent_box.affine(w.agent_box, 0.0)?)?;
    let bev_semantic = total.zeros_like()?;
    Ok(LossTerms { trajectory: traj, agent_class, agent_box, bev_semantic, total })
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;
    use crate::model::weights::Prng;

    #[test]
    fn loss_weights_parse_in_order_and_refuse_bad_values() {
        let w: LossWeights = "10, 0,0.5,10".parse().unwrap();
        assert_eq!(w, LossWeights { trajectory: 10.0, agent_class: 0.0, agent_box: 0.5, bev_semantic: 10.0 });
        assert_eq!("10,10,1,10".parse::<LossWeights>().unwrap(), LossWeights::default());
        for (bad, says) in [
            ("10,10,1", "expected 4"),
            ("10,x,1,10", "agent_class weight"),
            ("10,10,-1,10", "agent_box weight must be finite"),
            ("10,10,1,inf", "bev_semantic weight must be finite"),
            ("0,10,1,10", "trajectory weight must be positive"),
        ] {
            let e = bad.parse::<LossWeights>().unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    fn rand(rng: &mut Prng, dims: &[usize], scale: f64) -> Tensor {
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| (rng.normal() * scale) as f32).collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    fn example(seed: u64, b: usize, n: usize, valid: &[usize]) -> (ModelOutput, Targets) {
        let mut rng = Prng::new(seed);
        let pred = ModelOutput {
            trajectory: rand(&mut rng, &[b, 8, 3], 2.0),
            agent_states: rand(&mut rng, &[b, n, 5], 5.0),
            agent_labels: rand(&mut rng, &[b, n], 2.0),
            bev_semantic_map: rand(&mut rng, &[b, 7, 4, 6], 1.5),
        };
        let labels: Vec<f32> = (0..b).flat_map(|bi| (0..n).map(move |i| f32::from(u8::from(i < valid[bi])))).collect();
        let classes: Vec<u32> = (0..b * 4 * 6).map(|_| (rng.next_u64() % 7) as u32).collect();
        let t = Targets {
            trajectory: rand(&mut rng, &[b, 8, 3], 2.0),
            agent_states: rand(&mut rng, &[b, n, 5], 5.0),
            agent_labels: Tensor::from_vec(labels, (b, n), &Device::Cpu).unwrap(),
            bev_semantic_map: Tensor::from_vec(classes, (b, 4, 6), &Device::Cpu).unwrap(),
        };
        (pred, t)
    }

    /// Every term recomputed in f64 loops straight from the definitions, with the matching found by
    /// exhaustive search (n = 5, so 120 permutations per sample).
    #[test]
    fn terms_equal_a_direct_f64_evaluation() {
        let (b, n) = (3, 5);
        let (pred, t) = example(3, b, n, &[2, 0, 5]);
        let w = LossWeights::default();
        let got = transfuser_loss(&pred, &t, &w).unwrap().values().unwrap();

        let pt: Vec<f32> = pred.trajectory.flatten_all().unwrap().to_vec1().unwrap();
        let tt: Vec<f32> = t.trajectory.flatten_all().unwrap().to_vec1().unwrap();
        let traj = pt.iter().zip(&tt).map(|(a, b)| f64::from((a - b).abs())).sum::<f64>() / pt.len() as f64;

        let ps: Vec<Vec<Vec<f32>>> = pred.agent_states.to_vec3().unwrap();
        let pl: Vec<Vec<f32>> = pred.agent_labels.to_vec2().unwrap();
        let gs: Vec<Vec<Vec<f32>>> = t.agent_states.to_vec3().unwrap();
        let gv: Vec<Vec<f32>> = t.agent_labels.to_vec2().unwrap();
        let bce = |x: f64, y: f64| x.max(0.0) - x * y + (1.0 + (-x.abs()).exp()).ln();
        let num_gt = gv.iter().flatten().sum::<f32>().max(1.0) as f64;
        let (mut ce_sum, mut l1_sum) = (0.0, 0.0);
        for bi in 0..b {
            let mut perm: Vec<usize> = (0..n).collect();
            let mut best = (f64::INFINITY, 0.0, 0.0);
            permute(&mut perm, 0, &mut |m: &[usize]| {
                let mut cost = 0.0;
                let (mut ce, mut l1) = (0.0, 0.0);
                for p in 0..n {
                    let g = m[p];
                    let (x, y) = (f64::from(pl[bi][p]), f64::from(gv[bi][g]));
                    let dxy = f64::from((gs[bi][g][0] - ps[bi][p][0]).abs() + (gs[bi][g][1] - ps[bi][p][1]).abs());
                    cost += 10.0 * bce(x, y) + y * dxy;
                    ce += bce(x, y);
                    l1 += y * (0..5).map(|k| f64::from((ps[bi][p][k] - gs[bi][g][k]).abs())).sum::<f64>();
                }
                if cost < best.0 {
                    best = (cost, ce, l1);
                }
            });
            ce_sum += best.1;
            l1_sum += best.2;
        }
        let class = ce_sum / (b * n) as f64;
        let boxes = l1_sum / num_gt;

        let logits: Vec<Vec<Vec<Vec<f32>>>> =
            (0..b).map(|bi| pred.bev_semantic_map.get(bi).unwrap().to_vec3().unwrap()).collect();
        let cls: Vec<Vec<Vec<u32>>> = t.bev_semantic_map.to_vec3().unwrap();
        let mut ce = 0.0;
        for bi in 0..b {
            for y in 0..4 {
                for x in 0..6 {
                    let z: Vec<f64> = (0..7).map(|c| f64::from(logits[bi][c][y][x])).collect();
                    let mx = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let lse = mx + z.iter().map(|v| (v - mx).exp()).sum::<f64>().ln();
                    ce += lse - z[cls[bi][y][x] as usize];
                }
            }
        }
        let bev = ce / (b * 24) as f64;
        let total = 10.0 * traj + 10.0 * class + boxes + 10.0 * bev;
        let want = [traj, class, boxes, bev, total];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "{got:?} vs {want:?}");
        }
    }

    fn permute(v: &mut Vec<usize>, k: usize, f: &mut impl FnMut(&[usize])) {
        if k == v.len() {
            f(v);
            return;
        }
        for i in k..v.len() {
            v.swap(k, i);
            permute(v, k + 1, f);
            v.swap(k, i);
        }
    }

    #[test]
    fn no_valid_box_divides_by_one_and_box_term_is_zero() {
        let (pred, t) = example(4, 2, 6, &[0, 0]);
        let v = transfuser_loss(&pred, &t, &LossWeights::default()).unwrap().values().unwrap();
        assert_eq!(v[2], 0.0);
        assert!(v[1] > 0.0);
    }

    #[test]
    fn gradients_reach_every_prediction() {
        let (pred, t) = example(5, 2, 4, &[3, 1]);
        let vars: Vec<candle_core::Var> =
            [&pred.trajectory, &pred.agent_states, &pred.agent_labels, &pred.bev_semantic_map]
                .iter()
                .map(|x| candle_core::Var::from_tensor(x).unwrap())
                .collect();
        let p = ModelOutput {
            trajectory: vars[0].as_tensor().clone(),
            agent_states: vars[1].as_tensor().clone(),
            agent_labels: vars[2].as_tensor().clone(),
            bev_semantic_map: vars[3].as_tensor().clone(),
        };
        let loss = transfuser_loss(&p, &t, &LossWeights::default()).unwrap();
        let grads = loss.total.backward().unwrap();
        for v in &vars {
            let g = grads.get(v.as_tensor()).expect("gradient");
            assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        }
        // The analytic gradient of one trajectory element: d total / d x = 10 · sign(x − t) / 48.
        let g = grads.get(vars[0].as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!((g[0].abs() - 10.0 / 48.0).abs() < 1e-5, "{}", g[0]);
    }

    /// An example whose trajectory is a variable, with its loss terms and their values, for the objectives.
    fn objective_case() -> (ModelOutput, Targets, LossWeights, candle_core::Var, ModelOutput, LossTerms, [f64; 5]) {
        let (pred, t) = example(6, 2, 4, &[2, 4]);
        let w = LossWeights::default();
        let x = candle_core::Var::from_tensor(&pred.trajectory).unwrap();
        let p = ModelOutput { trajectory: x.as_tensor().clone(), ..pred.clone() };
        let terms = transfuser_loss(&p, &t, &w).unwrap();
        let v = terms.values().unwrap();
        (pred, t, w, x, p, terms, v)
    }

    /// The L2 objective swaps the trajectory term for the squared error at the same weight and keeps the
    /// rest; its gradient is 10 · 2 (x − t) / 48. The decoder-side loss equals the full one without the
    /// BEV term.
    #[test]
    fn objectives_and_the_decoder_side_loss() {
        let (pred, t, w, x, p, terms, v) = objective_case();
        let l1 = objective(&terms, &p.trajectory, &t.trajectory, &w, TrajectoryLoss::L1, 0.5).unwrap();
        assert_eq!(l1.to_scalar::<f32>().unwrap(), terms.total.to_scalar::<f32>().unwrap());
        let l2 = objective(&terms, &p.trajectory, &t.trajectory, &w, TrajectoryLoss::L2, 0.5).unwrap();
        let pt: Vec<f32> = pred.trajectory.flatten_all().unwrap().to_vec1().unwrap();
        let tt: Vec<f32> = t.trajectory.flatten_all().unwrap().to_vec1().unwrap();
        let mse = pt.iter().zip(&tt).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>() / 48.0;
        let want = v[4] - 10.0 * v[0] + 10.0 * mse;
        let got = f64::from(l2.to_scalar::<f32>().unwrap());
        assert!((got - want).abs() < 1e-4 * want.abs(), "{got} vs {want}");
        let g = l2.backward().unwrap().get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for k in [0, 7, 47] {
            let a = 10.0 * 2.0 * (pt[k] - tt[k]) / 48.0;
            assert!((g[k] - a).abs() < 1e-5 * a.abs().max(1.0), "{k}: {} vs {a}", g[k]);
        }
        let d =
            decoder_loss(&pred.trajectory, &pred.agent_states, &pred.agent_labels, &t, &w).unwrap().values().unwrap();
        assert_eq!(d[3], 0.0);
        for k in 0..3 {
            assert!((d[k] - v[k]).abs() < 1e-6, "term {k}");
        }
        assert!((d[4] - (v[4] - 10.0 * v[3])).abs() < 1e-4 * v[4], "{} vs {}", d[4], v[4] - 10.0 * v[3]);
        let short = pred.trajectory.narrow(1, 0, 4).unwrap();
        let err = decoder_loss(&short, &pred.agent_states, &pred.agent_labels, &t, &w).unwrap_err();
        assert!(err.to_string().contains("target trajectory"), "{err}");
    }

    /// The x-quantile objective: at τ each `x` error `e = t − x` costs `2·max(τe, (τ−1)e)` and every other
    /// value `|e|`, so its value and gradient follow by hand; τ = 0.5 is L1 exactly; a quantile outside
    /// (0, 1), or one with L2, is refused.
    #[test]
    fn the_x_quantile_objective_weighs_a_plan_ahead_of_the_expert_more() {
        let (pred, t, w, x, p, terms, v) = objective_case();
        let pt: Vec<f32> = pred.trajectory.flatten_all().unwrap().to_vec1().unwrap();
        let tt: Vec<f32> = t.trajectory.flatten_all().unwrap().to_vec1().unwrap();
        let median = objective(&terms, &p.trajectory, &t.trajectory, &w, TrajectoryLoss::L1, 0.5).unwrap();
        assert_eq!(median.to_scalar::<f32>().unwrap(), terms.total.to_scalar::<f32>().unwrap());
        let tau = 0.2;
        let q = objective(&terms, &p.trajectory, &t.trajectory, &w, TrajectoryLoss::L1, tau).unwrap();
        let cost = |k: usize| {
            let e = f64::from(tt[k] - pt[k]);
            if k.is_multiple_of(3) { 2.0 * (tau * e).max((tau - 1.0) * e) } else { e.abs() }
        };
        let want = v[4] - 10.0 * v[0] + 10.0 * (0..48).map(cost).sum::<f64>() / 48.0;
        let got = f64::from(q.to_scalar::<f32>().unwrap());
        assert!((got - want).abs() < 1e-4 * want.abs(), "{got} vs {want}");
        assert!(got != v[4], "the quantile must change the objective");
        let g = q.backward().unwrap().get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (mut ahead, mut behind) = (0, 0);
        for k in 0..48 {
            let e = f64::from(tt[k] - pt[k]);
            // d/dx of the cost: ahead of the expert (e < 0) 2(1 − τ), behind it −2τ; elsewhere sign(x − t).
            let a = 10.0 / 48.0
                * if k.is_multiple_of(3) { if e < 0.0 { 2.0 * (1.0 - tau) } else { -2.0 * tau } } else { -e.signum() };
            assert!((f64::from(g[k]) - a).abs() < 1e-5, "{k}: {} vs {a}", g[k]);
            if k.is_multiple_of(3) {
                if e < 0.0 { ahead += 1 } else { behind += 1 }
            }
        }
        assert!(ahead > 0 && behind > 0, "the example must have x errors of both signs");
        for bad in [0.0, 1.0, -0.1, f64::NAN] {
            let err = objective(&terms, &p.trajectory, &t.trajectory, &w, TrajectoryLoss::L1, bad).unwrap_err();
            assert!(err.to_string().contains("quantile"), "{err}");
        }
        let err = objective(&terms, &p.trajectory, &t.trajectory, &w, TrajectoryLoss::L2, tau).unwrap_err();
        assert!(err.to_string().contains("L1"), "{err}");
    }

    /// The BEV op's value and gradient equal candle's `cross_entropy` on the transposed logits.
    #[test]
    fn bev_cross_entropy_and_its_gradient_equal_candles() {
        let (b, c, h, w) = (3, 7, 5, 9);
        let mut rng = crate::model::weights::Prng::new(21);
        let v: Vec<f32> = (0..b * c * h * w).map(|_| (rng.normal() * 3.0) as f32).collect();
        let cls: Vec<u32> = (0..b * h * w).map(|_| (rng.next_u64() % c as u64) as u32).collect();
        let x = candle_core::Var::from_tensor(&Tensor::from_vec(v, (b, c, h, w), &Device::Cpu).unwrap()).unwrap();
        let t = Tensor::from_vec(cls, (b, h, w), &Device::Cpu).unwrap();
        let ours = bev_cross_entropy(x.as_tensor(), &t).unwrap();
        let flat = x.as_tensor().permute((0, 2, 3, 1)).unwrap().reshape((b * h * w, c)).unwrap();
        let theirs = candle_nn::loss::cross_entropy(&flat, &t.flatten_all().unwrap()).unwrap();
        let (a, e) = (ours.to_scalar::<f32>().unwrap(), theirs.to_scalar::<f32>().unwrap());
        assert!((a - e).abs() < 1e-5 * e.abs().max(1.0), "{a} vs {e}");
        let (ga, ge) =
            (ours.affine(3.0, 0.0).unwrap().backward().unwrap(), theirs.affine(3.0, 0.0).unwrap().backward().unwrap());
        let (ga, ge) = (ga.get(x.as_tensor()).unwrap(), ge.get(x.as_tensor()).unwrap());
        let d = (ga - ge).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-6, "{d}");
    }

    #[test]
    fn mismatched_targets_name_the_tensor() {
        let (pred, mut t) = example(6, 2, 4, &[1, 1]);
        t.bev_semantic_map = Tensor::zeros((2, 4, 5), DType::U32, &Device::Cpu).unwrap();
        let e = transfuser_loss(&pred, &t, &LossWeights::default()).unwrap_err().to_string();
        assert!(e.contains("bev_semantic_map"), "{e}");
        let (pred, mut t) = example(6, 2, 4, &[1, 1]);
        t.bev_semantic_map = Tensor::full(7u32, (2, 4, 6), &Device::Cpu).unwrap();
        let e = transfuser_loss(&pred, &t, &LossWeights::default()).unwrap_err().to_string();
        assert!(e.contains("class 7"), "{e}");
        let (pred, mut t) = example(6, 2, 4, &[1, 1]);
        t.agent_states = Tensor::zeros((2, 3, 5), DType::F32, &Device::Cpu).unwrap();
        let e = transfuser_loss(&pred, &t, &LossWeights::default()).unwrap_err().to_string();
        assert!(e.contains("agent_states"), "{e}");
    }
}
