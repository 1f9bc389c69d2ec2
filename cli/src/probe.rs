//! `la3d probe URL`: exits 0 when the URL answers 200, for container healthchecks in an
//! image that has no HTTP client of its own (the compose file probes the coordinator's
//! `/readyz`, which fails while the store does not answer).

use anyhow::{bail, Context, Result};

#[derive(clap::Args)]
pub struct Args {
    /// E.g. http://127.0.0.1:8080/readyz
    url: String,
    /// Give up after this long.
    #[arg(long, default_value_t = 5.0)]
    timeout_seconds: f64,
}

pub fn run(args: &Args) -> Result<()> {
    let timeout = crate::seconds("timeout-seconds", args.timeout_seconds)?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let status = runtime.block_on(async {
        reqwest::Client::builder()
            .timeout(timeout)
            .build()?
            .get(&args.url)
            .send()
            .await
            .map(|r| r.status())
    });
    let status = status.with_context(|| format!("probing {}", args.url))?;
    if status != reqwest::StatusCode::OK {
        bail!("{} answered {status}", args.url);
    }
    Ok(())
}
