"""The ``openai`` captioner: any OpenAI-compatible chat-completions server with image input.

GPT-4o (the paper's captioner), vLLM, Ollama, LM Studio and llama.cpp servers all speak this
protocol; ``base_url`` picks the server and the spec's argument the model
(``openai:gpt-4o``, ``openai:Qwen/Qwen2.5-VL-7B-Instruct``). Each image is sent as a base64 JPEG
data URL, resized to ``longest_side``. Requests run ``concurrency`` at a time under optional
requests- and tokens-per-minute limits; 429s, 5xx, timeouts, dropped connections and malformed
bodies are retried with exponential backoff and jitter (a ``Retry-After`` is honoured and pauses
every worker), a 4xx that cannot succeed is not retried, and an error that would fail every
request (a bad key, an unknown model, a server nobody answers at) stops the run.

The API key is read from the environment variable ``api_key_env`` when the client is created:
it is never part of the config, the captioner id, the store, or a message; failure reasons and stop
messages are redacted (``cgrs.io.redact``: the key, ``sk-...``/``Bearer ...``, a URL's password).
"""

from __future__ import annotations

import asyncio
import base64
import email.utils
import io
import logging
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator

from ..data.images import load_image
from ..errors import ImageLoadError
from ..io import redact
from ..registry import Options
from .base import CAPTIONERS, Captioner, CaptionJob, CaptionOutcome, downscale, id_value
from .prompts import PAPER_MAX_TOKENS, PAPER_PROMPT
from .ratelimit import REAL_CLOCK, WindowLimiter
from .runner import CaptionAbort

log = logging.getLogger(__name__)


class OpenAIOptions(Options):
    """Options of the ``openai`` captioner (``model`` comes from the spec ``openai:<model>``; ``prompt``:
    the caption instruction, default the paper's)."""

    model: str = Field("gpt-4o", min_length=1)
    base_url: str | None = None          # None: api.openai.com (or $OPENAI_BASE_URL)
    api_key_env: str = "OPENAI_API_KEY"  # the variable's name; its value is read once, never kept in config
    max_tokens: int = Field(PAPER_MAX_TOKENS, ge=1)
    max_tokens_param: Literal["max_tokens", "max_completion_tokens"] = "max_tokens"  # for models that reject max_tokens
    temperature: float | None = 0.0
    top_p: float | None = None
    seed: int | None = None
    detail: Literal["low", "high", "auto"] | None = None   # None: the server's default
    longest_side: int = Field(768, ge=1)  # images are downscaled to this longest side (never upscaled)
    jpeg_quality: int = Field(90, ge=1, le=100)
    concurrency: int = Field(8, ge=1)
    rpm: float | None = Field(None, gt=0)   # requests per minute (client side)
    tpm: float | None = Field(None, gt=0)   # tokens per minute (prompt + completion, client side)
    rate_window_s: float = Field(60.0, gt=0)  # the window of rpm / tpm (tests shrink it)
    timeout: float = Field(60.0, gt=0)   # seconds per request, end to end
    max_retries: int = Field(6, ge=0)    # retries after the first attempt
    backoff_base: float = Field(1.0, ge=0)  # first backoff (s); doubles per retry, jittered to [50%, 100%]
    backoff_max: float = Field(60.0, ge=0)
    max_retry_after: float = Field(300.0, ge=0)  # a longer Retry-After fails the image instead of waiting
    max_connect_failures: int = Field(5, ge=1)  # attempts in a row that cannot connect, none answered yet: stop
    tag: str | None = None               # free text added to the id (e.g. to tell two servers apart)
    prompt: str | None = None

    @field_validator("api_key_env")
    @classmethod
    def _a_name_not_a_key(cls, value: str) -> str:
        if "://" in value or len(value) > 64 or value.startswith("sk-"):
            raise ValueError("api_key_env is the NAME of an environment variable, not a key")
        return value


def image_data_url(path: Path, longest_side: int = 768, quality: int = 90) -> tuple[str, tuple[int, int]]:
    """The image as a ``data:image/jpeg;base64,...`` URL, downscaled to ``longest_side``; and its size."""
    image = downscale(load_image(path), longest_side)
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buffer.getvalue()).decode("ascii"), image.size


def gpt4o_image_tokens(width: int, height: int, detail: str | None = None) -> int:
    """OpenAI's published token count of one image for GPT-4o: 85 (low detail), or 85 + 170 per
    512-px tile after fitting into 2048 x 2048 and bringing the short side down to 768 (high)."""
    if detail == "low":
        return 85
    scale = min(1.0, 2048 / max(width, height))
    w, h = width * scale, height * scale
    scale = min(1.0, 768 / min(w, h))
    w, h = w * scale, h * scale
    return 85 + 170 * math.ceil(w / 512) * math.ceil(h / 512)


