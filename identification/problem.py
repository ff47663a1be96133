"""The identification problem: the residuals of a data set for a chain and their Jacobian or normal equations.

The model of one measured row is ``y = T_mb(base) FK(q + k tau; kin) T_target`` (parameters:
:mod:`identification.parameters`). The flange ``FK(q + k tau; kin)`` and its body-frame Jacobian come from
CasADi functions evaluated once per distinct pose of the data (:mod:`identification.flange`); the targets are
composed with them in numpy (exact chain rule), and the solver's normal equations are summed per pose without
forming the Jacobian (:class:`Evaluation`).

A :class:`Problem` holds no fit state: row weights (0 excludes a row) are an argument of every evaluation,
and the last evaluation is memoised by its state and weights only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from calib.frames import make_transform, matrix_to_rpy, rpy_to_matrix, so3_log
from calib.robots.chain import Chain
from identification.flange import FlangeFunctions, Mapped, flange_functions, flat
from identification.parameters import ParameterSet

REPEAT_RAD = np.radians(0.1)  # joint step below which two commanded postures are one configuration (rad)
REPEAT_M = 1e-4  # the same for a slide (m)
PAIR_CHUNK = 2048  # postures whose candidate pairs are checked at once


def configurations(q: np.ndarray, revolute: np.ndarray) -> np.ndarray:
    """(m,) an index of each row's configuration (0, 1, ... in measurement order), for rows of joints q (m, dof)
    rad / m and ``revolute`` (dof,) which joints turn: a posture commanded again. In measurement order, a row
    joins the first configuration whose first row (its leader) has every joint within ``REPEAT_RAD`` of its own
    (``REPEAT_M`` for a slide), or else starts one: readings scattered about one posture by encoder noise are one
    configuration (a grid would split those near its cell walls), and a slow path's postures, each close to the
    next, do not chain into one. The pairs within reach are sought along the joint that spreads the postures
    most, then checked in every joint, a chunk at a time."""
    x = np.asarray(q, dtype=float) / np.where(revolute, REPEAT_RAD, REPEAT_M)
    if len(x) < 2:
        return np.zeros(len(x), dtype=int)
    if np.all(np.diff(np.sort(x[:, 0])) != 0):  # no value of the first joint repeated: no row is another's copy
        exact = np.arange(len(x))
    else:  # identical rows made one first
        order = np.lexsort(x.T)
        s = x[order]
        exact = np.empty(len(x), dtype=int)
        exact[order] = np.cumsum(np.r_[True, np.any(s[1:] != s[:-1], axis=1)]) - 1
    _, first = np.unique(exact, return_index=True)  # each distinct posture's first row
    lead = np.arange(len(first))
    u = x[first]
    axis = int(np.argmax(np.ptp(u, axis=0))) if len(u) else 0
    by = np.argsort(u[:, axis], kind="stable")
    x0 = u[by, axis]
    span = np.searchsorted(x0, x0 + 1.0, side="right") - np.arange(len(x0)) - 1
    if span.any():
        pairs = []
        for lo in range(0, len(x0), PAIR_CHUNK):  # candidate pairs of a chunk of postures at a time
            hi = min(len(x0), lo + PAIR_CHUNK)
            s = span[lo:hi]
            a = np.repeat(np.arange(lo, hi), s)
            b = a + 1 + (np.arange(len(a)) - np.repeat(np.cumsum(s) - s, s))
            close = np.all(np.abs(u[by[a]] - u[by[b]]) <= 1.0, axis=1)
            pairs.append((by[a[close]], by[b[close]]))
        i, j = (np.concatenate(p) for p in zip(*pairs))
        near = {}
        for k, m in zip(np.r_[i, j].tolist(), np.r_[j, i].tolist()):
            near.setdefault(k, []).append(m)
        taken = np.zeros(len(first), bool)
        for k in sorted(near, key=lambda k: first[k]):  # leaders in measurement order
            if not taken[k]:
                for m in near[k]:
                    if not taken[m] and first[m] > first[k]:
                        lead[m], taken[m] = k, True
                taken[k] = True
    _, label = np.unique(first[lead], return_inverse=True)  # numbered by their first rows
    return label.reshape(-1)[exact]


def repeat_shares(config: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(m,) each row's share of its target's readings at its configuration, 1 / their number, for rows of
    configurations (m,) (:func:`configurations`) and targets (m,) (indices or names). Where rows are counted
    against each other (the robust start's coverage, the outlier rule's scale), a configuration measured thirty
    times then counts once, not thirty times."""
    target = np.asarray(target)
    if target.dtype.kind not in "iu":
        target = np.unique(target, return_inverse=True)[1].reshape(-1)
    key = np.asarray(config, dtype=int) * (int(target.max(initial=0)) + 1) + target
    return 1.0 / np.bincount(key)[key]


@dataclass(frozen=True, eq=False)
class Data:
    """Measured rows as read-only arrays (SI): joints q (m, dof), positions xyz (m, 3) in the measurement
    frame, coordinate sigmas (m,) m, target index (m,) into the parameter set's targets, gravity torques tau
    (m, dof) N m or None, orientations R (m, 3, 3) or None, angle sigma (rad). The arrays are copies: changing
    the caller's arrays later changes nothing here."""

    q: np.ndarray
    xyz: np.ndarray
    sigma: np.ndarray
    target: np.ndarray
    tau: np.ndarray | None = None
    R: np.ndarray | None = None
    angle_sigma: float = 1e-4

    def __post_init__(self):
        m = len(self.q)
        for name, dtype in (("q", float), ("xyz", float), ("sigma", float), ("target", int), ("tau", float),
                            ("R", float)):
            v = getattr(self, name)
            if v is None:
                continue
            a = np.array(v, dtype=dtype)  # a copy
            if len(a) != m:
                raise ValueError(f"Data.{name}: {len(a)} rows, q has {m}")
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.q)

    @classmethod
    def from_rows(cls, q, xyz, sigma, target_names, targets, tau=None, R=None, angle_sigma: float = 1e-4) -> Data:
        """Rows labelled by target name: ``target_names`` (m,) looked up in ``targets`` (the parameter set's
        target order); other arguments as the fields (sigma may be a scalar)."""
        index = {t: i for i, t in enumerate(targets)}
        q = np.asarray(q, dtype=float)
        sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (len(q),))
        return cls(q, xyz, sigma, np.array([index[t] for t in target_names], dtype=int), tau, R, angle_sigma)


