//! OpenTelemetry traces: with `--otlp-endpoint` (or `OTEL_EXPORTER_OTLP_ENDPOINT`) every
//! span at `info` and above (a coordinator's requests, a worker's jobs) is exported over
//! OTLP/HTTP (protobuf) to `ENDPOINT/v1/traces`, and W3C trace context goes with a
//! worker's calls, so a job and the requests it made are one trace. The exporter's own
//! settings (`OTEL_EXPORTER_OTLP_HEADERS`, `_TIMEOUT`, `OTEL_SERVICE_NAME`, `OTEL_BSP_*`)
//! are the SDK's, read from the environment as every OpenTelemetry SDK does.

use std::sync::OnceLock;

use opentelemetry::trace::TracerProvider as _;
use opentelemetry_otlp::WithExportConfig;
use opentelemetry_sdk::trace::SdkTracerProvider;

/// Where spans go and what the process is called there; set once, from the command line.
pub struct Settings {
    pub endpoint: reqwest::Url,
    pub service: String,
}

/// The target of spans that last as long as the process (a worker's): they carry the log's
/// fields but are no trace of their own, else every job and claim of a week-long worker
/// would be one trace. Their children (a worker's jobs) start traces.
pub const LIFETIME: &str = "la3d::lifetime";

static SETTINGS: OnceLock<Settings> = OnceLock::new();
static PROVIDER: OnceLock<SdkTracerProvider> = OnceLock::new();

pub fn configure(settings: Settings) {
    let _ = SETTINGS.set(settings);
}

/// A collector's base URL: `http://` or `https://` with a host.
pub fn endpoint(text: &str) -> Result<reqwest::Url, String> {
    let url = reqwest::Url::parse(text).map_err(|e| format!("{text:?} is not a URL: {e}"))?;
    if !matches!(url.scheme(), "http" | "https") || url.host_str().is_none() {
        return Err(format!(
            "{text:?}: an OTLP/HTTP collector's base URL is http:// or https:// with a host \
             (spans go to its /v1/traces)"
        ));
    }
    Ok(url)
}

/// The tracing layer that exports spans, when an endpoint was given. Built once: a second
/// call (la3d demo runs several subcommands) gets `None`, the first subscriber staying.
pub fn layer<S>() -> Option<impl tracing_subscriber::Layer<S>>
where
    S: tracing::Subscriber + for<'span> tracing_subscriber::registry::LookupSpan<'span>,
{
    let settings = SETTINGS.get()?;
    if PROVIDER.get().is_some() {
        return None;
    }
    let traces = format!(
        "{}/v1/traces",
        settings.endpoint.as_str().trim_end_matches('/')
    );
    let exporter = match opentelemetry_otlp::SpanExporter::builder()
        .with_http()
        .with_endpoint(traces.as_str())
        .build()
    {
        Ok(exporter) => exporter,
        Err(e) => {
            eprintln!("warning: no OpenTelemetry export to {traces}: {e}");
            return None;
        }
    };
    let mut resource = opentelemetry_sdk::Resource::builder();
    if std::env::var_os("OTEL_SERVICE_NAME").is_none() {
        resource = resource.with_service_name(settings.service.clone());
    }
    let provider = SdkTracerProvider::builder()
        .with_batch_exporter(exporter)
        .with_resource(resource.build())
        .build();
    let tracer = provider.tracer("la3d");
    let _ = PROVIDER.set(provider);
    opentelemetry::global::set_text_map_propagator(
        opentelemetry_sdk::propagation::TraceContextPropagator::new(),
    );
    Some(tracing_opentelemetry::layer().with_tracer(tracer))
}

/// Sends the spans still held and stops the exporter (at the end of a command: a
/// coordinator's last requests before SIGTERM are in the collector once it exits).
pub fn shutdown() {
    if let Some(provider) = PROVIDER.get() {
        if let Err(e) = provider.shutdown() {
            eprintln!("warning: the last OpenTelemetry spans were not all sent: {e}");
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_endpoint_is_an_http_base_url_with_a_host() {
        assert!(super::endpoint("http://collector:4318").is_ok());
        assert!(super::endpoint("https://collector.example/otlp/").is_ok());
        for bad in [
            "collector:4318",
            "ftp://collector",
            "file:///tmp/x",
            "http://",
            "",
        ] {
            let e = super::endpoint(bad).err();
            assert!(e.is_some_and(|e| e.contains(bad)), "{bad:?} was taken");
        }
    }
}
