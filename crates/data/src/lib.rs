//! Where datasets live. A dataset's paths (its COCO file, images, artifacts and scene
//! cache) are local paths or object-store URLs: `s3://bucket/key`, `gs://bucket/key`,
//! `az://container/key` (the `object_store` crate, Apache Arrow's). Credentials and
//! endpoints come from the deployment's environment (`AWS_*`, `GOOGLE_*`, `AZURE_*`: keys,
//! web identity, instance metadata), never from a submission.
//!
//! The pipeline's stages are synchronous, so this is a blocking interface: each call runs
//! on a small runtime of its own (call it from plain or blocking threads, never from an
//! async task). Objects read are kept in a bounded local cache when one is configured
//! (least recently used out first), so an image's object jobs on one worker fetch its
//! depth map once. The cache outlives the process; each copy keeps the object's version
//! (its ETag), and a copy an earlier process left is checked against the store (one HEAD)
//! before it is served, so an object overwritten between runs is fetched again. Within
//! one process a copy checked or fetched is trusted: a dataset's objects do not change
//! under a run.

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt};

/// The URL schemes of object stores.
pub const SCHEMES: [&str; 3] = ["s3://", "gs://", "az://"];

/// Whether `location` is an object-store URL (else a local path).
pub fn is_url(location: &str) -> bool {
    SCHEMES.iter().any(|s| location.starts_with(s))
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DataError {
    /// Nothing at that location.
    #[error("{0}: not found")]
    NotFound(String),
    /// The store could not be reached or answered with an error after its retries
    /// (throttling, a dropped connection): worth trying again later.
    #[error("{url}: {message}")]
    Unavailable { url: String, message: String },
    /// The location or the store's configuration is wrong (a malformed URL, a bucket that
    /// does not exist, credentials refused): trying again will not help.
    #[error("{url}: {message}")]
    Refused { url: String, message: String },
}

impl DataError {
    pub fn is_transient(&self) -> bool {
        matches!(self, DataError::Unavailable { .. })
    }
}

/// A URL split into its store (`s3://bucket`) and the key inside it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjectUrl {
    pub store: String,
    pub key: String,
}

impl ObjectUrl {
    /// Parses `scheme://bucket/key`, refusing empty buckets and `.` or `..` segments (a key
    /// naming a parent could step outside a data root).
    pub fn parse(url: &str) -> Result<Self, DataError> {
        let refused = |message: &str| DataError::Refused {
            url: url.to_string(),
            message: message.to_string(),
        };
        let scheme = SCHEMES
            .iter()
            .find(|s| url.starts_with(**s))
            .ok_or_else(|| refused("not an object-store URL (s3://, gs://, az://)"))?;
        let rest = &url[scheme.len()..];
        let (bucket, key) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(refused("no bucket"));
        }
        let segments: Vec<&str> = key.split('/').filter(|s| !s.is_empty()).collect();
        if segments.iter().any(|s| *s == "." || *s == "..") {
            return Err(refused("`.` and `..` are not allowed in a key"));
        }
        Ok(Self {
            store: format!("{scheme}{bucket}"),
            key: segments.join("/"),
        })
    }

    /// The URL in its normal form: no trailing or doubled slashes.
    pub fn normal(&self) -> String {
        if self.key.is_empty() {
            self.store.clone()
        } else {
            format!("{}/{}", self.store, self.key)
        }
    }

    /// Whether this location is `root` or lies under it (on a `/` boundary).
    pub fn is_under(&self, root: &ObjectUrl) -> bool {
        self.store == root.store
            && (root.key.is_empty()
                || self.key == root.key
                || self.key.starts_with(&format!("{}/", root.key)))
    }
}

/// The local cache of objects read: a folder and its size bound.
#[derive(Debug, Clone)]
pub struct CacheConfig {
    pub dir: PathBuf,
    pub max_bytes: u64,
}

/// What a process fetched, for benchmarks and logs.
#[derive(Debug, Default)]
pub struct Traffic {
    pub fetches: AtomicU64,
    pub fetched_bytes: AtomicU64,
    pub cache_hits: AtomicU64,
    pub writes: AtomicU64,
    /// Requests the data plane tried again after object_store had given up on them.
    pub retries: AtomicU64,
    /// Objects fetched ahead of their reads (counted in `fetches` too).
    pub prefetched: AtomicU64,
    /// Copies an earlier process cached, checked against the store's version (a HEAD).
    pub revalidations: AtomicU64,
}

/// The first line of a cached copy; the object's version follows on the second.
const CACHE_MAGIC: &[u8] = b"la3d-object-cache 1\n";

