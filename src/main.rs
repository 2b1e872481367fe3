//! The `drama` command line: `serve`, `plan`, and the offline tools.

use std::{path::PathBuf, process::ExitCode};

use clap::{Parser, Subcommand};
use drama::{
    api::{json, pb},
    config::ServeConfig,
    planner::Planners,
    serve::{self, CallContext, Service},
};

/// `println!` for the command's output: a closed pipe (`drama plan ... | head`) ends the command quietly, as a
/// Unix filter does, instead of panicking; any other write error is the command's error.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        if let Err(e) = writeln!(std::io::stdout().lock(), $($arg)*) {
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                std::process::exit(0);
            }
            return Err(e.into());
        }
    }};
}

#[derive(Parser)]
#[command(name = "drama", version, about = "DRAMA planning service: NAVSIM planners over gRPC and REST")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Where `plan` and `render` take their scene from, and who plans it.
#[derive(clap::Args)]
struct SceneSource {
    /// The request file (proto3 JSON of drama.v1.PlanRequest).
    #[arg(long, required_unless_present = "navsim_case", conflicts_with = "navsim_case")]
    request: Option<PathBuf>,
    /// A NAVSIM case file (tests/data/pdms/SCHEMA.md); it has no sensors, so only pdm-closed plans it.
    #[arg(long)]
    navsim_case: Option<PathBuf>,
    /// Planner to use, overriding the request's options.planner.
    #[arg(long)]
    planner: Option<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the gRPC and REST servers until SIGINT/SIGTERM.
    Serve(ServeConfig),
    /// Run one REST-style JSON request (`POST /v1/plan` body) offline and print the JSON response; or, with
    /// `--navsim-case`, run PDM-Closed on a NAVSIM case file and print its poses and chosen proposal.
    Plan {
        #[command(flatten)]
        scene: SceneSource,
        #[command(flatten)]
        cfg: ServeConfig,
    },
    /// Draw a scene and its plan from above as a PNG: a REST-style request is planned (and scored with
    /// `--score`) as `POST /v1/render` does, and the response without the picture is printed; a NAVSIM case file
    /// is drawn with its `trajectory` (or PDM-Closed's plan with `--planner pdm-closed`), scored, and its
    /// sub-scores printed.
    Render {
        #[command(flatten)]
        scene: SceneSource,
        /// Score the plan too (sets options.score; the request needs scene.scoring). A case is always scored.
        #[arg(long)]
        score: bool,
        /// Where to write the PNG.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        cfg: ServeConfig,
    },
    /// Drive a running server with load over gRPC or HTTP and print a JSON report.
    Loadgen {
        /// The request to send (proto3 JSON of drama.v1.PlanRequest); default: an ego-status-only scene.
        #[arg(long)]
        request: Option<PathBuf>,
        /// Planner to ask for, overriding the request's options.planner.
        #[arg(long)]
        planner: Option<String>,
        #[command(flatten)]
        load: drama::cli::loadgen::LoadConfig,
    },
    /// Score a NAVSIM case file's `trajectory` with the PDM Score and print the sub-scores as JSON (PDM-Closed
    /// supplies the reference when the file has none). Given several files, print each one's scores and their
    /// average as NAVSIM's benchmark averages them. `--metric epdms` scores the files as one navtest batch
    /// with NAVSIM v2's Extended PDM Score (adjacent frames found from `log_name` and `start_time_s`) and
    /// always prints the batch shape.
    Score {
        /// The case file(s) (tests/data/pdms/SCHEMA.md, EPDMS.md); `expected` and `debug` are ignored.
        #[arg(long, num_args = 1.., required = true)]
        navsim_case: Vec<PathBuf>,
        /// `pdms` (NAVSIM v1's PDM Score) or `epdms` (NAVSIM v2's Extended PDM Score).
        #[arg(long, default_value = "pdms", value_parser = ["pdms", "epdms"])]
        metric: String,
        /// The NAVSIM v2 release whose EPDMS aggregation to reproduce: `2.2` or `2.1.2` (only with epdms).
        #[arg(long, default_value = "2.2", value_parser = ["2.2", "2.1.2"])]
        navsim_version: String,
        /// Add the simulated states and per-step flags of the proposals.
        #[arg(long)]
        debug: bool,
    },
    /// Build the network's input tensors for a REST-style request file, as the server does.
    Features {
        /// The request file (proto3 JSON of drama.v1.PlanRequest).
        #[arg(long)]
        request: PathBuf,
        /// Where to write `camera_feature`, `lidar_feature` and `status_feature` (safetensors).
        #[arg(long)]
        output: PathBuf,
        /// Also write the stitched camera and the LiDAR raster as PNGs into this folder.
        #[arg(long)]
        png: Option<PathBuf>,
        /// Keep NAVSIM's ground-plane LiDAR channel (2 channels).
        #[arg(long)]
        lidar_ground_plane: bool,
    },
    /// Synthetic scenes. With `--count N --seed S`: a data set of N procedural scenes (roads, curves,
    /// junctions, traffic) with sensors rendered from the scene, written to the directory `--out` as requests,
    /// training samples (features + targets) and index.json. With `--case FILE`: that NAVSIM case's scene with
    /// rendered sensors, as one request. With `--texture`: the load-test request (street-like textures unrelated
    /// to the scene), as examples/plan_request.json is made.
    Synth {
        /// The request file, or with --count the directory.
        #[arg(long)]
        out: PathBuf,
        /// Number of procedural scenes to write (a data set).
        #[arg(long, conflicts_with_all = ["case", "texture"])]
        count: Option<usize>,
        /// The data set's split seed (scenes of different seeds never coincide).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// NAVSIM case file supplying the ego state and the scoring part.
        #[arg(long)]
        case: Option<PathBuf>,
        /// Planner to put in options.planner (empty = the server's default).
        #[arg(long, default_value = "")]
        planner: String,
        /// Texture frames unrelated to the scene instead of rendered sensors (load tests).
        #[arg(long)]
        texture: bool,
        /// With --texture: realistic ~1 MB JPEGs and 100k points instead of the compact bundle.
        #[arg(long)]
        full_size: bool,
        /// JPEG quality of rendered cameras.
        #[arg(long, default_value_t = 85)]
        jpeg_quality: u8,
    },
    /// Plan every scene of a directory (`*.request.json`, as `drama synth --count` writes them) with one planner,
    /// score each with NAVSIM's PDM Score, and print NAVSIM's table (mean NC, DAC, EP, TTC, C, PDMS).
    Eval {
        /// Planner (empty: the default, the model when one is loaded, as `drama serve` does).
        #[arg(long, default_value = "")]
        planner: String,
        /// Directory of requests with a scoring part.
        #[arg(long)]
        data: PathBuf,
        /// Print one JSON object (`scenes`, `nc`, `dac`, `ep`, `ttc`, `comfort`, `pdms`) instead of the table.
        #[arg(long)]
        json: bool,
        /// Also write each scene's status, plan and sub-scores to this JSON file.
        #[arg(long)]
        per_scene: Option<PathBuf>,
        #[command(flatten)]
        cfg: ServeConfig,
    },
    /// Train a network on sample files written by `drama synth --count` (TransFuser's loss, AdamW with the
    /// cosine schedule), validating after each epoch; checkpoints, metrics and a plot go to the run directory.
    Train(TrainCli),
    /// The network: `info`, `init`, `run`, `loss`.
    Model {
        #[command(subcommand)]
        what: ModelCommand,
    },
    /// Benchmarks: `features`, `pdm`, `model`.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Probe a running server: GET the URL, exit 0 on HTTP 200 (the container's HEALTHCHECK).
    Healthcheck {
        /// The URL to GET: http or https (default: /readyz on 127.0.0.1:8080, https when DRAMA_TLS_CERT is set).
        #[arg(long)]
        url: Option<String>,
        /// Give up after this many ms.
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
        /// https: the server's certificate, which the probe pins (the service's own --tls-cert).
        #[arg(long, env = "DRAMA_TLS_CERT")]
        tls_cert: Option<PathBuf>,
        /// https: check the server against this CA bundle instead of pinning its certificate.
        #[arg(long, env = "DRAMA_HEALTHCHECK_CA")]
        ca: Option<PathBuf>,
        /// https with mutual TLS: the probe's client certificate (PEM).
        #[arg(long, env = "DRAMA_HEALTHCHECK_CERT", requires = "key")]
        cert: Option<PathBuf>,
        /// The key of --cert (PEM).
        #[arg(long, env = "DRAMA_HEALTHCHECK_KEY", requires = "cert")]
        key: Option<PathBuf>,
    },
}

