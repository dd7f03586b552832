"""``retrieval``: the embedded default captioner, caption transfer from a captioned reference set.

**This is not a vision-language model.** It writes no new sentence: it finds the reference images
most similar to the image (nearest neighbours in the ``lite`` image-embedding space) and returns
captions those neighbours were given by people, chosen by consensus (Devlin et al. 2015,
"Exploring nearest neighbor approaches for image captioning"): among the neighbours' captions, the
ones that agree most with the others, weighted by how close their image is, and by how well the
``lite`` text tower matches them to the image. The shipped reference set is the UCM-Captions train
split (captions, ``lite`` embeddings and content hashes; not the images), in ``cgrs/assets/reference``.

An image never receives its own captions: reference images whose content hash equals the image's
are left out, so captioning a training image gives the captions of *other* images. ``exclude`` (a
set of content hashes) takes more reference images out for every image captioned: cross-validation
on the reference split (``cgrs calibrate``) holds a fold out this way, so no held-out image gets the
captions of another held-out image. The exclusion is named in the captioner id (``-excl<n>-<hash>``),
so those captions never mix with normal ones in the caption store.

Inside a pipeline whose stage-1 encoder is the same ``lite`` model (the default), the captioner runs
the stage-1 encoder itself (``stage1_encoder``, handed over by ``cgrs.factory.build_captioner``: the
same instance in the pipeline's process, one built from the same options in a Ray worker), so its
encoder id is stage 1's whatever precision or device ``encoder_options`` force, and the gallery
embeddings already in the embedding store are reused: the images are not decoded or encoded again.

The output is ``lines`` captions joined by ``"\\n"``, best first. The prompt is not used (the
attribute stays the paper's prompt so caption-store keys have the same shape for every backend).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
from pydantic import Field

from ..data.images import load_image
from ..encoders.base import l2_normalize
from ..errors import CgrsError, ModelLoadError
from ..registry import Options
from .base import CAPTIONERS, Captioner, CaptionJob, CaptionOutcome
from .prompts import PAPER_PROMPT

DEFAULT_REFERENCE_DIR = Path(__file__).resolve().parent.parent / "assets" / "reference"
EMBEDDINGS = ("image_emb", "caption_emb", "caption_lite")  # each saved as <name>.npy (float16)
REFERENCE_FILES = ("reference.json", "keys.txt", "captions.json", *(f"{name}.npy" for name in EMBEDDINGS))


class RetrievalSettings(Options):
    """Caption-transfer settings; every field is part of the captioner id."""

    k: int = Field(10, ge=0)    # nearest reference images (0: all)
    lines: int = Field(3, ge=1)  # captions returned, joined by "\n"
    rule: Literal["consensus", "vote", "cross"] = "consensus"
    neighbour_temperature: float = Field(0.05, gt=0)   # weight of a neighbour = exp(sim / T), relative to the nearest
    cross_weight: float = 0.5   # weight of the lite image-text cosine in the consensus score

    def tag(self) -> str:
        return f"k{self.k}-n{self.lines}-{self.rule}-t{self.neighbour_temperature:g}-x{self.cross_weight:g}"


@dataclass
class ReferenceSet:
    """A captioned reference set in one ``lite`` embedding space (see ``build_reference``)."""

    folder: Path | None
    meta: dict
    keys: list[str]                    # content hash of each reference image
    captions: list[str]                # distinct captions (as first written)
    image_captions: list[list[int]]    # caption numbers of each reference image
    image_emb: np.ndarray              # (n_images, d) lite image embeddings, normalised
    caption_emb: np.ndarray            # (n_captions, 384) MiniLM sentence embeddings, normalised
    caption_lite: np.ndarray           # (n_captions, d) lite text embeddings, normalised

    @property
    def digest(self) -> str:
        return self.meta["digest"]

    def content_digest(self) -> str:
        """sha256 over keys, captions and the float16 embeddings: the reference set's identity."""
        digest = hashlib.sha256()
        digest.update("\n".join(self.keys).encode())
        digest.update(json.dumps({"captions": self.captions, "images": self.image_captions}, ensure_ascii=False).encode())
        for name in EMBEDDINGS:
            digest.update(np.ascontiguousarray(getattr(self, name).astype(np.float16)).tobytes())
        return digest.hexdigest()

    def save(self, folder: str | Path) -> dict:
        """Write the set (embeddings as float16, a few MB for UCM train); returns its metadata."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "keys.txt").write_text("".join(k + "\n" for k in self.keys), encoding="utf-8")
        (folder / "captions.json").write_text(
            json.dumps({"captions": self.captions, "images": self.image_captions}, ensure_ascii=False), encoding="utf-8")
        for name in EMBEDDINGS:
            np.save(folder / f"{name}.npy", getattr(self, name).astype(np.float16))
        (folder / "reference.json").write_text(json.dumps(self.meta, indent=2) + "\n", encoding="utf-8")
        self.folder = folder
        return self.meta

    @classmethod
    def load(cls, folder: str | Path) -> ReferenceSet:
        folder = Path(folder)
        missing = [name for name in REFERENCE_FILES if not (folder / name).is_file()]
        if missing:
            raise ModelLoadError(f"{folder}: not a caption reference set (missing {', '.join(missing)}); "
                                 "rebuild it with `cgrs train` (or cgrs.captioners.retrieval.build_reference)")
        try:
            meta = json.loads((folder / "reference.json").read_text(encoding="utf-8"))
            captions_doc = json.loads((folder / "captions.json").read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ModelLoadError(f"{folder}: invalid JSON in the reference set ({exc.msg})") from exc
        keys = (folder / "keys.txt").read_text(encoding="utf-8").split()
        ref = cls(folder, meta, keys, captions_doc["captions"], captions_doc["images"],
                  *(np.load(folder / f"{name}.npy").astype(np.float32) for name in EMBEDDINGS))
        n, m = len(ref.keys), len(ref.captions)
        if not (len(ref.image_captions) == n == len(ref.image_emb)) or not (len(ref.caption_emb) == m == len(ref.caption_lite)):
            raise ModelLoadError(f"{folder}: reference files disagree on sizes ({n} keys, {len(ref.image_emb)} image "
                                 f"embeddings, {len(ref.image_captions)} caption lists, {m} captions)")
        if ref.content_digest() != meta.get("digest"):
            raise ModelLoadError(f"{folder}: reference files do not match the digest in reference.json "
                                 "(edited or partly copied?); rebuild the set")
        return ref


def distinct_captions(captions: Sequence[Sequence[str]]) -> tuple[list[str], list[list[int]]]:
    """Distinct captions (by normalised sentence, first spelling kept) and each image's caption numbers."""
    from ..data.readers import normalize_sentence

    distinct: dict[str, int] = {}
    texts: list[str] = []
    per_image: list[list[int]] = []
    for caps in captions:
        ids: dict[int, None] = {}
        for caption in caps:
            number = distinct.setdefault(normalize_sentence(caption), len(texts))
            if number == len(texts):
                texts.append(caption)
            ids[number] = None
        per_image.append(list(ids))
    return texts, per_image


