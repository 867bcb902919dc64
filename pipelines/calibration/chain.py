"""Sensitivity of a chain of transforms: how each link's uncertainty reaches the end.

A chain is a list of links L_1 … L_n, each a stored rigid transform T_k with a 6×6 covariance
(the :mod:`pipelines.geometry` convention: δ = [δt, δφ], parent frame, left, decoupled) and an
``inverse`` flag: L_k = T_k, or T_k⁻¹ when flagged. The covariance always describes the stored
T_k; inversion is propagated exactly at first order. The composed transform reads left to right,
``T_first_last = L_1 L_2 … L_n``, and a target point p (in the last frame, e.g. a tool tip) maps
to ``C p`` in the first frame.

First order. A perturbation of T_k is a left twist ξ = P(t_k) δ_k with
P(t) = [[I, [t]×], [0, I]] (ξ = [ρ, φ], E ≈ I + ξ^). Inverting flips it to the right:
ξ_L = −Ad(L_k) ξ_T. Moving it to the front of the chain conjugates it by the prefix
A_k = L_1 … L_{k−1}: ξ_C = Ad(A_k) ξ_L, Ad(A) = [[R_A, [t_A]× R_A], [0, R_A]]. Back in the
toolkit's convention δ_C = P(t_C)⁻¹ ξ_C. So δ_C = Σ_k J_k δ_k with
J_k = P(t_C)⁻¹ Ad(A_k) [−Ad(L_k)] P(t_k) (the bracket only for inverted links), and, links being
independent, Cov(δ_C) = Σ_k J_k Σ_k J_kᵀ. The target moves by
dp = [I, −[R_C p]×] δ_C. Each link's share of the translation variance at the target is
trace(its term of Cov(p)) / trace(Cov(p)); its share of the rotation variance is the same with
the rotation block of Cov(δ_C). Shares sum to 1 (all are 0 when the chain is exact). Reference:
Barfoot and Furgale, "Associating uncertainty with three-dimensional poses for use in estimation
problems", IEEE T-RO 30(3), 2014 (first-order compounding of poses).

Monte-Carlo check: each link is perturbed by a sample of N(0, Σ_k) (``geometry.perturb``),
inverted where flagged and composed; the empirical covariances of the target point and of
δ_C = pose_delta(C', C) are compared with the first-order ones (trace ratios).

The chain YAML format is :mod:`pipelines.io.chain_yaml`; the ``analyze chain`` workflow (files in,
report out) is :mod:`pipelines.calibration.chain_files`.
"""

from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import CalibrationError, GeometryError
from ..io import TransformRecord


# --------------------------------------------------------------------------- links
@dataclass
class ChainLink:
    """One link: the stored transform ``matrix`` = T_parent_child (4×4, m), its ``covariance`` (6×6,
    m² and rad², geometry.perturb convention, for the stored transform) and ``inverse`` (use
    T⁻¹ in the chain). ``parent``/``child`` name the stored transform's frames ('' if unknown);
    ``source`` says where it came from."""

    matrix: np.ndarray
    covariance: np.ndarray
    name: str = "link"
    inverse: bool = False
    parent: str = ""
    child: str = ""
    source: str = ""

    def __post_init__(self):
        try:
            self.matrix = geometry.check_transform(self.matrix, name=f"link {self.name!r} matrix")
            self.covariance = geometry.check_covariance(self.covariance, name=f"link {self.name!r}: covariance")
        except GeometryError as e:
            raise CalibrationError(str(e)) from None
        self.inverse = bool(self.inverse)

    @classmethod
    def from_sigmas(cls, matrix, sigma_translation_m, sigma_rotation_rad, **kw):
        """A link with independent per-axis σ: translation (3,) m and rotation (3,) rad (a scalar
        means all three axes), in the stored transform's parent frame."""
        st = np.broadcast_to(np.asarray(sigma_translation_m, dtype=np.float64), (3,))
        sr = np.broadcast_to(np.asarray(sigma_rotation_rad, dtype=np.float64), (3,))
        if not (np.all(np.isfinite(st)) and np.all(np.isfinite(sr)) and np.all(st >= 0) and np.all(sr >= 0)):
            raise CalibrationError(f"link {kw.get('name', 'link')!r}: sigmas must be finite and >= 0, got "
                                   f"translation {st.tolist()} m, rotation {sr.tolist()} rad")
        return cls(matrix=matrix, covariance=geometry.pose_covariance(st, sr), **kw)

    @classmethod
    def from_record(cls, record, name=None, inverse=False, source=""):
        """A link from a :class:`TransformRecord` with a covariance (e.g. read from a transform YAML)."""
        if record.transform_type != "rigid":
            raise CalibrationError(f"link {name!r}: a chain needs rigid transforms, got {record.transform_type!r}")
        if record.covariance is None:
            raise CalibrationError(f"link {name!r}: the transform has no covariance")
        return cls(matrix=record.matrix, covariance=record.covariance, name=name or f"{record.parent}->{record.child}",
                   inverse=inverse, parent=record.parent, child=record.child, source=source)

    @property
    def effective(self):
        """The transform used in the chain: matrix, or its inverse when ``inverse``."""
        return geometry.invert_transform(self.matrix) if self.inverse else self.matrix

    @property
    def frames(self):
        """(from, to) frame names of the effective transform T_from_to."""
        return (self.child, self.parent) if self.inverse else (self.parent, self.child)

    @property
    def sigma_translation_m(self):
        return np.sqrt(np.diag(self.covariance)[:3])

    @property
    def sigma_rotation_rad(self):
        return np.sqrt(np.diag(self.covariance)[3:])