fn plan_case(case: &std::path::Path, planner: Option<&str>) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        planner == Some("pdm-closed"),
        "--navsim-case runs the pdm-closed planner: pass --planner pdm-closed (other planners take --request)"
    );
    // only planned, so the case needs no `trajectory`
    let scene = drama::pdm::case::load_case(case).map_err(|e| anyhow::anyhow!("{}: {e}", case.display()))?.scene;
    match drama::pdm::closed::plan(&scene) {
        Ok(p) => {
            out!("{}", serde_json::to_string_pretty(&p)?);
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => print_error(serve::service::score::error(e)),
    }
}

fn score_case(case: &std::path::Path, debug: bool) -> anyhow::Result<ExitCode> {
    let (scene, trajectory) = drama::pdm::case::load(case).map_err(|e| anyhow::anyhow!("{}: {e}", case.display()))?;
    match drama::pdm::score(&scene, &trajectory) {
        Ok(r) => {
            let v = if debug { r.to_debug_json() } else { r.to_json() };
            out!("{}", serde_json::to_string_pretty(&v)?);
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => print_error(serve::service::score::error(e)),
    }
}

fn score_cases(cases: &[PathBuf]) -> anyhow::Result<ExitCode> {
    let mut per_scene = serde_json::Map::new();
    let mut results = Vec::with_capacity(cases.len());
    for case in cases {
        let entry = match drama::pdm::case::load(case) {
            Ok((scene, trajectory)) => {
                let result = drama::pdm::score(&scene, &trajectory);
                let entry = match &result {
                    Ok(r) => r.to_json(),
                    Err(e) => serde_json::json!({ "error": e.to_string() }),
                };
                results.push(result);
                entry
            }
            Err(e) => serde_json::json!({ "error": e.to_string() }),
        };
        per_scene.insert(case.display().to_string(), entry);
    }
    let scored = results.iter().filter(|r| r.is_ok()).count();
    let out = serde_json::json!({
        "scenes": cases.len(),
        "scored": scored,
        "average": drama::pdm::average(&results).map(|a| a.to_json()),
        "per_scene": per_scene,
    });
    out!("{}", serde_json::to_string_pretty(&out)?);
    Ok(if scored == cases.len() { ExitCode::SUCCESS } else { ExitCode::from(2) })
}

fn score_epdms_cases(cases: &[PathBuf], version: &str, debug: bool) -> anyhow::Result<ExitCode> {
    use drama::pdm::epdms;
    let version = epdms::NavsimVersion::from_name(version)
        .ok_or_else(|| anyhow::anyhow!("--navsim-version: unknown NAVSIM release {version}"))?;
    let loaded: Vec<Result<_, String>> =
        cases.iter().map(|c| drama::pdm::case::load(c).map_err(|e| e.to_string())).collect();
    let frames: Vec<Result<epdms::FrameScore, String>> = loaded
        .iter()
        .map(|l| {
            let (scene, plan) = l.as_ref().map_err(Clone::clone)?;
            epdms::score_frame(scene, plan, version).map_err(|e| e.to_string())
        })
        .collect();
    let scored: Vec<Result<epdms::FrameScore, drama::pdm::PdmError>> =
        frames.iter().map(|f| f.clone().map_err(drama::pdm::PdmError::NoRoute)).collect();
    let results = epdms::finish_batch(&scored);
    let mut per_scene = serde_json::Map::new();
    for ((case, result), frame) in cases.iter().zip(&results).zip(&frames) {
        let entry = match (result, frame) {
            (Ok(r), Ok(f)) => {
                let mut v = r.to_json();
                if debug && let Some(obj) = v.as_object_mut() {
                    let mut d = serde_json::to_value(&f.debug)?;
                    if let Some(d) = d.as_object_mut() {
                        d.insert("prediction_states_10hz".into(), serde_json::to_value(&f.simulated_states)?);
                    }
                    obj.insert("debug".into(), d);
                }
                v
            }
            (_, Err(e)) => serde_json::json!({ "error": e }),
            (Err(e), _) => serde_json::json!({ "error": e.to_string() }),
        };
        per_scene.insert(case.display().to_string(), entry);
    }
    let n_ok = results.iter().filter(|r| r.is_ok()).count();
    let out = serde_json::json!({
        "metric": "epdms",
        "navsim_version": version.name(),
        "scenes": cases.len(),
        "scored": n_ok,
        "average": epdms::average(&results).map(|a| a.to_json()),
        "per_scene": per_scene,
    });
    out!("{}", serde_json::to_string_pretty(&out)?);
    Ok(if n_ok == cases.len() { ExitCode::SUCCESS } else { ExitCode::from(2) })
}

fn print_error(e: serve::ServiceError) -> anyhow::Result<ExitCode> {
    let body = pb::ErrorResponse { error: Some(e.to_pb()), request_id: String::new() };
    out!("{}", serde_json::to_string_pretty(&body)?);
    Ok(ExitCode::from(2))
}

#[derive(Subcommand)]
enum ModelCommand {
    /// Print the variant's exact parameter count, FLOPs and config as JSON.
    Info {
        /// transfuser, t-msc, t-mf, t-fsd, t-mt, drama, drama-msc.
        #[arg(long, default_value = "drama")]
        variant: String,
    },
    /// Write the seeded initialisation (official tensor names) to a safetensors file.
    Init {
        #[arg(long, default_value = "drama")]
        variant: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Run the network on feature tensors (`camera_feature`, `lidar_feature`, `status_feature`) and write
    /// `trajectory`, `agent_states`, `agent_labels`, `bev_semantic_map`.
    Run {
        #[command(flatten)]
        model: ModelSource,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
        /// Trunk precision (`fp32`, `bf16`).
        #[arg(long, env = "DRAMA_PRECISION", default_value = "fp32")]
        precision: drama::model::Precision,
        /// Trunk convolution implementation (`nhwc`, `candle`).
        #[arg(long, env = "DRAMA_CONV_BACKEND", default_value = "nhwc")]
        conv_backend: drama::model::ConvBackend,
    },
    /// Run the network in inference mode on feature tensors and print TransFuser's loss terms against
    /// targets (`trajectory`, `agent_states`, `agent_labels`, `bev_semantic_map`) as JSON.
    Loss {
        #[command(flatten)]
        model: ModelSource,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        targets: PathBuf,
        /// Trunk convolution implementation (`nhwc`, `candle`).
        #[arg(long, env = "DRAMA_CONV_BACKEND", default_value = "nhwc")]
        conv_backend: drama::model::ConvBackend,
    },
}

/// `drama train`'s options.
#[derive(clap::Args)]
struct TrainCli {
    /// Directory of training samples (`*.sample.safetensors`, with `*.request.json` beside them).
    #[arg(long)]
    data: PathBuf,
    /// Directory of validation samples (loss and PDMS after each epoch).
    #[arg(long)]
    val: Option<PathBuf>,
    /// The run directory (created; with --resume, the run to continue).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out after its last finished epoch (its config is kept; --epochs may raise it).
    #[arg(long)]
    resume: bool,
    /// Variant (transfuser, t-mf, t-fsd, t-mt, drama, ...) at full size, unless --model-config is given.
    #[arg(long, default_value = "drama")]
    variant: String,
    /// A model config JSON (as `drama model info` prints under `config`, or a run's model-config.json).
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// Epochs in all.
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    /// Samples per step.
    #[arg(long, default_value_t = 8)]
    batch_size: usize,
    /// At most this many steps per epoch.
    #[arg(long)]
    steps_per_epoch: Option<usize>,
    /// AdamW learning rate at epoch 0.
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// AdamW decoupled weight decay.
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// The cosine schedule's T_max, in epochs.
    #[arg(long, default_value_t = 128)]
    t_max: usize,
    /// Seed of the initialisation, the sample order and the dropout / FSD masks.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Initial weights (official names) instead of the seeded initialisation.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Feature state dropout: the probability of masking each BEV token, instead of the config's.
    #[arg(long)]
    bev_dropout: Option<f32>,
    /// Feature state dropout: the probability of masking the status token, instead of the config's.
    #[arg(long)]
    status_dropout: Option<f32>,
    /// Train only the decoder side (decoder, embeddings, trajectory and agent heads) on fused features
    /// that the frozen trunks compute once per sample; needs --init to mean anything.
    #[arg(long)]
    freeze_trunks: bool,
    /// With --init: take only the trunks, fusion, FPN and BEV semantic head from it and start the decoder
    /// side from the seeded initialisation (--seed).
    #[arg(long, requires = "init")]
    seed_decoder: bool,
    /// What the trajectory term of the objective measures: l1 (NAVSIM's) or l2 (squared error); the
    /// reported terms are NAVSIM's either way.
    #[arg(long, value_enum, default_value = "l1")]
    trajectory_loss: drama::train::loss::TrajectoryLoss,
    /// The quantile of the expert's `x` the trajectory term aims at, in (0, 1): 0.5 is NAVSIM's L1; below
    /// it a plan ahead of the expert costs more than one behind it (pinball loss on `x`; needs l1).
    #[arg(long, default_value_t = 0.5)]
    x_quantile: f64,
    /// The probability, per training sample and step, of zeroing the status's acceleration, so the
    /// decoder learns to brake and turn from the sensors where the status does not say it (0: never).
    #[arg(long, default_value_t = 0.0)]
    accel_dropout: f64,
    /// Loss weights `trajectory,agent_class,agent_box,bev_semantic` (official: 10,10,1,10). With
    /// --freeze-trunks the BEV semantic term is left out whatever its weight.
    #[arg(long, default_value = "10,10,1,10")]
    loss_weights: drama::train::LossWeights,
    /// No progress line on stderr.
    #[arg(long)]
    quiet: bool,
}

/// Which network, with which weights.
#[derive(clap::Args)]
struct ModelSource {
    #[arg(long, default_value = "drama")]
    variant: String,
    /// A model config JSON (as `drama model info` prints under `config`, or a training run's model-config.json)
    /// instead of the variant's full-size one.
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// Safetensors or PyTorch/Lightning checkpoint; default: the seeded initialisation (seed 0).
    #[arg(long)]
    weights: Option<PathBuf>,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The bird's-eye picture of a dense scene with ~100k LiDAR points and the camera strip: drawing and PNG
    /// encoding, ms per picture.
    Render {
        /// Timed iterations (after one warm-up).
        #[arg(long, default_value_t = 20)]
        iterations: usize,
    },
    /// Decode + stitch + resize + LiDAR raster of three 1920x1080 JPEGs and ~100k points, ms per scene.
    Features {
        /// Timed iterations (after one warm-up).
        #[arg(long, default_value_t = 20)]
        iterations: usize,
        /// Time the sensors of this request file (proto3 JSON of drama.v1.PlanRequest) instead of the built-in
        /// benchmark scene.
        #[arg(long)]
        request: Option<PathBuf>,
    },
    /// PDM scoring (two proposals), EPDMS per scene (human filter included) and as one batch, and PDM-Closed
    /// plans per second on one thread: the NAVSIM cases and a dense scene (100 agents, 200 polygons).
    Pdm {
        /// Folder holding `cases/`, `pdm-closed-cases/` and `epdms-cases/`.
        #[arg(long, default_value = "tests/data/pdms")]
        cases: PathBuf,
        /// Timed iterations per scene.
        #[arg(long, default_value_t = 40)]
        iterations: usize,
    },
    /// The two ResNet34 trunks alone (no fusion), on given inputs: ms per sample per setting, and the first
    /// setting's outputs written for checking another runtime against (benches/peer_onnxruntime.py).
    Trunks {
        #[command(flatten)]
        model: ModelSource,
        /// Safetensors with `camera_feature` and `lidar_feature`.
        #[arg(long)]
        input: PathBuf,
        /// Where to write `image_features` and `lidar_features` of the first setting.
        #[arg(long)]
        output: Option<PathBuf>,
        #[arg(long, default_value_t = 5)]
        iterations: usize,
        /// Trunk convolution implementations, comma-separated (`nhwc`, `candle`).
        #[arg(long, value_delimiter = ',', default_value = "nhwc")]
        conv_backends: Vec<drama::model::ConvBackend>,
        /// Precisions of the NHWC path, comma-separated (`fp32`, `bf16`).
        #[arg(long, value_delimiter = ',', default_value = "fp32,bf16")]
        precisions: Vec<drama::model::Precision>,
    },
    /// The block GEMM kernels alone on one thread (every kernel this CPU runs): GFLOP/s per shape.
    Kernels {
        /// Blocks per shape and kernel (the portable kernels run a fiftieth of them).
        #[arg(long, default_value_t = 2000)]
        iterations: usize,
    },
    /// The network's forward pass per variant and batch size: ms per sample and achieved GFLOP/s.
    Model {
        /// Variants, comma-separated (default `drama,transfuser` unless `--model-config` is given).
        #[arg(long, value_delimiter = ',')]
        variants: Vec<String>,
        /// Model configuration files (as `models/drama-mini.json`), comma-separated, benchmarked after the
        /// variants under their file names.
        #[arg(long, value_delimiter = ',')]
        model_config: Vec<PathBuf>,
        /// Batch sizes, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8")]
        batch_sizes: Vec<usize>,
        /// Timed iterations (after one warm-up).
        #[arg(long, default_value_t = 3)]
        iterations: usize,
        /// Trunk convolution implementations to compare, comma-separated (`nhwc`, `candle`).
        #[arg(long, value_delimiter = ',', default_value = "candle,nhwc")]
        conv_backends: Vec<drama::model::ConvBackend>,
        /// Precisions of the NHWC path, comma-separated (`fp32`, `bf16`).
        #[arg(long, value_delimiter = ',', default_value = "fp32,bf16")]
        precisions: Vec<drama::model::Precision>,
    },
}

#[allow(clippy::too_many_arguments)]
fn synth(
    out: PathBuf,
    count: Option<usize>,
    seed: u64,
    case: Option<PathBuf>,
    planner: &str,
    texture: bool,
    full_size: bool,
    jpeg_quality: u8,
) -> anyhow::Result<ExitCode> {
    use drama::cli::synth as cli;
    if let Some(n) = count {
        let opts = cli::DatasetOptions { count: n, seed, jpeg_quality };
        out!("{}", serde_json::to_string_pretty(&cli::dataset(&opts, &out)?)?);
        return Ok(ExitCode::SUCCESS);
    }
    let req = match (&case, texture) {
        (Some(c), false) => cli::rendered_case_request(c, jpeg_quality, planner)?,
        (None, false) => anyhow::bail!("pass --count N (a data set), --case FILE (a NAVSIM case) or --texture"),
        (_, true) => {
            let opts = if full_size { cli::SynthOptions::benchmark() } else { cli::SynthOptions::compact() };
            cli::plan_request(&opts, case.as_deref(), planner)?
        }
    };
    std::fs::write(&out, serde_json::to_string_pretty(&req)?)?;
    eprintln!("wrote {} ({} bytes)", out.display(), std::fs::metadata(&out)?.len());
    Ok(ExitCode::SUCCESS)
}

fn eval(
    planner: &str,
    data: &std::path::Path,
    json: bool,
    per_scene: Option<PathBuf>,
    cfg: &ServeConfig,
) -> anyhow::Result<ExitCode> {
    use drama::cli::eval as cli;
    let (name, table, rows) = cli::evaluate(cfg, planner, data)?;
    if let Some(p) = per_scene {
        let v: Vec<serde_json::Value> = rows.iter().map(|r| r.to_json()).collect();
        std::fs::write(&p, serde_json::to_vec_pretty(&v)?)?;
    }
    if json {
        out!("{}", serde_json::to_string(&table)?);
    } else {
        out!("{}", cli::format_table(&name, &table));
    }
    Ok(ExitCode::SUCCESS)
}

fn train(t: TrainCli) -> anyhow::Result<ExitCode> {
    use drama::cli::train as cli;
    let model = cli::model_config(&t.variant, t.model_config.as_deref())?;
    let model = cli::with_fsd_rates(model, t.bev_dropout, t.status_dropout)?;
    let mut config = drama::train::TrainConfig::new(model, t.epochs, t.batch_size, t.seed);
    config.steps_per_epoch = t.steps_per_epoch;
    config.optimizer.lr = t.lr;
    config.optimizer.weight_decay = t.weight_decay;
    config.t_max = t.t_max;
    config.freeze_trunks = t.freeze_trunks;
    config.seed_decoder = t.seed_decoder;
    config.trajectory_loss = t.trajectory_loss;
    config.x_quantile = t.x_quantile;
    config.accel_dropout = t.accel_dropout;
    config.loss_weights = t.loss_weights;
    let args = cli::TrainArgs {
        out: t.out,
        resume: t.resume,
        data: t.data,
        val: t.val,
        config,
        init: t.init,
        progress: !t.quiet,
    };
    out!("{}", serde_json::to_string_pretty(&cli::run(&args)?)?);
    Ok(ExitCode::SUCCESS)
}

fn model(what: ModelCommand) -> anyhow::Result<ExitCode> {
    use drama::cli::model as cli;
    let out = match what {
        ModelCommand::Info { variant } => cli::info(&variant)?,
        ModelCommand::Init { variant, out, seed } => cli::init(&variant, seed, &out)?,
        ModelCommand::Run { model, input, output, precision, conv_backend } => {
            let cfg = drama::cli::train::model_config(&model.variant, model.model_config.as_deref())?;
            cli::run_with_config(&cfg, model.weights.as_deref(), &input, &output, conv_backend, precision)?
        }
        ModelCommand::Loss { model, input, targets, conv_backend } => {
            let cfg = drama::cli::train::model_config(&model.variant, model.model_config.as_deref())?;
            cli::loss_with_config(&cfg, model.weights.as_deref(), &input, &targets, conv_backend)?
        }
    };
    out!("{}", serde_json::to_string_pretty(&out)?);
    Ok(ExitCode::SUCCESS)
}

fn features(request: PathBuf, output: PathBuf, png: Option<PathBuf>, ground: bool) -> anyhow::Result<ExitCode> {
    use drama::{
        api::{Limits, convert},
        features::{FeatureBuilder, FeatureConfig, export},
        planner::PlannerNeeds,
    };
    let body = std::fs::read(&request).map_err(|e| anyhow::anyhow!("{}: {e}", request.display()))?;
    let parsed = json::parse::<pb::PlanRequest>(&body).map_err(|v| vec![v]).and_then(|req| {
        let allow_missing = req.options.as_ref().is_some_and(|o| o.allow_missing_cameras);
        let needs = PlannerNeeds { sensors: true, scoring: false, lidar_ground_plane: ground };
        let valid = convert::plan_request(req, &Limits::default(), |n| Ok((n.to_string(), needs)))?;
        let cfg =
            FeatureConfig { lidar_ground_plane: ground, allow_missing_cameras: allow_missing, ..Default::default() };
        FeatureBuilder::new(cfg).build(&valid.sensors).map_err(|v| v.into_iter().map(|f| f.prefixed("scene")).collect())
    });
    let feats = match parsed {
        Ok(f) => f,
        Err(violations) => return print_error(serve::ServiceError::InvalidArgument(violations)),
    };
    export::write_safetensors(&[&feats], &output)?;
    let mut written = vec![output.display().to_string()];
    if let Some(dir) = png {
        std::fs::create_dir_all(&dir)?;
        written.extend(export::write_pngs(&feats, &dir)?.iter().map(|p| p.display().to_string()));
    }
    let t = feats.timings;
    out!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "written": written,
            "lidar_channels": feats.lidar_channels,
            "status_feature": feats.status,
            "degraded": feats.degraded,
            "ms": {"decode": t.decode.as_secs_f64() * 1e3, "stitch_resize": t.stitch_resize.as_secs_f64() * 1e3,
                   "lidar": t.lidar.as_secs_f64() * 1e3, "total": t.total.as_secs_f64() * 1e3},
        }))?
    );
    Ok(ExitCode::SUCCESS)
}

