"""Pose selection for a calibration campaign: the information of candidate poses and the choice of N of them.

The candidates are measurable joint vectors (:mod:`identification.candidates`).

Each candidate pose contributes a block ``J_i`` (r, p) of the scaled identification Jacobian (r = 3 rows per
target; see :mod:`identification.observability` for the scaling and the criteria), and a design of poses
``D`` the information ``M = sum_{i in D} J_i^T J_i``. The criteria are those of
:mod:`identification.observability`, on the kinematic parameters with the frames and targets marginalised
(Schur complement), except I which weighs every parameter through the task points. Internally each is a
utility to maximise:

- D, O1: ``log det S = log det M - log det M_nn``;
- A, O5: ``-trace(S^-1) = -trace(F^T M^-1 F)`` with F the columns of the kinematic parameters;
  I: the same with ``F F^T = J_task^T J_task / n_task``;
- E, O3: ``log lambda_min(S)``; O2: ``(log lambda_min - log lambda_max) / 2``; O4: ``log lambda_min -
  log lambda_max / 2``.

Adding (or removing) a pose changes ``M^-1`` by a rank-r update (Woodbury), and the utilities by closed
forms in the r x r matrices ``B_i = J_i M^-1 J_i^T`` of every candidate (matrix determinant lemma), which
are themselves updated, not recomputed, after each step. The spectral criteria (E, O2, O3, O4) have no such
form: each step evaluates them exactly on the candidates that reduce the A-criterion most. Designs start
from a small ridge ``RIDGE x`` (mean per-pose information) so that the first poses can be ranked.

Methods: ``greedy`` (best pose one at a time), ``exchange`` (Fedorov exchanges of a design pose for one of
the best-gain candidates, the best pair in closed form, while one improves; DETMAX add-then-remove for the
spectral criteria), started for D and O1 from the rounded weights of the multiplicative algorithm (capped at
one measurement per pose) and exchanging within its ``POOL`` heaviest candidates, otherwise from the greedy
design; ``relaxation`` (the continuous relaxation ``0 <= w_i <= 1, sum w = N`` solved with cvxpy by column
generation: a first subset of ``PRESCREEN`` candidates, then the candidates that violate its optimality
conditions, until its gradient bound, valid over every candidate, is within ``RELAX_GAP``; rounded to the N
largest weights, then exchanges), and ``random``. Every method is deterministic given the seed.

Measured (``experiments/bench_design.py``, AUBO-i5, 10 000 candidates, 50 poses, one core): the exchange
method reaches 0.99 of the relaxation's certified bound in about 0.6 s; greedy + exchange over all candidates
0.978 in 1.5 s. At 10 poses the relaxation spreads weight that no 10 poses match: every method is about 25 %
below its bound there.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import numpy as np

from calib.errors import InputError
from calib.robots.chain import Chain
from identification.observability import CRITERIA, eigenvalues, marginal_information
from identification.parameters import ParameterSet
from identification.problem import Data, Problem, State

METHODS = ("greedy", "exchange", "relaxation", "random")
RIDGE = 1e-6  # start of a sequential design, relative to the mean per-pose information
SHORTLIST = 32  # candidates evaluated exactly per step for the spectral criteria
SWAP_SHORTLIST = 32  # candidates paired with every design pose in an exchange step
REFRESH = 50  # rank updates between recomputations of M^-1 and the candidate products from scratch
PRESCREEN = 500  # candidates given to the convex relaxation in its first round
RELAX_ROUNDS = 4  # rounds of the relaxation, each adding the candidates that violate its optimality most
RELAX_GAP = 2e-3  # stop when the bound over all candidates is within this of the relaxed value (D units)
MULT_ITERATIONS = 30  # multiplicative-algorithm steps of the exchange method's start (D, O1)
MULT_POWER = 2.0
MULT_PRUNE = 0.5  # each step drops the candidates below this fraction of the mean weight
POOL = 600  # candidates of largest multiplicative weight the exchange method exchanges with (D, O1)
_SPECTRAL = {"E": (1.0, 0.0), "O3": (1.0, 0.0), "O2": (0.5, -0.5), "O4": (1.0, -0.5)}
_LOGDET = ("D", "O1")
_TRACE = ("A", "O5", "I")


# ----------------------------------------------------------------------------------------------- information

POSE_CHUNK = 2048  # poses evaluated at a time by pose_rows


def pose_rows(chain: Chain, ps: ParameterSet, state: State, q: np.ndarray,
              tau: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every target of ``ps`` at every pose q (n, dof), at ``state``: predicted positions (n, k, 3) (m) and
    the unweighted position Jacobian (n, 3k, p) (m per SI unit of each parameter). tau: (n, dof) gravity
    torques for compliance parameters, or None."""
    k, n = len(ps.targets), len(q)
    xyz, J = np.empty((n, k, 3)), np.empty((n, 3 * k, ps.size))  # the caller's own (writable)
    for s in range(0, n, POSE_CHUNK):  # in chunks: the evaluation's temporaries stay bounded
        e = min(s + POSE_CHUNK, n)
        m = (e - s) * k
        data = Data(np.repeat(q[s:e], k, axis=0), np.zeros((m, 3)), np.ones(m), np.tile(np.arange(k), e - s),
                    None if tau is None else np.repeat(tau[s:e], k, axis=0))
        ev = Problem(chain, ps, data).evaluate(state)
        xyz[s:e] = ev.r.reshape(e - s, k, 3)
        J[s:e] = ev.jacobian_rows(np.arange(m)).reshape(e - s, 3 * k, ps.size)
    return xyz, J


