"""The ``transformers`` captioner with tiny random-weight checkpoints built from real configs.

No weights of any VLM load offline here, so each architecture is built from its real config class
with tiny dimensions, saved with ``save_pretrained`` to a temp folder, and loaded back through the
captioner's normal path (AutoProcessor + AutoModelForImageTextToText). Random weights write random
words: the tests check the plumbing (chat template, image tokens, batching, decoding of only the new
tokens, store keys), not caption quality.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from cgrs.captioners import CAPTIONERS, CaptionStore, run_captioner
from cgrs.captioners.hf_vlm import TransformersCaptioner
from cgrs.captioners.prompts import PAPER_PROMPT, prompt_hash
from cgrs.captioners.runner import CaptionAbort
from cgrs.data.dataset import GalleryImage
from cgrs.errors import DataError, ModelLoadError

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

CORPUS = ["a large white building in the center with a parking lot on its right and trees below it",
          "User: Assistant: describe this aerial image for retrieval roads water grass playground"] * 8


def bpe_tokenizer(special: list[str], **roles):
    """A tiny byte-level BPE tokenizer trained here (the Qwen/SmolLM kind), wrapped for transformers."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.train_from_iterator(CORPUS, trainers.BpeTrainer(vocab_size=320, special_tokens=special,
                                                        initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    return PreTrainedTokenizerFast(tokenizer_object=tok, **roles)


def bert_tokenizer():
    """The packaged all-MiniLM-L6-v2 WordPiece vocabulary (BLIP and GIT use BERT tokenizers)."""
    from transformers import AutoTokenizer

    from cgrs.text.sentence import packaged_minilm_path

    return AutoTokenizer.from_pretrained(str(packaged_minilm_path()))


IDEFICS3_TEMPLATE = (
    "<|im_start|>{% for message in messages %}{{ message['role'] | capitalize }}:"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<image>{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}Assistant:{% endif %}")


def build_idefics3(folder: Path) -> Path:
    """SmolVLM / Idefics3: SigLIP-style vision tower, pixel-shuffle connector, Llama text model."""
    from transformers import Idefics3Config, Idefics3ForConditionalGeneration, Idefics3Processor
    from transformers.models.idefics3.image_processing_pil_idefics3 import Idefics3ImageProcessorPil

    special = ["<|endoftext|>", "<|im_start|>", "<end_of_utterance>", "<fake_token_around_image>", "<image>", "<global-img>"]
    tokenizer = bpe_tokenizer(special, bos_token="<|im_start|>", eos_token="<end_of_utterance>", pad_token="<|endoftext|>")
    image_processor = Idefics3ImageProcessorPil(do_image_splitting=False, size={"longest_edge": 32},
                                                max_image_size={"longest_edge": 32})
    processor = Idefics3Processor(image_processor=image_processor, tokenizer=tokenizer, image_seq_len=4,
                                  chat_template=IDEFICS3_TEMPLATE)
    ids = {name: tokenizer.convert_tokens_to_ids(name) for name in special}
    config = Idefics3Config(
        text_config=dict(model_type="llama", vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64,
                         num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=512,
                         bos_token_id=ids["<|im_start|>"], eos_token_id=ids["<end_of_utterance>"],
                         pad_token_id=ids["<|endoftext|>"]),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=8),
        image_token_id=ids["<image>"], scale_factor=2, pad_token_id=ids["<|endoftext|>"])
    torch.manual_seed(0)
    model = Idefics3ForConditionalGeneration(config)
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.generation_config.eos_token_id = None  # random weights: always write max_new_tokens tokens
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder


LLAVA_TEMPLATE = (
    "{% for message in messages %}{{ message['role'] | upper }}: {% if message['content'] is string %}"
    "{{ message['content'] }}{% else %}{% for part in message['content'] %}{% if part['type'] == 'image' %}<image>\n"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}{% endfor %}{% endif %}\n{% endfor %}"
    "{% if add_generation_prompt %}ASSISTANT:{% endif %}")


def build_llava(folder: Path) -> Path:
    """LLaVA: CLIP vision tower, MLP projector, Llama text model; one <image> becomes 16 patch tokens."""
    from transformers import LlavaConfig, LlavaForConditionalGeneration, LlavaProcessor
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    special = ["<|endoftext|>", "<s>", "</s>", "<image>"]
    tokenizer = bpe_tokenizer(special, bos_token="<s>", eos_token="</s>", pad_token="<|endoftext|>")
    image_processor = CLIPImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    processor = LlavaProcessor(image_processor=image_processor, tokenizer=tokenizer, patch_size=8,
                               vision_feature_select_strategy="default", num_additional_image_tokens=1,
                               chat_template=LLAVA_TEMPLATE)
    ids = {name: tokenizer.convert_tokens_to_ids(name) for name in special}
    config = LlavaConfig(
        vision_config=dict(model_type="clip_vision_model", hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                           num_attention_heads=2, image_size=32, patch_size=8, projection_dim=32),
        text_config=dict(model_type="llama", vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64,
                         num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=512,
                         bos_token_id=ids["<s>"], eos_token_id=ids["</s>"], pad_token_id=ids["<|endoftext|>"]),
        image_token_index=ids["<image>"], vision_feature_select_strategy="default", vision_feature_layer=-1)
    torch.manual_seed(0)
    model = LlavaForConditionalGeneration(config)
    model.generation_config.eos_token_id = None
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder


