//! `la3d review`: a running coordinator's review from the command line: open a dataset for
//! review, write its refined labels, print the review's report, and measure the review's
//! latencies (an edit's acknowledgement, the point cloud's load).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use la3d_api::{
    BoxStatus, CameraBox, Client, DiscardReason, RejectReason, ReviewChange, ReviewChangeBody,
    ReviewClaimBody, ReviewOrder, ReviewSubmitBody,
};
use la3d_formats::annotator as tool;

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
    #[command(flatten)]
    tls: crate::connect::TlsArgs,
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
        /// Where to write the JSON: a file, or an object-store URL (`s3://bucket/key`, with
        /// the endpoint and credentials of the environment, as `la3d work` reads).
        #[arg(long)]
        out: PathBuf,
        /// The pipeline's labels instead, untouched by the review.
        #[arg(long, conflicts_with = "reviewed_only")]
        pseudo: bool,
        /// The images submitted in the review alone (others are left out, not exported
        /// with their pseudo labels).
        #[arg(long)]
        reviewed_only: bool,
    },
    /// The review's report: boxes by category and status, reasons, time spent.
    Report {
        #[command(flatten)]
        target: Target,
        /// The report as the API's JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Write the dataset's images under review in the layout of the LabelAny3D authors'
    /// refinement tool (3d_annotator): per image a folder named by its COCO image id (as
    /// the authors' sample is; file stems repeat across folders) with
    /// `cam_params.json`, `input.png`, `depth_scene.ply` (the scene's points, camera
    /// frame), `3dbbox.json` (its boxes as the review has them, `obj_id` the COCO
    /// annotation id) and `la3d_image.json` (which dataset and image it is).
    AnnotatorExport {
        #[command(flatten)]
        target: Target,
        /// The tool's data folder (its `public/assets/val/`); created.
        #[arg(long)]
        out: PathBuf,
        /// At most this many points per scene.
        #[arg(long, default_value_t = 1_000_000)]
        max_points: u64,
    },
    /// Read back what the tool wrote in a folder `annotator-export` made: each image with
    /// a `3dbox_refined.json` or a `deleted.json` is claimed, its boxes accepted (the same
    /// box), refined (another one, rebuilt from the corners), added, or rejected (left
    /// out of the file), or the image discarded, as events under the annotator's name
    /// (`annotation_meta.json`'s, else `--annotator`), then submitted with the time the
    /// tool counted. An image held by someone else or already done is reported and left.
    AnnotatorImport {
        #[command(flatten)]
        target: Target,
        #[arg(long)]
        dir: PathBuf,
        /// Who made the edits, when the folder's annotation_meta.json does not say.
        #[arg(long, default_value = "3d_annotator")]
        annotator: String,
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
                reviewed_only,
            } => {
                let client = client(target)?;
                let labels = match (pseudo, reviewed_only) {
                    (true, _) => la3d_api::client::Labels::Pseudo,
                    (false, true) => la3d_api::client::Labels::ReviewedOnly,
                    (false, false) => la3d_api::client::Labels::Refined,
                };
                let destination = out.to_string_lossy();
                let bytes = if la3d_data::is_url(&destination) {
                    // Streamed up in parts as it comes: memory stays flat whatever the size,
                    // and a failed export leaves no object behind.
                    let mut object = la3d_data::global()?.writer(&destination)?;
                    let bytes = client
                        .export_labels_into(target.dataset, labels, &mut object)
                        .await?;
                    object.finish()?;
                    bytes
                } else {
                    let mut file = std::io::BufWriter::new(
                        std::fs::File::create(out)
                            .with_context(|| format!("creating {}", out.display()))?,
                    );
                    let bytes = client
                        .export_labels_into(target.dataset, labels, &mut file)
                        .await?;
                    std::io::Write::flush(&mut file)
                        .with_context(|| format!("writing {}", out.display()))?;
                    bytes
                };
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
            Command::AnnotatorExport {
                target,
                out,
                max_points,
            } => annotator_export(&client(target)?, target.dataset, out, *max_points).await?,
            Command::AnnotatorImport {
                target,
                dir,
                annotator,
            } => annotator_import(&client(target)?, target.dataset, dir, annotator).await?,
        }
        Ok(())
    })
}