class _Retryable(Exception):
    def __init__(self, reason: str, retry_after: float | None = None, pause_all: bool = False,
                 connect: bool = False) -> None:
        super().__init__(reason)
        self.reason, self.retry_after, self.pause_all, self.connect = reason, retry_after, pause_all, connect


class _Fatal(Exception):
    """This image cannot succeed (a 4xx other than 408/409/429); no retry."""


@dataclass
class _LoopState:
    """Per-event-loop objects: the HTTP client and the limiters bind to the loop they run in."""

    loop: asyncio.AbstractEventLoop
    client: Any
    semaphore: asyncio.Semaphore
    rpm: WindowLimiter | None
    tpm: WindowLimiter | None
    pause_until: float = 0.0
    answered: bool = False       # the server has answered (anything) in this run
    connect_failures: int = 0    # attempts in a row that could not connect


@dataclass
class UsageTotals:
    """Requests and tokens of this captioner object (all runs), for reports and the bench."""

    requests: int = 0
    retries: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    reasons: dict[str, int] = field(default_factory=dict)


class OpenAICaptioner(Captioner):
    """Captions through ``chat.completions`` of an OpenAI-compatible server (async, concurrent)."""

    is_async = True
    batch_size = 1
    clock = REAL_CLOCK  # of the rate limits (tests give a fake one)

    def __init__(self, config: OpenAIOptions) -> None:
        self.config = config
        self.prompt = config.prompt or PAPER_PROMPT
        self.concurrency = config.concurrency
        self.id = self._make_id()
        self.usage = UsageTotals()
        self._state: _LoopState | None = None
        self._observed_prompt_tokens: int | None = None

    def _make_id(self) -> str:
        c = self.config
        parts = [f"max_tokens={c.max_tokens}", f"temperature={id_value(c.temperature)}",
                 f"longest_side={c.longest_side}", f"jpeg_quality={c.jpeg_quality}"]
        parts += [f"{name}={id_value(getattr(c, name))}" for name in ("top_p", "seed", "detail", "tag")
                  if getattr(c, name) is not None]
        return f"openai:{c.model}?" + "&".join(parts)

    def __repr__(self) -> str:  # the config holds no secret; say so by showing it
        return f"OpenAICaptioner({self.id!r}, base_url={self.url!r})"

    @property
    def url(self) -> str:
        """The server's URL for messages (without a ``user:password@``)."""
        return redact(self.config.base_url or "https://api.openai.com/v1")

    def redact(self, text: str) -> str:
        """``text`` safe to print or store: no API key (this one included), no URL password."""
        return redact(text, os.environ.get(self.config.api_key_env))

    # -- client and per-loop state -------------------------------------------------------------
    def _api_key(self) -> str:
        key = os.environ.get(self.config.api_key_env)
        if key:
            return key
        if self.config.base_url:  # local servers (vLLM, Ollama, ...) usually take any key
            return "EMPTY"
        raise CaptionAbort(f"openai captioner: environment variable {self.config.api_key_env} is not set "
                           f"(export it, or set api_key_env=<NAME>; for a local server set base_url)")

    def _loop_state(self) -> _LoopState:
        loop = asyncio.get_running_loop()
        if self._state is None or self._state.loop is not loop:
            try:
                from openai import AsyncOpenAI
            except ImportError as exc:  # the optional extra
                raise CaptionAbort("the openai captioner needs the openai package: pip install 'cgrs[api]'") from exc
            client = AsyncOpenAI(api_key=self._api_key(), base_url=self.config.base_url,
                                 timeout=self.config.timeout, max_retries=0)
            c = self.config
            self._state = _LoopState(
                loop=loop, client=client, semaphore=asyncio.Semaphore(c.concurrency),
                rpm=WindowLimiter(c.rpm, c.rate_window_s, self.clock) if c.rpm else None,
                tpm=WindowLimiter(c.tpm, c.rate_window_s, self.clock) if c.tpm else None)
        return self._state

    async def aclose(self) -> None:
        """Close the HTTP client of the running loop (the runner calls this at the end of a run)."""
        state, self._state = self._state, None
        if state is not None and state.loop is asyncio.get_running_loop():
            await state.client.close()

    # -- estimates ------------------------------------------------------------------------------
    def estimate_tokens(self, image_size: tuple[int, int] | None = None) -> tuple[int, int]:
        """(prompt tokens, completion tokens) one request may use: the largest prompt seen so far,
        else the prompt's length / 4 plus GPT-4o's image tokens; completion: max_tokens."""
        if self._observed_prompt_tokens:
            return self._observed_prompt_tokens, self.config.max_tokens
        w, h = image_size or (self.config.longest_side, self.config.longest_side)
        return len(self.prompt) // 4 + 10 + gpt4o_image_tokens(w, h, self.config.detail), self.config.max_tokens

    # -- one image ------------------------------------------------------------------------------
    def _request(self, data_url: str) -> dict[str, Any]:
        c = self.config
        image_part = {"url": data_url} | ({"detail": c.detail} if c.detail else {})
        request: dict[str, Any] = {
            "model": c.model,
            "messages": [{"role": "user", "content": [{"type": "text", "text": self.prompt},
                                                      {"type": "image_url", "image_url": image_part}]}],
            c.max_tokens_param: c.max_tokens,
        }
        return request | {name: getattr(c, name) for name in ("temperature", "top_p", "seed") if getattr(c, name) is not None}

    async def acaption(self, job: CaptionJob) -> CaptionOutcome:
        """One image, retried as the module says; its failure reason and a stop message are redacted."""
        try:
            outcome = await self._acaption(job)
        except CaptionAbort as exc:
            raise CaptionAbort(self.redact(str(exc))) from None
        if outcome.error:
            outcome.error = self.redact(outcome.error)
        return outcome

    async def _acaption(self, job: CaptionJob) -> CaptionOutcome:
        state = self._loop_state()
        c = self.config
        try:
            data_url, size = await asyncio.to_thread(image_data_url, job.path, c.longest_side, c.jpeg_quality)
        except ImageLoadError as exc:
            return CaptionOutcome(job.key, error=str(exc))
        request = self._request(data_url)
        attempt = 0
        while True:
            retry: _Retryable
            async with state.semaphore:
                while (wait := state.pause_until - time.monotonic()) > 0:  # a shared pause (a rate limit)
                    await asyncio.sleep(wait)
                if state.rpm:
                    await state.rpm.acquire(1)
                reservation = None
                if state.tpm:
                    reservation = await state.tpm.acquire(lambda: sum(self.estimate_tokens(size)))
                self.usage.requests += 1
                try:
                    outcome = await self._attempt(state, job, request)
                    if reservation is not None:
                        WindowLimiter.correct(reservation, (outcome.prompt_tokens or 0) + (outcome.completion_tokens or 0)
                                              or sum(self.estimate_tokens(size)))
                    outcome.extra["attempts"] = attempt + 1
                    return outcome
                except _Fatal as exc:
                    self._count(str(exc))
                    return CaptionOutcome(job.key, error=f"{exc} (not retried)", extra={"attempts": attempt + 1})
                except _Retryable as exc:
                    retry = exc
                    self._count(exc.reason)
                    self._check_reachable(state, exc)
            if attempt >= c.max_retries:
                return CaptionOutcome(job.key, error=f"{retry.reason} (gave up after {attempt + 1} attempts)",
                                      extra={"attempts": attempt + 1})
            if retry.retry_after is not None and retry.retry_after > c.max_retry_after:
                return CaptionOutcome(job.key, error=f"{retry.reason}; Retry-After {retry.retry_after:.0f}s exceeds "
                                                     f"max_retry_after {c.max_retry_after:.0f}s", extra={"attempts": attempt + 1})
            delay = self._backoff(attempt, retry.retry_after)
            if retry.pause_all:  # a rate limit is shared: every worker waits it out
                state.pause_until = max(state.pause_until, time.monotonic() + delay)
            attempt += 1
            self.usage.retries += 1
            log.debug("retrying %s in %.2fs after %s", job.image_id, delay, self.redact(retry.reason))
            await asyncio.sleep(delay)

    def _check_reachable(self, state: _LoopState, exc: _Retryable) -> None:
        """Stop the run when nothing answers at ``base_url``: ``max_connect_failures`` attempts in a
        row failed to connect before any answer (a wrong URL or a server that is down)."""
        if not exc.connect:
            return
        state.connect_failures += 1
        if not state.answered and state.connect_failures >= self.config.max_connect_failures:
            raise CaptionAbort(f"openai captioner: cannot connect to {self.url} ({exc.reason}; {state.connect_failures} "
                               f"attempts in a row, none answered): is the server running? check --base-url")

    def _count(self, reason: str) -> None:
        kind = reason.split(":")[0]
        self.usage.reasons[kind] = self.usage.reasons.get(kind, 0) + 1

    def _backoff(self, attempt: int, retry_after: float | None) -> float:
        if retry_after is not None and retry_after >= 0:
            return retry_after + random.uniform(0, 0.1 * max(retry_after, 0.1))
        return min(self.config.backoff_max, self.config.backoff_base * 2 ** attempt) * random.uniform(0.5, 1.0)

    async def _attempt(self, state: _LoopState, job: CaptionJob, request: dict) -> CaptionOutcome:
        import openai

        try:
            response = await asyncio.wait_for(state.client.chat.completions.create(**request), self.config.timeout)
        except (asyncio.TimeoutError, openai.APITimeoutError):
            raise _Retryable(f"timeout: no answer within {self.config.timeout:g}s") from None
        except openai.APIConnectionError as exc:
            cause = f" ({exc.__cause__})" if exc.__cause__ and str(exc.__cause__) else ""
            raise _Retryable(f"connection error: {exc}{cause}", connect=True) from None
        except openai.APIStatusError as exc:
            state.answered, state.connect_failures = True, 0
            raise self._classify(exc) from None
        except openai.APIResponseValidationError as exc:
            raise _Retryable(f"malformed response: {exc}") from None
        except (ValueError, TypeError, KeyError) as exc:  # e.g. a body that is not JSON
            raise _Retryable(f"malformed response: {type(exc).__name__}: {exc}") from None
        state.answered, state.connect_failures = True, 0
        return self._parse(job, response)

    def _classify(self, exc) -> Exception:
        status = exc.status_code
        reason, code = status_reason(exc)
        retry_after = _retry_after(exc.response.headers) if exc.response is not None else None
        if status == 429 and code == "insufficient_quota":
            return CaptionAbort(f"openai captioner: {reason}; the account has no quota left")
        if status == 429:
            return _Retryable(reason, retry_after, pause_all=True)
        if status in (408, 409) or status >= 500:
            return _Retryable(reason, retry_after, pause_all=retry_after is not None)
        if status in (401, 403):
            return CaptionAbort(f"openai captioner: {reason}; check the key in ${self.config.api_key_env} "
                                f"and base_url {self.url}")
        if status == 404:
            return CaptionAbort(f"openai captioner: {reason}; check the model name {self.config.model!r} "
                                f"and base_url {self.url}")
        return _Fatal(reason)

    def _parse(self, job: CaptionJob, response: Any) -> CaptionOutcome:
        choices = getattr(response, "choices", None)
        if not choices:
            raise _Retryable(f"malformed response: no choices in {type(response).__name__}")
        message = getattr(choices[0], "message", None)
        text = getattr(message, "content", None)
        if not isinstance(text, str):
            raise _Retryable("malformed response: choices[0].message.content is missing")
        usage = getattr(response, "usage", None)
        prompt_tokens = getattr(usage, "prompt_tokens", None)
        completion_tokens = getattr(usage, "completion_tokens", None)
        if prompt_tokens:
            self.usage.prompt_tokens += prompt_tokens
            self._observed_prompt_tokens = max(self._observed_prompt_tokens or 0, prompt_tokens)
        self.usage.completion_tokens += completion_tokens or 0
        finish = getattr(choices[0], "finish_reason", None)
        text = text.strip()
        if not text:
            refusal = getattr(message, "refusal", None)
            raise _Fatal(f"empty caption (finish_reason={finish}{', refusal: ' + str(refusal)[:200] if refusal else ''})")
        return CaptionOutcome(job.key, text=text, prompt_tokens=prompt_tokens, completion_tokens=completion_tokens,
                              extra={"finish_reason": finish, "model": getattr(response, "model", None)})

    def close(self) -> None:
        self._state = None