/// The version a store gives an object: its ETag, else its modification time and size
/// (a store without ETags). `None` when it cannot be kept on one line.
fn version_of(meta: &object_store::ObjectMeta) -> Option<String> {
    let v = match &meta.e_tag {
        Some(tag) => format!("etag {tag}"),
        None => format!(
            "modified {} size {}",
            meta.last_modified.to_rfc3339(),
            meta.size
        ),
    };
    (!v.contains('\n') && !v.contains('\r')).then_some(v)
}

/// A cached copy's version and where its bytes start; `None` for a file that is not one
/// (an older layout, a torn write).
fn parse_cached(file: &[u8]) -> Option<(&str, usize)> {
    let rest = file.strip_prefix(CACHE_MAGIC)?;
    let end = rest.iter().position(|b| *b == b'\n')?;
    let version = std::str::from_utf8(&rest[..end]).ok()?;
    Some((version, CACHE_MAGIC.len() + end + 1))
}

/// Attempts of one operation, beyond object_store's own retries: it does not retry a
/// transport error of an unknown kind, nor an error answer whose body is cut short (a 404
/// cut mid-body would read as "unavailable" and fail a job that should have found the
/// object absent).
const ATTEMPTS: u32 = 4;

/// Object stores by their `scheme://bucket`, built on first use from the environment.
pub struct DataPlane {
    runtime: tokio::runtime::Runtime,
    stores: Mutex<HashMap<String, Arc<dyn ObjectStore>>>,
    cache: Option<CacheConfig>,
    cache_lock: Mutex<()>,
    /// URLs whose cached copy this process fetched or checked against the store.
    current: Mutex<HashSet<String>>,
    /// URLs a prefetch just found missing (`NoSuchKey`), and when: the read that follows
    /// learns it without asking again (once, and within [`ABSENCE_KEPT`]).
    absent: Mutex<HashMap<String, std::time::Instant>>,
    /// The cache folder's size as this process counts it, between listings.
    cache_estimate: Mutex<CacheEstimate>,
    /// S3 settings over the environment's (`aws_endpoint`, ...): tests point a plane at
    /// their own server without touching the process's environment.
    s3_options: Vec<(String, String)>,
    /// Certificate authorities trusted beside the system's: every store's
    /// (`LA3D_OBJECT_STORE_CA`), and S3's own (`AWS_CA_BUNDLE`, the AWS tools' variable).
    roots: Vec<object_store::Certificate>,
    s3_roots: Vec<object_store::Certificate>,
    pub traffic: Traffic,
}

/// The certificates of a PEM file a variable names; `None` when it is unset.
fn roots_from_env(variable: &str) -> Result<Vec<object_store::Certificate>, DataError> {
    match std::env::var_os(variable) {
        Some(path) if !path.is_empty() => {
            read_roots(std::path::Path::new(&path)).map_err(|e| DataError::Refused {
                url: std::path::Path::new(&path).display().to_string(),
                message: format!("{variable}: {e}"),
            })
        }
        _ => Ok(Vec::new()),
    }
}

