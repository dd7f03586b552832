"""A deterministic, slow test captioner run in a subprocess by the crash test.

Usage: python slow_captioner.py DB LOG IMAGE_DIR DELAY_S
Appends each key it is asked for to LOG before "captioning" it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from cgrs.captioners import Captioner, CaptionOutcome, CaptionStore, run_captioner
from cgrs.data import GalleryImage


class SlowEcho(Captioner):
    id = "test-slow-echo"
    prompt = "describe"
    batch_size = 1

    def __init__(self, log: Path, delay: float) -> None:
        self.log, self.delay = log, delay

    def caption_batch(self, jobs):
        out = []
        for job in jobs:
            with open(self.log, "a") as handle:
                handle.write(job.key + "\n")
            time.sleep(self.delay)
            out.append(CaptionOutcome(job.key, text=f"caption of {job.image_id}"))
        return out


if __name__ == "__main__":
    db, log, image_dir, delay = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), float(sys.argv[4])
    images = [GalleryImage(p.stem, p) for p in sorted(image_dir.iterdir())]
    report = run_captioner(SlowEcho(log, delay), images, CaptionStore(db))
    print(report.as_dict())
