"""The flange at one measured pose as CasADi functions: its pose and its body-frame Jacobian w.r.t. every
kinematic, base-frame and compliance parameter, built once per chain and mapped over poses.

CasADi builds the flange ``FK(q + k tau; kin)`` and its Jacobian by automatic differentiation of each joint's
transform (local AD) chained by a backward pass of the flange's origin and rotation in each joint's frame
(reverse accumulation written out), which is about half the operations of differentiating the whole chain
at once; compiled to C when a compiler is available (:mod:`identification.jit`) and evaluated over the poses
of a data set in chunks, directly on numpy buffers (:class:`Mapped`).
"""

from __future__ import annotations

import functools
import hashlib
import pickle
import sys
from pathlib import Path

import casadi as ca
import numpy as np

from calib.robots.chain import JOINT_PARAMETERS, LENGTH_PARAMETERS, PRISMATIC, Chain, parameter_names
from calib.robots.kinematics import CasadiOps, joint_transform  # the chain's one definition
from identification import jit


def _vee(A):
    """Axial vector of the skew part of a 3x3 CasADi expression."""
    return 0.5 * ca.vertcat(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])


class _TrigOps(CasadiOps):
    """CasADi operations for :mod:`calib.robots.kinematics` that take the sine and cosine of listed angle
    symbols from given symbols: trigonometry of parameters shared by all poses is computed once per evaluation
    (in numpy), not once per pose."""

    def __init__(self, table):
        self.table = table  # [(angle symbol, cos symbol, sin symbol)]

    def _lookup(self, t, k):
        if isinstance(t, ca.SX) and t.is_scalar() and t.is_symbolic():
            for row in self.table:
                if ca.is_equal(t, row[0]):
                    return row[k]
        return None

    def cos(self, t):
        v = self._lookup(t, 1)
        return ca.cos(t) if v is None else v

    def sin(self, t):
        v = self._lookup(t, 2)
        return ca.sin(t) if v is None else v


def _d(e, z, table):
    """d e / d z, through the trigonometric symbols of ``table`` too (chain rule d cos = -sin, d sin = cos)."""
    J = ca.jacobian(e, z)
    if not table:
        return J
    cols = ca.horzsplit(J)
    for a, c, s in table:
        j = next(j for j in range(z.shape[0]) if ca.is_equal(z[j], a))
        cols[j] = cols[j] - ca.jacobian(e, c) * s + ca.jacobian(e, s) * c
    return ca.horzcat(*cols)


def _local_functions(T, z, trig, table):
    """For a transform T (4x4 expression of local symbols z and trig symbols): the functions
    ``T(z, trig)`` and ``(d(T c)/dz (3 x n), body-frame rates vee(R^T dR/dz) (3 x n))(z, trig, c)``."""
    c = ca.SX.sym("c", 3)
    e = ca.mtimes(T[:3, :3], c) + T[:3, 3]
    dR = _d(ca.reshape(T[:3, :3], 9, 1), z, table)
    w = ca.horzcat(*[_vee(ca.mtimes(T[:3, :3].T, ca.reshape(dR[:, j], 3, 3))) for j in range(z.shape[0])])
    return ca.Function("local_T", [z, trig], [T]), ca.Function("local_J", [z, trig, c], [_d(e, z, table), w])


def _trig_symbols(z, idx):
    trig = ca.SX.sym("cs", 2 * len(idx))
    return trig, [(z[j], trig[2 * a], trig[2 * a + 1]) for a, j in enumerate(idx)]


def _shared_angles(chain: Chain) -> list[list[int]]:
    """Per joint (and the flange last), the local indices of its angle parameters that only enter through
    sine and cosine (everything but the joint-value carrier theta / offset): their trigonometry is shared."""
    per = JOINT_PARAMETERS[chain.convention]
    out = []
    for j in chain.joints:
        carrier = "offset" if chain.convention == "urdf" else ("theta" if j.kind != PRISMATIC else None)
        out.append([m for m, par in enumerate(per) if par not in LENGTH_PARAMETERS and par != carrier])
    out.append([3, 4, 5])  # flange roll, pitch, yaw
    return out


