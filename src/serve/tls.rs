//! TLS on both ports (rustls with the ring provider): the certificate chain and key from PEM files, and
//! optionally client certificates verified against a CA bundle (mTLS). The files are read again on SIGHUP and
//! when one of them changes: a reload swaps the configuration that new handshakes use, open connections keep
//! theirs, and a reload that fails keeps the configuration in force and says why.
//!
//! Handshakes run in their own tasks (bounded by a timeout), so a slow or silent client never holds up the
//! accept loop; each surface takes finished TLS streams from a channel.

use std::{
    net::SocketAddr,
    path::{Path, PathBuf},
    sync::{Arc, RwLock},
    time::{Duration, SystemTime},
};

use anyhow::Context;
use rustls::{
    RootCertStore, ServerConfig,
    pki_types::{CertificateDer, PrivateKeyDer, pem::PemObject},
    server::WebPkiClientVerifier,
};
use tokio::{
    net::{TcpListener, TcpStream},
    sync::mpsc,
};
use tokio_rustls::{TlsAcceptor, server::TlsStream};

/// How long a client has to finish its handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// How often the files are checked for changes.
const WATCH_INTERVAL: Duration = Duration::from_secs(2);

/// The PEM files TLS is built from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The server's certificate chain, leaf first.
    pub cert: PathBuf,
    /// The server's private key (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// CA certificates that client certificates must chain to; with it, a client without one is refused.
    pub client_ca: Option<PathBuf>,
}

/// Which surface a configuration is for (they differ in ALPN: gRPC is HTTP/2 only).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    /// The gRPC port: `h2`.
    Grpc,
    /// The REST port: `h2` and `http/1.1`.
    Http,
}

/// The TLS configurations in force, one per surface, and the files they came from.
pub struct Tls {
    files: TlsFiles,
    grpc: RwLock<Arc<ServerConfig>>,
    http: RwLock<Arc<ServerConfig>>,
    stamps: RwLock<Vec<Option<SystemTime>>>,
}

/// The ring provider: the aws-lc one (rustls' default, with post-quantum key exchange) needs cmake and a
/// long C build on every machine that builds the service.
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    #[allow(deprecated)]
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Every certificate in a PEM file; an error names the file.
fn read_certs(path: &Path) -> anyhow::Result<Vec<CertificateDer<'static>>> {
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(path)
        .with_context(|| format!("{}: not readable as PEM", path.display()))?
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: a certificate does not parse", path.display()))?;
    anyhow::ensure!(!certs.is_empty(), "{}: no certificate", path.display());
    Ok(certs)
}

/// Builds the configuration from the files (ALPN left to the caller).
fn build(files: &TlsFiles) -> anyhow::Result<ServerConfig> {
    let certs = read_certs(&files.cert)?;
    let key = PrivateKeyDer::from_pem_file(&files.key)
        .with_context(|| format!("{}: no private key (PKCS#8, PKCS#1 or SEC1 PEM)", files.key.display()))?;
    let builder = ServerConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?;
    let builder = match &files.client_ca {
        None => builder.with_no_client_auth(),
        Some(ca) => {
            let mut roots = RootCertStore::empty();
            let (added, _) = roots.add_parsable_certificates(read_certs(ca)?);
            anyhow::ensure!(added > 0, "{}: no CA certificate", ca.display());
            let verifier = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider())
                .build()
                .with_context(|| format!("{}: client verifier", ca.display()))?;
            builder.with_client_cert_verifier(verifier)
        }
    };
    builder.with_single_cert(certs, key).with_context(|| {
        format!("{} and {}: the key does not match the certificate", files.cert.display(), files.key.display())
    })
}

fn with_alpn(base: &ServerConfig, surface: Surface) -> Arc<ServerConfig> {
    let mut c = base.clone();
    c.alpn_protocols = match surface {
        Surface::Grpc => vec![b"h2".to_vec()],
        Surface::Http => vec![b"h2".to_vec(), b"http/1.1".to_vec()],
    };
    Arc::new(c)
}

fn stamps(files: &TlsFiles) -> Vec<Option<SystemTime>> {
    let mtime = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let mut v = vec![mtime(&files.cert), mtime(&files.key)];
    if let Some(ca) = &files.client_ca {
        v.push(mtime(ca));
    }
    v
}

impl Tls {
    /// Reads the files; an error names the file at fault.
    pub fn load(files: TlsFiles) -> anyhow::Result<Arc<Self>> {
        let base = build(&files)?;
        let stamps = RwLock::new(stamps(&files));
        Ok(Arc::new(Self {
            grpc: RwLock::new(with_alpn(&base, Surface::Grpc)),
            http: RwLock::new(with_alpn(&base, Surface::Http)),
            files,
            stamps,
        }))
    }