@dataclass(frozen=True, eq=False)
class State:
    """Current values of the parameter vector and the reference rotations of the base and targets."""

    x: np.ndarray
    R0: np.ndarray = field(default_factory=lambda: np.eye(3))
    R0t: tuple = ()

    def folded(self, ps: ParameterSet) -> State:
        """Fold the rotation increments into the reference rotations (increments back to zero)."""
        x = self.x.copy()
        R0 = self.R0 @ rpy_to_matrix(x[ps.base][3:])
        x[ps.base.start + 3:ps.base.stop] = 0.0
        R0t = list(self.R0t)
        if ps.target_dim == 6:
            for i in range(len(ps.targets)):
                s = ps.target(i)
                R0t[i] = R0t[i] @ rpy_to_matrix(x[s][3:])
                x[s.start + 3:s.stop] = 0.0
        return State(x, R0, tuple(R0t))

    def base_transform(self, ps: ParameterSet) -> np.ndarray:
        """T_mb (4, 4): pose of the robot base in the measurement frame."""
        b = self.x[ps.base]
        return make_transform(self.R0 @ rpy_to_matrix(b[3:]), b[:3])

    def target_vector(self, ps: ParameterSet, i: int) -> np.ndarray:
        """Target i as stored in a model file: (3,) position, or (6,) position + rpy (rad)."""
        v = self.x[ps.target(i)]
        if ps.target_dim == 3:
            return v.copy()
        return np.concatenate([v[:3], matrix_to_rpy(self.R0t[i] @ rpy_to_matrix(v[3:]))])


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrices [v]x with [v]x u = v x u, of vectors v (..., 3)."""
    S = np.zeros(v.shape + (3,))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def _base_rotation(ps: ParameterSet, state: State) -> np.ndarray:
    """R_b (3, 3): rotation of the robot base in the measurement frame."""
    return state.R0 @ rpy_to_matrix(np.asarray(state.x, dtype=float)[ps.base][3:])


def _rpy_rates(rpy) -> np.ndarray:
    """(3, 3) body rates of R = Rz(y) Ry(p) Rx(r): column m is vee(R^T dR/d rpy_m) (rad/rad)."""
    r, p = rpy[0], rpy[1]
    return np.array([[1.0, 0.0, -np.sin(p)],
                     [0.0, np.cos(r), np.sin(r) * np.cos(p)],
                     [0.0, -np.sin(r), np.cos(r) * np.cos(p)]])


@dataclass
class _Columns:
    """A set of Jacobian columns: the positions of the flange-twist ones (kinematic, base, compliance
    parameters) and their columns in the twists, the positions of the target ones and their offsets in the
    target block of the parameter vector."""

    twist: np.ndarray
    twist_source: np.ndarray
    target: np.ndarray
    target_source: np.ndarray

    @cached_property
    def order(self) -> np.ndarray:
        """Each column's index in [twist columns, every target column]."""
        out = np.empty(len(self.twist) + len(self.target), dtype=int)
        out[self.twist], out[self.target] = np.arange(len(self.twist)), len(self.twist) + self.target_source
        return out