fn client(t: &Target) -> Result<Client> {
    Ok(Client::with_tls(
        &t.coordinator,
        t.token.clone(),
        std::time::Duration::from_secs(30),
        &t.tls.load()?,
    )?)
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
    let Some(q) = &r.quality else {
        println!("pseudo-label quality: no image submitted yet");
        return;
    };
    let iou = |v: Option<f64>| v.map_or("-".to_string(), |m| format!("{m:.3}"));
    println!(
        "pseudo-label quality against the review ({} images, {} kept boxes, {} pseudo boxes): \
         AP3D {:.1} (AP15 {:.1}, AP25 {:.1}, AP50 {:.1}), AR3D {:.1}, mean IoU {}",
        q.images,
        q.ground_truth,
        q.predictions,
        q.ap3d,
        q.ap3d_15,
        q.ap3d_25,
        q.ap3d_50,
        q.ar3d,
        iou(q.mean_iou)
    );
    println!(
        "{:<20} {:>6} {:>6} {:>7} {:>7} {:>9}",
        "category", "kept", "pseudo", "AP3D", "AR3D", "mean IoU"
    );
    for c in &q.categories {
        println!(
            "{:<20} {:>6} {:>6} {:>7.1} {:>7.1} {:>9}",
            c.category,
            c.ground_truth,
            c.predictions,
            c.ap3d,
            c.ar3d,
            iou(c.mean_iou)
        );
    }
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
                image: None,
                reopen: false,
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

/// Which dataset and image a folder of the tool's layout is (written beside its files).
const IMAGE_FILE: &str = "la3d_image.json";

fn to_box(b: &CameraBox) -> Result<la3d_geometry::Box3D> {
    Ok(la3d_geometry::Box3D::from_omni3d(
        b.center_cam,
        b.dimensions,
        b.r_cam,
        1e-6,
    )?)
}

fn write(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

async fn annotator_export(
    client: &Client,
    dataset: i64,
    out: &std::path::Path,
    max_points: u64,
) -> Result<()> {
    let mut labels = Vec::new();
    client.export_into(dataset, &mut labels).await?;
    let file = la3d_formats::coco3d::parse_coco3d("export", &labels)?;
    let mut written = 0;
    for image in &file.images {
        let Some(image_id) = image.coco_image_id.and_then(|i| i64::try_from(i).ok()) else {
            continue;
        };
        let review = match client.review_image(dataset, image_id).await {
            Ok(r) => r,
            // Not in the review (it finished after the review was opened): open it again.
            Err(e) if e.status() == Some(404) => continue,
            Err(e) => return Err(e.into()),
        };
        if review.discarded.is_some() {
            continue;
        }
        let dir = out.join(image_id.to_string());
        // A folder of another dataset's image (an earlier export into the same folder) is
        // not overwritten: importing it would then edit the wrong image.
        if let Some(bytes) = read_if_there(&dir.join(IMAGE_FILE))? {
            let which: serde_json::Value = serde_json::from_slice(&bytes).unwrap_or_default();
            if which["dataset"].as_i64() != Some(dataset)
                || which["image_id"].as_i64() != Some(image_id)
            {
                bail!(
                    "{}: already holds {which} from another export, not dataset {dataset}'s \
                     image {image_id}: export into an empty folder",
                    dir.join(IMAGE_FILE).display()
                );
            }
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let boxes = review
            .boxes
            .iter()
            .filter(|b| b.status != BoxStatus::Rejected)
            .filter_map(|b| {
                let current = b.current.as_ref()?;
                Some(to_box(current).map(|x| {
                    tool::AnnotatorBox::from_box(&b.annotation_id.to_string(), &b.category_name, &x)
                }))
            })
            .collect::<Result<Vec<_>>>()?;
        write(&dir.join(tool::BOXES_FILE), &serde_json::to_vec(&boxes)?)?;
        write(
            &dir.join(tool::CAMERA_FILE),
            &tool::cam_params_json(image.k, image.width, image.height),
        )?;
        write(
            &dir.join(tool::IMAGE_FILE),
            &client.source_png(dataset, image_id).await?,
        )?;
        let cloud = client.points(dataset, image_id, Some(max_points)).await?;
        write(
            &dir.join(tool::POINTS_FILE),
            &la3d_render::points_ply(&cloud.positions, &cloud.colours),
        )?;
        write(
            &dir.join(IMAGE_FILE),
            &serde_json::to_vec(&serde_json::json!({"dataset": dataset, "image_id": image_id}))?,
        )?;
        written += 1;
    }
    eprintln!(
        "{written} images of dataset {dataset} written for 3d_annotator under {}",
        out.display()
    );
    Ok(())
}

/// What one folder's import did.
#[derive(Default)]
struct Imported {
    accepted: usize,
    refined: usize,
    added: usize,
    rejected: usize,
    discarded: bool,
}

fn read_if_there(path: &std::path::Path) -> Result<Option<Vec<u8>>> {
    match std::fs::read(path) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(anyhow::anyhow!("{}: {e}", path.display())),
    }
}

async fn annotator_import(
    client: &Client,
    dataset: i64,
    dir: &std::path::Path,
    fallback: &str,
) -> Result<()> {
    let mut folders: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(IMAGE_FILE).is_file())
        .collect();
    folders.sort();
    let (mut done, mut problems) = (0, Vec::new());
    for folder in &folders {
        match import_folder(client, dataset, folder, fallback).await {
            Ok(Some(i)) => {
                done += 1;
                println!(
                    "{}: {}",
                    folder.display(),
                    if i.discarded {
                        "discarded".to_string()
                    } else {
                        format!(
                            "{} accepted, {} refined, {} added, {} rejected",
                            i.accepted, i.refined, i.added, i.rejected
                        )
                    }
                );
            }
            Ok(None) => {}
            Err(e) => problems.push(format!("{}: {e:#}", folder.display())),
        }
    }
    eprintln!("{done} images imported from {}", dir.display());
    if !problems.is_empty() {
        bail!(
            "{} folders not imported:\n{}",
            problems.len(),
            problems.join("\n")
        );
    }
    Ok(())
}

/// The box of `boxes` a refined file's record names by its `obj_id`.
fn annotation_in<'a>(
    file: &std::path::Path,
    index: usize,
    obj_id: &str,
    boxes: &'a [la3d_api::ReviewedBox],
    image: i64,
) -> Result<&'a la3d_api::ReviewedBox> {
    let annotation: i64 = obj_id.parse().with_context(|| {
        format!(
            "{}: record {index}: field `obj_id`: {obj_id:?} is not an annotation id",
            file.display()
        )
    })?;
    boxes
        .iter()
        .find(|x| x.annotation_id == annotation)
        .with_context(|| {
            format!(
                "{}: record {index}: field `obj_id`: annotation {annotation} is not in image {image}",
                file.display()
            )
        })
}

