//! A real OpenTelemetry collector for the tests: rotel's agent (`scripts/setup-rotel`, or
//! `LA3D_ROTEL` naming the binary), receiving OTLP on loopback and writing every span it
//! receives to its debug log, which [`Collector::spans`] reads back.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::process::{free_port, Proc};
use crate::TempDir;

/// One span as the collector received it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Span {
    /// The sender's `service.name`.
    pub service: String,
    pub trace_id: String,
    /// Empty for a trace's root.
    pub parent_id: String,
    pub id: String,
    pub name: String,
    /// Each attribute's value as the collector prints it (`Str(x)`, `Int(3)`).
    pub attributes: BTreeMap<String, String>,
}

impl Span {
    /// A string or integer attribute's value, without its type.
    pub fn attribute(&self, key: &str) -> Option<&str> {
        let raw = self.attributes.get(key)?;
        let open = raw.find('(')?;
        raw.strip_suffix(')').map(|r| &r[open + 1..])
    }
}

pub struct Collector {
    port: u16,
    log: PathBuf,
    _agent: Proc,
    _dir: TempDir,
}

impl Collector {
    /// The agent's binary; the test fails saying how to install one when there is none.
    pub fn binary() -> PathBuf {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let bin = std::env::var_os("LA3D_ROTEL")
            .map_or_else(|| repo.join(".cache/rotel/rotel-agent"), PathBuf::from);
        assert!(
            bin.is_file(),
            "no OpenTelemetry collector at {} (scripts/setup-rotel installs rotel's; or set \
             LA3D_ROTEL)",
            bin.display()
        );
        bin
    }

    /// Starts a collector that keeps nothing but its debug log of spans.
    pub fn start() -> Self {
        let bin = Self::binary();
        let dir = crate::temp_dir("otel");
        let log = dir.join("spans.log");
        let (http, grpc) = (free_port(), free_port());
        let out = std::fs::File::create(&log).unwrap();
        let agent = Proc(
            Command::new(&bin)
                .args(["start", "--exporter", "blackhole"])
                .args(["--debug-log", "traces", "--debug-log-verbosity", "detailed"])
                .arg("--otlp-http-endpoint")
                .arg(format!("127.0.0.1:{http}"))
                .arg("--otlp-grpc-endpoint")
                .arg(format!("127.0.0.1:{grpc}"))
                .stdout(out)
                .stderr(Stdio::null())
                .spawn()
                .unwrap_or_else(|e| panic!("starting {}: {e}", bin.display())),
        );
        let started = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", http)).is_err() {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "the collector did not listen on port {http} within 30 s"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        Self {
            port: http,
            log,
            _agent: agent,
            _dir: dir,
        }
    }

    /// The OTLP/HTTP base URL (`--otlp-endpoint`).
    pub fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// Every span received so far.
    pub fn spans(&self) -> Vec<Span> {
        parse_debug_log(&std::fs::read_to_string(&self.log).unwrap_or_default())
    }
}

/// The spans in rotel's detailed debug log: `ResourceSpans #N` blocks, each with its
/// resource's attributes, then `Span #K` blocks of `Field : value` lines and `-> key: value`
/// attributes.
pub fn parse_debug_log(text: &str) -> Vec<Span> {
    #[derive(PartialEq)]
    enum In {
        Resource,
        Span,
        Other,
    }
    let mut spans: Vec<Span> = Vec::new();
    let mut service = String::new();
    let mut at = In::Other;
    for line in text.lines() {
        let trimmed = line.trim();
        if trimmed.starts_with("ResourceSpans #") {
            service.clear();
            at = In::Resource;
        } else if trimmed.starts_with("Span #") {
            spans.push(Span {
                service: service.clone(),
                trace_id: String::new(),
                parent_id: String::new(),
                id: String::new(),
                name: String::new(),
                attributes: BTreeMap::new(),
            });
            at = In::Span;
        } else if trimmed.starts_with("ScopeSpans #") || trimmed.starts_with("Events:") {
            at = In::Other;
        } else if let Some(attribute) = trimmed.strip_prefix("-> ") {
            let Some((key, value)) = attribute.split_once(": ") else {
                continue;
            };
            match at {
                In::Resource if key == "service.name" => {
                    service = value
                        .strip_prefix("Str(")
                        .and_then(|v| v.strip_suffix(')'))
                        .unwrap_or(value)
                        .to_string();
                }
                In::Span => {
                    if let Some(span) = spans.last_mut() {
                        span.attributes.insert(key.to_string(), value.to_string());
                    }
                }
                _ => {}
            }
        } else if at == In::Span {
            let Some((field, value)) = trimmed.split_once(':') else {
                continue;
            };
            let Some(span) = spans.last_mut() else {
                continue;
            };
            let value = value.trim().to_string();
            match field.trim() {
                "Trace ID" => span.trace_id = value,
                "Parent ID" => span.parent_id = value,
                "ID" => span.id = value,
                "Name" => span.name = value,
                _ => {}
            }
        }
    }
    spans
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shape of the log as rotel 0.0.1a15 writes it (two resources, one span each).
    #[test]
    fn reads_spans_and_their_services_from_the_debug_log() {
        let log = "\
ResourceSpans #0
Resource SchemaURL: 
Resource attributes:
     -> service.name: Str(la3d-work)
ScopeSpans #0
ScopeSpans SchemaURL: 
Span #0
    Trace ID       : 5b8efff798038103d269b633813fc60c
    Parent ID      : 
    ID             : eee19b7ec3c1b174
    Name           : job
    Kind           : SPAN_KIND_INTERNAL
Start time: 1
End time: 2
Attributes:
     -> id: Int(7)
     -> kind: Str(scene)
ResourceSpans #0
Resource attributes:
     -> service.name: Str(la3d-serve)
ScopeSpans #0
Span #0
    Trace ID       : 5b8efff798038103d269b633813fc60c
    Parent ID      : eee19b7ec3c1b174
    ID             : 0000000000000001
    Name           : request
Attributes:
     -> path: Str(/v1/jobs/7/complete)
";
        let spans = parse_debug_log(log);
        assert_eq!(spans.len(), 2);
        assert_eq!(spans[0].service, "la3d-work");
        assert_eq!(spans[0].parent_id, "");
        assert_eq!(spans[0].attribute("id"), Some("7"));
        assert_eq!(spans[0].attribute("kind"), Some("scene"));
        assert_eq!(spans[1].service, "la3d-serve");
        assert_eq!(spans[1].parent_id, spans[0].id);
        assert_eq!(spans[1].trace_id, spans[0].trace_id);
        assert_eq!(spans[1].attribute("path"), Some("/v1/jobs/7/complete"));
    }
}
