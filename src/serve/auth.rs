//! Bearer-token authentication, the same on both surfaces: a call must send `authorization: Bearer <token>`
//! (an HTTP header, or gRPC metadata) with one of the configured tokens. Tokens come from
//! `--auth-tokens-file` (one per line; blank lines and `#` comments are skipped; read again on SIGHUP, so a
//! new token can be added before an old one is removed) and from `DRAMA_AUTH_TOKENS` (comma-separated). Only
//! their SHA-256 digests are kept, and a presented token is compared with every one of them in constant time.
//! Health probes, `/metrics` and the web page can be left open (`--auth-exempt`). With no token configured, authentication
//! is off.

use std::{
    path::{Path, PathBuf},
    sync::{Arc, RwLock},
};

use sha2::{Digest, Sha256};

use super::{
    Service, ServiceError,
    request_id::{self, RequestId},
};

/// What may be called without a token.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Exempt {
    /// `/healthz`, `/readyz` and the gRPC health service.
    Health,
    /// `/metrics`.
    Metrics,
    /// The web page (`/`) and its built-in example request (`/v1/example`): static files, no planning. A browser
    /// cannot send a token when it opens a page; the page asks for one and sends it with its API calls.
    Web,
    /// Nothing.
    None,
}

/// Why a call was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// No `authorization: Bearer ...` was sent.
    Missing,
    /// A token was sent, but it is not one of the configured ones.
    Invalid,
}

impl Refusal {
    /// For the client (never says which tokens exist).
    pub fn message(self) -> &'static str {
        match self {
            Refusal::Missing => "missing bearer token: send `authorization: Bearer <token>`",
            Refusal::Invalid => "invalid bearer token",
        }
    }

    /// The `WWW-Authenticate` challenge of a 401 (RFC 6750).
    pub fn challenge(self) -> &'static str {
        match self {
            Refusal::Missing => r#"Bearer realm="drama""#,
            Refusal::Invalid => r#"Bearer realm="drama", error="invalid_token""#,
        }
    }
}