    /// Whether client certificates are required.
    pub fn mutual(&self) -> bool {
        self.files.client_ca.is_some()
    }

    /// The configuration new handshakes on `surface` use.
    pub fn config(&self, surface: Surface) -> Arc<ServerConfig> {
        let lock = match surface {
            Surface::Grpc => &self.grpc,
            Surface::Http => &self.http,
        };
        lock.read().unwrap_or_else(std::sync::PoisonError::into_inner).clone()
    }

    /// Reads the files again and swaps the configurations; on an error the old ones stay.
    pub fn reload(&self) -> anyhow::Result<()> {
        let base = build(&self.files)?;
        *self.grpc.write().unwrap_or_else(std::sync::PoisonError::into_inner) = with_alpn(&base, Surface::Grpc);
        *self.http.write().unwrap_or_else(std::sync::PoisonError::into_inner) = with_alpn(&base, Surface::Http);
        *self.stamps.write().unwrap_or_else(std::sync::PoisonError::into_inner) = stamps(&self.files);
        Ok(())
    }

    /// Whether a file changed since the last load.
    fn changed(&self) -> bool {
        *self.stamps.read().unwrap_or_else(std::sync::PoisonError::into_inner) != stamps(&self.files)
    }

    /// Reloads whenever a file changes, until `tls` is the last reference.
    pub fn watch(tls: &Arc<Self>) {
        let weak = Arc::downgrade(tls);
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(WATCH_INTERVAL).await;
                let Some(tls) = weak.upgrade() else { return };
                if tls.changed() {
                    match tls.reload() {
                        Ok(()) => tracing::info!("TLS files changed: certificate reloaded"),
                        Err(e) => {
                            // remember the stamps anyway, so a broken file is reported once, not every tick
                            *tls.stamps.write().unwrap_or_else(std::sync::PoisonError::into_inner) = stamps(&tls.files);
                            tracing::warn!(error = %format!("{e:#}"), "TLS files changed but do not load; the previous certificate stays")
                        }
                    }
                }
            }
        });
    }
}

/// Accepts TCP connections on `listener` and hands over those whose TLS handshake succeeds; ends when the
/// receiver is dropped (the server stopped).
pub fn accept(
    listener: TcpListener,
    tls: Arc<Tls>,
    surface: Surface,
) -> mpsc::Receiver<(TlsStream<TcpStream>, SocketAddr)> {
    let (tx, rx) = mpsc::channel(64);
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                a = listener.accept() => a,
                _ = tx.closed() => return,
            };
            let (tcp, peer) = match accepted {
                Ok(a) => a,
                Err(e) => {
                    // out of file descriptors and the like: back off instead of spinning
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let acceptor = TlsAcceptor::from(tls.config(surface));
            let tx = tx.clone();
            tokio::spawn(async move {
                match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(tcp)).await {
                    Ok(Ok(stream)) => {
                        let _ = tx.send((stream, peer)).await;
                    }
                    Ok(Err(e)) => tracing::debug!(%peer, error = %e, "TLS handshake failed"),
                    Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
                }
            });
        }
    });
    rx
}

/// The REST server's listener over [`accept`].
pub struct HttpListener {
    rx: mpsc::Receiver<(TlsStream<TcpStream>, SocketAddr)>,
    local: SocketAddr,
}

impl HttpListener {
    /// Serves TLS on `listener` with `tls`'s REST configuration.
    pub fn new(listener: TcpListener, tls: Arc<Tls>) -> std::io::Result<Self> {
        let local = listener.local_addr()?;
        Ok(Self { rx: accept(listener, tls, Surface::Http), local })
    }
}

