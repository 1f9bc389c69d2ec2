"""la3d's side of the Open Inference Protocol, on KServe's `Model`: images in as la3d sends
them (a BYTES tensor of shape [1] holding a PNG, base64 in JSON), tensors out in JSON or in
the binary tensor data extension, as the request asks; errors with a name la3d records.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import io

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from kserve import InferOutput, InferRequest, InferResponse
from kserve.errors import InferenceError, InvalidInput


def find_input(payload: InferRequest, name: str):
    for tensor in payload.inputs:
        if tensor.name == name:
            return tensor
    return None


def image_input(payload: InferRequest, name: str = "image", mode: str = "RGB") -> np.ndarray:
    """The PNG (or JPEG) of input `name` as an array [H, W, C] of uint8."""
    tensor = find_input(payload, name)
    if tensor is None:
        raise InvalidInput(f"input `{name}` is missing (a BYTES tensor [1] holding a PNG)")
    if not tensor.data:
        raise InvalidInput(f"input `{name}` has no element")
    value = tensor.data[0]
    raw = value.encode() if isinstance(value, str) else bytes(value)
    # A BYTES element sent with content_type base64 reaches the model as its text.
    if not raw.startswith((b"\x89PNG", b"\xff\xd8")):
        try:
            raw = base64.b64decode(raw, validate=True)
        except (binascii.Error, ValueError) as e:
            raise InvalidInput(f"input `{name}`: neither an image nor base64 ({e})") from e
    try:
        image = Image.open(io.BytesIO(raw))
        image.load()
    except (UnidentifiedImageError, OSError) as e:
        raise InvalidInput(f"input `{name}`: not an image la3d sends (PNG): {e}") from e
    return np.asarray(image.convert(mode))


def text_input(payload: InferRequest, name: str, limit: int = 1000) -> str:
    """A BYTES tensor [1] holding UTF-8 text (la3d sends the prompt as a plain string)."""
    tensor = find_input(payload, name)
    if tensor is None or not tensor.data:
        raise InvalidInput(f"input `{name}` is missing (a BYTES tensor [1] holding text)")
    value = tensor.data[0]
    try:
        text = value if isinstance(value, str) else bytes(value).decode("utf-8")
    except UnicodeDecodeError as e:
        raise InvalidInput(f"input `{name}`: not UTF-8 text ({e})") from e
    if len(text) > limit or "\0" in text:
        raise InvalidInput(f"input `{name}`: at most {limit} characters and no NUL")
    return text


def float_input(payload: InferRequest, name: str) -> np.ndarray | None:
    tensor = find_input(payload, name)
    if tensor is None:
        return None
    try:
        values = np.asarray(tensor.as_numpy(), dtype=np.float64)
    except (ValueError, TypeError) as e:
        raise InvalidInput(f"input `{name}`: not numbers ({e})") from e
    if values.size == 0 or not np.all(np.isfinite(values)):
        raise InvalidInput(f"input `{name}`: expected finite numbers, got {values.ravel()[:4].tolist()}")
    return values


def requested(payload: InferRequest, default: tuple[str, ...], available: tuple[str, ...]) -> list[str]:
    """The outputs the request names (all of them known), else `default`."""
    names = [o.name for o in (payload.request_outputs or [])]
    if not names:
        return list(default)
    unknown = [n for n in names if n not in available]
    if unknown:
        raise InvalidInput(f"output(s) {unknown} are not outputs of this model ({list(available)})")
    return names


def tensor_output(name: str, array: np.ndarray, payload: InferRequest) -> InferOutput:
    if array.dtype == np.bool_:
        datatype = "BOOL"
    elif array.dtype == np.float64:
        datatype = "FP64"
    else:
        array = array.astype(np.float32)
        datatype = "FP32"
    out = InferOutput(name=name, shape=list(array.shape), datatype=datatype)
    out.set_data_from_numpy(np.ascontiguousarray(array), binary_data=payload.use_binary_outputs)
    return out


def bytes_output(name: str, data: bytes, payload: InferRequest) -> InferOutput:
    """One BYTES element: raw in the binary extension, else base64 marked as such (the
    convention la3d reads, MLServer's)."""
    if payload.use_binary_outputs:
        out = InferOutput(name=name, shape=[1], datatype="BYTES")
        out.set_data_from_numpy(np.array([data], dtype=np.object_), binary_data=True)
        return out
    return InferOutput(name=name, shape=[1], datatype="BYTES", data=[base64.b64encode(data).decode()],
                       parameters={"content_type": "base64"})


def png_bytes(pixels: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    return buffer.getvalue()


def respond(
    model_name: str, payload: InferRequest, outputs: list[InferOutput], parameters: dict | None = None
) -> InferResponse:
    return InferResponse(
        response_id=payload.id,
        model_name=model_name,
        infer_outputs=outputs,
        parameters=parameters,
        use_binary_outputs=payload.use_binary_outputs,
        requested_outputs=payload.request_outputs,
    )


def model_error(model: str, what: str) -> InferenceError:
    """A 500 whose text names the model: la3d records it with the object, as final."""
    return InferenceError(f"model_error: {model}: {what}")


class Unusable(ValueError):
    """The model ran but its answer is unusable (NaN, empty): weights that are wrong."""


BATCH_DEFAULTS = {"max_batch": 4, "batch_wait_ms": 5.0}


class Batcher:
    """Gathers concurrent requests of one model whose `key` is equal (what the model can
    stack: an image size, a category list) for up to `batch_wait_ms` after the first, at
    most `max_batch`, then runs `run(items)` once off the event loop. `run` answers a list,
    one per item, in order; each request gets its own answer and the batch's size. One
    batch runs at a time, so the model is never called from two threads. When a batch of
    several fails, each of its requests is run alone, so an input the model cannot take (or
    a batch too large for the device's memory) fails only its own request, with the error
    `run_model` names."""

    def __init__(self, model: str, device: str, run, options: dict | None = None):
        options = {**BATCH_DEFAULTS, **(options or {})}
        self.model, self.device, self.run = model, device, run
        self.max_batch = int(options["max_batch"])
        self.wait = float(options["batch_wait_ms"]) / 1000.0
        self.queue: asyncio.Queue | None = None

    async def submit(self, key, item):
        """The answer to `item` and how many requests ran in its batch."""
        if self.queue is None:
            self.queue = asyncio.Queue()
            asyncio.get_running_loop().create_task(self._loop())
        future = asyncio.get_running_loop().create_future()
        await self.queue.put((key, item, future))
        return await future

    async def _gather(self):
        assert self.queue is not None
        loop = asyncio.get_running_loop()
        first = await self.queue.get()
        group, others = [first], []
        deadline = loop.time() + self.wait
        while len(group) < self.max_batch:
            timeout = deadline - loop.time()
            if timeout <= 0:
                break
            try:
                entry = await asyncio.wait_for(self.queue.get(), timeout)
            except asyncio.TimeoutError:
                break
            (group if entry[0] == first[0] else others).append(entry)
        for entry in others:
            self.queue.put_nowait(entry)
        return group

    async def _answer(self, group) -> None:
        answers = await run_model(self.model, self.device, self.run, [g[1] for g in group])
        if len(answers) != len(group):
            raise model_error(self.model, f"{len(answers)} answers to a batch of {len(group)}")
        for (_, _, future), answer in zip(group, answers):
            if not future.done():
                future.set_result((answer, len(group)))

    async def _loop(self):
        while True:
            group = await self._gather()
            try:
                await self._answer(group)
            except Exception as e:
                if len(group) == 1:
                    if not group[0][2].done():
                        group[0][2].set_exception(e)
                    continue
                # One input the model cannot take (a crop with no surface) must not fail the
                # requests batched with it: each runs alone and gets its own answer or error.
                for entry in group:
                    try:
                        await self._answer([entry])
                    except Exception as alone:  # this request learns why, none hangs
                        if not entry[2].done():
                            entry[2].set_exception(alone)


async def run_model(model: str, device: str, fn, *args):
    """`fn(*args)` on a thread, its failures as
    named errors la3d records: bad input and named errors as they are, an unusable answer
    by its message, out of memory, and any other error of the model's code by its type."""
    try:
        return await asyncio.to_thread(fn, *args)
    except (InvalidInput, InferenceError):
        raise
    except Unusable as e:
        raise model_error(model, str(e)) from e
    except torch.OutOfMemoryError as e:
        raise model_error(model, f"out of memory on {device}: {e}") from e
    except (RuntimeError, ValueError) as e:
        raise model_error(model, f"{type(e).__name__}: {e}") from e