def make_reference(keys: Sequence[str], captions: Sequence[Sequence[str]], image_emb: np.ndarray,
                   embed_sentences, embed_lite_texts, meta: dict) -> ReferenceSet:
    """A reference set in memory: ``embed_sentences`` is the reranker's sentence encoder (MiniLM),
    ``embed_lite_texts`` the lite text tower (both: list of str -> normalised rows)."""
    texts, per_image = distinct_captions(captions)
    f16 = lambda a: l2_normalize(a).astype(np.float16).astype(np.float32)  # noqa: E731 (stored precision)
    ref = ReferenceSet(None, dict(meta), list(keys), texts, per_image, f16(image_emb),
                       f16(embed_sentences(texts)), f16(embed_lite_texts(texts)))
    ref.meta.update({"images": len(ref.keys), "captions": len(texts), "digest": ref.content_digest()})
    return ref


def build_reference(split, encoder, folder: Path | None, source: str, sentence_encoder=None,
                    settings: RetrievalSettings | None = None) -> dict:
    """Rebuild a reference set from a training split's cached features (``cgrs.encoders.lite_features.SplitData``).

    The image embeddings are the ``encoder``'s (a ``LiteEncoder``) averaged over its own views, so the
    set always lives in the space the captioner embeds new images in. Written to ``folder`` (if given).
    """
    if sentence_encoder is None:
        from ..text import TEXT_ENCODERS

        sentence_encoder = TEXT_ENCODERS.create("minilm", device="cpu")
    image_emb = encoder.embed_image_features(split.with_views(encoder.config.views).image_feats)
    meta = {"source": source, "encoder": encoder.id, "encoder_folder": _folder_ref(encoder.folder),
            "sentence_encoder": sentence_encoder.id, "space": "lite image embeddings",
            "settings": (settings or RetrievalSettings()).model_dump()}
    ref = make_reference(split.keys, split.captions, image_emb, sentence_encoder.encode, encoder.encode_texts, meta)
    if folder is not None:
        ref.save(folder)
    return ref.meta


