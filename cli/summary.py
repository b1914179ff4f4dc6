"""What `handeye calibrate` and `handeye solve` print at the end of a run, from the run's result
document and association record (pipeline.run.calibration.CalibrationRun)."""

from __future__ import annotations

import textwrap
from math import inf

import numpy as np
import typer

from pipeline.associate.ambiguity import describe as describe_views


def print_run(run, strict: bool) -> int:
    """The warnings (stderr) and the summary (stdout) of one run; returns the exit code: 3 when
    `strict` and the verdict is unreliable, else 0."""
    for w in warnings_of(run):
        typer.echo(w, err=True)
    typer.echo(summary_text(run))
    return 3 if strict and run.verdict.get("level") == "unreliable" else 0


def _solver_spread(r: dict) -> str | None:
    chosen = "refined" if "refined" in (r.get("solvers") or {}) else r.get("method")
    rows = [(m, s) for m, s in (r.get("solvers") or {}).items()
            if m != chosen and s.get("rotation_deg_from_chosen") is not None]
    if not rows:
        return None
    worst_r = max(rows, key=lambda ms: ms[1]["rotation_deg_from_chosen"])
    worst_t = max(rows, key=lambda ms: ms[1]["translation_mm_from_chosen"])
    return (f"  solver spread {len(rows)} others, up to {worst_r[1]['rotation_deg_from_chosen']:.3f} "
            f"deg ({worst_r[0]}), {worst_t[1]['translation_mm_from_chosen']:.2f} mm ({worst_t[0]})")


def _pairing_line(run) -> str:
    p = run.association.pairing
    if p.get("by") == "none":
        return (f"  pairing       none: {p.get('robot_samples')} robot and "
                f"{p.get('camera_samples')} camera poses as two sets in unknown order")
    line = (f"  pairing       {p.get('pairs')} pairs by {p.get('by')} ({p.get('source')}); "
            f"{p.get('robot_samples')} robot, {p.get('camera_samples')} camera samples")
    off = run.association.time_offset
    if off is not None:
        std = off.std_s
        line += (f"; clock offset {1000 * off.offset_s:.1f} ms"
                 + (f" +- {1000 * 1.96 * std:.1f} ms (95 %)" if std is not None else "")
                 + f" [{off.method}]")
    cs = p.get("camera_scale")
    if cs:
        line += (f"; camera scale {cs['scale']:.6g} +- {1.96 * cs.get('scale_std', 0.0):.2g} "
                 "(95 %, metres per camera-file unit, estimated with X)")
    return line


def _next_lines(r: dict, v: dict) -> list[str]:
    """The first two next steps (the result's advice) when the verdict is not good."""
    steps = (r.get("advice") or {}).get("steps") or []
    if not steps or v.get("level") == "good":
        return []
    out = ["  next steps    (the report has them all, with the model behind the predictions)"]
    for s in steps[:2]:
        fig = ""
        if s.get("now") is not None and s.get("predicted") is not None:
            fig = f" [{s['figure']}: {s['now']:.3g} -> {s['predicted']:.3g} {s['unit']}]"
        out.append(f"                - {s['action']}{fig}")
    return out


