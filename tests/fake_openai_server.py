"""A local HTTP server that speaks OpenAI chat completions, for tests and the bench.

Plain asyncio (HTTP/1.1 with keep-alive) in a background thread, so it starts in milliseconds and
observes everything the client does: arrival times, requests in flight, per-image attempts and
successes, token usage sent. Faults are injected per image through a script of actions keyed by
the image's digest (``digest_of(data_url)``); an image with no script (or an exhausted one) gets
"ok" after ``latency`` seconds.

Actions: ``ok``, ``429`` (with ``Retry-After: retry_after``), ``429ms`` (``retry-after-ms``),
``500``, ``503``, ``400``, ``401``, ``slow`` (waits ``slow_s`` before answering, past the client's
timeout), ``malformed`` (200 with a broken JSON body), ``nochoices`` (200, JSON without choices),
``empty`` (200, empty caption), ``drop`` (closes the connection without answering), ``surrogate``
(200, a caption holding a lone surrogate, as a ``\\ud800`` JSON escape), ``400auth`` (400 whose
message echoes the request's Authorization header and its bare key, as careless servers do).

The Batch API too: ``/v1/files`` (multipart upload, list, retrieve, content) and ``/v1/batches``
(create, list, retrieve, cancel). A batch is validated when created (every line needs a unique
``custom_id``, ``method`` POST, the batch's ``url`` and a chat body with an image) and moves one
state per retrieve: validating -> in_progress (``batch_polls`` retrieves) -> completed, or failed
(validation), expired (half the lines done, the rest ``batch_expired`` in the error file) or, after
a cancel, cancelled (likewise half). ``batch_script`` gives each new batch its fate in turn
("complete", "expire", "fail"). Each line takes the next action of its image's script: "ok" lines go
to the output file, "400", "500", ... to the error file with their status and error body, and
"line_error" to the error file with an ``error`` object and no response. ``hold`` ("upload" or
"create") stores the file or creates the batch, sets ``held`` and then answers only after
``hold_s`` seconds, once: the window in which a test kills the client.

Run standalone: ``python tests/fake_openai_server.py --port 8011 --latency 0.5``.
"""

from __future__ import annotations

