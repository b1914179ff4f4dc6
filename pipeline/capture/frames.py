"""Where a capture's camera frames come from: a cv2.VideoCapture source or a watched folder.

Units: a frame's `host_time` is host UNIX time in seconds (`time.time()`): the grab time for a
VideoCapture source, the file's modification time for a watched folder. Pixels are whatever the
source delivers (BGR or grey, 8 bit).

`open_frame_source(spec)` picks the source: None (robot only), a folder another program writes
images into (`FolderSource`), or anything cv2.VideoCapture opens (`VideoSource`: a device index, a
stream URL, a video file, an image-sequence pattern like img_%03d.png).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.capture.clock import SYSTEM_CLOCK
from pipeline.core.errors import InputError
from pipeline.images.imagefile import IMAGE_EXTENSIONS


@dataclass
class Frame:
    host_time: float
    image: np.ndarray | None = None      # pixels (VideoCapture sources)
    path: Path | None = None             # an image file (watched folder)


class VideoSource:
    """cv2.VideoCapture source. Live sources (device index, stream URL) are read continuously in a
    thread so a take returns the newest frame; files and image-sequence patterns are read one
    frame per take. `clock` (pipeline.capture.clock) stamps the frames."""

    def __init__(self, spec: str, clock=SYSTEM_CLOCK):
        import cv2
        self.spec, self.clock = spec, clock
        self.live = spec.isdigit() or "://" in spec
        self.cap = cv2.VideoCapture(int(spec) if spec.isdigit() else spec)
        if not self.cap.isOpened():
            raise InputError("cannot open the camera source (device index, stream URL, video file, "
                             "image-sequence pattern like img_%03d.png, or a folder)", path=spec)
        self.ended = False
        self._latest: Frame | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        if self.live:
            threading.Thread(target=self._grab_loop, daemon=True).start()

    def _grab_loop(self):
        while not self._stop.is_set():
            ok, img = self.cap.read()
            t = self.clock.time()
            if not ok:
                time.sleep(0.01)
                continue
            with self._lock:
                self._latest = Frame(t, img)

    def take(self) -> Frame | None:
        if self.live:
            with self._lock:
                f, self._latest = self._latest, None
            return f
        ok, img = self.cap.read()
        if not ok:
            self.ended = True
            return None
        return Frame(self.clock.time(), img)

    def new_files(self) -> list[Frame]:
        return []

    def close(self):
        self._stop.set()
        self.cap.release()


class FolderSource:
    """A folder another program writes images into: every new, complete image file is a frame,
    timed by its modification time. Files present when the capture starts are not taken. `clock`
    (pipeline.capture.clock) is the host clock the modification times are compared with."""

    triggered_externally = True

    def __init__(self, folder: str | os.PathLike, settle_s: float = 0.2, clock=SYSTEM_CLOCK):
        self.folder, self.clock = Path(folder), clock
        self.settle_s = settle_s
        self.seen = set(self._list())
        self.sizes: dict[str, int] = {}
        self.ended = False

    def _list(self):
        try:
            # Hidden files are another program's files in the making (write, then rename).
            return [p.name for p in self.folder.iterdir()
                    if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")]
        except OSError:
            return []

    def new_files(self) -> list[Frame]:
        out = []
        now = self.clock.time()
        for name in sorted(set(self._list()) - self.seen):
            p = self.folder / name
            try:
                st = p.stat()
            except OSError:
                continue
            # A file is complete when its size held still and it is older than settle_s.
            if self.sizes.get(name) == st.st_size and now - st.st_mtime >= self.settle_s:
                self.seen.add(name)
                self.sizes.pop(name, None)
                out.append(Frame(st.st_mtime, None, p))
            else:
                self.sizes[name] = st.st_size
        return out

    def take(self):
        return None

    def close(self):
        pass


def open_frame_source(spec: str | None, clock=SYSTEM_CLOCK):
    """None (no camera), a FolderSource for a folder, else a VideoSource (InputError if it cannot
    be opened)."""
    if spec is None or spec == "" or spec.lower() == "none":
        return None
    if Path(spec).is_dir():
        return FolderSource(spec, clock=clock)
    return VideoSource(spec, clock)