def summary_text(run) -> str:
    """The short plain summary printed at the end of a run."""
    r = run.result
    tr = r["transform"]
    u = r.get("uncertainty") or {}
    v = run.verdict or {}
    polished = ", polished on the pose chains" if r.get("method_detail") else ""
    lines = [f"{r['name']} ({r['setup']}, {r.get('method')}{polished}):",
             "  translation_m " + ", ".join(f"{x:+.5f}" for x in tr["translation_m"]),
             "  quat_xyzw     " + ", ".join(f"{x:+.6f}" for x in tr["quat_xyzw"]),
             f"  ur_pose       {tr['ur_pose']}"]
    if u.get("rotation_deg") is not None:
        shared = " with the errors shared by many samples" if u.get("systematic") else ""
        lines.append(f"  uncertainty   {u['rotation_deg']:.3g} deg, {u['translation_mm']:.3g} mm "
                     f"({100 * float(u.get('level', 0.95)):.0f}%, bootstrap x{u.get('count')}"
                     f"{shared})")
    else:
        lines.append(f"  uncertainty   not estimated: {u.get('method')}")
    s = r.get("samples") or {}
    lines.append(f"  samples       {s.get('count_used')} used, {s.get('count_dropped')} dropped"
                 + (f" ({', '.join(f'{k} {n}' for k, n in (s.get('reasons') or {}).items())})"
                    if s.get("reasons") else ""))
    lines.append(_pairing_line(run))
    lines += _convention_lines(run.association)
    views = describe_views(run.association.view_ambiguities)
    if views:
        lines.append(f"  views         {views}")
    pc = run.association.pair_check
    if pc:
        lines.append(f"  pair check    {pc['message']}")
    fb = r.get("method_fallback")
    if fb:
        lines += _wrapped("note", fallback_sentence(fb))
    spread = _solver_spread(r)
    if spread:
        lines.append(spread)
    gt = run.ground_truth_error
    if gt:
        what = "vs reference" if gt.get("kind") == "published reference" else "vs truth    "
        lines.append(f"  {what}  {gt['rotation_deg']:.3g} deg, {gt['translation_mm']:.3g} mm")
    lines.append(f"  verdict       {str(v.get('level', '?')).upper()}")
    for reason in v.get("reasons") or []:
        lines.append(f"                - {reason}")
    lines += _next_lines(r, v)
    integ = r.get("integration") or {}
    if integ.get("ros2_static_transform"):
        lines.append(f"  ROS 2         {integ['ros2_static_transform']}")
        lines.append(f"  URScript      {integ['urscript']}")
    lines.append(f"  result        {run.result_path}")
    if run.report_path is not None:
        lines.append(f"  report        {run.report_path}")
    reused = [k for k, e in run.stages.items() if e == "reused"]
    lines.append(f"  time          {run.seconds:.1f} s" + (f" (reused: {', '.join(reused)})" if reused else ""))
    return "\n".join(lines)


def fallback_sentence(fb: dict) -> str:
    """The one sentence for a default path that fell back: what could not answer, why (the
    reason's plain first clause, its figures left to the result file), what answered instead."""
    why = fb["reason"].split(" (relative_gap=")[0]
    if len(why) > 400:
        why = why[:400].rsplit(" ", 1)[0] + " ..."
    return (f"{_METHOD_NAMES.get(fb['requested'], fb['requested'])} could not determine X: {why}. "
            f"The answer starts from {_METHOD_NAMES.get(fb['used'], fb['used'])} instead.")


_METHOD_NAMES = {"new-mean": "The new mean", "kronecker": "Kronecker", "batch": "The Batch mean"}
_ROTATIONS = {"rotvec": "rotation vectors", "matrix": "rotation matrices",
              "quat-xyzw": "quaternions x, y, z, w", "quat-wxyz": "quaternions w, x, y, z"}
_UNITS = {"m": "metres", "mm": "millimetres"}


def _reading(side: dict) -> str:
    rot = side.get("rotation") or "?"
    if rot.startswith("euler-"):
        _, order, unit = rot.split("-")
        rot = f"Euler angles {order} in {'degrees' if unit == 'deg' else 'radians'}"
    return (f"{side.get('holds')} ({_ROTATIONS.get(rot, rot)}, "
            f"{_UNITS.get(side.get('units'), side.get('units'))})")


def _times(m) -> str:
    return f"{m:,.0f}" if m >= 10 else f"{m:.2g}"


def _wrapped(label: str, *sentences: str) -> list[str]:
    """`label` in the summary's first column, each sentence from a new line, wrapped at 100."""
    out = []
    for text in sentences:
        head = f"  {label:<12}  " if not out else " " * 16
        out += textwrap.wrap(text, 100, initial_indent=head, subsequent_indent=" " * 16,
                             break_on_hyphens=False)
    return out