fn bench(what: BenchCommand) -> anyhow::Result<ExitCode> {
    let report = match what {
        BenchCommand::Render { iterations } => drama::cli::bench::render::run(iterations)?,
        BenchCommand::Features { iterations, request } => {
            drama::cli::bench::features::run(iterations, request.as_deref())?
        }
        BenchCommand::Pdm { cases, iterations } => drama::cli::bench::pdm::run(&cases, iterations),
        BenchCommand::Kernels { iterations } => drama::cli::bench::model::kernels(iterations)?,
        BenchCommand::Trunks { model, input, output, iterations, conv_backends, precisions } => {
            let settings = drama::cli::bench::model::settings(&conv_backends, &precisions);
            let weights = model.weights.as_deref();
            drama::cli::bench::model::trunks(&model.variant, weights, &input, output.as_deref(), iterations, &settings)?
        }
        BenchCommand::Model { mut variants, model_config, batch_sizes, iterations, conv_backends, precisions } => {
            let settings = drama::cli::bench::model::settings(&conv_backends, &precisions);
            if variants.is_empty() && model_config.is_empty() {
                variants = vec!["drama".into(), "transfuser".into()];
            }
            let mut configs = Vec::new();
            for v in &variants {
                configs.push((v.clone(), drama::model::ModelConfig::variant(v)?));
            }
            for f in &model_config {
                let name = f.file_stem().map_or_else(|| f.display().to_string(), |s| s.to_string_lossy().into_owned());
                configs.push((name, drama::cli::train::model_config("", Some(f))?));
            }
            drama::cli::bench::model::run(&configs, &batch_sizes, iterations, &settings)?
        }
    };
    out!("{}", serde_json::to_string_pretty(&report)?);
    Ok(ExitCode::SUCCESS)
}

