"""Entry point and the one error boundary: a `HandEyeError` becomes one line on stderr and its exit
code (2 bad input, 3 undetermined answer); anything else is a bug and keeps its traceback (exit 1)."""

from __future__ import annotations

import sys

import click

from .app import app
# Each module registers its commands on import; none imports numpy or cv2 at module level.
from . import cmd_solve, cmd_bench, cmd_detect, cmd_images, cmd_poses, cmd_calibrate, cmd_capture  # noqa: F401,E402


def main(argv: list[str] | None = None) -> int:
    from pipeline.errors import HandEyeError

    try:
        rv = app(args=argv, standalone_mode=False, prog_name="handeye")
    except HandEyeError as exc:
        print(f"handeye: error: {exc}", file=sys.stderr)
        code = exc.exit_code
    except click.exceptions.Abort:
        print("handeye: aborted", file=sys.stderr)
        code = 130
    except click.exceptions.ClickException as exc:
        exc.show()
        code = 2
    except click.exceptions.Exit as exc:
        code = exc.exit_code
    else:
        code = rv if isinstance(rv, int) else 0
    if argv is None:
        sys.exit(code)
    return code


if __name__ == "__main__":  # pragma: no cover
    main()
