"""Per-view ambiguities of symmetric targets, resolved from the robot motion.

A view of a symmetric target admits several board poses that explain its corners equally well
(pipeline.images.board_pose `candidates`): a chessboard's grid read turned by 180 deg (and by
90 / 270 deg for a square grid), and a small planar target's second PnP solution.  The image alone
cannot choose (the detector's image-direction rule fails once the camera rolls past 90 deg between
views); the robot motion can: only one choice per view makes the chain consistent,
`P[i] @ X @ T_cam_board[i] = W` constant (`W = T_base_board` eye-in-hand, `T_tcp_board`
eye-to-hand; `P` the robot side, pipeline.core.setup).

Two stages, both starting from the image rule's guess (candidate 0) and both joint over the views
and robust to outliers (every view is scored against a consensus of the others, by medians):
  1. `resolve_by_invariants`, before the conventions are decided (X-, setup-, direction- and
     unit-free): the rotation angle of a robot motion equals that of its camera motion for the
     right choice of both views' candidates (pipeline.associate.pair_check); each view takes the
     candidate whose angles agree best, as a median over its motions to the other views, a few
     views at a time (the worst first), from the image rule's labels and from a few reference
     views' labellings; the lowest total wins.  So the conventions vote (setup, robot direction) sees
     consistent views.  Kept only when it explains the angles no worse than before and to a small
     fraction of the motions' own angles (a misread robot file, whose angles mean nothing yet,
     changes nothing).
  2. `resolve_by_chain`, once the setup is known: X solved from the views kept (at first those
     whose motion angles agree with the others', so mis-paired views do not bend it; Kronecker), the
     consensus W of the kept views (medoid, then mean of the close ones), each view's candidate
     the one whose `P X C` is nearest W (rotation in rad plus translation over the median board
     distance); views far from W (5 x the median) are left out of the next X; iterated.
A view leaves the image rule's candidate only when that costs `SWITCH_RATIO` times more than the
best one: its `cost_ratio`, reported.  Turning every view's labelling by one symmetry turns W with
it and is as consistent (the board frame is only named differently), so of those equivalent
labellings the one keeping the most views on the image rule is reported.

Frames and units (docs/conventions.md): `T_base_tcp`, `T_cam_board` (n, 4, 4), metres; angles in
degrees in the report.  Pure core: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import HandEyeError
from pipeline.core.motion import motion_pairs, relative_motions, robot_motions
from pipeline.core.setup import Setup
from pipeline.solve.axxb import solve_axxb

SWITCH_RATIO = 3.0        # leave the image rule's candidate only when it costs this much more
MOTION_FRACTION = 0.15    # stage 1 is kept when its total angle cost is no more than before and
                          # below this x the median robot motion angle
OUTLIER_Z = 5.0           # views this many x the median cost from W stay out of the next X
MAX_PAIRS = 20000
PAIRS_PER_VIEW = 30
REFERENCES = 4            # reference views tried by stage 1 (besides the image rule's labels)
CHAIN_ITERATIONS = 5


@dataclass(frozen=True)
class Candidates:
    """Every view's candidate poses, padded to a common count K: `T_cam_board` (n, K, 4, 4) (padding
    repeats candidate 0), `valid` (n, K), `turn_deg` (n, K) the board symmetry of each, `second`
    (n, K) whether it is the second PnP solution."""

    T_cam_board: np.ndarray
    valid: np.ndarray
    turn_deg: np.ndarray
    second: np.ndarray

    @classmethod
    def of(cls, T_cam_board, candidates) -> "Candidates":
        """From each view's pose (n, 4, 4) and its BoardPose candidates (a tuple of dicts, or
        empty/None where the view admits its pose only)."""
        T0 = np.asarray(T_cam_board, dtype=float).reshape(-1, 4, 4)
        n = len(T0)
        cands = [tuple(c or ()) for c in candidates]
        K = max([1] + [len(c) for c in cands])
        T = np.repeat(T0[:, None], K, axis=1)
        valid = np.zeros((n, K), bool)
        valid[:, 0] = True
        turn = np.zeros((n, K), int)
        second = np.zeros((n, K), bool)
        for i, c in enumerate(cands):
            for k, d in enumerate(c):
                T[i, k] = np.asarray(d["T_cam_board"], float)
                valid[i, k] = True
                turn[i, k] = int(d.get("turn_deg", 0)) % 360
                second[i, k] = bool(d.get("second_pnp", False))
        return cls(T, valid, turn, second)

    def __len__(self) -> int:
        return len(self.T_cam_board)

    @property
    def ambiguous(self) -> np.ndarray:
        return self.valid.sum(axis=1) > 1

    def pick(self, labels) -> np.ndarray:
        return self.T_cam_board[np.arange(len(self)), np.asarray(labels, int)]

    def describe(self, i: int, k: int) -> str:
        parts = ([f"board turned {self.turn_deg[i, k]} deg"] if self.turn_deg[i, k] else []) + \
            (["second PnP solution"] if self.second[i, k] else [])
        return ", ".join(parts) or "as detected"


@dataclass(frozen=True)
class Resolution:
    """The chosen candidate per view (`labels`, (n,)), its poses (`T_cam_board`), the per-view
    costs of every candidate (`costs`, (n, K), inf where none) and what decided them."""

    labels: np.ndarray
    T_cam_board: np.ndarray
    costs: np.ndarray
    stage: str
    figures: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    def changed(self) -> np.ndarray:
        return np.flatnonzero(self.labels != 0)


# ------------------------------------------------------------------------- stage 1: invariants

def _pairs(n: int, rng) -> np.ndarray:
    """All pairs, or a seeded subset of about PAIRS_PER_VIEW per view (enough for the medians)."""
    return motion_pairs(n, "all", max_pairs=min(MAX_PAIRS, max(1000, PAIRS_PER_VIEW * n)), rng=rng)


def _angle_errors(T_robot, cands: Candidates, pairs) -> np.ndarray:
    """(k, K, K): |robot motion angle - camera motion angle| (rad) for each pair (i, j) and each
    candidate a of view i and b of view j (inf for padding)."""
    ang_A = se3.rotation_angle_rad(robot_motions(T_robot, pairs)[:, :3, :3])
    R = cands.T_cam_board[..., :3, :3]
    tr = np.einsum("pakl,pbkl->pab", R[pairs[:, 0]], R[pairs[:, 1]])
    ang_B = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))
    e = np.abs(ang_A[:, None, None] - ang_B)
    ok = cands.valid[pairs[:, 0]][:, :, None] & cands.valid[pairs[:, 1]][:, None, :]
    return np.where(ok, e, np.inf)


def _layout(pairs, n):
    """Where each motion's value goes in a (view, slot) table: (ends, slot, counts) over both ends
    of every pair, built once per set of pairs."""
    ends = np.concatenate([pairs[:, 0], pairs[:, 1]])
    order = np.argsort(ends, kind="stable")
    counts = np.bincount(ends, minlength=n)
    first = np.r_[0, np.cumsum(counts)[:-1]]
    slot = np.empty(len(ends), int)
    slot[order] = np.arange(len(ends)) - first[ends[order]]
    return ends, slot, counts


def _view_costs(e, pairs, labels, n, K, layout=None) -> np.ndarray:
    """(n, K): per view and candidate, the median angle error over its motions with the other
    views at their current labels (inf for a view without motions)."""
    ends, slot, counts = layout if layout is not None else _layout(pairs, n)
    idx = np.arange(len(pairs))
    both = np.concatenate([e[idx, :, labels[pairs[:, 1]]],       # view i's candidates, j fixed
                           e[idx, labels[pairs[:, 0]], :]])      # view j's candidates, i fixed
    M = np.full((n, max(1, int(counts.max())), K), np.inf)
    M[ends, slot] = both
    M.sort(axis=1)
    lo, hi = np.maximum(counts - 1, 0) // 2, counts // 2
    rows = np.arange(n)
    med = 0.5 * (M[rows, lo] + M[rows, np.minimum(hi, M.shape[1] - 1)])
    return np.where((counts > 0)[:, None], med, np.inf)


def _greedy(e, pairs, labels, n, K, ambiguous, layout=None):
    """The worst views first (a tenth of them at a time, at least one): each moves to its best
    candidate while that is SWITCH_RATIO better; returns (labels, costs)."""
    labels = labels.copy()
    step = max(1, n // 10)
    for _ in range(3 * n + 3):
        c = _view_costs(e, pairs, labels, n, K, layout)
        cur = c[np.arange(n), labels]
        best = np.argmin(c, axis=1)
        gain = np.where(ambiguous & (best != labels),
                        cur / np.maximum(c[np.arange(n), best], 1e-12), 1.0)
        worst = np.argsort(-gain, kind="stable")[:step]
        move = worst[gain[worst] > SWITCH_RATIO]
        if not len(move):
            return labels, c
        labels[move] = best[move]
    return labels, _view_costs(e, pairs, labels, n, K, layout)


def _total(c, labels, how=np.median) -> float:
    """A labelling's cost: the median (or `how`) over views of their cost at their label."""
    v = c[np.arange(len(labels)), labels]
    v = v[np.isfinite(v)]
    return float(how(v)) if len(v) else np.inf


