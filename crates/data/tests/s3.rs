//! The data plane against a real S3 server (moto): objects another client put are read
//! back exactly, a missing key and a missing bucket are told apart, writes round-trip,
//! and the local cache serves repeated reads and stays within its bound.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::sync::atomic::Ordering;

use la3d_data::{CacheConfig, DataError, DataPlane, ObjectUrl};
use la3d_testkit::s3::Moto;

fn plane(moto: &Moto, cache: Option<CacheConfig>) -> DataPlane {
    DataPlane::new(cache).unwrap().with_s3_options(
        moto.env()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
    )
}

#[test]
fn objects_put_by_another_client_read_back_and_errors_are_named() {
    let Some(moto) = Moto::start() else { return };
    moto.create_bucket("coco");
    let bytes: Vec<u8> = (0..70_000u32).map(|i| (i * 7 % 251) as u8).collect();
    moto.put("coco", "val/images/000001.png", &bytes);
    let data = plane(&moto, None);
    assert_eq!(data.read("s3://coco/val/images/000001.png").unwrap(), bytes);
    // Doubled and trailing slashes name the same object.
    assert_eq!(
        data.read("s3://coco//val/images/000001.png").unwrap(),
        bytes
    );
    assert!(data.exists("s3://coco/val/images/000001.png").unwrap());
    assert!(!data.exists("s3://coco/val/images/none.png").unwrap());
    assert_eq!(
        data.read("s3://coco/val/images/none.png"),
        Err(DataError::NotFound("s3://coco/val/images/none.png".into()))
    );
    let no_bucket = data.read("s3://no-such-bucket/x").unwrap_err();
    assert!(
        matches!(
            &no_bucket,
            DataError::Refused { .. } | DataError::NotFound(_)
        ),
        "{no_bucket:?}"
    );
    assert!(!no_bucket.is_transient(), "{no_bucket:?}");
    let parent = data.read("s3://coco/val/../secrets").unwrap_err();
    assert!(matches!(parent, DataError::Refused { .. }), "{parent:?}");

    data.write("s3://coco/cache/a/scene_depth.npy", b"depth".to_vec())
        .unwrap();
    assert_eq!(
        data.read("s3://coco/cache/a/scene_depth.npy").unwrap(),
        b"depth"
    );
}

#[test]
fn a_store_that_is_not_there_is_transient() {
    let data = DataPlane::new(None).unwrap().with_s3_options(vec![
        (
            "aws_endpoint".into(),
            format!("http://127.0.0.1:{}", la3d_testkit::process::free_port()),
        ),
        ("aws_allow_http".into(), "true".into()),
        ("aws_access_key_id".into(), "x".into()),
        ("aws_secret_access_key".into(), "y".into()),
        ("aws_region".into(), "us-east-1".into()),
    ]);
    let err = data.read("s3://coco/x").unwrap_err();
    assert!(err.is_transient(), "{err:?}");
}

#[test]
fn the_cache_serves_repeated_reads_and_keeps_to_its_bound() {
    let Some(moto) = Moto::start() else { return };
    moto.create_bucket("data");
    for i in 0..4 {
        moto.put("data", &format!("o{i}"), &[i as u8; 40]);
    }
    let dir = la3d_testkit::temp_dir("object-cache");
    let data = plane(
        &moto,
        Some(CacheConfig {
            dir: dir.join("cache"),
            max_bytes: 100,
        }),
    );
    for _ in 0..3 {
        assert_eq!(data.read("s3://data/o0").unwrap(), vec![0u8; 40]);
    }
    assert_eq!(data.traffic.fetches.load(Ordering::Relaxed), 1);
    assert_eq!(data.traffic.cache_hits.load(Ordering::Relaxed), 2);
    for i in 1..4 {
        std::thread::sleep(std::time::Duration::from_millis(20));
        data.read(&format!("s3://data/o{i}")).unwrap();
    }
    let total: u64 = std::fs::read_dir(dir.join("cache"))
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len())
        .sum();
    assert!(total <= 100, "{total} bytes cached, bound 100");
    // The most recent stays; the least recently used went first.
    assert!(data.cached_path("s3://data/o3").unwrap().is_file());
    assert!(!data.cached_path("s3://data/o0").unwrap().is_file());
    // A write replaces the cached copy.
    data.write("s3://data/o3", vec![9; 10]).unwrap();
    assert_eq!(data.read("s3://data/o3").unwrap(), vec![9; 10]);
}

