//! The deployment files are checked against the CLI, since no container engine runs where
//! la3d is developed: every command they give must parse as a `la3d` command line, and
//! every `LA3D_*` variable they set must be one that subcommand reads.

use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::path::Path;

use clap::{CommandFactory, Parser};
use serde::Deserialize;
use serde_yaml_ng::Value;

use crate::Cli;

fn repo(path: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

fn strings(v: &Value) -> Vec<String> {
    v.as_sequence()
        .map(|s| {
            s.iter()
                .filter_map(|x| x.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default()
}

/// Parses `argv` (without the program name) with the environment turned into the flags
/// that read it. Returns the subcommand.
fn check_command(
    origin: &str,
    argv: &[String],
    env: &BTreeMap<String, String>,
) -> Result<String, String> {
    let cli = Cli::command();
    let name = argv.first().ok_or(format!("{origin}: no command"))?;
    let sub = cli
        .find_subcommand(name)
        .ok_or(format!("{origin}: `la3d {name}` is not a subcommand"))?;
    let mut full = vec!["la3d".to_string()];
    full.extend(argv.iter().cloned());
    for (key, value) in env {
        if !key.starts_with("LA3D_") || key == "LA3D_LOG" {
            continue;
        }
        let flag = sub
            .get_arguments()
            .find(|a| a.get_env() == Some(OsStr::new(key)))
            .and_then(|a| a.get_long())
            .ok_or(format!("{origin}: `la3d {name}` does not read {key}"))?;
        full.push(format!("--{flag}"));
        full.push(value.clone());
    }
    Cli::try_parse_from(&full).map_err(|e| format!("{origin}: {full:?}: {e}"))?;
    Ok(name.clone())
}

/// `${NAME:?message}` and `${NAME}` become a placeholder value.
fn interpolate(text: &str) -> String {
    let mut out = String::new();
    let mut rest = text;
    while let Some(start) = rest.find("${") {
        out.push_str(&rest[..start]);
        match rest[start..].find('}') {
            Some(end) => {
                out.push_str("placeholder");
                rest = &rest[start + end + 1..];
            }
            None => {
                out.push_str(&rest[start..]);
                rest = "";
            }
        }
    }
    out.push_str(rest);
    out
}

fn compose_env(service: &Value) -> BTreeMap<String, String> {
    service["environment"]
        .as_mapping()
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| {
                    let value = match v {
                        Value::String(s) => interpolate(s),
                        Value::Number(n) => n.to_string(),
                        _ => return None,
                    };
                    Some((k.as_str()?.to_string(), value))
                })
                .collect()
        })
        .unwrap_or_default()
}

fn k8s_env(container: &Value) -> BTreeMap<String, String> {
    container["env"]
        .as_sequence()
        .map(|list| {
            list.iter()
                .filter_map(|e| {
                    let name = e["name"].as_str()?.to_string();
                    // Secrets stand in with a placeholder.
                    let value = e["value"].as_str().unwrap_or("placeholder").to_string();
                    Some((name, value))
                })
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn docker_compose_runs_postgres_a_coordinator_and_three_workers_with_valid_commands() {
    let text = std::fs::read_to_string(repo("docker-compose.yml")).unwrap();
    let doc: Value = serde_yaml_ng::from_str(&text).unwrap();
    let services = doc["services"].as_mapping().unwrap();
    let mut subcommands = BTreeMap::new();
    for (name, service) in services {
        let name = name.as_str().unwrap();
        let argv = strings(&service["command"]);
        // PostgreSQL and the model servers are not la3d commands (the servers are checked
        // by the test of the gpu profile).
        if service["image"]
            .as_str()
            .is_some_and(|i| i.starts_with("postgres") || i.starts_with("la3d-models"))
        {
            continue;
        }
        let sub = check_command(
            &format!("docker-compose.yml: {name}"),
            &argv,
            &compose_env(service),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        subcommands.insert(name.to_string(), sub);
    }
    assert_eq!(subcommands["coordinator"], "serve");
    assert_eq!(subcommands["worker"], "work");
    // The coordinator's healthcheck asks its readiness, at the port it listens on, with a
    // command the CLI has.
    let check = strings(&services["coordinator"]["healthcheck"]["test"]);
    assert_eq!(
        check[..2],
        ["CMD".to_string(), "la3d".to_string()],
        "{check:?}"
    );
    check_command(
        "docker-compose.yml: coordinator healthcheck",
        &check[2..],
        &BTreeMap::new(),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    // ... on the probe listener, which answers when clients hold every other connection.
    let listen = strings(&services["coordinator"]["command"]);
    let probes = &listen[listen.iter().position(|a| a == "--probe-listen").unwrap() + 1];
    assert_eq!(
        check[2..],
        ["probe".to_string(), format!("http://{probes}/readyz")],
        "{check:?}"
    );
    assert_eq!(services["worker"]["deploy"]["replicas"].as_u64(), Some(3));
    let dockerfile = services["coordinator"]["build"]["dockerfile"]
        .as_str()
        .unwrap();
    assert!(repo(dockerfile).is_file(), "{dockerfile}");
    assert_eq!(
        services["worker"]["image"],
        services["coordinator"]["image"]
    );
    // The database URL the coordinator gets names the compose file's own Postgres.
    let env = compose_env(&services["coordinator"]);
    let pg = &services["postgres"]["environment"];
    let url = format!(
        "postgres://{u}:{p}@postgres:5432/{d}",
        u = pg["POSTGRES_USER"].as_str().unwrap(),
        p = pg["POSTGRES_PASSWORD"].as_str().unwrap(),
        d = pg["POSTGRES_DB"].as_str().unwrap()
    );
    assert_eq!(env["LA3D_DB"], url);
    // The workers reach the coordinator at the port it listens on.
    let listen = strings(&services["coordinator"]["command"]);
    let port = listen[listen.iter().position(|a| a == "--listen").unwrap() + 1]
        .rsplit(':')
        .next()
        .unwrap()
        .to_string();
    assert_eq!(
        compose_env(&services["worker"])["LA3D_COORDINATOR"],
        format!("http://coordinator:{port}")
    );
}

/// A container path of `service` as the host file its volumes mount there.
fn mounted(service: &Value, container: &str) -> std::path::PathBuf {
    for volume in service["volumes"].as_sequence().into_iter().flatten() {
        let Some(spec) = volume.as_str() else {
            continue;
        };
        let mut parts = spec.split(':');
        let (Some(host), Some(inside)) = (parts.next(), parts.next()) else {
            continue;
        };
        if let Some(rest) = container.strip_prefix(inside) {
            return repo(host.trim_start_matches("./")).join(rest.trim_start_matches('/'));
        }
    }
    panic!("{container} is mounted from no host folder: {service:?}")
}

/// The path a `NAME=PATH` value of `--models` in `argv` gives `name`.
fn models_flag(argv: &[String], name: &str) -> String {
    let at = argv.iter().position(|a| a == "--models").expect("--models");
    let value = &argv[at + 1];
    value
        .strip_prefix(&format!("{name}="))
        .unwrap_or_else(|| panic!("--models {value} is not {name}=PATH"))
        .to_string()
}

/// The model servers' file (`deploy/models/compose/servers.toml`) as a table.
fn model_servers() -> toml::Table {
    let path = repo("deploy/models/compose/servers.toml");
    std::fs::read_to_string(&path)
        .unwrap()
        .parse()
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `file` is a models file la3d reads, every stage of the method remote at `url`, each
/// naming a model the servers' file hosts for that capability.
fn served_from(file: &Path, servers: &toml::Table, url: &str) {
    la3d_models::ModelsConfig::load(file).unwrap_or_else(|e| panic!("{e}"));
    let hosted: BTreeMap<&str, &str> = servers["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            let capability = m
                .get("capability")
                .and_then(|c| c.as_str())
                .unwrap_or_else(|| panic!("{m}: the file gives each model's capability"));
            (m["name"].as_str().unwrap(), capability)
        })
        .collect();
    let served: toml::Table = std::fs::read_to_string(file).unwrap().parse().unwrap();
    for capability in [
        "relative_geometry",
        "metric_depth",
        "segmentation",
        "super_resolution",
        "amodal_completion",
        "image_to_3d",
        "matcher",
        "detection",
    ] {
        let section = served
            .get(capability)
            .unwrap_or_else(|| panic!("{}: no [{capability}]", file.display()));
        assert_eq!(section["backend"].as_str(), Some("remote"), "{capability}");
        assert_eq!(section["url"].as_str(), Some(url), "{capability}");
        let model = section["model"].as_str().unwrap();
        assert_eq!(
            hosted.get(model).copied(),
            Some(capability),
            "{}: [{capability}] names {model}, which the servers' file hosts as {:?}",
            file.display(),
            hosted.get(model)
        );
    }
}

/// `docker compose --profile gpu up`: la3d's model servers on the host's GPUs, and workers
/// whose models file takes every capability from them by the names the servers' file
/// gives, at the port it serves; the coordinator offers that file under the same name.
#[test]
fn the_gpu_profile_serves_every_capability_from_la3ds_model_servers() {
    let text = std::fs::read_to_string(repo("docker-compose.yml")).unwrap();
    let doc: Value = serde_yaml_ng::from_str(&text).unwrap();
    let services = &doc["services"];
    let (models, worker) = (&services["models"], &services["worker-gpu"]);
    for service in [models, worker] {
        assert_eq!(strings(&service["profiles"]), ["gpu"]);
    }
    assert!(
        services["worker"]["profiles"].is_null(),
        "the CPU workers run without it"
    );
    let dockerfile = models["build"]["dockerfile"].as_str().unwrap();
    assert_eq!(dockerfile, "deploy/models/Dockerfile");
    let docker = std::fs::read_to_string(repo(dockerfile)).unwrap();
    for line in [
        "COPY deploy/models/requirements.txt deploy/models/requirements-nodeps.txt ./",
        "RUN pip install -r requirements.txt \\",
        "    && pip install --no-deps -r requirements-nodeps.txt",
        "COPY deploy/models/la3d_models ./la3d_models",
        "ENTRYPOINT [\"python\", \"-m\", \"la3d_models\"]",
        "    HF_HUB_OFFLINE=1",
    ] {
        assert!(
            docker.lines().any(|l| l == line),
            "{dockerfile}: no line {line:?}"
        );
    }
    let devices = &models["deploy"]["resources"]["reservations"]["devices"][0];
    assert_eq!(devices["driver"].as_str(), Some("nvidia"));
    assert_eq!(strings(&devices["capabilities"]), ["gpu"]);

    let command = strings(&models["command"]);
    assert_eq!(command[0], "--config");
    assert_eq!(
        mounted(models, &command[1]),
        repo("deploy/models/compose/servers.toml")
    );
    let servers = model_servers();
    let port = servers["server"]["http_port"].as_integer().unwrap();
    let argv = strings(&worker["command"]);
    assert_eq!(
        check_command(
            "docker-compose.yml: worker-gpu",
            &argv,
            &compose_env(worker)
        )
        .unwrap(),
        "work"
    );
    let served_in = models_flag(&argv, "served");
    let coordinator = strings(&services["coordinator"]["command"]);
    assert_eq!(models_flag(&coordinator, "served"), served_in);
    let file = mounted(worker, &served_in);
    assert_eq!(file, mounted(&services["coordinator"], &served_in));
    served_from(&file, &servers, &format!("http://models:{port}"));
    assert_eq!(
        worker["depends_on"]["models"]["condition"].as_str(),
        Some("service_healthy")
    );
    let ready = strings(&models["healthcheck"]["test"]).join(" ");
    assert!(
        ready.contains(&format!("127.0.0.1:{port}/v2/health/ready")),
        "{ready}"
    );
}

#[test]
fn the_dockerfile_builds_and_runs_the_la3d_binary() {
    let text = std::fs::read_to_string(repo("deploy/Dockerfile")).unwrap();
    let from: Vec<&str> = text.lines().filter(|l| l.starts_with("FROM ")).collect();
    assert_eq!(
        from.len(),
        4,
        "a build stage, ONNX Runtime's wheel, the review page's npm install and the runtime stage"
    );
    assert!(text.contains("cargo build --release --locked -p la3d"));
    assert!(text.contains("ENTRYPOINT [\"la3d\"]"));
    // The image's ONNX Runtime is the version the tests run (scripts/setup-onnx pins it),
    // and the path `ort` loads is the one the image copies it to.
    let setup = std::fs::read_to_string(repo("scripts/setup-onnx")).unwrap();
    let pin = setup
        .split_whitespace()
        .find(|w| w.starts_with("onnxruntime=="))
        .expect("scripts/setup-onnx pins onnxruntime");
    assert!(text.contains(pin), "the Dockerfile installs {pin}");
    let version = pin.trim_start_matches("onnxruntime==");
    let lib = format!("/usr/local/lib/libonnxruntime.so.{version}");
    assert!(
        text.contains(&format!("ENV ORT_DYLIB_PATH={lib}")),
        "ORT_DYLIB_PATH={lib}"
    );
    assert!(text.contains(&format!(
        "COPY --from=onnxruntime /libonnxruntime.so.{version} {lib}"
    )));
    // The review page's libraries: installed from the committed lock, where the flag
    // `serve --web-assets` (its variable) says.
    assert!(text.contains(
        "COPY services/coordinator/web/package.json services/coordinator/web/package-lock.json"
    ));
    assert!(text.contains("RUN npm ci"));
    let assets = text
        .lines()
        .find_map(|l| l.strip_prefix("ENV LA3D_WEB_ASSETS="))
        .expect("the image sets LA3D_WEB_ASSETS");
    assert!(text.contains(&format!(
        "COPY --from=web /web/node_modules {assets}/node_modules"
    )));
    let env = BTreeMap::from([("LA3D_WEB_ASSETS".to_string(), assets.to_string())]);
    check_command("deploy/Dockerfile", &["serve".to_string()], &env).unwrap();
}

#[test]
fn kubernetes_manifests_match_the_cli_and_each_other() {
    let mut deployments = BTreeMap::new();
    let mut others = Vec::new();
    for file in ["deploy/k8s/coordinator.yaml", "deploy/k8s/worker.yaml"] {
        let text = std::fs::read_to_string(repo(file)).unwrap();
        for doc in serde_yaml_ng::Deserializer::from_str(&text) {
            let doc = Value::deserialize(doc).unwrap();
            let kind = doc["kind"].as_str().unwrap().to_string();
            let name = doc["metadata"]["name"].as_str().unwrap().to_string();
            if kind == "Deployment" {
                for c in doc["spec"]["template"]["spec"]["containers"]
                    .as_sequence()
                    .unwrap()
                {
                    let sub = check_command(
                        &format!("{file}: {name}"),
                        &strings(&c["args"]),
                        &k8s_env(c),
                    )
                    .unwrap_or_else(|e| panic!("{e}"));
                    deployments.insert(name.clone(), (sub, doc.clone(), c.clone()));
                }
            } else {
                others.push((kind, name, doc));
            }
        }
    }
    assert_eq!(deployments["la3d-coordinator"].0, "serve");
    assert_eq!(deployments["la3d-worker"].0, "work");
    let service = others.iter().find(|(k, _, _)| k == "Service").unwrap();
    let selected = &deployments["la3d-coordinator"].1["spec"]["selector"]["matchLabels"];
    assert_eq!(&service.2["spec"]["selector"], selected);
    let worker_env = k8s_env(&deployments["la3d-worker"].2);
    assert_eq!(
        worker_env["LA3D_COORDINATOR"],
        format!("http://{}:8080", service.1),
        "workers reach the coordinator's Service"
    );
    // The coordinator's probes and metrics go to its probe listener's port.
    let coordinator = &deployments["la3d-coordinator"].2;
    let args = strings(&coordinator["args"]);
    let probes = &args[args.iter().position(|a| a == "--probe-listen").unwrap() + 1];
    let probe_port: u64 = probes.rsplit(':').next().unwrap().parse().unwrap();
    let ports = coordinator["ports"].as_sequence().unwrap();
    let named = ports
        .iter()
        .find(|p| p["containerPort"].as_u64() == Some(probe_port))
        .and_then(|p| p["name"].as_str())
        .unwrap();
    for probe in ["readinessProbe", "livenessProbe"] {
        assert_eq!(coordinator[probe]["httpGet"]["port"], named, "{probe}");
    }
    assert_eq!(
        deployments["la3d-coordinator"].1["spec"]["template"]["metadata"]["annotations"]
            ["prometheus.io/port"],
        probe_port.to_string()
    );
    // No shared volume: data from a bucket, with the store's settings from one Secret.
    for (name, (_, doc, container)) in &deployments {
        let volumes = &doc["spec"]["template"]["spec"]["volumes"];
        assert!(
            volumes
                .as_sequence()
                .into_iter()
                .flatten()
                .all(|v| v.get("persistentVolumeClaim").is_none()),
            "{name} mounts a volume claim"
        );
        assert_eq!(
            container["envFrom"][0]["secretRef"]["name"], "la3d-object-store",
            "{name}"
        );
        // Each Deployment has a disruption budget over its own pods.
        let selector = &doc["spec"]["selector"]["matchLabels"];
        assert!(
            others.iter().any(|(k, _, d)| k == "PodDisruptionBudget"
                && &d["spec"]["selector"]["matchLabels"] == selector),
            "{name} has no PodDisruptionBudget"
        );
    }
    let root = &args[args.iter().position(|a| a == "--data-root").unwrap() + 1];
    assert!(root.starts_with("s3://"), "{root}");
    // The worker's pod outlives its drain, and its cache fits its volume.
    let worker = &deployments["la3d-worker"];
    let grace: f64 = worker_env["LA3D_GRACE_SECONDS"].parse().unwrap();
    let pod = &worker.1["spec"]["template"]["spec"];
    assert!(pod["terminationGracePeriodSeconds"].as_f64().unwrap() > grace);
    let cache_mib: u64 = worker_env["LA3D_OBJECT_CACHE_MIB"].parse().unwrap();
    let limit = pod["volumes"][0]["emptyDir"]["sizeLimit"].as_str().unwrap();
    let limit_mib: u64 = limit.strip_suffix("Gi").unwrap().parse::<u64>().unwrap() * 1024;
    assert!(
        cache_mib <= limit_mib,
        "{cache_mib} MiB of cache in {limit}"
    );
    assert_eq!(pod["volumes"][0]["name"], "cache");
    assert_eq!(worker_env["LA3D_OBJECT_CACHE_DIR"], "/cache");
    let scaler = others.iter().find(|(k, _, _)| k == "ScaledObject").unwrap();
    assert_eq!(scaler.2["spec"]["scaleTargetRef"]["name"], "la3d-worker");
    let query = scaler.2["spec"]["triggers"][0]["metadata"]["query"]
        .as_str()
        .unwrap();
    assert!(query.contains("la3d_jobs{state=\"available\"}"));
    let metrics = include_str!("../../services/coordinator/src/metrics.rs");
    assert!(
        metrics.contains("la3d_jobs{{kind=\\\"{}\\\",state=\\\"{s}\\\"}}"),
        "the gauge the scaler reads"
    );
}

/// A value under a compose tag (`!reset`, `!override`) as the value it carries.
fn untagged(v: &Value) -> &Value {
    match v {
        Value::Tagged(t) => &t.value,
        other => other,
    }
}

/// `deploy/compose.s3.yml`, laid over the main compose file: the coordinator and the
/// workers read every dataset from the overlay's own S3 server, mount no shared folder,
/// and their commands parse with the environment they end up with.
#[test]
fn the_compose_bucket_overlay_takes_the_datasets_from_its_s3_server() {
    let read = |path: &str| -> Value {
        serde_yaml_ng::from_str(&std::fs::read_to_string(repo(path)).unwrap()).unwrap()
    };
    let (base, overlay) = (read("docker-compose.yml"), read("deploy/compose.s3.yml"));
    let s3 = &overlay["services"]["s3"];
    let address = strings(&s3["command"]);
    let port = &address[address.iter().position(|a| a == "--address").unwrap() + 1];
    let user = s3["environment"]["MINIO_ROOT_USER"].as_str().unwrap();
    let bucket = overlay["services"]["s3-bucket"]["entrypoint"][2]
        .as_str()
        .unwrap()
        .to_string();
    for name in ["coordinator", "worker"] {
        let over = &overlay["services"][name];
        let mut env = compose_env(&base["services"][name]);
        env.extend(compose_env(over));
        let argv = strings(&over["command"]);
        check_command(&format!("deploy/compose.s3.yml: {name}"), &argv, &env)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(env["AWS_ENDPOINT"], format!("http://s3{port}"), "{name}");
        assert_eq!(env["AWS_ACCESS_KEY_ID"], user, "{name}");
        // The main file's ./data mount is replaced, not merged into.
        assert!(
            matches!(&over["volumes"], Value::Tagged(_)),
            "{name}: its volumes must be tagged !reset or !override"
        );
        let volumes = untagged(&over["volumes"]).as_sequence().unwrap();
        assert!(
            volumes.iter().all(|v| v["type"].as_str() == Some("tmpfs")),
            "{name}: {volumes:?}"
        );
    }
    let serve = strings(&overlay["services"]["coordinator"]["command"]);
    let root = &serve[serve.iter().position(|a| a == "--data-root").unwrap() + 1];
    let made = root.strip_prefix("s3://").unwrap();
    assert!(bucket.contains(&format!("s3/{made}")), "{bucket}");
    // The worker's cache fits in its tmpfs.
    let work = strings(&overlay["services"]["worker"]["command"]);
    let mib: u64 = work[work.iter().position(|a| a == "--object-cache-mib").unwrap() + 1]
        .parse()
        .unwrap();
    let tmpfs = untagged(&overlay["services"]["worker"]["volumes"])[0]["tmpfs"]["size"]
        .as_u64()
        .unwrap();
    assert!(mib << 20 < tmpfs, "{mib} MiB in {tmpfs} bytes");
}

/// `deploy/k8s/models.yaml`: the InferenceService runs the model servers' image on a GPU
/// with the servers' file from its ConfigMap, at the port that file serves; the coordinator
/// and the workers mount the `served` models file from theirs, and that file takes every
/// stage from the Service KServe makes for the InferenceService.
#[test]
fn the_kserve_inference_service_serves_what_the_workers_ask() {
    let docs = |file: &str| -> Vec<Value> {
        let text = std::fs::read_to_string(repo(file)).unwrap();
        serde_yaml_ng::Deserializer::from_str(&text)
            .map(|d| Value::deserialize(d).unwrap())
            .collect()
    };
    let models = docs("deploy/k8s/models.yaml");
    let isvc = models
        .iter()
        .find(|d| d["kind"] == "InferenceService")
        .unwrap();
    let name = isvc["metadata"]["name"].as_str().unwrap();
    let predictor = &isvc["spec"]["predictor"];
    let container = &predictor["containers"][0];
    let args = strings(&container["args"]);
    assert_eq!(args, ["--config", "/etc/la3d/servers.toml"]);
    let servers = model_servers();
    let port = servers["server"]["http_port"]
        .as_integer()
        .and_then(|p| u64::try_from(p).ok());
    assert_eq!(container["ports"][0]["containerPort"].as_u64(), port);
    assert_eq!(
        container["readinessProbe"]["httpGet"]["port"].as_u64(),
        port
    );
    assert_eq!(
        container["readinessProbe"]["httpGet"]["path"].as_str(),
        Some("/v2/health/ready")
    );
    assert_eq!(
        container["resources"]["limits"]["nvidia.com/gpu"].as_str(),
        Some("1")
    );
    // The volumes hold what servers.toml names: its weights under /weights, itself at
    // /etc/la3d from the ConfigMap the header's `kubectl create configmap` makes.
    let header = std::fs::read_to_string(repo("deploy/k8s/models.yaml")).unwrap();
    let mounts = container["volumeMounts"].as_sequence().unwrap();
    let volume_at = |path: &str| {
        let mount = mounts.iter().find(|m| m["mountPath"] == path).unwrap();
        predictor["volumes"]
            .as_sequence()
            .unwrap()
            .iter()
            .find(|v| v["name"] == mount["name"])
            .unwrap()
            .clone()
    };
    let config_map = volume_at("/etc/la3d")["configMap"]["name"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(header.contains(&format!(
        "kubectl create configmap {config_map} --from-file=deploy/models/compose/servers.toml"
    )));
    let claim = volume_at("/weights")["persistentVolumeClaim"]["claimName"].clone();
    assert!(models
        .iter()
        .any(|d| d["kind"] == "PersistentVolumeClaim" && d["metadata"]["name"] == claim));
    for m in servers["models"].as_array().unwrap() {
        let weights = m["weights"].as_str().unwrap();
        assert!(weights.starts_with("/weights/"), "{weights}");
    }

    // The coordinator and the workers: `--models served=...` from the la3d-served-models
    // ConfigMap, made from deploy/k8s/served.toml, which names KServe's Service.
    for file in ["deploy/k8s/coordinator.yaml", "deploy/k8s/worker.yaml"] {
        let text = std::fs::read_to_string(repo(file)).unwrap();
        let deployment = docs(file)
            .into_iter()
            .find(|d| d["kind"] == "Deployment")
            .unwrap();
        let pod = &deployment["spec"]["template"]["spec"];
        let container = &pod["containers"][0];
        let path = models_flag(&strings(&container["args"]), "served");
        let mount = container["volumeMounts"]
            .as_sequence()
            .unwrap()
            .iter()
            .find(|m| path.starts_with(m["mountPath"].as_str().unwrap()))
            .unwrap_or_else(|| panic!("{file}: nothing mounted at {path}"));
        let volume = pod["volumes"]
            .as_sequence()
            .unwrap()
            .iter()
            .find(|v| v["name"] == mount["name"])
            .unwrap();
        let map = volume["configMap"]["name"].as_str().unwrap();
        let key = Path::new(&path).file_name().unwrap().to_string_lossy();
        assert_eq!(key, "served.toml");
        let made = format!("kubectl create configmap {map} --from-file=deploy/k8s/{key}");
        assert!(
            text.contains(&made)
                || std::fs::read_to_string(repo("deploy/k8s/coordinator.yaml"))
                    .unwrap()
                    .contains(&made),
            "{file}: say how {map} is made"
        );
    }
    served_from(
        &repo("deploy/k8s/served.toml"),
        &servers,
        &format!("http://{name}-predictor"),
    );
}
