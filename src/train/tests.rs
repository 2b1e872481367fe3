//! The training loop on a tiny configuration: the loss falls, checkpoints serve, a resumed run is the
//! same run.

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

use crate::model::weights::Prng;
use crate::model::{BatchNormMode, ModelConfig, weights};
use crate::train::data::{SAMPLE_SUFFIX, Sample, load_batch, sample_files, write_sample};
use crate::train::loss::TrajectoryLoss;
use crate::train::targets::{TargetConfig, scene_targets};
use crate::train::trainer::curves_png;
use crate::train::{TrainConfig, Trainer};

/// A scratch directory, removed when the test ends.
struct Scratch(tempfile::TempDir);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        self.0.path()
    }
}

fn tmp(name: &str) -> Scratch {
    Scratch(tempfile::Builder::new().prefix(&format!("drama-train-{name}-")).tempdir().unwrap())
}

/// `n` samples of the dense synthetic scene with random sensors, the expert driving straight at a
/// per-sample speed that the status vector carries (so the network can learn it).
fn samples(dir: &Path, cfg: &ModelConfig, n: usize) -> Vec<Sample> {
    let (scene, _) = crate::pdm::synthetic::dense_scene();
    let scene = Arc::new(scene);
    let tc = TargetConfig::for_model(cfg);
    let mut rng = Prng::new(9);
    let dev = Device::Cpu;
    (0..n)
        .map(|i| {
            let speed = 2.0 + i as f64;
            let expert: Vec<[f64; 3]> = (1..=8).map(|k| [speed * 0.5 * k as f64, 0.0, 0.0]).collect();
            let t = scene_targets(&scene, &expert, &tc);
            let mut r = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.uniform() as f32).collect() };
            let cam = Tensor::from_vec(
                r(3 * cfg.camera_height * cfg.camera_width),
                (3, cfg.camera_height, cfg.camera_width),
                &dev,
            )
            .unwrap();
            let lid =
                Tensor::from_vec(r(cfg.lidar_height * cfg.lidar_width), (1, cfg.lidar_height, cfg.lidar_width), &dev)
                    .unwrap();
            let status = Tensor::new(&[0f32, 1.0, 0.0, 0.0, speed as f32, 0.0, 0.0, 0.0], &dev).unwrap();
            let path = dir.join(format!("s{i:03}{SAMPLE_SUFFIX}"));
            write_sample(&path, &cam, &lid, &status, &t, &tc).unwrap();
            Sample { path, scoring: Some(scene.clone()) }
        })
        .collect()
}

fn config(epochs: usize) -> TrainConfig {
    let mut c = TrainConfig::new(ModelConfig::small("drama").unwrap(), epochs, 2, 5);
    c.optimizer.lr = 1e-3;
    c
}

#[test]
fn sample_files_round_trip_and_are_loss_inputs() {
    let d = tmp("samples");
    let cfg = ModelConfig::small("drama").unwrap();
    let s = samples(&d, &cfg, 3);
    let files = sample_files(&d).unwrap();
    assert_eq!(files, s.iter().map(|x| x.path.clone()).collect::<Vec<_>>());
    let b = load_batch(&[files[0].as_path(), files[2].as_path()], &Device::Cpu).unwrap();
    assert_eq!(b.camera.dims(), &[2, 3, 64, 256]);
    assert_eq!(b.targets.bev_semantic_map.dims(), &[2, 32, 64]);
    assert_eq!(b.targets.trajectory.to_vec3::<f32>().unwrap()[1][7][0], 16.0);
    // The same file is a valid --input and --targets for `drama model loss`.
    let t = crate::train::Targets::load(&files[0], &Device::Cpu).unwrap();
    assert_eq!(t.agent_labels.dims(), &[1, 30]);
    assert!(sample_files(&tmp("empty")).unwrap_err().to_string().contains("drama synth"));
}

