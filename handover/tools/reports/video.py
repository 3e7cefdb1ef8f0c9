"""The camera video: the recorded frames with the tracked tip drawn, as MP4."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handover.tools.mcap.reader import iter_recorded
from handover.tools.mcap.schemas import COMPRESSED_IMAGE, RAW_IMAGE
from shared import keys
from shared.errors import ConfigError

if TYPE_CHECKING:
    pass

from handover.tools.reports.common import Progress


def video_report(
    path: str | Path, out_file: str | Path, fps: float | None = None, progress: Progress | None = None
) -> dict[str, Any]:
    """Camera frames of a recording with the tracked tip (TipEstimate.pixel) drawn, as MP4 (mp4v).

    A frame's tip is the estimate with the same capture time (``t_capture_s``); frames
    without one show no marker. ``fps`` defaults to the recorded frame rate (sim time).
    Returns ``{"frames", "frames_with_tip", "fps", "file", "size"}``.
    """
    import cv2

    path = Path(path)
    say = progress or (lambda s: None)
    # first pass: tips by capture time, frame times and size (frames are streamed in the second pass,
    # a long raw recording does not fit in memory)
    tips: dict[int, tuple[float, float]] = {}
    t_capture, size = [], None
    for r in iter_recorded(path):
        if r.message_type == "TipEstimate" and r.obj["found"]:
            tips[round(r.obj["t_capture_s"] * 1e6)] = (r.obj["pixel"][0], r.obj["pixel"][1])
        elif r.schema_name in (RAW_IMAGE, COMPRESSED_IMAGE):
            t_capture.append(r.obj["t_capture_s"])
            if size is None:
                first = r.frame()
                size = (first.width, first.height)
    if size is None:
        raise ConfigError(f"{path}: no camera frames (record {keys.topic('camera_frame')})")
    if fps is None:
        d = np.diff(np.array(t_capture))
        d = d[d > 0]
        fps = float(1.0 / np.median(d)) if d.size else 30.0
    out_file = Path(out_file)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(out_file), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise ConfigError(f"cannot open {out_file} for writing with the mp4v codec")
    with_tip = 0
    try:
        frames = (r for r in iter_recorded(path) if r.schema_name in (RAW_IMAGE, COMPRESSED_IMAGE))
        for i, rec in enumerate(frames):
            frame = rec.frame()
            img = frame.image()
            if frame.encoding == "rgb8":
                img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            elif frame.encoding == "mono8":
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            else:
                img = img.copy()
            if (frame.width, frame.height) != size:
                img = cv2.resize(img, size)
            tip = tips.get(round(frame.t_capture_s * 1e6))
            if tip is not None:
                with_tip += 1
                u, v = round(tip[0]), round(tip[1])
                cv2.circle(img, (u, v), max(3, size[0] // 60), (0, 0, 255), 2)
                cv2.drawMarker(img, (u, v), (0, 255, 255), cv2.MARKER_CROSS, max(6, size[0] // 30), 1)
            cv2.putText(
                img,
                f"t={frame.t_capture_s:.3f}s",
                (4, 14),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
            writer.write(img)
            if i % 200 == 0:
                say(f"frame {i + 1}/{len(t_capture)}")
    finally:
        writer.release()
    say(f"wrote {out_file}")
    return {
        "frames": len(t_capture),
        "frames_with_tip": with_tip,
        "fps": fps,
        "file": str(out_file),
        "size": list(size),
    }