def status_reason(exc) -> tuple[str, str | None]:
    """``HTTP <status>: <message> (<code>)`` of an ``openai.APIStatusError``, and the error code."""
    body = exc.body if isinstance(exc.body, dict) else {}
    error = body.get("error", body) if isinstance(body.get("error", body), dict) else {}
    code = error.get("code")
    return f"HTTP {exc.status_code}: {str(error.get('message') or exc.message or '')[:300]}" + (f" ({code})" if code else ""), code


def _retry_after(headers) -> float | None:
    """Seconds from ``retry-after-ms`` or ``Retry-After`` (seconds or an HTTP date)."""
    for name, divisor in (("retry-after-ms", 1000.0), ("retry-after", 1.0)):
        value = headers.get(name)
        if value is None:
            continue
        try:
            return max(float(value) / divisor, 0.0)
        except ValueError:
            pass
        try:
            when = email.utils.parsedate_to_datetime(value)
            return max(when.timestamp() - time.time(), 0.0)
        except (TypeError, ValueError, IndexError):
            pass
    return None


@CAPTIONERS.register("openai", "OpenAI-compatible chat completions (GPT-4o, vLLM, Ollama, ...): openai:<model>",
                     options=OpenAIOptions, argument="model")
def openai_captioner(model: str | None, options: OpenAIOptions) -> OpenAICaptioner:
    """The ``openai`` captioner of ``openai:<model>`` (``OpenAIOptions``)."""
    return OpenAICaptioner(options.model_copy(update={"model": model}) if model else options)
