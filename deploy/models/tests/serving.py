"""What the server tests share: a photo, a server started on a models file of the test's
own, and requests as la3d's remote backend sends them."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
from PIL import Image

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
PHOTO = REPO / "testdata" / "coco_examples" / "000000044260.jpg"


# A model's options that make its batcher wait (up to 5 s) until three requests are in, so
# that three requests sent at once run as one batch on any machine, however loaded.
BATCHED = {"max_batch": 3, "batch_wait_ms": 5000}


def at_once(calls):
    """Each call on a thread of its own, all started together; their results in order."""
    with ThreadPoolExecutor(len(calls)) as pool:
        return list(pool.map(lambda call: call(), calls))


def batch_sizes(answers) -> list:
    """What each answer says of the batch it ran in (`parameters.batch_size`)."""
    return [a.get("parameters", {}).get("batch_size") for a in answers]


def photo(width: int, height: int) -> np.ndarray:
    """A COCO photo at this size (RGB, uint8)."""
    return np.asarray(Image.open(PHOTO).convert("RGB").resize((width, height), Image.BILINEAR))


def png_b64(rgb: np.ndarray) -> str:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(path: Path, models: list[dict], port: int = 8080) -> None:
    """A models file: each model's keys, and its `options` table."""
    lines = [f"[server]\nhttp_port = {port}\n"]
    for m in models:
        lines.append("[[models]]")
        for key in ("name", "architecture", "capability", "weights", "device"):
            if key in m:
                lines.append(f"{key} = {json.dumps(m[key])}")
        lines.append("[models.options]")
        for key, value in m.get("options", {}).items():
            lines.append(f"{key} = {json.dumps(value)}")
        lines.append("")
    path.write_text("\n".join(lines))


def run_module(config: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "la3d_models", "--config", str(config), *extra],
        cwd=HERE.parent, capture_output=True, text=True, timeout=timeout,
    )


@contextlib.contextmanager
def server(models: list[dict], folder: Path):
    """A server on these models, its base URL while the block runs; stopped after."""
    port = free_port()
    config = folder / "models.toml"
    write_config(config, models, port)
    log_path = folder / "server.log"
    with open(log_path, "w") as log:
        process = subprocess.Popen([sys.executable, "-m", "la3d_models", "--config", str(config)],
                                   cwd=HERE.parent, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    started = time.monotonic()
    try:
        while True:
            assert process.poll() is None, log_path.read_text()
            try:
                if urllib.request.urlopen(f"{base}/v2/health/ready", timeout=2).status == 200:
                    break
            except (urllib.error.URLError, ConnectionError):
                pass
            assert time.monotonic() - started < 180, "the model server did not come up"
            time.sleep(0.25)
        yield base
    finally:
        process.terminate()
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()


def image_tensor(rgb: np.ndarray, name: str = "image") -> dict:
    return {"name": name, "shape": [1], "datatype": "BYTES", "data": [png_b64(rgb)],
            "parameters": {"content_type": "base64"}}


def infer(base: str, model: str, inputs: list[dict], outputs=()):
    """A request as la3d sends it (JSON answer): the answer's tensors and the answer."""
    body = {"id": "t", "inputs": inputs}
    if outputs:
        body["outputs"] = [{"name": n} for n in outputs]
    request = urllib.request.Request(f"{base}/v2/models/{model}/infer", data=json.dumps(body).encode(),
                                     headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=300) as r:
        answer = json.load(r)
    tensors = {}
    for o in answer["outputs"]:
        data = [np.nan if v is None else v for v in o["data"]]
        dtype = bool if o["datatype"] == "BOOL" else np.float64
        tensors[o["name"]] = np.array(data, dtype=dtype).reshape(o["shape"])
    return tensors, answer