def resolve_by_invariants(T_robot, cands: Candidates, seed: int = 0) -> Resolution:
    """Stage 1 of the module docstring (no X, no setup: `T_robot` as read)."""
    n, K = cands.valid.shape
    labels0 = np.zeros(n, int)
    if n < 3 or not cands.ambiguous.any():
        return Resolution(labels0, cands.pick(labels0), np.zeros((n, K)), "none")
    rng = np.random.default_rng(seed)
    pairs = _pairs(n, rng)
    e = _angle_errors(T_robot, cands, pairs)
    amb = cands.ambiguous
    layout = _layout(pairs, n)
    c0 = _view_costs(e, pairs, labels0, n, K, layout)
    before = _total(c0, labels0)
    starts = [labels0] + [_from_reference(e, pairs, r, n, K) for r in
                          rng.choice(n, min(REFERENCES, n), replace=False)]
    best = None
    for start in starts:
        labels, c = _greedy(e, pairs, start, n, K, amb, layout)
        total = _total(c, labels, np.mean)       # the mean: every view's cost counts
        if best is None or total < best[0]:
            best = (total, labels, c)
    total, labels, c = best
    labels = normalise_turns(cands, labels)
    c = _view_costs(e, pairs, labels, n, K, layout)
    after = _total(c, labels)
    motion = float(np.median(se3.rotation_angle_rad(robot_motions(T_robot, pairs)[:, :3, :3])))
    figures = {"angle_cost_before_deg": float(np.degrees(before)),
               "angle_cost_after_deg": float(np.degrees(after)),
               "median_motion_deg": float(np.degrees(motion))}
    kept = after <= 1.1 * before and after <= MOTION_FRACTION * motion
    if not kept or not (labels != 0).any():
        return Resolution(labels0, cands.pick(labels0), c0, "none", figures)
    return Resolution(labels, cands.pick(labels), c, "motion invariants", figures)


