"""Kill a caption job with SIGKILL mid-run and rerun it: nothing committed is lost, and only the
images without a caption are requested again.

The job runs in a subprocess through the library (``run_captioner`` with the ``openai`` captioner)
against the local fake server in this process, which is slow enough (250 ms per answer) to be
killed half way. The child prints one line per committed caption, so the test knows what the store
must hold after the kill.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).parent))
from cgrs.captioners import CAPTIONERS, CaptionStore, run_captioner  # noqa: E402
from cgrs.captioners.openai_api import image_data_url  # noqa: E402
from cgrs.data.dataset import GalleryImage  # noqa: E402
from fake_openai_server import FakeOpenAIServer, digest_of  # noqa: E402

pytest.importorskip("openai")

CHILD = """
import sys
from pathlib import Path
from cgrs.captioners import CAPTIONERS, CaptionStore, run_captioner
from cgrs.data.dataset import GalleryImage

base_url, store_path, folder = sys.argv[1:4]
images = [GalleryImage(p.stem, p) for p in sorted(Path(folder).glob("*.jpg"))]
captioner = CAPTIONERS.create("openai:gpt-4o", base_url=base_url, concurrency=3, timeout=20)
with CaptionStore(store_path) as store:
    print("started", flush=True)
    run_captioner(captioner, images, store, progress=lambda n: print("committed", flush=True))
print("finished", flush=True)
"""

N_IMAGES = 30
KILL_AFTER = 8


def test_sigkill_mid_run_then_resume(tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    images = []
    for i in range(N_IMAGES):
        path = folder / f"img{i:02d}.jpg"
        Image.new("RGB", (40, 40), ((29 * i) % 256, (83 * i) % 256, 200)).save(path)
        images.append(GalleryImage(path.stem, path))
    digest = {g.key: digest_of(image_data_url(g.path)[0]) for g in images}
    store_path = tmp_path / "captions.sqlite"

    with FakeOpenAIServer(latency=0.25) as server:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        child = subprocess.Popen([sys.executable, "-c", CHILD, server.base_url, str(store_path), str(folder)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        committed, deadline = 0, time.monotonic() + 45
        try:
            while committed < KILL_AFTER:
                assert time.monotonic() < deadline, "the caption job did not progress"
                ready, _, _ = select.select([child.stdout], [], [], 1.0)
                if not ready:
                    continue
                line = child.stdout.readline()
                assert line, f"the caption job exited early: {child.stderr.read()}"
                committed += line.strip() == "committed"
            child.send_signal(signal.SIGKILL)
            child.wait(10)
        finally:
            if child.poll() is None:
                child.kill()
        assert child.returncode == -signal.SIGKILL
        time.sleep(0.3)  # let the server see the dropped connections

        with CaptionStore(store_path) as store:  # reopened after the crash: the WAL is replayed
            captioner = CAPTIONERS.create("openai:gpt-4o", base_url=server.base_url, concurrency=6)
            kept = set(store.get_many(digest, captioner.id, captioner.prompt_hash))
            # every caption committed before the kill is there; the job was stopped half way
            assert committed <= len(kept) < N_IMAGES
            sent_before = {r.digest for r in server.stats.records if r.status == 200}
            assert {digest[k] for k in kept} <= sent_before

            n_before = len(server.stats.records)
            report = run_captioner(captioner, images, store)
            asked = [r.digest for r in server.stats.records[n_before:]]
            # only the rest is requested, each once
            assert sorted(asked) == sorted(digest[g.key] for g in images if g.key not in kept)
            assert report.cached == len(kept) and report.captioned == N_IMAGES - len(kept) and report.failed == 0
            assert store.count(captioner.id, captioner.prompt_hash) == N_IMAGES
