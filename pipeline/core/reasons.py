"""Why an image, a pose or a sample was left out: one `Reason(code, detail)` type for every stage.

A stage that drops something never deletes it: it marks it with a Reason, and every count of what
was dropped (summary line, result file, report) counts the `code`, one way everywhere
(`count_reasons`). The `detail` is the human sentence with the figures behind it. `CODES` is the
registry: a code not listed there is a bug, caught when the Reason is made.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Iterable, Mapping

# code -> what it means; docs/result.md lists these for users.
CODES: Mapping[str, str] = {
    # reading and decoding an image (images.imagefile)
    "unreadable": "the file cannot be read or decoded as an image",
    "not-a-file": "named like an image, but a folder, FIFO, device, or a dangling or looping link",
    "too-large": "the image file or the pixel count its header declares is over the limit",
    "mixed-resolution": "the image size differs from the folder's most common size",
    # finding the board (images.detect)
    "no-board": "the board was not found in the image",
    "too-few-corners": "too few board corners were found for a pose",
    "blurred": "the image is too blurred to trust its corners",
    "collinear": "the corners found lie on one line: no pose",
    "overlay": "drawings burned into the image (detection overlays) hide the board",
    # the board pose (images.board_pose)
    "board-pose": "no trustworthy board pose (PnP failed or its reprojection error is too large)",
    # pairing with robot poses (associate.pairing)
    "unpaired": "no robot pose could be paired with this camera sample",
    # filters (associate.dedup, associate.pair_check)
    "identical-image": "the same image content as an earlier image",
    "repeated-timestamp": "the same time stamp as an earlier sample",
    "near-identical-pose": "the robot pose is nearly the same as an earlier sample's",
    "moving-fast": "the robot was moving too fast when the image was taken",
    "outside-robot-log": "the sample time lies outside the robot log",
    "pairing-suspect": "its motions break the invariants every correct robot/camera pair keeps",
    # before the convention check (associate.outliers)
    "gross-outlier": "a robot or camera pose far outside the others, or breaking every motion's invariants",
    # the robust solve (solve.robust)
    "consensus-outlier": "its pose chain is far off the consensus of the other samples",
}


@dataclass(frozen=True)
class Reason:
    """`code` (one of CODES) and `detail` (words with figures). `str()` gives "code: detail"."""

    code: str
    detail: str = ""

    def __post_init__(self):
        if self.code not in CODES:
            raise ValueError(f"Reason code {self.code!r} is not one of {', '.join(CODES)}")
        object.__setattr__(self, "detail", str(self.detail))

    def __str__(self) -> str:
        return f"{self.code}: {self.detail}" if self.detail else self.code

    def also(self, more: str) -> "Reason":
        """The same code with `more` appended to the detail."""
        return Reason(self.code, f"{self.detail}; {more}" if self.detail else more)

    def as_dict(self) -> dict:
        return {"code": self.code, "detail": self.detail}

    @classmethod
    def from_dict(cls, d) -> "Reason | None":
        """The inverse of `as_dict`; None stays None."""
        if d is None:
            return None
        if isinstance(d, Reason):
            return d
        return cls(str(d["code"]), str(d.get("detail") or ""))


def count_reasons(reasons: Iterable["Reason | None"]) -> dict:
    """{code: how many} over the Reasons given (None entries, the kept ones, are skipped), most
    frequent first."""
    return dict(Counter(r.code for r in reasons if r is not None).most_common())


def describe_counts(counts: Mapping[str, int]) -> str:
    """{"blurred": 2, "no-board": 1} -> "blurred 2, no-board 1"."""
    return ", ".join(f"{k} {n}" for k, n in counts.items())