#[test]
fn loss_falls_checkpoints_serve_and_resume_is_the_same_run() {
    let data = tmp("data");
    let cfg = ModelConfig::small("drama").unwrap();
    let set = samples(&data, &cfg, 4);

    // Four epochs straight.
    let a = tmp("run-a");
    let mut ta = Trainer::create(config(4), &a, None).unwrap();
    assert!(ta.parameter_count() > 0);
    let mut reports = 0;
    ta.run(&set, &set[..2], |_| reports += 1).unwrap();
    assert_eq!(reports, 4 * 2);
    let m = ta.metrics();
    assert_eq!(m.len(), 4);
    assert!(
        m[3].train[4] < m[0].train[4],
        "training loss falls: {:?}",
        m.iter().map(|e| e.train[4]).collect::<Vec<_>>()
    );
    assert!(m[3].val.unwrap()[4] < m[0].val.unwrap()[4], "validation loss falls");
    assert_eq!(m[0].val_scored, 2);
    assert!(m[0].val_pdms.is_some_and(|p| (0.0..=1.0).contains(&p)));
    assert!(m[1].lr < m[0].lr, "cosine schedule per epoch");
    for f in [
        "config.json",
        "model.safetensors",
        "model-config.json",
        "optimizer.safetensors",
        "state.json",
        "metrics.csv",
        "metrics.json",
        "curves.png",
    ] {
        assert!(a.join(f).is_file(), "{f}");
    }
    assert_eq!(std::fs::read_to_string(a.join("metrics.csv")).unwrap().lines().count(), 5);

    // The checkpoint serves: loaded for inference (BatchNorm folded from the updated running
    // statistics), it gives what the trained network gives in inference mode.
    let b = load_batch(&[set[0].path.as_path(), set[1].path.as_path()], &Device::Cpu).unwrap();
    let live = ta.model().forward_t(&b.camera, &b.lidar, &b.status, false).unwrap();
    let served = weights::load(&cfg, a.join("model.safetensors"), &Device::Cpu).unwrap().model;
    let out = served.forward(&b.camera, &b.lidar, &b.status).unwrap();
    let diff = crate::model::layers::max_abs_diff(&live.trajectory, &out.trajectory).unwrap();
    assert!(diff < 1e-4, "{diff}");
    // BatchNorm's running statistics moved away from their initial values.
    let w = weights::read_tensors(a.join("model.safetensors")).unwrap();
    let rm =
        w["_backbone.image_encoder.bn1.running_mean"].abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(rm > 0.0);
    let init = weights::init(&cfg, 5).unwrap();
    let unfolded = weights::model_from_tensors(&cfg, &init, BatchNormMode::Unfolded, &Device::Cpu).unwrap();
    let before = unfolded.forward_t(&b.camera, &b.lidar, &b.status, false).unwrap();
    assert!(crate::model::layers::max_abs_diff(&before.trajectory, &out.trajectory).unwrap() > 1e-3, "weights changed");

    // Two epochs, then a resume to four: the same weights and the same figures.
    let r = tmp("run-b");
    let mut tb = Trainer::create(config(2), &r, None).unwrap();
    tb.run(&set, &set[..2], |_| {}).unwrap();
    assert!(Trainer::create(config(2), &r, None).is_err(), "a run directory is not overwritten");
    drop(tb);
    let mut tc = Trainer::resume(&r, Some(4)).unwrap();
    tc.run(&set, &set[..2], |_| {}).unwrap();
    let wa = weights::read_tensors(a.join("model.safetensors")).unwrap();
    let wb = weights::read_tensors(r.join("model.safetensors")).unwrap();
    let mut worst = 0f32;
    for (k, t) in &wa {
        worst = worst.max(crate::model::layers::max_abs_diff(t, &wb[k]).unwrap());
    }
    assert!(worst <= 1e-6, "resumed run differs by {worst}");
    for (x, y) in ta.metrics().iter().zip(tc.metrics()) {
        assert!((x.train[4] - y.train[4]).abs() <= 1e-5 * x.train[4].abs().max(1.0), "{x:?} vs {y:?}");
    }
    let png = curves_png(tc.metrics()).unwrap();
    assert!(tiny_skia::Pixmap::decode_png(&png).is_ok());
    let _ = DType::F32;
}

