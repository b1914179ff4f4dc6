"""The report's plots, drawn by hand as inline SVG: crisp at any zoom, no plotting library to import,
nothing fetched (the page stays one offline file).

Every plot has labelled axes with units and ticks; margins are sized from the labels they hold
(text width estimated at `CHAR_W` of the font size), so no tick or name is cut at the edge.  Colours
follow the report's: blue data, red limits and dropped samples, green used samples, brown a
second series.  Functions return SVG text, or None when there is nothing to draw.
"""

from __future__ import annotations

import html

import numpy as np

from pipeline.core.setup import Setup

BLUE, RED, GREEN, BROWN, GREY, BLACK = "#4472c4", "#b3261e", "#2a8a3a", "#7f6000", "#777", "#222"
AXIS_COLOURS = ("#d62728", "#2ca02c", "#1f5fd6")      # x, y, z
FONT = 12
CHAR_W = 0.62


def _esc(s) -> str:
    return html.escape(str(s), quote=True)


def text_width(s, size: float = FONT) -> float:
    return len(str(s)) * size * CHAR_W


def nice_ticks(lo: float, hi: float, k: int = 5) -> np.ndarray:
    if not np.isfinite(lo) or not np.isfinite(hi) or hi <= lo:
        return np.array([lo])
    raw = (hi - lo) / k
    mag = 10.0 ** np.floor(np.log10(raw))
    step = mag * min((m for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10)
    return np.arange(np.ceil(lo / step - 1e-9) * step, hi + 1e-9 * step, step)


def tick_label(v: float) -> str:
    return f"{v:.4g}" if abs(v) >= 1e-12 else "0"


class Canvas:
    """SVG elements in user units (pixels at 100 %)."""

    def __init__(self, w: float, h: float, label: str):
        self.w, self.h, self.label, self.parts = float(w), float(h), label, []

    def text(self, x, y, s, size=FONT, anchor="start", colour=BLACK, rotate=None, weight=None):
        rot = f' transform="rotate({rotate:.1f} {x:.1f} {y:.1f})"' if rotate else ""
        wt = f' font-weight="{weight}"' if weight else ""
        self.parts.append(f'<text x="{x:.1f}" y="{y:.1f}" font-size="{size}" text-anchor="{anchor}" '
                          f'fill="{colour}"{wt}{rot}>{_esc(s)}</text>')

    def line(self, x0, y0, x1, y1, colour=BLACK, width=1.0, dash=None):
        d = f' stroke-dasharray="{dash}"' if dash else ""
        self.parts.append(f'<line x1="{x0:.1f}" y1="{y0:.1f}" x2="{x1:.1f}" y2="{y1:.1f}" '
                          f'stroke="{colour}" stroke-width="{width}"{d}/>')

    def rect(self, x, y, w, h, fill="none", stroke=None, opacity=None):
        s = f' stroke="{stroke}"' if stroke else ""
        o = f' fill-opacity="{opacity}"' if opacity is not None else ""
        self.parts.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{max(w, 0):.1f}" '
                          f'height="{max(h, 0):.1f}" fill="{fill}"{s}{o}/>')

    def circle(self, x, y, r, fill, title=None):
        t = f"<title>{_esc(title)}</title>" if title else ""
        self.parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="{r}" fill="{fill}">{t}</circle>')

    def polyline(self, pts, colour, width=1.2, fill="none"):
        p = " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)
        self.parts.append(f'<polyline points="{p}" fill="{fill}" stroke="{colour}" '
                          f'stroke-width="{width}"/>')

    def render(self) -> str:
        return (f'<svg class="plot" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {self.w:.0f} '
                f'{self.h:.0f}" width="{self.w:.0f}" height="{self.h:.0f}" role="img" '
                f'aria-label="{_esc(self.label)}" font-family="system-ui,-apple-system,Segoe UI,'
                f'Roboto,sans-serif">' + "".join(self.parts) + "</svg>")


