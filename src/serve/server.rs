//! Both servers on one tokio runtime, gRPC health and reflection, and the shutdown sequence:
//! not-ready → grace period (still serving) → stop accepting → finish queued and running work within the
//! shutdown timeout → answer what is left with UNAVAILABLE → return.

use std::{
    net::SocketAddr,
    time::{Duration, Instant},
};

use tokio::{net::TcpListener, sync::watch, task::JoinHandle};
use tokio_stream::wrappers::TcpListenerStream;
use tonic_health::ServingStatus;

use super::{
    Service,
    auth::GrpcAuthLayer,
    grpc::GrpcPlanner,
    grpc_edge::GrpcEdge,
    http,
    tls::{self, Tls},
};
use crate::{api::FILE_DESCRIPTOR_SET, config::ServeConfig, planner::Planners};

/// The gRPC service name health checks ask about.
pub const GRPC_SERVICE_NAME: &str = "drama.v1.PlannerService";

/// A started server.
pub struct Running {
    /// Where the REST server listens.
    pub http_addr: SocketAddr,
    /// Where the gRPC server listens.
    pub grpc_addr: SocketAddr,
    /// The service behind both.
    pub service: Service,
    stop: watch::Sender<bool>,
    task: JoinHandle<anyhow::Result<()>>,
}

impl Running {
    /// Starts the shutdown sequence (what SIGTERM does).
    pub fn shutdown(&self) {
        let _ = self.stop.send(true);
    }

    /// Waits until the shutdown sequence has finished.
    pub async fn wait(self) -> anyhow::Result<()> {
        self.task.await?
    }
}

/// Loads the planners' pools, warms them up, binds both listeners and starts serving.
pub async fn start(cfg: ServeConfig, planners: Planners) -> anyhow::Result<Running> {
    let http_listener = TcpListener::bind(cfg.http_addr).await?;
    let grpc_listener = TcpListener::bind(cfg.grpc_addr).await?;
    let http_addr = http_listener.local_addr()?;
    let grpc_addr = grpc_listener.local_addr()?;

    let service = Service::new(cfg.clone(), planners)?;
    let tls = match cfg.tls_files() {
        Some(files) => {
            let tls = Tls::load(files)?;
            Tls::watch(&tls);
            tracing::info!(mutual = tls.mutual(), "TLS on both ports");
            Some(tls)
        }
        None => None,
    };

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    let mut readiness = service.readiness();
    tokio::spawn(async move {
        loop {
            let status =
                if *readiness.borrow_and_update() { ServingStatus::Serving } else { ServingStatus::NotServing };
            health_reporter.set_service_status("", status).await;
            health_reporter.set_service_status(GRPC_SERVICE_NAME, status).await;
            if readiness.changed().await.is_err() {
                return;
            }
        }
    });
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    if cfg.auth_tokens_file.is_some() || tls.is_some() {
        reload_on_sighup(service.clone(), tls.clone())?;
    }

    let (servers_stop, servers_stop_rx) = watch::channel(false);
    let stopped = |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let grpc = tonic::transport::Server::builder()
        .layer(GrpcAuthLayer(service.clone()))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(GrpcEdge::new(GrpcPlanner::new(service.clone())));
    let router = http::router(service.clone());
    let (mut grpc_task, mut http_task) =
        match &tls {
            None => (
                tokio::spawn(grpc.serve_with_incoming_shutdown(
                    TcpListenerStream::new(grpc_listener),
                    stopped(servers_stop_rx.clone()),
                )),
                tokio::spawn(
                    axum::serve(http_listener, router).with_graceful_shutdown(stopped(servers_stop_rx)).into_future(),
                ),
            ),
            Some(tls) => (
                tokio::spawn(grpc.serve_with_incoming_shutdown(
                    tls::grpc_incoming(grpc_listener, tls.clone()),
                    stopped(servers_stop_rx.clone()),
                )),
                tokio::spawn(
                    axum::serve(tls::HttpListener::new(http_listener, tls.clone())?, router)
                        .with_graceful_shutdown(stopped(servers_stop_rx))
                        .into_future(),
                ),
            ),
        };
    let scheme = if tls.is_some() { "https" } else { "http" };
    tracing::info!(%http_addr, %grpc_addr, "listening; warming up");
    if !crate::features::jpeg_simd::available() {
        tracing::warn!(
            "the JPEG decoder has no SIMD here (libjpeg-turbo built without nasm, or an old CPU): the features \
             stage runs about a third slower; the pixels are the same"
        );
    }
    // Serving already, so probes get an honest "not ready" during the warm-up instead of no answer.
    service.warm_up().await?;
    tracing::info!(%http_addr, %grpc_addr, "ready: REST on {scheme}://{http_addr}, gRPC on {grpc_addr}");

    let (stop, mut stop_rx) = watch::channel(false);
    let svc = service.clone();
    let task = tokio::spawn(async move {
        tokio::select! {
            _ = stop_rx.wait_for(|s| *s) => {}
            r = &mut grpc_task => anyhow::bail!("the gRPC server stopped: {r:?}"),
            r = &mut http_task => anyhow::bail!("the HTTP server stopped: {r:?}"),
        }
        let grace = Duration::from_millis(svc.config().drain_grace_ms);
        tracing::info!(grace_ms = grace.as_millis() as u64, "draining: reporting not ready, still serving");
        svc.begin_drain();
        tokio::time::sleep(grace).await;
        tracing::info!("no longer accepting; finishing queued and running work");
        svc.close();
        let _ = servers_stop.send(true);
        let timeout = Duration::from_millis(svc.config().shutdown_timeout_ms);
        let started = Instant::now();
        let both = async {
            let _ = (&mut grpc_task).await;
            let _ = (&mut http_task).await;
        };
        if tokio::time::timeout(timeout, both).await.is_err() {
            tracing::warn!("shutdown timeout: answering what is left with UNAVAILABLE");
            svc.abort();
            let rest = async {
                let _ = (&mut grpc_task).await;
                let _ = (&mut http_task).await;
            };
            let _ = tokio::time::timeout(Duration::from_secs(2), rest).await;
        }
        tracing::info!(seconds = started.elapsed().as_secs_f64(), "shut down cleanly");
        Ok(())
    });
    Ok(Running { http_addr, grpc_addr, service, stop, task })
}

/// Reads the tokens file and the TLS files again on every SIGHUP (rotation without a restart; open
/// connections stay).
#[cfg(unix)]
fn reload_on_sighup(service: Service, tls: Option<std::sync::Arc<Tls>>) -> anyhow::Result<()> {
    let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())?;
    tokio::spawn(async move {
        while hup.recv().await.is_some() {
            if service.config().auth_tokens_file.is_some() {
                match service.auth().reload() {
                    Ok(n) => tracing::info!(tokens = n, "SIGHUP: bearer tokens reloaded"),
                    Err(e) => tracing::warn!(error = %e, "SIGHUP: bearer tokens not reloaded; the previous ones stay"),
                }
            }
            if let Some(tls) = &tls {
                match tls.reload() {
                    Ok(()) => tracing::info!("SIGHUP: TLS certificate reloaded"),
                    Err(e) => {
                        tracing::warn!(error = %format!("{e:#}"), "SIGHUP: TLS not reloaded; the previous certificate stays")
                    }
                }
            }
        }
    });
    Ok(())
}

#[cfg(not(unix))]
fn reload_on_sighup(_service: Service, _tls: Option<std::sync::Arc<Tls>>) -> anyhow::Result<()> {
    Ok(())
}