/// A key a prefetch found missing is missing to the read that follows, without asking the
/// store again, and to that read only: the next asks again and finds what was put since.
/// A missing bucket is not taken for a missing key.
#[test]
fn a_key_a_prefetch_found_missing_answers_the_next_read_once() {
    let Some(moto) = Moto::start() else { return };
    moto.create_bucket("data");
    let dir = la3d_testkit::temp_dir("object-cache-absent");
    let data = plane(
        &moto,
        Some(CacheConfig {
            dir: dir.join("cache"),
            max_bytes: 1 << 20,
        }),
    );
    data.prefetch(&["s3://data/later", "s3://elsewhere/later"]);
    moto.put("data", "later", b"now");
    moto.create_bucket("elsewhere");
    moto.put("elsewhere", "later", b"there");
    assert!(
        matches!(data.read("s3://data/later"), Err(DataError::NotFound(_))),
        "the prefetch's answer stands for the read"
    );
    assert_eq!(data.read("s3://data/later").unwrap(), b"now");
    assert_eq!(data.read("s3://elsewhere/later").unwrap(), b"there");
}

/// The cache's folder outlives a process: a copy an earlier process left is served only
/// when the store still has that version of the object (one HEAD), and an object
/// overwritten since is fetched again. A copy this process fetched is trusted.
#[test]
fn a_copy_an_earlier_process_cached_is_checked_against_the_store() {
    let Some(moto) = Moto::start() else { return };
    moto.create_bucket("data");
    moto.put("data", "changed", b"first");
    moto.put("data", "kept", b"same");
    moto.put("data", "older-layout", b"fresh");
    let dir = la3d_testkit::temp_dir("object-cache-versions");
    let cache = || {
        Some(CacheConfig {
            dir: dir.join("cache"),
            max_bytes: 1 << 20,
        })
    };
    let first = plane(&moto, cache());
    assert_eq!(first.read("s3://data/changed").unwrap(), b"first");
    assert_eq!(first.read("s3://data/kept").unwrap(), b"same");
    // Another process overwrites it (moto lets an unsigned PUT make a key, not replace it).
    plane(&moto, None)
        .write("s3://data/changed", b"second".to_vec())
        .unwrap();
    // Within one process the copy stands: a run's objects do not change under it.
    assert_eq!(first.read("s3://data/changed").unwrap(), b"first");
    assert_eq!(first.traffic.revalidations.load(Ordering::Relaxed), 0);
    // A copy in a layout without a version (an older la3d's) is never served.
    std::fs::write(
        first.cached_path("s3://data/older-layout").unwrap(),
        b"stale bytes",
    )
    .unwrap();

    let next = plane(&moto, cache());
    assert_eq!(next.read("s3://data/changed").unwrap(), b"second");
    assert_eq!(next.read("s3://data/kept").unwrap(), b"same");
    assert_eq!(next.read("s3://data/older-layout").unwrap(), b"fresh");
    assert_eq!(next.read("s3://data/kept").unwrap(), b"same");
    assert_eq!(next.read("s3://data/changed").unwrap(), b"second");
    let count = |c: &std::sync::atomic::AtomicU64| c.load(Ordering::Relaxed);
    // `changed` and `kept` were checked once each; `kept` alone was current.
    assert_eq!(count(&next.traffic.revalidations), 2);
    assert_eq!(count(&next.traffic.fetches), 2, "changed and older-layout");
    assert_eq!(count(&next.traffic.cache_hits), 3);
}

/// A streamed write (an export): 13 MiB written in 64 KiB pieces with 5 MiB parts goes up
/// as a multipart upload of 3 parts and reads back whole, and nothing is at the URL before
/// it finished; a small object is one PUT; a writer dropped before it finished (its caller
/// failed) leaves no object; a bucket that is not there is named.
#[test]
fn a_streamed_write_goes_up_in_parts_and_an_abandoned_one_leaves_nothing() {
    use std::io::Write;
    let Some(moto) = Moto::start() else { return };
    moto.create_bucket("out");
    let data = plane(&moto, None);
    let body: Vec<u8> = (0..13u32 << 20).map(|i| (i % 251) as u8).collect();
    let mut big = data
        .writer_with_parts("s3://out/big.json", 5 << 20)
        .unwrap();
    for chunk in body.chunks(64 << 10) {
        big.write_all(chunk).unwrap();
    }
    assert!(matches!(
        data.read("s3://out/big.json"),
        Err(DataError::NotFound(_))
    ));
    assert_eq!(
        big.finish().unwrap(),
        la3d_data::Written {
            bytes: body.len() as u64,
            parts: 3
        }
    );
    assert!(data.read("s3://out/big.json").unwrap() == body);

    let mut small = data.writer("s3://out/small.json").unwrap();
    small.write_all(b"{}").unwrap();
    assert_eq!(small.finish().unwrap().parts, 0);
    assert_eq!(data.read("s3://out/small.json").unwrap(), b"{}");

    let mut dropped = data
        .writer_with_parts("s3://out/dropped.json", 5 << 20)
        .unwrap();
    dropped.write_all(&body[..11 << 20]).unwrap();
    drop(dropped);
    assert!(matches!(
        data.read("s3://out/dropped.json"),
        Err(DataError::NotFound(_))
    ));

    let mut nowhere = data.writer("s3://no-such-bucket/x.json").unwrap();
    nowhere.write_all(b"{}").unwrap();
    let err = nowhere.finish().unwrap_err();
    assert!(
        matches!(&err, DataError::Refused { message, .. } if message.contains("NoSuchBucket")),
        "{err:?}"
    );
}

