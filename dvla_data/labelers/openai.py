"""`openai`: any OpenAI-compatible chat-completions server (vLLM, SGLang, Ollama, hosted APIs).

POST `<base-url>/chat/completions` with the segment's frames as base64 data URLs and the reply's
JSON schema as `response_format`; servers that reject `response_format` (HTTP 400) are asked
again without it, and the JSON object is then parsed out of the reply text. Timeouts, 429 and
5xx are retried with exponential backoff and jitter, waiting at least as long as the server's
`Retry-After`. Stdlib HTTP only, one connection per request: safe from many threads.
"""

from __future__ import annotations

import base64
import email.utils
import http.client
import json
import os
import random
import re
import socket
import threading
import time
import urllib.error
import urllib.request
from datetime import datetime, timezone
from typing import Any

from dvla_data.labelers.base import REPLY_SCHEMA, SYSTEM_PROMPT, InvalidReply, Labeler, LabelerError, LabelerOptions, SegmentRequest, segment_prompt

class OpenAILabeler(Labeler):
    name = "openai"
    needs_images = True

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None = None,
        timeout_s: float = 60.0,
        max_retries: int = 5,
        backoff_s: float = 0.5,
        max_backoff_s: float = 30.0,
        max_tokens: int = 128,
    ):
        self.base_url = base_url.rstrip("/")
        self.model_name = model
        self._api_key = api_key
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.max_tokens = max_tokens
        self._use_response_format = True  # until the server says it does not support it
        self._requests = 0
        self._lock = threading.Lock()
        self._random = random.Random()

    @classmethod
    def from_options(cls, options: LabelerOptions) -> "OpenAILabeler":
        if not options.base_url:
            raise ValueError("the openai labeler needs --base-url (e.g. http://127.0.0.1:8000/v1 for a local vLLM server)")
        if not options.model:
            raise ValueError("the openai labeler needs --model (the model name the server serves)")
        # No key unless asked for by name: a key found lying in the environment must not be
        # sent to whichever server --base-url names.
        api_key = None
        if options.api_key_env:
            api_key = os.environ.get(options.api_key_env)
            if not api_key:
                raise ValueError(f"--api-key-env {options.api_key_env}: that environment variable is not set")
        return cls(
            base_url=options.base_url,
            model=options.model,
            api_key=api_key,
            timeout_s=options.timeout_s,
            max_retries=options.max_retries,
            backoff_s=options.backoff_s,
            max_backoff_s=options.max_backoff_s,
        )

    @property
    def model(self) -> str:
        return self.model_name

    def settings(self) -> dict[str, Any]:
        # Never the API key: settings go into the cache key and the report.
        return {"base_url": self.base_url, "model": self.model_name, "temperature": 0.0, "max_tokens": self.max_tokens}

    def prompt(self, request: SegmentRequest) -> str:
        return SYSTEM_PROMPT + "\n\n" + segment_prompt(request)

    @property
    def requests_sent(self) -> int:
        return self._requests

    @property
    def url(self) -> str:
        return f"{self.base_url}/chat/completions"

    def label(self, request: SegmentRequest) -> dict[str, Any]:
        body = self._request_body(request)
        if self._use_response_format:
            body["response_format"] = _response_format()
        response = self._post(body)
        return extract_json_object(_message_text(response))

    def _request_body(self, request: SegmentRequest) -> dict[str, Any]:
        content: list[dict[str, Any]] = [{"type": "text", "text": segment_prompt(request)}]
        for time_s, image in zip(request.frame_times, request.images, strict=True):
            url = f"data:{request.image_mime};base64,{base64.b64encode(image).decode('ascii')}"
            content.append({"type": "text", "text": f"Frame at {time_s:.2f} s:"})
            content.append({"type": "image_url", "image_url": {"url": url}})
        return {
            "model": self.model_name,
            "messages": [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": content}],
            "temperature": 0.0,
            "max_tokens": self.max_tokens,
        }

    def _post(self, body: dict[str, Any]) -> dict[str, Any]:
        """One chat completion, retried on timeouts, 429 and 5xx; the parsed response body."""
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        last_error = "no attempt made"
        attempt = 0
        while attempt <= self.max_retries:
            with self._lock:
                self._requests += 1
            retry_after = None
            try:
                req = urllib.request.Request(self.url, data=json.dumps(body).encode(), headers=headers, method="POST")
                with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                    raw = resp.read()
                try:
                    return json.loads(raw)
                except json.JSONDecodeError as err:
                    raise InvalidReply(f"{self.url}: the response is not JSON ({err}): {raw[:200]!r}") from None
            except urllib.error.HTTPError as err:
                message = _error_message(err)
                if err.code == 400 and "response_format" in body:
                    # The server does not take a JSON schema: ask again without it, and parse
                    # the object out of the text from now on. Not a retry: the request changed.
                    self._use_response_format = False
                    body = {k: v for k, v in body.items() if k != "response_format"}
                    continue
                if err.code != 429 and err.code < 500:
                    raise LabelerError(f"{self.url}: HTTP {err.code}: {message}") from None
                last_error = f"HTTP {err.code}: {message}"
                retry_after = parse_retry_after(err.headers.get("Retry-After"))
            except (TimeoutError, socket.timeout) as err:
                last_error = f"no reply within {self.timeout_s:g} s ({err})"
            except urllib.error.URLError as err:
                last_error = f"cannot reach the server: {err.reason}"
            except (ConnectionError, http.client.HTTPException) as err:
                last_error = f"connection failed: {type(err).__name__}: {err}"
            if attempt == self.max_retries:
                break
            time.sleep(self._delay(attempt, retry_after))
            attempt += 1
        raise LabelerError(f"{self.url}: gave up after {self.max_retries + 1} attempts; last error: {last_error}")

    def _delay(self, attempt: int, retry_after: float | None) -> float:
        """Exponential backoff with "equal jitter"; never shorter than the server's Retry-After."""
        backoff = min(self.max_backoff_s, self.backoff_s * 2**attempt)
        delay = backoff / 2 + self._random.uniform(0, backoff / 2)
        if retry_after is not None:
            delay = max(delay, retry_after)
        return delay


def _response_format() -> dict[str, Any]:
    from dvla_data.reports import load_schema

    schema = {k: v for k, v in load_schema(REPLY_SCHEMA).items() if not k.startswith("$") and k not in ("title", "description")}
    return {"type": "json_schema", "json_schema": {"name": "segment_label", "schema": schema, "strict": True}}


def _error_message(err: urllib.error.HTTPError) -> str:
    try:
        raw = err.read()
    except OSError:
        return err.reason or ""
    try:
        payload = json.loads(raw)
        error = payload.get("error", payload) if isinstance(payload, dict) else payload
        return str(error.get("message", error) if isinstance(error, dict) else error)[:300]
    except (json.JSONDecodeError, UnicodeDecodeError):
        return raw[:300].decode("utf-8", "replace")


def parse_retry_after(value: str | None) -> float | None:
    """`Retry-After` in seconds, given as seconds or as an HTTP date."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return max(0.0, (when - datetime.now(timezone.utc)).total_seconds())


def _message_text(response: Any) -> str:
    try:
        content = response["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise InvalidReply(f"the response has no choices[0].message.content: {json.dumps(response)[:200]}") from None
    if isinstance(content, list):  # some servers return content parts
        content = "".join(part.get("text", "") for part in content if isinstance(part, dict))
    if not isinstance(content, str) or not content.strip():
        raise InvalidReply("the reply is empty")
    return content


def extract_json_object(text: str) -> dict[str, Any]:
    """The first JSON object in `text`: the whole text, or one inside prose or a code fence."""
    try:
        value = json.loads(text)
        if isinstance(value, dict):
            return value
    except json.JSONDecodeError:
        pass
    decoder = json.JSONDecoder()
    for match in re.finditer(r"\{", text):
        try:
            value, _ = decoder.raw_decode(text, match.start())
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict):
            return value
    raise InvalidReply(f"no JSON object in the reply: {text[:200]!r}")
