"""A small OpenAI-compatible chat-completions server on 127.0.0.1, for tests and benchmarks.

Real sockets and real JSON (stdlib `ThreadingHTTPServer` in a thread). Every image it receives
is checked: a base64 data URL whose bytes are a PNG or JPEG that OpenCV decodes, of the type
the URL declares. Fault injection: faults queued with `fail_next(...)` hit the next requests,
one each, and `fail_always(text, fault)` hits every request whose prompt contains `text`:

- "slow": no reply for `slow_s` seconds (past the client's timeout);
- "429": HTTP 429 with `Retry-After: <retry_after_s>`; "500": HTTP 500;
- "malformed": HTTP 200 whose body is not JSON;
- "bad_schema": HTTP 200 whose reply object breaks the labeler reply schema;
- "prose": HTTP 200 whose reply is the JSON object inside prose and a code fence.

With `supports_response_format=False` a request carrying `response_format` gets HTTP 400 (as
servers without guided decoding answer) and replies come as prose.
"""

from __future__ import annotations

import base64
import binascii
import json
import re
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import numpy as np

FAULTS = ("slow", "429", "500", "malformed", "bad_schema", "prose")
PNG_MAGIC, JPEG_MAGIC = b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff"


@dataclass
class ReceivedRequest:
    arrived: float  # time.monotonic()
    path: str
    authorization: str | None
    body: dict[str, Any] | None
    prompt: str  # the text parts of the user message
    images: list[tuple[str, tuple[int, ...]]] = field(default_factory=list)  # (mime, decoded shape)
    image_errors: list[str] = field(default_factory=list)
    response_format: dict[str, Any] | None = None
    fault: str | None = None
    status: int = 0  # 0 until answered


def default_reply(prompt: str) -> str:
    """A deterministic sub-task from the prompt: which segment, and when it starts."""
    segment = re.search(r"Segment (\d+) of \d+", prompt)
    start = re.search(r"from ([\d.]+) s to", prompt)
    return f"do step {segment[1] if segment else '?'} from {start[1] if start else '?'} s"


