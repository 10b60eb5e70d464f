"""Sinks: per-frame files (resumable, each frame exactly once) and a run summary."""

from __future__ import annotations

import json
import logging
import os
import time

import numpy as np

from .messages import RegistrationMsg
from .node import Sink, register
from .store import FrameStore

logger = logging.getLogger(__name__)


@register("frame_sink")
class FrameSink(Sink):
    """Writes each registration under ``<run>/frames/<frame>/`` (:class:`~ros_free_nodes.store.FrameStore`).
    Resumable: frames already there are reported as done, so a rerun skips them."""

    resumable = True
    PARAMS = {}

    def completed_frames(self, context) -> set[int]:
        store = FrameStore(context.output_dir)
        removed = store.clean_partials()
        if removed:
            logger.info("removed %d partly written frame folder(s) left by an interrupted run", removed)
        return set(store.frames())

    def setup(self, context):
        super().setup(context)
        self.store = FrameStore(context.output_dir)

    def process(self, message):
        if not isinstance(message, RegistrationMsg):
            raise self.error(f"expects RegistrationMsg messages, got {type(message).__name__}")
        self.store.write(message, self.context.run_id)
        return None


def _row(frame: int, mode: str, quality: dict, timings: dict, error: dict | None, run_id: int) -> dict:
    return {"frame": frame, "mode": mode, "ok": quality.get("tracking_ok", quality.get("ok")),
            "registration_seconds": timings.get("registration"), "meshing_seconds": timings.get("meshing"),
            "run_id": run_id, **{f"error_{k}": v for k, v in (error or {}).items()}}


@register("summary_sink")
class SummarySink(Sink):
    """At the end of the stream, ``<run>/summary.json``: every frame of this run (from the messages it
    received) and of earlier runs (read back from the frame store) — mode, quality flag, seconds, error —
    with means and this run's throughput. It does not read this run's frames from disk, so it does not
    race the ``frame_sink`` writing them."""

    PARAMS = {}

    def setup(self, context):
        super().setup(context)
        self.t0 = time.perf_counter()
        self.rows: dict[int, dict] = {}

    def process(self, message):
        if not isinstance(message, RegistrationMsg):
            raise self.error(f"expects RegistrationMsg messages, got {type(message).__name__}")
        self.rows[message.header.frame] = _row(message.header.frame, message.mode, message.quality, message.timings,
                                               message.error, self.context.run_id)
        return None

    def finish(self):
        store = FrameStore(self.context.output_dir)
        this_run = len(self.rows)
        for i in self.context.completed:
            if i not in self.rows and (store.frame_dir(i) / "result.json").is_file():
                r = store.record(i)
                self.rows[i] = _row(i, r["mode"], r["quality"], r["timings"], r.get("error"), r["run_id"])
        rows = [self.rows[i] for i in sorted(self.rows)]
        seconds = time.perf_counter() - self.t0

        def mean(key, mode=None):
            vals = [r[key] for r in rows if r.get(key) is not None and (mode is None or r["mode"] == mode)]
            return float(np.mean(vals)) if vals else None

        summary = {
            "frames": len(rows), "frames_this_run": this_run,
            "seconds_this_run": seconds, "frames_per_second_this_run": this_run / seconds if seconds > 0 else None,
            "modes": {m: sum(r["mode"] == m for r in rows) for m in sorted({r["mode"] for r in rows})},
            "quality_ok": sum(bool(r["ok"]) for r in rows),
            "mean_registration_seconds": mean("registration_seconds"),
            "mean_registration_seconds_warm": mean("registration_seconds", "warm"),
            "mean_registration_seconds_scratch": mean("registration_seconds", "scratch"),
            "mean_correspondence_error": mean("error_correspondence_mean"),
            "mean_deformed_template_error": mean("error_deformed_template_mean"),
            "mean_error_over_sqrt_area_x100": mean("error_deformed_template_over_sqrt_area_x100"),
            "max_error_over_sqrt_area_x100": max((r["error_deformed_template_over_sqrt_area_x100"] for r in rows
                                                  if r.get("error_deformed_template_over_sqrt_area_x100") is not None), default=None),
            "mean_registration_seconds_after_frame_0": (float(np.mean([r["registration_seconds"] for r in rows[1:]]))
                                                        if len(rows) > 1 and all(r.get("registration_seconds") is not None for r in rows[1:]) else None),
            "per_frame": rows,
        }
        tmp = self.context.output_dir / ".summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=1), encoding="utf-8")
        os.replace(tmp, self.context.output_dir / "summary.json")
        logger.info("summary: %d frames, mean correspondence error %s", len(rows), summary["mean_correspondence_error"])
        return None