#[test]
fn urls_are_split_normalised_and_kept_under_their_roots() {
    let u = ObjectUrl::parse("s3://bucket/a//b/").unwrap();
    assert_eq!((u.store.as_str(), u.key.as_str()), ("s3://bucket", "a/b"));
    assert_eq!(u.normal(), "s3://bucket/a/b");
    let root = ObjectUrl::parse("s3://bucket/a").unwrap();
    assert!(u.is_under(&root));
    assert!(!ObjectUrl::parse("s3://bucket/ab").unwrap().is_under(&root));
    assert!(!ObjectUrl::parse("s3://other/a/b").unwrap().is_under(&root));
    assert!(!ObjectUrl::parse("gs://bucket/a/b").unwrap().is_under(&root));
    assert!(ObjectUrl::parse("s3://bucket/x")
        .unwrap()
        .is_under(&ObjectUrl::parse("s3://bucket").unwrap()));
    for bad in [
        "s3://",
        "s3:///key",
        "s3://b/./k",
        "s3://b/k/..",
        "http://b/k",
    ] {
        assert!(ObjectUrl::parse(bad).is_err(), "{bad}");
    }
}

/// Throttling (503 SlowDown) and connections cut halfway through an answer are retried:
/// every object reads back whole.
#[test]
fn throttled_and_cut_requests_are_retried() {
    use la3d_testkit::s3::{Fault, FaultProxy};
    let Some(moto) = Moto::start() else { return };
    moto.create_bucket("flaky");
    let objects: Vec<Vec<u8>> = (0..12u32)
        .map(|i| {
            (0..5_000 + i * 100)
                .map(|j| (j * (i + 3) % 251) as u8)
                .collect()
        })
        .collect();
    for (i, o) in objects.iter().enumerate() {
        moto.put("flaky", &format!("o{i}"), o);
    }
    let proxy = FaultProxy::start(
        &moto,
        std::sync::Arc::new(|_: &str, n: usize| match n % 4 {
            1 => Fault::SlowDown,
            3 => Fault::Cut,
            _ => Fault::Pass,
        }),
    );
    let data = DataPlane::new(None).unwrap().with_s3_options(
        proxy
            .env(&moto)
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
    );
    for (i, o) in objects.iter().enumerate() {
        assert_eq!(&data.read(&format!("s3://flaky/o{i}")).unwrap(), o, "o{i}");
    }
    assert!(proxy.faults.load(Ordering::SeqCst) >= 6, "faults made");
}

/// A cut answer that object_store does not retry (the body of a 404 cut short: it retries
/// only server errors, and reads an error's body once) is tried again by the data plane:
/// a missing object read through such a cut is still missing, not "unavailable", and one
/// that is there reads back whole.
#[test]
fn a_cut_error_answer_is_tried_again() {
    use la3d_testkit::s3::{Fault, FaultProxy};
    let Some(moto) = Moto::start() else { return };
    moto.create_bucket("cut");
    moto.put("cut", "there.npy", b"present");
    let proxy = FaultProxy::start(
        &moto,
        std::sync::Arc::new(|line: &str, n: usize| {
            // The first GET of each key is cut; a listing passes.
            if line.starts_with("GET /cut/") && !line.contains('?') && n < 2 {
                Fault::Cut
            } else {
                Fault::Pass
            }
        }),
    );
    let data = DataPlane::new(None).unwrap().with_s3_options(
        proxy
            .env(&moto)
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
    );
    assert_eq!(
        data.read("s3://cut/none.npy"),
        Err(DataError::NotFound("s3://cut/none.npy".into()))
    );
    assert_eq!(data.read("s3://cut/there.npy").unwrap(), b"present");
    assert_eq!(proxy.faults.load(Ordering::SeqCst), 2);
    // Two GETs each: a 404 whose body says NoSuchKey needs no listing to confirm it.
    assert_eq!(proxy.requests.load(Ordering::SeqCst), 4);
    assert!(data.traffic.retries.load(Ordering::SeqCst) >= 1);
}