class FakeVLMServer:
    def __init__(self, latency_s: float = 0.0, supports_response_format: bool = True, retry_after_s: float = 1.0, slow_s: float = 3.0, model: str = "fake-vlm"):
        self.latency_s = latency_s
        self.supports_response_format = supports_response_format
        self.retry_after_s = retry_after_s
        self.slow_s = slow_s
        self.model = model
        self.requests: list[ReceivedRequest] = []
        self._next_faults: deque[str] = deque()
        self._always: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._in_flight = 0
        self.peak_in_flight = 0
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # -- control ------------------------------------------------------------------------------
    def fail_next(self, *faults: str) -> None:
        assert all(f in FAULTS for f in faults), faults
        with self._lock:
            self._next_faults.extend(faults)

    def fail_always(self, prompt_contains: str, fault: str) -> None:
        assert fault in FAULTS, fault
        with self._lock:
            self._always.append((prompt_contains, fault))

    def reset(self) -> None:
        with self._lock:
            self.requests.clear()
            self._next_faults.clear()
            self._always.clear()
            self.peak_in_flight = 0

    @property
    def base_url(self) -> str:
        assert self._server is not None, "server not started"
        return f"http://127.0.0.1:{self._server.server_address[1]}/v1"

    def start(self) -> "FakeVLMServer":
        server = ThreadingHTTPServer(("127.0.0.1", 0), _handler_for(self))
        server.daemon_threads = True
        self._server = server
        self._thread = threading.Thread(target=server.serve_forever, name="fake-vlm", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._thread.join(timeout=5)
            self._server = None

    def __enter__(self) -> "FakeVLMServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- serving ------------------------------------------------------------------------------
    def _fault_for(self, prompt: str) -> str | None:
        with self._lock:
            for text, fault in self._always:
                if text in prompt:
                    return fault
            return self._next_faults.popleft() if self._next_faults else None

    def handle(self, handler: BaseHTTPRequestHandler) -> None:
        record = ReceivedRequest(arrived=time.monotonic(), path=handler.path, authorization=handler.headers.get("Authorization"), body=None, prompt="")
        with self._lock:
            self.requests.append(record)
            self._in_flight += 1
            self.peak_in_flight = max(self.peak_in_flight, self._in_flight)
        try:
            self._handle(handler, record)
        finally:
            if record.status == 0:
                self._answered(record, 0)

    def _send(self, handler: BaseHTTPRequestHandler, record: ReceivedRequest, status: int, data: bytes, headers: dict | None = None) -> None:
        self._answered(record, status)
        try:
            handler.send_response(status)
            handler.send_header("Content-Type", "application/json")
            handler.send_header("Content-Length", str(len(data)))
            for key, value in (headers or {}).items():
                handler.send_header(key, value)
            handler.end_headers()
            handler.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the client gave up waiting (the "slow" fault)

    def _answered(self, record: ReceivedRequest, status: int) -> None:
        # Counted as answered before the bytes go out: the client may send its next request
        # the moment it has them, and peak_in_flight must not see both.
        with self._lock:
            record.status = status
            self._in_flight -= 1

    def _handle(self, handler: BaseHTTPRequestHandler, record: ReceivedRequest) -> None:
        def send(status: int, payload: dict, headers: dict | None = None) -> None:
            self._send(handler, record, status, json.dumps(payload).encode(), headers)

        raw = handler.rfile.read(int(handler.headers.get("Content-Length", 0)))
        if handler.path != "/v1/chat/completions":
            return send(404, {"error": {"message": f"no route {handler.path}"}})
        try:
            body = json.loads(raw)
        except json.JSONDecodeError as err:
            return send(400, {"error": {"message": f"request is not JSON: {err}"}})
        record.body = body
        record.response_format = body.get("response_format")
        record.prompt, record.images, record.image_errors = _read_messages(body.get("messages"))
        if record.image_errors:
            return send(400, {"error": {"message": "; ".join(record.image_errors)}})
        if record.response_format is not None and not self.supports_response_format:
            return send(400, {"error": {"message": "response_format is not supported by this server"}})

        record.fault = fault = self._fault_for(record.prompt)
        if fault == "slow":
            time.sleep(self.slow_s)
        elif self.latency_s:
            time.sleep(self.latency_s)
        if fault == "429":
            return send(429, {"error": {"message": "rate limited"}}, {"Retry-After": f"{self.retry_after_s:g}"})
        if fault == "500":
            return send(500, {"error": {"message": "internal error"}})
        if fault == "malformed":
            return self._send(handler, record, 200, b'{"choices": [{"message": {"content": "{\\"subtask')
        label = default_reply(record.prompt)
        if fault == "bad_schema":
            content = json.dumps({"label": label, "subtask": ""})
        elif fault == "prose" or record.response_format is None:
            content = f"Sure. Here is the label for this segment:\n```json\n{json.dumps({'subtask': label})}\n```\nLet me know if you need more."
        else:
            content = json.dumps({"subtask": label})
        return send(
            200,
            {
                "id": f"chatcmpl-{len(self.requests)}",
                "object": "chat.completion",
                "created": int(time.time()),
                "model": body.get("model", self.model),
                "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
                "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
            },
        )


def _read_messages(messages: Any) -> tuple[str, list[tuple[str, tuple[int, ...]]], list[str]]:
    texts, images, errors = [], [], []
    for message in messages or []:
        content = message.get("content")
        if message.get("role") != "user":
            continue
        parts = [{"type": "text", "text": content}] if isinstance(content, str) else content or []
        for part in parts:
            if part.get("type") == "text":
                texts.append(part.get("text", ""))
            elif part.get("type") == "image_url":
                shape, error = _check_image(part.get("image_url", {}).get("url", ""))
                if error:
                    errors.append(error)
                else:
                    images.append(shape)
    return "\n".join(texts), images, errors


def _check_image(url: str) -> tuple[tuple[str, tuple[int, ...]] | None, str | None]:
    match = re.match(r"^data:(image/(?:png|jpeg));base64,(.*)$", url, re.DOTALL)
    if not match:
        return None, f"image_url is not a base64 PNG/JPEG data URL: {url[:40]!r}"
    mime = match[1]
    try:
        data = base64.b64decode(match[2], validate=True)
    except (binascii.Error, ValueError) as err:
        return None, f"image_url base64 does not decode: {err}"
    magic = PNG_MAGIC if mime == "image/png" else JPEG_MAGIC
    if not data.startswith(magic):
        return None, f"image_url declares {mime} but the bytes are not one"
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        return None, f"image_url {mime} bytes do not decode as an image"
    return (mime, tuple(image.shape)), None


def _handler_for(server: FakeVLMServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 - http.server's naming
            server.handle(self)

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
            pass

    return Handler


def main() -> None:
    """Serve until killed (the benchmark runs the server in its own process, as a real one is):
    prints the base URL on the first line of stdout."""
    import argparse

    parser = argparse.ArgumentParser(description="A fake OpenAI-compatible VLM server on 127.0.0.1.")
    parser.add_argument("--latency", type=float, default=0.0, help="fixed seconds before every reply")
    args = parser.parse_args()
    server = FakeVLMServer(latency_s=args.latency).start()
    print(server.base_url, flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        server.stop()


if __name__ == "__main__":
    main()