/// Why a bundle of certificate authorities could not be read.
#[derive(Debug, thiserror::Error)]
enum RootsError {
    #[error("reading the certificates: {0}")]
    Read(#[source] std::io::Error),
    #[error("not a PEM bundle of certificates: {0}")]
    NotPem(#[source] object_store::Error),
    #[error("holds no PEM certificate")]
    Empty,
}

/// The certificates of a PEM bundle (one or more `CERTIFICATE` blocks).
fn read_roots(path: &std::path::Path) -> Result<Vec<object_store::Certificate>, RootsError> {
    let pem = std::fs::read(path).map_err(RootsError::Read)?;
    let roots = object_store::Certificate::from_pem_bundle(&pem).map_err(RootsError::NotPem)?;
    if roots.is_empty() {
        return Err(RootsError::Empty);
    }
    Ok(roots)
}

/// The HTTP client's own settings among a store's (`aws_allow_http`, timeouts, proxies:
/// the builder's `from_env` took them, and replacing its client options would drop them),
/// with `roots` trusted too. `store` is the settings' prefix (`aws`, `google`, `azure`);
/// each store's parser takes a client setting as the prefix and the client's own name.
fn client_options<'a>(
    store: &str,
    extra: &[(String, String)],
    roots: impl Iterator<Item = &'a object_store::Certificate>,
) -> object_store::ClientOptions {
    let prefix = format!("{store}_");
    // As `from_env` reads them: upper case.
    let env_prefix = prefix.to_ascii_uppercase();
    let from_env = std::env::vars().filter(|(k, _)| k.starts_with(&env_prefix));
    let mut options = object_store::ClientOptions::new();
    for (key, value) in from_env.chain(extra.iter().cloned()) {
        let key = key.to_ascii_lowercase();
        if let Ok(key) = key.strip_prefix(&prefix).unwrap_or(&key).parse() {
            options = options.with_config(key, value);
        }
    }
    roots.fold(options, |o, c| o.with_root_certificate(c.clone()))
}

fn unavailable(url: &str, e: impl std::fmt::Display) -> DataError {
    DataError::Unavailable {
        url: url.to_string(),
        message: e.to_string(),
    }
}

/// An `object_store` error as la3d's: a missing object, a store that refused for good
/// (credentials, a missing bucket, a malformed key), or one that may answer later.
fn classify(url: &str, e: object_store::Error) -> DataError {
    // A bucket that is not there answers 404 too: it is not the object's absence (an
    // object "missing" from a deleted bucket would be recorded as the object's answer).
    if e.to_string().contains("NoSuchBucket") {
        return DataError::Refused {
            url: url.to_string(),
            message: e.to_string(),
        };
    }
    match e {
        object_store::Error::NotFound { .. } => DataError::NotFound(url.to_string()),
        object_store::Error::InvalidPath { .. }
        | object_store::Error::NotSupported { .. }
        | object_store::Error::PermissionDenied { .. }
        | object_store::Error::Unauthenticated { .. }
        | object_store::Error::UnknownConfigurationKey { .. } => DataError::Refused {
            url: url.to_string(),
            message: e.to_string(),
        },
        other => {
            // The causes too: object_store's own text ends at "error sending request" and
            // leaves out why (a certificate no trusted authority signed, say).
            let mut text = other.to_string();
            let mut cause = std::error::Error::source(&other);
            while let Some(c) = cause {
                let more = c.to_string();
                if !text.contains(&more) {
                    text = format!("{text}: {more}");
                }
                cause = c.source();
            }
            // S3 names a missing bucket and a refused key in its answer's body; neither
            // comes right by waiting.
            let permanent = [
                "NoSuchBucket",
                "InvalidAccessKeyId",
                "SignatureDoesNotMatch",
                "AccessDenied",
                // A server certificate no trusted authority signed (rustls' words).
                "invalid peer certificate",
            ]
            .iter()
            .any(|code| text.contains(code));
            if permanent {
                DataError::Refused {
                    url: url.to_string(),
                    message: text,
                }
            } else {
                unavailable(url, text)
            }
        }
    }
}

/// A GET's 404 that names its cause in the body as S3's `NoSuchKey`: the key is missing
/// and the bucket there, so no listing is needed to tell.
fn is_missing_key(e: &object_store::Error) -> bool {
    matches!(e, object_store::Error::NotFound { .. })
        && e.to_string().contains("<Code>NoSuchKey</Code>")
}

#[derive(Debug, Default)]
struct CacheEstimate {
    bytes: u64,
    writes: u64,
    /// Whether `bytes` started from a listing (the first write lists).
    listed: bool,
}

/// Writes to the cache between listings of its folder when this process's count stays
/// under the bound.
const CACHE_RESCAN_WRITES: u64 = 64;

/// How long a prefetch's "missing" stands in for the read's own GET: the read follows
/// within the job (or the jobs claimed ahead of it), and a file that appears later (a
/// scene's output) is asked for again.
const ABSENCE_KEPT: std::time::Duration = std::time::Duration::from_secs(10);

impl DataPlane {
    /// A data plane; `cache`: where objects read are kept, and how much of them.
    pub fn new(cache: Option<CacheConfig>) -> Result<Self, DataError> {
        // object_store's HTTP client is reqwest without a provider of its own (ring, as
        // everywhere here: see `la3d_coordinator::tls::provider`).
        #[allow(deprecated)]
        let _ = rustls::crypto::ring::default_provider().install_default();
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("la3d-data")
            .enable_all()
            .build()
            .map_err(|e| unavailable("the object-store runtime", e))?;
        if let Some(c) = &cache {
            std::fs::create_dir_all(&c.dir).map_err(|e| DataError::Refused {
                url: c.dir.display().to_string(),
                message: format!("the object cache folder: {e}"),
            })?;
        }
        Ok(Self {
            runtime,
            stores: Mutex::new(HashMap::new()),
            cache,
            cache_lock: Mutex::new(()),
            current: Mutex::new(HashSet::new()),
            absent: Mutex::new(HashMap::new()),
            cache_estimate: Mutex::new(CacheEstimate::default()),
            s3_options: Vec::new(),
            roots: roots_from_env("LA3D_OBJECT_STORE_CA")?,
            s3_roots: roots_from_env("AWS_CA_BUNDLE")?,
            traffic: Traffic::default(),
        })
    }

