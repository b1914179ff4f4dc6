"""A fresh `handeye calibrate` on the committed example imports only what it uses (beyond what
typer's own option conversion brings: pydantic and what it imports): no bag library for a config
file, nothing of capture or plots."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

NOT_IMPORTED = ("rosbags", "matplotlib", "pipeline.capture", "rich")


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
    import scipy   # the version recorded is scipy's own

    assert f"scipy: {scipy.__version__}" in result


def test_pool_start_estimate_without_a_forkserver_started():
    code = ("from pipeline.images import detect_folder\n"
            "print(detect_folder.pool_start_estimate() == detect_folder.POOL_START_S)\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert p.stdout.split() == ["True"], p.stdout + p.stderr