/// The configured tokens (as digests) and what is exempt. Cheap to clone; clones share the tokens, so a
/// reload is seen by both surfaces.
#[derive(Debug, Clone)]
pub struct Auth {
    digests: Arc<RwLock<Vec<[u8; 32]>>>,
    file: Option<PathBuf>,
    from_env: Vec<[u8; 32]>,
    exempt_health: bool,
    exempt_metrics: bool,
    exempt_web: bool,
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

/// Tokens of a tokens file: one per line, surrounding whitespace trimmed, blank lines and `#` comments skipped.
fn parse_tokens(text: &str) -> Vec<String> {
    text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(str::to_string).collect()
}

fn read_file(path: &Path) -> anyhow::Result<Vec<[u8; 32]>> {
    let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let tokens = parse_tokens(&text);
    anyhow::ensure!(!tokens.is_empty(), "{}: no tokens (one per line)", path.display());
    Ok(tokens.iter().map(|t| digest(t)).collect())
}

/// Equality of two digests without an early exit.
fn same(a: &[u8; 32], b: &[u8; 32]) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Auth {
    /// Authentication off: every call is let through.
    pub fn off() -> Self {
        Self {
            digests: Arc::default(),
            file: None,
            from_env: Vec::new(),
            exempt_health: true,
            exempt_metrics: true,
            exempt_web: true,
        }
    }

    /// From the configuration: the tokens file (if any), the comma-separated `env_tokens`, what is exempt.
    pub fn new(file: Option<&Path>, env_tokens: &str, exempt: &[Exempt]) -> anyhow::Result<Self> {
        let from_env: Vec<[u8; 32]> =
            env_tokens.split(',').map(str::trim).filter(|t| !t.is_empty()).map(digest).collect();
        let mut all = from_env.clone();
        if let Some(f) = file {
            all.extend(read_file(f)?);
        }
        Ok(Self {
            digests: Arc::new(RwLock::new(all)),
            file: file.map(Path::to_path_buf),
            from_env,
            exempt_health: exempt.contains(&Exempt::Health),
            exempt_metrics: exempt.contains(&Exempt::Metrics),
            exempt_web: exempt.contains(&Exempt::Web),
        })
    }

    /// Whether any token is configured (authentication is on).
    pub fn enabled(&self) -> bool {
        !self.read().is_empty()
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, Vec<[u8; 32]>> {
        // the list is replaced whole, so a panic elsewhere cannot leave it half-written
        self.digests.read().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Reads the tokens file again (SIGHUP). A file that cannot be read or holds no token keeps the tokens
    /// in force, so a botched edit cannot lock every client out; the error says why.
    pub fn reload(&self) -> anyhow::Result<usize> {
        let Some(f) = &self.file else { return Ok(self.read().len()) };
        let mut all = self.from_env.clone();
        all.extend(read_file(f)?);
        let n = all.len();
        *self.digests.write().unwrap_or_else(std::sync::PoisonError::into_inner) = all;
        Ok(n)
    }

    /// Whether a REST path may be called without a token.
    pub fn http_exempt(&self, path: &str) -> bool {
        match path {
            "/healthz" | "/readyz" => self.exempt_health,
            "/metrics" => self.exempt_metrics,
            "/" | "/v1/example" => self.exempt_web,
            _ => false,
        }
    }

    /// Whether a gRPC method path may be called without a token.
    pub fn grpc_exempt(&self, path: &str) -> bool {
        self.exempt_health && path.starts_with("/grpc.health.v1.Health/")
    }

    /// Checks the `authorization` value a call sent. `Ok` when authentication is off.
    pub fn check(&self, authorization: Option<&[u8]>) -> Result<(), Refusal> {
        let digests = self.read();
        if digests.is_empty() {
            return Ok(());
        }
        let token = authorization
            .and_then(|v| std::str::from_utf8(v).ok())
            .and_then(|v| v.split_once(' '))
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, t)| t.trim())
            .filter(|t| !t.is_empty());
        let Some(token) = token else { return Err(Refusal::Missing) };
        let presented = digest(token);
        // every digest is compared, so the time taken does not say which one (or how much of one) matched
        let matched = digests.iter().fold(false, |acc, d| acc | same(d, &presented));
        if matched { Ok(()) } else { Err(Refusal::Invalid) }
    }
}

// ---------------------------------------------------------------------------------------------------------------
// The two surfaces.

/// The metric label of a REST path (`None` for paths without a request counter).
fn http_method(path: &str) -> Option<&'static str> {
    Some(match path {
        "/v1/plan" => "plan",
        "/v1/render" => "render",
        "/v1/score" => "score",
        "/v1/score/batch" => "score_batch",
        "/v1/models" | "/v1/info" => "model_info",
        "/v1/planners" => "list_planners",
        _ => return None,
    })
}

/// The REST middleware: a call without a valid token gets 401 with a `WWW-Authenticate` challenge and the
/// usual error body, before its route runs (so before admission and before its body is read).
pub async fn http_layer(
    axum::extract::State(svc): axum::extract::State<Service>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let auth = svc.auth();
    let path = req.uri().path().to_string();
    if auth.http_exempt(&path) {
        return next.run(req).await;
    }
    let presented = req.headers().get(http::header::AUTHORIZATION).map(|v| v.as_bytes());
    match auth.check(presented) {
        Ok(()) => next.run(req).await,
        Err(refusal) => {
            let id = RequestId::from_header(req.headers().get(request_id::HEADER));
            svc.metrics().reject("unauthenticated");
            if let Some(m) = http_method(&path) {
                svc.metrics().observe_request("http", m, "UNAUTHENTICATED", 0.0);
            }
            let mut resp = ServiceError::Unauthenticated(refusal).into_http(&id.id);
            if let Some(v) = id.header_value() {
                resp.headers_mut().insert(request_id::HEADER, v);
            }
            resp
        }
    }
}

/// The gRPC layer, around every service of the gRPC server (reflection too; health when not exempt).
#[derive(Clone)]
pub struct GrpcAuthLayer(pub Service);

impl<S> tower::Layer<S> for GrpcAuthLayer {
    type Service = GrpcAuth<S>;

    fn layer(&self, inner: S) -> GrpcAuth<S> {
        GrpcAuth { inner, svc: self.0.clone() }
    }
}

