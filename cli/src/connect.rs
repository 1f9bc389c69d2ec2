//! How the CLI's clients (`la3d work`, `la3d review`) reach an `https://` coordinator.

use std::path::PathBuf;

use anyhow::{Context, Result};
use la3d_api::client::ClientTls;

#[derive(clap::Args, Clone, Default)]
pub struct TlsArgs {
    /// HTTPS: trust only the certificate authorities in this PEM file for the
    /// coordinator's certificate (a private CA), instead of the system's roots.
    #[arg(long, env = "LA3D_CA_CERT")]
    pub ca_cert: Option<PathBuf>,
    /// HTTPS with client certificates: this client's certificate chain, PEM (with
    /// --client-key), for a coordinator started with --tls-client-ca.
    #[arg(long, env = "LA3D_CLIENT_CERT", requires = "client_key")]
    pub client_cert: Option<PathBuf>,
    /// The client certificate's private key, PEM.
    #[arg(long, env = "LA3D_CLIENT_KEY", requires = "client_cert")]
    pub client_key: Option<PathBuf>,
}

fn read(flag: &str, path: &std::path::Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("{flag} {}", path.display()))
}

impl TlsArgs {
    pub fn load(&self) -> Result<ClientTls> {
        let ca_pem = match &self.ca_cert {
            Some(path) => Some(read("--ca-cert", path)?),
            None => None,
        };
        let identity_pem = match (&self.client_cert, &self.client_key) {
            (Some(cert), Some(key)) => {
                let mut pem = read("--client-cert", cert)?;
                pem.push(b'\n');
                pem.extend(read("--client-key", key)?);
                Some(pem)
            }
            _ => None,
        };
        Ok(ClientTls {
            ca_pem,
            identity_pem,
        })
    }
}
