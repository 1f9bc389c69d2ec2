//! A real S3-compatible server for tests: moto's server mode (PyPI `moto[server]`, in
//! `.cache/venv-moto`, which `scripts/setup-moto` installs), on a free loopback port.
//! Objects are put with plain unsigned HTTP (moto accepts it), not with la3d's own client,
//! so a test reads through la3d what another client wrote.

use std::io::{Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::process::{free_port, test_python, Proc};

pub struct Moto {
    pub port: u16,
    _server: Proc,
}

impl Moto {
    /// Starts a server; `None` when `LA3D_SKIP_S3=1` and no moto is installed.
    pub fn start() -> Option<Self> {
        let python = test_python(
            "LA3D_MOTO_PYTHON",
            "venv-moto",
            "LA3D_SKIP_S3",
            "scripts/setup-moto",
        )?;
        let port = free_port();
        let server = Proc(
            Command::new(python)
                .args([
                    "-m",
                    "moto.server",
                    "-H",
                    "127.0.0.1",
                    "-p",
                    &port.to_string(),
                ])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap_or_else(|e| panic!("starting moto: {e}")),
        );
        let moto = Self {
            port,
            _server: server,
        };
        let started = Instant::now();
        while moto.request("GET", "/", &[]).is_none() {
            assert!(
                started.elapsed() < Duration::from_secs(60),
                "moto did not answer on port {port} within a minute"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        Some(moto)
    }

    pub fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// The environment a la3d process reads the store's endpoint and credentials from.
    pub fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ENDPOINT", self.endpoint()),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_ACCESS_KEY_ID", "la3d-test".into()),
            ("AWS_SECRET_ACCESS_KEY", "la3d-test-secret".into()),
            ("AWS_REGION", "us-east-1".into()),
        ]
    }

    /// One HTTP/1.1 request; the status, or `None` when the server did not answer.
    pub fn request(&self, method: &str, path: &str, body: &[u8]) -> Option<u16> {
        let mut stream = std::net::TcpStream::connect(("127.0.0.1", self.port)).ok()?;
        stream
            .set_read_timeout(Some(Duration::from_secs(30)))
            .ok()?;
        let head = format!(
            "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
            self.port,
            body.len()
        );
        stream.write_all(head.as_bytes()).ok()?;
        stream.write_all(body).ok()?;
        let mut answer = Vec::new();
        stream.read_to_end(&mut answer).ok()?;
        let text = String::from_utf8_lossy(&answer);
        text.split(' ').nth(1)?.parse().ok()
    }

    pub fn create_bucket(&self, bucket: &str) {
        let status = self.request("PUT", &format!("/{bucket}"), &[]);
        assert_eq!(status, Some(200), "creating bucket {bucket}");
    }

    pub fn delete_bucket(&self, bucket: &str) -> Option<u16> {
        self.request("DELETE", &format!("/{bucket}"), &[])
    }

    pub fn put(&self, bucket: &str, key: &str, bytes: &[u8]) {
        let status = self.request("PUT", &format!("/{bucket}/{key}"), bytes);
        assert_eq!(status, Some(200), "putting {bucket}/{key}");
    }

    /// Every file under `dir`, as objects under `prefix` (keys with `/` separators).
    pub fn upload_dir(&self, bucket: &str, prefix: &str, dir: &Path) -> usize {
        let files = files_under(dir);
        for (key, path) in &files {
            self.put(
                bucket,
                &format!("{prefix}/{key}"),
                &std::fs::read(path).unwrap(),
            );
        }
        files.len()
    }
}

/// Every file under `dir` with its key: its path below `dir`, `/`-separated.
pub fn files_under(dir: &Path) -> Vec<(String, std::path::PathBuf)> {
    let mut files = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(folder) = stack.pop() {
        for entry in std::fs::read_dir(&folder).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            let key = path
                .strip_prefix(dir)
                .unwrap()
                .to_string_lossy()
                .replace('\\', "/");
            files.push((key, path));
        }
    }
    files
}

