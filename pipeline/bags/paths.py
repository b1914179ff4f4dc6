"""Whether a path is a ROS bag, and the path rosbags opens for it: kept apart from the reader so
that `handeye calibrate CONFIG.yaml` can ask without importing the reader and its data types."""

from __future__ import annotations

from pathlib import Path

from pipeline.core.errors import InputError


def is_bag(path) -> bool:
    """Whether `path` is a bag as `bag_path` takes it: a `.bag` file, a ROS 2 bag folder, or the
    `.db3`/`.mcap` file inside one."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.is_file() and (p.suffix == ".bag" or (p.suffix in (".db3", ".mcap")
                                                   and (p.parent / "metadata.yaml").is_file()))


def bag_path(path) -> Path:
    """The path rosbags opens: a `.bag` file, or a ROS 2 folder (a `.db3`/`.mcap` file inside one
    means the folder)."""
    p = Path(path).resolve()
    if not p.exists():
        raise InputError("expected a ROS bag (a .bag file or a ROS 2 bag folder); nothing is there",
                         path=str(p))
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
        return p.parent
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise InputError("expected a ROS 2 bag folder with a metadata.yaml", path=str(p))
    if p.is_file() and p.suffix != ".bag":
        raise InputError("expected a ROS 1 .bag file or a ROS 2 bag folder", path=str(p))
    return p