def exclusion_digest(keys) -> str:
    """12 hex digits naming a set of excluded content hashes (order does not matter)."""
    return hashlib.sha256("\n".join(sorted(keys)).encode()).hexdigest()[:12]


def _weights_hash(encoder_id: str) -> str:
    """``lite:<name>@<weights sha256 prefix>`` -> the hash: the same weights are the same embedding space."""
    return encoder_id.rpartition("@")[2]


def _folder_ref(folder: Path) -> str:
    from ..encoders.lite import DEFAULT_LITE_DIR

    return "default" if Path(folder).resolve() == DEFAULT_LITE_DIR.resolve() else str(Path(folder).resolve())


def transfer_captions(query_emb: np.ndarray, ref: ReferenceSet, settings: RetrievalSettings,
                      exclude: Sequence[set[int]] | None = None) -> list[list[int]]:
    """For each query image embedding, the chosen caption numbers (best first).

    ``exclude[i]`` holds reference rows never to use for query i (its own image by content hash).
    Scores of a candidate caption c among the k neighbours' captions C:

    - ``vote``: sum of the weights of the neighbours that carry c;
    - ``consensus``: sum over neighbours n of w_n * max over c' in captions(n) of cos(c, c') (MiniLM),
      i.e. Devlin et al.'s agreement with the other neighbours' captions, weighted by image closeness;
    - ``cross``: the lite image-text cosine only.

    For ``vote`` and ``consensus`` the lite cosine is mixed in with ``cross_weight`` (0: none).
    """
    sims = query_emb @ ref.image_emb.T
    k = sims.shape[1] if settings.k <= 0 else min(settings.k, sims.shape[1])
    out: list[list[int]] = []
    for i, row in enumerate(sims):
        row = row.copy()
        if exclude and exclude[i]:
            row[list(exclude[i])] = -np.inf
        available = int(np.isfinite(row).sum())
        if available == 0:
            out.append([])
            continue
        kk = min(k, available)
        nbrs = np.argpartition(-row, kk - 1)[:kk]
        nbrs = nbrs[np.argsort(-row[nbrs], kind="stable")]
        w = np.exp((row[nbrs] - row[nbrs[0]]) / settings.neighbour_temperature)
        cand = sorted({c for n in nbrs for c in ref.image_captions[n]})
        cand_arr = np.array(cand)
        if settings.rule == "vote":
            score = np.array([sum(w[j] for j, n in enumerate(nbrs) if c in ref.image_captions[n]) for c in cand])
            score = score / w.sum()
        elif settings.rule == "consensus":
            sim_cc = ref.caption_emb[cand_arr] @ ref.caption_emb[cand_arr].T
            pos = {c: j for j, c in enumerate(cand)}
            score = np.zeros(len(cand))
            for j, n in enumerate(nbrs):
                cols = [pos[c] for c in ref.image_captions[n]]
                score += w[j] * sim_cc[:, cols].max(axis=1)
            score = score / w.sum()
        else:  # cross
            score = np.zeros(len(cand))
        if settings.rule == "cross" or settings.cross_weight:
            cross = ref.caption_lite[cand_arr] @ query_emb[i]
            weight = 1.0 if settings.rule == "cross" else settings.cross_weight
            score = score + weight * cross
        order = np.argsort(-score, kind="stable")[: settings.lines]
        out.append([cand[j] for j in order])
    return out


