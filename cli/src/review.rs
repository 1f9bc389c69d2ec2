//! `la3d review`: a running coordinator's review from the command line: open a dataset for
//! review, write its refined labels, print the review's report, and measure the review's
//! latencies (an edit's acknowledgement, the point cloud's load).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use la3d_api::{
    CameraBox, Client, ReviewChange, ReviewChangeBody, ReviewClaimBody, ReviewOrder,
    ReviewSubmitBody,
};

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct Target {
    /// The coordinator, e.g. `http://127.0.0.1:8080`.
    #[arg(long, env = "LA3D_COORDINATOR")]
    coordinator: String,
    /// An admin token (open, export, report) or an annotator token (export, report, bench).
    #[arg(long, env = "LA3D_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// The dataset's id.
    #[arg(long)]
    dataset: i64,
}

#[derive(clap::Subcommand)]
enum Command {
    /// Open the dataset for review (again: add what finished since).
    Open(Target),
    /// Write the review's outcome as COCO3D: rejected boxes and discarded images left
    /// out, refined and added boxes as people made them, each with its provenance.
    Export {
        #[command(flatten)]
        target: Target,
        /// Where to write the JSON.
        #[arg(long)]
        out: PathBuf,
        /// The pipeline's labels instead, untouched by the review.
        #[arg(long)]
        pseudo: bool,
    },
    /// The review's report: boxes by category and status, reasons, time spent.
    Report {
        #[command(flatten)]
        target: Target,
        /// The report as the API's JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Measure the review: `--edits` edits of one box, each timed until the coordinator
    /// acknowledges it (durable in the store), and `--loads` loads of the image's point
    /// cloud (fetched and decoded). Claims one image, undoes its edits afterwards and
    /// submits it (it leaves the review as it came, but done): run it on a copy.
    Bench {
        #[command(flatten)]
        target: Target,
        #[arg(long, default_value_t = 1000)]
        edits: usize,
        #[arg(long, default_value_t = 20)]
        loads: usize,
    },
}

pub fn run(args: &Args) -> Result<()> {
    tokio::runtime::Runtime::new()?.block_on(async {
        match &args.command {
            Command::Open(t) => {
                let changed = client(t)?.open_review(t.dataset).await?;
                println!(
                    "dataset {}: {} images entered the review",
                    t.dataset, changed.jobs
                );
            }
            Command::Export {
                target,
                out,
                pseudo,
            } => {
                let mut file = std::io::BufWriter::new(
                    std::fs::File::create(out)
                        .with_context(|| format!("creating {}", out.display()))?,
                );
                let bytes = client(target)?
                    .export_labels_into(target.dataset, !pseudo, &mut file)
                    .await?;
                std::io::Write::flush(&mut file)
                    .with_context(|| format!("writing {}", out.display()))?;
                eprintln!(
                    "{} labels of dataset {}: {bytes} bytes to {}",
                    if *pseudo { "pseudo" } else { "refined" },
                    target.dataset,
                    out.display()
                );
            }
            Command::Report { target, json } => {
                let report = client(target)?.review_report(target.dataset).await?;
                if *json {
                    println!("{}", serde_json::to_string_pretty(&report)?);
                } else {
                    print_report(&report);
                }
            }
            Command::Bench {
                target,
                edits,
                loads,
            } => bench(&client(target)?, target.dataset, *edits, *loads).await?,
        }
        Ok(())
    })
}

fn client(t: &Target) -> Result<Client> {
    Ok(Client::new(&t.coordinator, t.token.clone())?)
}

fn print_report(r: &la3d_api::ReviewReport) {
    println!(
        "dataset {}: {} images in review, {} done, {} held, {} discarded",
        r.dataset, r.images, r.images_done, r.images_held, r.images_discarded
    );
    println!(
        "{:<20} {:>7} {:>9} {:>8} {:>9} {:>6} {:>7}",
        "category", "pseudo", "accepted", "refined", "rejected", "added", "no box"
    );
    for c in &r.boxes {
        println!(
            "{:<20} {:>7} {:>9} {:>8} {:>9} {:>6} {:>7}",
            c.category, c.pseudo, c.accepted, c.refined, c.rejected, c.added, c.without_box
        );
    }
    for (what, reasons) in [
        ("rejected", &r.reject_reasons),
        ("discarded", &r.discard_reasons),
    ] {
        for (reason, n) in reasons {
            println!("{what}: {reason}: {n}");
        }
    }
    let per = |v: Option<f64>| v.map_or("-".to_string(), |ms| format!("{:.1} s", ms / 1e3));
    println!(
        "time: {:.1} min in all, {} per image, {} per box",
        r.time_ms as f64 / 60e3,
        per(r.ms_per_image),
        per(r.ms_per_box)
    );
}

/// The `q` quantile of sorted durations, milliseconds.
fn quantile_ms(sorted: &[Duration], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)].as_secs_f64() * 1e3
}

