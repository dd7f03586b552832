"""A local HTTP server that speaks OpenAI chat completions, for tests and the bench.

Plain asyncio (HTTP/1.1 with keep-alive) in a background thread, so it starts in milliseconds and
observes everything the client does: arrival times, requests in flight, per-image attempts and
successes, token usage sent. Faults are injected per image through a script of actions keyed by
the image's digest (``digest_of(data_url)``); an image with no script (or an exhausted one) gets
"ok" after ``latency`` seconds.

Actions: ``ok``, ``429`` (with ``Retry-After: retry_after``), ``429ms`` (``retry-after-ms``),
``500``, ``503``, ``400``, ``401``, ``slow`` (waits ``slow_s`` before answering, past the client's
timeout), ``malformed`` (200 with a broken JSON body), ``nochoices`` (200, JSON without choices),
``empty`` (200, empty caption), ``drop`` (closes the connection without answering).

Run standalone: ``python tests/fake_openai_server.py --port 8011 --latency 0.5``.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field


def digest_of(data_url: str) -> str:
    """The key the server files an image under: a hash of its data URL."""
    return hashlib.sha256(data_url.encode("ascii")).hexdigest()[:16]


@dataclass
class RequestRecord:
    digest: str | None
    action: str
    arrived: float
    finished: float | None = None
    status: int | None = None
    prompt_tokens: int = 0
    completion_tokens: int = 0
    body: dict | None = None


@dataclass
class ServerStats:
    records: list[RequestRecord] = field(default_factory=list)
    in_flight: int = 0
    max_in_flight: int = 0

    def by_digest(self) -> dict[str, list[RequestRecord]]:
        out: dict[str, list[RequestRecord]] = defaultdict(list)
        for record in self.records:
            out[record.digest or "?"].append(record)
        return out

    def successes(self) -> dict[str, int]:
        """Well-formed captions sent per image."""
        out: dict[str, int] = defaultdict(int)
        for record in self.records:
            if record.action == "ok" and record.status == 200:
                out[record.digest or "?"] += 1
        return dict(out)

    def max_in_window(self, window_s: float, weight=lambda r: 1) -> float:
        """Largest total of ``weight`` over arrivals inside any window of ``window_s`` seconds."""
        times = sorted((r.arrived, weight(r)) for r in self.records)
        best, total, start = 0.0, 0.0, 0
        for end in range(len(times)):
            total += times[end][1]
            while times[end][0] - times[start][0] >= window_s:
                total -= times[start][1]
                start += 1
            best = max(best, total)
        return best


class FakeOpenAIServer:
    """``with FakeOpenAIServer(latency=0.5) as server: ... server.base_url ...``"""

    def __init__(self, latency: float = 0.0, script: dict[str, list[str]] | None = None,
                 retry_after: float = 1.0, slow_s: float = 3.0, host: str = "127.0.0.1", port: int = 0,
                 require_key: str | None = None) -> None:
        self.latency = latency
        self.script = {k: list(v) for k, v in (script or {}).items()}
        self.retry_after = retry_after
        self.slow_s = slow_s
        self.host, self.port = host, port
        self.require_key = require_key
        self.stats = ServerStats()
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}/v1"

    def start(self) -> FakeOpenAIServer:
        self._thread = threading.Thread(target=self._serve, name="fake-openai", daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("fake OpenAI server did not start")
        return self

    def stop(self) -> None:
        if self._loop and self._server:
            self._loop.call_soon_threadsafe(self._server.close)
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread:
            self._thread.join(5)

    def __enter__(self) -> FakeOpenAIServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def set_script(self, script: dict[str, list[str]]) -> None:
        with self._lock:
            self.script = {k: list(v) for k, v in script.items()}

    def _serve(self) -> None:
        self._loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self._loop)
        self._server = self._loop.run_until_complete(
            asyncio.start_server(self._handle, self.host, self.port, backlog=512))
        self.port = self._server.sockets[0].getsockname()[1]
        self._ready.set()
        try:
            self._loop.run_forever()
        finally:
            self._loop.close()

    # -- protocol ----------------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    head = await reader.readuntil(b"\r\n\r\n")
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                lines = head.decode("latin-1").split("\r\n")
                method, path, _ = lines[0].split(" ", 2)
                headers = {}
                for line in lines[1:]:
                    if ":" in line:
                        name, value = line.split(":", 1)
                        headers[name.strip().lower()] = value.strip()
                body = await reader.readexactly(int(headers.get("content-length", "0") or 0))
                keep = await self._respond(method, path, headers, body, reader, writer)
                if not keep:
                    return
        except (ConnectionError, asyncio.IncompleteReadError):
            return
        finally:
            try:
                writer.close()
            except Exception:
                pass

    def _next_action(self, digest: str | None) -> str:
        with self._lock:
            steps = self.script.get(digest or "")
            return steps.pop(0) if steps else "ok"

    async def _respond(self, method, path, headers, body, reader, writer) -> bool:
        if method != "POST" or path.split("?")[0].rstrip("/") != "/v1/chat/completions":
            await self._write(writer, 404, {"error": {"message": f"no route {method} {path}", "type": "not_found"}})
            return True
        if self.require_key and headers.get("authorization") != f"Bearer {self.require_key}":
            await self._write(writer, 401, {"error": {"message": "Incorrect API key provided", "type": "invalid_request_error", "code": "invalid_api_key"}})
            return True
        try:
            payload = json.loads(body)
            digest, prompt = _image_digest(payload)
        except (ValueError, KeyError, TypeError) as exc:
            await self._write(writer, 400, {"error": {"message": f"bad request: {exc}", "type": "invalid_request_error"}})
            return True
        action = self._next_action(digest)
        record = RequestRecord(digest=digest, action=action, arrived=time.monotonic(), body=payload)
        with self._lock:
            self.stats.records.append(record)
            self.stats.in_flight += 1
            self.stats.max_in_flight = max(self.stats.max_in_flight, self.stats.in_flight)
        try:
            wait = self.slow_s if action == "slow" else self.latency
            if wait > 0 and not await _sleep_unless_closed(reader, wait):
                record.status = 0  # the client hung up first (its timeout)
                return False
            if action == "drop":
                return False
            status, extra_headers, content = self._reply(action, payload, prompt, digest, record)
            record.status = status
            await self._write(writer, status, content, extra_headers)
            return True
        finally:
            record.finished = time.monotonic()
            with self._lock:
                self.stats.in_flight -= 1

    def _reply(self, action, payload, prompt, digest, record):
        if action in ("ok", "slow", "empty"):
            text = "" if action == "empty" else (
                f"A large building in the centre ({digest[:8]}) with a parking lot on its right and trees below.")
            record.prompt_tokens = 85 + len(prompt) // 4
            record.completion_tokens = len(text.split())
            return 200, {}, {
                "id": f"chatcmpl-{digest[:12]}", "object": "chat.completion", "created": int(time.time()),
                "model": payload.get("model", "fake"),
                "choices": [{"index": 0, "message": {"role": "assistant", "content": text},
                             "finish_reason": "stop", "logprobs": None}],
                "usage": {"prompt_tokens": record.prompt_tokens, "completion_tokens": record.completion_tokens,
                          "total_tokens": record.prompt_tokens + record.completion_tokens},
            }
        if action == "429":
            return 429, {"retry-after": _fmt(self.retry_after)}, {
                "error": {"message": "Rate limit reached for requests", "type": "requests", "code": "rate_limit_exceeded"}}
        if action == "429ms":
            return 429, {"retry-after-ms": str(int(self.retry_after * 1000))}, {
                "error": {"message": "Rate limit reached for tokens", "type": "tokens", "code": "rate_limit_exceeded"}}
        if action in ("500", "503"):
            return int(action), {}, {"error": {"message": "The server had an error while processing your request.", "type": "server_error"}}
        if action == "400":
            return 400, {}, {"error": {"message": "Invalid image data", "type": "invalid_request_error", "code": "invalid_image"}}
        if action == "401":
            return 401, {}, {"error": {"message": "Incorrect API key provided", "type": "invalid_request_error", "code": "invalid_api_key"}}
        if action == "malformed":
            return 200, {}, b'{"id": "chatcmpl-x", "choices": [{"message": {"content": "trunc'
        if action == "nochoices":
            return 200, {}, {"id": "chatcmpl-y", "object": "chat.completion", "model": payload.get("model"), "created": 0}
        raise ValueError(f"unknown fake-server action {action!r}")

    @staticmethod
    async def _write(writer, status: int, content, extra_headers: dict | None = None) -> None:
        data = content if isinstance(content, bytes) else json.dumps(content).encode()
        reason = {200: "OK", 400: "Bad Request", 401: "Unauthorized", 404: "Not Found",
                  429: "Too Many Requests", 500: "Internal Server Error", 503: "Service Unavailable"}.get(status, "X")
        lines = [f"HTTP/1.1 {status} {reason}", "content-type: application/json",
                 f"content-length: {len(data)}", "connection: keep-alive"]
        lines += [f"{k}: {v}" for k, v in (extra_headers or {}).items()]
        writer.write(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + data)
        await writer.drain()


def _fmt(seconds: float) -> str:
    return str(int(seconds)) if float(seconds).is_integer() else str(seconds)


def _image_digest(payload: dict) -> tuple[str | None, str]:
    """(digest of the first image part, prompt text) of a chat-completions request."""
    digest, prompt = None, ""
    for message in payload["messages"]:
        content = message.get("content")
        if isinstance(content, str):
            prompt += content
            continue
        for part in content or []:
            if part.get("type") == "image_url":
                url = part["image_url"]["url"]
                if not url.startswith("data:image/"):
                    raise ValueError("image_url is not a data URL")
                digest = digest if digest else digest_of(url)
            elif part.get("type") == "text":
                prompt += part["text"]
    return digest, prompt


async def _sleep_unless_closed(reader: asyncio.StreamReader, seconds: float) -> bool:
    """Sleep; False if the client closed the connection meanwhile (it timed out)."""
    eof = asyncio.ensure_future(reader.read(1))
    done, _ = await asyncio.wait({eof}, timeout=seconds)
    if done:
        return False
    eof.cancel()
    try:
        await eof
    except (asyncio.CancelledError, Exception):
        pass
    return True


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--port", type=int, default=8011)
    parser.add_argument("--latency", type=float, default=0.5)
    args = parser.parse_args()
    server = FakeOpenAIServer(latency=args.latency, port=args.port).start()
    print(f"fake OpenAI server on {server.base_url} (latency {args.latency}s); Ctrl-C to stop", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        server.stop()