/// s3s-fs (crates.io), an S3 server over a folder that checks every request's signature
/// (moto accepts any credentials), on a free loopback port, with one access key.
pub struct S3sFs {
    pub port: u16,
    pub access_key: String,
    pub secret_key: String,
    _server: Proc,
    _root: crate::TempDir,
}

/// The keys every s3s-fs of the tests is started with.
pub const S3S_ACCESS_KEY: &str = "la3d-test";
pub const S3S_SECRET_KEY: &str = "la3d-test-secret";

impl S3sFs {
    /// The s3s-fs binary (`scripts/setup-s3s`, or `LA3D_S3S_FS`); `None` when
    /// `LA3D_SKIP_S3=1` and there is none.
    pub fn binary() -> Option<std::path::PathBuf> {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let bin = std::env::var_os("LA3D_S3S_FS").map_or_else(
            || repo.join(".cache/s3s-fs/bin/s3s-fs"),
            std::path::PathBuf::from,
        );
        if bin.is_file() {
            return Some(bin);
        }
        if std::env::var("LA3D_SKIP_S3").as_deref() == Ok("1") {
            eprintln!(
                "LA3D_SKIP_S3=1: skipping a test that needs {}",
                bin.display()
            );
            return None;
        }
        panic!(
            "no s3s-fs at {} (scripts/setup-s3s installs it; set LA3D_S3S_FS, or \
             LA3D_SKIP_S3=1 to skip)",
            bin.display()
        );
    }

    /// Starts a server; `None` when `LA3D_SKIP_S3=1` and no s3s-fs is installed
    /// (`scripts/setup-s3s`, or `LA3D_S3S_FS` naming the binary).
    pub fn start() -> Option<Self> {
        let bin = Self::binary()?;
        let root = crate::temp_dir("s3s-fs");
        let port = free_port();
        let (access_key, secret_key) = (S3S_ACCESS_KEY.to_string(), S3S_SECRET_KEY.to_string());
        let server = Proc(
            Command::new(&bin)
                .args(["--host", "127.0.0.1", "--port", &port.to_string()])
                .args(["--access-key", &access_key, "--secret-key", &secret_key])
                .arg(&*root)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap_or_else(|e| panic!("starting {}: {e}", bin.display())),
        );
        let started = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "s3s-fs did not listen on port {port} within 30 s"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        Some(Self {
            port,
            access_key,
            secret_key,
            _server: server,
            _root: root,
        })
    }

    /// A bucket is a folder under the server's root.
    pub fn create_bucket(&self, bucket: &str) {
        std::fs::create_dir_all(self._root.join(bucket)).unwrap();
    }

    /// The data plane's S3 settings for this server with `secret` as the secret key.
    pub fn options(&self, access_key: &str, secret: &str) -> Vec<(String, String)> {
        vec![
            (
                "aws_endpoint".into(),
                format!("http://127.0.0.1:{}", self.port),
            ),
            ("aws_allow_http".into(), "true".into()),
            ("aws_access_key_id".into(), access_key.into()),
            ("aws_secret_access_key".into(), secret.into()),
            ("aws_region".into(), "us-east-1".into()),
        ]
    }
}

/// What [`FaultProxy`] does with one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// Forwarded, and the answer passed back whole.
    Pass,
    /// Answered 503 `SlowDown`, as S3 throttles.
    SlowDown,
    /// Forwarded, and the connection cut halfway through the answer.
    Cut,
    /// Answered 404 `NoSuchBucket`, as for a bucket deleted mid-run.
    NoSuchBucket,
}

pub type FaultRule = dyn Fn(&str, usize) -> Fault + Send + Sync;