class Axes:
    """A plot box with ticks and labels; data coordinates mapped to the box."""

    def __init__(self, c: Canvas, box, xlim, ylim, xlabel="", ylabel="", xticks=True, yflip=False):
        self.c, (self.l, self.t, self.r, self.b) = c, box
        self.xlim = (float(xlim[0]), float(xlim[1]) if xlim[1] > xlim[0] else float(xlim[0]) + 1.0)
        self.ylim = (float(ylim[0]), float(ylim[1]) if ylim[1] > ylim[0] else float(ylim[0]) + 1.0)
        self.yflip = yflip
        c.rect(self.l, self.t, self.r - self.l, self.b - self.t, stroke=BLACK)
        for v in nice_ticks(*self.ylim):
            y = self.Y(v)
            c.line(self.l - 4, y, self.l, y)
            c.line(self.l, y, self.r, y, "#e6e6e6")
            c.text(self.l - 6, y + 4, tick_label(v), anchor="end")
        if xticks:
            for v in nice_ticks(*self.xlim):
                x = self.X(v)
                c.line(x, self.b, x, self.b + 4)
                c.text(x, self.b + 17, tick_label(v), anchor="middle")
        if xlabel:
            c.text((self.l + self.r) / 2, c.h - 6, xlabel, anchor="middle")
        if ylabel:
            c.text(14, (self.t + self.b) / 2, ylabel, anchor="middle", rotate=-90)

    def X(self, x):
        x0, x1 = self.xlim
        return self.l + (float(x) - x0) / (x1 - x0) * (self.r - self.l)

    def Y(self, y):
        y0, y1 = self.ylim
        f = (float(y) - y0) / (y1 - y0)
        return self.t + f * (self.b - self.t) if self.yflip else self.b - f * (self.b - self.t)


def _left_margin(ylim) -> float:
    return 30 + max(text_width(tick_label(v)) for v in nice_ticks(*ylim)) + 8


def _right_margin(xlim) -> float:
    return max(12.0, text_width(tick_label(nice_ticks(*xlim)[-1])) / 2 + 6)


# ------------------------------------------------------------------------------------ the plots

def bars(names, values, ylabel: str, title: str, limit=None, limit_label="", colour=BLUE,
         width: int = 1000) -> str | None:
    """One bar per sample, every name written out under its bar (rotated), every k-th where many."""
    v = np.array([np.nan if x is None else float(x) for x in values])
    if not np.any(np.isfinite(v)):
        return None
    names = [str(n) for n in names]
    top = float(np.nanmax(np.r_[v, [limit if limit is not None else 0.0]])) * 1.1 or 1.0
    ylim = (min(0.0, float(np.nanmin(v))), top)
    every = max(1, int(np.ceil(len(v) / 60)))
    shown = names[::every]
    name_h = max((text_width(n, 11) for n in shown), default=0) * 0.71 + 16
    left = max(_left_margin(ylim), text_width(shown[0], 11) * 0.71 + 4 if shown else 0)
    h = 230 + name_h
    c = Canvas(width, h, title)
    c.text(left, 15, title, weight="600")
    ax = Axes(c, (left, 26, width - 14, 226), (-0.5, len(v) - 0.5), ylim, ylabel=ylabel, xticks=False)
    bw = (ax.r - ax.l) / max(len(v), 1)
    for i, y in enumerate(np.nan_to_num(v)):
        y0, y1 = ax.Y(max(ylim[0], 0.0)), ax.Y(y)
        c.rect(ax.X(i) - 0.4 * bw, min(y0, y1), 0.8 * bw, abs(y0 - y1), fill=colour)
    for i in range(0, len(v), every):
        x = ax.X(i)
        c.text(x + 3, ax.b + 10, names[i], size=11, anchor="end", rotate=-45)
    if limit is not None:
        y = ax.Y(limit)
        c.line(ax.l, y, ax.r, y, RED, 1.2, "6 4")
        c.text(ax.r, ax.t - 5, f"dashed: {limit_label or 'limit'} {tick_label(limit)}", anchor="end",
               colour=RED, size=11)
    return c.render()


