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

const BIN: &str = env!("CARGO_BIN_EXE_drama");

fn drama(args: &[&str]) -> serde_json::Value {
    let out = std::process::Command::new(BIN).args(args).output().unwrap();
    assert!(out.status.success(), "drama {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

/// The whole loop through the binary on a tiny configuration: a data set, training with validation, a
/// resume, the loss of a sample, and the trained model evaluated next to the rule-based planners.
#[test]
fn synth_train_resume_loss_and_eval_through_the_binary() {
    let dir = std::env::temp_dir().join(format!("drama-train-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let p = |name: &str| dir.join(name).display().to_string();
    let s = drama(&["synth", "--count", "3", "--seed", "9", "--out", &p("data")]);
    assert_eq!(s["scenes"], 3);
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("data/index.json")).unwrap()).unwrap();
    assert_eq!(index["scenes"].as_array().unwrap().len(), 3);
    let first = index["scenes"][0]["name"].as_str().unwrap().to_string();
    let sample = p(&format!("data/{first}.sample.safetensors"));
    assert!(std::path::Path::new(&sample).is_file());
    // The same seed makes the same scenes.
    let again = drama(&["synth", "--count", "1", "--seed", "9", "--out", &p("again")]);
    assert_eq!(again["scenes"], 1);
    assert_eq!(
        std::fs::read(dir.join(format!("again/{first}.request.json"))).unwrap(),
        std::fs::read(dir.join(format!("data/{first}.request.json"))).unwrap()
    );

    let cfg = drama::planner::drama::small_serving_config("drama").unwrap();
    std::fs::write(dir.join("small.json"), serde_json::to_vec(&cfg).unwrap()).unwrap();
    let common =
        ["--model-config", &p("small.json"), "--data", &p("data"), "--val", &p("data"), "--batch-size", "2", "--quiet"];
    let run = p("run");
    let mut args = vec!["train", "--out", &run, "--epochs", "2", "--steps-per-epoch", "1", "--lr", "1e-3"];
    args.extend(common);
    let t = drama(&args);
    assert_eq!(t["epochs"], 2);
    assert_eq!(t["steps"], 2);
    assert!(t["last"]["val_pdms"].as_f64().is_some_and(|v| (0.0..=1.0).contains(&v)));
    let mut resume = vec!["train", "--out", &run, "--resume", "--epochs", "3"];
    resume.extend(common);
    let r = drama(&resume);
    assert_eq!(r["epochs"], 3);
    assert_eq!(r["steps"], 3);
    let csv = std::fs::read_to_string(dir.join("run/metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "{csv}");
    assert!(tiny_skia::Pixmap::load_png(dir.join("run/curves.png")).is_ok());

    // A sample file is a loss input and target; the trained weights load for it.
    let l = drama(&[
        "model",
        "loss",
        "--model-config",
        &p("run/model-config.json"),
        "--weights",
        &p("run/model.safetensors"),
        "--input",
        &sample,
        "--targets",
        &sample,
    ]);
    let total = l["total"].as_f64().unwrap();
    let sum = 10.0 * l["trajectory"].as_f64().unwrap()
        + 10.0 * l["agent_class"].as_f64().unwrap()
        + l["agent_box"].as_f64().unwrap()
        + 10.0 * l["bev_semantic"].as_f64().unwrap();
    assert!((total - sum).abs() < 1e-4 * total.max(1.0));

    // Eval: the rule-based planners and the trained model, NAVSIM's keys.
    for planner in ["constant-velocity", "pdm-closed"] {
        let e = drama(&["eval", "--planner", planner, "--data", &p("data"), "--json", "--model-variant", "none"]);
        assert_eq!(e["scenes"], 3);
        for k in ["nc", "dac", "ep", "ttc", "comfort", "pdms"] {
            assert!(e[k].as_f64().is_some_and(|v| (0.0..=1.0).contains(&v)), "{k}: {e}");
        }
        if planner == "pdm-closed" {
            // The expert the scenes were kept for neither collides nor leaves the map.
            assert_eq!(e["nc"], 1.0);
            assert_eq!(e["dac"], 1.0);
        }
    }
    let e = drama(&[
        "eval",
        "--data",
        &p("data"),
        "--json",
        "--model-config",
        &p("run/model-config.json"),
        "--weights",
        &p("run/model.safetensors"),
    ]);
    assert_eq!(e["scenes"], 3);
    std::fs::remove_dir_all(&dir).ok();
}
