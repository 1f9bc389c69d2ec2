//! HTTPS for the coordinator: rustls (ring), certificates and keys from PEM files the
//! deployment names. Optionally every client must show a certificate of a given CA.

use std::sync::Arc;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("{what}: {message}")]
    Pem { what: &'static str, message: String },
    #[error("{what}: no {kind} in the file")]
    Empty {
        what: &'static str,
        kind: &'static str,
    },
    #[error("the TLS configuration: {0}")]
    Config(String),
}

/// The one crypto provider of the process.
///
/// ring, which rustls 0.23.48 deprecated for its lack of post-quantum key exchange: the
/// provider rustls prefers, aws-lc-rs, is a cmake build of a C library that would add
/// minutes to every cold build, for traffic that stays inside a deployment.
#[allow(deprecated)]
pub fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn certificates(what: &'static str, pem: &[u8]) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let certs = CertificateDer::pem_slice_iter(pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| TlsError::Pem {
            what,
            message: e.to_string(),
        })?;
    if certs.is_empty() {
        return Err(TlsError::Empty {
            what,
            kind: "CERTIFICATE block",
        });
    }
    Ok(certs)
}

/// A server configuration from a certificate chain and its key (PEM: PKCS#8, PKCS#1 or
/// SEC1), speaking HTTP/1.1. With `client_ca`, a client must show a certificate that CA
/// signed, or its handshake fails.
pub fn server_config(
    cert_chain_pem: &[u8],
    key_pem: &[u8],
    client_ca_pem: Option<&[u8]>,
) -> Result<Arc<rustls::ServerConfig>, TlsError> {
    let chain = certificates("the certificate file", cert_chain_pem)?;
    let key = PrivateKeyDer::from_pem_slice(key_pem).map_err(|e| match e {
        rustls::pki_types::pem::Error::NoItemsFound => TlsError::Empty {
            what: "the key file",
            kind: "PRIVATE KEY block",
        },
        e => TlsError::Pem {
            what: "the key file",
            message: e.to_string(),
        },
    })?;
    let provider = provider();
    let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .map_err(|e| TlsError::Config(e.to_string()))?;
    let builder = match client_ca_pem {
        None => builder.with_no_client_auth(),
        Some(pem) => {
            let mut roots = rustls::RootCertStore::empty();
            for cert in certificates("the client CA file", pem)? {
                roots.add(cert).map_err(|e| TlsError::Pem {
                    what: "the client CA file",
                    message: e.to_string(),
                })?;
            }
            let verifier =
                rustls::server::WebPkiClientVerifier::builder_with_provider(roots.into(), provider)
                    .build()
                    .map_err(|e| TlsError::Config(e.to_string()))?;
            builder.with_client_cert_verifier(verifier)
        }
    };
    let mut config = builder
        .with_single_cert(chain, key)
        .map_err(|e| TlsError::Config(format!("the certificate and its key: {e}")))?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(config))
}
