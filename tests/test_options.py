"""Options validated before any work: every backend declares a typed options model, and a misspelt or
ill-typed option is one line naming the backend, the option, what is allowed and where it came from
(Python, a flag, the config file), raised before any model loads, any image is read or any store is
written.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from cgrs.captioners import CAPTIONERS
from cgrs.encoders import ENCODERS, RESCORERS
from cgrs.errors import DataError, UnknownBackendError
from cgrs.executors import EXECUTORS, validate_executor
from cgrs.factory import build_index, validate_config
from cgrs.index import INDEXES
from cgrs.pipeline import Pipeline, PipelineConfig
from cgrs.registry import Options, Registry, parse_key_values
from cgrs.text import TEXT_ENCODERS
from conftest import assert_one_line_error, run_cli

ROLES = {"encoder": ENCODERS, "rescorer": RESCORERS, "index": INDEXES, "captioner": CAPTIONERS,
         "text_encoder": TEXT_ENCODERS, "executor": EXECUTORS}

# (registry, spec, bad options, fragments of the one-line error): one bad option per backend
BAD = [
    (ENCODERS, "lite", {"bogus": 1}, ["encoder 'lite'", "unknown option 'bogus'", "known: ", "device"]),
    (ENCODERS, "hf:some/model", {"dtype": "int8"}, ["encoder 'hf'", "dtype", "'float32', 'float16', 'bfloat16'", "'int8'"]),
    (ENCODERS, "geotext:model.pth", {"tokenizr": "bert"}, ["encoder 'geotext'", "unknown option 'tokenizr'", "tokenizer"]),
    (RESCORERS, "geotext-itm:model.pth", {"token_cache": -1}, ["rescorer 'geotext-itm'", "token_cache", "must be >= 0", "-1"]),
    (INDEXES, "exact", {"precision": "int8"}, ["index 'exact'", "precision", "'auto', 'bf16', 'fp16', 'fp32'", "'int8'"]),
    (INDEXES, "faiss-flat", {"nlist": 4}, ["index 'faiss-flat'", "unknown option 'nlist'"]),
    (INDEXES, "faiss-hnsw", {"m": "many"}, ["index 'faiss-hnsw'", "option m", "expected an integer", "'many'"]),
    (INDEXES, "faiss-ivf", {"nprobe": 0}, ["index 'faiss-ivf'", "nprobe", "must be >= 1", "got 0"]),
    (CAPTIONERS, "retrieval", {"rule": "nope"}, ["captioner 'retrieval'", "option rule", "'consensus', 'vote', 'cross'", "'nope'"]),
    (CAPTIONERS, "retrieval", {"k": "five"}, ["captioner 'retrieval'", "option k", "expected an integer", "'five'"]),
    (CAPTIONERS, "openai:gpt-4o", {"concurency": 16}, ["captioner 'openai'", "unknown option 'concurency'", "concurrency"]),
    (CAPTIONERS, "openai:gpt-4o", {"detail": "medium"}, ["captioner 'openai'", "detail", "'low', 'high', 'auto'"]),
    (CAPTIONERS, "transformers:some/vlm", {"dtype": "int3"}, ["captioner 'transformers'", "dtype", "'int3'"]),
    (TEXT_ENCODERS, "minilm", {"batch_size": 0}, ["sentence encoder 'minilm'", "batch_size", "must be >= 1"]),
    (TEXT_ENCODERS, "st:some/model", {"normalize": True}, ["sentence encoder 'st'", "unknown option 'normalize'"]),
    (TEXT_ENCODERS, "bert-mean:bert-base-uncased", {"max_length": "long"}, ["sentence encoder 'bert-mean'", "max_length", "expected an integer"]),
    (EXECUTORS, "ray", {"num_gpu": 1}, ["executor 'ray'", "unknown option 'num_gpu'", "num_gpus"]),
    (EXECUTORS, "local", {"bogus": 1}, ["executor 'local'", "unknown option 'bogus'"]),
]


def test_every_backend_of_every_role_declares_its_options():
    for role, registry in ROLES.items():
        for name in registry.names():
            backend = registry.backend(name)
            if not getattr(backend.factory, "__module__", "").startswith("cgrs."):
                continue  # a test double registered by another test module
            assert backend.options is not None and issubclass(backend.options, Options), (role, name)


@pytest.mark.parametrize("registry, spec, options, fragments", BAD, ids=[f"{b[1]}-{next(iter(b[2]))}" for b in BAD])
def test_a_bad_option_is_one_line_naming_backend_option_and_allowed_values(registry, spec, options, fragments):
    with pytest.raises(DataError) as err:
        registry.validate(spec, options, source="Python")
    message = str(err.value)
    assert "\n" not in message and "(from Python)" in message, message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    # create validates first: the same error, never a TypeError from the constructor, nothing loaded
    with pytest.raises(DataError, match="unknown option|option "):
        registry.create(spec, **options)


def test_create_with_a_misspelt_option_is_a_data_error_not_a_type_error():
    with pytest.raises(DataError, match="encoder 'lite': unknown option 'bogus'; known: .*device"):
        ENCODERS.create("lite", bogus=1)


def test_arguments_are_checked():
    with pytest.raises(DataError, match="index 'exact' takes no argument"):
        INDEXES.validate("exact:big")
    with pytest.raises(DataError, match=r"encoder 'hf' needs a hub id or local folder: hf:<hub id or local folder>"):
        ENCODERS.validate("hf")
    with pytest.raises(DataError, match="captioner 'transformers' needs"):
        CAPTIONERS.validate("transformers")
    with pytest.raises(UnknownBackendError, match=r"unknown encoder backend 'clip'; known: .*lite.* \(from flags\)$"):
        ENCODERS.validate("clip", source="flags")


def test_text_values_of_flags_convert_to_the_declared_types():
    typed = CAPTIONERS.validate("openai:llava", parse_key_values(["max-tokens=128", "rpm=none", "temperature=0.2",
                                                                   "concurrency=16"]))
    assert typed == {"max_tokens": 128, "rpm": None, "temperature": 0.2, "concurrency": 16}
    assert CAPTIONERS.validate("retrieval", {"k": "5", "rule": "vote"}) == {"k": 5, "rule": "vote"}
    assert EXECUTORS.validate("ray", {"worker_imports": "a, b", "num_gpus": "0.5"}) == {"worker_imports": ["a", "b"],
                                                                                          "num_gpus": 0.5}
    assert build_index(PipelineConfig(index="faiss-ivf", index_options={"nprobe": "8"})).nprobe == 8
    with pytest.raises(DataError, match="--captioner-option 'k': expected KEY=VALUE"):
        parse_key_values(["k"])


def test_registry_without_a_model_passes_options_through():
    widgets: Registry[tuple] = Registry("widget")

    @widgets.register("echo")
    def echo(arg=None, **kw):
        return arg, kw

    assert widgets.create("echo:x", n=1) == ("x", {"n": 1})


@pytest.mark.parametrize("field, values, fragments", [
    ("encoder_options", {"bogus": 1}, ["encoder 'lite'", "unknown option 'bogus'"]),
    ("rescorer_options", {"token_cache": "lots"}, ["rescorer 'geotext-itm'", "token_cache", "expected an integer"]),
    ("index_options", {"gallery_block": 0}, ["index 'exact'", "gallery_block", "must be >= 1"]),
    ("captioner_options", {"rule": "nope"}, ["captioner 'retrieval'", "rule", "'nope'"]),
    ("text_encoder_options", {"batch": 8}, ["sentence encoder 'minilm'", "unknown option 'batch'"]),
    ("executor_options", {"num_gpu": 1}, ["executor 'local'", "unknown option 'num_gpu'"]),
])
def test_validate_config_checks_every_role_before_anything_is_built(field, values, fragments):
    extra = {"rescorer": "geotext-itm:missing.pth"} if field == "rescorer_options" else {}
    cfg = PipelineConfig(**{field: values}, **extra)
    with pytest.raises(DataError) as err:
        (validate_executor if field == "executor_options" else validate_config)(cfg, "Python")
    for fragment in [*fragments, "(from Python)"]:
        assert fragment in str(err.value)
    with pytest.raises(DataError):
        Pipeline(cfg)  # the pipeline checks at construction, before any model is loaded


def test_a_valid_config_passes_and_the_pipeline_device_reaches_the_options():
    validate_config(PipelineConfig())
    validate_config(PipelineConfig(device="cpu", captioner="openai:gpt-4o", prompt="Describe it.",
                                   captioner_options={"concurrency": "4"}, index="faiss-hnsw",
                                   executor="ray", executor_options={"num_gpus": 1}))
    assert EXECUTORS.validate("ray", {"num_gpus": "1"}) == {"num_gpus": 1.0}
    with pytest.raises(DataError, match=r"encoder 'lite': unknown option 'colour'"):
        validate_config(PipelineConfig(device="cpu", encoder_options={"colour": "red"}))


def test_sources_name_the_config_file_or_the_flags(tmp_path):
    path = tmp_path / "cgrs.toml"
    path.write_text('[pipeline]\ncaptioner = "retrieval"\n[pipeline.captioner_options]\nlines = 2\nrule = "nope"\n')
    with pytest.raises(DataError, match=rf"option rule: .*'nope' \(from config file {path}\)"):
        PipelineConfig.load(path)
    # a flag over the file's bad key fixes it; a bad flag is the flags' fault, the file's keys stay the file's
    assert PipelineConfig.load(path, captioner_options={"rule": "vote"}).captioner_options == {"lines": 2, "rule": "vote"}
    with pytest.raises(DataError, match=r"option k: expected an integer, got 'five' \(from flags\)"):
        PipelineConfig.load(path, captioner_options={"rule": "vote", "k": "five"})


# -- through the command line: exit 2, one line, before any image is read, no store written ---------------
def _no_store(cache: Path) -> None:
    assert not (cache / "captions.sqlite").exists()
    assert not (cache / "embeddings").exists() or not any((cache / "embeddings").iterdir())


def _config(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "cgrs.toml"
    path.write_text(text)
    return path


# --data names a folder that does not exist: had any dataset been opened or image read first, the
# error would be about that folder, not the option.
CLI_CASES = [
    ("search-captioner-file", ["search", "boats"], '[pipeline.captioner_options]\nrule = "nope"\n',
     ["captioner 'retrieval' option rule", "'consensus', 'vote', 'cross'", "'nope'", "config file"]),
    ("search-k-file", ["search", "boats"], '[pipeline.captioner_options]\nk = "five"\n',
     ["captioner 'retrieval' option k: expected an integer, got 'five'", "config file"]),
    ("caption-O-flag", ["caption", "--gallery-only", "-O", "k=five"], "",
     ["captioner 'retrieval' option k: expected an integer, got 'five'", "(from flags)"]),
    ("caption-openai-O-flag", ["caption", "--gallery-only", "--captioner", "openai:gpt-4o", "-O", "concurency=16"], "",
     ["captioner 'openai': unknown option 'concurency'", "(from flags)", "concurrency"]),
    ("caption-openai-file", ["caption", "--gallery-only"],
     'captioner = "openai:gpt-4o"\n[captioner_options]\nconcurency = 16\n',
     ["captioner 'openai': unknown option 'concurency'", "config file"]),
    ("index-encoder-file", ["index"], '[pipeline.encoder_options]\nbogus = 1\n',
     ["encoder 'lite': unknown option 'bogus'", "config file"]),
    ("index-encoder-flag", ["index", "--encoder", "hf"], "", ["encoder 'hf' needs a hub id or local folder", "(from flags)"]),
    ("index-hnsw-file", ["index", "--index", "faiss-hnsw"], '[pipeline.index_options]\nm = "many"\n',
     ["index 'faiss-hnsw' option m: expected an integer, got 'many'", "config file"]),
    ("index-exact-flag", ["index", "--index", "exact:big"], "", ["index 'exact' takes no argument", "(from flags)"]),
    ("index-executor-file", ["index", "--executor", "ray"], '[pipeline.executor_options]\nnum_gpu = 1\n',
     ["executor 'ray': unknown option 'num_gpu'", "config file"]),
    ("search-text-encoder-file", ["search", "boats"], '[pipeline.text_encoder_options]\nbatch_size = 0\n',
     ["sentence encoder 'minilm' option batch_size: must be >= 1", "config file"]),
    ("search-rescorer-file", ["search", "boats", "--rescorer", "geotext-itm:x.pth"],
     '[pipeline.rescorer_options]\ntoken_cache = -1\n', ["rescorer 'geotext-itm' option token_cache: must be >= 0", "config file"]),
    ("search-unknown-backend-flag", ["search", "boats", "--captioner", "gpt"], "",
     ["unknown captioner backend 'gpt'; known: ", "openai", "retrieval", "(from flags)"]),
]


@pytest.mark.parametrize("args, toml, fragments", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES])
def test_cli_bad_option_exits_2_with_one_line_before_any_work(tmp_path, args, toml, fragments):
    cache = tmp_path / "cache"
    extra = ["--config", str(_config(tmp_path, toml))] if toml else []
    result = run_cli([*args, *extra, "--data", str(tmp_path / "no-such-gallery"), "--cache-dir", str(cache)])
    assert_one_line_error(result, *fragments)
    _no_store(cache)


# -- the trainers' fields: the same mechanism (config file, flags, --set) ----------------------------------
@pytest.mark.parametrize("args, toml, fragments", [
    (["--set", "epochs=five"], "", ["trainer 'lite' option epochs: expected an integer, got 'five' (from flags)"]),
    (["--set", "epoch=5"], "", ["trainer 'lite': unknown option 'epoch' (from flags)", "epochs"]),
    ([], "[train]\nlearning_rate = 0.1\n", ["trainer 'lite': unknown option 'learning_rate' (from config file", "lr"]),
    (["--model", "geotext", "--set", "model_config=3"], "", ["trainer 'geotext' option model_config: expected text"]),
    (["--model", "clip"], "", ["unknown trainer backend 'clip'", "geotext, lite", "--model"]),
])
def test_train_fields_are_checked_before_training(tmp_path, args, toml, fragments):
    extra = ["--config", str(_config(tmp_path, toml))] if toml else []
    result = run_cli(["train", *args, *extra, "--data", str(tmp_path / "no-such-data"), "--output", str(tmp_path / "out")])
    assert_one_line_error(result, *fragments)
    assert not (tmp_path / "out").exists()


def test_a_refused_api_key_is_never_echoed():
    with pytest.raises(DataError) as err:
        CAPTIONERS.validate("openai:gpt-4o", {"api_key_env": "sk-secret123"}, source="flag")
    assert "NAME of an environment variable" in str(err.value) and "sk-secret123" not in str(err.value)