async fn bench(client: &Client, dataset: i64, edits: usize, loads: usize) -> Result<()> {
    if edits == 0 || loads == 0 {
        bail!("--edits and --loads must be at least 1");
    }
    let claimed = client
        .claim_review(
            dataset,
            &ReviewClaimBody {
                annotator: "la3d-review-bench".into(),
                order: ReviewOrder::Score,
            },
        )
        .await?;
    let Some(image) = claimed.image else {
        bail!("dataset {dataset} has no image left to review (open it, or use another)");
    };
    let token = image
        .lease_token
        .clone()
        .context("the claim's answer has no lease token")?;
    let Some((annotation, start)) = image
        .boxes
        .iter()
        .find_map(|b| b.current.map(|c| (b.annotation_id, c)))
    else {
        bail!("image {} has no box to edit", image.image_id);
    };

    let mut load_times = Vec::with_capacity(loads);
    let mut cloud = None;
    for _ in 0..loads {
        let t = Instant::now();
        let c = client.points(dataset, image.image_id, None).await?;
        load_times.push(t.elapsed());
        cloud = Some(c);
    }
    load_times.sort();

    let mut version = image.version;
    let mut ack_times = Vec::with_capacity(edits);
    for i in 0..edits {
        // A millimetre right and back, so the box ends where it began.
        let dx = if i % 2 == 0 { 1e-3 } else { 0.0 };
        let new_box = CameraBox {
            center_cam: [
                start.center_cam[0] + dx,
                start.center_cam[1],
                start.center_cam[2],
            ],
            ..start
        };
        let body = ReviewChangeBody {
            token: token.clone(),
            version,
            change: ReviewChange::Edit {
                annotation_id: annotation,
                new_box,
            },
        };
        let t = Instant::now();
        version = client
            .change_review(dataset, image.image_id, &body)
            .await?
            .version;
        ack_times.push(t.elapsed());
    }
    ack_times.sort();
    for _ in 0..edits {
        let body = ReviewChangeBody {
            token: token.clone(),
            version,
            change: ReviewChange::Undo,
        };
        version = client
            .change_review(dataset, image.image_id, &body)
            .await?
            .version;
    }
    client
        .submit_review(
            dataset,
            image.image_id,
            &ReviewSubmitBody {
                token,
                version,
                time_ms: 0,
            },
        )
        .await?;

    let (w, h, n) = cloud.map_or((0, 0, 0), |c| (c.width, c.height, c.positions.len()));
    println!(
        "review bench: dataset {dataset}, image {} ({w}x{h}, {n} points), {} edits, at {}",
        image.image_id,
        edits,
        client.base()
    );
    println!(
        "{:<34} {:>6} {:>9} {:>9} {:>9} {:>9}",
        "", "n", "p50 ms", "p95 ms", "p99 ms", "max ms"
    );
    for (what, times) in [
        ("edit acknowledged (durable)", &ack_times),
        ("point cloud fetched and decoded", &load_times),
    ] {
        println!(
            "{:<34} {:>6} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
            what,
            times.len(),
            quantile_ms(times, 0.5),
            quantile_ms(times, 0.95),
            quantile_ms(times, 0.99),
            quantile_ms(times, 1.0)
        );
    }
    println!(
        "goals: edit p99 < 50 ms: {}; point cloud p99 < 1000 ms: {}",
        if quantile_ms(&ack_times, 0.99) < 50.0 {
            "met"
        } else {
            "NOT met"
        },
        if quantile_ms(&load_times, 0.99) < 1000.0 {
            "met"
        } else {
            "NOT met"
        }
    );
    Ok(())
}