def build_blip(folder: Path) -> Path:
    from transformers import BlipConfig, BlipForConditionalGeneration, BlipProcessor
    from transformers.models.blip.image_processing_pil_blip import BlipImageProcessorPil

    tokenizer = bert_tokenizer()
    config = BlipConfig(
        text_config=dict(vocab_size=tokenizer.vocab_size, hidden_size=32, encoder_hidden_size=32, intermediate_size=64,
                         num_hidden_layers=1, num_attention_heads=2, projection_dim=32, max_position_embeddings=64,
                         bos_token_id=tokenizer.cls_token_id, sep_token_id=tokenizer.sep_token_id,
                         eos_token_id=tokenizer.sep_token_id, pad_token_id=tokenizer.pad_token_id),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=8, projection_dim=32),
        projection_dim=32, image_text_hidden_size=32)
    torch.manual_seed(0)
    model = BlipForConditionalGeneration(config)
    model.generation_config.eos_token_id = None
    model.save_pretrained(folder)
    BlipProcessor(image_processor=BlipImageProcessorPil(size={"height": 32, "width": 32}), tokenizer=tokenizer).save_pretrained(folder)
    return folder


def build_git(folder: Path) -> Path:
    from transformers import CLIPImageProcessor, GitConfig, GitForCausalLM, GitProcessor

    tokenizer = bert_tokenizer()
    config = GitConfig(vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                                          image_size=32, patch_size=8),
                       vocab_size=tokenizer.vocab_size, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                       intermediate_size=64, max_position_embeddings=64, bos_token_id=tokenizer.cls_token_id,
                       eos_token_id=tokenizer.sep_token_id, pad_token_id=tokenizer.pad_token_id)
    torch.manual_seed(0)
    model = GitForCausalLM(config)
    model.generation_config.eos_token_id = None
    model.save_pretrained(folder)
    image_processor = CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    GitProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("tiny-vlms")
    return {"idefics3": build_idefics3(root / "tiny-idefics3"), "llava": build_llava(root / "tiny-llava"),
            "blip": build_blip(root / "tiny-blip"), "git": build_git(root / "tiny-git")}


@pytest.fixture()
def gallery(tmp_path) -> list[GalleryImage]:
    images = []
    for i in range(5):
        path = tmp_path / f"img{i}.jpg"
        Image.new("RGB", (48 + 8 * i, 40), (40 * i, 120, 200 - 30 * i)).save(path)
        images.append(GalleryImage(f"img{i}", path))
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not a jpeg at all")
    images.append(GalleryImage("broken", broken))
    return images


def test_chat_template_vlm_captions_in_batches_and_resumes(models, gallery, tmp_path):
    captioner = CAPTIONERS.create(f"transformers:{models['idefics3']}", batch_size=2, max_new_tokens=6, device="cpu")
    assert isinstance(captioner, TransformersCaptioner) and not captioner.classic
    assert captioner.prompt == PAPER_PROMPT  # chat models get the paper's prompt by default
    calls = []
    original = captioner.caption_batch
    captioner.caption_batch = lambda jobs: calls.append(len(jobs)) or original(jobs)
    with CaptionStore(tmp_path / "captions.sqlite") as store:
        report = run_captioner(captioner, gallery, store)
        assert (report.captioned, report.failed) == (5, 1)
        assert calls == [2, 2, 2]  # batched, the broken file inside a batch does not sink the others
        assert "cannot decode image" in report.failures[0][1] and report.failures[0][0] == "broken"
        captions = store.get_many([g.key for g in gallery[:5]], captioner.id, captioner.prompt_hash)
        assert len(captions) == 5 and all(text.strip() for text in captions.values())
        row = store.captions(image_key=gallery[0].key)[0]
        assert row.completion_tokens == 6 and row.prompt_tokens > 4  # image tokens + the templated prompt
        # only the new tokens are the caption: no piece of the prompt leaks into it
        assert not any("Describe this aerial image" in text or "Assistant" in text for text in captions.values())
        calls.clear()
        again = run_captioner(captioner, gallery, store)
        assert again.cached == 5 and again.captioned == 0 and calls == [1]  # only the broken one again
    captioner.close()


