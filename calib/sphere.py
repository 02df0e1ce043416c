"""Mirror-sphere (highlight RTI) light calibration: outline, highlight, reflection.

A chrome sphere in the field of view reflects the light source as one small highlight. Its position inside
the sphere's outline gives the surface normal there, and the mirror law gives the light direction:

- **Outline**: found automatically in a summary image (the per-pixel maximum over all frames: the
  background is lit in at least one frame while a chrome sphere stays dark at its rim, which a median
  of few low lights, full of shadows, does not give), as the most circular dark-or-bright blob, then
  refined to sub-pixel
  accuracy from radial intensity profiles (half-level crossing on each ray, levels as local lines) and
  fitted as a circle or,
  under perspective, an ellipse. A manual outline (centre, radius) overrides the search; it is refined or
  used as given.
- **Highlight**: inside the inner disc (default 0.9 of the radius: every light above the horizon
  reflects inside 0.71 of it), a threshold stepping down from the peak until the blob holding the peak
  has a minimum area, then an intensity-weighted centroid over a window around it. A frame is rejected,
  with a reason code, when it has no highlight, several highlights, or the highlight sits on the rim.
- **Reflection**: orthographic view V = (0, 0, 1): N = (x, y, sqrt(1 - x^2 - y^2)) with (x, y) the
  highlight in sphere-radius units (y up), L = 2 (N.V) N - V. With camera intrinsics the view ray of each
  pixel is used instead: the outline's edge rays define the sphere's viewing cone (axis and half-angle),
  the highlight ray is intersected with the sphere and reflected about its normal.

Coordinates: image points are (u, v) = (column, row) with pixel centres at integers. Light directions
follow the project convention (x right, y up, z toward the camera).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from cbm.colour import grey
from cbm.errors import InputError

# reason codes of a rejected frame (stable: they are written to the calibration JSON)
OK = "ok"
NO_SPHERE = "no_sphere"
SPHERE_NOT_VISIBLE = "sphere_not_visible"
NO_HIGHLIGHT = "no_highlight"
SEVERAL_HIGHLIGHTS = "several_highlights"
HIGHLIGHT_AT_RIM = "highlight_at_rim"
OUTSIDE_SPHERE = "outside_sphere"
UNREADABLE = "unreadable"
REASONS = (OK, NO_SPHERE, SPHERE_NOT_VISIBLE, NO_HIGHLIGHT, SEVERAL_HIGHLIGHTS, HIGHLIGHT_AT_RIM,
           OUTSIDE_SPHERE, UNREADABLE)


class SphereNotFound(InputError):
    """No sphere outline could be found (or refined) in the image."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics in pixels (OpenCV convention: principal point (cx, cy), rows down)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixel points -> (N, 3) unit view rays in the camera frame (x right, y down, z forward)."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        r = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy, np.ones(len(uv))], 1)
        return r / np.linalg.norm(r, axis=1, keepdims=True)