def _from_reference(e, pairs, r: int, n: int, K: int) -> np.ndarray:
    """Labels relative to view r (at its image-rule candidate): each view takes the candidate whose
    motion to r agrees best; views without a pair to r keep the image rule."""
    labels = np.zeros(n, int)
    for p in np.flatnonzero((pairs[:, 0] == r) | (pairs[:, 1] == r)):
        i, j = pairs[p]
        if i == r:
            labels[j] = int(np.argmin(e[p, 0, :]))
        else:
            labels[i] = int(np.argmin(e[p, :, 0]))
    return labels


def normalise_turns(cands: Candidates, labels) -> np.ndarray:
    """Of the labellings equivalent by one turn of every view's labelling (the same chain with W
    turned), the one keeping the most views on the image rule's candidate."""
    labels = np.asarray(labels, int).copy()
    n = len(labels)
    turns = sorted({int(t) for t in cands.turn_deg[cands.valid]})
    if len(turns) < 2:
        return labels
    cur_t = cands.turn_deg[np.arange(n), labels]
    cur_s = cands.second[np.arange(n), labels]

    def shifted(h):
        out = labels.copy()
        for i in range(n):
            want = (cur_t[i] + h) % 360
            hit = np.flatnonzero(cands.valid[i] & (cands.turn_deg[i] == want) &
                                 (cands.second[i] == cur_s[i]))
            if len(hit):
                out[i] = hit[0]
            elif cands.ambiguous[i]:
                return None
        return out

    options = [s for s in (shifted(h) for h in turns) if s is not None]
    # The options are the same set for every member of the class: a deterministic choice.
    return max(options, key=lambda s: (int(np.sum(s == 0)), tuple(-s))) if options else labels


