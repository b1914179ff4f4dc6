"""A fresh `handeye calibrate` on the committed example imports only what it uses (beyond what
typer's own option conversion brings: pydantic and what it imports): no process pool machinery for
a few images, no bag reader for a config file, no scipy for the software versions, nothing of
capture or plots, no numpy.ma (numpy's median and quantile import it: pipeline/core/stats.py), no
concurrent.futures or logging for one helper thread (pipeline/core/background.py)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

NOT_IMPORTED = ("asyncio", "ssl", "email", "multiprocessing", "pipeline.bags.reader", "rosbags",
                "scipy", "matplotlib", "pipeline.capture", "rich", "numpy.ma", "concurrent.futures",
                "logging")


def test_a_calibrate_run_imports_only_what_it_uses(tmp_path):
    # On one core (as the pool choice sees it) so that a slow, loaded machine cannot make the
    # detection start its process pool: what is asserted is the imports, not that choice.
    code = ("import json, os, sys\n"
            "if hasattr(os, 'sched_setaffinity'):\n"
            "    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})\n"
            "import typer\n"
            "demo = typer.Typer()\n"
            "@demo.command()\n"
            "def one(n: int = typer.Option(0), p: str = typer.Option('')): pass\n"
            "typer.main.get_command(demo)(['--n', '1', '--p', 'x'], standalone_mode=False)\n"
            "typer_brings = set(sys.modules)\n"
            "from cli.main import main\n"
            "rc = main(['calibrate', 'examples/eye_in_hand/config.yaml', '-o', sys.argv[1], "
            "'--no-progress'])\n"
            f"print(json.dumps([rc, [m for m in {list(NOT_IMPORTED)!r} if m in sys.modules and "
            "m not in typer_brings]]))\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "out")], cwd=ROOT,
                       capture_output=True, text=True)
    rc, imported = json.loads(p.stdout.strip().splitlines()[-1])
    assert rc == 0, p.stderr
    assert imported == [], f"imported by a plain calibrate run: {imported}"
    result = (tmp_path / "out" / "handeye.yaml").read_text(encoding="utf-8")
    import scipy   # the version recorded without importing scipy is scipy's own

    assert f'scipy: "{scipy.__version__}"' in result


def test_pool_start_estimate_without_a_forkserver_imported():
    code = ("import sys\nfrom pipeline.images import detect\n"
            "print(detect._pool_start_estimate() == detect.POOL_START_S, "
            "'multiprocessing' in sys.modules)\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert p.stdout.split() == ["True", "False"], p.stdout + p.stderr


def test_the_yaml_escape_class_is_the_complement_of_what_yaml_allows():
    """fileio's class of characters to escape is written as the ranges outside YAML's printable
    set (compiling the negated class took ~6 ms at import); both spellings agree everywhere."""
    import re

    from pipeline.core.fileio import _UNSAFE_CHAR

    allowed = re.compile("[\x20-\x7e\u00a0-\u2027\u202a-\ud7ff\ue000-\ufefe\uff00-\ufffd]")
    differ = [hex(c) for c in range(0x110000)
              if bool(_UNSAFE_CHAR.match(chr(c))) == bool(allowed.match(chr(c)))]
    assert differ == []
