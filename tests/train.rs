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
    args.extend(["--status-dropout", "0"]);
    args.extend(common);
    let t = drama(&args);
    assert_eq!(t["epochs"], 2);
    // The FSD override is recorded in the run's configuration, which a resume reads.
    let run_cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("run/model-config.json")).unwrap()).unwrap();
    assert_eq!(run_cfg["fsd"]["status_dropout"], 0.0);
    let bev = run_cfg["fsd"]["bev_dropout"].as_f64().unwrap();
    assert!((bev - f64::from(cfg.fsd.as_ref().unwrap().bev_dropout)).abs() < 1e-6, "{run_cfg}");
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

    // A decoder-side fine-tune of those weights with frozen trunks: the trunks' tensors stay bit for bit,
    // the decoder's move, and the run records the mode.
    let frozen = p("frozen");
    let mut args = vec!["train", "--out", &frozen, "--epochs", "1", "--lr", "1e-3", "--freeze-trunks"];
    args.extend(["--loss-weights", "10,0,0.5,10"]);
    let init = p("run/model.safetensors");
    args.extend(["--init", &init]);
    args.extend(common);
    let f = drama(&args);
    assert!(f["parameters"].as_u64().unwrap() < t["parameters"].as_u64().unwrap(), "{f}");
    let run_train: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("frozen/config.json")).unwrap()).unwrap();
    assert_eq!(run_train["freeze_trunks"], true);
    let w = &run_train["loss_weights"];
    assert_eq!((w["trajectory"].as_f64(), w["agent_class"].as_f64()), (Some(10.0), Some(0.0)), "{run_train}");
    assert_eq!(w["agent_box"].as_f64(), Some(0.5), "{run_train}");
    let before = candle_core::safetensors::load(dir.join("run/model.safetensors"), &candle_core::Device::Cpu).unwrap();
    let after =
        candle_core::safetensors::load(dir.join("frozen/model.safetensors"), &candle_core::Device::Cpu).unwrap();
    let same = |k: &str| {
        let d = (&before[k] - &after[k]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        d == 0.0
    };
    assert!(same("_backbone.image_encoder.conv1.weight") && same("_backbone.image_encoder.bn1.running_mean"));
    assert!(!same("_trajectory_head._mlp.2.weight"), "the trajectory head trained");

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

/// The target rasteriser equals OpenCV 4.9 (the version NAVSIM pins) pixel for pixel (`cv2.fillPoly` and
/// `cv2.polylines` with thickness 2, as NAVSIM's target builder calls them), on random convex and non-convex
/// polygons, closed rings with the repeated first vertex that shapely writes, small, degenerate and far-off
/// shapes and random polylines, many partly outside a 64 × 48 mask.
#[test]
fn target_raster_equals_opencv() {
    use drama::train::raster::Mask;
    let py = common::python();
    let has_cv2_4_9 = std::process::Command::new(&py)
        .args(["-c", "import sys, numpy, cv2; sys.exit(0 if cv2.__version__.startswith('4.9.') else 1)"])
        .output()
        .is_ok_and(|o| o.status.success());
    let ok = common::tools_present(
        "DRAMA_REQUIRE_PYTHON_GRPC",
        &[(has_cv2_4_9, "opencv-python-headless==4.9.0.80 (with numpy<2) for DRAMA_PYTHON")],
    );
    if !ok {
        return;
    }
    let (w, h) = (64usize, 48usize);
    let mut rng = Prng::new(11);
    let mut coord = |lo: f64, hi: f64| (lo + (hi - lo) * rng.uniform()).floor() as i64;
    let mut shapes: Vec<(&str, Vec<[i64; 2]>)> = Vec::new();
    for i in 0..600 {
        let n = 2 + i % 7;
        let pts: Vec<[i64; 2]> = match i % 6 {
            // Random vertices around and across the mask.
            0..=2 => (0..n).map(|_| [coord(-20.0, 84.0), coord(-20.0, 68.0)]).collect(),
            // Convex: a jittered regular polygon, as boxes and lane polygons mostly are.
            3 => {
                let (cx, cy, r) = (coord(-10.0, 74.0) as f64, coord(-10.0, 58.0) as f64, 2.0 + coord(0.0, 30.0) as f64);
                (0..n.max(3))
                    .map(|k| {
                        let a = k as f64 / n.max(3) as f64 * std::f64::consts::TAU;
                        [(cx + r * a.cos()).round() as i64, (cy + r * a.sin()).round() as i64]
                    })
                    .collect()
            }
            // Small shapes, where rounding decides every pixel.
            4 => {
                let (x, y) = (coord(0.0, 64.0), coord(0.0, 48.0));
                (0..n).map(|_| [x + coord(-3.0, 4.0), y + coord(-3.0, 4.0)]).collect()
            }
            // Far off in one direction, crossing the mask.
            _ => (0..n).map(|_| [coord(-3000.0, 3000.0), coord(-2000.0, 2000.0)]).collect(),
        };
        let mut ring = pts.clone();
        if i % 2 == 0 {
            ring.push(ring[0]);
        }
        shapes.push(("fill", ring));
        shapes.push(("polyline", pts));
    }
    let job = serde_json::json!({
        "width": w,
        "height": h,
        "shapes": shapes.iter().map(|(k, p)| serde_json::json!({"kind": k, "pts": p})).collect::<Vec<_>>(),
    });
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/reference/opencv_raster.py");
    let mut child = std::process::Command::new(&py)
        .arg(script)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write as _;
    child.stdin.take().unwrap().write_all(&serde_json::to_vec(&job).unwrap()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let reply: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let masks = reply["masks"].as_array().unwrap();
    let mut bad = Vec::new();
    for ((kind, pts), want) in shapes.iter().zip(masks) {
        let mut m = Mask::new(w, h);
        if *kind == "fill" {
            m.fill_poly(pts);
        } else {
            m.polyline2(pts);
        }
        let got: Vec<u64> = m.data.iter().enumerate().filter(|(_, v)| **v != 0).map(|(i, _)| i as u64).collect();
        let want: Vec<u64> = want.as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        if got != want {
            let extra = got.iter().filter(|i| !want.contains(i)).count();
            let missing = want.iter().filter(|i| !got.contains(i)).count();
            bad.push(format!("{kind} {pts:?}: {extra} extra, {missing} missing of {}", want.len()));
        }
    }
    assert!(
        bad.is_empty(),
        "OpenCV {} differs on {} of {} shapes:\n{}",
        reply["opencv"],
        bad.len(),
        shapes.len(),
        bad.join("\n")
    );
}
