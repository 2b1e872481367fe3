//! Logging and, optionally, trace export: log lines go to stderr (text or JSON, filtered by `RUST_LOG`), and
//! with `--otlp-endpoint` the request spans (`request` and its stages, see `serve::request_id`) are also
//! exported to an OpenTelemetry collector over OTLP/gRPC. Off by default; nothing is sent anywhere else.

use opentelemetry::trace::TracerProvider as _;
use opentelemetry_otlp::WithExportConfig;
use tracing_subscriber::{EnvFilter, Layer, layer::SubscriberExt, util::SubscriberInitExt};

/// Where and as what the spans are exported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Otlp {
    /// The collector's OTLP/gRPC endpoint, e.g. `http://collector:4317`.
    pub endpoint: String,
    /// The `service.name` resource attribute.
    pub service_name: String,
}

/// Keeps the exporter alive; flushes what is buffered when dropped (at exit).
pub struct Telemetry {
    provider: Option<opentelemetry_sdk::trace::SdkTracerProvider>,
}

impl Drop for Telemetry {
    fn drop(&mut self) {
        if let Some(p) = self.provider.take()
            && let Err(e) = p.shutdown()
        {
            eprintln!("OpenTelemetry export did not shut down cleanly: {e}");
        }
    }
}

/// Installs the global subscriber: log lines (JSON with `json`), plus the OTLP exporter with `otlp`. The
/// exporter runs on tonic, so with `otlp` this must be called inside the tokio runtime that serves.
pub fn init(json: bool, otlp: Option<&Otlp>) -> anyhow::Result<Telemetry> {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr);
    let fmt = if json { fmt.json().boxed() } else { fmt.boxed() };
    let Some(otlp) = otlp else {
        tracing_subscriber::registry().with(fmt.with_filter(filter)).try_init()?;
        return Ok(Telemetry { provider: None });
    };
    let exporter =
        opentelemetry_otlp::SpanExporter::builder().with_tonic().with_endpoint(otlp.endpoint.clone()).build()?;
    let resource = opentelemetry_sdk::Resource::builder().with_service_name(otlp.service_name.clone()).build();
    let provider = opentelemetry_sdk::trace::SdkTracerProvider::builder()
        .with_batch_exporter(exporter)
        .with_resource(resource)
        .build();
    let tracer = provider.tracer("drama");
    // the spans the service makes (info level), whatever RUST_LOG says about log lines
    let spans = tracing_opentelemetry::layer().with_tracer(tracer).with_filter(EnvFilter::new("drama=info"));
    tracing_subscriber::registry().with(fmt.with_filter(filter)).with(spans).try_init()?;
    tracing::info!(endpoint = %otlp.endpoint, "exporting request spans over OTLP");
    Ok(Telemetry { provider: Some(provider) })
}