impl axum::serve::Listener for HttpListener {
    type Io = TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.rx.recv().await {
            Some(conn) => conn,
            // the accept loop ended: nothing more will come
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<SocketAddr> {
        Ok(self.local)
    }
}

/// The gRPC server's incoming connections over [`accept`].
pub fn grpc_incoming(
    listener: TcpListener,
    tls: Arc<Tls>,
) -> impl futures::Stream<Item = Result<TlsStream<TcpStream>, std::io::Error>> {
    let rx = accept(listener, tls, Surface::Grpc);
    futures::StreamExt::map(tokio_stream::wrappers::ReceiverStream::new(rx), |(s, _)| Ok(s))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_pair(dir: &Path, name: &str) {
        let key = rcgen::KeyPair::generate().unwrap();
        let mut params = rcgen::CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        params.distinguished_name.push(rcgen::DnType::CommonName, name);
        let cert = params.self_signed(&key).unwrap();
        std::fs::write(dir.join("cert.pem"), cert.pem()).unwrap();
        std::fs::write(dir.join("key.pem"), key.serialize_pem()).unwrap();
    }

    fn files(dir: &Path) -> TlsFiles {
        TlsFiles { cert: dir.join("cert.pem"), key: dir.join("key.pem"), client_ca: None }
    }

    #[test]
    fn a_reload_that_fails_keeps_the_configuration_in_force() {
        let dir = tempfile::tempdir().unwrap();
        write_pair(dir.path(), "first");
        let tls = Tls::load(files(dir.path())).unwrap();
        let before = tls.config(Surface::Grpc);
        assert_eq!(before.alpn_protocols, vec![b"h2".to_vec()]);
        assert_eq!(tls.config(Surface::Http).alpn_protocols, vec![b"h2".to_vec(), b"http/1.1".to_vec()]);
        std::fs::write(dir.path().join("key.pem"), "not a key").unwrap();
        assert!(tls.changed());
        let err = format!("{:#}", tls.reload().unwrap_err());
        assert!(err.contains("key.pem"), "{err}");
        assert!(Arc::ptr_eq(&before, &tls.config(Surface::Grpc)), "the old configuration stays");
        write_pair(dir.path(), "second");
        tls.reload().unwrap();
        assert!(!Arc::ptr_eq(&before, &tls.config(Surface::Grpc)), "a good reload swaps it");
        assert!(!tls.changed());
    }

    #[test]
    fn a_key_that_does_not_match_is_refused() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        write_pair(a.path(), "a");
        write_pair(b.path(), "b");
        let mixed = TlsFiles { cert: a.path().join("cert.pem"), key: b.path().join("key.pem"), client_ca: None };
        let err = format!("{:#}", Tls::load(mixed).err().unwrap());
        assert!(err.contains("does not match"), "{err}");
    }
}

// ---------------------------------------------------------------------------------------------------------------
// The client side of `drama healthcheck`.

/// The health probe's check of the server: the server must present exactly the certificate the service was
/// given (`--tls-cert`, pinned), so a probe inside the container needs no CA and trusts nothing else.
#[derive(Debug)]
struct Pinned {
    leaf: CertificateDer<'static>,
    algorithms: rustls::crypto::WebPkiSupportedAlgorithms,
}

impl rustls::client::danger::ServerCertVerifier for Pinned {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &rustls::pki_types::ServerName<'_>,
        _ocsp_response: &[u8],
        _now: rustls::pki_types::UnixTime,
    ) -> Result<rustls::client::danger::ServerCertVerified, rustls::Error> {
        if end_entity.as_ref() == self.leaf.as_ref() {
            Ok(rustls::client::danger::ServerCertVerified::assertion())
        } else {
            Err(rustls::Error::InvalidCertificate(rustls::CertificateError::ApplicationVerificationFailure))
        }
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(message, cert, dss, &self.algorithms)
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(message, cert, dss, &self.algorithms)
    }

    fn supported_verify_schemes(&self) -> Vec<rustls::SignatureScheme> {
        self.algorithms.supported_schemes()
    }
}

/// The TLS client of the health probe: the server is checked against `ca` when given, else pinned to the
/// first certificate of `server_cert`; `identity` (certificate and key) is presented for mutual TLS.
pub fn probe_client(
    server_cert: Option<&Path>,
    ca: Option<&Path>,
    identity: Option<(&Path, &Path)>,
) -> anyhow::Result<rustls::ClientConfig> {
    let provider = provider();
    let builder = rustls::ClientConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?;
    let builder = match (ca, server_cert) {
        (Some(ca), _) => {
            let mut roots = RootCertStore::empty();
            roots.add_parsable_certificates(read_certs(ca)?);
            builder.with_root_certificates(roots)
        }
        (None, Some(cert)) => {
            let leaf = read_certs(cert)?.swap_remove(0);
            let pinned = Pinned { leaf, algorithms: provider.signature_verification_algorithms };
            builder.dangerous().with_custom_certificate_verifier(Arc::new(pinned))
        }
        (None, None) => anyhow::bail!("an https probe needs --ca or the server's certificate (DRAMA_TLS_CERT)"),
    };
    let mut config = match identity {
        Some((cert, key)) => {
            let chain = read_certs(cert)?;
            let key =
                PrivateKeyDer::from_pem_file(key).with_context(|| format!("{}: no private key", key.display()))?;
            builder.with_client_auth_cert(chain, key).context("the probe's client certificate")?
        }
        None => builder.with_no_client_auth(),
    };
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(config)
}
