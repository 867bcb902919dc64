"""Region-based 6-DoF pose refinement of a rigid object in one or more calibrated colour views.

The method follows the sparse region-based tracker SRT3D (Stoiber, Pfanne, Strobl, Triebel,
Albu-Schäffer, "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World",
IJCV 130, 2022), itself a probabilistic reformulation of RBOT (Tjaden, Schwanecke, Schömer,
Cremers, "A Region-based Gauss-Newton Approach to Real-Time Monocular Multiple Object
Tracking", TPAMI 41(8), 2019), with two changes: the contour comes from the label renderer's
mask and depth at the current pose (instead of SRT3D's precomputed sparse viewpoint model), and
the tracker chain's pose is a Gaussian prior (instead of SRT3D's Tikhonov damping), so the
result is a maximum a posteriori pose with a covariance.

Per view and object:

1. **Correspondence lines** (:func:`contour_lines`). Boundary pixels of the object's visible
   mask, ordered along the contour and thinned to about ``n_lines``; their outward 2-D normal
   from the gradient of the Gaussian-blurred mask, the contour point sub-pixel where the blurred
   mask crosses 0.5, and its 3-D point from the rendered depth (back-projected through the
   camera model, distortion included). A point is skipped near the image border (the image cuts
   the object there) and where the pixel just outside belongs to a nearer object (that edge is
   the occluder's).
2. **Colour models** (:func:`color_histograms`). Foreground and background RGB histograms
   (``bins``³ bins) from the pixels along each line inside / outside the contour (from
   ``skip_px`` to ``band_px``, stopping where the line leaves the object or re-enters it), as
   SRT3D builds them; the pixel-wise posterior p_f = h_f / (h_f + h_b) (0.5 for colours
   neither model has seen).
3. **Contour posterior per line** (:func:`line_distributions`). SRT3D's model: the line is cut
   into segments of ``scale`` pixels, each segment's probability of being foreground is the
   normalised product of its pixels' posteriors, and the contour lies between two segments with
   a likelihood given by the smoothed step h_f(x) = ½ − α tanh(x / 2s) (a sharp step of height α
   for s = 0). The discrete posterior over ``distribution_length`` positions gives a mean offset
   μ (px, along the outward normal) and a variance σ² (px², at least SRT3D's floor
   1 / (2 atanh(2α)²) segments²).
   At scale 1 (``edge``), each line's μ is replaced by the sub-pixel position of the image's
   colour edge along it (:func:`edge_offsets`, RAPiD's moving-edge search), where one is found
   within ``edge_max_jump_px`` of μ: a histogram classifier's posterior moves by 0.1–0.5 px with the
   colours' overlap (dark nose cone on the drape, bur on bone); the maximum of a symmetrically
   blurred edge's gradient does not. The coarse scales keep the region posterior (its basin).
4. **Newton step** (:func:`refine_pose`). The twist δ = [δt, δφ] of the reference pose
   T_ref_obj (:mod:`pipelines.geometry` perturbation: left, decoupled, reference-camera axes)
   minimises ½ Σ_lines (nᵀ(π(X(δ)) − c) − μ)² / (k σ²) + ½ (δ + δ₀)ᵀ Σ_p⁻¹ (δ + δ₀) over all
   views at once (view v sees the object at T_v_ref T_ref_obj), δ₀ being the current deviation
   from the prior. π is OpenCV's projection (``cv2.projectPoints``, its Jacobian included), so
   distortion and rectification are those of the labels. Scales go coarse to fine (one Newton
   step each, after SRT3D's default schedule 5, 2, 2, 1; here 4, 2 | 2, 1, 1 | 1, 1), and the
   contour is rendered again between groups of scales. k ≥ 1 is the a-posteriori variance factor (the lines' reduced χ²
   at the final pose, SRT3D's pixel independence being optimistic), so the covariance
   (Jᵀ W J / k + Σ_p⁻¹)⁻¹ grows when the image fits worse than its model says.
5. **Decision** (:func:`decide`). The refined pose is kept only if the image agrees with the
   prior: the correction's Mahalanobis distance under Σ_p is within the χ²₆ quantile, enough
   lines were valid, and the final lines separate foreground from background (mean contrast
   of p_f across the contour, and the share of lines whose two sides are told apart). A hand, smoke
   or blur over the object breaks the last two; the chain's pose is then kept and the frame is
   flagged.

Directions that silhouettes do not observe (the rotation of a surface of revolution about its
axis; depth in a single view, weakly) are held by the prior alone: the covariance shows it.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import RefineError

@dataclass(frozen=True)
class RegionParams:
    """Parameters of the region model and the optimiser (pixel units unless named)."""

    n_lines: int = 300                 # correspondence lines per view (about)
    function_length: int = 8           # segments of the smoothed step (SRT3D default 8)
    distribution_length: int = 12      # candidate contour positions per line (SRT3D default 12)
    amplitude: float = 0.36            # α of the smoothed step (SRT3D default 0.36)
    slope: float = 1.0                 # s of the smoothed step, segments (SRT3D default 0: sharp; the frames' edges are blurred)
    schedule: tuple = ((4, 2), (2, 1, 1), (1, 1))   # scales per render: render, steps at 4 and 2 px, render, …
    bins: int = 16                     # histogram bins per colour channel (a power of 2, ≤ 64)
    skip_px: float = 2.0               # line pixels next to the contour left out of the histograms
    band_px: float = 18.0              # line pixels used for the histograms, each side
    local_window: int = 0              # local colour models: lines within this many places along the contour
    local_blend: float = 0.2           # weight of the global histograms in the local models
    border_px: int = 4                 # contour points this close to the image border are skipped
    blur_px: float = 1.2               # σ of the mask blur that gives normals and sub-pixel contours
    min_inside_px: int = 3             # a line needs the object this thick along its normal
    min_lines: int = 24                # fewer valid lines over all views: kept
    chi2_p: float = 0.999              # χ²₆ quantile of the Mahalanobis test on the correction
    min_contrast: float = 0.5          # mean over lines of p_f(inside) − p_f(outside): below, kept
    min_good_share: float = 0.8        # share of lines with contrast ≥ 0.5: below, kept
    max_variance_factor: float = 25.0  # reduced χ² of the lines above this: kept (model broken)
    kept_rows_only: bool = True        # deinterlaced frames (rebuilt_rows): lines read the kept field's rows only
    edge: bool = True                  # scale-1 steps: the contour's offset from the image's colour edge (edge_offsets)
    edge_sigma_px: float = 0.7         # σ of the Gaussian that smooths the edge profile's derivative
    edge_search_px: float = 3.0        # the edge is searched this far either side of the projected contour
    edge_plateau_px: float = 3.0       # the fg / bg colours are the line's means beyond this distance …
    edge_band_px: float = 8.0          # … up to this one (within the object / background run)
    edge_min_contrast: float = 12.0    # fg − bg colour distance (BGR levels) below which a line keeps the region mean
    edge_max_jump_px: float = 1.5      # an edge farther from the region mean is another edge: region mean kept

    def __post_init__(self):
        if self.bins not in (2, 4, 8, 16, 32, 64):
            raise RefineError(f"bins: expected a power of 2 from 2 to 64, got {self.bins}")
        if self.function_length < 2 or self.function_length % 2 or self.distribution_length < 2:
            raise RefineError("function_length must be even and ≥ 2, distribution_length ≥ 2")
        if not 0 < self.amplitude < 0.5:
            raise RefineError(f"amplitude: expected 0 < α < 0.5, got {self.amplitude}")
        if not self.schedule or any(not g or any(int(s) < 1 for s in g) for g in self.schedule):
            raise RefineError(f"schedule: expected groups of scales ≥ 1, got {self.schedule}")
        if not (self.edge_sigma_px > 0 and self.edge_search_px > 0 and 0 < self.edge_plateau_px < self.edge_band_px):
            raise RefineError("edge: expected edge_sigma_px, edge_search_px > 0 and 0 < edge_plateau_px < edge_band_px")


@dataclass
class View:
    """One camera's image of the object: ``image`` (H, W, 3) uint8 BGR; ``K`` (3, 3), ``dist``
    (n,) of the labelled image (what ``cv2.projectPoints`` takes); ``T_view_ref`` (4, 4): the
    reference frame (the frame of the refined pose, e.g. the left camera) in this view's
    labelled-image frame (rectification rotation included); ``name`` for messages; ``field``:
    None, or 0 / 1 when the image is a deinterlaced frame that kept its even / odd rows (the
    other rows interpolated): the lines then read the kept rows only (:func:`line_posteriors`)."""

    image: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    T_view_ref: np.ndarray
    name: str = ""
    field: int = None


@dataclass
class Lines:
    """Correspondence lines of one view: ``center`` (n, 2) px, ``normal`` (n, 2) unit outward,
    ``point`` (n, 3) the contour's 3-D point in the view's frame (m), ``inside`` / ``outside``
    (n,) px of object / non-object along the line (up to band_px)."""

    center: np.ndarray
    normal: np.ndarray
    point: np.ndarray
    inside: np.ndarray = None
    outside: np.ndarray = None

    def __len__(self):
        return len(self.center)


@dataclass
class LineStats:
    """Per-line results at one scale: ``mean`` (n,) px and ``variance`` (n,) px² of the contour's
    offset along the outward normal, ``contrast`` (n,) mean p_f inside minus mean p_f outside."""

    mean: np.ndarray
    variance: np.ndarray
    contrast: np.ndarray


@dataclass
class RefineOutcome:
    """Result of :func:`refine_pose`.

    T: (4, 4) refined T_ref_obj (the prior when not ``refined``); T_estimate: the optimiser's
    pose even when it was not kept; covariance: (6, 6) of T (perturbation convention,
    reference frame); the prior's own where not refined; correction: pose_delta(T_estimate,
    T_prior) (6,); mahalanobis: √(correctionᵀ Σ_p⁻¹ correction); n_lines per view; contrast and
    good_share (final lines, all views); variance_factor k; refined (bool) and reason (text);
    per_view: per view dict(n_lines, contrast, good_share); iterations: Newton steps made;
    prior_models: per view the :class:`ColorModel` built at the prior's render (what the image's
    own segmentation is judged with).
    """

    T: np.ndarray
    T_estimate: np.ndarray
    covariance: np.ndarray
    correction: np.ndarray
    mahalanobis: float
    n_lines: list
    contrast: float
    good_share: float
    variance_factor: float
    refined: bool
    reason: str
    per_view: list = field(default_factory=list)
    iterations: int = 0
    prior_models: list = field(default_factory=list)


# --------------------------------------------------------------------------- lines
def contour_lines(ids, depth, obj_id, K, dist, n_lines=300, border_px=4, blur_px=1.2, occluder_tol_m=1e-3):
    """Correspondence lines of one object in one rendered view.

    ids: (H, W) uint16 instance mask (0 = background); depth: (H, W) float32 z-depth (m, 0 where
    nothing), both as :class:`pipelines.render.labels.FrameLabels` gives them; obj_id: the
    object's id; K, dist: the labelled image's intrinsics and distortion (OpenCV); n_lines:
    about this many lines, spread evenly along the contour; border_px: skip contour pixels this
    close to the image border; blur_px: σ (px) of the blur that gives normals and the sub-pixel
    contour; occluder_tol_m: another object just outside the contour hides this one's edge unless
    it is at least this much farther. Returns :class:`Lines` (``point`` in the view's frame, m).
    Method: SRT3D's correspondence lines (Stoiber et al., IJCV 2022), taken from the rendered
    silhouette instead of a precomputed viewpoint model.
    """
    import cv2
    from scipy.special import ndtri
    H, W = ids.shape
    m = (ids == obj_id)
    empty = Lines(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 3)))
    if not m.any():
        return empty
    m8 = m.astype(np.uint8)
    contours, _ = cv2.findContours(m8, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return empty
    pts = np.concatenate([c.reshape(-1, 2) for c in contours if len(c) >= 8] or [np.zeros((0, 2), np.int32)])
    if len(pts) == 0:
        return empty
    x, y = pts[:, 0], pts[:, 1]
    keep = (x >= border_px) & (x < W - border_px) & (y >= border_px) & (y < H - border_px)
    x, y = x[keep], y[keep]
    if len(x) == 0:
        return empty
    blur = cv2.GaussianBlur(m8.astype(np.float32), (0, 0), blur_px)
    gx = cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)
    g = np.stack([-gx[y, x], -gy[y, x]], axis=1).astype(np.float64)
    norm = np.linalg.norm(g, axis=1)
    ok = norm > 1e-6
    x, y, g, norm = x[ok], y[ok], g[ok], norm[ok]
    n = g / norm[:, None]
    v = np.clip(blur[y, x].astype(np.float64), 0.5, 0.98)
    c = np.stack([x, y], axis=1) + n * (blur_px * ndtri(v))[:, None]
    # the edge must be this object's: the pixel just outside is background or a farther object
    z = depth[y, x].astype(np.float64)
    valid = z > 0
    for step in (1.5, 3.0):
        q = np.rint(c + n * step).astype(np.int64)
        qx, qy = np.clip(q[:, 0], 0, W - 1), np.clip(q[:, 1], 0, H - 1)
        other = ids[qy, qx]
        behind = (other == 0) | ((other != obj_id) & (depth[qy, qx] > z + occluder_tol_m))
        valid &= behind if step < 2 else (behind | (other == obj_id))
    x, y, c, n, z = x[valid], y[valid], c[valid], n[valid], z[valid]
    if len(x) == 0:
        return empty
    stride = max(1, int(round(len(x) / max(n_lines, 1))))
    sel = np.arange(0, len(x), stride)
    c, n, z = c[sel], n[sel], z[sel]
    xn = cv2.undistortPoints(c.reshape(-1, 1, 2).astype(np.float64), K, dist).reshape(-1, 2)
    X = np.column_stack([xn * z[:, None], z])
    return Lines(c, n, X)


def rebuilt_rows(image) -> int:
    """The field a deinterlacer kept in ``image`` (H, W[, C]), as :class:`View` takes it: 0 when
    every odd interior row is the rounded mean of the even rows above and below it (the even rows
    kept, the odd ones rebuilt, as :func:`pipelines.video.deinterlace.deinterlace` with
    keep='top' does), 1 when every even interior row is that of the odd rows, else None."""
    a = np.asarray(image)
    if a.ndim < 2 or a.shape[0] < 6:
        return None
    r = a[:4].astype(np.float64)
    f = None
    for kept in (0, 1):
        if not np.array_equal(r[kept + 1], np.rint(0.5 * (r[kept] + r[kept + 2]))):
            continue                                   # one row decides most frames without the whole image
        f = a.astype(np.float64) if f is None else f
        mid = f[kept + 1:-1:2]
        n = len(mid)
        guess = np.rint(0.5 * (f[kept:kept + 2 * n:2] + f[kept + 2:kept + 2 + 2 * n:2]))
        if n and np.array_equal(mid, guess) and not np.array_equal(f[kept::2][:n], mid):
            return kept
    return None


def _posterior_table(h_f, h_b):
    """p_f = h_f / (h_f + h_b) per colour bin (float32), 0.5 for colours neither histogram saw."""
    tot = h_f + h_b
    return np.where(tot > 0, h_f / np.where(tot > 0, tot, 1), 0.5).astype(np.float32)


def _histogram_index(pixels, bins):
    """Histogram bin of BGR uint8 pixels (..., 3): b·bins² + g·bins + r after dropping low bits."""
    shift = 8 - int(round(math.log2(bins)))
    p = pixels.astype(np.int32) >> shift
    return (p[..., 0] * bins + p[..., 1]) * bins + p[..., 2]


def _nearest(image_shape, pos):
    """Integer pixel (x, y) of positions (..., 2) and whether they lie in the image."""
    H, W = image_shape[:2]
    q = np.rint(pos).astype(np.int64)
    inside = (q[..., 0] >= 0) & (q[..., 0] < W) & (q[..., 1] >= 0) & (q[..., 1] < H)
    return np.clip(q[..., 0], 0, W - 1), np.clip(q[..., 1], 0, H - 1), inside


@dataclass
class ColorModel:
    """Colour models of one view: global foreground / background histograms ``h_f``, ``h_b``
    (bins³,) each summing to 1 (or 0), and per line the local posterior table ``local`` (n, bins³)
    float32: p_f of each colour bin from the histograms of the lines within ``window`` places
    along the contour, blended with the global ones."""

    h_f: np.ndarray
    h_b: np.ndarray
    local: np.ndarray
    bins: int


def color_histograms(image, lines, ids, obj_id, bins=16, skip_px=2.0, band_px=18.0, window=8, blend=0.2):
    """Foreground and background colour models from the pixels along correspondence lines.

    image: (H, W, 3) uint8; lines: :class:`Lines` in contour order (sets ``lines.inside`` /
    ``lines.outside``, the object / non-object run lengths in px); ids, obj_id: the rendered mask
    that says where the object is. Pixels at 1-px steps from ``skip_px`` to ``band_px`` along
    −normal (foreground, while the mask is the object) and +normal (background, until the object
    comes back); ``skip_px`` ≥ 2 leaves out the pixels that mix both. Global histograms as SRT3D
    (Stoiber et al., IJCV 2022) builds them; local ones per line from the lines within ``window``
    places along the contour, as RBOT's local region histograms (Tjaden et al., TPAMI 2019) handle
    shading that changes along the contour (the dark side of a lit cylinder), blended with the
    global ones at weight ``blend``. Returns :class:`ColorModel`.
    """
    n, B = len(lines), bins ** 3
    steps = np.arange(skip_px, band_px + 1e-9, 1.0)
    if n == 0:
        lines.inside, lines.outside = np.zeros(0), np.zeros(0)
        return ColorModel(np.zeros(B), np.zeros(B), np.zeros((0, B), np.float32), bins)
    counts = []
    for sign in (-1.0, 1.0):
        pos = lines.center[:, None, :] + sign * lines.normal[:, None, :] * steps[None, :, None]
        qx, qy, inside = _nearest(image.shape, pos)
        is_obj = ids[qy, qx] == obj_id
        run = np.cumprod((is_obj if sign < 0 else ~is_obj) & inside, axis=1).astype(bool)
        if sign < 0:
            lines.inside = run.sum(axis=1) + skip_px - 1
        else:
            lines.outside = run.sum(axis=1) + skip_px - 1
        idx = _histogram_index(image[qy, qx], bins) + (np.arange(n) * B)[:, None]
        counts.append(np.bincount(idx[run], minlength=n * B).reshape(n, B).astype(np.float32) if window > 0 else
                      np.bincount(idx[run] % B, minlength=B).astype(np.float32)[None, :])
    glob = [c.sum(axis=0, dtype=np.float64) for c in counts]
    glob = [g / g.sum() if g.sum() > 0 else g for g in glob]
    if window <= 0:                       # global models only: one table for every line
        lut = _posterior_table(glob[0], glob[1])
        return ColorModel(glob[0], glob[1], lut[None, :], bins)
    loc = []
    for c, g in zip(counts, glob):
        cs = np.concatenate([np.zeros((1, B), np.float32), np.cumsum(c, axis=0)])
        lo = np.clip(np.arange(n) - window, 0, n)
        hi = np.clip(np.arange(n) + window + 1, 0, n)
        w = cs[hi] - cs[lo]
        tot = w.sum(axis=1, keepdims=True)
        loc.append(np.where(tot > 0, w / np.maximum(tot, 1), 0) + np.float32(blend) * g.astype(np.float32))
    local = _posterior_table(loc[0], loc[1])
    return ColorModel(glob[0], glob[1], local, bins)


def posterior_image(image, h_f, h_b, bins=16, roi=None):
    """Pixel-wise foreground posterior p_f = h_f / (h_f + h_b) (0.5 where both are 0) of
    ``image`` (H, W, 3) uint8, float32 (H, W); only inside ``roi`` (x0, y0, x1, y1) when given
    (0.5 elsewhere)."""
    H, W = image.shape[:2]
    x0, y0, x1, y1 = (0, 0, W, H) if roi is None else roi
    lut = _posterior_table(h_f, h_b)
    P = np.full((H, W), 0.5, np.float32)
    if x1 > x0 and y1 > y0:
        P[y0:y1, x0:x1] = lut[_histogram_index(image[y0:y1, x0:x1], bins)]
    return P


def line_posteriors(image, model, centers, normals, t, field=None):
    """p_f (n, len(t)) along lines: at centres (n, 2) + t · normals (n, 2), bilinear between the
    four pixels around each sample, each pixel's p_f from its line's local table
    (:class:`ColorModel`); 0.5 outside the image. field: None (every row is a camera row), or 0 / 1
    for a deinterlaced frame that kept the even / odd rows: only those rows are read, and p_f is
    interpolated between them (the rebuilt rows' colours are mixtures of their neighbours', and a
    mixed colour's p_f is not the mix of theirs)."""
    H, W = image.shape[:2]
    n = len(centers)
    pos = centers[:, None, :] + normals[:, None, :] * t[None, :, None]
    x0 = np.floor(pos[..., 0]).astype(np.int64)
    fx = pos[..., 0] - x0
    if field is None:
        y0 = np.floor(pos[..., 1]).astype(np.int64)
        fy, ystep = pos[..., 1] - y0, 1
    else:
        yf = (pos[..., 1] - field) / 2.0
        j0 = np.floor(yf)
        fy, ystep = yf - j0, 2
        y0 = (2 * j0 + field).astype(np.int64)
    rows = np.arange(n)[:, None]
    out = np.zeros(pos.shape[:2])
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        x, y = x0 + dx, y0 + dy * ystep
        inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
        b = _histogram_index(image[np.clip(y, 0, H - 1), np.clip(x, 0, W - 1)], model.bins)
        out += w * np.where(inside, model.local[rows, b] if model.local.shape[0] == n else model.local[0][b], 0.5)
    return out


def step_function(params):
    """(h_f, h_b): the smoothed step at the F segment centres x_m = m − (F − 1)/2 (segments):
    h_f = ½ − α tanh(x / 2s), or ½ − α sign(x) for s = 0 (SRT3D, Stoiber et al. 2022, eq. of the
    smoothed step function)."""
    F = params.function_length
    xm = np.arange(F) - (F - 1) / 2.0
    hf = 0.5 - params.amplitude * (np.sign(xm) if params.slope == 0 else np.tanh(xm / (2.0 * params.slope)))
    return hf, 1.0 - hf


def line_distributions(image, model, lines, scale, params, field=None):
    """Posterior over the contour's position along each line, at one scale.

    image: (H, W, 3) uint8; model: its :class:`ColorModel`; lines: :class:`Lines` (centre and
    outward normal, in the model's line order); scale: pixels per segment; params:
    :class:`RegionParams`. The line has M = F + D − 1 segments of ``scale`` samples at 1-px
    spacing (:func:`line_posteriors`), centred on the line centre; a segment's foreground
    probability is the normalised product of its samples'; candidate contour positions are the D
    segment boundaries d_i = (i − (D − 1)/2)·scale px, each with the likelihood
    Π_m [h_f(x_m) P_f(i + m) + h_b(x_m) P_b(i + m)] over the F segments around it (SRT3D,
    Stoiber et al., IJCV 2022). Returns :class:`LineStats` (mean and variance in px, px²; the
    variance at least SRT3D's floor 1 / (2 atanh(2α)²) segments²; contrast from the samples).
    field: the kept rows of a deinterlaced frame (:func:`line_posteriors`), None for all rows.
    """
    n = len(lines)
    F, D = params.function_length, params.distribution_length
    M = F + D - 1
    N = M * scale
    if n == 0:
        z = np.zeros(0)
        return LineStats(z, z.copy(), z.copy())
    t = np.arange(N) + 0.5 - N / 2.0
    pf = np.clip(line_posteriors(image, model, lines.center, lines.normal, t, field), 1e-3, 1 - 1e-3)
    lr = (np.log(pf) - np.log1p(-pf)).reshape(n, M, scale).sum(axis=2)
    Pf = 1.0 / (1.0 + np.exp(-np.clip(lr, -50, 50)))
    hf, hb = step_function(params)
    win = np.lib.stride_tricks.sliding_window_view(Pf, F, axis=1)       # (n, D, F)
    logp = np.log(win * hf + (1.0 - win) * hb).sum(axis=2)
    logp -= logp.max(axis=1, keepdims=True)
    p = np.exp(logp)
    p /= p.sum(axis=1, keepdims=True)
    d = (np.arange(D) - (D - 1) / 2.0) * scale
    mean = p @ d
    var = (p * (d[None, :] - mean[:, None]) ** 2).sum(axis=1)
    floor = 1.0 / (2.0 * math.atanh(2.0 * params.amplitude) ** 2) * scale ** 2
    half = N // 2
    contrast = pf[:, :half].mean(axis=1) - pf[:, N - half:].mean(axis=1)
    return LineStats(mean, np.maximum(var, floor), contrast)


def edge_offsets(image, lines, params, field=None):
    """Sub-pixel offset of the image's object/background colour edge along each line.

    image: (H, W, 3) uint8 (or float32); lines: :class:`Lines` (centre, outward unit normal;
    ``inside`` / ``outside`` object / background run lengths in px, as :func:`color_histograms`
    sets them); params: :class:`RegionParams` (``edge_*``); field: the kept rows of a
    deinterlaced frame (read alone, bilinear between them), None for all rows. Returns (offset
    (n,) px along the outward normal, valid (n,) bool).

    Method: the moving-edge search along the contour normal of RAPiD (Harris & Stennett, "RAPiD -
    a video rate object tracker", BMVC 1990; Drummond & Cipolla, TPAMI 24(7), 2002), with the
    colour profile c(t) sampled every 0.5 px and projected on the line's own fg − bg colour
    difference d = c̄_in − c̄_out (means over ``edge_plateau_px`` … ``edge_band_px`` each side):
    a(t) = (c(t) − c̄_out)·d / |d|² (1 inside, 0 outside). The edge is the maximum of −a′(t),
    Gaussian-smoothed (σ ``edge_sigma_px``), nearest the centre within ±``edge_search_px`` among
    the maxima at least half the largest one, refined by a parabola through the three samples
    around it. A symmetric blur leaves the maximum on the edge, where a colour classifier's
    contour posterior moves with the colours' overlap. Lines whose fg and bg colours differ by
    less than ``edge_min_contrast`` or without a maximum are not valid.
    """
    import cv2
    from scipy.ndimage import gaussian_filter1d
    n = len(lines)
    if n == 0:
        return np.zeros(0), np.zeros(0, bool)
    dt = 0.5
    R, T0, Wd = params.edge_band_px, params.edge_plateau_px, params.edge_search_px
    t = np.arange(-R - dt, R + dt + 1e-9, dt)
    pos = lines.center[:, None, :] + lines.normal[:, None, :] * t[None, :, None]
    img = image if image.dtype == np.float32 else image.astype(np.float32)
    mx, my = pos[..., 0].astype(np.float32), pos[..., 1].astype(np.float32)
    if field is not None:
        img, my = img[field::2], ((pos[..., 1] - field) / 2.0).astype(np.float32)
    c = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    ins = np.minimum(lines.inside, R)[:, None] if lines.inside is not None else R
    out = np.minimum(lines.outside, R)[:, None] if lines.outside is not None else R
    w_in = ((t <= -T0) & (t >= -ins)).astype(np.float64)
    w_out = ((t >= T0) & (t <= out)).astype(np.float64)
    ok = (w_in.sum(axis=1) > 0) & (w_out.sum(axis=1) > 0)
    c_in = np.einsum("nt,ntc->nc", w_in, c) / np.maximum(w_in.sum(axis=1), 1)[:, None]
    c_out = np.einsum("nt,ntc->nc", w_out, c) / np.maximum(w_out.sum(axis=1), 1)[:, None]
    d = c_in - c_out
    d2 = (d * d).sum(axis=1)
    ok &= d2 >= params.edge_min_contrast ** 2
    a = np.einsum("ntc,nc->nt", c - c_out[:, None, :], d) / np.maximum(d2, 1e-9)[:, None]
    g = gaussian_filter1d(-np.gradient(a, dt, axis=1), params.edge_sigma_px / dt, axis=1, mode="nearest")
    k = np.arange(1, len(t) - 1)
    peak = (g[:, k] > g[:, k - 1]) & (g[:, k] >= g[:, k + 1]) & (np.abs(t[k]) <= Wd)[None, :]
    gk = np.where(peak, g[:, k], -np.inf)
    peak &= gk >= 0.5 * gk.max(axis=1, keepdims=True)
    peak &= g[:, k] > 0
    ok &= peak.any(axis=1)
    j = k[np.argmin(np.where(peak, np.abs(t[k])[None, :], np.inf), axis=1)]
    rows = np.arange(n)
    gm, g0, gp = g[rows, j - 1], g[rows, j], g[rows, j + 1]
    den = gm - 2 * g0 + gp
    off = np.where(den < 0, 0.5 * (gm - gp) / np.where(den < 0, den, -1.0), 0.0)
    return t[j] + np.clip(off, -0.5, 0.5) * dt, ok


# --------------------------------------------------------------------------- optimiser
def _project(view, X_ref):
    """Pixels (n, 2) of reference-frame points X_ref (n, 3) in ``view`` and d(uv)/d(X_view) (n, 2, 3)."""
    import cv2
    R, t = view.T_view_ref[:3, :3], view.T_view_ref[:3, 3]
    Xv = X_ref @ R.T + t
    uv, jac = cv2.projectPoints(Xv.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), view.K, view.dist)
    A = jac[:, 3:6].reshape(-1, 2, 3)
    return uv.reshape(-1, 2), A


def _line_jacobian(view, T, X_obj, normal):
    """Offsets along the normals of the projected points (n,) and their Jacobian (n, 6) with
    respect to the perturbation δ of T_ref_obj (reference axes, left, decoupled)."""
    X_ref = X_obj @ T[:3, :3].T + T[:3, 3]
    uv, A = _project(view, X_ref)
    g = np.einsum("ni,nij->nj", normal, A) @ view.T_view_ref[:3, :3]      # d(offset)/dX_ref
    J = np.concatenate([g, np.cross(X_ref - T[:3, 3], g)], axis=1)
    return uv, J


@dataclass
class _ViewState:
    view: View
    lines: Lines
    X_obj: np.ndarray
    model: ColorModel
    image_f: np.ndarray = None


def _prepare(view, T, ids, depth, obj_id, params):
    """Lines (in the object frame too) and colour models of one view rendered at pose T."""
    lines = contour_lines(ids, depth, obj_id, view.K, view.dist, params.n_lines, params.border_px, params.blur_px)
    model = color_histograms(view.image, lines, ids, obj_id, params.bins, params.skip_px, params.band_px,
                             params.local_window, params.local_blend)
    ok = lines.inside >= params.min_inside_px if len(lines) else np.zeros(0, bool)
    lines = Lines(lines.center[ok], lines.normal[ok], lines.point[ok], lines.inside[ok], lines.outside[ok])
    model.local = model.local[ok] if model.local.shape[0] == len(ok) else model.local
    T_view_obj = view.T_view_ref @ T
    X_obj = geometry.transform_points(geometry.invert_transform(T_view_obj), lines.point) if len(lines) else \
        np.zeros((0, 3))
    return _ViewState(view, lines, X_obj, model, view.image.astype(np.float32) if params.edge else None)


def _stats_at(state, T, scale, params):
    """Line centres re-projected at pose T, the Jacobian of their offsets, and the lines'
    :class:`LineStats` at ``scale``."""
    uv, J = _line_jacobian(state.view, T, state.X_obj, state.lines.normal)
    moved = Lines(uv, state.lines.normal, state.lines.point, state.lines.inside, state.lines.outside)
    st = line_distributions(state.view.image, state.model, moved, scale, params, state.view.field)
    if params.edge and scale == 1:
        e, ok = edge_offsets(state.image_f, moved, params, state.view.field)
        ok &= np.abs(e - st.mean) <= params.edge_max_jump_px
        st.mean = np.where(ok, e, st.mean)
    return uv, J, st


def refine_pose(views, T_prior, cov_prior, render, obj_id, params=None):
    """Maximum a posteriori pose of one object from its silhouettes in one or more views.

    views: list of :class:`View`; T_prior: (4, 4) T_ref_obj from the tracker chain (m);
    cov_prior: (6, 6) its covariance (m², rad²; :mod:`pipelines.geometry` perturbation in the
    reference frame); render: callable T_ref_obj → [(ids (H, W) uint16, depth (H, W) float32)]
    per view (the label renderer's mask and depth, other objects at their own poses); obj_id:
    the object's mask id; params: :class:`RegionParams`. Returns :class:`RefineOutcome`.

    Method (module docstring): per group of ``params.schedule``, render at the current pose and
    build lines, histograms and posteriors; per scale of the group, re-project the lines' 3-D
    points, compute each line's contour posterior (SRT3D, Stoiber et al., IJCV 2022) and take one
    Gauss–Newton step on the lines of all views plus the Gaussian prior. A last render at the
    result gives the final lines, the variance factor, the covariance and the decision
    (:func:`decide`).
    """
    params = params or RegionParams()
    T_prior = geometry.check_transform(T_prior, name="T_prior")
    cov_prior = geometry.check_covariance(cov_prior, name="prior covariance")
    try:
        info_prior = np.linalg.inv(cov_prior)
    except np.linalg.LinAlgError:
        raise RefineError("the prior covariance is singular; give every direction a σ > 0") from None
    T = T_prior.copy()
    steps, prior_models = 0, None
    for group in params.schedule:
        states = [_prepare(v, T, ids, dep, obj_id, params) for v, (ids, dep) in zip(views, render(T))]
        prior_models = prior_models or [s.model for s in states]
        if sum(len(s.lines) for s in states) < params.min_lines:
            break
        for scale in group:
            Hm = info_prior.copy()
            b = info_prior @ geometry.pose_delta(T, T_prior)
            for s in states:
                if not len(s.lines):
                    continue
                uv, J, st = _stats_at(s, T, int(scale), params)
                w = 1.0 / st.variance
                r = -st.mean                                  # offset of the projection from the contour
                Hm += (J * w[:, None]).T @ J
                b += J.T @ (w * r)
            delta = -np.linalg.solve(Hm, b)
            T = geometry.perturb(T, delta)
            steps += 1
    out = _finish(views, T, T_prior, cov_prior, info_prior, render, obj_id, params, steps)
    out.prior_models = prior_models or []
    return out


def _finish(views, T, T_prior, cov_prior, info_prior, render, obj_id, params, steps):
    """Final lines at pose T: variance factor, covariance, contrast and the decision."""
    states = [_prepare(v, T, ids, dep, obj_id, params) for v, (ids, dep) in zip(views, render(T))]
    Hd = np.zeros((6, 6))
    chi2, n_all, contrast, per_view = 0.0, 0, [], []
    for s in states:
        if not len(s.lines):
            per_view.append({"n_lines": 0, "contrast": float("nan"), "good_share": float("nan")})
            continue
        _, J, st = _stats_at(s, T, 1, params)
        w = 1.0 / st.variance
        Hd += (J * w[:, None]).T @ J
        chi2 += float(np.sum(st.mean ** 2 * w))
        n_all += len(s.lines)
        contrast.append(st.contrast)
        per_view.append({"n_lines": len(s.lines), "contrast": float(np.mean(st.contrast)),
                         "good_share": float(np.mean(st.contrast >= 0.5))})
    k = max(1.0, chi2 / max(n_all - 6, 1)) if n_all > 6 else float("inf")
    cov = np.linalg.inv(Hd / k + info_prior) if np.isfinite(k) else cov_prior.copy()
    cov = 0.5 * (cov + cov.T)
    allc = np.concatenate(contrast) if contrast else np.zeros(0)
    c_mean = float(np.mean(allc)) if allc.size else float("nan")
    good = float(np.mean(allc >= 0.5)) if allc.size else float("nan")
    correction = geometry.pose_delta(T, T_prior)
    maha = float(np.sqrt(correction @ info_prior @ correction))
    refined, reason = decide(maha, n_all, c_mean, good, k, params)
    return RefineOutcome(T=T if refined else T_prior.copy(), T_estimate=T, covariance=cov if refined else cov_prior.copy(),
                         correction=correction, mahalanobis=maha, n_lines=[len(s.lines) for s in states],
                         contrast=c_mean, good_share=good, variance_factor=float(k), refined=refined, reason=reason,
                         per_view=per_view, iterations=steps)


def decide(mahalanobis, n_lines, contrast, good_share, variance_factor, params=None):
    """Keep the refined pose or the chain's: (refined, reason).

    mahalanobis: √(δᵀ Σ_p⁻¹ δ) of the correction δ; n_lines: valid lines over all views;
    contrast, good_share: mean contrast of the final lines and the share of lines with contrast
    ≥ 0.5; variance_factor: their reduced χ². The chain's pose is kept (refined False) when
    there are fewer than ``min_lines`` lines, the contrast or the good share is below its
    minimum (the object's colours are not told from the background along the contour: an
    occluder, smoke, blur), the reduced χ² exceeds ``max_variance_factor``, or the correction lies
    beyond the χ²₆ quantile ``chi2_p`` of the prior (the image disagrees with the chain beyond
    its uncertainty).
    """
    from scipy.stats import chi2
    params = params or RegionParams()
    if n_lines < params.min_lines:
        return False, f"too few contour lines ({n_lines} < {params.min_lines})"
    if not contrast >= params.min_contrast:
        return False, f"poor fg/bg separation (contrast {contrast:.2f} < {params.min_contrast})"
    if not good_share >= params.min_good_share:
        return False, f"contour not found on {100 * (1 - good_share):.0f} % of the lines (occluded?)"
    if not variance_factor <= params.max_variance_factor:
        return False, f"lines fit badly (reduced chi2 {variance_factor:.1f})"
    limit = math.sqrt(chi2.ppf(params.chi2_p, 6))
    if mahalanobis > limit:
        return False, f"correction beyond the prior ({mahalanobis:.2f} sigma > {limit:.2f})"
    return True, "refined"