def test_llava_captions_with_its_chat_template(models, gallery, tmp_path):
    llava = CAPTIONERS.create(f"transformers:{models['llava']}", batch_size=3, max_new_tokens=4,
                              prompt="Describe the centre building.")
    assert llava.model_type == "llava" and not llava.classic
    with CaptionStore(tmp_path / "captions.sqlite") as store:
        report = run_captioner(llava, gallery[:3], store)
        assert report.captioned == 3 and report.completion_tokens == 12
        row = store.captions(image_key=gallery[0].key)[0]
        assert row.prompt_tokens > 16  # the image's 16 patch tokens + the templated prompt


def test_generation_settings_key_the_store(models):
    folder = models["idefics3"]
    base = CAPTIONERS.create(f"transformers:{folder}", max_new_tokens=32)
    same = CAPTIONERS.create(f"transformers:{folder}", max_new_tokens="32", batch_size=1, device="cpu", dtype="float32")
    assert base.id == same.id  # device, dtype and batch size change numerics only
    variants = [CAPTIONERS.create(f"transformers:{folder}", **opts).id for opts in (
        {"max_new_tokens": 64}, {"do_sample": True}, {"do_sample": True, "seed": 1},
        {"do_sample": True, "temperature": 0.7}, {"num_beams": 3}, {"longest_side": 384})]
    assert len({base.id, *variants}) == 7
    assert base.id.startswith("transformers:tiny-idefics3#") and "max_new_tokens=32" in base.id
    assert base.prompt_hash == prompt_hash(PAPER_PROMPT)
    custom = CAPTIONERS.create(f"transformers:{folder}", prompt="Describe the roofs.", max_new_tokens=32)
    assert custom.prompt_hash != base.prompt_hash and custom.id == base.id


def test_folder_fingerprint_changes_with_the_weights(tmp_path):
    folder = build_git(tmp_path / "git")
    first = CAPTIONERS.create(f"transformers:{folder}").id
    from transformers import GitConfig, GitForCausalLM

    config = GitConfig.from_pretrained(folder)
    config.num_hidden_layers = 2
    GitForCausalLM(config).save_pretrained(folder)
    assert CAPTIONERS.create(f"transformers:{folder}").id != first


def test_blip_captions_unconditionally_and_with_a_prefix(models, gallery, tmp_path):
    blip = CAPTIONERS.create(f"transformers:{models['blip']}", batch_size=4, max_new_tokens=5)
    assert blip.classic and blip.prompt == ""  # BLIP takes no instruction: the store key says so
    assert CAPTIONERS.create(f"transformers:{models['blip']}", prompt=PAPER_PROMPT).prompt == ""
    with CaptionStore(tmp_path / "captions.sqlite") as store:
        report = run_captioner(blip, gallery[:5], store)
        assert report.captioned == 5 and report.failed == 0
        texts = store.get_many([g.key for g in gallery[:5]], blip.id, blip.prompt_hash)
        assert len(texts) == 5 and all(t.strip() for t in texts.values())
        prefixed = CAPTIONERS.create(f"transformers:{models['blip']}", prefix="an aerial photograph of", max_new_tokens=5)
        assert prefixed.prompt_hash != blip.prompt_hash
        assert run_captioner(prefixed, gallery[:2], store).captioned == 2
        text = store.get(gallery[0].key, prefixed.id, prefixed.prompt_hash)
        assert text.startswith("an aerial photograph of")
    blip.close()


def test_git_captions(models, gallery, tmp_path):
    git = CAPTIONERS.create(f"transformers:{models['git']}", batch_size=3, max_new_tokens=4)
    with CaptionStore(tmp_path / "captions.sqlite") as store:
        report = run_captioner(git, gallery[:3], store)
    assert report.captioned == 3 and report.completion_tokens > 0


def test_bad_models_and_options_are_clear_errors(tmp_path):
    with pytest.raises(ModelLoadError, match="not found"):
        CAPTIONERS.create(f"transformers:{tmp_path / 'nowhere'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelLoadError, match="config.json"):
        CAPTIONERS.create(f"transformers:{tmp_path / 'empty'}")
    with pytest.raises(DataError, match="unknown option 'max_tokens'"):
        CAPTIONERS.create(f"transformers:{tmp_path / 'empty'}", max_tokens=3)
    with pytest.raises(DataError, match="dtype"):
        CAPTIONERS.create(f"transformers:{tmp_path / 'empty'}", dtype="int3")


def test_a_model_that_cannot_load_stops_the_run(models, gallery, tmp_path):
    folder = tmp_path / "config-only"
    folder.mkdir()
    (folder / "config.json").write_text((models["git"] / "config.json").read_text())  # no weights, no processor
    captioner = CAPTIONERS.create(f"transformers:{folder}")
    with CaptionStore(tmp_path / "captions.sqlite") as store:
        with pytest.raises(CaptionAbort, match="config-only"):
            run_captioner(captioner, gallery, store)
        assert store.failures() == []  # not one failure per image
