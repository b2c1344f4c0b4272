//! TLS on both ports (docs/serving.md, "Running it off loopback"): one certificate chain and
//! key for the gRPC and the REST port, optionally a CA whose client certificates are required
//! (mutual TLS). rustls on the ring provider; the handshake itself runs in connections.rs,
//! inside a new connection's handshake deadline.

use crate::metrics::Port;
use anyhow::Context;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::server::WebPkiClientVerifier;
use rustls::{RootCertStore, ServerConfig};
use std::path::Path;
use std::sync::Arc;
use tokio_rustls::TlsAcceptor;

/// The files of a TLS setup, as the settings name them.
pub struct TlsFiles<'a> {
    pub cert: &'a Path,
    pub key: &'a Path,
    pub client_ca: Option<&'a Path>,
}

/// One acceptor per port (they differ only in the protocols offered by ALPN).
#[derive(Clone)]
pub struct Acceptors {
    pub grpc: TlsAcceptor,
    pub http: TlsAcceptor,
}

impl Acceptors {
    pub fn for_port(&self, port: Port) -> TlsAcceptor {
        match port {
            Port::Grpc => self.grpc.clone(),
            Port::Http => self.http.clone(),
        }
    }
}

/// The crypto provider of the server and of its tools' clients: ring, which rustls 0.23.48
/// deprecated for lacking post-quantum key exchange (classical X25519 and ECDHE remain); its
/// alternative, aws-lc-rs, builds a C library of its own.
pub fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    #[allow(deprecated)]
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The certificates of the PEM file `path` as trust roots; errors name `flag` and the file.
pub fn read_roots(path: &Path, flag: &str) -> anyhow::Result<RootCertStore> {
    let mut roots = RootCertStore::empty();
    let context = || format!("{flag} {}", path.display());
    for cert in CertificateDer::pem_file_iter(path).with_context(context)? {
        roots.add(cert.with_context(context)?).with_context(context)?;
    }
    Ok(roots)
}

/// Reads the files and builds both ports' acceptors; errors name the file and the flag.
pub fn acceptors(files: &TlsFiles) -> anyhow::Result<Acceptors> {
    let provider = provider();
    let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(files.cert)
        .and_then(|certs| certs.collect())
        .with_context(|| format!("--tls-cert {}", files.cert.display()))?;
    anyhow::ensure!(!chain.is_empty(), "--tls-cert {}: no certificate in the file", files.cert.display());
    let key = PrivateKeyDer::from_pem_file(files.key).with_context(|| format!("--tls-key {}", files.key.display()))?;
    let builder = ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?;
    let builder = match files.client_ca {
        Some(path) => {
            let roots = read_roots(path, "--tls-client-ca")?;
            let verifier = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider)
                .build()
                .with_context(|| format!("--tls-client-ca {}", path.display()))?;
            builder.with_client_cert_verifier(verifier)
        }
        None => builder.with_no_client_auth(),
    };
    let config = builder
        .with_single_cert(chain, key)
        .with_context(|| format!("--tls-cert {} with --tls-key {}", files.cert.display(), files.key.display()))?;
    let offering = |protocols: &[&[u8]]| {
        let mut config = config.clone();
        config.alpn_protocols = protocols.iter().map(|p| p.to_vec()).collect();
        TlsAcceptor::from(Arc::new(config))
    };
    // gRPC is HTTP/2 only; REST clients choose.
    Ok(Acceptors { grpc: offering(&[b"h2"]), http: offering(&[b"h2", b"http/1.1"]) })
}
