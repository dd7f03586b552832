"""One fingerprint for model weights, so a store key changes whenever the weights can.

Encoder and captioner ids key the embedding and caption stores. A local file or folder is named by
the sha256 of its weight and config files' contents (not sizes or mtimes: a retrained model saved in
place gets a new id, a copied folder keeps its id); a hub id by the commit the hub resolved it to
(as transformers recorded it when loading), so new weights pushed under the same name never reuse old stored vectors.
"""

from __future__ import annotations

import functools
import hashlib
import os
import socket
from pathlib import Path
from urllib.parse import urlparse

from .errors import ModelLoadError
from .io import file_sha256

WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".ckpt", ".gguf", ".npy", ".onnx")
CONFIG_FILES = ("config.json", "generation_config.json", "preprocessor_config.json", "processor_config.json",
                "tokenizer.json", "tokenizer_config.json", "vocab.txt", "special_tokens_map.json")


def folder_digest(folder: str | Path) -> str:
    """sha256 (hex) over the names and contents of a model folder's weight and config files (any depth).

    Args:
        folder: a ``save_pretrained`` (or similar) folder.
    Returns:
        the digest; a folder with none of those files digests its file names only.
    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp()); _ = (d / "model.safetensors").write_bytes(b"w")
        >>> folder_digest(d) == folder_digest(d)
        True
    """
    folder = Path(folder)
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        name = path.relative_to(folder).as_posix()
        if path.suffix in WEIGHT_SUFFIXES or path.name in CONFIG_FILES:
            digest.update(f"{name}\0{file_sha256(path)}\n".encode())
    return digest.hexdigest()


def hub_revision(repo_id: str, revision: str | None = None, loaded=None) -> str | None:
    """The commit ``repo_id@revision`` resolved to: the ``_commit_hash`` transformers records on a config it
    loaded from the hub (``loaded``: that config or a model), a 40-digit ``revision`` as is, else the commit
    of the local hub cache's snapshot (no network); None when none of them knows."""
    config = getattr(loaded, "config", loaded)
    commit = getattr(config, "_commit_hash", None)
    if isinstance(commit, str) and commit:
        return commit
    if revision and len(revision) == 40 and all(c in "0123456789abcdef" for c in revision):
        return revision
    try:
        from huggingface_hub import try_to_load_from_cache

        cached = try_to_load_from_cache(repo_id, "config.json", revision=revision)
    except Exception:  # not a valid repo id, or no huggingface_hub
        return None
    return Path(cached).parent.name if isinstance(cached, str) else None  # .../snapshots/<commit>/config.json


def weights_fingerprint(source: str | Path, revision: str | None = None, loaded=None, length: int = 16) -> str:
    """A short tag naming exactly the weights ``source`` loads: the content digest of a local file or
    folder, the resolved commit of a hub id (see ``hub_revision``).

    Args:
        source: a local file, a local folder or a hub id.
        revision: a hub branch, tag or commit (hub ids only).
        loaded: the config or model transformers loaded from ``source`` (it carries the commit).
        length: hex digits kept of a content digest.
    Returns:
        the tag (no separators: callers write ``name@tag``); ``unresolved-<revision>`` for a hub id whose
        commit nothing knows.
    Example:
        >>> weights_fingerprint(__file__) == weights_fingerprint(__file__)
        True
    """
    path = Path(source).expanduser()
    if path.is_file():
        return file_sha256(path)[:length]
    if path.is_dir():
        return folder_digest(path)[:length]
    return hub_revision(str(source), revision, loaded) or f"unresolved-{revision or 'main'}"


@functools.cache
def hub_reachable(timeout: float = 3.0) -> bool:
    """Whether the model hub (``HF_ENDPOINT``, else huggingface.co) answers a TCP connection; False under
    ``HF_HUB_OFFLINE``. Asked once per process."""
    if os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on"):
        return False
    host = urlparse(os.environ.get("HF_ENDPOINT", "https://huggingface.co")).hostname or "huggingface.co"
    try:
        socket.create_connection((host, 443), timeout=timeout).close()
        return True
    except OSError:
        return False


def require_hub_copy(source: str | Path, what: str, revision: str | None = None) -> None:
    """Before loading ``source`` by a hub id: with the hub unreachable, switch this process to offline mode
    (a copy in the local hub cache then loads at once, without transformers' retries) or, without such a
    copy, fail at once saying so. A local file or folder passes."""
    if Path(source).expanduser().exists() or hub_reachable():
        return
    os.environ["HF_HUB_OFFLINE"] = "1"
    try:
        from huggingface_hub import constants, try_to_load_from_cache

        constants.HF_HUB_OFFLINE = True
        cached = any(isinstance(try_to_load_from_cache(str(source), name, revision=revision), str)
                     for name in ("config.json", "modules.json", "model_index.json"))
    except Exception:  # not a valid repo id, or no huggingface_hub
        cached = False
    if not cached:
        raise ModelLoadError(f"{what} {str(source)!r}: not a local file or folder, not in the local hub cache, and the "
                             "model hub cannot be reached; download it where there is a network, or give a local folder")