# ------------------------------------------------------------------------------ stage 2: chain

def _rotation_consensus(R: np.ndarray) -> np.ndarray:
    """A robust mean rotation of (m, 3, 3): the medoid (least median angle to the others), then
    the projected mean of those within 3x its median angle."""
    m = len(R)
    sub = R if m <= 300 else R[np.linspace(0, m - 1, 300).astype(int)]
    tr = np.einsum("akl,bkl->ab", sub, sub)
    ang = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))
    med = np.median(ang, axis=1)
    c = sub[int(np.argmin(med))]
    d = np.arccos(np.clip((np.einsum("kl,akl->a", c, R) - 1.0) / 2.0, -1.0, 1.0))
    close = d <= max(3.0 * float(np.median(d)), 1e-9)
    return se3.project_to_so3(R[close].mean(axis=0))


def resolve_by_chain(T_base_tcp, cands: Candidates, setup, labels=None,
                     solver: str = "kronecker") -> Resolution:
    """Stage 2 of the module docstring, from `labels` (default the image rule's)."""
    setup = Setup.parse(setup)
    n, K = cands.valid.shape
    labels = np.zeros(n, int) if labels is None else np.asarray(labels, int).copy()
    if n < 3 or not cands.ambiguous.any():
        return Resolution(labels, cands.pick(labels), np.zeros((n, K)), "none")
    P = setup.robot_side(T_base_tcp)
    L = max(float(np.median(np.linalg.norm(cands.T_cam_board[:, 0, :3, 3], axis=1))), 1e-6)
    inliers = _invariant_inliers(T_base_tcp, cands, labels)
    costs = np.zeros((n, K))
    figures: dict = {}
    for _ in range(CHAIN_ITERATIONS):
        C = cands.pick(labels)
        idx = np.flatnonzero(inliers)
        pairs = idx[motion_pairs(len(idx), "all", max_pairs=3000)]
        try:
            X = solve_axxb(*relative_motions(P, C, pairs), method=solver).X
        except (HandEyeError, np.linalg.LinAlgError) as exc:
            return Resolution(labels, cands.pick(labels), costs, "none", figures,
                              [f"view ambiguities not checked on the chain: {exc}"])
        costs, W0 = _costs_from_consensus(P, X, cands, labels, inliers, L)
        new = _choose(costs, cands)
        best = costs[np.arange(n), new]
        scale = max(float(np.median(best)), 1e-9)
        inliers = best <= OUTLIER_Z * scale
        if inliers.sum() < 3:
            inliers = np.ones(n, bool)
        figures = {"median_cost": scale, "length_scale_m": L, "outliers": int((~inliers).sum())}
        if np.array_equal(new, labels):
            break
        labels = new
    labels = normalise_turns(cands, labels)
    return Resolution(labels, cands.pick(labels), costs, "chain", figures)