/// [`GrpcAuthLayer`]'s service: a call without a valid token gets a trailers-only `UNAUTHENTICATED`.
#[derive(Clone)]
pub struct GrpcAuth<S> {
    inner: S,
    svc: Service,
}

impl<S, B> tower::Service<http::Request<B>> for GrpcAuth<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = futures::future::BoxFuture<'static, Result<Self::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut std::task::Context<'_>) -> std::task::Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let auth = self.svc.auth();
        let path = req.uri().path();
        let presented = req.headers().get(http::header::AUTHORIZATION).map(|v| v.as_bytes());
        let refusal = if auth.grpc_exempt(path) { None } else { auth.check(presented).err() };
        let Some(refusal) = refusal else { return Box::pin(self.inner.call(req)) };
        self.svc.metrics().reject("unauthenticated");
        if let Some(m) = super::grpc_edge::method_label(path) {
            self.svc.metrics().observe_request("grpc", m, "UNAUTHENTICATED", 0.0);
        }
        let mut status = ServiceError::Unauthenticated(refusal).to_status();
        let id = RequestId::from_header(req.headers().get(request_id::HEADER));
        if let Ok(v) = id.id.parse() {
            status.metadata_mut().insert(request_id::HEADER, v);
        }
        Box::pin(async move { Ok(status.into_http()) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_from_env_and_file_rotate_on_reload() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("tokens");
        std::fs::write(&f, "# clients\nalpha\n\n  beta  \n").unwrap();
        let auth = Auth::new(Some(&f), "env-1, env-2", &[Exempt::Health]).unwrap();
        assert!(auth.enabled());
        for t in ["alpha", "beta", "env-1", "env-2"] {
            assert_eq!(auth.check(Some(format!("Bearer {t}").as_bytes())), Ok(()), "{t}");
        }
        assert_eq!(auth.check(Some(b"bearer alpha")), Ok(()), "the scheme is case-insensitive");
        assert_eq!(auth.check(Some(b"Bearer gamma")), Err(Refusal::Invalid));
        assert_eq!(auth.check(Some(b"Basic alpha")), Err(Refusal::Missing));
        assert_eq!(auth.check(Some(b"Bearer ")), Err(Refusal::Missing));
        assert_eq!(auth.check(None), Err(Refusal::Missing));
        // rotation: gamma added, alpha removed
        std::fs::write(&f, "beta\ngamma\n").unwrap();
        assert_eq!(auth.reload().unwrap(), 4);
        assert_eq!(auth.check(Some(b"Bearer gamma")), Ok(()));
        assert_eq!(auth.check(Some(b"Bearer alpha")), Err(Refusal::Invalid));
        assert_eq!(auth.check(Some(b"Bearer env-1")), Ok(()), "the environment's tokens stay");
        // a botched edit keeps the tokens in force
        std::fs::write(&f, "# nothing left\n").unwrap();
        assert!(auth.reload().is_err());
        assert_eq!(auth.check(Some(b"Bearer gamma")), Ok(()));
    }

    #[test]
    fn exemptions_and_off() {
        let auth = Auth::new(None, "t", &[Exempt::Health]).unwrap();
        assert!(auth.http_exempt("/healthz") && auth.http_exempt("/readyz"));
        assert!(!auth.http_exempt("/metrics") && !auth.http_exempt("/v1/plan"));
        assert!(!auth.http_exempt("/") && !auth.http_exempt("/v1/render"));
        let web = Auth::new(None, "t", &[Exempt::Web]).unwrap();
        assert!(web.http_exempt("/") && web.http_exempt("/v1/example") && !web.http_exempt("/v1/plan"));
        assert!(auth.grpc_exempt("/grpc.health.v1.Health/Check"));
        assert!(!auth.grpc_exempt("/drama.v1.PlannerService/Plan"));
        let none = Auth::new(None, "t", &[Exempt::None]).unwrap();
        assert!(!none.http_exempt("/healthz") && !none.grpc_exempt("/grpc.health.v1.Health/Check"));
        let off = Auth::new(None, " , ", &[]).unwrap();
        assert!(!off.enabled());
        assert_eq!(off.check(None), Ok(()));
        assert!(Auth::new(Some(Path::new("/nonexistent/tokens")), "", &[]).is_err());
    }
}