class Evaluation:
    """The model of every row at one state: weighted residuals, and their Jacobian or normal equations.

    Row i is measured at pose k (flange rotation R_k, position p_k in the robot base frame) and sees target j
    (position t_j, rotation Rt_j in the flange frame): ``y_i = t_b + R_b (p_k + R_k t_j)``, ``R_i = R_b R_k
    Rt_j``. Every parameter but the targets moves the flange by a twist, a column of ``F_k`` (6 x n): the
    body-frame Jacobian of the flange (:class:`~identification.flange.FlangeFunctions`). With the row's position residuals rotated into
    the flange frame (by ``(R_b R_k)^T``) and its orientation residuals too (by ``Rt_j``; rotations of a
    row's residuals leave J^T J and J^T r unchanged), its Jacobian is ``L_j F_k`` on those parameters, with
    ``L_j = [[ws I, -ws [t_j]x], [0, wa I]]``, and ``T_j = [[ws I, 0], [0, wa Rt_j Wt_j]]`` on its target's
    position and rotation (Wt_j: body rates of the target's rpy). ``L_j`` and ``T_j`` depend on the target and
    the weights only (ws = weight / sigma, wa = weight / angle sigma): :meth:`normal_equations` needs, per
    pose, only sums of the weights and residuals of its rows; no per-row work grows with the parameters.
    With ``jacobian`` False, only the residuals are evaluated; the flange Jacobians follow on first need.
    weights: (m,) row weights (read-only), 0 for an excluded row.
    """

    def __init__(self, problem: Problem, state: State, weights: np.ndarray, jacobian: bool = True):
        pb, ps = problem, problem.ps
        self.problem, self.state, self.weights = pb, state, weights
        x = np.asarray(state.x, dtype=float)
        self.R_f, self.p_f, self._F = pb._flange(state, jacobian)
        self.R_b = _base_rotation(ps, state)
        self.ws, self.wa = pb._scaled_weights(weights)
        self.targets = pb._target_positions(state)
        self.c, self.B = pb._targets_in_base(state, self.R_f, self.p_f, rotations=pb.six_dof)
        self.r = pb._residuals(state, self.c, self.B, self.R_b, weights)
        self.r.flags.writeable = False
        if pb.six_dof:  # the targets' rotations Rt_j and the body rates Wt_j of their rpy
            self.Rt = pb._target_rotations(state)
            self.Wt = np.array([_rpy_rates(x[ps.target(i)][3:]) for i in range(len(ps.targets))]).reshape(-1, 3, 3)
        self._sums = None
        self._J = None
        self._normal = []  # (cols, A, g) of the normal equations formed on all poses, newest last
        self._base = None  # the base's twists formed from the flange poses (twists)

    @property
    def F(self) -> np.ndarray:
        """(n_poses, 6, n_kin + 6 + dof) body-frame twists of the flange for the kinematic, base and compliance
        parameters (evaluated now if not yet)."""
        if self._F is None:
            self._F = self.problem._flange(self.state, jacobian=True)[2]
        return self._F

    def twists(self, source: np.ndarray, poses=None) -> np.ndarray:
        """(n, 6, len(source)) the columns ``source`` of :attr:`F` at the ``poses`` (indices; None: all). When the
        flange Jacobians have not been evaluated and only the base's columns are asked for (a registration),
        those are formed here from the flange poses: translation ``(R_k^T R_b^T, 0)``, rotation ``(-R_k^T [p_k]x
        Wb, R_k^T Wb)`` (Wb: body rates of the base's rpy increments), as the flange functions form them."""
        nk = self.problem.ps.n_kin
        if self._F is not None or not np.all((source >= nk) & (source < nk + 6)):
            return np.take(self.F if poses is None else self.F[poses], source, axis=2)
        if self._base is None:  # every pose's, once per evaluation
            n, Rt = len(self.R_f), np.swapaxes(self.R_f, 1, 2)
            Wb = _rpy_rates(np.asarray(self.state.x, dtype=float)[self.problem.ps.base][3:])
            rows = Rt.reshape(3 * n, 3)  # every pose's R_k^T stacked: a product with one matrix is one product
            self._base = np.zeros((n, 6, 6))
            self._base[:, :3, :3] = (rows @ self.R_b.T).reshape(n, 3, 3)
            self._base[:, :3, 3:] = -Rt @ (_skew(self.p_f).reshape(3 * n, 3) @ Wb).reshape(n, 3, 3)
            self._base[:, 3:, 3:] = (rows @ Wb).reshape(n, 3, 3)
        return (self._base if poses is None else self._base[poses])[:, :, source - nk]

    def _cell_sums(self) -> np.ndarray:
        """(n_poses, n_targets, d) sums over the rows of each (pose, target) of: ws^2, ws rho (3) (rho: the
        weighted position residual in the flange frame) and, for 6-DoF rows, wa^2, wa rho_w (3) (rho_w: the
        weighted orientation residual rotated to the flange frame). d = 4 or 8. The rows of a (pose, target)
        share their rotations: the residuals are summed, then rotated."""
        if self._sums is None:
            pb = self.problem
            r = self.r.reshape(pb.m, pb.n_res)
            X = np.empty((pb.m, 8 if pb.six_dof else 4))
            X[:, 0] = self.ws * self.ws
            X[:, 1:4] = self.ws[:, None] * r[:, :3]
            if pb.six_dof:
                X[:, 4] = self.wa * self.wa
                X[:, 5:8] = self.wa[:, None] * r[:, 3:]
            S = pb._cell_sums(X)
            # rows: (R_k^T R_b^T v)^T, the product with R_b one for every (pose, target)
            nt = S.shape[1]
            S[:, :, 1:4] = (S[:, :, 1:4].reshape(-1, 3) @ self.R_b).reshape(pb.n_poses, nt, 3) @ self.R_f
            if pb.six_dof:
                S[:, :, 5:8] = (S[:, :, None, 5:8] @ self.Rt.transpose(0, 2, 1))[:, :, 0]  # (Rt_j v)^T
            self._sums = S
        return self._sums

    def _gamma(self) -> np.ndarray:
        """(n_targets, 6, 3) ``Gamma_j = [I; [t_j]x]``: a flange twist's effect on target j's position is
        ``Gamma_j^T`` of it (flange frame)."""
        G = np.zeros((len(self.targets), 6, 3))
        G[:, [0, 1, 2], [0, 1, 2]] = 1.0
        G[:, 3:] = _skew(self.targets)
        return G

    def _position_factors(self, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, b) of the position rows per pose from their cell sums S (P, n_targets, d) (:meth:`_cell_sums`):
        ``N_k = sum_j ws^2 Gamma_j Gamma_j^T`` (P, 6, 6) and ``b_k = sum_j Gamma_j (ws rho)_kj`` (P, 6)."""
        G, (n_p, nt) = self._gamma(), S.shape[:2]
        N = (S[:, :, 0] @ (G @ G.transpose(0, 2, 1)).reshape(nt, 36)).reshape(n_p, 6, 6)
        return N, S[:, :, 1:4].reshape(n_p, 3 * nt) @ G.transpose(0, 2, 1).reshape(3 * nt, 6)

    def _row_sum_factors(self, poses=slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """(c, H) of the ``poses``: c (P, n_targets) the sums of the row weights ws of each (pose, target), ``H_k =
        sum_j c_kj Gamma_j`` (P, 6, 3): the sum of a pose's weighted position rows is ``R_b R_k H_k^T`` of its
        twists."""
        c = self.problem._cell_sums(self.ws[:, None])[poses, :, 0]
        return c, (c @ self._gamma().reshape(len(self.targets), 18)).reshape(len(c), 6, 3)

    def normal_equations(self, cols, poses=None, each: bool = False, groups=None) -> tuple[np.ndarray, np.ndarray]:
        """``(J^T J, J^T r)`` ((n, n), (n,)) of the Jacobian's columns ``cols`` (n parameter indices), without
        forming J: ``sum_k F_k^T [N_k F_k | b_k]`` with ``N_k``, ``b_k`` the sums of ``L_j^T L_j`` and
        ``L_j^T r_i`` over the pose's rows, ``sum_k F_k^T L_j^T T_j`` by target, ``sum_i T_j^T [T_j | r_i]``.
        poses: the distinct poses (indices, see ``Problem.pose``) whose rows are summed; None for all. each: the
        equations of every pose of ``poses`` apart, stacks (P, n, n), (P, n) (leave-one-pose-out's folds).
        groups: instead of ``poses``, G nonempty arrays of poses, the equations of each group's rows apart, stacks
        (G, n, n), (G, n) (k-fold cross-validation's folds), formed in one pass over their poses. On all poses,
        the columns of equations formed before on a superset of ``cols`` are taken from them (an
        identifiability analysis, the fit's iterations and its covariance ask at the same state in turn)."""
        if groups is not None:
            starts = np.cumsum([0] + [len(poses) for poses in groups[:-1]])
            return self._normal_equations(cols, np.concatenate(groups), starts=starts)
        if poses is None and not each:
            cols = np.array(cols, dtype=int)  # a copy: the key the equations are kept under is not the caller's
            cols.flags.writeable = False
            for done, A, g in reversed(self._normal):
                at = np.searchsorted(done, cols)
                if np.all(at < len(done)) and np.array_equal(done[np.minimum(at, len(done) - 1)], cols):
                    return A[np.ix_(at, at)], g[at]
            if np.all(np.diff(cols) > 0):  # sorted columns: kept for later requests
                A, g = self._normal_equations(cols, None)
                A, g = A[0], g[0]
                self._normal.append((cols, A, g))
                return A.copy(), g.copy()
        A, g = self._normal_equations(cols, poses, each)
        return (A, g) if each else (A[0], g[0])

    def _normal_equations(self, cols, poses, each: bool = False, starts=(0,)) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`normal_equations` formed anew, as stacks (P, n, n), (P, n): one per group of ``poses`` (indices,
        None for all) that starts at ``starts`` (default one group: the sum over the poses), or with ``each`` one
        per pose."""
        ps = self.problem.ps
        nt, td = len(ps.targets), ps.target_dim
        plan = self.problem._columns(cols)
        S = self._cell_sums() if poses is None else self._cell_sums()[poses]
        n_p, n = len(S), len(plan.twist)
        G = self._gamma()  # L_j = ws Gamma_j^T on the position rows
        N, b = self._position_factors(S)  # (+ wa^2 on the rotation block, + wa rho_w: the orientation rows')
        if td == 6:
            N[:, [3, 4, 5], [3, 4, 5]] += S[:, :, 4].sum(axis=1)[:, None]
            b[:, 3:] += S[:, :, 5:8].sum(axis=1)
        F = self.twists(plan.twist_source, poses)
        Y = np.empty((n_p, 6, n + 1))  # [N_k F_k | b_k]
        np.matmul(N, F, out=Y[:, :, :n])
        Y[:, :, n] = b
        if each:  # every pose's own: F_k^T Y_k, its sums per target, ws^2 F_k per target
            Z, s = np.swapaxes(F, 1, 2) @ Y, S
            per = lambda k: S[:, :, k, None, None] * F[:, None]  # noqa: E731 - (P, n_targets, 6, n)
        else:  # their sums by group: one product over every pose of a group
            bounds = list(zip(starts, list(starts[1:]) + [n_p]))
            Z = np.stack([F[a:b].reshape(6 * (b - a), n).T @ Y[a:b].reshape(6 * (b - a), n + 1) for a, b in bounds])
            s = np.stack([S[a:b].sum(axis=0) for a, b in bounds])
            per = lambda k: np.stack([S[a:b, :, k].T @ F[a:b].reshape(b - a, 6 * n)  # noqa: E731
                                      for a, b in bounds]).reshape(len(bounds), nt, 6, n)
        P, m = len(Z), n + nt * td
        # in the order [twist columns, every target column], then the columns asked for
        A, g = np.zeros((P, m, m)), np.zeros((P, m))
        A[:, :n, :n], g[:, :n] = Z[:, :, :n], Z[:, :, n]
        AT, TT, gT = np.zeros((P, n, nt, td)), np.zeros((P, nt, td, td)), np.zeros((P, nt, td))
        AT[..., :3] = np.einsum("pjan,jab->pnjb", per(0), G)  # sum_k F_k^T L_j^T T_j
        TT[:, :, [0, 1, 2], [0, 1, 2]] = s[:, :, :1]
        gT[..., :3] = s[:, :, 1:4]
        if td == 6:
            RtWt = self.Rt @ self.Wt
            AT[..., 3:] = np.einsum("pjan,jab->pnjb", per(4)[:, :, 3:], RtWt)
            TT[:, :, 3:, 3:] = s[:, :, 4, None, None] * (self.Wt.transpose(0, 2, 1) @ self.Wt)
            gT[..., 3:] = np.einsum("jab,pja->pjb", RtWt, s[:, :, 5:8])
        A[:, :n, n:] = AT.reshape(P, n, nt * td)
        A[:, n:, :n] = np.swapaxes(A[:, :n, n:], 1, 2)
        for j in range(nt):  # the targets' blocks: each target's own
            t = slice(n + j * td, n + (j + 1) * td)
            A[:, t, t] = TT[:, j]
        g[:, n:] = gT.reshape(P, nt * td)
        A, g = A[:, plan.order][:, :, plan.order], g[:, plan.order]
        return 0.5 * (A + np.swapaxes(A, 1, 2)), g

    def pose_information(self, cols, factor: np.ndarray) -> np.ndarray:
        """``sum_k factor_k K_k^T K_k`` ((n, n)) on the columns ``cols`` (n parameter indices), K_k the sum of the
        weighted Jacobian rows of pose k, for position rows only (a 6-DoF problem: :meth:`jacobian_rows`);
        factor: (n_poses,), or (F, n_poses) for F such sums from one pass (then (F, n, n)). With ``c_kj`` the sum
        of the row weights ws of pose k's rows of target j, the rows' rotation R_b R_k drops out of K_k^T K_k and
        ``K_k = [H_k^T F_k | c_kj I on target j]``, ``H_k = sum_j c_kj Gamma_j``: sums per pose, as in
        :meth:`normal_equations`, without forming J."""
        pb, ps = self.problem, self.problem.ps
        if pb.six_dof:
            raise ValueError("pose_information: position rows only")
        nt = len(ps.targets)
        plan = pb._columns(cols)
        c, H = self._row_sum_factors()
        F = self.twists(plan.twist_source)
        n = F.shape[2]
        a = np.swapaxes(H, 1, 2) @ F  # (n_poses, 3, n)
        out = []
        for f in np.atleast_2d(factor):  # (F, n_poses)
            fa = a * f[:, None, None]
            A = np.zeros((n + 3 * nt, n + 3 * nt))
            A[:n, :n] = fa.reshape(3 * len(fa), n).T @ a.reshape(3 * len(a), n)  # n may be 0: targets only
            A[:n, n:] = np.einsum("kj,kan->nja", c, fa).reshape(n, 3 * nt)
            A[n:, :n] = A[:n, n:].T
            A[n:, n:] = np.kron(c.T @ (c * f[:, None]), np.eye(3))
            A = A[np.ix_(plan.order, plan.order)]
            out.append(0.5 * (A + A.T))
        return np.reshape(out, np.shape(factor)[:-1] + A.shape)

    def joint_blocks(self, cols, joints, poses: slice = slice(None)) -> tuple[np.ndarray, ...]:
        """(X, Y, K, Kq, v) of the ``poses`` for position rows (:meth:`identification.joint_noise.JitterSums.of`):
        with J_k the pose's weighted Jacobian rows on the columns ``cols`` (n) and Jq_k on the columns ``joints``
        (nq kinematic parameter indices), ``X = Jq_k^T J_k`` (P, nq, n), ``Y = Jq_k^T Jq_k`` (P, nq, nq), the sums
        of the pose's rows K (P, 3, n) of J and Kq (P, 3, nq) of Jq (flange frame), ``v = Jq_k^T r_k`` (P, nq).
        From the sums per (pose, target), as :meth:`normal_equations`: with ``N_k = sum_j c2_kj Gamma_j
        Gamma_j^T`` and ``H_k = sum_j c_kj Gamma_j`` (c, c2: the sums of ws, ws^2 over a cell's rows), ``X = (N
        Fq)^T F`` and ``K = H^T F`` on the twist columns, ``c2_kj Fq^T Gamma_j`` and ``c_kj I`` on target j's,
        ``v = Fq^T b_k``."""
        pb = self.problem
        nt = len(pb.ps.targets)
        plan, qplan = pb._columns(cols), pb._columns(joints)
        S = self._cell_sums()[poses]
        (c, H), (N, b) = self._row_sum_factors(poses), self._position_factors(S)
        n_p, G = len(S), self._gamma()
        F, Fq = self.twists(plan.twist_source)[poses], self.twists(qplan.twist_source)[poses]
        n, nq = len(plan.twist), Fq.shape[2]
        NFqT = np.ascontiguousarray(np.swapaxes(N @ Fq, 1, 2))  # (a strided stack makes matmul 10x slower)
        HT = np.ascontiguousarray(np.swapaxes(H, 1, 2))
        X, K = np.empty((n_p, nq, n + 3 * nt)), np.empty((n_p, 3, n + 3 * nt))  # columns [twist, every target's]
        np.matmul(NFqT, F, out=X[:, :, :n])
        np.matmul(HT, F, out=K[:, :, :n])
        FqG = np.swapaxes(Fq, 1, 2).reshape(n_p * nq, 6) @ G.transpose(1, 0, 2).reshape(6, 3 * nt)
        X[:, :, n:] = (FqG.reshape(n_p, nq, nt, 3) * S[:, None, :, 0, None]).reshape(n_p, nq, 3 * nt)
        K[:, :, n:] = (c[:, None, :, None] * np.eye(3)[None, :, None, :]).reshape(n_p, 3, 3 * nt)
        keep = np.concatenate([np.arange(n), n + plan.target_source])[np.argsort(plan.order)]  # in cols' order
        if not np.array_equal(keep, np.arange(X.shape[2])):  # (the twist columns first, every target: as they are)
            X, K = np.ascontiguousarray(X[:, :, keep]), np.ascontiguousarray(K[:, :, keep])
        return X, NFqT @ Fq, K, HT @ Fq, np.einsum("paq,pa->pq", Fq, b)

    def jacobian(self) -> np.ndarray:
        """(m * n_res, p) Jacobian of the weighted residuals w.r.t. the full parameter vector (read-only; kept
        with the evaluation), :meth:`jacobian_rows` of every row."""
        if self._J is None:
            self._J = self.jacobian_rows(np.arange(self.problem.m))
            self._J.flags.writeable = False
        return self._J

    def jacobian_rows(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows) * n_res, p) Jacobian of the weighted residuals of the rows ``rows`` (indices): position
        rows ``ws R_b R_k [Gamma_j^T F_k | I]``, orientation rows ``wa [Rt_j^T (w rows of F_k) | Wt_j]`` (body
        frame of the row's target). Memory grows with the rows asked for, not with the set."""
        pb, ps = self.problem, self.problem.ps
        rows = np.asarray(rows, dtype=int)
        kb, kc, nkb = slice(0, ps.base.stop), ps.compliance, ps.base.stop  # where F's columns go
        F = self.F
        J = np.zeros((len(rows), pb.n_res, ps.size))
        target = pb.target[rows]
        for j in range(len(ps.targets)):
            mine = np.flatnonzero(target == j)
            if not len(mine):
                continue
            r = rows[mine]
            k, s = pb.pose[r], ps.target(j).start
            M, Fk = self.R_b @ self.R_f[k], F[k]
            ws = self.ws[r, None, None]
            P = M @ (Fk[:, :3] - _skew(self.targets[j]) @ Fk[:, 3:]) * ws
            J[mine, :3, kb], J[mine, :3, kc] = P[:, :, :nkb], P[:, :, nkb:]
            J[mine, :3, s:s + 3] = M * ws
            if pb.six_dof:
                wa = self.wa[r, None, None]
                O = self.Rt[j].T @ Fk[:, 3:] * wa
                J[mine, 3:, kb], J[mine, 3:, kc] = O[:, :, :nkb], O[:, :, nkb:]
                J[mine, 3:, s + 3:s + 6] = wa * self.Wt[j]
        return J.reshape(len(rows) * pb.n_res, ps.size)

    def gram_factor(self, scale: np.ndarray, columns: np.ndarray | None = None) -> np.ndarray:
        """R (k, p) with R^T R = (J diag(scale))^T (J diag(scale)) on the ``columns`` (indices, k of them; default
        all; the other columns of R zero): what the identifiability analysis needs of J (column norms, angles,
        least-squares fits, singular values), from the normal equations without forming J. R = L^(1/2) V^T of
        the eigen-decomposition V L V^T of the scaled information matrix (:func:`gram_root`): its rounding (1e-8
        of each column's norm) is far below the analysis's tolerance (1e-5); a column with no effect at all (zero
        in J) stays zero."""
        p = len(scale)
        cols = np.arange(p) if columns is None else np.asarray(columns, dtype=int)
        A = self.normal_equations(cols)[0] * np.outer(scale[cols], scale[cols])
        R = np.zeros((len(cols), p))
        R[:, cols] = gram_root(A)
        return R


def gram_root(A: np.ndarray) -> np.ndarray:
    """R (p, p) with R^T R = A for a Gram matrix A = J^T J (p, p): ``L^(1/2) V^T`` of its eigen-decomposition
    ``V L V^T`` (negative rounding clipped) after scaling A to a unit diagonal, so that the rounding of each
    column is 1e-8 of its own norm (without the scaling, of the largest column's: a column 1e-4 of it, a single
    target 0.08 mm from the last joint's axis making that joint's zero, looked independent of the target's
    position it is a copy of), a column with no effect at all (zero diagonal) kept zero; an equivalent J for
    what depends on J only through J^T J (:meth:`Evaluation.gram_factor`)."""
    d = np.sqrt(np.clip(np.diag(A), 0.0, None))
    s = np.where(d > 0, d, 1.0)
    lam, V = np.linalg.eigh(A / np.outer(s, s))  # unit diagonal: the rounding is relative to each column's norm
    R = np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T * s
    R[:, d == 0.0] = 0.0
    return R


class Problem:
    """Residuals and Jacobian of a data set for a chain: ``r = W (model - measured)`` stacked per row.

    Rows hold 3 position residuals (divided by the row's sigma) and, for 6-DoF data, 3 orientation residuals
    ``log(R_model^T R_measured)`` divided by the angle sigma. Row weights (an argument of every evaluation,
    default 1; 0 excludes a row) scale them. Rows measured at the same joints and torques share a pose: the
    flange and its Jacobian are evaluated once per distinct pose (CasADi), then combined with each row's
    target (numpy, exact chain rule: :class:`Evaluation`). The data are immutable; the last evaluation is
    kept and returned again for the same state and weights.
    """

    def __init__(self, chain: Chain, ps: ParameterSet, data: Data, functions: FlangeFunctions | None = None):
        if data.R is not None and ps.target_dim != 6:
            raise ValueError("rows with orientations need targets with orientations (a parameter set of "
                             "target_dim 6)")
        self.chain, self.ps, self.data = chain, ps, data
        self.fun = functions or flange_functions(chain)
        self.m = len(data)
        self.tau = np.zeros_like(data.q, dtype=float) if data.tau is None else data.tau
        self.six_dof = data.R is not None
        self._unit = np.ones(self.m)
        self._unit.flags.writeable = False
        poses, pose = np.unique(np.hstack([data.q, self.tau]).astype(float), axis=0, return_inverse=True)
        self.n_poses = len(poses)
        self.pose = pose.ravel()  # (m,) each row's pose
        self.target = np.asarray(data.target, dtype=int)  # (m,) each row's target
        self._q, self._tau = flat(poses[:, :chain.dof]), flat(poses[:, chain.dof:])
        nt = len(ps.targets)
        self._cell = self.pose * nt + self.target  # (m,) each row's (pose, target)
        self.target_rows = [np.flatnonzero(self.target == j) for j in range(nt)]
        self._plans = {}
        self._cache = None
        self._poses = None  # the flange poses last evaluated, by the kinematic and compliance values
        # the functions built (or loaded) and mapped over the poses now, not at the first evaluation
        self._maps = {name: Mapped(self.fun, name, self.n_poses) for name in FlangeFunctions.NAMES}

    @property
    def n_res(self) -> int:
        return 6 if self.six_dof else 3

    @cached_property
    def configuration(self) -> np.ndarray:
        """(m,) read-only: each row's configuration (:func:`configurations`: a posture commanded again is one)."""
        first = np.unique(self.pose, return_index=True)[1]  # the distinct poses' first rows
        order = np.argsort(first)  # the distinct poses in measurement order, their configurations so
        config = np.empty(self.n_poses, dtype=int)
        config[order] = configurations(self._q[order], self.chain.is_revolute)
        out = config[self.pose]
        out.flags.writeable = False
        return out

    @cached_property
    def merges_poses(self) -> bool:
        """Whether a configuration holds several of the distinct poses (joints a hair apart: read again)."""
        return bool(self.configuration.max(initial=-1) + 1 < self.n_poses)

    @cached_property
    def repeat_shares(self) -> np.ndarray:
        """(m,) read-only :func:`repeat_shares` of the rows."""
        shares = repeat_shares(self.configuration, self.target)
        shares.flags.writeable = False
        return shares

    def _columns(self, cols) -> _Columns:
        """Where the Jacobian's columns ``cols`` (parameter indices) come from (kept per set of columns)."""
        cols = np.asarray(cols, dtype=int)
        key = cols.tobytes()
        if key not in self._plans:
            t0, t1 = self.ps.n_kin + 6, self.ps.compliance.start
            tgt = (cols >= t0) & (cols < t1)
            self._plans[key] = _Columns(np.flatnonzero(~tgt), np.where(cols < t0, cols, cols - t1 + t0)[~tgt],
                                        np.flatnonzero(tgt), cols[tgt] - t0)
        return self._plans[key]

    def moves_joints(self, cols) -> bool:
        """Whether any of the parameters ``cols`` (indices) is a kinematic or compliance one: their Jacobian needs
        the flange functions' (the base's and the targets' columns do not, :meth:`Evaluation.twists`)."""
        cols = np.asarray(cols, dtype=int)
        c = self.ps.compliance
        return bool(np.any((cols < self.ps.n_kin) | ((cols >= c.start) & (cols < c.stop))))

    def _cell_sums(self, X: np.ndarray) -> np.ndarray:
        """(n_poses, n_targets, d): sums of the row quantities X (m, d) over the rows of each (pose, target)."""
        n = self.n_poses * len(self.ps.targets)  # (a column at a time, the rows added in their order)
        S = np.stack([np.bincount(self._cell, x, minlength=n) for x in X.T], axis=-1)
        return S.reshape(self.n_poses, len(self.ps.targets), X.shape[1])

    def _flange(self, state: State, jacobian: bool):
        """Flange rotations (n_poses, 3, 3), positions (n_poses, 3) and, with ``jacobian``, the body-frame
        twists (n_poses, 6, n_kin + 6 + dof) of every pose (:meth:`~identification.flange.FlangeFunctions.function`)."""
        name = "flange_jacobian" if jacobian else "flange"
        x = np.asarray(state.x, dtype=float)
        kin = x[self.ps.kin]
        pose_key = kin.tobytes() + x[self.ps.compliance].tobytes()  # what the flange poses depend on
        if not jacobian and self._poses is not None and self._poses[0] == pose_key:
            return self._poses[1], self._poses[2], None  # a registration's fit moves no joint: the same poses
        args = [self._q, self._tau, flat(kin), flat(x[self.ps.compliance]), self.fun.trig(kin)]
        if jacobian:
            args += [flat(_base_rotation(self.ps, state).T.ravel()), flat(_rpy_rates(x[self.ps.base][3:]).T.ravel())]
        out = self._maps[name](*args)
        R, p = out[0], out[1].reshape(self.n_poses, 3)
        R.flags.writeable = p.flags.writeable = False  # shared by the evaluations at these joints
        self._poses = (pose_key, R, p)
        return R, p, (out[2] if jacobian else None)

    def flange_rows(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange rotations (m, 3, 3) and positions (m, 3) of every row in the robot base frame at parameters
        ``x`` (p,) (the compliance included), evaluated once per distinct pose."""
        R, p, _ = self._flange(State(np.asarray(x, dtype=float)), jacobian=False)
        return np.take(R, self.pose, axis=0), np.take(p, self.pose, axis=0)

    def pose_groups(self, weights=None, single: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The rows of nonzero ``weights`` at configurations (:attr:`configuration`) measured by more than one of
        them (several targets, repeated samples, a posture read again with its joints a hair apart): (rows,
        starts), their indices grouped by configuration, and where each group starts in them (both empty when
        every configuration has one row). single: the configurations of one row too (every row of nonzero
        weight)."""
        active = self.row_weights(weights) > 0
        by = np.argsort(self.configuration, kind="stable")
        rows = by[active[by]]
        starts = np.flatnonzero(np.diff(self.configuration[rows], prepend=-1))
        if single:
            return rows, starts
        counts = np.diff(np.append(starts, len(rows)))
        kept = counts[counts >= 2]
        return rows[np.repeat(counts >= 2, counts)], np.cumsum(kept) - kept

    def distinct_coordinates(self, weights=None) -> int:
        """The measured coordinates of the rows of nonzero ``weights`` (None: every row), a target's repeated
        readings at one configuration counted once (:attr:`configuration`: a posture commanded again, or read
        again with its joints a hair apart): what the model is fitted to (the readings' mean), for the redundancy
        rules (6 poses read 5 times each are 6 poses, not 30)."""
        active = self.row_weights(weights) > 0
        cells = self.configuration * len(self.ps.targets) + self.target
        return int(len(np.unique(cells[active]))) * self.n_res

    def row_weights(self, weights=None) -> np.ndarray:
        """(m,) read-only row weights: ``weights`` checked and frozen, or ones when None."""
        if weights is None:
            return self._unit
        w = np.array(weights, dtype=float)
        if w.shape != (self.m,):
            raise ValueError(f"weights: shape {w.shape}, expected ({self.m},)")
        w.flags.writeable = False
        return w

    def _scaled_weights(self, w: np.ndarray):
        """ws (m,) = weight / sigma (1/m) and, for 6-DoF data, wa (m,) = weight / angle sigma (1/rad)."""
        return w / self.data.sigma, (w / self.data.angle_sigma if self.six_dof else None)

    def _target_rotations(self, state: State) -> np.ndarray:
        """(n_targets, 3, 3) rotations of the targets in the flange frame (identity for 3-DoF targets)."""
        ps, nt = self.ps, len(self.ps.targets)
        if ps.target_dim == 3:
            return np.broadcast_to(np.eye(3), (nt, 3, 3))
        return np.array([R0 @ rpy_to_matrix(state.x[ps.target(i)][3:]) for i, R0 in enumerate(state.R0t)])

    def _target_positions(self, state: State) -> np.ndarray:
        """(n_targets, 3) positions of the targets in the flange frame."""
        ps, nt = self.ps, len(self.ps.targets)
        return np.array([state.x[ps.target(i)][:3] for i in range(nt)]).reshape(nt, 3)

    def _targets_in_base(self, state: State, R: np.ndarray, p: np.ndarray, rotations: bool):
        """Each row's target position c (m, 3) and, with ``rotations``, rotation B (m, 3, 3) in the robot base
        frame, from the flange rotations R (n_poses, 3, 3) and positions p (n_poses, 3): computed for each
        (pose, target), then taken for each row."""
        nt = len(self.ps.targets)  # R t_j of every pose and target: one product of the stacked rotations' rows
        C = p[:, None, :] + (R.reshape(-1, 3) @ self._target_positions(state).T).reshape(-1, 3, nt).transpose(0, 2, 1)
        c = np.take(C.reshape(-1, 3), self._cell, axis=0)
        if not rotations:
            return c, None
        return c, np.take((R[:, None] @ self._target_rotations(state)).reshape(-1, 3, 3), self._cell, axis=0)

    def _residuals(self, state: State, c: np.ndarray, B: np.ndarray | None, R_b: np.ndarray,
                   weights: np.ndarray) -> np.ndarray:
        """(m * n_res,) weighted residuals of the rows' targets c, B (robot base frame), base rotation R_b."""
        d = self.data
        ws, wa = self._scaled_weights(weights)
        r = (c @ R_b.T + state.x[self.ps.base][:3] - d.xyz) * ws[:, None]
        if self.six_dof:
            r = np.hstack([r, -so3_log(np.einsum("mji,mjk->mik", R_b @ B, d.R)) * wa[:, None]])
        return r.ravel()

    def predict(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """Model positions (m, 3) and rotations (m, 3, 3) of every row."""
        x = np.asarray(state.x, dtype=float)
        c, B = self._targets_in_base(state, *self._flange(state, jacobian=False)[:2], rotations=True)
        R_b = _base_rotation(self.ps, state)
        return c @ R_b.T + x[self.ps.base][:3], R_b @ B

    def residuals(self, state: State, weights=None) -> np.ndarray:
        """(m * n_res,) weighted residuals, row-major (row 0's x, y, z, [rx, ry, rz], then row 1 ...);
        weights (m,) or None for ones (the rows' targets of the evaluation kept, at the same state, reused)."""
        ev = self._cache[1] if self._cache is not None else None
        if ev is not None and self._state_key(state) == self._cache[0][:3]:
            c, B = ev.c, ev.B
        else:
            c, B = self._targets_in_base(state, *self._flange(state, jacobian=False)[:2], rotations=self.six_dof)
        return self._residuals(state, c, B, _base_rotation(self.ps, state), self.row_weights(weights))

    @staticmethod
    def _state_key(state: State):
        return (np.asarray(state.x, dtype=float).tobytes(), np.asarray(state.R0, float).tobytes(),
                tuple(np.asarray(R, float).tobytes() for R in state.R0t))

    @staticmethod
    def _key(state: State, weights: np.ndarray):
        return (*Problem._state_key(state), weights.tobytes())

    def evaluate(self, state: State, weights=None, jacobian: bool = True) -> Evaluation:
        """The model at ``state`` with row ``weights`` (m,) (None: ones); the last one is kept and returned
        again for the same state and weights. ``jacobian``: evaluate the flange Jacobians now, with the
        flange (cheaper than on first need)."""
        w = self.row_weights(weights)
        key = self._key(state, w)
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, Evaluation(self, state, w, jacobian))
        return self._cache[1]

    def residuals_and_jacobian(self, state: State, weights=None) -> tuple[np.ndarray, np.ndarray]:
        """Weighted residuals (m * n_res,) and their Jacobian (m * n_res, p) w.r.t. the full parameter vector.

        The orientation rows use the first-order model d log(R_m^T R_y) = -d(R_m) vee (R_m^T dR_m), exact at
        the solution of a consistent model and a Gauss-Newton approximation elsewhere. The arrays are
        read-only (the same ones are returned for the same state and weights).
        """
        ev = self.evaluate(state, weights)
        return ev.r, ev.jacobian()
