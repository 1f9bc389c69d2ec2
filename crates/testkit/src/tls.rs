//! A certificate authority of a test's own: a CA, a server certificate for given names
//! and addresses, and a client certificate, as PEM files in a folder (rcgen).

use std::path::{Path, PathBuf};

use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair, KeyUsagePurpose};

/// The files of a [`TestCa`].
pub struct TestCa {
    /// The CA's certificate: what clients trust.
    pub ca: PathBuf,
    pub server_cert: PathBuf,
    pub server_key: PathBuf,
    pub client_cert: PathBuf,
    pub client_key: PathBuf,
    /// A second CA that signed nothing here: trusting it must fail.
    pub other_ca: PathBuf,
}

fn ca(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params
        .distinguished_name
        .push(rcgen::DnType::CommonName, name);
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    CertifiedIssuer::self_signed(params, KeyPair::generate().unwrap()).unwrap()
}

impl TestCa {
    /// A CA in `dir`, its server certificate valid for `names` (DNS names or IP addresses).
    pub fn create(dir: &Path, names: &[&str]) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let issuer = ca("la3d test CA");
        let write = |name: &str, text: &str| {
            let path = dir.join(name);
            std::fs::write(&path, text).unwrap();
            path
        };
        let leaf = |names: Vec<String>, purpose: rcgen::ExtendedKeyUsagePurpose| {
            let mut params = CertificateParams::new(names).unwrap();
            params.extended_key_usages = vec![purpose];
            let key = KeyPair::generate().unwrap();
            let cert = params.signed_by(&key, &issuer).unwrap();
            (cert.pem(), key.serialize_pem())
        };
        let (server_cert, server_key) = leaf(
            names.iter().map(|n| n.to_string()).collect(),
            rcgen::ExtendedKeyUsagePurpose::ServerAuth,
        );
        let (client_cert, client_key) = leaf(
            vec!["la3d-worker".into()],
            rcgen::ExtendedKeyUsagePurpose::ClientAuth,
        );
        write("ca.pem", &issuer.pem());
        write("server.pem", &server_cert);
        write("server.key", &server_key);
        write("client.pem", &client_cert);
        write("client.key", &client_key);
        write("other-ca.pem", &ca("another CA").pem());
        Self::at(dir)
    }

    /// The files of a CA [`TestCa::create`] made in `dir`.
    pub fn at(dir: &Path) -> Self {
        Self {
            ca: dir.join("ca.pem"),
            server_cert: dir.join("server.pem"),
            server_key: dir.join("server.key"),
            client_cert: dir.join("client.pem"),
            client_key: dir.join("client.key"),
            other_ca: dir.join("other-ca.pem"),
        }
    }

    /// The client certificate and its key in one PEM, as a client presents them.
    pub fn client_identity(&self) -> Vec<u8> {
        [Self::read(&self.client_cert), Self::read(&self.client_key)].join(&b'\n')
    }

    pub fn read(path: &Path) -> Vec<u8> {
        std::fs::read(path).unwrap()
    }
}

/// A rustls server configuration from a certificate chain and key in PEM files.
pub fn server_config(cert: &Path, key: &Path) -> std::sync::Arc<rustls::ServerConfig> {
    use rustls::pki_types::pem::PemObject;
    let chain = rustls::pki_types::CertificateDer::pem_file_iter(cert)
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap();
    let key = rustls::pki_types::PrivateKeyDer::from_pem_file(key).unwrap();
    #[allow(deprecated)]
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_no_client_auth()
        .with_single_cert(chain, key)
        .unwrap();
    std::sync::Arc::new(config)
}

/// HTTPS in front of a plain-HTTP server on loopback (an S3 server that speaks no TLS, as
/// a private endpoint behind a company CA would be reached): each connection's TLS ends
/// here and its bytes go on to `upstream_port`, unchanged.
pub struct TlsFront {
    pub port: u16,
}

impl TlsFront {
    pub fn start(upstream_port: u16, ca: &TestCa) -> Self {
        let config = server_config(&ca.server_cert, &ca.server_key);
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("a tokio runtime for the TLS front");
            rt.block_on(async move {
                let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                    .await
                    .expect("a loopback port");
                let _ = tx.send(listener.local_addr().expect("the bound address").port());
                let acceptor = tokio_rustls::TlsAcceptor::from(config);
                while let Ok((stream, _)) = listener.accept().await {
                    let acceptor = acceptor.clone();
                    tokio::spawn(async move {
                        // A client that refuses the certificate ends here; nothing to do.
                        let Ok(mut tls) = acceptor.accept(stream).await else {
                            return;
                        };
                        let Ok(mut upstream) =
                            tokio::net::TcpStream::connect(("127.0.0.1", upstream_port)).await
                        else {
                            return;
                        };
                        let _ = tokio::io::copy_bidirectional(&mut tls, &mut upstream).await;
                    });
                }
            });
        });
        Self {
            port: rx.recv().expect("the TLS front's port"),
        }
    }
}