import asyncio
import email.parser
import email.policy
import hashlib
import itertools
import json
import threading
import time
import urllib.parse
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
    uploads: list[dict] = field(default_factory=list)        # files.create calls that stored a file
    batches_created: list[dict] = field(default_factory=list)
    batch_lines: list[str] = field(default_factory=list)     # image digest of every line of every created batch
    calls: list[tuple[str, str]] = field(default_factory=list)  # (method, path) of every Files/Batches call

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
                 require_key: str | None = None, default_action: str = "ok", batch_script: list[str] | None = None,
                 batch_polls: int = 1, hold: str | None = None, hold_s: float = 60.0) -> None:
        self.latency = latency
        self.script = {k: list(v) for k, v in (script or {}).items()}
        self.default_action = default_action
        self.batch_script = list(batch_script or [])
        self.batch_polls = batch_polls
        self.hold, self.hold_s = hold, hold_s
        self.held = threading.Event()
        self.files: dict[str, dict] = {}
        self.batches: dict[str, dict] = {}
        self._batch_state: dict[str, dict] = {}
        self._ids = itertools.count(1)
        self.retry_after = retry_after
        self.slow_s = slow_s
        self.host, self.port = host, port
        self.require_key = require_key
        self.stats = ServerStats()
        self._lock = threading.RLock()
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
                if headers.get("transfer-encoding", "").lower() == "chunked":
                    body = b""
                    while True:
                        size = int((await reader.readuntil(b"\r\n")).split(b";")[0].strip(), 16)
                        chunk = await reader.readexactly(size + 2)
                        if size == 0:
                            break
                        body += chunk[:-2]
                else:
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
            return steps.pop(0) if steps else self.default_action

    async def _respond(self, method, path, headers, body, reader, writer) -> bool:
        route = path.split("?")[0].rstrip("/")
        if route.startswith(("/v1/files", "/v1/batches")):
            with self._lock:
                self.stats.calls.append((method, route))
            query = dict(urllib.parse.parse_qsl(urllib.parse.urlsplit(path).query))
            status, content, hold = self._batch_api(method, route, query, headers, body)
            if hold:
                self.held.set()
                if not await _sleep_unless_closed(reader, self.hold_s):
                    return False
            await self._write(writer, status, content)
            return True
        if method != "POST" or route != "/v1/chat/completions":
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
            status, extra_headers, content = self._reply(action, payload, prompt, digest, record,
                                                         headers.get("authorization", ""))
            record.status = status
            await self._write(writer, status, content, extra_headers)
            return True
        finally:
            record.finished = time.monotonic()
            with self._lock:
                self.stats.in_flight -= 1

    def _reply(self, action, payload, prompt, digest, record, authorization=""):
        if action in ("ok", "slow", "empty", "surrogate"):
            text = "" if action == "empty" else (
                f"A large building in the centre ({digest[:8]}) with a parking lot on its right and trees below.")
            if action == "surrogate":
                text = "A roof \ud800 and trees"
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
        if action == "400auth":
            key = authorization.removeprefix("Bearer ")
            return 400, {}, {"error": {"message": f"request with header 'Authorization: {authorization}' refused: "
                                                  f"key {key} is not allowed", "type": "invalid_request_error"}}
        if action == "401":
            return 401, {}, {"error": {"message": "Incorrect API key provided", "type": "invalid_request_error", "code": "invalid_api_key"}}
        if action == "malformed":
            return 200, {}, b'{"id": "chatcmpl-x", "choices": [{"message": {"content": "trunc'
        if action == "nochoices":
            return 200, {}, {"id": "chatcmpl-y", "object": "chat.completion", "model": payload.get("model"), "created": 0}
        raise ValueError(f"unknown fake-server action {action!r}")

    # -- the Batch API -----------------------------------------------------------------------
    def _new_id(self, prefix: str) -> str:
        return f"{prefix}-{next(self._ids):04d}"

    def _store_file(self, filename: str, purpose: str, data: bytes) -> dict:
        file = {"id": self._new_id("file"), "object": "file", "bytes": len(data), "created_at": int(time.time()),
                "filename": filename, "purpose": purpose, "status": "processed"}
        self.files[file["id"]] = file | {"_data": data}
        return file

    @staticmethod
    def _public(obj: dict) -> dict:
        return {k: v for k, v in obj.items() if not k.startswith("_")}

    def _batch_api(self, method: str, route: str, query: dict, headers: dict, body: bytes) -> tuple[int, object, bool]:
        """(status, JSON or bytes, hold the answer) for one Files / Batches call."""
        parts = route.split("/")[2:]  # ["files", id?, "content"?] or ["batches", id?, "cancel"?]
        not_found = (404, {"error": {"message": f"no such object: {route}", "type": "invalid_request_error"}}, False)
        with self._lock:
            if parts == ["files"] and method == "POST":
                fields = _multipart(headers.get("content-type", ""), body)
                filename, data = fields.get("file", ("upload.jsonl", b""))
                file = self._store_file(filename, fields.get("purpose", ("", b""))[1].decode(), data)
                self.stats.uploads.append(self._public(file))
                hold = self.hold == "upload"
                self.hold = None if hold else self.hold
                return 200, file, hold
            if parts == ["files"] and method == "GET":
                data = [self._public(f) for f in self.files.values()
                        if not query.get("purpose") or f["purpose"] == query["purpose"]]
                return 200, {"object": "list", "data": data[::-1], "has_more": False}, False
            if len(parts) >= 2 and parts[0] == "files" and method == "GET":
                file = self.files.get(parts[1])
                if file is None:
                    return not_found
                return (200, file["_data"], False) if parts[2:] == ["content"] else (200, self._public(file), False)
            if parts == ["batches"] and method == "POST":
                return self._create_batch(json.loads(body))
            if parts == ["batches"] and method == "GET":
                data = [self._public(b) for b in self.batches.values()][::-1]
                return 200, {"object": "list", "data": data, "has_more": False}, False
            if len(parts) >= 2 and parts[0] == "batches":
                batch = self.batches.get(parts[1])
                if batch is None:
                    return not_found
                if parts[2:] == ["cancel"] and method == "POST":
                    if batch["status"] in ("validating", "in_progress", "finalizing"):
                        batch["status"], batch["cancelling_at"] = "cancelling", int(time.time())
                    return 200, self._public(batch), False
                if method == "GET":
                    self._advance(batch)
                    return 200, self._public(batch), False
        return 404, {"error": {"message": f"no route {method} {route}", "type": "not_found"}}, False

    def _create_batch(self, payload: dict) -> tuple[int, object, bool]:
        file = self.files.get(payload.get("input_file_id", ""))
        if file is None or file["purpose"] != "batch":
            return 400, {"error": {"message": "input_file_id is not a batch file", "type": "invalid_request_error"}}, False
        endpoint = payload.get("endpoint")
        lines, errors, seen = [], [], set()
        for number, raw in enumerate(file["_data"].decode("utf-8").splitlines(), 1):
            try:
                line = json.loads(raw)
                if line["custom_id"] in seen:
                    raise ValueError(f"duplicate custom_id {line['custom_id']!r}")
                if line["method"] != "POST" or line["url"] != endpoint:
                    raise ValueError(f"method/url must be POST {endpoint}")
                digest, prompt = _image_digest(line["body"])
                if not digest or not line["body"].get("model"):
                    raise ValueError("body needs a model and an image")
                seen.add(line["custom_id"])
                lines.append((line, digest, prompt))
            except (ValueError, KeyError, TypeError) as exc:
                errors.append({"code": "invalid_request", "message": str(exc), "param": None, "line": number})
        now = int(time.time())
        batch = {"id": self._new_id("batch"), "object": "batch", "endpoint": endpoint, "errors": None,
                 "input_file_id": file["id"], "completion_window": payload.get("completion_window"),
                 "status": "validating", "output_file_id": None, "error_file_id": None, "created_at": now,
                 "in_progress_at": None, "expires_at": now + 86400, "finalizing_at": None, "completed_at": None,
                 "failed_at": None, "expired_at": None, "cancelling_at": None, "cancelled_at": None,
                 "request_counts": {"total": len(lines) + len(errors), "completed": 0, "failed": 0},
                 "metadata": payload.get("metadata")}
        fate = self.batch_script.pop(0) if self.batch_script else "complete"
        self._batch_state[batch["id"]] = {"fate": "fail" if errors else fate, "errors": errors, "lines": lines, "polls": 0}
        self.batches[batch["id"]] = batch
        self.stats.batches_created.append(dict(batch))
        self.stats.batch_lines.extend(digest for _, digest, _ in lines)
        hold = self.hold == "create"
        self.hold = None if hold else self.hold
        return 200, batch, hold

    def _advance(self, batch: dict) -> None:
        """One step of the batch's life, taken on each retrieve."""
        state, now = self._batch_state[batch["id"]], int(time.time())
        if batch["status"] == "validating":
            if state["fate"] == "fail":
                batch.update(status="failed", failed_at=now,
                             errors={"object": "list", "data": state["errors"] or [
                                 {"code": "token_limit_exceeded", "message": "Enqueued token limit reached.",
                                  "param": None, "line": None}]})
            else:
                batch.update(status="in_progress", in_progress_at=now)
        elif batch["status"] == "in_progress":
            state["polls"] += 1
            if state["polls"] >= self.batch_polls:
                if state["fate"] == "expire":
                    self._finish(batch, state, len(state["lines"]) // 2 + len(state["lines"]) % 2, "expired", "batch_expired")
                else:
                    self._finish(batch, state, len(state["lines"]), "completed", None)
        elif batch["status"] == "cancelling":
            done = (len(state["lines"]) + 1) // 2 if batch["in_progress_at"] else 0
            self._finish(batch, state, done, "cancelled", "batch_cancelled")

    def _finish(self, batch: dict, state: dict, n_done: int, status: str, rest_code: str | None) -> None:
        out, err, now = [], [], int(time.time())
        for number, (line, digest, prompt) in enumerate(state["lines"]):
            request_id = f"batch_req_{batch['id']}_{number}"
            if number >= n_done:
                message = {"batch_expired": "This request could not be executed before the completion window expired.",
                           "batch_cancelled": "This request was not executed because the batch was cancelled."}[rest_code]
                err.append({"id": request_id, "custom_id": line["custom_id"], "response": None,
                            "error": {"code": rest_code, "message": message}})
                continue
            action = self._next_action(digest)
            record = RequestRecord(digest=digest, action=action, arrived=time.monotonic(), body=line["body"])
            self.stats.records.append(record)
            if action in ("line_error", "drop", "malformed", "nochoices"):
                record.status = 500
                err.append({"id": request_id, "custom_id": line["custom_id"], "response": None,
                            "error": {"code": "server_error", "message": "The model failed to process this request."}})
            else:
                status_code, _, content = self._reply(action if action != "slow" else "ok", line["body"], prompt, digest, record)
                record.status = status_code
                entry = {"id": request_id, "custom_id": line["custom_id"],
                         "response": {"status_code": status_code, "request_id": f"req_{number}", "body": content},
                         "error": None}
                (out if status_code == 200 else err).append(entry)
            record.finished = time.monotonic()
        counts = {"total": len(state["lines"]), "completed": sum(1 for e in out), "failed": len(err)}
        batch.update(status=status, request_counts=counts, **{f"{status}_at": now})
        if out:
            batch["output_file_id"] = self._store_file(f"{batch['id']}_output.jsonl", "batch_output",
                                                       "".join(json.dumps(e) + "\n" for e in out).encode())["id"]
        if err:
            batch["error_file_id"] = self._store_file(f"{batch['id']}_error.jsonl", "batch_output",
                                                      "".join(json.dumps(e) + "\n" for e in err).encode())["id"]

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


def _multipart(content_type: str, body: bytes) -> dict[str, tuple[str | None, bytes]]:
    """The fields of a multipart/form-data body: name -> (file name, bytes)."""
    message = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(
        b"Content-Type: " + content_type.encode("latin-1") + b"\r\n\r\n" + body)
    fields = {}
    for part in message.iter_parts():
        name = part.get_param("name", header="content-disposition")
        fields[name] = (part.get_filename(), part.get_payload(decode=True) or b"")
    return fields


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