def _rpy_trig(cr, sr, cp, sp, cy, sy):
    """Rz Ry Rx from the sines and cosines of roll, pitch, yaw."""
    return ca.vertcat(
        ca.horzcat(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        ca.horzcat(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        ca.horzcat(-sp, cp * sr, cp * cr))


class FlangeFunctions:
    """CasADi functions of the flange at one measured pose, built once per chain (on first use), compiled when
    possible and mapped over poses in chunks: every row measured at a pose shares them. Per pose, not per row.

    ``flange(q, tau, kin, k, cs) -> (RT, p)``: the flange rotation R (given as R^T, 3x3) and position p (3,)
    in the robot base frame at joints ``q + k tau``; ``flange_jacobian(q, tau, kin, k, cs, Rb, Wb) -> (RT, p,
    JbT)`` adds the transposed body-frame Jacobian Jb (6 x (n_kin + 6 + dof)) of the flange w.r.t. the
    kinematic parameters, the base (translation, rotation increments) and the compliances, in parameter
    order: column j is the twist (v, w) in the flange frame by which z_j moves the flange relative to the
    measurement frame, ``d(R_b R) / dz_j = R_b R [w]x``, ``d(R_b p) / dz_j = R_b R v`` for the robot's
    parameters, the same for the base's (v in m, w in rad, per unit of z_j). Per-pose inputs (joints,
    torques) come first, the shared ones last: kinematics, compliances, ``cs`` = :meth:`trig` (cos, sin of the
    shared angles), the base rotation R_b and the body rates Wb of its rpy increments (3x3 each, column-major).

    The sines and cosines of parameters shared by all poses come in through ``cs``, computed once per
    evaluation. Get them with :func:`flange_functions` (one instance per chain and process).
    """

    NAMES = ("flange", "flange_jacobian")
    FUNCTION_NAMES = {"flange": "calib_flange", "flange_jacobian": "calib_flange_jacobian"}  # CasADi's names
    POSE_INPUTS = 2  # q, tau; then the shared kin, k, cs

    def __init__(self, chain: Chain, compile: bool | None = None):
        self.chain = chain
        self.dof = chain.dof
        self.n_kin = len(parameter_names(chain))
        npj = len(JOINT_PARAMETERS[chain.convention])
        self._angles = _shared_angles(chain)
        self.angle_index = np.array([i * npj + m for i, idx in enumerate(self._angles) for m in idx], dtype=int)
        self._compile = compile
        self._built = {}
        self._status = {}
        self._maps = {}
        self._pieces = None

    def trig(self, kin: np.ndarray) -> np.ndarray:
        """The shared ``cs`` input: cos, sin (interleaved) of the shared kinematic angles."""
        a = np.asarray(kin, float)[self.angle_index]
        return np.ascontiguousarray(np.stack([np.cos(a), np.sin(a)], axis=1).ravel())

    @property
    def compiled(self) -> bool:
        """Whether the functions built so far run as compiled C (else CasADi's virtual machine)."""
        return all(s.compiled for s in self._status.values())

    @property
    def jit(self) -> jit.JitStatus:
        """Compiled or not, and why not, over the functions built so far."""
        reasons = [s.reason for s in self._status.values() if s.reason]
        return jit.JitStatus(self.compiled, reasons[0] if reasons else None)

    def function(self, name: str) -> ca.Function:
        """Flange function ``name`` (flange, flange_jacobian), built once; the first call builds both (their
        compilations run side by side: a fit needs both)."""
        if name not in self._built:
            names = [n for n in self.NAMES if n not in self._built]
            digest = self._digest() if jit.wanted(self._compile) else None
            if digest is not None:
                for n in names:  # compiled before from the same chain and code: loaded without building it
                    if (hit := jit.find(self.FUNCTION_NAMES[n], digest)) is not None:
                        self._built[n], self._status[n] = hit[0], jit.JitStatus(True, path=str(hit[1]))
                names = [n for n in names if n not in self._built]
            built = jit.compiled_all([self._symbolic(n) for n in names], self._compile)
            for n, (f, status) in zip(names, built):
                self._built[n], self._status[n] = f, status
                if status.compiled and digest is not None:
                    jit.remember(self.FUNCTION_NAMES[n], digest, Path(status.path))
        return self._built[name]

    def _digest(self) -> str | None:
        """Hash of everything the functions are made from: the chain (every field) and the code that builds
        them (this module, the kinematics, the chain's parameters, the compiler driver); None where that code
        cannot be read."""
        code = _builder_code()
        return None if code is None else hashlib.sha256(pickle.dumps(self.chain, protocol=4) + code).hexdigest()

    def mapped(self, name: str, n: int) -> ca.Function:
        """The flange function mapped over n poses (serial; shared inputs not repeated), built once."""
        key = (name, n)
        if key not in self._maps:
            f = self.function(name)
            shared = list(range(self.POSE_INPUTS, f.n_in()))
            self._maps[key] = f.map(f"{f.name()}_{n}", "serial", n, shared, [])
        return self._maps[key]

    def _local_pieces(self):
        if self._pieces is None:
            chain, npj = self.chain, len(JOINT_PARAMETERS[self.chain.convention])
            pieces = []
            for i in range(self.dof + 1):
                idx = self._angles[i]
                zl = ca.SX.sym("z", npj + 1) if i < self.dof else ca.SX.sym("z", 6)
                tl, table = _trig_symbols(zl, idx)
                if i < self.dof:  # the joint's parameters and its value
                    T = joint_transform(_TrigOps(table), chain.convention, chain.joints[i],
                                         [zl[m] for m in range(npj)], zl[npj])
                else:
                    T = ca.vertcat(ca.horzcat(_rpy_trig(*[tl[m] for m in range(6)]), zl[:3]),
                                   ca.horzcat(0, 0, 0, 1))
                pieces.append(_local_functions(T, zl, tl, table))
            self._pieces = pieces
        return self._pieces

    def _symbolic(self, name: str) -> ca.Function:
        if name not in self.NAMES:
            raise ValueError(f"unknown flange function {name!r}; one of {self.NAMES}")
        dof = self.dof
        npj = len(JOINT_PARAMETERS[self.chain.convention])
        q, tau, k = ca.SX.sym("q", dof), ca.SX.sym("tau", dof), ca.SX.sym("k", dof)
        kin = ca.SX.sym("kin", self.n_kin)
        cs = ca.SX.sym("cs", 2 * len(self.angle_index))
        qe = q + k * tau
        pieces = self._local_pieces()
        z, trig, pos = [], [], 0
        for i in range(dof + 1):
            z.append(ca.vertcat(kin[i * npj:(i + 1) * npj], qe[i]) if i < dof else kin[dof * npj:])
            trig.append(cs[pos:pos + 2 * len(self._angles[i])])
            pos += 2 * len(self._angles[i])
        Ts = [pieces[i][0](z[i], trig[i]) for i in range(dof + 1)]
        # backward pass: c[i], B[i] the flange origin and rotation in the frame before transform i
        c = [None] * (dof + 1) + [ca.SX.zeros(3)]
        B = [None] * (dof + 1) + [ca.SX.eye(3)]
        for i in range(dof, -1, -1):
            c[i] = ca.mtimes(Ts[i][:3, :3], c[i + 1]) + Ts[i][:3, 3]
            B[i] = ca.mtimes(Ts[i][:3, :3], B[i + 1])
        R, p = B[0], c[0]
        inputs, in_names = [q, tau, kin, k, cs], ["q", "tau", "kin", "k", "cs"]
        if name == "flange":
            return ca.Function(self.FUNCTION_NAMES[name], inputs, [R.T, p], in_names, ["RT", "p"], {"cse": True})
        # the base: translation (R^T R_b^T, 0), rotation (-R^T [p]x Wb, R^T Wb) (Wb: body rates of its rpy)
        Rb, Wb = ca.SX.sym("Rb", 3, 3), ca.SX.sym("Wb", 3, 3)
        tw_base = ca.vertcat(ca.horzcat(ca.mtimes(R.T, Rb.T), -ca.mtimes(R.T, ca.mtimes(ca.skew(p), Wb))),
                             ca.horzcat(ca.SX.zeros(3, 3), ca.mtimes(R.T, Wb)))
        tw_kin, tw_k = [], []
        for i in range(dof + 1):
            Jc, w = pieces[i][1](z[i], trig[i], c[i + 1])
            tw = ca.vertcat(ca.mtimes(B[i].T, Jc), ca.mtimes(B[i + 1].T, w))  # in the flange frame
            tw_kin.append(tw[:, :npj] if i < dof else tw)
            if i < dof:
                tw_k.append(tw[:, npj] * tau[i])
        Jb = ca.densify(ca.horzcat(*tw_kin, tw_base, *tw_k))
        return ca.Function(self.FUNCTION_NAMES[name], inputs + [Rb, Wb], [R.T, p, Jb.T], in_names + ["Rb", "Wb"],
                           ["RT", "p", "JbT"], {"cse": True})


@functools.lru_cache(maxsize=1)
def _builder_code() -> bytes | None:
    """The source of the modules the flange functions are built by (a change to any of them misses the link);
    None where a module has no readable file."""
    from calib.robots import chain, kinematics

    try:
        return b"".join(Path(m.__file__).read_bytes() for m in (sys.modules[__name__], kinematics, chain, jit))
    except (OSError, TypeError):
        return None


def flange_functions(chain: Chain, compile: bool | None = None) -> FlangeFunctions:
    """The flange functions of a chain, serving 3-DoF and 6-DoF data alike, one instance per chain and
    setting in the process; ``compile``: True to require compiled C, False for CasADi's virtual machine,
    None (default) for compiled when possible (:func:`identification.jit.compiled`)."""
    return _cached(chain, jit.wanted(compile), compile is None)


@functools.lru_cache(maxsize=32)
def _cached(chain: Chain, wanted: bool, optional: bool) -> FlangeFunctions:
    return FlangeFunctions(chain, None if optional and wanted else wanted)


class Mapped:
    """A flange function evaluated over n poses on numpy buffers in place, in chunks of CHUNK poses.

    CasADi maps of a fixed size (shared inputs not repeated) are built once per function
    (:meth:`FlangeFunctions.mapped`): building a map costs time in proportion to its size (the Jacobian's, 10 ms
    at 512 poses), and the chunks keep it small and shared by every problem of the chain. 64 poses: the maps of
    a 1 000-pose problem built in 7 ms instead of 28 (first evaluation), its evaluations as fast (2.6-2.9 ms),
    10 000 poses 1 % slower.
    """

    CHUNK = 64

    def __init__(self, fun: FlangeFunctions, name: str, n: int):
        f = fun.function(name)
        self.name, self.n = f.name(), n
        self.out_shapes = [(n, f.size2_out(i), f.size1_out(i)) for i in range(f.n_out())]
        self.chunks = []
        buffers = {}
        for s in range(0, n, self.CHUNK):
            size = min(self.CHUNK, n - s)
            if size not in buffers:
                buffers[size] = fun.mapped(name, size).buffer()
            self.chunks.append((s, s + size) + buffers[size])

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        """Inputs as C-contiguous float arrays: per-pose ones (n, k) (one pose's values in column-major
        order), shared ones flat. Outputs (n, k2, k1): each pose's k1 x k2 block transposed (column-major)."""
        outs = [np.empty(s) for s in self.out_shapes]
        k = FlangeFunctions.POSE_INPUTS
        shared = [memoryview(a) for a in args[k:]]
        done = set()
        for s, e, buffer, evaluate in self.chunks:
            if id(buffer) not in done:  # the shared inputs once per buffer (chunks of one size share one)
                done.add(id(buffer))
                for i, m in enumerate(shared):
                    buffer.set_arg(k + i, m)
            for i, a in enumerate(args[:k]):
                buffer.set_arg(i, memoryview(a[s:e]))
            for i, o in enumerate(outs):
                buffer.set_res(i, memoryview(o[s:e]))
            evaluate()
            if buffer.ret() != 0:
                raise RuntimeError(f"evaluation of {self.name} failed")
        return outs


def flat(a) -> np.ndarray:
    """``a`` as a C-contiguous float array (the layout :class:`Mapped` hands to CasADi)."""
    return np.ascontiguousarray(a, dtype=float)