/// Frozen trunks: the fused features equal the full network's path, a run moves only the decoder side
/// (trunks, fusion, FPN, BEV semantic head and their BatchNorm statistics stay bit for bit), the
/// decoder's loss falls, and the resumed run keeps the same trainable set.
#[test]
fn frozen_trunks_train_the_decoder_side_alone() {
    let data = tmp("frozen-data");
    let cfg = ModelConfig::small("drama").unwrap();
    let set = samples(&data, &cfg, 4);

    // The split forward is the forward: fused feature, then the decoder side, in eval mode.
    let init = weights::init(&cfg, 5).unwrap();
    let model = weights::model_from_tensors(&cfg, &init, BatchNormMode::Unfolded, &Device::Cpu).unwrap();
    let b = load_batch(&[set[0].path.as_path(), set[1].path.as_path()], &Device::Cpu).unwrap();
    let whole = model.forward(&b.camera, &b.lidar, &b.status).unwrap();
    let fused = model.forward_fused(&b.camera, &b.lidar).unwrap();
    let (traj, states, logits) = model.forward_from_fused(&fused, &b.status, false).unwrap();
    for (x, y) in [(&whole.trajectory, &traj), (&whole.agent_states, &states), (&whole.agent_labels, &logits)] {
        assert_eq!(crate::model::layers::max_abs_diff(x, y).unwrap(), 0.0);
    }
    assert!(model.forward_from_fused(&b.camera, &b.status, false).is_err(), "a camera tensor is no fused feature");

    let mut c = config(4);
    c.freeze_trunks = true;
    c.optimizer.lr = 3e-3;
    // The run differentiates the risk-averse x quantile; the reported terms stay NAVSIM's L1.
    c.x_quantile = 0.3;
    for (q, loss, why) in [(1.0, TrajectoryLoss::L1, "quantile"), (0.3, TrajectoryLoss::L2, "L1")] {
        let bad = TrainConfig { x_quantile: q, trajectory_loss: loss, ..c.clone() };
        let err = Trainer::create(bad, &tmp("bad-quantile"), None).err().expect("refused");
        assert!(err.to_string().contains(why), "{err}");
    }
    let dir = tmp("frozen-run");
    let mut t = Trainer::create(c.clone(), &dir, None).unwrap();
    let mut full = config(4);
    full.freeze_trunks = false;
    let all = Trainer::create(full, &tmp("frozen-full"), None).unwrap().parameter_count();
    assert!(t.parameter_count() < all / 2, "{} of {all} parameters train", t.parameter_count());
    t.run(&set, &set[..2], |_| {}).unwrap();
    let m = t.metrics();
    assert!(
        m[3].train[0] < m[0].train[0],
        "trajectory loss falls: {:?}",
        m.iter().map(|e| e.train[0]).collect::<Vec<_>>()
    );
    assert_eq!(m[0].train[3], 0.0, "the BEV semantic term is left out");
    assert!(m[0].val.unwrap()[3] > 0.0, "validation still reports it");

    let after = weights::read_tensors(dir.join("model.safetensors")).unwrap();
    let (mut fixed, mut moved) = (0, 0);
    for (k, v) in &after {
        let d = crate::model::layers::max_abs_diff(v, &init[k]).unwrap();
        if super::trainer::is_frozen_side(k) {
            assert_eq!(d, 0.0, "{k} is frozen");
            fixed += 1;
        } else if d > 0.0 {
            moved += 1;
        }
    }
    assert!(fixed > 0 && moved > 0, "{fixed} fixed, {moved} moved");
    let trained = t.parameter_count();
    drop(t);

    // A fresh decoder side on those trunks: the trunks from the file, the rest as the seed makes it. At
    // lr 0 an epoch changes nothing, so the saved weights show what the run started from.
    let mut reseeded = TrainConfig { seed_decoder: true, seed: 77, epochs: 1, ..c.clone() };
    reseeded.optimizer.lr = 0.0;
    let err = Trainer::create(reseeded.clone(), &tmp("seed-decoder-alone"), None).err().expect("refused");
    assert!(err.to_string().contains("--init"), "{err}");
    let fresh_dir = tmp("seed-decoder");
    let mut fresh = Trainer::create(reseeded, &fresh_dir, Some(&dir.join("model.safetensors"))).unwrap();
    fresh.run(&set[..2], &[], |_| {}).unwrap();
    let seeded = weights::init(&c.model, 77).unwrap();
    let (mut from_file, mut from_seed) = (0, 0);
    for (k, v) in &weights::read_tensors(fresh_dir.join("model.safetensors")).unwrap() {
        let frozen_side = super::trainer::is_frozen_side(k);
        let want = if frozen_side { &after[k] } else { &seeded[k] };
        assert_eq!(crate::model::layers::max_abs_diff(v, want).unwrap(), 0.0, "{k}");
        *(if frozen_side { &mut from_file } else { &mut from_seed }) += 1;
    }
    assert!(from_file > 0 && from_seed > 0, "{from_file} from the file, {from_seed} seeded");
    let resumed = Trainer::resume(&dir, Some(5)).unwrap();
    assert!(resumed.config().freeze_trunks);
    assert_eq!(resumed.config().x_quantile, 0.3);
    assert_eq!(resumed.parameter_count(), trained);
}

