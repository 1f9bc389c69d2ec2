"""The model servers' configuration: one TOML file naming every model a process hosts.

    [server]
    http_port = 8080          # the Open Inference Protocol's REST port

    [[models]]
    name = "moge"             # the name la3d's models file gives as `model`
    architecture = "moge-2"   # what code loads and runs it (ARCHITECTURES below)
    weights = "Ruicheng/moge-2-vitl-normal"   # a local checkpoint or a hub id
    device = "cuda"           # cpu, cuda, cuda:1, ...
    [models.options]          # the architecture's own settings (see its module)
    resolution_level = 9

Weights are read once, at start: a local path as it is, a hub id through the package's
own loader (which downloads only when the id is not cached; la3d never downloads). A
configuration that names an unknown architecture, option or device, or weights that do
not exist, refuses to start with the file, the model and the key in the message.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration the servers cannot start with: where and why."""


# architecture -> (capabilities it serves, options it takes)
ARCHITECTURES: dict[str, tuple[tuple[str, ...], frozenset[str]]] = {
    "moge-1": (("relative_geometry",), frozenset({"resolution_level", "num_tokens", "use_fp16"})),
    "moge-2": (
        ("relative_geometry", "metric_depth"),
        frozenset({"resolution_level", "num_tokens", "use_fp16"}),
    ),
    "depth-pro": (("metric_depth",), frozenset()),
    "sam-vit-b": (("segmentation",), frozenset()),
    "sam-vit-l": (("segmentation",), frozenset()),
    "sam-vit-h": (("segmentation",), frozenset()),
    "loftr": (("matcher",), frozenset({"threshold", "max_side"})),
    "sd-x4-upscaler": (
        ("super_resolution",),
        frozenset({"prompt", "num_inference_steps", "guidance_scale", "noise_level", "seed"}),
    ),
    "instruct-pix2pix": (
        ("amodal_completion",),
        frozenset({"num_inference_steps", "image_guidance_scale", "guidance_scale", "background_tolerance", "seed"}),
    ),
    "owlv2": (("detection",), frozenset({"threshold", "max_detections"})),
    "shap-e": (("image_to_3d",), frozenset({"num_inference_steps", "guidance_scale", "frame_size", "seed"})),
}


# Every server batches concurrent requests (protocol.Batcher): how many, gathered how long.
BATCH_OPTIONS = {"max_batch": (int, 1, 64), "batch_wait_ms": ((int, float), 0, 10000)}


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    name: str
    architecture: str
    capability: str
    weights: str
    device: str
    options: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    http_port: int
    models: tuple[ModelSpec, ...]


def _looks_like_path(weights: str) -> bool:
    """Meant as a local checkpoint even where none exists (so a typo is not sent to the hub)."""
    return weights.startswith(("/", ".", "~")) or weights.endswith((".pt", ".pth", ".ckpt", ".safetensors"))


def parse(text: str, source: str = "models.toml") -> ServerConfig:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not TOML: {e}") from e
    unknown = set(doc) - {"server", "models"}
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {sorted(unknown)} (expected [server] and [[models]])")
    server = doc.get("server", {})
    port = server.get("http_port", 8080)
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigError(f"{source}: [server] http_port: {port!r} is not a port")
    entries = doc.get("models")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{source}: no [[models]]: a server hosts at least one model")
    models = []
    for i, entry in enumerate(entries):
        where = f"{source}: [[models]] #{i + 1}"
        known = {"name", "architecture", "capability", "weights", "device", "options"}
        extra = set(entry) - known
        if extra:
            raise ConfigError(f"{where}: unknown key(s) {sorted(extra)}")
        for key in ("name", "architecture", "weights"):
            if not isinstance(entry.get(key), str) or not entry[key]:
                raise ConfigError(f"{where}: `{key}` is required (a string)")
        where = f"{source}: model {entry['name']!r}"
        arch = entry["architecture"]
        if arch not in ARCHITECTURES:
            raise ConfigError(f"{where}: architecture {arch!r} is not one of {sorted(ARCHITECTURES)}")
        capabilities, option_names = ARCHITECTURES[arch]
        capability = entry.get("capability", capabilities[0])
        if capability not in capabilities:
            raise ConfigError(f"{where}: {arch} serves {list(capabilities)}, not {capability!r}")
        options = entry.get("options", {})
        option_names = option_names | set(BATCH_OPTIONS)
        if not isinstance(options, dict) or set(options) - option_names:
            raise ConfigError(
                f"{where}: [models.options] {sorted(set(options) - option_names)} are not options of "
                f"{arch} ({sorted(option_names)})"
            )
        for key, (kind, low, high) in BATCH_OPTIONS.items():
            value = options.get(key, low)
            if isinstance(value, bool) or not isinstance(value, kind) or not low <= value <= high:
                raise ConfigError(f"{where}: [models.options] {key} = {value!r} is not a number from {low} to {high}")
        device = entry.get("device", "cpu")
        if not isinstance(device, str) or not (device == "cpu" or device.startswith("cuda")):
            raise ConfigError(f"{where}: device {device!r} is not cpu or cuda[:N]")
        weights = entry["weights"]
        path = Path(weights).expanduser()
        if path.exists():
            weights = str(path)
        elif _looks_like_path(weights):
            raise ConfigError(f"{where}: weights {weights!r}: no such file or folder")
        if any(m.name == entry["name"] for m in models):
            raise ConfigError(f"{where}: a second model of that name")
        models.append(ModelSpec(entry["name"], arch, capability, weights, device, dict(options)))
    return ServerConfig(http_port=port, models=tuple(models))


def load(path: str) -> ServerConfig:
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ConfigError(f"{path}: {e.strerror}") from e
    return parse(text, path)