@dataclass
class Chain:
    """A chain of :class:`ChainLink` (e.g. read by :func:`pipelines.calibration.chain_files.load_chain`): ``links``, ``target_m`` (3,) in the last frame, the
    file's ``path`` and ``description``."""

    links: list
    target_m: np.ndarray
    path: str = ""
    description: str = ""


# --------------------------------------------------------------------------- first order
def _p_matrix(t, sign=1.0):
    """P(t) = [[I, ±[t]×], [0, I]]: toolkit perturbation δ → left twist ξ (sign −1: the inverse)."""
    P = np.eye(6)
    P[:3, 3:] = sign * geometry.skew(t)
    return P


def _adjoint(T):
    """Adjoint of T on left twists [ρ, φ]: [[R, [t]× R], [0, R]]."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = Ad[3:, 3:] = R
    Ad[:3, 3:] = geometry.skew(t) @ R
    return Ad


def _check_links(links):
    links = list(links)
    if not links:
        raise CalibrationError("chain: needs at least one link")
    for i, link in enumerate(links):
        if not isinstance(link, ChainLink):
            raise CalibrationError(f"chain: link {i} is a {type(link).__name__}, expected a ChainLink")
    return links


def chain_jacobians(links):
    """Compose a chain and differentiate it.

    links: sequence of :class:`ChainLink`. Returns (C, J): C (4, 4) = L_1 … L_n and J (n, 6, 6) with
    δ_C = Σ_k J_k δ_k to first order, δ_k the perturbation of the STORED transform of link k and
    δ_C that of C, both in the geometry.perturb convention (see the module docstring).
    """
    links = _check_links(links)
    eff = [link.effective for link in links]
    C = geometry.compose(*eff)
    P_C_inv = _p_matrix(C[:3, 3], -1.0)
    J = np.zeros((len(links), 6, 6))
    prefix = np.eye(4)
    for k, (link, L) in enumerate(zip(links, eff)):
        S = _p_matrix(link.matrix[:3, 3])
        if link.inverse:
            S = -_adjoint(L) @ S
        J[k] = P_C_inv @ _adjoint(prefix) @ S
        prefix = prefix @ L
    return C, J


def _point_jacobian(C, target):
    """dp/dδ_C (3, 6) for p = C·target: [I, −[R_C target]×]."""
    Jp = np.zeros((3, 6))
    Jp[:, :3] = np.eye(3)
    Jp[:, 3:] = -geometry.skew(C[:3, :3] @ target)
    return Jp


@dataclass
class LinkContribution:
    """One link's part of the chain's first-order uncertainty: ``pose_covariance`` (6×6, of δ_C),
    ``target_covariance`` (3×3, m², first frame), ``share_translation`` (of the translation variance
    at the target), ``share_rotation`` (of the rotation variance)."""

    name: str
    pose_covariance: np.ndarray
    target_covariance: np.ndarray
    share_translation: float
    share_rotation: float

    @property
    def target_std_m(self):
        """Per-axis std (3,) at the target due to this link alone, first-frame axes, m."""
        return np.sqrt(np.clip(np.diag(self.target_covariance), 0, None))


@dataclass
class MonteCarloCheck:
    """Empirical covariances from ``n_samples`` perturbed chains (``seed``): ``pose_covariance`` (6×6,
    of δ_C), ``target_covariance`` (3×3); trace ratios empirical / first order (NaN when the first
    order is zero)."""

    n_samples: int
    seed: int
    pose_covariance: np.ndarray
    target_covariance: np.ndarray
    target_trace_ratio: float
    rotation_trace_ratio: float


def _ratio(a, b):
    return float(a / b) if b > 0 else float("nan")


def _sample_perturbations(cov, n, rng):
    """n samples (n, 6) of N(0, cov) for a PSD cov (eigen square root: works when singular)."""
    w, V = np.linalg.eigh(cov)
    return rng.standard_normal((n, 6)) @ (V * np.sqrt(np.clip(w, 0, None))).T


def monte_carlo_chain(links, target, C, pose_cov, target_cov, n_samples=5000, seed=0):
    """Monte-Carlo check of a chain's first-order covariances.

    Samples δ_k ~ N(0, Σ_k) for every link (numpy default_rng(seed)), perturbs the stored
    transforms (geometry.perturb), inverts flagged ones, composes, and returns a
    :class:`MonteCarloCheck` comparing the empirical covariance of δ_C = pose_delta(C', C) and of
    the target point (m, first frame) with ``pose_cov`` and ``target_cov``.
    """
    rng = np.random.default_rng(seed)
    Cs = np.broadcast_to(np.eye(4), (n_samples, 4, 4))
    for link in links:
        Tk = geometry.perturb(link.matrix, _sample_perturbations(link.covariance, n_samples, rng))
        Cs = Cs @ (geometry.invert_transform(Tk) if link.inverse else Tk)
    d = geometry.pose_delta(Cs, C)
    pts = geometry.transform_points(Cs, target)
    pose_mc = np.cov(d.T)
    target_mc = np.cov(pts.T)
    return MonteCarloCheck(n_samples=int(n_samples), seed=int(seed), pose_covariance=pose_mc,
                           target_covariance=target_mc,
                           target_trace_ratio=_ratio(np.trace(target_mc), np.trace(target_cov)),
                           rotation_trace_ratio=_ratio(np.trace(pose_mc[3:, 3:]), np.trace(pose_cov[3:, 3:])))


@dataclass
class ChainAnalysis:
    """Result of :func:`analyze_chain`.

    links; matrix (4, 4) = T_first_last; covariance (6, 6) of δ_C (first order); jacobians (n, 6, 6);
    target_m (3,) in the last frame; target_first_m (3,) = C·target in the first frame;
    target_covariance (3, 3) m² in the first frame; contributions (one :class:`LinkContribution`
    per link); monte_carlo (:class:`MonteCarloCheck` or None); frame_warnings (consecutive links
    whose frame names disagree).
    """

    links: list
    matrix: np.ndarray
    covariance: np.ndarray
    jacobians: np.ndarray
    target_m: np.ndarray
    target_first_m: np.ndarray
    target_covariance: np.ndarray
    contributions: list
    monte_carlo: MonteCarloCheck = None
    frame_warnings: list = field(default_factory=list)

    @property
    def share_translation(self):
        return np.array([c.share_translation for c in self.contributions])

    @property
    def share_rotation(self):
        return np.array([c.share_rotation for c in self.contributions])

    @property
    def target_std_m(self):
        """Per-axis std (3,) of the target in the first frame, m."""
        return np.sqrt(np.clip(np.diag(self.target_covariance), 0, None))

    @property
    def rotation_std_rad(self):
        """Per-axis std (3,) of the composed rotation (first-frame axes), rad."""
        return np.sqrt(np.clip(np.diag(self.covariance)[3:], 0, None))

    @property
    def first_frame(self):
        return self.links[0].frames[0] or "first"

    @property
    def last_frame(self):
        return self.links[-1].frames[1] or "last"

    def to_record(self):
        """The composed transform T_first_last with its first-order covariance, as a record."""
        residuals = {"target_std_rss_m": float(np.sqrt(np.trace(self.target_covariance))),
                     "rotation_std_rss_rad": float(np.sqrt(np.trace(self.covariance[3:, 3:])))}
        if self.monte_carlo is not None:
            residuals["monte_carlo_target_trace_ratio"] = self.monte_carlo.target_trace_ratio
            residuals["monte_carlo_rotation_trace_ratio"] = self.monte_carlo.rotation_trace_ratio
        extra = {
            "links": [{"name": l.name, "inverse": l.inverse, "source": l.source} for l in self.links],
            "target_point_last_frame_m": self.target_m,
            "target_point_first_frame_m": self.target_first_m,
            "target_covariance_m2": self.target_covariance,
            "share_translation": self.share_translation,
            "share_rotation": self.share_rotation,
            "covariance_note": "first-order propagation of the links' covariances (geometry.perturb convention)",
        }
        return TransformRecord(matrix=self.matrix, parent=self.first_frame, child=self.last_frame, method="chain",
                               n_samples=len(self.links), transform_type="rigid", residuals=_plain_floats(residuals),
                               covariance=self.covariance, extra=extra)


def _plain_floats(d):
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def _frame_warnings(links):
    out = []
    for i in range(len(links) - 1):
        a, b = links[i].frames[1], links[i + 1].frames[0]
        if a and b and a != b:
            out.append(f"link {i + 1} ({links[i].name}) ends in frame '{a}' but link {i + 2} "
                       f"({links[i + 1].name}) starts in '{b}'")
    return out


def analyze_chain(links, target=None, n_samples=5000, seed=0):
    """First-order uncertainty of a transform chain, per-link shares and a Monte-Carlo check.

    links: sequence of :class:`ChainLink` (composed left to right, each inverted where flagged).
    target: (3,) point in the last frame, metres (default: its origin). n_samples: Monte-Carlo
    samples (0 skips the check); seed for numpy default_rng. Returns a :class:`ChainAnalysis`.
    Method: see the module docstring (first-order compounding, Barfoot and Furgale 2014).
    """
    links = _check_links(links)
    target = np.zeros(3) if target is None else np.asarray(target, dtype=np.float64)
    if target.shape != (3,) or not np.all(np.isfinite(target)):
        raise CalibrationError(f"chain: target must be 3 finite numbers (m, last frame), got {np.asarray(target).tolist()}")
    if int(n_samples) < 0 or int(n_samples) == 1:
        raise CalibrationError(f"chain: n_samples must be 0 (no Monte Carlo) or >= 2, got {n_samples}")
    C, J = chain_jacobians(links)
    terms = np.einsum("kij,kjl,kml->kim", J, np.array([l.covariance for l in links]), J)   # J Σ Jᵀ
    cov = terms.sum(axis=0)
    Jp = _point_jacobian(C, target)
    target_terms = np.einsum("ij,kjl,ml->kim", Jp, terms, Jp)
    target_cov = target_terms.sum(axis=0)
    tr_t, tr_r = np.trace(target_cov), np.trace(cov[3:, 3:])
    contributions = [
        LinkContribution(name=l.name, pose_covariance=terms[k], target_covariance=target_terms[k],
                         share_translation=float(np.trace(target_terms[k]) / tr_t) if tr_t > 0 else 0.0,
                         share_rotation=float(np.trace(terms[k][3:, 3:]) / tr_r) if tr_r > 0 else 0.0)
        for k, l in enumerate(links)]
    mc = monte_carlo_chain(links, target, C, cov, target_cov, int(n_samples), seed) if n_samples else None
    return ChainAnalysis(links=links, matrix=C, covariance=cov, jacobians=J, target_m=target,
                         target_first_m=geometry.transform_points(C, target), target_covariance=target_cov,
                         contributions=contributions, monte_carlo=mc, frame_warnings=_frame_warnings(links))