#[test]
fn acceleration_dropout_zeroes_only_the_acceleration_of_some_rows_and_replays() {
    use crate::model::rng;
    use crate::train::trainer::{check_accel_dropout, mask_acceleration};
    let rows = 2000;
    let v: Vec<f32> = (0..rows * 8).map(|i| 1.0 + (i % 97) as f32 * 0.25).collect();
    let status = Tensor::from_vec(v.clone(), (rows, 8), &Device::Cpu).unwrap();
    // p = 0 draws nothing and changes nothing.
    rng::seed(7);
    let before = rng::state();
    let same = mask_acceleration(&status, 0.0).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!((same, rng::state()), (v.clone(), before));

    rng::seed(7);
    let a = mask_acceleration(&status, 0.3).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut masked = 0;
    for r in 0..rows {
        let (got, want) = (&a[r * 8..r * 8 + 8], &v[r * 8..r * 8 + 8]);
        assert_eq!(got[..6], want[..6], "row {r}: command and velocity are kept");
        if got[6..] == [0.0, 0.0] {
            masked += 1;
        } else {
            assert_eq!(got[6..], want[6..], "row {r}: the acceleration is kept or zeroed whole");
        }
    }
    // 600 expected; 5 standard deviations is about ±100.
    assert!((500..700).contains(&masked), "{masked} of {rows} rows masked at p = 0.3");
    rng::seed(7);
    let b = mask_acceleration(&status, 0.3).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a, b, "the same generator state gives the same masks");

    for bad in [-0.1, 1.0, f64::NAN] {
        assert!(check_accel_dropout(bad, 8).is_err(), "{bad} refused");
    }
    assert!(check_accel_dropout(0.3, 5).is_err(), "a status without NAVSIM's layout is refused");
    assert!(check_accel_dropout(0.0, 5).is_ok() && check_accel_dropout(0.5, 8).is_ok());

    let mut c = config(1);
    c.accel_dropout = 1.0;
    let err = Trainer::create(c.clone(), &tmp("bad-accel"), None).err().expect("refused");
    assert!(err.to_string().contains("acceleration dropout"), "{err}");

    // The rate is part of the run: recorded in config.json and kept by a resume.
    c.accel_dropout = 0.5;
    let data = tmp("accel-data");
    let set = samples(&data, &c.model, 2);
    let dir = tmp("accel-run");
    Trainer::create(c, &dir, None).unwrap().run(&set, &[], |_| {}).unwrap();
    assert_eq!(Trainer::resume(&dir, Some(2)).unwrap().config().accel_dropout, 0.5);
}
