"""Seeded garbage into every function: each returns or raises an ordinary exception
(never PyO3's PanicException, a BaseException, and never a crash of the interpreter)."""

import numpy as np
import pytest

import la3d

SEED = 424242


def garbage(rng):
    kind = rng.integers(0, 9)
    shape = tuple(int(v) for v in rng.integers(0, 10, size=rng.integers(0, 4)))
    if kind == 0:
        return rng.normal(size=shape) * 10.0 ** float(rng.integers(-300, 300))
    if kind == 1:
        a = rng.normal(size=shape)
        a.flat[: a.size // 2] = rng.choice([np.nan, np.inf, -np.inf, 0.0, 1e308])
        return a
    if kind == 2:
        return None
    if kind == 3:
        return "x" * int(rng.integers(0, 5))
    if kind == 4:
        return {"images": [], "annotations": [{"id": -1}], "categories": None}
    if kind == 5:
        return [[[float(v) for v in rng.normal(size=3)] for _ in range(8)]] * int(rng.integers(0, 3))
    if kind == 6:
        return rng.integers(-5, 5, size=shape)
    if kind == 7:
        return b"\x00\xff{" * int(rng.integers(0, 4))
    return np.zeros((int(rng.integers(0, 3)), 8, 3))


CALLS = [
    ("box3d_overlap", lambda a, b, c: la3d.box3d_overlap(a, b)),
    ("box_to_corners", lambda a, b, c: la3d.box_to_corners(a, b, c)),
    ("corners_to_box", lambda a, b, c: la3d.corners_to_box(a)),
    ("project", lambda a, b, c: la3d.project(a, b)),
    ("unproject", lambda a, b, c: la3d.unproject(a, b, c)),
    ("projected_boxes", lambda a, b, c: la3d.projected_boxes(a, b)),
    ("evaluate", lambda a, b, c: la3d.evaluate(a, b)),
    ("read_coco3d", lambda a, b, c: la3d.read_coco3d(a)),
]


@pytest.mark.parametrize("name,call", CALLS, ids=[c[0] for c in CALLS])
def test_garbage_raises_ordinary_exceptions(name, call):
    print(f"seed {SEED}")
    rng = np.random.default_rng(SEED)
    outcomes = set()
    for _ in range(300):
        args = [garbage(rng) for _ in range(3)]
        try:
            call(*args)
            outcomes.add("returned")
        except Exception as e:  # noqa: BLE001 - anything but a BaseException is fine
            outcomes.add(type(e).__name__)
            assert str(e), f"{name}: {type(e).__name__} without a message"
    assert outcomes - {"returned"}, f"{name}: no garbage was refused"


def test_a_result_too_large_for_memory_is_a_memory_error():
    # 2e5 x 2e5 pairs: 640 GB of results, refused before any work.
    boxes = np.broadcast_to(la3d.box_to_corners([0, 0, 5], [1, 1, 1], np.eye(3)), (200_000, 8, 3))
    with pytest.raises(MemoryError, match="200000 x 200000 pairs"):
        la3d.box3d_overlap(boxes, boxes)