@dataclass(frozen=True)
class SphereOutline:
    """A sphere's image outline. A circle has a == b == radius."""

    cx: float
    cy: float
    a: float  # semi-axis along `angle_deg` (image axes, rows down, angle from +u toward +v)
    b: float
    angle_deg: float = 0.0
    kind: str = "circle"  # "circle" | "ellipse"
    source: str = "auto"  # "auto" | "manual" | "manual+refined"
    residual_px: float = float("nan")  # rms distance of the edge points to the fitted outline
    edge_points: np.ndarray | None = field(default=None, repr=False)  # (M, 2) sub-pixel edge points
    edge_sigma_px: float = float("nan")  # blur of the outline (Gaussian sigma), measured on its edges

    @property
    def radius(self) -> float:
        return float(0.5 * (self.a + self.b))

    @classmethod
    def circle(cls, cx: float, cy: float, radius: float, source: str = "manual") -> SphereOutline:
        if not (np.isfinite(cx) and np.isfinite(cy) and np.isfinite(radius) and radius > 0):
            raise InputError(f"sphere outline: expected finite centre and radius > 0, got "
                             f"({cx}, {cy}, {radius})")
        return cls(float(cx), float(cy), float(radius), float(radius), 0.0, "circle", source)

    def normalized(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) image points -> (N, 2) sphere coordinates (x right, y up) in radius units."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        du, dv = uv[:, 0] - self.cx, uv[:, 1] - self.cy
        t = np.radians(self.angle_deg)
        c, s = np.cos(t), np.sin(t)
        p, q = (du * c + dv * s) / self.a, (-du * s + dv * c) / self.b
        u1, v1 = p * c - q * s, p * s + q * c
        return np.stack([u1, -v1], axis=1)

    def points(self, n: int = 180) -> np.ndarray:
        """(n, 2) points on the outline (the edge points when it has them)."""
        if self.edge_points is not None and len(self.edge_points) >= 8:
            return self.edge_points
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        ang = np.radians(self.angle_deg)
        x, y = self.a * np.cos(t), self.b * np.sin(t)
        return np.stack([self.cx + x * np.cos(ang) - y * np.sin(ang),
                         self.cy + x * np.sin(ang) + y * np.cos(ang)], axis=1)

    def to_dict(self) -> dict[str, object]:
        return {"cx": round(self.cx, 4), "cy": round(self.cy, 4), "a": round(self.a, 4), "b": round(self.b, 4),
                "angle_deg": round(self.angle_deg, 3), "kind": self.kind, "source": self.source,
                "residual_px": None if not np.isfinite(self.residual_px) else round(self.residual_px, 4),
                "edge_points": 0 if self.edge_points is None else len(self.edge_points),
                "edge_sigma_px": None if not np.isfinite(self.edge_sigma_px) else round(self.edge_sigma_px, 4)}


@dataclass(frozen=True)
class HighlightParams:
    """Tuning of the highlight search (defaults suit 8- to 16-bit frames, full scale 1)."""

    inner: float = 0.9  # search inside this fraction of the radius
    min_contrast: float = 0.02  # highlight peak above the sphere's median, full-scale units
    noise_factor: float = 6.0  # ... and above this many robust sigmas of the disc
    min_area_px: int = 3  # threshold steps down until the peak's blob has this many pixels
    second_ratio: float = 0.5  # a second blob at least this fraction of the peak contrast = several
    smooth_px: float = 0.7  # Gaussian sigma for finding peaks and blobs (the centroid uses raw values)


@dataclass(frozen=True)
class Highlight:
    """The highlight found in one frame on one sphere (u, v in pixels), or why none was accepted."""

    ok: bool
    reason: str
    detail: str = ""
    u: float = float("nan")
    v: float = float("nan")
    area_px: int = 0
    contrast: float = 0.0
    saturated_px: int = 0


