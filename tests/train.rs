//! The training loss against an independent evaluation: NAVSIM's `transfuser_loss.py` ported to numpy with
//! scipy's `linear_sum_assignment` (tools/reference/transfuser_loss.py), on batches whose boxes sit near
//! the predictions so that the Hungarian matching decides the result.

mod common;

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use drama::model::ModelOutput;
use drama::model::weights::Prng;
use drama::train::{LossWeights, Targets, transfuser_loss};

fn tensor(v: Vec<f32>, dims: &[usize]) -> Tensor {
    Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
}

/// Predictions and targets of `b` samples: ground-truth boxes are shuffled, jittered copies of some
/// predicted boxes, so a wrong matching gives a visibly different box loss.
fn batch(seed: u64, b: usize, valid: &[usize]) -> (ModelOutput, Targets) {
    let (n, h, w) = (30, 16, 32);
    let mut rng = Prng::new(seed);
    let mut g = |s: f64| (rng.normal() * s) as f32;
    let pred_states: Vec<f32> = (0..b * n * 5).map(|_| g(10.0)).collect();
    let mut gt_states = vec![0f32; b * n * 5];
    let mut labels = vec![0f32; b * n];
    let mut rng2 = Prng::new(seed + 1);
    for bi in 0..b {
        let mut order: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            order.swap(i, (rng2.next_u64() % (i as u64 + 1)) as usize);
        }
        for slot in 0..n {
            let src = order[slot];
            for k in 0..5 {
                gt_states[(bi * n + slot) * 5 + k] = pred_states[(bi * n + src) * 5 + k] + (rng2.normal() * 1.5) as f32;
            }
            labels[bi * n + slot] = f32::from(u8::from(slot < valid[bi]));
        }
    }
    let mut rng = Prng::new(seed + 2);
    let mut g = |s: f64| (rng.normal() * s) as f32;
    let pred = ModelOutput {
        trajectory: tensor((0..b * 24).map(|_| g(3.0)).collect(), &[b, 8, 3]),
        agent_states: tensor(pred_states, &[b, n, 5]),
        agent_labels: tensor((0..b * n).map(|_| g(2.0)).collect(), &[b, n]),
        bev_semantic_map: tensor((0..b * 7 * h * w).map(|_| g(2.0)).collect(), &[b, 7, h, w]),
    };
    let classes: Vec<u32> = (0..b * h * w).map(|_| (rng2.next_u64() % 7) as u32).collect();
    let t = Targets {
        trajectory: tensor((0..b * 24).map(|_| g(3.0)).collect(), &[b, 8, 3]),
        agent_states: tensor(gt_states, &[b, n, 5]),
        agent_labels: tensor(labels, &[b, n]),
        bev_semantic_map: Tensor::from_vec(classes, (b, h, w), &Device::Cpu).unwrap(),
    };
    (pred, t)
}

#[test]
fn loss_equals_the_numpy_scipy_port_of_navsims_code() {
    let py = common::python();
    let ok = common::tools_present(
        "DRAMA_REQUIRE_PYTHON_GRPC",
        &[(common::python_imports(&py, "numpy, scipy, safetensors"), "numpy, scipy and safetensors for DRAMA_PYTHON")],
    );
    if !ok {
        return;
    }
    let dir = std::env::temp_dir().join(format!("drama-train-ref-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/reference/transfuser_loss.py");
    for (seed, valid) in [(1u64, vec![5, 0, 30]), (2, vec![0, 0]), (3, vec![12]), (4, vec![1, 29, 7, 3])] {
        let (pred, t) = batch(seed, valid.len(), &valid);
        let pp = dir.join(format!("pred{seed}.safetensors"));
        let tp = dir.join(format!("targets{seed}.safetensors"));
        let m: HashMap<String, Tensor> = [
            ("trajectory", &pred.trajectory),
            ("agent_states", &pred.agent_states),
            ("agent_labels", &pred.agent_labels),
            ("bev_semantic_map", &pred.bev_semantic_map),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect();
        candle_core::safetensors::save(&m, &pp).unwrap();
        t.save(&tp).unwrap();
        let out = std::process::Command::new(&py).arg(script).arg(&pp).arg(&tp).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let want: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let got = transfuser_loss(&pred, &Targets::load(&tp, &Device::Cpu).unwrap(), &LossWeights::default())
            .unwrap()
            .values()
            .unwrap();
        for (k, g) in ["trajectory", "agent_class", "agent_box", "bev_semantic", "total"].iter().zip(got) {
            let w = want[*k].as_f64().unwrap();
            assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "seed {seed} {k}: {g} vs numpy {w}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