    /// Trusts the certificate authorities of a PEM bundle for every store, beside the
    /// system's and `LA3D_OBJECT_STORE_CA`'s (an S3 endpoint with a company CA).
    pub fn with_root_certificates(mut self, pem_file: &std::path::Path) -> Result<Self, DataError> {
        let roots = read_roots(pem_file).map_err(|e| DataError::Refused {
            url: pem_file.display().to_string(),
            message: e.to_string(),
        })?;
        self.roots.extend(roots);
        Ok(self)
    }

    /// S3 settings applied over the environment's, by `object_store`'s names for them
    /// (`aws_endpoint`, `aws_access_key_id`, ... or the `AWS_*` variables' names).
    pub fn with_s3_options(mut self, options: Vec<(String, String)>) -> Self {
        self.s3_options = options;
        self
    }

    fn store(&self, url: &ObjectUrl) -> Result<Arc<dyn ObjectStore>, DataError> {
        let mut stores = self.stores.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(s) = stores.get(&url.store) {
            return Ok(s.clone());
        }
        let refused = |e: object_store::Error| DataError::Refused {
            url: url.store.clone(),
            message: format!("the store's configuration: {e}"),
        };
        let store: Arc<dyn ObjectStore> = match &url.store[..5] {
            "s3://" => {
                use object_store::aws::AmazonS3ConfigKey as Key;
                let mut builder = object_store::aws::AmazonS3Builder::from_env();
                for (key, value) in &self.s3_options {
                    let key: Key = key.to_ascii_lowercase().parse().map_err(refused)?;
                    builder = builder.with_config(key, value);
                }
                if !self.roots.is_empty() || !self.s3_roots.is_empty() {
                    builder = builder.with_client_options(client_options(
                        "aws",
                        &self.s3_options,
                        self.roots.iter().chain(&self.s3_roots),
                    ));
                }
                Arc::new(builder.with_url(&url.store).build().map_err(refused)?)
            }
            "gs://" => {
                let mut builder = object_store::gcp::GoogleCloudStorageBuilder::from_env();
                if !self.roots.is_empty() {
                    builder = builder.with_client_options(client_options(
                        "google",
                        &[],
                        self.roots.iter(),
                    ));
                }
                Arc::new(builder.with_url(&url.store).build().map_err(refused)?)
            }
            _ => {
                let mut builder = object_store::azure::MicrosoftAzureBuilder::from_env();
                if !self.roots.is_empty() {
                    builder = builder.with_client_options(client_options(
                        "azure",
                        &[],
                        self.roots.iter(),
                    ));
                }
                Arc::new(builder.with_url(&url.store).build().map_err(refused)?)
            }
        };
        stores.insert(url.store.clone(), store.clone());
        Ok(store)
    }