def _invariant_inliers(T_base_tcp, cands: Candidates, labels) -> np.ndarray:
    """The views fit for the first X: those whose median motion-angle disagreement at their
    labels is within OUTLIER_Z x the median over views (mis-paired views are not)."""
    n, K = cands.valid.shape
    pairs = _pairs(n, np.random.default_rng(0))
    c = _view_costs(_angle_errors(T_base_tcp, cands, pairs), pairs, labels, n, K)
    own = c[np.arange(n), labels]
    keep = own <= OUTLIER_Z * max(float(np.median(own)), np.radians(0.01))
    return keep if keep.sum() >= 3 else np.ones(n, bool)


def _costs_from_consensus(P, X, cands: Candidates, labels, inliers, L):
    """(costs (n, K), W): every candidate's distance from the consensus W of the inlier views at
    their labels, rotation (rad) + translation / L."""
    n = len(labels)
    W = P[:, None] @ X @ cands.T_cam_board                                   # (n, K, 4, 4)
    cur = W[np.arange(n), labels][inliers]
    W0 = se3.make_T(_rotation_consensus(cur[:, :3, :3]), np.median(cur[:, :3, 3], axis=0))
    rot = np.arccos(np.clip((np.einsum("kl,nakl->na", W0[:3, :3], W[..., :3, :3]) - 1) / 2, -1, 1))
    trans = np.linalg.norm(W[..., :3, 3] - W0[:3, 3], axis=-1)
    return np.where(cands.valid, rot + trans / L, np.inf), W0


def _choose(costs, cands: Candidates) -> np.ndarray:
    """Per view, the cheapest candidate, unless the image rule's costs less than SWITCH_RATIO
    times it."""
    n = len(costs)
    best = np.argmin(costs, axis=1)
    ratio = costs[:, 0] / np.maximum(costs[np.arange(n), best], 1e-12)
    return np.where(cands.ambiguous & (ratio > SWITCH_RATIO), best, 0)


# --------------------------------------------------------------------------------- the report

def report(final: Resolution, names, cands: Candidates, first: Resolution | None = None) -> dict:
    """The result block: every view whose pose left the image rule's candidate in `final`, what it
    took and its cost ratio (the image rule's chain cost over the chosen one's; None where the
    chain could not be scored), with both stages' figures (`first`: stage 1)."""
    views = []
    for i in final.changed():
        k = int(final.labels[i])
        c = final.costs[i]
        ratio = float(c[0] / max(c[k], 1e-12)) if final.stage == "chain" else None
        views.append({"name": str(names[i]), "chosen": cands.describe(i, k),
                      "turn_deg": int(cands.turn_deg[i, k]), "second_pnp": bool(cands.second[i, k]),
                      "cost_ratio": None if ratio is None else min(ratio, 1e12)})
    stages = {}
    for key, r in (("motion_invariants", first), ("chain", final)):
        if r is not None:
            stages[key] = {"used": r.stage != "none", "changed": int(len(r.changed())),
                           **r.figures}
    return {"views_with_candidates": int(cands.ambiguous.sum()), "views": int(len(cands)),
            "relabelled": views, "stages": stages,
            "notes": [n for r in (first, final) if r is not None for n in r.notes]}


def describe(doc: dict | None) -> str | None:
    """One line for the printed summary, or None when no view changed."""
    if not doc or not doc.get("relabelled"):
        return None
    shown = doc["relabelled"][:4]
    more = len(doc["relabelled"]) - len(shown)
    items = ", ".join(f"{v['name']} ({v['chosen']}, cost ratio "
                      f"{'?' if v['cost_ratio'] is None else format(v['cost_ratio'], '.3g')})"
                      for v in shown)
    return (f"{len(doc['relabelled'])} of {doc['views']} views re-chosen from the robot motion: "
            f"{items}" + (f" and {more} more" if more > 0 else ""))