/// A dependency-free HTTP/1.1 GET: the runtime image has no curl.
/// What `drama healthcheck` probes and how.
struct Probe {
    url: Option<String>,
    timeout_ms: u64,
    tls_cert: Option<PathBuf>,
    ca: Option<PathBuf>,
    identity: Option<(PathBuf, PathBuf)>,
}

fn healthcheck(probe: Probe) -> anyhow::Result<ExitCode> {
    use std::io::{Read, Write};
    let default_scheme = if probe.tls_cert.is_some() { "https" } else { "http" };
    let url = probe.url.clone().unwrap_or_else(|| format!("{default_scheme}://127.0.0.1:8080/readyz"));
    let (tls, rest) = match (url.strip_prefix("https://"), url.strip_prefix("http://")) {
        (Some(rest), _) => (true, rest),
        (None, Some(rest)) => (false, rest),
        _ => anyhow::bail!("only http:// and https:// URLs: {url}"),
    };
    let (authority, path) = rest.split_once('/').map_or((rest, "/".to_string()), |(a, p)| (a, format!("/{p}")));
    let timeout = std::time::Duration::from_millis(probe.timeout_ms);
    let addr = std::net::ToSocketAddrs::to_socket_addrs(authority)?
        .next()
        .ok_or_else(|| anyhow::anyhow!("cannot resolve {authority}"))?;
    let mut tcp = std::net::TcpStream::connect_timeout(&addr, timeout)?;
    tcp.set_read_timeout(Some(timeout))?;
    tcp.set_write_timeout(Some(timeout))?;
    let request = format!("GET {path} HTTP/1.1\r\nHost: {authority}\r\nConnection: close\r\n\r\n");
    let mut head = [0u8; 64];
    let n = if tls {
        let identity = probe.identity.as_ref().map(|(c, k)| (c.as_path(), k.as_path()));
        let config = serve::tls::probe_client(probe.tls_cert.as_deref(), probe.ca.as_deref(), identity)?;
        let host = authority.rsplit_once(':').map_or(authority, |(h, _)| h).trim_matches(['[', ']']);
        let name = rustls::pki_types::ServerName::try_from(host.to_string())?;
        let mut conn = rustls::ClientConnection::new(std::sync::Arc::new(config), name)?;
        let mut stream = rustls::Stream::new(&mut conn, &mut tcp);
        stream.write_all(request.as_bytes())?;
        stream.read(&mut head)?
    } else {
        tcp.write_all(request.as_bytes())?;
        tcp.read(&mut head)?
    };
    let status_line = String::from_utf8_lossy(&head[..n]);
    let ok = status_line.split_whitespace().nth(1) == Some("200");
    eprintln!("{url}: {}", status_line.lines().next().unwrap_or("no answer"));
    Ok(if ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

fn init_logging(json: bool) {
    if let Err(e) = drama::telemetry::init(json, None) {
        eprintln!("logging not set up: {e}");
    }
}

fn planners(cfg: &ServeConfig) -> anyhow::Result<Planners> {
    Planners::from_config(cfg)
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

fn serve(cfg: ServeConfig) -> anyhow::Result<()> {
    let rt = runtime()?;
    // the OTLP exporter runs on tonic, so it is built inside the runtime; dropped (flushed) at the end
    let otlp = cfg.otlp();
    let telemetry = rt.block_on(async { drama::telemetry::init(cfg.log_json, otlp.as_ref()) })?;
    let served = rt.block_on(async move {
        let mut signals = serve::shutdown::Signals::install()?;
        tracing::info!("starting: loading the planners");
        // Loading the model and the warm-up batch race the first signal: a signal during start-up stops it
        // there (nothing was accepted yet), instead of waiting for both.
        let startup = async {
            let load_cfg = cfg.clone();
            let planners = tokio::task::spawn_blocking(move || planners(&load_cfg)).await??;
            serve::start(cfg, planners).await
        };
        tokio::pin!(startup);
        let running = tokio::select! {
            r = &mut startup => r?,
            _ = signals.next() => {
                tracing::info!("shutdown signal during start-up: stopping before serving");
                return Ok(false);
            }
        };
        signals.first().await;
        running.shutdown();
        running.wait().await.map(|()| true)
    });
    // flush the spans while the runtime that exports them still runs
    drop(telemetry);
    // The model load may still be running on a blocking thread: do not wait for it.
    rt.shutdown_background();
    served.map(|_| ())
}

fn plan(request: PathBuf, planner: Option<String>, cfg: ServeConfig) -> anyhow::Result<ExitCode> {
    let body = std::fs::read(&request).map_err(|e| anyhow::anyhow!("{}: {e}", request.display()))?;
    runtime()?.block_on(async move {
        let svc = Service::start(cfg.clone(), planners(&cfg)?).await?;
        let result = match json::parse::<pb::PlanRequest>(&body) {
            Ok(mut req) => {
                if let Some(p) = planner {
                    req.options.get_or_insert_with(Default::default).planner = p;
                }
                svc.plan(req, CallContext { protocol: "cli", deadline: None }).await
            }
            Err(v) => Err(serve::ServiceError::InvalidArgument(vec![v])),
        };
        Ok(match result {
            Ok(resp) => {
                out!("{}", serde_json::to_string_pretty(&resp)?);
                ExitCode::SUCCESS
            }
            Err(e) => print_error(e)?,
        })
    })
}

fn render_request(
    request: PathBuf,
    planner: Option<String>,
    score: bool,
    out: PathBuf,
    cfg: ServeConfig,
) -> anyhow::Result<ExitCode> {
    let body = std::fs::read(&request).map_err(|e| anyhow::anyhow!("{}: {e}", request.display()))?;
    runtime()?.block_on(async move {
        let svc = Service::start(cfg.clone(), planners(&cfg)?).await?;
        let result = match json::parse::<pb::PlanRequest>(&body) {
            Ok(mut req) => {
                let options = req.options.get_or_insert_with(Default::default);
                if let Some(p) = planner {
                    options.planner = p;
                }
                options.render = true;
                options.score |= score;
                svc.plan(req, CallContext { protocol: "cli", deadline: None }).await
            }
            Err(v) => Err(serve::ServiceError::InvalidArgument(vec![v])),
        };
        Ok(match result {
            Ok(mut resp) => {
                let png = std::mem::take(&mut resp.render_png);
                std::fs::write(&out, &png).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
                out!("{}", serde_json::to_string_pretty(&resp)?);
                ExitCode::SUCCESS
            }
            Err(e) => print_error(e)?,
        })
    })
}

fn render_case(case: PathBuf, planner: Option<String>, out: PathBuf) -> anyhow::Result<ExitCode> {
    let scores = drama::cli::render::navsim_case(&case, planner.as_deref(), &out)?;
    // NAVSIM's column order (a JSON map would sort the keys)
    let rows: Vec<String> = scores
        .iter()
        .map(|(k, v)| Ok(format!("  {}: {}", serde_json::to_string(k)?, serde_json::to_string(v)?)))
        .collect::<serde_json::Result<_>>()?;
    out!("{{\n{}\n}}", rows.join(",\n"));
    Ok(ExitCode::SUCCESS)
}

fn loadgen(
    request: Option<PathBuf>,
    planner: Option<String>,
    load: drama::cli::loadgen::LoadConfig,
) -> anyhow::Result<ExitCode> {
    let mut req = match request {
        Some(path) => {
            let body = std::fs::read(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            json::parse::<pb::PlanRequest>(&body).map_err(|v| anyhow::anyhow!("{}: {v}", path.display()))?
        }
        None => pb::PlanRequest {
            scene: Some(pb::SceneBundle {
                ego: Some(pb::EgoStatus {
                    velocity: Some(pb::Vector2 { x: 5.0, y: 0.0 }),
                    acceleration: Some(pb::Vector2 { x: 0.0, y: 0.0 }),
                    driving_command: pb::DrivingCommand::Straight as i32,
                }),
                ..Default::default()
            }),
            ..Default::default()
        },
    };
    if let Some(p) = planner {
        req.options.get_or_insert_with(Default::default).planner = p;
    }
    let report = runtime()?.block_on(drama::cli::loadgen::run(&load, req))?;
    out!("{}", serde_json::to_string_pretty(&report)?);
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Before any worker thread starts: freed tensors stay in the process for the next pass.
    drama::malloc::keep_freed_memory();
    let result = match cli.command {
        Command::Serve(cfg) => serve(cfg).map(|()| ExitCode::SUCCESS),
        Command::Plan { scene: SceneSource { request, navsim_case, planner }, cfg } => {
            init_logging(cfg.log_json);
            match (request, navsim_case) {
                (Some(request), _) => plan(request, planner, cfg),
                (None, Some(case)) => plan_case(&case, planner.as_deref()),
                (None, None) => Err(anyhow::anyhow!("give --request or --navsim-case")),
            }
        }
        Command::Score { navsim_case, metric, navsim_version, debug } => {
            match (metric.as_str(), navsim_case.as_slice()) {
                ("epdms", cases) => score_epdms_cases(cases, &navsim_version, debug),
                (_, [one]) => score_case(one, debug),
                (_, many) => score_cases(many),
            }
        }
        Command::Healthcheck { url, timeout_ms, tls_cert, ca, cert, key } => {
            healthcheck(Probe { url, timeout_ms, tls_cert, ca, identity: cert.zip(key) })
        }
        Command::Render { scene: SceneSource { request, navsim_case, planner }, score, out, cfg } => {
            match (request, navsim_case) {
                (_, Some(case)) => render_case(case, planner, out),
                (Some(request), None) => {
                    init_logging(cfg.log_json);
                    render_request(request, planner, score, out, cfg)
                }
                (None, None) => Err(anyhow::anyhow!("--request or --navsim-case is required")),
            }
        }
        Command::Loadgen { request, planner, load } => loadgen(request, planner, load),
        Command::Features { request, output, png, lidar_ground_plane } => {
            features(request, output, png, lidar_ground_plane)
        }
        Command::Bench { what } => bench(what),
        Command::Model { what } => model(what),
        Command::Train(t) => train(t),
        Command::Eval { planner, data, json, per_scene, cfg } => eval(&planner, &data, json, per_scene, &cfg),
        Command::Synth { out, count, seed, case, planner, texture, full_size, jpeg_quality } => {
            synth(out, count, seed, case, &planner, texture, full_size, jpeg_quality)
        }
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