# ---- outline ---------------------------------------------------------------------------------------------
def find_spheres(summary: np.ndarray, count: int = 1, *, min_radius_px: float = 6.0,
                 min_circularity: float = 0.8, shape: str = "auto") -> list[SphereOutline]:
    """Find sphere outlines in a summary image.

    Parameters
    ----------
    summary : ndarray, shape (H, W) or (H, W, C)
        An image in which the spheres stand out (e.g. `summary_image` of the frames).
    count : int
        How many spheres to find.
    min_radius_px : float
        Smaller blobs are ignored.
    min_circularity : float
        Blobs filling less than this fraction of their enclosing circle are ignored.
    shape : {"auto", "circle", "ellipse"}
        The outline model (see `refine_outline`).

    Returns
    -------
    list of SphereOutline
        `count` outlines, largest first by area, refined to sub-pixel accuracy.

    Raises
    ------
    SphereNotFound
        When fewer than `count` circular blobs are found or refinement fails.
    """
    g = grey(summary)
    h, w = g.shape
    if not np.isfinite(g).all() or float(g.max() - g.min()) <= 0:
        raise SphereNotFound("no sphere found: the summary image is flat")
    sm = cv2.GaussianBlur(g, (0, 0), 1.0)
    lo, hi = float(sm.min()), float(sm.max())
    u8 = np.round((sm - lo) / (hi - lo) * 255).astype(np.uint8)
    otsu, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    # a sweep of thresholds besides Otsu's: a dark sphere on a dark, glossy sample only separates from
    # its surroundings at some level between the two
    levels = sorted({float(otsu), *np.percentile(u8, [3, 6, 10, 15, 20, 30, 40, 50, 60, 70, 80, 90, 95]).tolist()})
    cands: list[tuple[float, float, float, float]] = []  # (circularity, cx, cy, r)
    for t in levels:
        for mask in (u8 <= t, u8 > t):
            m: np.ndarray = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
            contours, _ = cv2.findContours(m, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
            for c in contours:
                area = float(cv2.contourArea(c))
                if area < np.pi * min_radius_px**2:
                    continue
                (cx, cy), r = cv2.minEnclosingCircle(c)
                if r > 0.5 * min(h, w) + 1:
                    continue
                circ = area / (np.pi * r * r)
                if circ >= min_circularity:
                    cands.append((circ, float(cx), float(cy), float(r)))
    # one outline per sphere: at one place keep the roundest blob (the sphere alone, not merged with a
    # neighbour, nor a highlight-free inner disc); across places prefer large round blobs
    cands.sort(reverse=True)
    best: list[tuple[float, float, float, float]] = []
    for circ, cx, cy, r in cands:
        if all(np.hypot(cx - x, cy - y) > 0.5 * (r + rr) for _, x, y, rr in best):
            best.append((circ, cx, cy, r))
    best.sort(key=lambda b: b[0] * b[3] ** 2, reverse=True)
    chosen = [(cx, cy, r) for _, cx, cy, r in best]
    if len(chosen) < count:
        raise SphereNotFound(f"no sphere found: expected {count} round blob(s) of radius >= {min_radius_px} px, "
                             f"found {len(chosen)}")
    out = [refine_outline(g, SphereOutline.circle(cx, cy, r, "auto"), shape=shape)
           for cx, cy, r in chosen[:count]]
    return sorted(out, key=lambda o: o.a * o.b, reverse=True)


def find_sphere(summary: np.ndarray, **kw: object) -> SphereOutline:
    """The one sphere in a summary image: ``find_spheres(summary, 1, **kw)[0]``.

    Raises
    ------
    SphereNotFound
        As `find_spheres`.
    """
    return find_spheres(summary, 1, **kw)[0]  # type: ignore[arg-type]


def edge_points(gray: np.ndarray, guess: SphereOutline, *, span: float = 0.25,
                min_contrast: float = 0.01, local: bool = False, _widths: list[float] | None = None
                ) -> np.ndarray:
    """(M, 2) sub-pixel outline points: on rays from the guessed centre, where the profile crosses the
    level half-way between the inside and the outside (rays without contrast are skipped).

    `local`: the guess is already close (< 1 px): levels from bands 2.5-6 px either side of the edge, so
    that slow shading of the background does not shift the half level."""
    g = grey(gray)
    r0 = guess.radius
    n_ang = int(np.clip(2 * np.pi * r0 / 1.0, 48, 1440))
    theta = np.linspace(0, 2 * np.pi, n_ang, endpoint=False)
    half = 6.0 if local else max(span * r0, 4.0)
    rho = np.arange(r0 - half, r0 + half + 1e-9, 0.25)
    cth, sth = np.cos(theta)[:, None], np.sin(theta)[:, None]
    # ellipse-aware: scale rays by the guessed outline's radius in that direction
    ang = np.radians(guess.angle_deg)
    rel = theta[:, None] - ang
    rdir = guess.a * guess.b / np.sqrt((guess.b * np.cos(rel)) ** 2 + (guess.a * np.sin(rel)) ** 2)
    rr = rho[None, :] * (rdir / r0)
    mx = (guess.cx + rr * cth).astype(np.float32)
    my = (guess.cy + rr * sth).astype(np.float32)
    prof = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    inner = rho < r0 - (2.5 if local else 0.5 * half)
    outer = rho > r0 + (2.5 if local else 0.5 * half)
    with warnings.catch_warnings():  # rays running off the frame are all-NaN: skipped below
        warnings.simplefilter("ignore", RuntimeWarning)
        lev_in = np.nanmedian(np.where(inner[None, :], prof, np.nan), axis=1)
        lev_out = np.nanmedian(np.where(outer[None, :], prof, np.nan), axis=1)
    contrast = lev_out - lev_in
    good = np.isfinite(contrast) & (np.abs(contrast) >= min_contrast)
    if not good.any():
        return np.zeros((0, 2))
    # rays where the contrast has the sign of most rays (a ray into a bright neighbour is not an edge)
    sign = np.sign(np.median(contrast[good]))
    good &= np.sign(contrast) == sign
    mid = 0.5 * (lev_in + lev_out)[:, None] + np.zeros_like(prof)
    if local:
        # both sides' levels as lines along the ray (the background is shaded, not flat), extrapolated
        # to the edge: the half level is then the one at the edge, not the bands' average
        for band in (inner, outer):
            x = rho[band] - r0
            y = prof[:, band]
            ok = np.isfinite(y).all(axis=1)
            xm = x.mean()
            slope = np.where(ok, ((y - y.mean(axis=1, keepdims=True)) * (x - xm)).sum(axis=1)
                             / ((x - xm) ** 2).sum(), 0.0)
            mid += 0.25 * slope[:, None] * (rho[None, :] - r0 - xm)
            mid += 0.5 * np.where(ok, y.mean(axis=1), 0.0)[:, None] - 0.5 * (
                lev_in if band is inner else lev_out)[:, None]
    d = (prof - mid) * sign  # negative inside, positive outside
    with np.errstate(invalid="ignore"):
        cross = (d[:, :-1] < 0) & (d[:, 1:] >= 0)
    pts, widths = [], []
    for k in np.flatnonzero(good):
        idx = np.flatnonzero(cross[k])
        if len(idx) == 0:
            continue
        j = idx[np.argmin(np.abs(rho[idx] - r0))]
        d0, d1 = d[k, j], d[k, j + 1]
        f = d0 / (d0 - d1) if d1 != d0 else 0.5
        rc = rho[j] + f * (rho[j + 1] - rho[j])
        rad = rc * rdir[k, 0] / r0
        pts.append((guess.cx + rad * cth[k, 0], guess.cy + rad * sth[k, 0]))
        # edge width: where the normalized profile leaves 0.5 -/+ 0.4 around the crossing (10%-90%)
        dn = d[k] / abs(contrast[k])
        lo = np.flatnonzero(dn[:j + 1] < -0.4)
        hi = np.flatnonzero(dn[j + 1:] > 0.4)
        if len(lo) and len(hi):
            widths.append(rho[j + 1 + hi[0]] - rho[lo[-1]] - 0.25)
    if _widths is not None:
        _widths.extend(widths)
    return np.asarray(pts, np.float64).reshape(-1, 2)


def _fit_circle(p: np.ndarray) -> tuple[float, float, float]:
    a = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    b = -(p[:, 0] ** 2 + p[:, 1] ** 2)
    (d, e, f), *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy = -d / 2, -e / 2
    return float(cx), float(cy), float(np.sqrt(max(cx * cx + cy * cy - f, 1e-12)))


def _ellipse_distance(p: np.ndarray, o: SphereOutline) -> np.ndarray:
    """Approximate distance of points to the ellipse (exact for a circle)."""
    x = o.normalized(p)
    rn = np.hypot(x[:, 0], x[:, 1])
    return (rn - 1.0) * o.radius


def refine_outline(gray: np.ndarray, guess: SphereOutline, *, shape: str = "auto",
                   iterations: int = 4) -> SphereOutline:
    """Sub-pixel outline from radial profiles around a guess.

    Parameters
    ----------
    gray : ndarray, shape (H, W) or (H, W, C)
    guess : SphereOutline
        A rough outline (from `find_spheres` or given by hand).
    shape : {"auto", "circle", "ellipse"}
        The outline model; ``auto`` fits an ellipse only where it is clearly not a circle.
    iterations : int
        Refinement passes (each re-samples the profiles around the last outline).

    Returns
    -------
    SphereOutline

    Raises
    ------
    SphereNotFound
        When too few edge points are found.
    ValueError
        For an unknown `shape`.
    """
    if shape not in ("auto", "circle", "ellipse"):
        raise ValueError(f"shape: expected 'auto', 'circle' or 'ellipse', got {shape!r}")
    source = guess.source if guess.source == "auto" else "manual+refined"
    cur = guess
    widths: list[float] = []
    for it in range(iterations):
        widths.clear()
        pts = edge_points(gray, cur, local=it > 0, _widths=widths)
        if len(pts) < 12:
            raise SphereNotFound(f"no sphere outline near ({guess.cx:.1f}, {guess.cy:.1f}) r={guess.radius:.1f}: "
                                 f"only {len(pts)} edge points")
        keep = np.ones(len(pts), bool)
        for _pass in range(2):  # robust: drop edge points far from the fit (texture, highlights on the rim)
            cx, cy, r = _fit_circle(pts[keep])
            circ = SphereOutline(cx, cy, r, r, 0.0, "circle", source)
            res = np.abs(_ellipse_distance(pts, circ))
            mad = float(np.median(res[keep]))
            keep = res <= max(4.0 * 1.4826 * mad, 0.25)
        cx, cy, r = _fit_circle(pts[keep])
        circ = SphereOutline(cx, cy, r, r, 0.0, "circle", source,
                             float(np.sqrt(np.mean(_ellipse_distance(pts[keep], SphereOutline(
                                 cx, cy, r, r)) ** 2))), pts[keep])
        best = circ
        if shape in ("auto", "ellipse") and keep.sum() >= 12:
            (ex, ey), (w2, h2), ang = cv2.fitEllipse(pts[keep].astype(np.float32))
            ell = SphereOutline(float(ex), float(ey), float(w2) / 2, float(h2) / 2, float(ang), "ellipse", source)
            rms = float(np.sqrt(np.mean(_ellipse_distance(pts[keep], ell) ** 2)))
            ell = SphereOutline(ell.cx, ell.cy, ell.a, ell.b, ell.angle_deg, "ellipse", source, rms, pts[keep])
            flat = abs(ell.a - ell.b) / max(ell.a, ell.b)
            if shape == "ellipse" or (flat > 0.005 and rms < 0.8 * circ.residual_px):
                best = ell
        if np.hypot(best.cx - cur.cx, best.cy - cur.cy) < 0.01 and abs(best.radius - cur.radius) < 0.01:
            cur = best
            break
        cur = best
    # the half level of a blurred disc runs inside its edge by sigma^2 / (2 r) (curvature): put it back,
    # sigma from the edges' 10-90% width (2.563 sigma for a Gaussian edge)
    if len(widths) >= 12:
        sig = float(np.median(widths)) / 2.563
        cur = replace(cur, a=cur.a + sig * sig / (2 * cur.a), b=cur.b + sig * sig / (2 * cur.b), edge_sigma_px=sig)
    return cur


# ---- highlight -------------------------------------------------------------------------------------------
def _box(o: SphereOutline, shape: tuple[int, int], margin: float = 2.0) -> tuple[int, int, int, int]:
    r = max(o.a, o.b) + margin
    h, w = shape
    return (max(0, int(np.floor(o.cx - r))), max(0, int(np.floor(o.cy - r))),
            min(w, int(np.ceil(o.cx + r)) + 1), min(h, int(np.ceil(o.cy + r)) + 1))


def find_highlight(frame: np.ndarray, outline: SphereOutline, params: HighlightParams | None = None) -> Highlight:
    """The highlight of one frame on one sphere.

    Parameters
    ----------
    frame : ndarray, shape (H, W) or (H, W, C)
    outline : SphereOutline
    params : HighlightParams, optional
        Detection thresholds (defaults when omitted).

    Returns
    -------
    Highlight
        Its sub-pixel position, or ``ok`` False with the reason for the rejection (never raises for a
        frame without a usable highlight).
    """
    p = params or HighlightParams()
    g = grey(frame)
    x0, y0, x1, y1 = _box(outline, g.shape)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return Highlight(False, SPHERE_NOT_VISIBLE, "sphere outline lies outside the frame")
    patch = g[y0:y1, x0:x1]
    vv, uu = np.mgrid[y0:y1, x0:x1]
    nr = np.hypot(*outline.normalized(np.stack([uu.ravel(), vv.ravel()], 1)).T).reshape(patch.shape)
    # keep clear of the rim's blur (a few pixels), but every light above the horizon is inside 0.71
    inner = max(min(p.inner, 1.0 - 3.0 / max(outline.radius, 1e-6)), 0.75)
    disc = nr < inner
    if disc.sum() < 9:
        return Highlight(False, SPHERE_NOT_VISIBLE, "sphere too small in the frame")
    vals = patch[disc]
    env = float(np.median(vals))
    sigma = float(1.4826 * np.median(np.abs(vals - env))) + 1e-6
    sm = cv2.GaussianBlur(patch, (0, 0), p.smooth_px) if p.smooth_px > 0 else patch
    smd = np.where(disc, sm, -np.inf)
    k = int(np.argmax(smd))
    peak = float(smd.flat[k])
    contrast = peak - env
    need = max(p.min_contrast, p.noise_factor * sigma)
    if contrast < need:
        reason = NO_HIGHLIGHT
        if _edge_contrast(g, outline) < 0.01:
            reason = SPHERE_NOT_VISIBLE
        return Highlight(False, reason, f"brightest point {contrast:.4f} above the sphere's median "
                                        f"(needs {need:.4f})", contrast=contrast)
    # several highlights: distinct blobs at a low level whose own peaks are comparable to the brightest
    low = ((smd > env + 0.35 * contrast) & disc).astype(np.uint8)
    n_lab, lab = cv2.connectedComponents(low, connectivity=8)
    strong = [j for j in range(1, n_lab) if float(smd[lab == j].max()) >= env + p.second_ratio * contrast]
    if len(strong) > 1:
        where = []
        for j in strong[:4]:
            jj = int(np.argmax(np.where(lab == j, smd, -np.inf)))
            where.append(f"({x0 + jj % patch.shape[1]}, {y0 + jj // patch.shape[1]})")
        return Highlight(False, SEVERAL_HIGHLIGHTS, f"{len(strong)} highlights at " + ", ".join(where),
                         contrast=contrast)
    # threshold stepping down from the peak until the peak's blob is big enough
    blob = np.zeros(patch.shape, bool)
    level = env + 0.5 * contrast
    for s in (0.9, 0.8, 0.7, 0.6, 0.5):
        level = env + s * contrast
        _, lab2 = cv2.connectedComponents(((smd > level) & disc).astype(np.uint8), connectivity=8)
        blob = lab2 == lab2.flat[k]
        if blob.sum() >= p.min_area_px:
            break
    w0 = np.where(blob, patch - level, 0.0)
    if w0.sum() <= 0:
        w0 = blob.astype(np.float32)
    cu = float((w0 * uu).sum() / w0.sum())
    cv_ = float((w0 * vv).sum() / w0.sum())
    # refine: weighted centroid over a window, weights above the sphere's level (less truncation bias
    # than the blob's own threshold)
    rad = np.sqrt(blob.sum() / np.pi) + 2.5
    floor = env + 3.0 * sigma
    for _ in range(5):
        win = (np.hypot(uu - cu, vv - cv_) <= rad) & disc
        wts = np.where(win, np.clip(patch - floor, 0.0, None), 0.0)
        if wts.sum() <= 0:
            break
        nu, nv = float((wts * uu).sum() / wts.sum()), float((wts * vv).sum() / wts.sum())
        moved = np.hypot(nu - cu, nv - cv_)
        cu, cv_ = nu, nv
        if moved < 1e-3:
            break
    rn = float(np.hypot(*outline.normalized(np.array([[cu, cv_]]))[0]))
    sat = int((patch[blob] >= 0.999).sum())
    if rn > inner * 0.98:
        return Highlight(False, HIGHLIGHT_AT_RIM, f"highlight at {rn:.3f} of the radius", cu, cv_,
                         int(blob.sum()), contrast, sat)
    return Highlight(True, OK, "", cu, cv_, int(blob.sum()), contrast, sat)


def _edge_contrast(g: np.ndarray, o: SphereOutline) -> float:
    """|median just outside - median just inside| of the outline (0 when the sphere is not seen)."""
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    vals = []
    for f in (0.8, 1.2):
        pts = np.stack([o.cx + f * o.a * np.cos(t), o.cy + f * o.b * np.sin(t)], 1).astype(np.float32)
        s = cv2.remap(g, pts[:, :1].reshape(-1, 1), pts[:, 1:].reshape(-1, 1), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        vals.append(float(np.nanmedian(s)) if np.isfinite(s).any() else np.nan)
    d = abs(vals[1] - vals[0])
    return d if np.isfinite(d) else 0.0


# ---- reflection ------------------------------------------------------------------------------------------
def reflect(outline: SphereOutline, uv: np.ndarray, intrinsics: Intrinsics | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """Light directions for highlight points.

    Parameters
    ----------
    outline : the sphere's outline
    uv : (N, 2) highlight points (column, row)
    intrinsics : camera intrinsics for the perspective correction; None = orthographic view

    Returns
    -------
    directions : (N, 3) unit vectors (x right, y up, z toward the camera); zeros where not inside
    inside : (N,) bool, False for points outside the sphere
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if intrinsics is None:
        xy = outline.normalized(uv)
        r2 = (xy**2).sum(axis=1)
        inside = np.isfinite(r2) & (r2 < 1.0)
        nz = np.sqrt(np.clip(1.0 - r2, 0.0, None))
        n = np.column_stack([xy, nz])
        l = 2.0 * nz[:, None] * n - np.array([0.0, 0.0, 1.0])
    else:
        axis, cos_a = viewing_cone(outline, intrinsics)
        rad = np.sqrt(max(1.0 - cos_a * cos_a, 0.0))  # sphere centre at distance 1 along the axis
        ray = intrinsics.rays(uv)
        b = ray @ axis
        disc = b * b - (1.0 - rad * rad)
        inside = np.isfinite(disc) & (disc > 0)
        t = b - np.sqrt(np.clip(disc, 0.0, None))
        n = (t[:, None] * ray - axis) / rad
        v = -ray
        l_cam = 2.0 * (n * v).sum(axis=1, keepdims=True) * n - v
        l = l_cam * np.array([1.0, -1.0, -1.0])  # camera (x right, y down, z forward) -> project convention
    norm = np.linalg.norm(l, axis=1, keepdims=True)
    l = np.where(inside[:, None], l / np.where(norm > 0, norm, 1.0), 0.0)
    return l, inside


def viewing_cone(outline: SphereOutline, intrinsics: Intrinsics) -> tuple[np.ndarray, float]:
    """Axis (unit, camera frame) and cos(half-angle) of the cone of rays tangent to the sphere, fitted to the
    outline's edge rays: every tangent ray r satisfies r . axis = cos(half-angle)."""
    rays = intrinsics.rays(outline.points())
    w, *_ = np.linalg.lstsq(rays, np.ones(len(rays)), rcond=None)
    nw = float(np.linalg.norm(w))
    return w / nw, 1.0 / nw


# ---- all frames ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameLight:
    """The light of one frame: direction (zeros when rejected), per-sphere highlights and directions."""

    index: int
    name: str
    ok: bool
    reason: str
    detail: str
    direction: np.ndarray  # (3,)
    highlights: tuple[Highlight, ...]
    sphere_dirs: np.ndarray  # (S, 3), zero rows where that sphere was rejected
    spread_deg: float  # largest angle between a sphere's direction and the mean (0 with one sphere)
    nominal_error_deg: float | None = None  # angle to the nominal direction, when one was given


@dataclass(frozen=True)
class LightCalibration:
    outlines: tuple[SphereOutline, ...]
    frames: tuple[FrameLight, ...]
    outline_error: str = ""  # why no outline was found (every frame then has reason no_sphere)

    @property
    def directions(self) -> np.ndarray:
        """(N, 3) measured directions, zero rows where rejected (see `ok`)."""
        return np.array([f.direction for f in self.frames]).reshape(-1, 3)

    @property
    def ok(self) -> np.ndarray:
        return np.array([f.ok for f in self.frames], bool)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.frames]


def summary_image(frames: Sequence[np.ndarray | None]) -> np.ndarray:
    """(H, W) per-pixel maximum of the frames' grey: the background at its brightest (no shadows), the
    sphere's rim at the dark room it reflects (the highlights stay inside 0.71 of the radius)."""
    out: np.ndarray | None = None
    for f in frames:  # a running maximum: frames may be read lazily, one at a time
        if f is None:
            continue
        g = grey(f)
        if out is None:
            out = g.copy()
        elif g.shape != out.shape:
            raise InputError(f"frames differ in size: {out.shape} and {g.shape}")
        else:
            np.maximum(out, g, out=out)
    if out is None:
        raise SphereNotFound("no sphere found: no readable frames")
    return out


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (degrees) between rows of two (N, 3) arrays of directions."""
    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    na = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-300)
    nb = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-300)
    c = np.cross(na, nb)
    return np.degrees(np.arctan2(np.linalg.norm(c, axis=1), (na * nb).sum(axis=1)))


def calibrate_lights(frames: Sequence[np.ndarray | None], *, outlines: Sequence[SphereOutline] | None = None,
                     spheres: int = 1, intrinsics: Intrinsics | None = None,
                     names: Sequence[str] | None = None, nominal: np.ndarray | None = None,
                     params: HighlightParams | None = None, refine: bool = True,
                     shape: str = "auto") -> LightCalibration:
    """Light direction of every frame from one or more mirror spheres.

    Parameters
    ----------
    frames : N images (H, W[, C]) float, full scale 1; None marks a frame that could not be read
    outlines : manual sphere outlines (refined unless `refine` is False); None = find `spheres` of them
    intrinsics : camera intrinsics for the perspective correction (None = orthographic)
    names : per-frame names for the report
    nominal : (N, 3) nominal directions, to report each frame's deviation from them
    """
    n = len(frames)
    nm = list(names) if names is not None else [f"frame{i:03d}" for i in range(n)]
    if len(nm) != n:
        raise ValueError(f"{len(nm)} names for {n} frames")
    if nominal is not None and np.asarray(nominal).shape != (n, 3):
        raise ValueError(f"nominal: expected shape ({n}, 3), got {np.asarray(nominal).shape}")
    try:
        if outlines is None:
            found = tuple(find_spheres(summary_image(frames), spheres, shape=shape))
        elif refine:
            summ = summary_image(frames)
            found = tuple(refine_outline(summ, o, shape=shape) for o in outlines)
        else:
            found = tuple(outlines)
    except SphereNotFound as exc:
        rej = tuple(FrameLight(i, nm[i], False, NO_SPHERE if fr is not None else UNREADABLE, str(exc),
                               np.zeros(3), (), np.zeros((0, 3)), 0.0) for i, fr in enumerate(frames))
        return LightCalibration((), rej, str(exc))
    out = []
    for i, fr in enumerate(frames):
        s = len(found)
        if fr is None:
            out.append(FrameLight(i, nm[i], False, UNREADABLE, "frame could not be read", np.zeros(3), (),
                                  np.zeros((s, 3)), 0.0))
            continue
        hls = tuple(find_highlight(fr, o, params) for o in found)
        sd = np.zeros((s, 3))
        good = np.zeros(s, bool)
        for j, (hl, o) in enumerate(zip(hls, found, strict=True)):
            if hl.ok:
                d, inside = reflect(o, np.array([[hl.u, hl.v]]), intrinsics)
                if inside[0]:
                    sd[j], good[j] = d[0], True
        if not good.any():
            first = next((h for h in hls if not h.ok), None)
            reason = first.reason if first is not None else OUTSIDE_SPHERE
            detail = "; ".join(f"sphere {j}: {h.reason} {h.detail}".strip() for j, h in enumerate(hls))
            out.append(FrameLight(i, nm[i], False, reason, detail, np.zeros(3), hls, sd, 0.0))
            continue
        mean = sd[good].sum(axis=0)
        mean /= np.linalg.norm(mean)
        spread = float(angle_deg(sd[good], np.broadcast_to(mean, (int(good.sum()), 3))).max())
        nerr = None if nominal is None else float(angle_deg(mean, np.asarray(nominal)[i])[0])
        detail = "; ".join(f"sphere {j}: {h.reason} {h.detail}".strip() for j, h in enumerate(hls) if not h.ok)
        out.append(FrameLight(i, nm[i], True, OK, detail, mean, hls, sd, spread, nerr))
    return LightCalibration(found, tuple(out))
