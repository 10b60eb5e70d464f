"""Memory over a long tracking run: the resident set size of one process tracking N frames with the warm path.

    python tools/tracking_memory.py [--frames 1000] [--cameras 4] [--out results/tracking_memory.json]

Frames: 25 frames of the hard recording (:func:`~ds_registration.evaluation.sequence.hard_sequence`, another body
than the template, fast motion, 40k points), generated once and played forwards and backwards (0..24..0..) so that
motion stays continuous over any number of frames. ``DeformableTracker.track(points)`` on each, as a live source
would call it; the RSS (``/proc/self/statm``) after every frame. Reports the RSS at frames 10, 100, 250, 500, ...,
the growth from frame 100 to the end (a flat run grows by allocator noise only), the modes and the seconds.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]


def rss_mb() -> float:
    with open("/proc/self/statm", encoding="ascii") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--cameras", type=int, default=4)
    p.add_argument("--out", default=str(REPO / "results" / "tracking_memory.json"))
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    from ds_registration.assets.template import load_human_template
    from ds_registration.evaluation.benchmark import machine_info
    from ds_registration.evaluation.sequence import hard_sequence
    from ds_registration.tracking.tracker import DeformableTracker

    recorded = list(hard_sequence(25, n_cameras=args.cameras))
    template = load_human_template()
    tracker = DeformableTracker((np.asarray(template.vertices), np.asarray(template.faces)))
    rss, modes, seconds = [], {}, []
    for i in tqdm(range(args.frames), desc="frames", unit="frame"):
        k = i % 48
        frame = recorded[k if k < 25 else 48 - k]
        t = time.perf_counter()
        tracked = tracker.track(frame.points, index=i, normals=frame.normals, camera_locations=frame.camera_locations)
        seconds.append(time.perf_counter() - t)
        modes[tracked.mode] = modes.get(tracked.mode, 0) + 1
        rss.append(rss_mb())
    marks = {n: round(rss[n - 1], 1) for n in (10, 100, 250, 500, 750, 1000, 2000, 5000) if n <= len(rss)}
    start = min(100, len(rss)) - 1
    slope = float(np.polyfit(np.arange(start, len(rss)), rss[start:], 1)[0]) * 100 if len(rss) - start > 2 else float("nan")
    result = {"command": "python tools/tracking_memory.py " + " ".join(f"--{k} {v}" for k, v in vars(args).items() if k != "out"),
              "frames": args.frames, "rss_mb_at_frame": marks, "rss_growth_mb_after_frame_100": round(rss[-1] - rss[start], 1),
              "rss_slope_mb_per_100_frames": round(slope, 3), "modes": modes,
              "seconds_per_frame_median": round(float(np.median(seconds)), 3), "machine": machine_info()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1, default=str))
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