    /// The file of the cache that holds `url` once it was read (`None` without a cache).
    pub fn cached_path(&self, url: &str) -> Option<PathBuf> {
        let url = ObjectUrl::parse(url).ok()?.normal();
        self.cache.as_ref().map(|c| {
            // FNV-1a of the URL: a file name of fixed length whatever the key holds.
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for b in url.bytes() {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
            c.dir.join(format!("{h:016x}.{}", url.len()))
        })
    }

    /// The whole object at `url`.
    pub fn read(&self, url: &str) -> Result<Vec<u8>, DataError> {
        let parsed = ObjectUrl::parse(url)?;
        let url = parsed.normal();
        let cached = self.cached_path(&url);
        if let Some(path) = &cached {
            if let Some(bytes) = self.cached_copy(&parsed, &url, path) {
                self.traffic.cache_hits.fetch_add(1, Ordering::Relaxed);
                // The modification time is the recency the eviction orders by.
                let _ = std::fs::File::options()
                    .append(true)
                    .open(path)
                    .and_then(|f| f.set_modified(std::time::SystemTime::now()));
                return Ok(bytes);
            }
        }
        if self.take_absence(&url) {
            return Err(DataError::NotFound(url));
        }
        let store = self.store(&parsed)?;
        let key = ObjectPath::from(parsed.key.as_str());
        let fetched = self.again(|| {
            self.runtime.block_on(async {
                let got = match store.get(&key).await {
                    Ok(got) => got,
                    Err(e) if is_missing_key(&e) => return Ok(None),
                    Err(e) => return Err(classify(&url, e)),
                };
                let version = version_of(&got.meta);
                let bytes = got.bytes().await.map_err(|e| classify(&url, e))?;
                Ok(Some((version, bytes)))
            })
        });
        let (version, bytes) = match fetched {
            Ok(None) => return Err(DataError::NotFound(url)),
            Ok(Some(got)) => got,
            Err(DataError::NotFound(_)) => {
                self.confirm_missing(&store, &parsed, &url)?;
                return Err(DataError::NotFound(url));
            }
            Err(other) => return Err(other),
        };
        self.traffic.fetches.fetch_add(1, Ordering::Relaxed);
        self.traffic
            .fetched_bytes
            .fetch_add(bytes.len() as u64, Ordering::Relaxed);
        if let (Some(path), Some(version)) = (&cached, version) {
            self.keep(&url, path, &version, &bytes);
        }
        // The body's own buffer where it is one (a copy only where it is shared).
        Ok(Vec::from(bytes))
    }

    /// Whether a prefetch found `url` missing a moment ago; the answer is used once.
    fn take_absence(&self, url: &str) -> bool {
        let mut absent = self.absent.lock().unwrap_or_else(|p| p.into_inner());
        let now = std::time::Instant::now();
        absent.retain(|_, seen| now.duration_since(*seen) < ABSENCE_KEPT);
        absent.remove(url).is_some()
    }

    /// The cached copy of `url`, when it is current: fetched or checked by this process,
    /// or of the version the store has now (one HEAD). A copy found stale is removed.
    fn cached_copy(
        &self,
        parsed: &ObjectUrl,
        url: &str,
        path: &std::path::Path,
    ) -> Option<Vec<u8>> {
        let file = std::fs::read(path).ok()?;
        let (version, start) = parse_cached(&file)?;
        let version = version.to_string();
        // The file's own buffer, its header moved out: no second allocation of a depth
        // map's megabytes on every hit.
        let bytes = |mut file: Vec<u8>| {
            file.drain(..start);
            file
        };
        let mut current = self.current.lock().unwrap_or_else(|p| p.into_inner());
        if current.contains(url) {
            return Some(bytes(file));
        }
        drop(current);
        let store = self.store(parsed).ok()?;
        let key = ObjectPath::from(parsed.key.as_str());
        self.traffic.revalidations.fetch_add(1, Ordering::Relaxed);
        // Any failure of the check (a missing object, a store away) leaves the read to the
        // GET, which retries, confirms a 404 and names what went wrong.
        let now = self
            .again(|| {
                self.runtime
                    .block_on(store.head(&key))
                    .map_err(|e| classify(url, e))
            })
            .ok()
            .and_then(|meta| version_of(&meta));
        if now == Some(version) {
            current = self.current.lock().unwrap_or_else(|p| p.into_inner());
            current.insert(url.to_string());
            return Some(bytes(file));
        }
        let _ = std::fs::remove_file(path);
        None
    }

    /// Fetches into the cache, at once, the objects of `urls` it does not hold yet: a job
    /// that will read several small files (a mesh, its matches, its elevation) waits for
    /// one round trip instead of one per file. Without a cache it does nothing; failures
    /// are left for the reads themselves to meet, retry and name.
    pub fn prefetch(&self, urls: &[&str]) {
        if self.cache.is_none() {
            return;
        }
        let mut tasks = tokio::task::JoinSet::new();
        for url in urls {
            let Ok(parsed) = ObjectUrl::parse(url) else {
                continue;
            };
            let normal = parsed.normal();
            let Some(path) = self.cached_path(&normal).filter(|p| !p.is_file()) else {
                continue;
            };
            if self.known_absent(&normal) {
                continue;
            }
            let Ok(store) = self.store(&parsed) else {
                continue;
            };
            let key = ObjectPath::from(parsed.key.as_str());
            tasks.spawn_on(
                async move {
                    let got = match store.get(&key).await {
                        Ok(got) => got,
                        // Only the key's own absence is kept (not a bucket's, or a store's
                        // trouble: the read meets, retries and names those).
                        Err(e) if is_missing_key(&e) => return Some(Err(normal)),
                        Err(_) => return None,
                    };
                    let version = version_of(&got.meta)?;
                    got.bytes()
                        .await
                        .ok()
                        .map(|b| Ok((normal, path, version, b)))
                },
                self.runtime.handle(),
            );
        }
        // A task that failed in any way (a panic included) only leaves its file unfetched.
        let answers = self.runtime.block_on(async {
            let mut done = Vec::new();
            while let Some(result) = tasks.join_next().await {
                done.extend(result.ok().flatten());
            }
            done
        });
        let mut fetched = Vec::new();
        for answer in answers {
            match answer {
                Ok(got) => fetched.push(got),
                Err(missing) => {
                    self.absent
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .insert(missing, std::time::Instant::now());
                }
            }
        }
        for (url, path, version, bytes) in fetched {
            self.traffic.fetches.fetch_add(1, Ordering::Relaxed);
            self.traffic.prefetched.fetch_add(1, Ordering::Relaxed);
            self.traffic
                .fetched_bytes
                .fetch_add(bytes.len() as u64, Ordering::Relaxed);
            self.keep(&url, &path, &version, &bytes);
        }
    }

    /// Whether a prefetch found `url` missing a moment ago (the answer kept for the read).
    fn known_absent(&self, url: &str) -> bool {
        self.absent
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(url)
            .is_some_and(|seen| seen.elapsed() < ABSENCE_KEPT)
    }

    /// Whether an object is at `url`.
    pub fn exists(&self, url: &str) -> Result<bool, DataError> {
        let parsed = ObjectUrl::parse(url)?;
        let url = parsed.normal();
        let current = self
            .current
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .contains(&url);
        if current && self.cached_path(&url).is_some_and(|p| p.is_file()) {
            return Ok(true);
        }
        let store = self.store(&parsed)?;
        let key = ObjectPath::from(parsed.key.as_str());
        match self.again(|| {
            self.runtime
                .block_on(store.head(&key))
                .map_err(|e| classify(&url, e))
        }) {
            Ok(_) => Ok(true),
            Err(DataError::NotFound(_)) => {
                self.confirm_missing(&store, &parsed, &url).map(|()| false)
            }
            Err(other) => Err(other),
        }
    }

    /// A 404 is a missing key only while the bucket is there: a HEAD answer has no body,
    /// and a deleted bucket's 404 may come without its code, so a listing of the key's
    /// folder says which it is (`Ok`: the key is missing).
    fn confirm_missing(
        &self,
        store: &Arc<dyn ObjectStore>,
        parsed: &ObjectUrl,
        url: &str,
    ) -> Result<(), DataError> {
        let folder = parsed
            .key
            .rsplit_once('/')
            .map(|(f, _)| ObjectPath::from(f));
        self.again(|| {
            self.runtime
                .block_on(store.list_with_delimiter(folder.as_ref()))
                .map(|_| ())
                .map_err(|e| classify(url, e))
        })
        .map_err(|e| match e {
            DataError::NotFound(_) => DataError::Refused {
                url: url.to_string(),
                message: "the bucket is not there".into(),
            },
            other => other,
        })
    }

    /// Writes `bytes` as the object at `url` (whole: readers see the old object or the new).
    pub fn write(&self, url: &str, bytes: Vec<u8>) -> Result<(), DataError> {
        let parsed = ObjectUrl::parse(url)?;
        let url = parsed.normal();
        let store = self.store(&parsed)?;
        let key = ObjectPath::from(parsed.key.as_str());
        self.forget(&url);
        let payload = object_store::PutPayload::from(bytes);
        self.again(|| {
            self.runtime
                .block_on(store.put(&key, payload.clone()))
                .map_err(|e| classify(&url, e))
        })?;
        self.traffic.writes.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    /// A streamed write of the object at `url`, in parts of [`PART_BYTES`] (see
    /// [`ObjectWriter`]).
    pub fn writer(&self, url: &str) -> Result<ObjectWriter, DataError> {
        self.writer_with_parts(url, PART_BYTES)
    }

    /// [`Self::writer`] with parts of `part_bytes` (5 MiB at least, as S3 requires).
    pub fn writer_with_parts(
        &self,
        url: &str,
        part_bytes: usize,
    ) -> Result<ObjectWriter, DataError> {
        let parsed = ObjectUrl::parse(url)?;
        let url = parsed.normal();
        let store = self.store(&parsed)?;
        let key = ObjectPath::from(parsed.key.as_str());
        self.forget(&url);
        let (parts, queue) = std::sync::mpsc::sync_channel(1);
        let runtime = self.runtime.handle().clone();
        let name = url.clone();
        let uploader = std::thread::Builder::new()
            .name("la3d-upload".into())
            .spawn(move || upload_parts(&name, &store, &key, &runtime, &queue))
            .map_err(|e| unavailable(&url, format!("starting the upload: {e}")))?;
        let part_bytes = part_bytes.max(MIN_PART_BYTES);
        Ok(ObjectWriter {
            url,
            part_bytes,
            buffer: Vec::new(),
            parts: Some(parts),
            uploader: Some(uploader),
            written: 0,
        })
    }

    /// Drops what the cache and this process know of `url` (it is being written).
    fn forget(&self, url: &str) {
        if let Some(path) = self.cached_path(url) {
            // A stale copy must not outlive the object it copied.
            let _ = std::fs::remove_file(path);
        }
        self.current
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(url);
    }

    /// `op` until it answers other than [`DataError::Unavailable`], [`ATTEMPTS`] times at
    /// most, 0.1 s, 0.4 s and 1.6 s apart. Every operation here is idempotent: a whole
    /// object read, asked about, listed or put.
    fn again<T>(&self, op: impl Fn() -> Result<T, DataError>) -> Result<T, DataError> {
        let mut wait = std::time::Duration::from_millis(100);
        let mut attempt = 1;
        loop {
            match op() {
                Err(e) if e.is_transient() && attempt < ATTEMPTS => {
                    self.traffic.retries.fetch_add(1, Ordering::Relaxed);
                    std::thread::sleep(wait);
                    wait *= 4;
                    attempt += 1;
                }
                other => return other,
            }
        }
    }

    /// Puts a fetched object into the cache, then drops the least recently used files
    /// until the cache fits its bound. A cache that cannot be written is skipped: it only
    /// saves fetches.
    fn keep(&self, url: &str, path: &std::path::Path, version: &str, bytes: &[u8]) {
        let Some(config) = &self.cache else {
            return;
        };
        let mut header = Vec::with_capacity(CACHE_MAGIC.len() + version.len() + 1);
        header.extend_from_slice(CACHE_MAGIC);
        header.extend_from_slice(version.as_bytes());
        header.push(b'\n');
        let length = (header.len() as u64).saturating_add(bytes.len() as u64);
        if length > config.max_bytes {
            return;
        }
        let _guard = self.cache_lock.lock().unwrap_or_else(|p| p.into_inner());
        let partial = path.with_extension("partial");
        // Header and body written apart: no copy of a depth map's megabytes to prefix it.
        let written = std::fs::File::create(&partial).and_then(|mut f| {
            use std::io::Write;
            f.write_all(&header)?;
            f.write_all(bytes)
        });
        if written.is_err() || std::fs::rename(&partial, path).is_err() {
            let _ = std::fs::remove_file(&partial);
            return;
        }
        self.current
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(url.to_string());
        // The folder is listed (to learn its size and evict) when this process's count
        // says it is over its bound, and every [`CACHE_RESCAN_WRITES`]th write for what
        // other processes sharing it wrote: a listing per write costs a stat of every
        // cached file, quadratic over a run.
        let mut estimate = self
            .cache_estimate
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        estimate.writes += 1;
        estimate.bytes = estimate.bytes.saturating_add(length);
        if estimate.listed
            && estimate.bytes <= config.max_bytes
            && !estimate.writes.is_multiple_of(CACHE_RESCAN_WRITES)
        {
            return;
        }
        let Ok(entries) = std::fs::read_dir(&config.dir) else {
            return;
        };
        let mut files: Vec<(std::time::SystemTime, u64, PathBuf)> = entries
            .filter_map(|e| {
                let e = e.ok()?;
                let meta = e.metadata().ok().filter(|m| m.is_file())?;
                Some((meta.modified().ok()?, meta.len(), e.path()))
            })
            .collect();
        let mut total: u64 = files.iter().map(|f| f.1).sum();
        files.sort();
        for (_, len, file) in files {
            if total <= config.max_bytes {
                break;
            }
            if file != path && std::fs::remove_file(&file).is_ok() {
                total = total.saturating_sub(len);
            }
        }
        estimate.bytes = total;
        estimate.listed = true;
    }
}

/// The size of each part of a streamed write: S3 takes parts of 5 MiB and more (the last
/// may be smaller) and at most 10,000 of them, so 8 MiB parts carry objects to 78 GiB.
pub const PART_BYTES: usize = 8 << 20;
const MIN_PART_BYTES: usize = 5 << 20;

enum Upload {
    Part(Vec<u8>),
    Finish(Vec<u8>),
}

/// A streamed write of one object (an export of any size): each full part goes up as one
/// part of a multipart upload while the caller writes on, so memory holds about three
/// parts whatever the object's size; an object smaller than a part is one PUT. Nothing is
/// visible at the URL until [`ObjectWriter::finish`]; dropped unfinished (an error on the
/// caller's side), the upload is aborted and no object is left. The parts go up from a
/// thread of the writer's own, so it may be written from async code.
pub struct ObjectWriter {
    url: String,
    part_bytes: usize,
    buffer: Vec<u8>,
    parts: Option<std::sync::mpsc::SyncSender<Upload>>,
    uploader: Option<std::thread::JoinHandle<Result<usize, DataError>>>,
    written: u64,
}

/// What a finished [`ObjectWriter`] put.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Written {
    pub bytes: u64,
    /// Parts of a multipart upload; 0 for an object put whole.
    pub parts: usize,
}

fn upload_parts(
    url: &str,
    store: &Arc<dyn ObjectStore>,
    key: &ObjectPath,
    runtime: &tokio::runtime::Handle,
    parts: &std::sync::mpsc::Receiver<Upload>,
) -> Result<usize, DataError> {
    let mut upload: Option<Box<dyn object_store::MultipartUpload>> = None;
    let mut sent = 0usize;
    let outcome = loop {
        let Ok(next) = parts.recv() else {
            break Err(DataError::Refused {
                url: url.to_string(),
                message: "the write was abandoned before it finished; nothing was written".into(),
            });
        };
        let (bytes, last) = match next {
            Upload::Part(bytes) => (bytes, false),
            Upload::Finish(bytes) => (bytes, true),
        };
        if last && upload.is_none() {
            let payload = object_store::PutPayload::from(bytes);
            break runtime
                .block_on(store.put(key, payload))
                .map(|_| 0)
                .map_err(|e| classify(url, e));
        }
        let current = match &mut upload {
            Some(u) => u,
            None => match runtime.block_on(store.put_multipart(key)) {
                Ok(u) => upload.insert(u),
                Err(e) => break Err(classify(url, e)),
            },
        };
        // A part is not tried again here: a second `put_part` would be another part.
        // object_store retries each part's request itself.
        if !bytes.is_empty() {
            if let Err(e) =
                runtime.block_on(current.put_part(object_store::PutPayload::from(bytes)))
            {
                break Err(classify(url, e));
            }
            sent += 1;
        }
        if last {
            break runtime
                .block_on(current.complete())
                .map(|_| sent)
                .map_err(|e| classify(url, e));
        }
    };
    if outcome.is_err() {
        if let Some(mut u) = upload {
            let _ = runtime.block_on(u.abort());
        }
    }
    outcome
}

impl ObjectWriter {
    fn send(&mut self, upload: Upload) -> std::io::Result<()> {
        let sent = self.parts.as_ref().map(|p| p.send(upload));
        match sent {
            Some(Ok(())) => Ok(()),
            // The uploader stopped: its error says why.
            _ => Err(std::io::Error::other(self.stop())),
        }
    }