def histogram(values, xlabel: str, title: str, mark=None, mark_label="", width: int = 480) -> str | None:
    v = np.asarray([x for x in (values or []) if x is not None], float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    lo, hi = float(v.min()), float(v.max())
    if mark is not None and np.isfinite(float(mark)):
        hi = max(hi, float(mark))
    lo = min(lo, 0.0) if lo >= 0 and lo < 0.25 * hi else lo
    if hi <= lo:
        hi = lo + 1e-9 + abs(lo) * 1e-3
    counts, edges = np.histogram(v, bins=min(30, max(5, v.size // 4)), range=(lo, hi))
    ylim = (0, max(1.0, counts.max() * 1.15))
    xlim = (edges[0], edges[-1])
    left, right = _left_margin(ylim), _right_margin(xlim)
    c = Canvas(width, 260, title)
    c.text(left, 15, title, weight="600")
    ax = Axes(c, (left, 26, width - right, 210), xlim, ylim, xlabel=xlabel, ylabel="count")
    for n, e0, e1 in zip(counts, edges[:-1], edges[1:]):
        c.rect(ax.X(e0) + 0.5, ax.Y(n), max(ax.X(e1) - ax.X(e0) - 1, 0.5), ax.b - ax.Y(n), fill=BLUE)
    if mark is not None and np.isfinite(float(mark)):
        x = ax.X(float(mark))
        c.line(x, ax.t, x, ax.b, RED, 1.5, "6 4")
        label = mark_label or tick_label(float(mark))
        anchor = "end" if x > (ax.l + ax.r) / 2 else "start"
        c.text(x + (-5 if anchor == "end" else 5), ax.t + 14, label, anchor=anchor, colour=RED)
    return c.render()


def coverage(rows, size) -> str | None:
    pts = [r for r in rows if r.get("corners_px")]
    if not pts or not size:
        return None
    w_img, h_img = float(size[0]), float(size[1])
    pw = 520
    ph = pw * h_img / w_img
    left = _left_margin((0, h_img))
    c = Canvas(left + pw + _right_margin((0, w_img)), ph + 80, "corner coverage")
    c.text(left, 15, "Board corners over all images, in image pixels (green used, red dropped)",
           weight="600")
    ax = Axes(c, (left, 26, left + pw, 26 + ph), (0, w_img), (0, h_img), xlabel="u [px]",
              ylabel="v [px]", yflip=True)
    for r in pts:
        colour = GREEN if r.get("used") else RED
        for u, vv in np.asarray(r["corners_px"], float)[::2]:
            c.circle(ax.X(u), ax.Y(vv), 1.3, colour)
    return c.render()


def times(rows, trace=None, offset_s=None) -> str | None:
    """Image times (green used, red dropped), over the robot's speed when paired by time."""
    used = {r["image"]: r.get("used") for r in rows}
    if trace and trace.get("t_s"):
        ts = np.asarray(trace["t_s"], float)
        t0 = float(ts[0])
        ang = np.asarray(trace["angular_deg_s"], float)
        marks = [(t - t0, used.get(n)) for n, t in zip(trace.get("images") or [],
                                                        trace.get("image_t_robot_s") or [])
                 if t is not None and np.isfinite(t)]
        return _time_plot(ts - t0, ang, marks, f"robot clock - {t0:.3f} s [s]; images at t_cam + "
                          f"{offset_s if offset_s is not None else 0:g} s",
                          "TCP angular speed [deg/s] and image times (green used, red dropped)")
    t = [(r["t_s"], r.get("used")) for r in rows if r.get("t_s") is not None]
    if not t:
        return None
    t0 = min(x[0] for x in t)
    return _time_plot(None, None, [(a - t0, u) for a, u in t], f"image time - {t0:.3f} s [s]",
                      "Image times (green used, red dropped)")


def _time_plot(ts, ang, marks, xlabel, title) -> str:
    t_end = max(([float(ts[-1])] if ts is not None else []) + [m[0] for m in marks] + [1e-6])
    ylim = (0, max(float(np.nanmax(ang)) if ang is not None and ang.size else 1.0, 1e-6) * 1.05)
    left, right = _left_margin(ylim), _right_margin((0, t_end))
    c = Canvas(1000, 250, title)
    c.text(left, 15, title, weight="600")
    ax = Axes(c, (left, 26, 1000 - right, 200), (0, t_end), ylim, xlabel=xlabel,
              ylabel="deg/s" if ang is not None else "")
    for t, u in marks:
        x = ax.X(t)
        c.line(x, ax.t, x, ax.b, GREEN if u else RED, 1.0)
    if ts is not None:
        c.polyline([(ax.X(a), ax.Y(b)) for a, b in zip(ts, ang)], BLUE)
    return c.render()


# ------------------------------------------------------------------------------------ the rig

def rig_geometry(setup: Setup | str, P, C, X) -> dict:
    """Frames to draw, in the robot base frame (metres): base, TCPs, cameras, boards."""
    P = np.asarray(P, float)
    X = np.asarray(X, float)
    out = {"tcp": P}
    C = None if C is None or len(C) != len(P) else np.asarray(C, float)
    if Setup.parse(setup) is Setup.EYE_IN_HAND:
        out["camera"] = P @ X
        if C is not None:
            out["board"] = (P @ X @ C)[:1]
    else:
        out["camera"] = X[None]
        if C is not None:
            out["board"] = X @ C
    pts = np.vstack([np.zeros((1, 3))] + [v[:, :3, 3] for v in out.values()])
    out["span"] = max(float(np.ptp(pts, axis=0).max()), 0.05)
    out["points"] = pts
    return out


def _view(az_deg=-55.0, el_deg=28.0) -> np.ndarray:
    az, el = np.radians(az_deg), np.radians(el_deg)
    right = np.array([np.cos(az), np.sin(az), 0.0])
    up = np.array([-np.sin(az) * np.sin(el), np.cos(az) * np.sin(el), np.cos(el)])
    return np.vstack([right, up])


def _triad(c, proj, T, L, width, label=None, letters=False, above=False, names=True):
    o = proj(T[:3, 3])
    for k in range(3):
        e = proj(T[:3, 3] + L * T[:3, k])
        c.line(o[0], o[1], e[0], e[1], AXIS_COLOURS[k], width)
        if letters:
            c.text(e[0] + 3, e[1] - 2, "xyz"[k], size=11, colour=AXIS_COLOURS[k], weight="600")
    if label and names:
        fits = o[0] + 6 + text_width(label, 11) <= c.w - 4
        c.text(o[0] + 6 if fits else o[0] - 6, o[1] - 8 if above else o[1] + 14, label, size=11,
               weight="600", anchor="start" if fits else "end")


def rig_oblique(setup: Setup | str, P, C, X, frames: dict, width: int = 500, height: int = 430) -> str:
    """An oblique view of the rig in the base frame, with a floor grid and a scale bar."""
    g = rig_geometry(setup, P, C, X)
    V = _view()
    L = 0.12 * g["span"]
    q = g["points"] @ V.T
    grid_step = float(nice_ticks(0, g["span"], 4)[1]) if g["span"] > 0 else 0.1
    lo_xy = np.floor(g["points"][:, :2].min(axis=0) / grid_step) * grid_step
    hi_xy = np.ceil(g["points"][:, :2].max(axis=0) / grid_step) * grid_step
    z0 = min(0.0, float(g["points"][:, 2].min()))
    corners = np.array([[x, y, z0] for x in (lo_xy[0], hi_xy[0]) for y in (lo_xy[1], hi_xy[1])])
    q = np.vstack([q, corners @ V.T])
    lo, hi = q.min(axis=0) - L, q.max(axis=0) + L
    s = min((width - 30) / (hi[0] - lo[0]), (height - 110) / (hi[1] - lo[1]))

    def proj(p):
        v = V @ np.asarray(p, float)
        return 15 + (v[0] - lo[0]) * s, height - 40 - (v[1] - lo[1]) * s

    c = Canvas(width, height, "3D view of the rig")
    c.text(8, 15, "Oblique view, robot base frame", weight="600")
    for x in np.arange(lo_xy[0], hi_xy[0] + grid_step / 2, grid_step):
        a, b = proj([x, lo_xy[1], z0]), proj([x, hi_xy[1], z0])
        c.line(a[0], a[1], b[0], b[1], "#e3e3e3")
    for y in np.arange(lo_xy[1], hi_xy[1] + grid_step / 2, grid_step):
        a, b = proj([lo_xy[0], y, z0]), proj([hi_xy[0], y, z0])
        c.line(a[0], a[1], b[0], b[1], "#e3e3e3")
    _rig_frames(c, proj, g, setup, frames, L)
    c.text(8, 32, f"floor grid {tick_label(grid_step)} m at z = {tick_label(z0)} m; axes x y z in "
           "red, green, blue", size=11, colour=GREY)
    bar = grid_step
    a, b = proj([0, 0, 0]), proj([bar, 0, 0])
    px_len = float(np.hypot(b[0] - a[0], b[1] - a[1]))
    c.line(width - 20 - px_len, height - 14, width - 20, height - 14, BLACK, 2)
    c.text(width - 8, height - 20, f"{tick_label(bar)} m (along base x)", size=11, anchor="end")
    return c.render()


def _rig_frames(c, proj, g, setup, frames, L, legend=True, names=True):
    eih = Setup.parse(setup) is Setup.EYE_IN_HAND
    for T in g["tcp"]:
        _triad(c, proj, T, 0.45 * L, 0.8)
        o = proj(T[:3, 3])
        c.circle(o[0], o[1], 1.8, BLACK)
    for T in g["camera"]:
        o = proj(T[:3, 3])
        c.circle(o[0], o[1], 2.6, "#a0a")
    if eih:
        a, b = proj(g["tcp"][0][:3, 3]), proj(g["camera"][0][:3, 3])
        c.line(a[0], a[1], b[0], b[1], "#a0a", 1.2, "3 2")
        _triad(c, proj, g["camera"][0], 0.8 * L, 1.8, frames.get("camera", "camera"), names=names)
        _triad(c, proj, g["tcp"][0], 0.8 * L, 1.8, frames.get("tool", "tcp"), above=True,
               names=names)
        for T in g.get("board", []):
            _triad(c, proj, T, L, 1.8, "board (mean T_base_board)", names=names)
    else:
        _triad(c, proj, g["camera"][0], 1.2 * L, 2.2, frames.get("camera", "camera") + " (X)", True,
               names=names)
        for T in g.get("board", []):
            o = proj(T[:3, 3])
            c.circle(o[0], o[1], 2.2, "#b8860b")
    _triad(c, proj, np.eye(4), 1.4 * L, 2.4, frames.get("base", "base"), True)
    y = 50
    for colour, what in (() if not legend else ((BLACK, "TCP poses (small triads)"), ("#a0a", "camera positions"),
                         ("#b8860b", "board positions" if not eih else None))):
        if what:
            c.circle(14, y - 4, 3, colour)
            c.text(22, y, what, size=11)
            y += 15


def rig_top(setup: Setup | str, P, C, X, frames: dict, width: int = 500, height: int = 430) -> str:
    """The rig seen from above (base x right, y up), with metre ticks."""
    g = rig_geometry(setup, P, C, X)
    eih = Setup.parse(setup) is Setup.EYE_IN_HAND
    pts = g["points"][:, :2]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = max(float((hi - lo).max()) / 2 * 1.12, 0.05)
    mid = (lo + hi) / 2
    xlim, ylim = (mid[0] - half, mid[0] + half), (mid[1] - half, mid[1] + half)
    left = _left_margin(ylim)
    side = min(width - left - _right_margin(xlim), height - 70)
    c = Canvas(width, height, "top view of the rig")
    c.text(left, 15, "Top view: base x [m] right, y [m] up", weight="600")
    x = left
    for colour, what in ((BLACK, "TCP"), ("#a0a", "camera"),
                         ("#b8860b" if not eih else None, "board")):
        if colour:
            c.circle(x + 3, 27, 3, colour)
            c.text(x + 10, 31, what, size=11)
            x += 22 + text_width(what, 11)
    c.text(x, 31, "thick triads: " + ("tool and camera of the first sample, the board"
                                       if eih else "the camera (X)"),
           size=11, colour=GREY)
    side = min(side, height - 90)
    ax = Axes(c, (left, 40, left + side, 40 + side), xlim, ylim, xlabel="base x [m]",
              ylabel="base y [m]")

    def proj(p):
        return ax.X(p[0]), ax.Y(p[1])

    L = 0.12 * g["span"]
    _rig_frames(c, proj, g, setup, frames, L, legend=False, names=False)
    return c.render()
