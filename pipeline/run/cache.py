"""The stage runner: each stage's product kept in the work folder and reused while its inputs hold.

Every stage has a key, the sha256 of what it depends on (input file hashes, options, and the keys
of the stages before it).  `stages.json` in the work folder records, per stage, the key and the
sha256 of each product file; a stage whose key and products still match is loaded instead of
recomputed, and the run's log says `reused`.  Products and the log are written atomically as each
stage finishes, so a killed run loses at most the stage it was in.  Without a work folder
(`handeye solve`, which writes only its result file) every stage is simply computed.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

from pipeline.core.fileio import make_dirs, read_yaml, sha256_file, write_text_atomic, write_yaml
from pipeline.core.keys import stage_key

T = TypeVar("T")


@dataclass(frozen=True)
class Product:
    """How a stage's product is stored: `save(product, folder) -> [file names]`,
    `load(folder) -> product`."""

    save: Callable[[object, Path], list]
    load: Callable[[Path], object]


def yaml_product(filename: str, to_doc: Callable, from_doc: Callable) -> Product:
    """A product kept as one YAML file: `to_doc(product)` written, `from_doc(doc)` read back."""
    def save(product, folder: Path):
        write_yaml(folder / filename, to_doc(product))
        return [filename]

    return Product(save, lambda folder: from_doc(read_yaml(folder / filename)))


class StageRunner:
    """Runs the stages of one calibration; see the module docstring.  `events` says, per stage,
    "computed" or "reused"; `seconds` how long each computed stage took (wall clock) and
    `cpu_seconds` the process CPU it took (every thread); `stages.json` in the work folder keeps
    both, which is where `handeye bench pipeline --fresh-process --stages` reads them."""

    def __init__(self, work_dir: Path | None):
        self.work_dir = None if work_dir is None else Path(work_dir)
        self.events: dict[str, str] = {}
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}
        self.keys: dict[str, str] = {}
        self._log = {"stages": {}}
        if self.work_dir is not None:
            make_dirs(self.work_dir)
            try:
                data = json.loads((self.work_dir / "stages.json").read_text())
                if isinstance(data.get("stages"), dict):
                    self._log = data
            except (OSError, ValueError, AttributeError):
                pass

    def run(self, name: str, key_parts, compute: Callable[[], T], product: Product | None = None) -> T:
        """The product of stage `name`: reused from the work folder when its key (from
        `key_parts`) and product files match, else computed (and stored when `product` says how)."""
        key = stage_key(name, key_parts)
        self.keys[name] = key
        if product is not None and self._valid(name, key):
            try:
                out = product.load(self.work_dir)
            except (OSError, ValueError, KeyError, TypeError):
                out = None          # a damaged product is recomputed, never trusted
            if out is not None:
                self.events[name] = "reused"
                self._save()
                return out
        t0, c0 = time.perf_counter(), time.process_time()
        out = compute()
        files = product.save(out, self.work_dir) if product is not None and self.work_dir else []
        self._done(name, key, files, time.perf_counter() - t0, time.process_time() - c0)
        return out

    def _valid(self, name: str, key: str) -> bool:
        if self.work_dir is None:
            return False
        rec = self._log["stages"].get(name)
        if not rec or rec.get("key") != key:
            return False
        for rel, h in (rec.get("products") or {}).items():
            p = self.work_dir / rel
            if not p.is_file() or sha256_file(p) != h:
                return False
        return True

    def _done(self, name: str, key: str, files: list, seconds: float, cpu_seconds: float):
        self.events[name] = "computed"
        self.seconds[name] = float(seconds)
        self.cpu_seconds[name] = float(cpu_seconds)
        if self.work_dir is None:
            return
        self._log["stages"][name] = {
            "key": key, "products": {rel: sha256_file(self.work_dir / rel) for rel in files},
            "seconds": round(float(seconds), 4), "cpu_seconds": round(float(cpu_seconds), 4),
            "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self._save()

    def _save(self):
        if self.work_dir is None:
            return
        self._log["last_run"] = dict(self.events)
        # No fsync for the log and the stage products (only for the result and the report): a
        # killed process loses nothing once os.replace has run, and after a power cut a product
        # that did not reach the disk fails its sha256 here and is recomputed.
        write_text_atomic(self.work_dir / "stages.json", json.dumps(self._log, indent=1,
                                                                    sort_keys=True), fsync=False)


class Progress:
    """Progress bars on stderr (rich) when enabled; a no-op otherwise."""

    def __init__(self, enabled: bool):
        self._p = None
        self._live = False
        if enabled:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress,
                                       TextColumn, TimeElapsedColumn)

            self._p = RichProgress(TextColumn("{task.description:<14}"), BarColumn(),
                                   MofNCompleteColumn(), TimeElapsedColumn(),
                                   console=Console(stderr=True), transient=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()

    def stop(self):
        """End the bars (before another stage shows its own: rich allows one live display)."""
        if self._p is not None and self._live:
            self._p.stop()
            self._live = False

    def say(self, line: str) -> None:
        """One line on stderr above the bars (a bar redrawn under it, not torn by it); a plain
        line on stderr when the bars are off (a CI log shows it as it happens)."""
        if self._p is not None:
            self._p.console.print(line, markup=False, highlight=False, soft_wrap=True)
        else:
            print(line, file=sys.stderr, flush=True)

    def task(self, description: str, total: int) -> Callable[[], None]:
        if self._p is None:
            return lambda: None
        if not self._live:
            self._p.start()
            self._live = True
        tid = self._p.add_task(description, total=total)
        return lambda: self._p.advance(tid)