/// One folder: `None` when the tool wrote nothing there.
async fn import_folder(
    client: &Client,
    dataset: i64,
    folder: &std::path::Path,
    fallback: &str,
) -> Result<Option<Imported>> {
    let refined_path = folder.join(tool::REFINED_FILE);
    let refined = read_if_there(&refined_path)?;
    let deleted = folder.join(tool::DELETED_FILE).is_file();
    if refined.is_none() && !deleted {
        return Ok(None);
    }
    let which_path = folder.join(IMAGE_FILE);
    let which: serde_json::Value = serde_json::from_slice(&std::fs::read(&which_path)?)
        .with_context(|| format!("{}", which_path.display()))?;
    if which["dataset"].as_i64() != Some(dataset) {
        bail!(
            "{}: field `dataset`: not dataset {dataset}",
            which_path.display()
        );
    }
    let image = which["image_id"]
        .as_i64()
        .with_context(|| format!("{}: field `image_id`: not an integer", which_path.display()))?;
    // Everything is read and checked before the image is claimed.
    let boxes = refined
        .map(|bytes| tool::parse_refined(&refined_path.display().to_string(), &bytes))
        .transpose()?;
    let meta_path = folder.join(tool::META_FILE);
    let meta = read_if_there(&meta_path)?
        .map(|b| tool::parse_meta(&meta_path.display().to_string(), &b))
        .transpose()?
        .unwrap_or_default();
    let annotator = meta
        .annotator
        .clone()
        .unwrap_or_else(|| fallback.to_string());
    // The boxes checked against the image as the review has it, still before the claim: a
    // file naming a box that is not there must not leave the image held for a lease.
    if let Some(boxes) = &boxes {
        let before = client.review_image(dataset, image).await?;
        for (index, b) in boxes.iter().enumerate() {
            annotation_in(&refined_path, index, &b.obj_id, &before.boxes, image)?;
        }
    }
    let claimed = client
        .claim_review(
            dataset,
            &ReviewClaimBody {
                annotator: annotator.clone(),
                order: ReviewOrder::Image,
                image: Some(image),
                reopen: false,
            },
        )
        .await?;
    let Some(mut held) = claimed.image else {
        bail!("image {image} is not free to import into (someone holds it, or it is done)");
    };
    let token = held
        .lease_token
        .clone()
        .context("the claim's answer has no lease token")?;
    // Every change is worked out from the claimed image before the first is sent.
    let mut out = Imported::default();
    let mut changes = Vec::new();
    if deleted {
        out.discarded = true;
        changes.push(ReviewChange::Discard {
            reason: DiscardReason::WrongGeometry,
        });
    } else if let Some(boxes) = boxes {
        let mut listed = std::collections::BTreeSet::new();
        for (index, b) in boxes.iter().enumerate() {
            let ours = annotation_in(&refined_path, index, &b.obj_id, &held.boxes, image)?;
            let annotation = ours.annotation_id;
            listed.insert(annotation);
            let new_box = la3d_coordinator::review::omni3d_box(&b.refined);
            let same = ours.current.as_ref().is_some_and(|c| {
                to_box(c).is_ok_and(|c| {
                    c.corners()
                        .iter()
                        .zip(b.refined.corners())
                        .all(|(p, q)| (p - q).norm() < 1e-9)
                })
            });
            changes.push(match (&ours.current, same) {
                (Some(_), true) => {
                    out.accepted += 1;
                    ReviewChange::Accept {
                        annotation_id: annotation,
                    }
                }
                (Some(_), false) => {
                    out.refined += 1;
                    ReviewChange::Edit {
                        annotation_id: annotation,
                        new_box,
                    }
                }
                (None, _) => {
                    out.added += 1;
                    ReviewChange::Add {
                        annotation_id: annotation,
                        new_box,
                    }
                }
            });
        }
        // A box the tool was given and did not write back was deleted there.
        for b in &held.boxes {
            if b.current.is_some()
                && b.status != BoxStatus::Rejected
                && !listed.contains(&b.annotation_id)
            {
                out.rejected += 1;
                changes.push(ReviewChange::Reject {
                    annotation_id: b.annotation_id,
                    reason: RejectReason::Other,
                    text: Some("deleted in 3d_annotator".into()),
                });
            }
        }
    }
    for change in changes {
        let body = ReviewChangeBody {
            token: token.clone(),
            version: held.version,
            change,
        };
        held = client.change_review(dataset, image, &body).await?;
    }
    let time_ms = meta.duration_seconds.map_or(0, |s| {
        // The tool's clock, bounded as the API bounds one submit (a day); NaN is 0.
        let ms = (s * 1e3).round();
        if ms.is_nan() {
            0
        } else {
            ms.clamp(0.0, la3d_api::MAX_REVIEW_TIME_MS as f64) as i64
        }
    });
    client
        .submit_review(
            dataset,
            image,
            &ReviewSubmitBody {
                token: token.clone(),
                version: held.version,
                time_ms,
            },
        )
        .await?;
    Ok(Some(out))
}
