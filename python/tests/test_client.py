"""`la3d.Client` against a real `la3d serve` and `la3d work`: a synthetic dataset
submitted, labelled, exported and evaluated from Python; the review driven; the API's
errors as exceptions."""

import json
import subprocess
import time

import pytest
from conftest import TESTDATA, la3d_binary

import la3d


def start(args, **kw):
    return subprocess.Popen([str(la3d_binary()), *args], **kw)


@pytest.fixture(scope="module")
def coordinator(tmp_path_factory):
    root = tmp_path_factory.mktemp("service")
    data = root / "data"
    subprocess.run([str(la3d_binary()), "synth", "--images", "4", "--seed", "3", "--profile", "clean",
                    "--cameras", str(TESTDATA / "coco3d_val_oracle2d.json"), "--out", str(data)],
                   check=True, stdout=subprocess.DEVNULL)
    serve = start(["serve", "--listen", "127.0.0.1:0", "--db", f"sqlite://{root / 'store.sqlite'}",
                   "--data-root", str(root), "--admin-token", "admin-secret", "--worker-token", "worker-secret"],
                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    procs = [serve]
    try:
        url = None
        for line in serve.stdout:
            if line.startswith("listening on "):
                url = line.split()[-1]
                break
        assert url, "la3d serve never said where it listens"
        procs.append(start(["work", "--coordinator", url, "--token", "worker-secret", "--slots", "2"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield url, data
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_dataset_is_labelled_exported_and_evaluated_from_python(coordinator, tmp_path):
    url, data = coordinator
    client = la3d.Client(url, "admin-secret", timeout=30)
    assert client.url == url
    submitted = client.submit({"name": "from-python", "coco": str(data / "instances.json"),
                               "images": str(data / "images"), "artifacts": str(data / "artifacts")})
    dataset = submitted["id"]
    assert client.submit({"name": "from-python", "coco": str(data / "instances.json"),
                          "images": str(data / "images"), "artifacts": str(data / "artifacts")})["id"] == dataset
    progress = client.wait(dataset, timeout=300, poll=0.2)
    assert progress["state"] == "done" and progress["boxes"] > 0, progress
    assert any(d["id"] == dataset for d in client.datasets()["datasets"])
    out = tmp_path / "labels.json"
    written = client.export(dataset, out)
    assert written == out.stat().st_size > 0
    labels = la3d.read_coco3d(out)
    assert len(labels["annotations"]) == progress["boxes"]
    assert client.export_json(dataset) == json.loads(out.read_text())
    result = la3d.evaluate(data / "coco3d_gt.json", out, relative=True)
    # The clean world: the method recovers its layout.
    assert result["AP"] > 50, result["AP"]
    assert client.failures(dataset)["groups"] == []


def test_the_review_is_driven_from_python(coordinator):
    url, data = coordinator
    client = la3d.Client(url, "admin-secret")
    dataset = client.submit({"name": "review-from-python", "coco": str(data / "instances.json"),
                             "images": str(data / "images"), "artifacts": str(data / "artifacts")})["id"]
    client.wait(dataset, timeout=300, poll=0.2)
    assert client.open_review(dataset)["jobs"] > 0
    image = client.claim_review(dataset, {"annotator": "ada"})["image"]
    assert image["state"] == "held" and image["lease_token"]
    first = next(b for b in image["boxes"] if b["box"] is not None)
    moved = dict(first["box"], center_cam=[c + d for c, d in zip(first["box"]["center_cam"], [0.1, 0.0, 0.0])])
    after = client.change_review(dataset, image["image_id"], {
        "token": image["lease_token"], "version": image["version"],
        "change": {"action": "edit", "annotation_id": first["annotation_id"], "box": moved}})
    assert after["version"] == image["version"] + 1
    edited = next(b for b in after["boxes"] if b["annotation_id"] == first["annotation_id"])
    assert edited["status"] == "refined" and edited["box"]["center_cam"] == moved["center_cam"]
    client.submit_review(dataset, image["image_id"], {"token": image["lease_token"], "version": after["version"],
                                                       "time_ms": 1500})
    report = client.review_report(dataset)
    assert report["images_done"] == 1 and report["time_ms"] == 1500
    refined = client.export_json(dataset, labels="reviewed_only")
    box = next(a for a in refined["annotations"] if a["coco_annotation_id"] == first["annotation_id"])
    assert box["center_cam"] == pytest.approx(moved["center_cam"], abs=1e-9)


def test_api_errors_are_exceptions_with_the_apis_fields(coordinator):
    url, _ = coordinator
    client = la3d.Client(url, "admin-secret")
    with pytest.raises(la3d.ApiError) as e:
        client.progress(987654)
    assert (e.value.status, e.value.code, e.value.transient) == (404, "not_found", False)
    with pytest.raises(la3d.ApiError) as e:
        la3d.Client(url, "wrong").datasets()
    assert e.value.status == 401 and e.value.code == "unauthorized"
    with pytest.raises(la3d.ApiError) as e:
        client.submit({"name": "outside", "coco": "/etc/passwd", "images": "/etc"})
    assert e.value.code == "path_outside_roots"
    # Checked against the contract before anything is sent.
    with pytest.raises(ValueError, match=r"dataset\.coco: invalid type"):
        client.submit({"name": "x", "coco": 5, "images": "y"})
    with pytest.raises(ValueError, match=r"dataset: missing field `images`"):
        client.submit({"name": "x", "coco": "y"})
    with pytest.raises(ValueError, match="labels"):
        client.export(1, "/dev/null", labels="all")
    with pytest.raises(la3d.Unreachable):
        la3d.Client("http://127.0.0.1:9", timeout=2).datasets()
    with pytest.raises(ValueError, match="url"):
        la3d.Client("ftp://example.org")
    assert issubclass(la3d.Unreachable, ConnectionError) and issubclass(la3d.ApiError, la3d.Error)


def test_cancel_resume_and_retry_from_python(coordinator):
    url, data = coordinator
    client = la3d.Client(url, "admin-secret")
    dataset = client.submit({"name": "cancelled-from-python", "coco": str(data / "instances.json"),
                             "images": str(data / "images"), "artifacts": str(data / "artifacts")})["id"]
    client.cancel(dataset)
    assert client.progress(dataset)["state"] == "cancelled"
    client.resume(dataset)
    progress = client.wait(dataset, timeout=300, poll=0.2)
    assert progress["state"] == "done" and progress["boxes"] > 0
    # Nothing died, so nothing goes back; a code that no job died of neither.
    assert client.retry_failed(dataset)["jobs"] == 0
    assert client.retry_failed(dataset, "timed_out")["jobs"] == 0
    assert len(client.skipped(dataset)) == sum(progress["skipped"].values())
    workers = client.workers()["workers"]
    assert workers and all("id" in w for w in workers)