/// Credentials are the deployment's, and a wrong one is named at once: against s3s-fs,
/// which checks every request's signature, a wrong secret or an unknown access key is
/// `Refused` (not worth retrying, so no attempt beyond the first), naming S3's code; the
/// right ones write and read back.
#[test]
fn a_wrong_credential_is_refused_at_once_and_named() {
    use la3d_testkit::s3::S3sFs;
    let Some(server) = S3sFs::start() else { return };
    server.create_bucket("signed");
    let right = DataPlane::new(None)
        .unwrap()
        .with_s3_options(server.options(&server.access_key, &server.secret_key));
    right
        .write("s3://signed/val/a.json", b"{\"ok\": true}".to_vec())
        .unwrap();
    assert_eq!(
        right.read("s3://signed/val/a.json").unwrap(),
        b"{\"ok\": true}"
    );
    for (access, secret, code) in [
        (
            server.access_key.as_str(),
            "not-the-secret",
            "SignatureDoesNotMatch",
        ),
        // S3 says InvalidAccessKeyId; s3s-fs, NotSignedUp.
        ("nobody", server.secret_key.as_str(), "NotSignedUp"),
    ] {
        let wrong = DataPlane::new(None)
            .unwrap()
            .with_s3_options(server.options(access, secret));
        let started = std::time::Instant::now();
        let err = wrong.read("s3://signed/val/a.json").unwrap_err();
        assert!(
            matches!(&err, DataError::Refused { message, .. } if message.contains(code)),
            "{access}: {err}"
        );
        assert!(!err.is_transient());
        assert_eq!(wrong.traffic.retries.load(Ordering::SeqCst), 0);
        assert!(started.elapsed() < std::time::Duration::from_secs(5));
        let err = wrong.write("s3://signed/val/b.json", vec![1]).unwrap_err();
        assert!(matches!(err, DataError::Refused { .. }), "{err}");
    }
}

/// An S3 endpoint behind a CA of its own (a company's MinIO): trusted once the CA is given,
/// refused for good without it or with another CA, and a CA file that is not
/// one is named.
#[test]
fn an_endpoint_with_a_ca_of_its_own_is_trusted_only_with_that_ca() {
    use la3d_testkit::s3::S3sFs;
    use la3d_testkit::tls::{TestCa, TlsFront};
    let Some(server) = S3sFs::start() else { return };
    server.create_bucket("private");
    let dir = la3d_testkit::temp_dir("s3-ca");
    let ca = TestCa::create(&dir, &["localhost", "127.0.0.1"]);
    let front = TlsFront::start(server.port, &ca);
    let options: Vec<(String, String)> = server
        .options(&server.access_key, &server.secret_key)
        .into_iter()
        .map(|(k, v)| match k.as_str() {
            "aws_endpoint" => (k, format!("https://localhost:{}", front.port)),
            "aws_allow_http" => (k, "false".into()),
            _ => (k, v),
        })
        .collect();
    let trusted = DataPlane::new(None)
        .unwrap()
        .with_s3_options(options.clone())
        .with_root_certificates(&ca.ca)
        .unwrap();
    trusted
        .write("s3://private/val/a.json", b"{\"over\": \"tls\"}".to_vec())
        .unwrap();
    assert_eq!(
        trusted.read("s3://private/val/a.json").unwrap(),
        b"{\"over\": \"tls\"}"
    );
    let untrusted = [
        DataPlane::new(None)
            .unwrap()
            .with_s3_options(options.clone()),
        DataPlane::new(None)
            .unwrap()
            .with_s3_options(options.clone())
            .with_root_certificates(&ca.other_ca)
            .unwrap(),
    ];
    for plane in untrusted {
        let started = std::time::Instant::now();
        let err = plane.read("s3://private/val/a.json").unwrap_err();
        assert!(
            matches!(&err, DataError::Refused { message, .. } if message.contains("certificate")),
            "{err}"
        );
        assert!(!err.is_transient(), "{err}");
        // Refused for good: la3d does not try it again (object_store's own retries of a
        // failed connection are its retry policy's, a few seconds).
        assert_eq!(plane.traffic.retries.load(Ordering::SeqCst), 0);
        eprintln!("refused in {:?}: {err}", started.elapsed());
    }
    let not_pem = dir.join("not-a-ca.pem");
    std::fs::write(&not_pem, b"hello").unwrap();
    let err = DataPlane::new(None)
        .unwrap()
        .with_root_certificates(&not_pem)
        .err()
        .unwrap();
    assert!(err.to_string().contains("not-a-ca.pem"), "{err}");
    let err = DataPlane::new(None)
        .unwrap()
        .with_root_certificates(&dir.join("missing.pem"))
        .err()
        .unwrap();
    assert!(err.to_string().contains("missing.pem"), "{err}");
}
