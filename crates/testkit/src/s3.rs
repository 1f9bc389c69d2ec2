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
        let mut count = 0;
        let mut stack = vec![dir.to_path_buf()];
        while let Some(folder) = stack.pop() {
            for entry in std::fs::read_dir(&folder).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    stack.push(path);
                    continue;
                }
                let relative = path
                    .strip_prefix(dir)
                    .unwrap()
                    .to_string_lossy()
                    .replace('\\', "/");
                self.put(
                    bucket,
                    &format!("{prefix}/{relative}"),
                    &std::fs::read(&path).unwrap(),
                );
                count += 1;
            }
        }
        count
    }
}