@dataclass(frozen=True, eq=False)
class Blocks:
    """The scaled identification Jacobian of candidate poses, one block per pose.

    J: (n, r, p) rows of one pose (divided by their sigma) on the identifiable parameters (times their
    scales); keep: (p,) bool, the parameters of interest (the others are marginalised); task: (p, w) factor
    F of the task weight ``F F^T = J_task^T J_task / n_task`` (the I criterion), or None.
    """

    J: np.ndarray
    keep: np.ndarray
    task: np.ndarray | None = None

    @property
    def n(self) -> int:
        return self.J.shape[0]

    @property
    def p(self) -> int:
        return self.J.shape[2]

    def information(self, index) -> np.ndarray:
        """M (p, p) of the poses ``index``."""
        Jd = self.J[np.asarray(index, int)].reshape(-1, self.p)
        return Jd.T @ Jd

    def weighted_information(self, w) -> np.ndarray:
        """M (p, p) = sum_i w_i J_i^T J_i of weights w (n,) (the candidates of nonzero weight)."""
        w = np.asarray(w, float)
        i = np.flatnonzero(w)
        rows = self.J[i].reshape(-1, self.p)
        return (rows * np.repeat(w[i], self.J.shape[1])[:, None]).T @ rows


def shared_information(rows: np.ndarray, sigma: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Q (p, p) = sum_k K_k^T K_k, the information of an error the rows of a pose share (the robot's
    repeatability, :func:`identification.observability.task_variance`): K_k (3, p) the sum of pose k's rows
    (m, 3, p) (divided by their sigma, as in :class:`Blocks`) each divided once more by its sigma (m,) (m), so
    that an error u_k (m) of pose k adds ``K_k u_k`` to its weighted residuals; pose (m,) the rows' pose index."""
    K = np.zeros((int(pose.max(initial=-1)) + 1, 3, rows.shape[2]))
    np.add.at(K, pose, rows / sigma[:, None, None])
    K = K.reshape(-1, rows.shape[2])
    return K.T @ K


def task_factor(J_task: np.ndarray) -> np.ndarray:
    """F (p, w) with ``F F^T = J_task^T J_task / n_task`` for a task Jacobian (3 n_task, p)."""
    lam, V = np.linalg.eigh(J_task.T @ J_task / (len(J_task) / 3))
    big = lam > len(lam) * np.finfo(float).eps * lam.max()
    return V[:, big] * np.sqrt(lam[big])


def utility(M: np.ndarray, blocks: Blocks, criterion: str) -> float:
    """The criterion of information M (p, p) as a utility to maximise (see the module docstring)."""
    if criterion == "I":
        try:
            X = np.linalg.solve(np.linalg.cholesky(M), blocks.task)
        except np.linalg.LinAlgError:
            return -math.inf
        return -float(np.sum(X ** 2))
    lam = eigenvalues(marginal_information(M, blocks.keep))
    if lam[-1] <= 0:
        return -math.inf
    if criterion in _LOGDET:
        return float(np.sum(np.log(lam)))
    if criterion in ("A", "O5"):
        return -float(np.sum(1.0 / lam))
    a, b = _SPECTRAL[criterion]
    return float(a * np.log(lam[-1]) + b * np.log(lam[0]))


def criterion_value(u: float, criterion: str, p: int, m: int) -> float:
    """A utility (or a bound on it) as the criterion's own value: p parameters of interest, m rows."""
    if criterion == "D":
        return math.exp(u / p)
    if criterion == "O1":
        return math.exp(u / (2 * p)) / math.sqrt(m)
    if criterion in ("A", "I"):
        return -u
    if criterion == "O5":
        return -1.0 / u if u < 0 else math.inf
    return math.exp(u / 2 if criterion == "O3" else u)  # E, O2, O4: u is the log of the value


# ----------------------------------------------------------------------------------------------- batched algebra
# r x r matrices of every candidate are stored batch-last, (r, r, n), so that their factorisations are loops
# over the r columns of operations on (n,) vectors.

def _cholesky(A: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors (r, r, n) of SPD matrices A (r, r, n)."""
    L = np.zeros_like(A)
    for j in range(A.shape[0]):
        L[j, j] = np.sqrt(A[j, j] - np.einsum("kn,kn->n", L[j, :j], L[j, :j]))
        L[j + 1:, j] = (A[j + 1:, j] - np.einsum("ikn,kn->in", L[j + 1:, :j], L[j, :j])) / L[j, j]
    return L


def _logdet(L: np.ndarray) -> np.ndarray:
    """(n,) log det of the matrices whose Cholesky factors are L (r, r, n)."""
    return 2.0 * np.sum(np.log(np.diagonal(L, axis1=0, axis2=1)), axis=1)


def _forward(L: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """L^-1 Z for factors L (r, r, n) and right-hand sides Z (w, r, n)."""
    X = np.empty_like(Z)
    for j in range(L.shape[0]):
        X[:, j] = (Z[:, j] - np.einsum("kn,wkn->wn", L[j, :j], X[:, :j])) / L[j, j]
    return X


def _subtract_gram(B: np.ndarray, W: np.ndarray, s: int) -> None:
    """B_i -= s W_i^T W_i in place, for B (r, r, n) and W (c, r, n)."""
    for a in range(B.shape[0]):
        for b in range(a, B.shape[0]):
            t = s * np.einsum("cn,cn->n", W[:, a], W[:, b])
            B[a, b] -= t
            if b != a:
                B[b, a] -= t


def _products(JT: np.ndarray, P: np.ndarray, r: int) -> np.ndarray:
    """B (r, r, n): ``J_i P J_i^T`` of every block, from JT (p, r n) (the blocks' columns) and P (p, p)."""
    p = P.shape[0]
    J3 = JT.reshape(p, r, -1)
    Y = (P @ JT).reshape(p, r, -1)
    return np.stack([np.einsum("qn,qbn->bn", J3[:, a], Y) for a in range(r)])


class _Sequential:
    """The state of a design under one-pose additions and removals: M, M^-1 (ridged) and, per candidate,
    ``B_i = J_i M^-1 J_i^T`` with the same for the nuisance block (D) or ``Z_i = F^T M^-1 J_i^T`` (A, I and
    the spectral criteria' shortlist)."""

    def __init__(self, blocks: Blocks, criterion: str, design, ridge: float):
        self.blocks, self.criterion, self.ridge = blocks, criterion, ridge
        n, r, p = blocks.J.shape
        self.r = r
        self.JT = np.ascontiguousarray(blocks.J.transpose(2, 1, 0).reshape(p, r * n))
        self.logdet = criterion in _LOGDET
        self.nuis = np.flatnonzero(~blocks.keep) if self.logdet else np.zeros(0, int)
        if criterion == "I":
            self.F = blocks.task
        else:
            self.F = np.eye(p)[:, blocks.keep]
        self.chosen = np.zeros(n, bool)
        self.order: list[int] = []
        for i in design:
            self.chosen[i] = True
            self.order.append(int(i))
        self.refresh()

    def refresh(self) -> None:
        """Recompute M^-1 and the candidate products from the chosen poses."""
        p = self.blocks.p
        self.M = self.blocks.information(self.order) + self.ridge * np.eye(p)
        self.P = np.linalg.inv(self.M)
        self.B = _products(self.JT, self.P, self.r)
        if self.logdet:
            self.Pn = np.linalg.inv(self.M[np.ix_(self.nuis, self.nuis)])
            self.Bn = None  # no nuisance parameters (the registration level: the frame and targets are the aim)
            if len(self.nuis):
                JTn = self.JT.reshape(p, self.r, -1)[self.nuis].reshape(len(self.nuis), -1)
                self.Bn = _products(JTn, self.Pn, self.r)
        else:
            self.Z = (self.F.T @ self.P @ self.JT).reshape(self.F.shape[1], self.r, -1)
        self.updates = 0

    def gains(self, idx: np.ndarray | None, s: int) -> np.ndarray:
        """Change of the utility (closed forms) when each candidate ``idx`` (None: all) is added (s = 1) or
        removed (-1). For the spectral criteria, the A-criterion's change (the shortlist's ranking)."""
        pick = (lambda a: a) if idx is None else (lambda a: a[:, :, idx])
        eye = np.eye(self.r)[:, :, None]
        L = _cholesky(eye + s * pick(self.B))
        if self.logdet:
            g = _logdet(L)
            if len(self.nuis):
                g -= _logdet(_cholesky(eye + s * pick(self.Bn)))
            return g
        return s * np.sum(_forward(L, pick(self.Z)) ** 2, axis=(0, 1))

    def move(self, j: int, s: int) -> None:
        """Add (s = 1) or remove (s = -1) candidate j: ``P' = P - s U C^-1 U^T`` with ``U = P J_j^T``,
        ``C = I + s J_j U = (G^T G)^-1``, and ``B_i' = B_i - s V_i V_i^T``, ``V_i = J_i U G^T``."""
        r, Jj = self.r, self.blocks.J[j]
        self.M += s * Jj.T @ Jj
        U = self.P @ Jj.T
        G = np.linalg.inv(np.linalg.cholesky(np.eye(r) + s * Jj @ U))
        Us = [U]
        if len(self.nuis):
            Un = np.zeros_like(U)
            Un[self.nuis] = self.Pn @ Jj[:, self.nuis].T
            Gn = np.linalg.inv(np.linalg.cholesky(np.eye(r) + s * Jj @ Un))
            Us.append(Un)
        X = (np.hstack(Us).T @ self.JT).reshape(len(Us), r, r, -1)  # X[u, b, a, i] = (J_i U_u)[a, b]
        W = (G @ X[0].reshape(r, -1)).reshape(r, r, -1)  # W[c, a, i] = V_i[a, c]
        _subtract_gram(self.B, W, s)
        if len(self.nuis):
            _subtract_gram(self.Bn, (Gn @ X[1].reshape(r, -1)).reshape(r, r, -1), s)
            UG = Un[self.nuis] @ Gn.T
            self.Pn -= s * UG @ UG.T
        if not self.logdet:
            H = G @ U.T @ self.F  # (r, w)
            self.Z -= s * (H.T @ W.reshape(r, -1)).reshape(self.Z.shape)
        UG = U @ G.T
        self.P -= s * UG @ UG.T
        self.chosen[j] = s > 0
        if s > 0:
            self.order.append(int(j))
        else:
            self.order.remove(int(j))
        self.updates += 1
        if self.updates >= REFRESH:
            self.refresh()

    def utility(self) -> float:
        return utility(self.M - self.ridge * np.eye(self.blocks.p), self.blocks, self.criterion)

    def _exact(self, idx: np.ndarray, s: int) -> np.ndarray:
        """Exact utility change for the spectral criteria (ridged, as the sequential state)."""
        u0 = utility(self.M, self.blocks, self.criterion)
        return np.array([utility(self.M + s * self.blocks.J[i].T @ self.blocks.J[i], self.blocks, self.criterion)
                         for i in idx]) - u0

    def best_addition(self) -> tuple[int, float]:
        """(candidate, gain) of the best pose to add."""
        g = np.where(self.chosen, -np.inf, self.gains(None, 1))
        if self.criterion in _SPECTRAL:
            short = _shortlist(g, SHORTLIST)
            k = int(np.argmax(self._exact(short, 1)))
            return int(short[k]), float(self._exact(short[k:k + 1], 1)[0])
        k = int(np.argmax(g))
        return k, float(g[k])

    def swap_gains(self, short: np.ndarray) -> np.ndarray:
        """(N, K) utility change of adding candidate ``short[k]`` and then removing design pose j (the design
        in sorted order), in closed form: after the addition, ``B_j' = B_j - X_ji (I + B_i)^-1 X_ji^T`` and
        ``Z_j' = Z_j - Z_i (I + B_i)^-1 X_ji^T`` with the cross products ``X_ji = J_j M^-1 J_i^T``."""
        D, J, eye = np.array(sorted(self.order)), self.blocks.J, np.eye(self.r)
        parts = [(self.P, slice(None), self.B, 1.0)]
        if len(self.nuis):
            parts.append((self.Pn, self.nuis, self.Bn, -1.0))
        out = 0.0
        for P, cols, B, sign in parts:
            X = np.einsum("nrq,ksq->nkrs", J[D][:, :, cols] @ P, J[short][:, :, cols])
            Bi = np.moveaxis(B[:, :, short], 2, 0)
            Ci = np.linalg.inv(eye + Bi)
            XC = X @ Ci[None]
            Bj = np.moveaxis(B[:, :, D], 2, 0)[:, None] - XC @ np.swapaxes(X, 2, 3)
            if self.logdet:
                out = out + sign * (np.linalg.slogdet(eye + Bi)[1][None] + np.linalg.slogdet(eye - Bj)[1])
                continue
            Zi, Zj = np.moveaxis(self.Z[:, :, short], 2, 0), np.moveaxis(self.Z[:, :, D], 2, 0)  # (., w, r)
            add = np.einsum("kwr,krs,kws->k", Zi, Ci, Zi)
            Zj2 = Zj[:, None] - Zi[None] @ np.swapaxes(XC, 2, 3)
            rem = np.einsum("nkwr,nkrs,nkws->nk", Zj2, np.linalg.inv(eye - Bj), Zj2)
            out = add[None] - rem
        return out

    def best_removal(self) -> tuple[int, float]:
        """(pose, gain) of the pose whose removal costs least (gain <= 0)."""
        idx = np.array(sorted(self.order))
        g = self._exact(idx, -1) if self.criterion in _SPECTRAL else self.gains(idx, -1)
        k = int(np.argmax(g))
        return int(idx[k]), float(g[k])


def _ridge(blocks: Blocks) -> float:
    return RIDGE * float(np.vdot(blocks.J, blocks.J)) / (blocks.n * blocks.p)


# ----------------------------------------------------------------------------------------------- selection

@dataclass(frozen=True, eq=False)
class Selection:
    """A chosen design: candidate indices (N,) in the order chosen, the criterion's utility, and for the
    relaxation an upper bound on the utility of any N-pose design from the candidates and the relaxed
    weights (n_candidates,)."""

    index: np.ndarray
    criterion: str
    method: str
    utility: float
    bound: float | None = None
    weights: np.ndarray | None = None


def check_choice(criterion: str, method: str) -> None:
    """InputError for an unknown criterion or method, or a relaxation of a criterion that is not concave."""
    if criterion not in CRITERIA:
        raise InputError(f"unknown design criterion {criterion!r}; one of {', '.join(CRITERIA)}")
    if method not in METHODS:
        raise InputError(f"unknown design method {method!r}; one of {', '.join(METHODS)}")
    if method == "relaxation" and criterion in ("O2", "O4"):
        raise InputError(f"criterion {criterion} is not concave: it has no convex relaxation; use D, A, E, I, O1, "
                         f"O3 or O5, or the greedy or exchange method")


def _check(criterion: str, n: int, blocks: Blocks) -> None:
    check_choice(criterion, "greedy")
    if criterion == "I" and blocks.task is None:
        raise InputError("criterion I: no task poses given")
    if not 0 < n <= blocks.n:
        raise InputError(f"{n} poses asked for from {blocks.n} candidates")


def _selection(blocks: Blocks, order, criterion: str, method: str) -> Selection:
    idx = np.array(order, int)
    return Selection(idx, criterion, method, utility(blocks.information(idx), blocks, criterion))


def greedy(blocks: Blocks, n: int, criterion: str = "D", start=()) -> Selection:
    """Add the pose of largest gain, one at a time, to ``start`` (indices) until there are n."""
    _check(criterion, n, blocks)
    st = _Sequential(blocks, criterion, start, _ridge(blocks))
    while len(st.order) < n:
        st.move(st.best_addition()[0], 1)
    return _selection(blocks, st.order, criterion, "greedy")


def exchange(blocks: Blocks, design, criterion: str = "D", max_iter: int = 500, rtol: float = 1e-9,
             pool=None, shortlist: int = SWAP_SHORTLIST) -> Selection:
    """Exchanges from ``design`` while one improves the utility by more than ``rtol`` (relative: of the value
    for A, O5 and I, whose utilities are in their own units, of the log's for the others; an absolute stop left
    I, in m^2, at greedy's design: every gain is below 1e-9 m^2).

    D, A, I (and O1, O5): Fedorov's exchange restricted to a shortlist: the best pair (pose out, candidate in)
    among the design and the ``shortlist`` candidates of largest gain, in closed form. Spectral criteria:
    DETMAX (Mitchell 1974): add the best candidate, then remove the least useful pose.
    pool: candidate indices to exchange with (they must hold the design); default all.
    """
    if pool is not None:
        pool = np.unique(np.asarray(pool, int))
        local = np.searchsorted(pool, design)
        if not np.array_equal(pool[np.minimum(local, len(pool) - 1)], design):
            raise ValueError("exchange: the pool must hold the design")
        sel = exchange(replace(blocks, J=blocks.J[pool]), local, criterion, max_iter, rtol, None, shortlist)
        return replace(sel, index=pool[sel.index])
    _check(criterion, len(design), blocks)
    st = _Sequential(blocks, criterion, design, _ridge(blocks))
    for _ in range(max_iter):
        u = st.utility()  # a log (D, O1, spectral: relative changes of the value) or a value (A, O5: 1 / info;
        tol = rtol * (max(abs(u), 1.0) if criterion in _LOGDET or criterion in _SPECTRAL else abs(u))  # I: m^2)
        if criterion in _SPECTRAL:
            if st.chosen.all():  # every candidate in the design: nothing to exchange
                break
            i, g_add = st.best_addition()
            st.move(i, 1)
            j, g_rem = st.best_removal()
            st.move(j, -1)
            if j == i or g_add + g_rem <= tol:
                break
            continue
        g = np.where(st.chosen, -np.inf, st.gains(None, 1))
        short = _shortlist(g, shortlist)
        if not len(short):  # every candidate in the design: nothing to exchange
            break
        S = st.swap_gains(short)
        j, k = np.unravel_index(int(np.argmax(S)), S.shape)
        if S[j, k] <= tol:
            break
        out = sorted(st.order)[j]
        st.move(int(short[k]), 1)
        st.move(out, -1)
    return _selection(blocks, st.order, criterion, "exchange")


def _shortlist(gains: np.ndarray, k: int) -> np.ndarray:
    """The (at most) ``k`` candidates of largest gain that are not in the design (gain -inf), sorted by index: a
    pose in the design is never offered again (its second copy would count as new information)."""
    free = np.flatnonzero(np.isfinite(gains))
    return np.sort(free[np.argsort(-gains[free], kind="stable")[:k]])


def random_design(blocks: Blocks, n: int, criterion: str = "D", seed: int = 0) -> Selection:
    """n candidates drawn uniformly without replacement (seeded)."""
    _check(criterion, n, blocks)
    idx = np.random.default_rng(seed).choice(blocks.n, n, replace=False)
    return _selection(blocks, idx, criterion, "random")


def _top_sum(v: np.ndarray, n: int) -> float:
    return float(np.sum(np.sort(v)[-n:]))


def _block_sums(rows: np.ndarray, r: int) -> np.ndarray:
    return rows.reshape(-1, r).sum(axis=1)


def gradient_scores(blocks: Blocks, M: np.ndarray, criterion: str, index=None) -> np.ndarray:
    """(n_candidates,) ``trace(G J_i^T J_i)`` with G the (super)gradient of the criterion at M (p, p): the
    variance function of D (``d_i``, Ds-optimality), the A/I sensitivities, or the E supergradient.
    index: only these candidates (their scores, in that order)."""
    J = blocks.J if index is None else blocks.J[np.asarray(index, int)]
    return _row_scores(J.reshape(-1, blocks.p), J.shape[1], blocks, M, criterion)


def _row_scores(rows: np.ndarray, r: int, blocks: Blocks, M: np.ndarray, criterion: str) -> np.ndarray:
    """:func:`gradient_scores` of the candidates whose blocks are ``rows`` (n r, p), r rows each."""
    if criterion in _LOGDET:
        d = _block_sums(np.einsum("ij,ij->i", rows @ np.linalg.inv(M), rows), r)
        nu = np.flatnonzero(~blocks.keep)
        if len(nu):
            rn = rows[:, nu]
            d -= _block_sums(np.einsum("ij,ij->i", rn @ np.linalg.inv(M[np.ix_(nu, nu)]), rn), r)
        return d
    if criterion in _TRACE:
        F = blocks.task if criterion == "I" else np.eye(blocks.p)[:, blocks.keep]
        return _block_sums(np.sum((rows @ np.linalg.solve(M, F)) ** 2, axis=1), r)
    k, nu = np.flatnonzero(blocks.keep), np.flatnonzero(~blocks.keep)
    lam, V = np.linalg.eigh(marginal_information(M, blocks.keep))
    g = np.zeros(blocks.p)
    g[k] = V[:, 0]
    if len(nu):
        g[nu] = -np.linalg.solve(M[np.ix_(nu, nu)], M[np.ix_(nu, k)] @ V[:, 0])
    return _block_sums((rows @ g) ** 2, r)


def multiplicative(blocks: Blocks, n: int, criterion: str = "D", iterations: int = MULT_ITERATIONS,
                   power: float = MULT_POWER) -> np.ndarray:
    """Weights (n_candidates,), ``0 <= w_i <= 1``, ``sum w = n``, near the optimal relaxation, by the
    multiplicative algorithm ``w_i <- w_i s_i^(power e)`` (renormalised) with s_i the gradient scores
    (:func:`gradient_scores`): e = 1 for the log-det criteria D, O1 (Silvey, Titterington and Torsney 1978),
    e = 1/2 for the trace criteria A, O5, I (Fellman 1974). Weights are capped at 1 (a pose is measured once)
    and candidates whose weight falls below ``MULT_PRUNE`` of the mean are dropped for good; ``power`` 2
    converges in fewer steps than the classical 1. A start for rounding and exchanges, and weights for
    :func:`upper_bound`, which certifies what they reach; not a certified optimum."""
    if criterion not in _LOGDET + _TRACE:
        raise ValueError(f"multiplicative: log-det or trace criteria only, not {criterion}")
    exponent = power * (1.0 if criterion in _LOGDET else 0.5)
    r = blocks.J.shape[1]
    idx = np.arange(blocks.n)
    rows = blocks.J.reshape(-1, blocks.p)
    wi = np.full(blocks.n, n / blocks.n)
    for _ in range(iterations):
        M = (rows * np.repeat(wi, r)[:, None]).T @ rows
        scores = _row_scores(rows, r, blocks, M, criterion)
        wi = wi * (scores / scores.max()) ** exponent
        wi *= n / wi.sum()
        alive = wi > MULT_PRUNE * n / len(idx)
        if not alive.all():
            idx, wi = idx[alive], wi[alive]
            rows = rows.reshape(-1, r, blocks.p)[alive].reshape(-1, blocks.p)
        wi = _cap(wi * n / wi.sum(), n)
    w = np.zeros(blocks.n)
    w[idx] = wi
    return w


def _cap(w: np.ndarray, n: int) -> np.ndarray:
    """Weights summing to n with none above 1: the excess spread over the others in proportion."""
    while w.max() > 1 + 1e-12:
        over = w >= 1
        rest = w[~over].sum()
        if rest <= 0:  # every candidate at 1 (as many candidates as poses)
            return np.where(over, 1.0, w)
        w = np.where(over, 1.0, w * (n - over.sum()) / rest)
    return w


def upper_bound(blocks: Blocks, w: np.ndarray, n: int, criterion: str) -> float:
    """An upper bound on the utility of every n-pose design from the candidates, from any weights w
    (n_candidates,) with a nonsingular ``M(w) = sum w_i J_i^T J_i``.

    The criteria are concave in M (convex for A, I), so ``f(M*) <= f(M(w)) + <G, M* - M(w)>`` with G their
    (super)gradient at M(w); over designs of n poses, ``<G, M*>`` is at most the sum of the n largest
    ``<G, J_i^T J_i>``. At the relaxation's optimum the bound equals its value (the KKT conditions), so it
    certifies a relaxation solved on a subset for the whole candidate set. E's bound uses one supergradient:
    loose when the smallest eigenvalue is multiple. O2 and O4 are not concave: InputError.
    """
    return _bound_at(blocks, w, n, criterion)[0]


def _bound_at(blocks: Blocks, w: np.ndarray, n: int, criterion: str) -> tuple[float, float, np.ndarray]:
    """(:func:`upper_bound`, the utility of M(w), the gradient scores at M(w)) from one pass over the candidates."""
    check_choice(criterion, "relaxation")
    M = blocks.weighted_information(w)
    scores = gradient_scores(blocks, M, criterion)
    u = utility(M, blocks, criterion)
    if criterion in _LOGDET:
        bound = u + _top_sum(scores, n) - int(blocks.keep.sum())
    elif criterion in _TRACE:
        lower = -2 * u - _top_sum(scores, n)  # on f = trace(F^T M^-1 F) = -u
        bound = -lower if lower > 0 else 0.0
    else:
        bound = math.log(_top_sum(scores, n))
    return bound, u, scores


def relax(blocks: Blocks, n: int, criterion: str, subset=None, solver: str = "CLARABEL") -> np.ndarray:
    """Weights (n_candidates,) solving the continuous relaxation ``max f(sum w_i J_i^T J_i)``,
    ``0 <= w_i <= 1``, ``sum w = n`` with cvxpy over ``subset`` (indices; default all), zero elsewhere.

    For the solver's sake the parameters are first whitened by the uniform design's information
    ``Mbar = L L^T`` (nuisance parameters ordered first, so that ``theta' = L^T theta`` maps the parameters
    of interest among themselves: their marginal information only changes by the congruence with ``L_kk``).
    D: log_det of X with the LMI ``[[M_nn, M_nk], [M_kn, M_kk - X]] >= 0`` (``X <= S``); A, I: matrix_frac of
    the whitened weight columns (``trace(F^T M^-1 F)``); E: the largest t with ``S >= t I``, as the same LMI.
    """
    import cvxpy as cp

    check_choice(criterion, "relaxation")
    idx = np.arange(blocks.n) if subset is None else np.asarray(subset, int)
    p, pk = blocks.p, int(blocks.keep.sum())
    pn = p - pk
    perm = np.concatenate([np.flatnonzero(~blocks.keep), np.flatnonzero(blocks.keep)])  # nuisance first
    Jp = blocks.J[idx][:, :, perm]
    A = np.einsum("nrp,nrq->npq", Jp, Jp)
    L = np.linalg.cholesky(A.mean(axis=0) * n)
    Linv = np.linalg.inv(L)
    A = Linv @ A @ Linv.T
    w = cp.Variable(len(idx), nonneg=True)
    M = cp.reshape(A.reshape(len(idx), p * p).T @ w, (p, p), order="F")
    M = (M + M.T) / 2
    cons = [w <= 1, cp.sum(w) == n]
    if criterion in _TRACE:
        F = blocks.task[perm] / np.linalg.norm(blocks.task) if criterion == "I" else np.eye(p)[:, pn:]
        objective = cp.Minimize(cp.matrix_frac(Linv @ F, M))
    else:
        if criterion in _LOGDET:
            X = cp.Variable((pk, pk), symmetric=True)
            objective = cp.Maximize(cp.log_det(X))
        else:  # S = L_kk S' L_kk^T >= t I  <=>  S' >= t (L_kk^T L_kk)^-1
            t = cp.Variable()
            Lk = np.linalg.inv(L[pn:, pn:])
            X = t * (Lk @ Lk.T)
            objective = cp.Maximize(t)
        low = M[pn:, pn:] - X
        lmi = cp.bmat([[M[:pn, :pn], M[:pn, pn:]], [M[pn:, :pn], low]]) if pn else low
        cons.append((lmi + lmi.T) / 2 >> 0)
    with warnings.catch_warnings():  # an inaccurate solution is still fine: upper_bound certifies any weights
        warnings.filterwarnings("ignore", message="Solution may be inaccurate")
        problem = cp.Problem(objective, cons)
        try:
            problem.solve(solver=solver)
        except cp.error.SolverError:  # e.g. Clarabel's InsufficientProgress: the first-order SCS still gives weights
            if solver == "SCS":
                raise InputError("relaxation: the solver SCS failed") from None
            solver = f"{solver}, then SCS,"
            try:
                problem.solve(solver="SCS")
            except cp.error.SolverError:
                raise InputError(f"relaxation: the solvers {solver} failed") from None
    if w.value is None:
        raise InputError(f"relaxation: the solver {solver} found no solution")
    out = np.zeros(blocks.n)
    out[idx] = np.clip(w.value, 0.0, 1.0)
    return out


def _start(blocks: Blocks, n: int, criterion: str) -> tuple[np.ndarray, np.ndarray]:
    """A start for the exchanges and the relaxation: (design (n,), candidates ranked best first).

    D, O1: the n largest weights of :func:`multiplicative`, candidates ranked by weight then by gradient score
    at those weights. Others: the greedy design, candidates ranked by gradient score at it (for A and I the
    greedy start leads the exchanges further than the rounded weights at small N).
    """
    if criterion in _LOGDET:
        w = multiplicative(blocks, n, criterion)
        scores = gradient_scores(blocks, blocks.weighted_information(w), criterion)
        rank = np.lexsort((-scores, -w))
        return np.sort(rank[:n]), rank
    design = greedy(blocks, n, criterion).index
    scores = gradient_scores(blocks, blocks.information(design), criterion)
    scores[design] = np.inf
    return np.sort(design), np.argsort(-scores, kind="stable")


def _relative_gap(value: float, bound: float, criterion: str, p: int) -> float:
    """How far above ``value`` a ``bound`` on the utility is, as a ratio of criterion values minus 1 (D:
    ``det^(1/p)``, A and I: the trace, E: lambda_min)."""
    if criterion in _LOGDET:
        return math.expm1((bound - value) / p)
    if criterion in _TRACE:
        return value / bound - 1 if bound < 0 else math.inf  # utilities are -trace
    return math.expm1(bound - value)


def relaxation(blocks: Blocks, n: int, criterion: str = "D", prescreen: int = PRESCREEN,
               rounds: int = RELAX_ROUNDS, gap: float = RELAX_GAP) -> Selection:
    """The relaxation by column generation, its bound over all candidates, rounding and exchanges.

    Round 1 solves it (:func:`relax`) on the ``prescreen`` best-ranked candidates of :func:`_start`; each
    further round keeps the candidates the last solution uses and adds the ``prescreen // 2`` of largest
    gradient score outside them (those that violate its optimality conditions most), until the bound
    (:func:`upper_bound`, valid over every candidate) is within ``gap`` of the relaxed value or after
    ``rounds`` rounds. Rounding keeps the n largest weights; exchanges follow.
    """
    _check(criterion, n, blocks)
    start, rank = _start(blocks, n, criterion)
    subset = np.union1d(start, rank[:prescreen])
    p = int(blocks.keep.sum())
    best_w, best_bound = None, math.inf
    for _ in range(rounds):
        w = relax(blocks, n, criterion, subset)
        bound, value, scores = _bound_at(blocks, w, n, criterion)
        if bound < best_bound:
            best_w, best_bound = w, bound
        if _relative_gap(value, bound, criterion, p) <= gap:
            break
        used = np.flatnonzero(w > 1e-6)
        scores[used] = -np.inf
        subset = np.union1d(used, np.argsort(-scores, kind="stable")[:prescreen // 2])
    rounded = np.sort(np.argsort(-best_w, kind="stable")[:n])
    ex = exchange(blocks, rounded, criterion)
    return replace(ex, method="relaxation", bound=best_bound, weights=best_w)


def select(blocks: Blocks, n: int, criterion: str = "D", method: str = "exchange", seed: int = 0) -> Selection:
    """N poses by name of method (greedy, exchange, relaxation, random) and criterion.

    exchange: from the multiplicative algorithm's rounded weights (D, O1), exchanging with the ``POOL``
    candidates of largest weight at a shortlist of ``2 SWAP_SHORTLIST``; from the greedy design otherwise.
    """
    check_choice(criterion, method)
    if method == "greedy":
        return greedy(blocks, n, criterion)
    if method == "exchange":
        _check(criterion, n, blocks)
        if criterion in _LOGDET:
            start, rank = _start(blocks, n, criterion)
            pool = np.union1d(start, rank[:max(POOL, n + 2 * SWAP_SHORTLIST)])
            return exchange(blocks, start, criterion, pool=pool, shortlist=2 * SWAP_SHORTLIST)
        return exchange(blocks, greedy(blocks, n, criterion).index, criterion)
    if method == "relaxation":
        return relaxation(blocks, n, criterion)
    return random_design(blocks, n, criterion, seed)


# ----------------------------------------------------------------------------------------------- travel

def travel_order(q: np.ndarray, home: np.ndarray | None = None) -> np.ndarray:
    """An order (N,) of the poses q (N, dof) that keeps the robot's travel short: nearest neighbour from the
    pose closest to ``home`` (default zeros), then 2-opt moves, on the largest joint displacement (rad or m)."""
    q = np.asarray(q, float)
    D = np.max(np.abs(q[:, None] - q[None]), axis=2)
    home = np.zeros(q.shape[1]) if home is None else home
    order = [int(np.argmin(np.max(np.abs(q - home), axis=1)))]
    left = set(range(len(q))) - set(order)
    while left:
        nxt = min(left, key=lambda j: (D[order[-1], j], j))
        order.append(nxt)
        left.remove(nxt)
    order = np.array(order)
    improved = True
    while improved:
        improved = False
        for i in range(1, len(order) - 1):
            for j in range(i + 1, len(order)):
                a, b = order[i - 1], order[i]
                c, d = order[j], order[j + 1] if j + 1 < len(order) else None
                before = D[a, b] + (D[c, d] if d is not None else 0.0)
                after = D[a, c] + (D[b, d] if d is not None else 0.0)
                if after < before - 1e-12:
                    order[i:j + 1] = order[i:j + 1][::-1]
                    improved = True
    return order