class RetrievalCaptioner(Captioner):
    """Caption transfer from a reference set by nearest neighbours and consensus: **not a VLM**."""

    batch_size = 32

    def __init__(self, reference: str | Path | None = None, settings: RetrievalSettings | None = None,
                 encoder=None, device: str | None = None, exclude: Sequence[str] | None = None,
                 stage1_encoder=None) -> None:
        """``encoder``: the lite encoder to use (its weights must be the reference set's). Else
        ``stage1_encoder`` (a pipeline's stage-1 encoder) when it is the reference set's model (same
        weights hash) on ``device`` (None: any), else a ``LiteEncoder`` of the reference's folder at
        precision ``auto`` on ``device``."""
        from ..encoders.lite import DEFAULT_LITE_DIR, LiteEncoder

        self.reference = ReferenceSet.load(reference or DEFAULT_REFERENCE_DIR)
        self.settings = settings or RetrievalSettings(**self.reference.meta.get("settings", {}))
        if encoder is None and stage1_encoder is not None and self.can_use(stage1_encoder, device):
            encoder = stage1_encoder
        if encoder is None:
            # the folder recorded at build time, or the shipped model (a trained pair copied into the
            # package keeps a stale folder: the weights hash below decides whether it is the same model)
            folder = self.reference.meta.get("encoder_folder", "default")
            use_default = folder == "default" or not Path(folder).is_dir()
            encoder = LiteEncoder(DEFAULT_LITE_DIR if use_default else Path(folder), device=device)
        if not self.can_use(encoder):
            raise ModelLoadError(f"{self.reference.folder}: reference set was built with encoder "
                                 f"{self.reference.meta.get('encoder')!r}, not {encoder.id!r}; rebuild it "
                                 "(`cgrs train`, or cgrs.captioners.retrieval.build_reference)")
        self.encoder = encoder
        self.prompt = PAPER_PROMPT  # unused: kept so store keys look the same for every captioner
        self._rows_of_key: dict[str, set[int]] = {}   # a key may hold several rows (identical images)
        for i, k in enumerate(self.reference.keys):
            self._rows_of_key.setdefault(k, set()).add(i)
        self.id = f"retrieval:{self.settings.tag()}@ref-{self.reference.digest[:12]}"
        self.exclude = frozenset(exclude or ())
        self._excluded_rows = {i for k in self.exclude for i in self._rows_of_key.get(k, ())}
        if self.exclude:
            self.id += f"-excl{len(self.exclude)}-{exclusion_digest(self.exclude)}"
        self.embeddings = None   # an EmbeddingStore of this captioner's encoder (set by the pipeline): images in it are not encoded again

    def can_use(self, encoder, device: str | None = None) -> bool:
        """Whether ``encoder`` embeds in this reference set's space (its weights hash is the one the set
        was built with; the precision may differ) on ``device`` (None: any device)."""
        same_weights = _weights_hash(getattr(encoder, "id", "")) == _weights_hash(self.reference.meta.get("encoder", ""))
        return same_weights and (device is None or str(getattr(encoder, "device", "")) == str(device))

    def caption_embeddings(self, embeddings: np.ndarray, keys: Sequence[str]) -> list[str]:
        """Captions for images given their lite embeddings and content hashes."""
        exclude = [self._excluded_rows | self._rows_of_key.get(k, set()) for k in keys]
        chosen = transfer_captions(np.asarray(embeddings, dtype=np.float32), self.reference, self.settings, exclude)
        return ["\n".join(self.reference.captions[c] for c in row) for row in chosen]

    def caption_batch(self, jobs: list[CaptionJob]) -> list[CaptionOutcome]:
        outcomes: dict[int, CaptionOutcome] = {}
        stored = [j for j, job in enumerate(jobs) if self.embeddings is not None and job.key in self.embeddings]
        vectors = dict(zip(stored, self.embeddings.get([jobs[j].key for j in stored]))) if stored else {}
        images, decoded = [], []
        for j, job in enumerate(jobs):
            if j in vectors:
                continue
            try:
                images.append(load_image(job.path))
                decoded.append(j)
            except CgrsError as exc:
                outcomes[j] = CaptionOutcome(job.key, error=str(exc))
        if images:
            vectors.update(zip(decoded, self.encoder.encode_images(images)))
        rows = sorted(vectors)
        if rows:
            texts = self.caption_embeddings(np.stack([vectors[j] for j in rows]), [jobs[j].key for j in rows])
            for j, text in zip(rows, texts):
                outcomes[j] = (CaptionOutcome(jobs[j].key, text=text) if text
                               else CaptionOutcome(jobs[j].key, error="no reference image left after excluding its own"))
        return [outcomes[j] for j in range(len(jobs))]


class RetrievalOptions(RetrievalSettings):
    """Options of ``retrieval``: the settings (default: the reference set's own when none is given), the
    device of the lite encoder, and ``exclude``, content hashes of reference images never used."""

    device: str | None = None
    exclude: list[str] | None = None


@CAPTIONERS.register("retrieval", "embedded default: caption transfer from the shipped train split "
                                  "(nearest neighbours + consensus; not a VLM); retrieval:<reference folder>",
                     options=RetrievalOptions, argument="reference folder")
def retrieval_captioner(reference: str | None, options: RetrievalOptions, stage1_encoder=None) -> RetrievalCaptioner:
    """Caption transfer from a reference set (nearest neighbours + consensus); not a VLM. ``stage1_encoder``
    is not an option: the factory hands over the pipeline's ``lite`` encoder (``cgrs.factory.build_captioner``)."""
    given = options.model_dump(exclude_unset=True, include=set(RetrievalSettings.model_fields))
    return RetrievalCaptioner(reference or None, RetrievalSettings(**given) if given else None, device=options.device,
                              exclude=options.exclude, stage1_encoder=stage1_encoder)