/// An HTTP proxy in front of [`Moto`] that throttles or cuts the requests its rule picks
/// (the rule sees the request line and the request's number, from 0).
pub struct FaultProxy {
    pub port: u16,
    /// Requests seen, and faults made.
    pub requests: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    pub faults: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

fn read_request(stream: &mut std::net::TcpStream) -> Option<(String, Vec<u8>)> {
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        if stream.read(&mut byte).ok()? == 0 {
            return None;
        }
        head.push(byte[0]);
    }
    let text = String::from_utf8_lossy(&head).to_string();
    let length = text
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.eq_ignore_ascii_case("content-length")
                .then(|| v.trim().parse::<usize>().ok())
                .flatten()
        })
        .unwrap_or(0);
    let mut body = vec![0u8; length];
    stream.read_exact(&mut body).ok()?;
    // The upstream closes after its answer, so the answer ends where the stream does.
    let head: String = text
        .split("\r\n")
        .filter(|l| !l.to_ascii_lowercase().starts_with("connection:"))
        .filter(|l| !l.is_empty())
        .map(|l| format!("{l}\r\n"))
        .collect::<String>()
        + "Connection: close\r\n\r\n";
    let mut request = head.into_bytes();
    request.extend(body);
    Some((text.lines().next().unwrap_or("").to_string(), request))
}

impl FaultProxy {
    pub fn start(upstream: &Moto, rule: std::sync::Arc<FaultRule>) -> Self {
        use std::sync::atomic::Ordering;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let upstream = upstream.port;
        let requests = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let faults = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let (seen, made) = (requests.clone(), faults.clone());
        std::thread::spawn(move || {
            for stream in listener.incoming() {
                let Ok(mut client) = stream else { continue };
                let (rule, seen, made) = (rule.clone(), seen.clone(), made.clone());
                std::thread::spawn(move || loop {
                    let Some((line, request)) = read_request(&mut client) else {
                        return;
                    };
                    let fault = rule(&line, seen.fetch_add(1, Ordering::SeqCst));
                    if fault != Fault::Pass {
                        made.fetch_add(1, Ordering::SeqCst);
                    }
                    let refusal = match fault {
                        Fault::SlowDown => Some((
                            "503 Slow Down",
                            "SlowDown",
                            "Please reduce your request rate.",
                        )),
                        Fault::NoSuchBucket => Some((
                            "404 Not Found",
                            "NoSuchBucket",
                            "The specified bucket does not exist",
                        )),
                        Fault::Pass | Fault::Cut => None,
                    };
                    if let Some((status, code, message)) = refusal {
                        let body = format!("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<Error><Code>{code}</Code><Message>{message}</Message></Error>");
                        // A HEAD answer has headers only, as S3's.
                        let shown = if line.starts_with("HEAD ") {
                            ""
                        } else {
                            body.as_str()
                        };
                        let answer = format!(
                            "HTTP/1.1 {status}\r\nContent-Type: application/xml\r\nContent-Length: {}\r\n\r\n{shown}",
                            body.len()
                        );
                        if client.write_all(answer.as_bytes()).is_err() {
                            return;
                        }
                        continue;
                    }
                    let Ok(mut up) = std::net::TcpStream::connect(("127.0.0.1", upstream)) else {
                        return;
                    };
                    let mut answer = Vec::new();
                    if up.write_all(&request).is_err() || up.read_to_end(&mut answer).is_err() {
                        return;
                    }
                    let end = if fault == Fault::Cut {
                        answer.len() / 2
                    } else {
                        answer.len()
                    };
                    let _ = client.write_all(&answer[..end]);
                    // The answer said `Connection: close`: this connection is done.
                    return;
                });
            }
        });
        Self {
            port,
            requests,
            faults,
        }
    }

    /// [`Moto::env`] with this proxy as the endpoint.
    pub fn env(&self, moto: &Moto) -> Vec<(&'static str, String)> {
        moto.env()
            .into_iter()
            .map(|(k, v)| {
                if k == "AWS_ENDPOINT" {
                    (k, format!("http://127.0.0.1:{}", self.port))
                } else {
                    (k, v)
                }
            })
            .collect()
    }
}
