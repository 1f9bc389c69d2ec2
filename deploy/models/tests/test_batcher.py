"""protocol.Batcher on its own, with a model of plain Python: requests of one key gather into
one batch, other keys wait for theirs, each request gets its own answer, and a batch that
fails is run request by request so that one bad input fails only its own request."""

from __future__ import annotations

import asyncio

import pytest
from kserve.errors import InferenceError

from la3d_models import protocol


def run(coroutine):
    return asyncio.run(coroutine)


def test_one_keys_requests_run_as_one_batch_and_others_wait_for_their_own():
    batches = []

    def model(items):
        batches.append(list(items))
        return [item * 10 for item in items]

    async def main():
        batcher = protocol.Batcher("m", "cpu", model, {"max_batch": 3, "batch_wait_ms": 2000})
        return await asyncio.gather(*(batcher.submit(key, item) for key, item in
                                      [("a", 1), ("b", 2), ("a", 3), ("a", 4), ("b", 5)]))

    answers = run(main())
    assert answers == [(10, 3), (20, 2), (30, 3), (40, 3), (50, 2)]
    assert sorted(map(sorted, batches)) == [[1, 3, 4], [2, 5]]


def test_a_full_batch_does_not_wait_and_a_lone_request_waits_only_the_window():
    async def main():
        loop = asyncio.get_running_loop()
        patient = protocol.Batcher("m", "cpu", lambda items: items, {"max_batch": 2, "batch_wait_ms": 10000})
        start = loop.time()
        pair = await asyncio.gather(patient.submit(None, 1), patient.submit(None, 2))
        full = loop.time() - start
        brief = protocol.Batcher("m", "cpu", lambda items: items, {"max_batch": 2, "batch_wait_ms": 50})
        start = loop.time()
        lone = await brief.submit(None, 3)
        return pair, full, lone, loop.time() - start

    pair, full, lone, waited = run(main())
    assert pair == [(1, 2), (2, 2)] and lone == (3, 1)
    # Bounds far from each other, not a speed goal: a full batch does not sit out its 10 s
    # window; a lone request waits its 50 ms one before it runs.
    assert full < 5.0 and waited >= 0.05


def test_a_batch_that_fails_runs_each_request_alone_so_one_bad_input_fails_only_itself():
    calls = []

    def model(items):
        calls.append(list(items))
        if "bad" in items:
            raise protocol.Unusable("no surface in this crop")
        return [f"mesh of {item}" for item in items]

    async def main():
        batcher = protocol.Batcher("shape", "cpu", model, {"max_batch": 3, "batch_wait_ms": 2000})
        return await asyncio.gather(*(batcher.submit(None, item) for item in ("x", "bad", "y")),
                                    return_exceptions=True)

    x, bad, y = run(main())
    assert x == ("mesh of x", 1) and y == ("mesh of y", 1)
    assert isinstance(bad, InferenceError) and "model_error: shape: no surface in this crop" in str(bad)
    assert calls == [["x", "bad", "y"], ["x"], ["bad"], ["y"]]


def test_a_model_answering_too_few_is_an_error_not_a_hang():
    async def main():
        batcher = protocol.Batcher("m", "cpu", lambda items: items[:1], {"max_batch": 2, "batch_wait_ms": 2000})
        return await asyncio.wait_for(asyncio.gather(batcher.submit(None, 1), batcher.submit(None, 2),
                                                     return_exceptions=True), 10)

    first, second = run(main())
    # Alone, each gets one answer: the retry one by one answers both.
    assert first == (1, 1) and second == (2, 1)


@pytest.mark.parametrize("options", [{"max_batch": 0}, {"max_batch": 65}, {"batch_wait_ms": -1},
                                     {"batch_wait_ms": 10001}, {"max_batch": True}])
def test_batch_options_out_of_range_refuse_to_start(options):
    from la3d_models import config

    text = '[[models]]\nname = "m"\narchitecture = "loftr"\nweights = "outdoor"\n[models.options]\n' + "".join(
        f"{k} = {str(v).lower()}\n" for k, v in options.items())
    with pytest.raises(config.ConfigError) as e:
        config.parse(text)
    assert "model 'm'" in str(e.value) and next(iter(options)) in str(e.value)