def _convention_lines(assoc) -> list[str]:
    """How the pose files were read, in short sentences, each fact once: the setup and where it
    came from, what each file holds, how decisively the data chose what the config left open
    (pipeline.poses.conventions), then the check's other notes."""
    c = assoc.conventions
    if not c:
        return _wrapped("note", *assoc.notes) if assoc.notes else []
    src = c.get("setup_source") or "option"
    setup = (f"{c['setup']}, as the config says" if src == "option" else f"{c['setup']}, "
             f"inferred from the {src.replace('(given', '(assuming')}")
    # notes[0] is the check's own one-line summary, and the setup's note says what `setup` says.
    notes = [n for n in assoc.notes[1:] if not n.startswith(f"setup {c['setup']} inferred from")]
    direction = next((n for n in notes if n.startswith("camera direction: ")), None)
    camera = f"Camera poses: {_reading(c['camera'])}"
    if direction is not None:
        notes.remove(direction)
        why = direction[len("camera direction: "):].replace(f" as {c['camera']['holds']}", "")
        camera += f"; {why}"
    said = [f"Setup {setup}. Robot file: {_reading(c['robot'])}.", f"{camera}."]
    if c.get("ties"):
        said += [f"Undecided by the data: {t['text']}." for t in c["ties"]]
    else:
        # plain() stores an infinite margin (no alternative left open) as null.
        mr, mu = (inf if c.get(k) is None else float(c[k]) for k in ("margin_rotation", "margin_units"))
        rot = ("The config left no other reading of directions and rotations open" if mr == inf
               else f"Of the readings the config left open, the next best fits {_times(mr)} "
                    "times worse")
        units = ("the config fixed the units." if mu == inf else
                 f"the next-best units fit {_times(mu)} times worse.")
        said.append(f"{rot}; {units}")
    return _wrapped("conventions", *said, *(n[0].upper() + n[1:] for n in notes))


def warnings_of(run) -> list[str]:
    """Lines for stderr: contradicted options and a correspondence-free mean far from the pairwise
    solvers when those agree with one another (a fallback of the default path is the summary's
    note, said there once)."""
    # The convention check words its own "WARNING: ..."; one "WARNING:" on the line.
    out = [f"handeye: WARNING: {w.removeprefix('WARNING: ')}" for w in run.association.warnings]
    far = mean_disagreement(run.result)
    return out + ([far] if far else [])


def mean_disagreement(r: dict) -> str | None:
    """The warning for an unpolished new mean / Batch answer that lies far from the pairwise
    solvers while they agree with one another (seen on real pairs: ~95 mm)."""
    if r.get("method") not in ("new-mean", "batch") or "refined" in (r.get("solvers") or {}):
        return None
    t = [np.asarray(s["matrix"], float)[:3, 3] for m, s in (r.get("solvers") or {}).items()
         if s.get("matrix") is not None and m not in ("new-mean", "batch")]
    if len(t) < 2:
        return None
    centre = np.median(t, axis=0)
    among = 1000.0 * float(np.max(np.linalg.norm(np.asarray(t) - centre, axis=1)))
    off = 1000.0 * float(np.linalg.norm(np.asarray(r["transform"]["translation_m"]) - centre))
    if off > 10.0 and off > 3.0 * among:
        return (f"handeye: WARNING: {r['method']} lies {off:.1f} mm from the median of the {len(t)} "
                f"pairwise solvers, which agree within {among:.1f} mm; compare --method park")
    return None


def failed_line(row) -> str:
    """A batch row that did not pass, said as it comes in (the table at the end has them all)."""
    why = (f"failed (exit {row.exit_code}): {row.error}" if row.status == "failed"
           else f"verdict {row.status}")
    return f"handeye: config {row.index + 1} {row.name} ({row.config}) {why}"


def batch_text(rows, out_dir) -> str:
    """The batch table: one line per calibration (verdict, uncertainty, samples, the method that
    gave X, marked where the new mean fell back, the distance from the truth, the note or error),
    then the count."""
    w = max([len(r.name) for r in rows] + [4])
    methods = [("-" if r.method is None else r.method + (" (fallback)" if r.note else ""))
               for r in rows]
    mw = max([len(m) for m in methods] + [6])
    lines = [f"{'name':<{w}}  {'verdict':<10}  {'rot_deg':>8}  {'trans_mm':>9}  {'samples':>7}  "
             f"{'method':<{mw}}  {'vs truth':>16}  note"]
    for r, m in zip(rows, methods):
        truth = (f"{r.gt_rotation_deg:.3f}d {r.gt_translation_mm:.2f}mm"
                 if r.gt_rotation_deg is not None else "")
        rot = f"{r.rotation_deg:.3g}" if r.rotation_deg is not None else "-"
        tr = f"{r.translation_mm:.3g}" if r.translation_mm is not None else "-"
        lines.append(f"{r.name:<{w}}  {r.status:<10}  {rot:>8}  {tr:>9}  "
                     f"{str(r.samples_used or '-'):>7}  {m:<{mw}}  {truth:>16}  {r.error or r.note or ''}")
    n_bad = sum(not r.passed for r in rows)
    lines.append(f"{len(rows)} calibrations, {len(rows) - n_bad} passed, {n_bad} failed; summary: "
                 f"{out_dir / 'summary.json'}, {out_dir / 'summary.csv'}")
    return "\n".join(lines)
