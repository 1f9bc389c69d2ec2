"""The deployment's model-server files as the servers read them: the compose profile's and
the KServe manifest's `servers.toml` is a configuration the servers start with once its
weights exist (every architecture, option and capability known, each architecture with a
server), and the image's command line is one the servers' own parser takes."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from la3d_models import __main__ as entry
from la3d_models import config

from serving import REPO

SERVERS = REPO / "deploy" / "models" / "compose" / "servers.toml"


def test_the_deployments_servers_file_is_one_the_servers_start_with(tmp_path):
    text = SERVERS.read_text()
    # The weights where the volume would hold them: files for checkpoints, folders else.
    weights = tmp_path / "weights"
    for line in text.splitlines():
        if line.startswith("weights = "):
            path = weights / json.loads(line.split("=", 1)[1].strip()).removeprefix("/weights/")
            if path.suffix in (".pt", ".pth", ".ckpt"):
                path.parent.mkdir(parents=True, exist_ok=True)
                path.touch()
            else:
                path.mkdir(parents=True, exist_ok=True)
    parsed = config.parse(text.replace('"/weights/', f'"{weights}/'), str(SERVERS))
    assert {m.capability for m in parsed.models} == {
        "relative_geometry", "metric_depth", "segmentation", "super_resolution", "amodal_completion",
        "image_to_3d", "matcher", "detection"}
    for spec in parsed.models:
        assert spec.device == "cuda", spec
        served = entry.build(spec)
        assert served.name == spec.name


def test_the_weights_not_yet_on_the_volume_stop_the_start_naming_the_model():
    try:
        config.parse(SERVERS.read_text(), str(SERVERS))
    except config.ConfigError as e:
        assert "model 'moge'" in str(e) and "/weights/moge-2-vitl-normal/model.pt" in str(e), e
    else:
        raise AssertionError("weights that do not exist were accepted")


def test_the_image_and_the_compose_service_give_a_command_the_servers_take():
    dockerfile = (REPO / "deploy" / "models" / "Dockerfile").read_text()
    cmd = next(line for line in dockerfile.splitlines() if line.startswith("CMD "))
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    manifests = list(yaml.safe_load_all((REPO / "deploy" / "k8s" / "models.yaml").read_text()))
    isvc = next(d for d in manifests if d and d["kind"] == "InferenceService")
    for argv in (json.loads(cmd.removeprefix("CMD ")), compose["services"]["models"]["command"],
                 isvc["spec"]["predictor"]["containers"][0]["args"]):
        args = entry.parser().parse_args(argv)
        assert Path(args.config).name == "servers.toml", argv
