//! The scene stage on a dataset in a bucket (moto, behind a proxy that can make the bucket
//! vanish): a file that cannot be read now is the storage's trouble, a transient error the
//! queue runs again, never the image's permanent answer; a file that is there but wrong
//! stays permanent.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use la3d_formats::coco::parse_instances;
use la3d_pipeline::jobs::{run_scene, Sources};
use la3d_pipeline::PipelineConfig;
use la3d_synth::Profile;
use la3d_testkit::s3::{Fault, FaultProxy, Moto};

#[test]
fn a_scene_whose_bucket_is_away_fails_transiently_and_a_wrong_file_permanently() {
    let Some(moto) = Moto::start() else { return };
    let dir = la3d_testkit::temp_dir("bucket-scene");
    let seed = 41;
    eprintln!("seed {seed}");
    la3d_testkit::synth_into(&dir, 2, seed, Profile::Clean);
    let coco = parse_instances(
        "instances.json",
        &std::fs::read(dir.join("instances.json")).unwrap(),
    )
    .unwrap();
    let (image, wrong) = (coco.images[0].clone(), coco.images[1].clone());
    // The second image's camera file is there but wrong.
    let stem = la3d_pipeline::jobs::image_stem(&wrong);
    std::fs::write(
        dir.join("artifacts").join(stem).join("cam_params.json"),
        b"{\"K\": 1}",
    )
    .unwrap();
    moto.create_bucket("la3d");
    moto.upload_dir("la3d", "val", &dir);
    let away = Arc::new(AtomicBool::new(false));
    let gone = away.clone();
    let proxy = FaultProxy::start(
        &moto,
        Arc::new(move |_: &str, _: usize| {
            if gone.load(Ordering::SeqCst) {
                Fault::NoSuchBucket
            } else {
                Fault::Pass
            }
        }),
    );
    let plane = la3d_data::DataPlane::new(None).unwrap().with_s3_options(
        proxy
            .env(&moto)
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
    );
    la3d_data::install(plane).unwrap();
    let sources = Sources::artifacts(Path::new("s3://la3d/val/artifacts"));
    let config = PipelineConfig::default();

    // The bucket is there: the scene is read from it.
    let (_, summary) = run_scene(&sources, &image, &config).unwrap();
    assert_eq!((summary.width, summary.height), (image.width, image.height));

    // The bucket answers NoSuchBucket: transient, naming the file.
    away.store(true, Ordering::SeqCst);
    let err = run_scene(&sources, &image, &config).unwrap_err();
    assert!(
        err.transient && err.code == "artifact_io" && err.message.contains("s3://la3d/val/"),
        "{err}"
    );
    away.store(false, Ordering::SeqCst);

    // A camera file that is there but wrong is the image's answer: permanent.
    let err = run_scene(&sources, &wrong, &config).unwrap_err();
    assert!(
        !err.transient && err.code == "artifact_error" && err.message.contains("field `K`"),
        "{err}"
    );
    assert!(proxy.faults.load(Ordering::SeqCst) > 0);
}
