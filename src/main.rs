//! The `drama` command line: `serve`, `plan`, and the offline tools.

use std::{path::PathBuf, process::ExitCode};

use clap::{Parser, Subcommand};
use drama::{
    api::{json, pb},
    config::ServeConfig,
    planner::Planners,
    serve::{self, CallContext, Service},
};

#[derive(Parser)]
#[command(name = "drama", version, about = "DRAMA planning service: NAVSIM planners over gRPC and REST")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the gRPC and REST servers until SIGINT/SIGTERM.
    Serve(ServeConfig),
    /// Run one REST-style JSON request (`POST /v1/plan` body) offline and print the JSON response.
    Plan {
        /// The request file (proto3 JSON of drama.v1.PlanRequest).
        #[arg(long)]
        request: PathBuf,
        /// Planner to use, overriding the request's options.planner.
        #[arg(long)]
        planner: Option<String>,
        #[command(flatten)]
        cfg: ServeConfig,
    },
}

fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
}

fn planners(cfg: &ServeConfig) -> anyhow::Result<Planners> {
    Planners::new(Planners::builtin(), &cfg.default_planner)
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

fn serve(cfg: ServeConfig) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let planners = planners(&cfg)?;
        let running = serve::start(cfg, planners).await?;
        serve::shutdown::signal().await;
        running.shutdown();
        running.wait().await
    })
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
                println!("{}", serde_json::to_string_pretty(&resp)?);
                ExitCode::SUCCESS
            }
            Err(e) => {
                let body = pb::ErrorResponse { error: Some(e.to_pb()), request_id: String::new() };
                println!("{}", serde_json::to_string_pretty(&body)?);
                ExitCode::from(2)
            }
        })
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(cfg) => {
            init_logging(cfg.log_json);
            serve(cfg).map(|()| ExitCode::SUCCESS)
        }
        Command::Plan { request, planner, cfg } => {
            init_logging(cfg.log_json);
            plan(request, planner, cfg)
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