    /// Joins the uploader after the channel closed, giving its error.
    fn stop(&mut self) -> DataError {
        self.parts = None;
        match self.uploader.take().map(std::thread::JoinHandle::join) {
            Some(Ok(Err(e))) => e,
            _ => unavailable(&self.url, "the upload stopped"),
        }
    }

    /// Puts what is left and makes the object visible at its URL.
    pub fn finish(mut self) -> Result<Written, DataError> {
        let rest = std::mem::take(&mut self.buffer);
        // A send that fails means the uploader stopped on an error, which its result gives.
        if let Some(parts) = self.parts.take() {
            let _ = parts.send(Upload::Finish(rest));
        }
        let parts = match self.uploader.take().map(std::thread::JoinHandle::join) {
            Some(Ok(result)) => result?,
            _ => return Err(unavailable(&self.url, "the upload's thread failed")),
        };
        Ok(Written {
            bytes: self.written,
            parts,
        })
    }
}

impl std::io::Write for ObjectWriter {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.buffer.extend_from_slice(bytes);
        self.written = self.written.saturating_add(bytes.len() as u64);
        while self.buffer.len() >= self.part_bytes {
            let rest = self.buffer.split_off(self.part_bytes);
            let part = std::mem::replace(&mut self.buffer, rest);
            self.send(Upload::Part(part))?;
        }
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for ObjectWriter {
    fn drop(&mut self) {
        // Closing the channel without `Finish` aborts the upload; wait for it, so no
        // part outlives the writer.
        self.parts = None;
        if let Some(u) = self.uploader.take() {
            let _ = u.join();
        }
    }
}

static GLOBAL: OnceLock<DataPlane> = OnceLock::new();

/// Makes `plane` the process's data plane (the CLI does, from its flags, before any job
/// runs). A second call is refused: the first plane is kept.
pub fn install(plane: DataPlane) -> Result<(), DataError> {
    GLOBAL.set(plane).map_err(|_| DataError::Refused {
        url: "the data plane".into(),
        message: "installed twice".into(),
    })
}

/// The process's data plane: the installed one, else one without a cache.
pub fn global() -> Result<&'static DataPlane, DataError> {
    if let Some(plane) = GLOBAL.get() {
        return Ok(plane);
    }
    let plane = DataPlane::new(None)?;
    Ok(GLOBAL.get_or_init(|| plane))
}
