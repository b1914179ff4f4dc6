"""`report.html`: one self-contained page a person reads, rebuilt from the result file alone.

Everything comes from `handeye.yaml` (its fixed keys, the self-describing blocks and `report_data`);
the thumbnails are the detector's (`thumbnails.json` beside the result, `report_data.thumbnails`:
made from the pixels detection decoded), else the photos are looked for beside the result
(`report_data.images_dir`) and shrunk, and where both are gone the detected corners are drawn on a
blank frame instead.  Plots
are PNGs drawn with OpenCV (thumbnails JPEG) embedded as base64, so the file can be mailed or archived.

Frames and units as in the result file: transforms `T_a_b` in metres, errors in mm and degrees,
reprojection in pixels.
"""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path

import numpy as np

from pipeline.core import se3
from pipeline.output.result import load_result, write_text_atomic

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1100px;
padding:1em 2em;color:#222;line-height:1.4}
h1{font-size:1.6em;margin-bottom:.2em} h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0;font-size:.92em} td,th{border:1px solid #ddd;padding:3px 8px;text-align:left}
th{background:#f4f4f4} td.num{text-align:right;font-variant-numeric:tabular-nums}
.verdict{display:inline-block;padding:.3em .8em;border-radius:4px;font-weight:bold;color:#fff}
.good{background:#2a8a3a}.usable{background:#c48a00}.unreliable{background:#b3261e}
.thumbs{display:flex;flex-wrap:wrap;gap:8px}.thumb{width:230px;font-size:.8em}
.thumb img{width:230px;border:1px solid #ccc}.dropped img{opacity:.55;border-color:#b3261e}
.dropped .cap{color:#b3261e} pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.85em}
img.plot{max-width:100%} .muted{color:#777}
"""


def _e(x) -> str:
    return html.escape("" if x is None else str(x))


def _fmt(v, digits=4) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return _e(v)
    if not np.isfinite(f):
        return "–"
    return f"{f:.{digits}g}"


def _img(src: str, alt: str, cls: str = "plot") -> str:
    return f'<img class="{cls}" alt="{_e(alt)}" src="{src}">'


def _table(head: list[str], rows: list[list], num_cols=()) -> str:
    out = ["<table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>"]
    for r in rows:
        cells = []
        for j, c in enumerate(r):
            cls = ' class="num"' if j in num_cols else ""
            cells.append(f"<td{cls}>{c}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


# ------------------------------------------------------------------------------------ thumbnails

def _find_images_dir(rd: dict, result_path: Path) -> Path | None:
    d = (rd or {}).get("images_dir") or {}
    for cand in (d.get("relative_to_result") and result_path.parent / d["relative_to_result"],
                 d.get("absolute")):
        if cand and Path(cand).is_dir():
            return Path(cand)
    return None


THUMB_WIDTH = 230


def _read_photo(path: Path):
    """The photo as 8-bit (grey stays one channel: decoding it as colour costs half again as
    much), or None when it cannot be read (not a file, too large, undecodable)."""
    from pipeline.images.detect import read_image   # first: it sets OpenCV's pixel limit

    import cv2

    # The detector's reader: no FIFO waited on, no header of 100000 x 100000 pixels decoded.
    img, _ = read_image(path)
    if img is None or img.size == 0:
        return None
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def _shrink(img: np.ndarray, width: int = THUMB_WIDTH):
    """(small BGR copy `width` wide, scale factor)."""
    import cv2

    h, w = img.shape[:2]
    s = width / float(w)
    small = cv2.resize(img, (width, max(1, int(round(h * s)))), interpolation=cv2.INTER_AREA)
    if small.ndim == 2:
        small = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    return small, s


def _load_thumbnails(rd: dict, result_path: Path) -> dict:
    """{image name: JPEG bytes} of the thumbnails the detector made (`report_data.thumbnails`,
    looked for beside the result first), or {} when there are none to be found."""
    import json

    d = (rd or {}).get("thumbnails") or {}
    for cand in (d.get("relative_to_result") and result_path.parent / d["relative_to_result"],
                 d.get("absolute")):
        if not cand or not Path(cand).is_file():
            continue
        try:
            doc = json.loads(Path(cand).read_text(encoding="utf-8"))
        except (OSError, ValueError, UnicodeError):
            continue
        if not isinstance(doc, dict) or int(doc.get("width_px") or 0) != THUMB_WIDTH:
            continue
        out = {}
        for name, b64 in (doc.get("images") or {}).items():
            try:
                out[str(name)] = base64.b64decode(str(b64).encode("ascii"), validate=True)
            except (ValueError, TypeError):
                continue
        return out
    return {}


def _from_jpeg(data: bytes | None, row: dict, width: int):
    """(BGR thumbnail, scale from full-resolution pixels) decoded from the detector's JPEG, or
    None when there is none, it does not decode, or it does not fit the row's image size."""
    import cv2

    size = row.get("image_size")
    if not data or not size or int(size[0]) <= 0:
        return None
    small = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if small is None or small.shape[1] != width:
        return None
    return small, width / float(size[0])


def _thumbnail(row: dict, folder: Path | None, width: int = THUMB_WIDTH,
               jpeg: bytes | None = None) -> str | None:
    """JPEG data URI of the photo with its detected corners, or corners on a blank frame.
    The picture is the detector's thumbnail `jpeg` where given, else the photo in `folder`."""
    import cv2

    small = _from_jpeg(jpeg, row, width)
    if small is None and folder is not None:
        img = _read_photo(folder / row["image"])
        if img is not None:
            small = _shrink(img, width)
    if small is None:
        size = row.get("image_size")
        if not size or min(int(size[0]), int(size[1])) <= 0:
            return None   # unreadable file of unknown size: the caption says why
        small = _shrink(np.full((int(size[1]), int(size[0]), 3), 235, np.uint8), width)
    small, s = small[0].copy(), small[1]
    corners = row.get("corners_px")
    if corners:
        colour = (40, 170, 40) if row.get("used") else (30, 30, 200)
        for u, v in np.asarray(corners, float) * s:
            cv2.circle(small, (int(round(u)), int(round(v))), 2, colour, -1, lineType=cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", small, [int(cv2.IMWRITE_JPEG_QUALITY), 80])
    if not ok:
        return None
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


# ------------------------------------------------------------------------------------ plots
# Drawn with OpenCV straight into PNGs: matplotlib's import and rendering cost seconds per report
# (longer than everything else a calibration run does after detection); these small line, bar and
# point plots need none of it.  Colours are BGR.

_BLUE, _RED, _GREEN, _BROWN, _GREY = (196, 114, 68), (30, 38, 179), (58, 138, 42), (0, 96, 127), (120, 120, 120)
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def _nice_ticks(lo: float, hi: float, k: int = 5) -> np.ndarray:
    if not np.isfinite(lo) or not np.isfinite(hi) or hi <= lo:
        return np.array([lo])
    raw = (hi - lo) / k
    mag = 10.0 ** np.floor(np.log10(raw))
    step = mag * min((m for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10)
    return np.arange(np.ceil(lo / step) * step, hi + 1e-9 * step, step)


def _tick_label(v: float) -> str:
    return f"{v:.4g}" if abs(v) >= 1e-12 else "0"


class _Plot:
    """One axes box on a white canvas, data coordinates mapped to pixels."""

    def __init__(self, w, h, xlim, ylim, title="", xlabel="", ylabel="", xticks=True, yflip=False):
        self.img = np.full((int(h), int(w), 3), 255, np.uint8)
        self.l, self.r, self.t, self.b = 58, int(w) - 12, 22 if title else 10, int(h) - (34 if xlabel else 22)
        x0, x1 = (float(xlim[0]), float(xlim[1]))
        y0, y1 = (float(ylim[0]), float(ylim[1]))
        self.xlim = (x0, x1 if x1 > x0 else x0 + 1.0)
        self.ylim = (y0, y1 if y1 > y0 else y0 + 1.0)
        self.yflip = yflip
        import cv2

        self.cv2 = cv2
        cv2.rectangle(self.img, (self.l, self.t), (self.r, self.b), (0, 0, 0), 1)
        if title:
            self.text(title, (self.l, 14), 0.4)
        if xlabel:
            self.text(xlabel, (self.l, int(h) - 6), 0.36)
        if ylabel:
            self.text(ylabel, (2, self.t - 4 if not title else self.t + 10), 0.33, _GREY)
        for v in _nice_ticks(*self.ylim):
            y = self.Y(v)
            cv2.line(self.img, (self.l - 3, y), (self.l, y), (0, 0, 0), 1)
            self.text(_tick_label(v), (4, y + 4), 0.33)
        if xticks:
            for v in _nice_ticks(*self.xlim):
                x = self.X(v)
                cv2.line(self.img, (x, self.b), (x, self.b + 3), (0, 0, 0), 1)
                self.text(_tick_label(v), (x - 8, self.b + 14), 0.33)

    def X(self, x):
        x0, x1 = self.xlim
        return int(round(self.l + (float(x) - x0) / (x1 - x0) * (self.r - self.l)))

    def Y(self, y):
        y0, y1 = self.ylim
        f = (float(y) - y0) / (y1 - y0)
        return int(round(self.t + f * (self.b - self.t) if self.yflip else self.b - f * (self.b - self.t)))

    def text(self, s, org, scale=0.38, colour=(0, 0, 0)):
        self.cv2.putText(self.img, str(s), (int(org[0]), int(org[1])), _FONT, scale, colour, 1,
                         self.cv2.LINE_AA)

    def bar(self, x0, x1, y, colour):
        self.cv2.rectangle(self.img, (self.X(x0), self.Y(max(y, self.ylim[0]))),
                           (max(self.X(x1) - 1, self.X(x0)), self.Y(max(self.ylim[0], 0.0))), colour, -1)

    def hline(self, y, colour=_RED):
        yy = self.Y(y)
        for x in range(self.l, self.r, 8):
            self.cv2.line(self.img, (x, yy), (min(x + 4, self.r), yy), colour, 1)

    def vline(self, x, colour=_RED, dashed=True):
        xx = self.X(x)
        step = 8 if dashed else self.b - self.t
        for y in range(self.t, self.b, step):
            self.cv2.line(self.img, (xx, y), (xx, min(y + (4 if dashed else step), self.b)), colour, 1)

    def polyline(self, xs, ys, colour, thick=1):
        pts = np.array([[self.X(x), self.Y(y)] for x, y in zip(xs, ys)], np.int32)
        if len(pts) > 1:
            self.cv2.polylines(self.img, [pts], False, colour, thick, self.cv2.LINE_AA)

    def points(self, xs, ys, colour, radius=1):
        for x, y in zip(xs, ys):
            self.cv2.circle(self.img, (self.X(x), self.Y(y)), radius, colour, -1)


def _png_of(img: np.ndarray) -> str:
    import cv2

    ok, buf = cv2.imencode(".png", img, [int(cv2.IMWRITE_PNG_COMPRESSION), 3])
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _plot_3d(res, rows) -> str | None:
    """An oblique orthographic view of the base frame: TCP frames, cameras, board poses."""
    import cv2

    T_r = [np.asarray(r["T_base_tcp"], float) for r in rows if r.get("used") and r.get("T_base_tcp")]
    T_c = [np.asarray(r["T_cam_board"], float) for r in rows if r.get("used") and r.get("T_cam_board")]
    if not T_r:
        return None
    T_r = np.asarray(T_r)
    X = res.X
    layers = []                    # (points (k,3), colour, marker)
    span = max(float(np.ptp(T_r[:, :3, 3], axis=0).max()), 0.05)
    L = 0.12 * span
    frames = [np.eye(4)] + list(T_r)
    if res.setup == "eye-in-hand":
        cams = T_r @ X
        layers.append((cams[:, :3, 3], (180, 0, 180), "camera (T_base_tcp X)"))
        if len(T_c) == len(T_r):
            B = cams @ np.asarray(T_c)
            layers.append((B[:, :3, 3], (180, 180, 0), "board (T_base_tcp X T_cam_board)"))
            frames.append(B[0])
    else:
        frames.append(X)
        layers.append((X[None, :3, 3], (180, 0, 180), "camera X = T_base_cam"))
        if len(T_c) == len(T_r):
            layers.append(((X @ np.asarray(T_c))[:, :3, 3], (180, 180, 0), "board (X T_cam_board)"))
    layers.insert(0, (T_r[:, :3, 3], (0, 0, 0), "TCP"))
    az, el = np.radians(-60.0), np.radians(25.0)
    Rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(el - np.pi / 2), -np.sin(el - np.pi / 2)],
                   [0, np.sin(el - np.pi / 2), np.cos(el - np.pi / 2)]])
    V = Rx @ Rz
    allp = np.vstack([l[0] for l in layers] + [np.zeros((1, 3))])
    q = allp @ V.T
    lo, hi = q[:, :2].min(axis=0) - L, q[:, :2].max(axis=0) + L
    W_px, H_px = 560, 440
    s = min((W_px - 40) / max(hi[0] - lo[0], 1e-6), (H_px - 80) / max(hi[1] - lo[1], 1e-6))
    img = np.full((H_px, W_px, 3), 255, np.uint8)

    def px(p):
        v = V @ p
        return (int(round(20 + (v[0] - lo[0]) * s)), int(round(H_px - 40 - (v[1] - lo[1]) * s)))

    for T in frames:
        o = T[:3, 3]
        for k, c in enumerate(((0, 0, 220), (0, 160, 0), (220, 0, 0))):
            cv2.line(img, px(o), px(o + L * T[:3, k]), c, 1, cv2.LINE_AA)
    cv2.putText(img, "base", px(np.zeros(3)), _FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (pts, colour, label) in enumerate(layers):
        for p in pts:
            cv2.circle(img, px(p), 3 if i else 2, colour, -1, cv2.LINE_AA)
        cv2.circle(img, (12, 30 + 14 * i), 3, colour, -1)
        cv2.putText(img, label, (20, 34 + 14 * i), _FONT, 0.36, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "robot base frame, oblique view: TCP poses (axes r,g,b = x,y,z) and the camera",
                (8, 14), _FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return _png_of(img)


def _plot_bars(names, values, ylabel, title, limit=None, color=_BLUE) -> str | None:
    v = np.array([np.nan if x is None else float(x) for x in values])
    if not np.any(np.isfinite(v)):
        return None
    w = int(max(450, 16 * len(v) + 90))
    top = float(np.nanmax(np.r_[v, [limit if limit is not None else 0.0]]))
    p = _Plot(w, 230, (-0.5, len(v) - 0.5), (min(0.0, float(np.nanmin(v))), top * 1.08 or 1.0),
              title=title, ylabel=ylabel, xticks=False)
    vv = np.nan_to_num(v)
    for i, y in enumerate(vv):
        p.bar(i - 0.4, i + 0.4, y, color)
    if limit is not None:
        p.hline(limit)
    if len(v) <= 60:   # image names under the bars, every one while they fit
        every = max(1, int(np.ceil(len(v) * 40 / max(p.r - p.l, 1))))
        for i in range(0, len(v), every):
            p.text(Path(str(names[i])).stem[-6:], (p.X(i) - 12, p.b + 14), 0.3)
    return _png_of(p.img)


def _plot_hist2(a, b, la, lb, title, marks=None) -> str | None:
    a = np.asarray([x for x in (a or []) if x is not None], float)
    b = np.asarray([x for x in (b or []) if x is not None], float)
    if a.size == 0 and b.size == 0:
        return None
    panels = []
    for i, (v, lab, m) in enumerate(zip((a, b), (la, lb), (marks or (None, None)))):
        v = v[np.isfinite(v)]
        if v.size:
            lo, hi = float(v.min()), float(v.max())
            if m is not None:
                hi = max(hi, float(m))
            if hi <= lo:
                hi = lo + 1e-9 + abs(lo) * 1e-3
            counts, edges = np.histogram(v, bins=min(30, max(5, v.size // 3)), range=(lo, hi))
        else:
            counts, edges = np.zeros(1), np.array([0.0, 1.0])
        p = _Plot(380, 210, (edges[0], edges[-1]), (0, max(1.0, counts.max() * 1.08)),
                  xlabel=lab + "  (bars: count)")
        for c, e0, e1 in zip(counts, edges[:-1], edges[1:]):
            p.bar(e0, e1, c, _BLUE)
        if m is not None and np.isfinite(float(m)):
            p.vline(float(m))
        panels.append(p.img)
    import cv2

    img = np.vstack([np.full((20, 760, 3), 255, np.uint8), np.hstack(panels)])
    cv2.putText(img, title, (8, 14), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return _png_of(img)


def _plot_coverage(rows, size) -> str | None:
    pts = [np.asarray(r["corners_px"], float) for r in rows if r.get("corners_px")]
    if not pts or not size:
        return None
    w = 420
    h = int(round(w * size[1] / size[0])) + 40
    p = _Plot(w + 60, h, (0, size[0]), (0, size[1]),
              title="corner coverage over all images (green used, red dropped)", yflip=True)
    for r in rows:
        if r.get("corners_px"):
            c = np.asarray(r["corners_px"], float)
            p.points(c[:, 0], c[:, 1], _GREEN if r.get("used") else _RED)
    return _png_of(p.img)


def _plot_times(rows, trace=None, offset_s=None) -> str | None:
    """Image times (green used, red dropped) over the robot's speed when the log was paired by time."""
    used = {r["image"]: r.get("used") for r in rows}
    if trace and trace.get("t_s"):
        ts = np.asarray(trace["t_s"], float)
        t0 = float(ts[0])
        ang = np.asarray(trace["angular_deg_s"], float)
        lin = 1000 * np.asarray(trace["linear_m_s"], float)
        p = _Plot(720, 250, (0, max(float(ts[-1] - t0), 1e-6)),
                  (0, max(float(np.nanmax(ang)) if ang.size else 1.0, 1e-6) * 1.05),
                  title="TCP angular speed [deg/s] (blue), linear speed scaled to fit (brown)",
                  xlabel=f"robot clock - {t0:.3f} s; images at t_cam + "
                         f"{offset_s if offset_s is not None else 0:g} s (green used, red dropped)")
        for name, t in zip(trace.get("images") or [], trace.get("image_t_robot_s") or []):
            if t is not None and np.isfinite(t):
                p.vline(t - t0, _GREEN if used.get(name) else _RED, dashed=False)
        p.polyline(ts - t0, ang, _BLUE)
        if lin.size and np.nanmax(lin) > 0:
            p.polyline(ts - t0, lin * (p.ylim[1] / np.nanmax(lin)), _BROWN)
            p.text(f"linear max {np.nanmax(lin):.3g} mm/s", (p.r - 170, p.t + 14), 0.35, _BROWN)
        return _png_of(p.img)
    t = [(r["image"], r["t_s"], r.get("used")) for r in rows if r.get("t_s") is not None]
    if not t:
        return None
    t0 = min(x[1] for x in t)
    t1 = max(x[1] for x in t)
    p = _Plot(640, 150, (0, max(t1 - t0, 1e-6)), (0, 1),
              xlabel=f"image time - {t0:.3f} s (green used, red dropped)")
    for name, ts_, u in t:
        p.vline(ts_ - t0, _GREEN if u else _RED, dashed=False)
    return _png_of(p.img)


# ------------------------------------------------------------------------------------ the page

def _polished(res) -> str:
    """', polished on the pose chains' where X is the chosen closed form refined (result method_detail)."""
    raw = getattr(res, "raw", None) or {}
    return ", polished on the pose chains" if raw.get("method_detail") else ""


def build_report(result_path: str | os.PathLike) -> str:
    """The HTML text of the report for a result file."""
    result_path = Path(result_path)
    res = load_result(result_path)
    rd = res.report_data or {}
    rows = rd.get("images") or []
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<title>handeye report: {_e(res.raw.get('calibration_name', res.name))}</title>"
             f"<style>{_CSS}</style></head><body>"]
    parts += _summary_section(res)
    parts += _solvers_section(res)
    parts += _residuals_section(res, rd, rows)
    parts += _uncertainty_section(res, rd)
    parts += _poses_section(res, rows)
    parts += _images_section(res, rd, rows, result_path)
    parts += _intrinsics_section(res, rows)
    parts += _time_section(res, rd, rows)
    parts += _inputs_section(res, result_path)
    parts.append("</body></html>")
    return "\n".join(parts)


def _shown(reason):
    """A reason as the report prints it: a {code, detail} mapping as "code: detail"; the display
    string the result already holds (or None) as it is."""
    if isinstance(reason, dict) and "code" in reason:
        detail = reason.get("detail")
        return f"{reason['code']}: {detail}" if detail else str(reason["code"])
    return reason


def _sample_counts(samples: dict) -> tuple:
    """(used, dropped, {code: count}) of the result's `samples` block.  The counts where the
    result gives them, else from the `dropped` list ({name, code, detail} per sample)."""
    dropped = samples.get("dropped")
    listed = dropped if isinstance(dropped, list) else []
    n_dropped = samples.get("count_dropped")
    if n_dropped is None and isinstance(dropped, list):
        n_dropped = len(dropped)
    reasons = samples.get("reasons")
    if not reasons and any(isinstance(x, dict) and x.get("code") for x in listed):
        reasons = {}
        for x in listed:
            if isinstance(x, dict) and x.get("code"):
                reasons[x["code"]] = reasons.get(x["code"], 0) + 1
        reasons = dict(sorted(reasons.items(), key=lambda kv: -kv[1]))
    return samples.get("count_used"), n_dropped, reasons or {}


def _summary_section(res) -> list[str]:
    d = res.raw
    v = res.verdict or {}
    level = v.get("level", "unknown")
    tr = d["transform"]
    u = res.uncertainty or {}
    parts = [f"<h1>Hand-eye calibration: {_e(d.get('calibration_name', ''))}</h1>"]
    parts.append(f"<p>{_e(res.setup)}, unknown <b>{_e(res.name)}</b>, method <b>{_e(res.method)}</b>{_e(_polished(res))}. "
                 f"<span class='muted'>{_e(d.get('created_utc'))}</span></p>")
    parts.append("<h2 id='summary'>Summary and verdict</h2>")
    parts.append(f"<p><span class='verdict {_e(level)}'>{_e(str(level).upper())}</span></p>")
    if v.get("reasons"):
        parts.append("<ul>" + "".join(f"<li>{_e(r)}</li>" for r in v["reasons"]) + "</ul>")
    if v.get("checks"):
        parts.append(_table(["check", "level", "figures"],
                            [[_e(c["check"]), _e(c["level"]), _e(c["text"])] for c in v["checks"]]))
    fb = d.get("method_fallback")
    if fb:
        parts.append(f"<p><b>Method fallback:</b> {_e(fb.get('requested'))} could not determine X "
                     f"({_e(fb.get('reason'))}); the answer is {_e(fb.get('used'))}'s.</p>")
    parts.append(f"<p>{_e(d.get('meaning'))}</p>")
    M = np.asarray(tr["matrix"])
    parts.append("<pre>" + _e(f"{res.name} =\n" + "\n".join(
        "  [" + ", ".join(f"{x:+.6f}" for x in row) + "]" for row in M)) + "</pre>")
    parts.append(_table(["form", "value"], [
        ["translation_m", _e(", ".join(f"{x:.6f}" for x in tr["translation_m"]))],
        ["quat_xyzw", _e(", ".join(f"{x:.6f}" for x in tr["quat_xyzw"]))],
        ["rotvec_rad", _e(", ".join(f"{x:.6f}" for x in tr["rotvec_rad"]))],
        ["ur_pose", _e(tr["ur_pose"])],
        [f"inverse {_e((d.get('inverse') or {}).get('name'))} ur_pose",
         _e((d.get("inverse") or {}).get("ur_pose"))],
        ["uncertainty", _e(f"{_fmt(u.get('rotation_deg'))} deg, {_fmt(u.get('translation_mm'))} mm")],
        ["uncertainty method", _e(u.get("method"))],
        ["time_offset_s", _fmt(res.time_offset_s)],
        ["working distance", _e(f"{_fmt(d.get('working_distance_m'))} m")],
    ]))
    gt = d.get("ground_truth")
    if gt:
        parts.append(f"<p><b>Against the {_e(gt.get('kind', 'ground truth'))}</b> ({_e(gt.get('path'))}): "
                     f"{_fmt(gt['rotation_deg'])} deg, {_fmt(gt['translation_mm'])} mm; covered by the "
                     f"stated uncertainty: {_fmt(gt.get('covered_by_uncertainty'))}.</p>")
    return parts


def _solvers_section(res) -> list[str]:
    d = res.raw
    gt = d.get("ground_truth")
    parts = ["<h2 id='solvers'>Solver consensus</h2>"]
    srows = []
    fails = []
    for m, T in res.answers.items():
        dist = res.distances.get(m) or {}
        if T is None:
            fails.append([_e(m), _e(dist.get("error", "failed"))])
            continue
        row = [("<b>" + _e(m) + "</b>") if m == res.method else _e(m),
               _fmt(dist.get("rotation_deg")), _fmt(dist.get("translation_mm")),
               "<span style='white-space:nowrap'>" + _e(", ".join(f"{x:+.5f}" for x in T[:3, 3]))
               + "</span>"]
        if gt:
            Tg = np.asarray(gt["matrix"])
            row += [_fmt(se3.rotation_error_deg(Tg, T)), _fmt(se3.translation_error_mm(Tg, T))]
        srows.append(row)
    ref = d.get("refinement")
    if ref:
        Tr = np.asarray(ref["matrix"])
        row = [_e("reprojection refinement"), _fmt(ref.get("rotation_deg_from_chosen")),
               _fmt(ref.get("translation_mm_from_chosen")),
               "<span style='white-space:nowrap'>" + _e(", ".join(f"{x:+.5f}" for x in Tr[:3, 3]))
               + "</span>"]
        if gt:
            row += [_fmt(gt.get("refined_rotation_deg")), _fmt(gt.get("refined_translation_mm"))]
        srows.append(row)
    head = ["method", "rotation from chosen [deg]", "translation from chosen [mm]", "translation_m"]
    if gt:
        head += ["vs truth [deg]", "vs truth [mm]"]
    parts.append(_table(head, srows, num_cols=(1, 2, 4, 5)))
    if fails:
        parts.append("<p>Solvers that gave no answer:</p>" + _table(["method", "why"], fails))
    if ref:
        parts.append(f"<p>{_e(ref.get('what'))}: RMS {_fmt(ref.get('rms_before_px'))} px before, "
                     f"{_fmt(ref.get('rms_after_px'))} px after.</p>")
    return parts


def _residuals_section(res, rd: dict, rows: list) -> list[str]:
    parts = ["<h2 id='residuals'>Residuals</h2>"]
    resid = res.residuals or {}

    def stats_row(label, st):
        st = st or {}
        return [_e(label), _fmt(st.get("rms")), _fmt(st.get("median")), _fmt(st.get("max")),
                _fmt(st.get("count"))]

    bc = resid.get("board_constancy") or {}
    parts.append(_table(["residual", "rms", "median", "max", "count"], [
        stats_row("AX = XB rotation [deg]", resid.get("axxb_rotation_deg")),
        stats_row("AX = XB translation [mm]", resid.get("axxb_translation_mm")),
        stats_row(f"{bc.get('name', 'board')} constancy rotation [deg]", bc.get("rotation_deg")),
        stats_row(f"{bc.get('name', 'board')} constancy translation [mm]", bc.get("translation_mm")),
        stats_row("reprojection through the chain [px]", resid.get("reprojection_px")),
    ], num_cols=(1, 2, 3, 4)))
    h = _plot_hist2(rd.get("residual_rot_deg"), rd.get("residual_trans_mm"), "rotation [deg]",
                    "translation [mm]", "AX = XB residual per motion")
    if h:
        parts.append(_img(h, "AX=XB residuals"))
    used_rows = [r for r in rows if r.get("used")]
    b = _plot_bars([r["image"] for r in used_rows], [r.get("chain_rms_px") for r in used_rows],
                   "RMS [px]", "board corners reprojected through robot pose, X and the board pose")
    if b:
        parts.append(_img(b, "chain reprojection per image"))
    b = _plot_bars([r["image"] for r in used_rows], [r.get("board_trans_mm") for r in used_rows],
                   "[mm]", f"{bc.get('name', 'board')}: distance of each image's board pose from the mean",
                   color=_BROWN)
    if b:
        parts.append(_img(b, "board constancy per image"))
    return parts


def _uncertainty_section(res, rd: dict) -> list[str]:
    u = res.uncertainty or {}
    parts = ["<h2 id='uncertainty'>Uncertainty and influence</h2>"]
    shared = ("Errors common to every image other than the intrinsics (robot kinematics, board "
              "print scale) are not in these figures." if u.get("also_drawn") else
              "Sample noise only: errors common to every image (intrinsics, robot kinematics) are "
              "not in these figures.")
    parts.append(f"<p>{_e(u.get('method'))}. Count {_fmt(u.get('count'))}, failed re-solves "
                 f"{_fmt(u.get('failed'))}, seed {_fmt(u.get('seed'))}. {shared}</p>")
    h = _plot_hist2(rd.get("bootstrap_rotation_deg"), rd.get("bootstrap_translation_mm"),
                    "rotation deviation [deg]", "translation deviation [mm]",
                    "bootstrap: deviation of re-solved X from the chosen one (dashed: stated figure)",
                    marks=(u.get("rotation_deg"), u.get("translation_mm")))
    if h:
        parts.append(_img(h, "bootstrap histograms"))
    inf = res.raw.get("influence") or []
    if inf:
        top = sorted(inf, key=lambda r: -(r.get("translation_mm") or 0))[:10]
        parts.append("<p>Leave-one-out: the images that move X most when left out.</p>")
        parts.append(_table(["image", "rotation shift [deg]", "translation shift [mm]"],
                            [[_e(r["image"]), _fmt(r.get("rotation_deg")), _fmt(r.get("translation_mm"))]
                             for r in top], num_cols=(1, 2)))
    return parts


def _poses_section(res, rows: list) -> list[str]:
    p3 = _plot_3d(res, rows)
    return ["<h2 id='poses'>Camera and robot poses</h2>",
            _img(p3, "3D view of poses") if p3 else "<p class='muted'>no poses to draw</p>"]


def _images_section(res, rd: dict, rows: list, result_path: Path) -> list[str]:
    parts = ["<h2 id='images'>Images</h2>"]
    used, dropped, reasons = _sample_counts(res.raw.get("samples") or {})
    parts.append(f"<p>{_fmt(used)} used, {_fmt(dropped)} "
                 f"dropped" + (": " + _e(", ".join(f"{k} {n}" for k, n in reasons.items()))
                               if reasons else "") + ".</p>")
    folder = _find_images_dir(rd, result_path)
    made = _load_thumbnails(rd, result_path)
    if rows and rd.get("images_dir") and folder is None and not all(r["image"] in made for r in rows):
        parts.append("<p class='muted'>The photos are not beside the result any more: detected "
                     "corners are drawn on blank frames.</p>")
    thumbs = []
    for r, src in zip(rows, _thumbnails(rows, folder, made)):
        cap = (f"{_e(r['image'])}<br>" + ("used" if r.get("used") else f"dropped: {_e(_shown(r.get('reason')))}")
               + (f"<br>PnP {_fmt(r.get('rms_px'), 3)} px, chain {_fmt(r.get('chain_rms_px'), 3)} px"
                  if r.get("used") else ""))
        cls = "thumb" if r.get("used") else "thumb dropped"
        thumbs.append(f"<div class='{cls}'>" + (_img(src, r["image"], "") if src else "")
                      + f"<div class='cap'>{cap}</div></div>")
    if thumbs:
        parts.append("<div class='thumbs'>" + "\n".join(thumbs) + "</div>")
    parts.append(_table(["image", "status", "PnP RMS [px]", "chain RMS [px]", "board [mm]", "t_s"],
                        [[_e(r["image"]), "used" if r.get("used") else _e(f"dropped: {_shown(r.get('reason'))}"),
                          _fmt(r.get("rms_px")), _fmt(r.get("chain_rms_px")),
                          _fmt(r.get("board_trans_mm")), _fmt(r.get("t_s"), 12)] for r in rows],
                        num_cols=(2, 3, 4, 5)))
    return parts


def _thumbnails(rows: list, folder: Path | None, made: dict) -> list:
    """One data URI (or None) per row, in order."""
    if all(r["image"] in made for r in rows):
        # The detector's thumbnails: small decodes, no pool needed.
        return [_thumbnail(r, folder, jpeg=made[r["image"]]) for r in rows]
    # Decoding the photos is most of the report's time; OpenCV releases the GIL, so threads share it.
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max(1, min(4, os.cpu_count() or 1))) as ex:
        return list(ex.map(lambda r: _thumbnail(r, folder, jpeg=made.get(r["image"]))
                           if (r.get("image_size") or folder or r["image"] in made)
                           else None, rows))


def _intrinsics_section(res, rows: list) -> list[str]:
    intr = res.intrinsics
    parts = ["<h2 id='intrinsics'>Intrinsics</h2>"]
    if not intr:
        parts.append("<p class='muted'>No images: pose pairs only.</p>")
        return parts
    parts.append(_table(["fx", "fy", "cx", "cy", "dist", "size", "model", "RMS [px]", "coverage", "source"], [[
        _fmt(intr.get("fx"), 7), _fmt(intr.get("fy"), 7), _fmt(intr.get("cx"), 7), _fmt(intr.get("cy"), 7),
        _e(", ".join(f"{x:.4g}" for x in intr.get("dist") or [])),
        _e(f"{intr.get('width')}x{intr.get('height')}"), _e(intr.get("model")),
        _fmt(intr.get("rms_px")), _fmt(intr.get("coverage")), _e(intr.get("source"))]]))
    pv = intr.get("per_view_rms_px") or {}
    if pv:
        b = _plot_bars(list(pv), list(pv.values()), "RMS [px]", "intrinsics: per-view reprojection RMS")
        if b:
            parts.append(_img(b, "per-view RMS"))
    if intr.get("rejected"):
        parts.append(_table(["view left out of intrinsics", "reason"],
                            [[_e(k), _e(_shown(x))] for k, x in intr["rejected"].items()]))
    size = (intr.get("width"), intr.get("height"))
    c = _plot_coverage(rows, size if all(size) else None)
    if c:
        parts.append(_img(c, "corner coverage"))
    return parts


def _time_section(res, rd: dict, rows: list) -> list[str]:
    d = res.raw
    parts = ["<h2 id='time'>Pairing and time alignment</h2>"]
    pairing = d.get("pairing") or {}
    prow = []
    for k, x in pairing.items():
        if k in ("robot_form", "dropped"):
            continue
        if isinstance(x, dict):
            x = x.get("message") or ", ".join(f"{a}={_fmt(b) if not isinstance(b, (list, dict)) else b}"
                                              for a, b in x.items())
        prow.append([_e(k), _e(x)])
    parts.append(_table(["key", "value"], prow))
    parts.append(f"<p>time_offset_s = {_fmt(res.time_offset_s)} "
                 f"({_e(d.get('time_offset_meaning'))}).</p>")
    pt = _plot_times(rows, rd.get("speed_trace"), res.time_offset_s)
    if pt:
        parts.append(_img(pt, "image times"))
    return parts


def _inputs_section(res, result_path: Path) -> list[str]:
    d = res.raw
    parts = ["<h2 id='inputs'>Inputs</h2>"]
    irows = []
    for role, item in (res.inputs or {}).items():
        if isinstance(item, dict):
            sha = item.get("sha256")
            sha_txt = (f"{len(sha)} files" if isinstance(sha, dict) else _e(sha))
            irows.append([_e(role), _e(item.get("path")), sha_txt])
        else:
            irows.append([_e(role), "", _e(item)])
    parts.append(_table(["input", "path", "sha256"], irows))
    if res.board:
        parts.append("<p>Board: " + _e(", ".join(f"{k}={x}" for k, x in res.board.items())) + "</p>")
    sw = d.get("software") or {}
    parts.append("<p class='muted'>Software: " + _e(", ".join(f"{k} {x}" for k, x in sw.items()))
                 + f". Result file: {_e(result_path.name)}.</p>")
    return parts


def write_report(result_path: str | os.PathLike, out_path: str | os.PathLike | None = None) -> Path:
    """Build the report of `result_path` into `out_path` (default: report.html beside it)."""
    result_path = Path(result_path)
    out = Path(out_path) if out_path is not None else result_path.with_name("report.html")
    return write_text_atomic(out, build_report(result_path))
