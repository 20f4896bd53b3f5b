"""The whole pipeline against a sequential numpy one, in one run on one machine (issue #14).

    python experiments/numpy_pipeline.py --quick --out experiments/results   # 2-core CPU sizes
    python experiments/numpy_pipeline.py --out experiments/results           # full sizes (GPU)

Both sides get the same prepared problem (object, unit radius r, μ, fingertip hierarchy and
reachability manifold) in the same process.

The sequential side takes one chain and one grasp at a time, in plain numpy / scipy and plain
MuJoCo (the host counterpart of the library's kernels):

* Alg. 1 is the reference of the tests (``experiments/search_reference.py``), fed numpy uniforms and
  a θ oracle: qhull's exact Q (``fsjax.quality.l1_quality_exact``) minus α times the fast
  residual, read from the manifold's distance field by a numpy simplex lookup (the search's own
  θ, in float64).  Each tuple's θ is kept in a dict, the host counterpart of the search's memo
  tables.
* The final check of Sec. V-A: Q of the level-0 tuple (qhull, the cached value, as the library
  reuses the search's Q) and the exact residual of Eq. (5) from a cKDTree of the manifold codes.
* Realisation as ``fsjax.realisation.realise`` does it with ``THROUGHPUT_SETTINGS`` (what
  ``fsjax.synthesize`` uses: no contact optimisation), written out for one hypothesis.  It
  takes the candidates (the nearest samples per finger assignment, the library's host
  function) and checks each aligned hand for collisions.  Then, for the best ``realised`` of
  them, it aligns the hand (Kabsch), opens the colliding fingers, closes every finger until
  contact with breakaway (the same multisection), reads the contacts and gives the geometric
  verdict, then the realised contacts' qhull Q and their load bearing
  (``force_resistance_exact``), then the settle check (the load-bearing candidates, best
  first, closed on the free object in plain MuJoCo, ``fsjax.dynamic.settle_mujoco``, until
  one moves it at most ``settle_limit``).  Forward kinematics is ``mujoco.mj_kinematics``; the signed
  distances of the hand's boxes and capsules to the object's spheres are numpy.  A check whose
  outcome is already decided is skipped (an aligned hand that failed, a finger that is free).
* The dynamic test of every accepted grasp in plain MuJoCo (``fsjax.dynamic.dynamic_test_mujoco``,
  which the library itself runs on a CPU).

It stops after ``numpy_grasps`` accepted grasps or ``numpy_seconds``, whichever comes first
(``numpy.stopped_by`` says which).  The library side is ``fsjax.synthesize`` as ``fsjax bench``
runs it: ``library_grasps`` accepted grasps, then as many that also pass the dynamic test, after
an untimed warm-up call of the same request (which compiles the shapes its rounds meet); it runs
once before the sequential side and once after (``library`` and ``library_after``, ``ratio`` and
``ratio_after``), so that on a shared machine the pair shows the noise.

Written to ``numpy_pipeline_<platform>.json`` (device, commit, date, settings, both sides, the
ratios) and ``.png`` (seconds per accepted grasp by stage):

* grasps that hold per second (accepted: realised touching only at the pads, exact Q of the
  realised contacts above the margin, bearing the load; and through the dynamic test);
* each stage's time per accepted grasp and per unit of work;
* the agreement of the two realisations on the numpy side's hypotheses that passed the final
  check: each candidate's collision check, each realised candidate's geometric verdict and
  contacts, each hypothesis's final verdict.

Rates exclude preparation on both sides (the library's includes and excludes it:
``grasps_per_s`` as ``fsjax.synthesize`` reports it, ``grasps_per_s_excl_prepare`` without
realisation's preparation, which the ratio uses).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import mujoco
import numpy as np
from scipy.spatial import cKDTree

import provenance  # experiments/provenance.py
import search_reference  # the numpy Alg. 1 of the tests

import fsjax
from fsjax import dynamic, evaluation, quality, realisation, reachability, search
from fsjax.grasps import CLEAN, FORCE_CLOSED, Reason
from fsjax.hand import MIN_CONDITION

ROOT = Path(__file__).resolve().parents[1]

STAGES = ("search", "check", "realise", "dynamic")


@dataclasses.dataclass(frozen=True)
class PipelineSettings:
    """Sizes of the comparison (full: a GPU's; ``QUICK``: the 2-core CPU's)."""

    object: str = "bunny"
    radius: str = "r1"
    mu: float = 0.5
    max_iter: int = 100  # maxIter of Alg. 1
    max_rounds: int = 10  # runs of Alg. 1 per chain before it gives up
    library_grasps: int = 500  # fsjax.synthesize(num_grasps=...), twice per library run
    numpy_grasps: int = 50  # the sequential side stops after this many accepted grasps ...
    numpy_seconds: float = 120.0  # ... or after this long, whichever comes first
    dynamic: bool = True  # also the dynamic test (plain MuJoCo on the sequential side)
    agreement: int = 32  # hypotheses both realisations realise, to compare their verdicts
    dynamic_after: bool = False  # the library's run after the sequential side also runs the dynamic test
    theta_cache: bool = True  # the sequential θ keeps every tuple's value (the memo's counterpart)
    seed: int = 0


QUICK = PipelineSettings(library_grasps=100, numpy_grasps=40, numpy_seconds=240.0, agreement=24, dynamic_after=True)


# ----------------------------------------------------------------------------------------
# The sequential side: Alg. 1's θ and the final check
# ----------------------------------------------------------------------------------------


def geom_sdf_np(local: np.ndarray, size: np.ndarray, is_box: np.ndarray) -> np.ndarray:
    """Signed distance (g, S) of points ``local`` (g, S, 3), each in its geom's frame, to boxes
    (half sizes) or capsules (radius, half length) ``size`` (g, 3)."""
    sdf = np.empty(local.shape[:2])
    if is_box.any():
        q = np.abs(local[is_box]) - size[is_box][:, None]
        sdf[is_box] = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
    if (~is_box).any():
        lc, sz = local[~is_box], size[~is_box]
        z = np.clip(lc[..., 2], -sz[:, 1:2], sz[:, 1:2])
        lc = lc - np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1)
        sdf[~is_box] = np.linalg.norm(lc, axis=-1) - sz[:, 0:1]
    return sdf


class PenetrationNp:
    """P of θ for one grasp (``fsjax.search.reach_terms``): the sample of the field's simplex nodes
    nearest to the grasp's code, aligned onto the contacts by Kabsch, and how deep the spheres of
    the term's object model reach into its palm and proximal links (plain MuJoCo kinematics,
    numpy distances)."""

    def __init__(self, problem):
        man, hand = problem.manifold, problem.hand
        f = man.field
        self.nearest = np.asarray(f.nearest).reshape(-1)
        self.codes = np.asarray(man.codes, np.float64)
        self.tips = np.asarray(man.positions, np.float64)
        self.joints = np.asarray(man.joints, np.float64)
        self.lo, self.step, self.bins = np.asarray(f.lo, np.float64), np.asarray(f.step, np.float64), int(f.bins)
        self.strides = self.bins ** np.arange(man.code_size - 1, -1, -1)
        self.model, self.data = hand.model, mujoco.MjData(hand.model)
        self.coupling = np.asarray(hand.coupling, np.float64)
        self.offset = np.asarray(hand.coupling_offset, np.float64)
        self.geoms = np.flatnonzero(~hand.geometry.distal)
        self.size = np.asarray(self.model.geom_size, np.float64)[self.geoms]
        self.is_box = np.asarray(self.model.geom_type)[self.geoms] == int(mujoco.mjtGeom.mjGEOM_BOX)
        self.centres = np.asarray(problem.data.obstacle.centres, np.float64)  # the term's model
        self.radii = np.asarray(problem.data.obstacle.radii, np.float64)

    def sample(self, code: np.ndarray) -> int:
        """Of the samples the field's nodes keep at the D + 1 nodes of the code's Kuhn simplex,
        the one nearest to the code."""
        inside = np.clip(code, self.lo, self.lo + self.step * (self.bins - 1))
        u = (inside - self.lo) / self.step
        base = np.clip(np.floor(u), 0, self.bins - 2)
        order = np.argsort(-(u - base), kind="stable")
        nodes = int(base @ self.strides) + np.concatenate([[0], np.cumsum(self.strides[order])])
        cand = self.nearest[nodes]
        return int(cand[np.argmin(np.linalg.norm(self.codes[cand] - code, axis=-1))])

    def __call__(self, positions: np.ndarray, code: np.ndarray) -> float:
        s = self.sample(code)
        r, t, _, cond = kabsch_np(self.tips[s], positions)
        sv = np.linalg.svd(positions - positions.mean(axis=0), compute_uv=False)
        if not (cond > MIN_CONDITION and sv[1] > MIN_CONDITION * sv[0]):
            return search.UNPLACED_PENETRATION
        self.data.qpos[:] = self.coupling @ self.joints[s] + self.offset
        mujoco.mj_kinematics(self.model, self.data)
        xpos, xmat = self.data.geom_xpos[self.geoms], self.data.geom_xmat.reshape(-1, 3, 3)[self.geoms]
        local = np.matmul(((self.centres - t) @ r)[None] - xpos[:, None], xmat)
        phi = geom_sdf_np(local, self.size, self.is_box) - self.radii[None]
        return max(-float(phi.min()), 0.0)


class ThetaOracle:
    """θ = Q - α R - β P of Eq. (1) and the penetration term for one tuple of one level:
    qhull's Q, the field's R, :class:`PenetrationNp`'s penetration (θ's P: :meth:`term`), float64."""

    def __init__(self, problem, params, cache: bool):
        d = problem.data
        self.positions = [np.asarray(d.positions[i], np.float64) for i in range(d.num_levels)]
        self.normals = [np.asarray(d.normals[i], np.float64) for i in range(d.num_levels)]  # inward
        self.center = np.asarray(d.center, np.float64)
        self.mu, self.torque_scale = float(d.mu), float(d.torque_scale)
        self.num_edges = int(problem.num_edges)
        self.alpha, self.beta = float(params.alpha), float(params.beta)
        self.penetration = PenetrationNp(problem) if problem.data.obstacle is not None else None
        man = problem.manifold
        f = man.field
        if f is None or f.lookup != "simplex":
            raise ValueError("the sequential θ reads the manifold's distance field by its simplex lookup")
        self.values = np.asarray(f.values, np.float64).reshape(-1)
        self.lo, self.step, self.bins = np.asarray(f.lo, np.float64), np.asarray(f.step, np.float64), int(f.bins)
        self.dim = man.code_size
        self.strides = self.bins ** np.arange(self.dim - 1, -1, -1)
        self.code_args = (man.settings.normal_weight, man.settings.normal_code)
        self.cache = {} if cache else None
        self.calls = self.hits = 0

    def residual(self, code: np.ndarray) -> float:
        """The distance field at ``code (D,)``: linear on the Kuhn simplex of its cell, the
        distance to the grid's box added in quadrature outside it."""
        hi = self.lo + self.step * (self.bins - 1)
        inside = np.clip(code, self.lo, hi)
        outside2 = float(np.sum((code - inside) ** 2))
        u = (inside - self.lo) / self.step
        base = np.clip(np.floor(u), 0, self.bins - 2)
        t = u - base
        order = np.argsort(-t, kind="stable")  # decreasing t, ties by axis
        ts = t[order]
        weights = np.concatenate([[1.0 - ts[0]], ts[:-1] - ts[1:], [ts[-1]]])
        node = int(base @ self.strides)
        nodes = node + np.concatenate([[0], np.cumsum(self.strides[order])])
        inner = float(weights @ self.values[nodes])
        return float(np.sqrt(outside2 + inner * inner))

    def parts(self, level: int, units) -> tuple[float, float, float]:
        """(Q, R, penetration) of the tuple ``units`` of ``level`` (θ's P is :meth:`term` of Q and it)."""
        self.calls += 1
        key = (level, tuple(int(u) for u in units))
        if self.cache is not None and key in self.cache:
            self.hits += 1
            return self.cache[key]
        pos, nrm = self.positions[level][list(units)], self.normals[level][list(units)]
        q = float(quality.l1_quality_exact(pos[None], nrm[None], center=self.center, mu=self.mu,
                                           radius=self.torque_scale, num_edges=self.num_edges)[0])
        code = reachability.encode_np(pos, nrm, *self.code_args)
        r = self.residual(code)
        p = 0.0 if self.penetration is None else self.penetration(pos, code)
        if self.cache is not None:
            self.cache[key] = (q, r, p)
        return q, r, p

    def term(self, q: float, p: float) -> float:
        """θ's P (``fsjax.search.penetration_term``): P capped where force closed, the cap elsewhere."""
        if self.penetration is None:
            return 0.0
        cap = search.UNPLACED_PENETRATION
        return min(p, cap) if q > quality.FORCE_CLOSURE_MARGIN else cap

    def __call__(self, level: int, units) -> float:
        q, r, p = self.parts(level, units)
        return q - self.alpha * r - self.beta * self.term(q, p)


def chain_uniforms(rng: np.random.Generator, num_levels: int, settings: search.SearchSettings, num_fingers: int):
    """The uniforms one chain of Alg. 1 consumes (the layout of search_reference.chain_uniforms),
    from numpy's generator."""
    init = rng.random(num_fingers, dtype=np.float32)
    levels = [(rng.random((settings.max_children, num_fingers), dtype=np.float32),
               rng.random((settings.max_iter, 3), dtype=np.float32)) for _ in range(num_levels)]
    return init, levels


def final_check(oracle: ThetaOracle, tree: cKDTree, units, threshold: float) -> tuple[int, dict]:
    """Rules (a) and (b) of Sec. V-A for one level-0 tuple: (reason, the contacts and residual)."""
    pos, nrm = oracle.positions[0][list(units)], oracle.normals[0][list(units)]
    q = oracle.parts(0, units)[0]
    r, index = tree.query(reachability.encode_np(pos, nrm, *oracle.code_args))
    if not quality.force_closed(q):
        reason = Reason.UNSTABLE
    else:
        reason = Reason.ACCEPTED if r <= threshold else Reason.UNREACHABLE
    return int(reason), dict(positions=pos, normals=nrm, quality=q, residual=float(r), sample=int(index))


# ----------------------------------------------------------------------------------------
# The sequential side: realisation in plain MuJoCo and numpy
# ----------------------------------------------------------------------------------------


def kabsch_np(src: np.ndarray, dst: np.ndarray):
    """Least-squares rigid transform R src + t ~ dst (K, 3): R, t, rms, conditioning of src."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = cd - r @ cs
    rms = float(np.sqrt(np.mean(np.sum((src @ r.T + t - dst) ** 2, axis=-1))))
    sv = np.linalg.svd(src - cs, compute_uv=False)
    return r, t, rms, float(sv[1] / max(sv[0], 1e-12))


class SequentialRealiser:
    """One hypothesis at a time, the steps and settings of ``fsjax.realisation.realise``."""

    def __init__(self, rz: realisation.Realiser, manifold, ds: dynamic.DynamicScene | None = None):
        self.rz = rz
        self.ds = ds  # the dynamic test's scene, for the settle check (None: no check)
        self.s = s = rz.settings
        if s.opt_steps > 0:
            raise ValueError("the sequential realisation has no contact optimisation: use opt_steps=0")
        hand = rz.hand
        self.hand = hand
        self.model = hand.model
        self.data = mujoco.MjData(self.model)
        self.coupling = np.asarray(hand.coupling, np.float64)
        self.offset = np.asarray(hand.coupling_offset, np.float64)
        self.K = K = rz.num_fingers
        role, finger = rz.geom_role, rz.geom_finger
        # geom roles, fsjax.realisation's (_PAD, _DISTAL, _PROXIMAL, _PALM)
        pad, distal, proximal, palm = realisation._PAD, realisation._DISTAL, realisation._PROXIMAL, realisation._PALM

        def mask(roles):
            return np.stack([(finger == k) & np.isin(role, roles) for k in range(K)])  # (K, G)

        self.m_fin, self.m_dist, self.m_prox = mask([pad, distal, proximal]), mask([pad, distal]), mask([proximal])
        self.palm = role == palm
        self.shell = role == distal
        self.links = np.isin(role, (proximal, palm))
        self.not_tip = ~np.isin(role, (pad, distal))
        self.finger_geoms = np.flatnonzero(finger >= 0)
        self.all_geoms = np.arange(len(role))
        box, capsule = int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE)
        if not np.all(np.isin(rz.geom_type, (box, capsule))):
            raise ValueError("the sequential realisation knows boxes and capsules only")
        self.is_box = rz.geom_type == box
        self.size = np.asarray(rz.geom_size, np.float64)
        self.centres = np.asarray(rz.obj.centres, np.float64)
        self.radii = np.asarray(rz.obj.radii, np.float64)
        fc = rz.flex_coord
        self.flex = fc
        self.lower, self.upper = np.asarray(hand.lower[fc], np.float64), np.asarray(hand.upper[fc], np.float64)
        self.prox_r, self.dist_r = np.asarray(rz.prox_ratio, np.float64), np.asarray(rz.dist_ratio, np.float64)
        self.dist_up = np.asarray(rz.dist_upper, np.float64)
        self.manifold = manifold
        self.tips = np.asarray(manifold.positions, np.float64)
        self.joints = np.asarray(manifold.joints, np.float64)
        self.symmetries = np.asarray(hand.symmetries)
        self.evaluations = 0  # forward kinematics + distances evaluated

    # -- one configuration -------------------------------------------------------------------
    def _frames(self, qpos: np.ndarray):
        d = self.data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        self.evaluations += 1
        return d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3)

    def _phi(self, qpos: np.ndarray, centres_h: np.ndarray, geoms: np.ndarray):
        """Signed distance (G,) of ``geoms`` to the sphere union (+inf elsewhere) and each one's
        nearest sphere; also the frames."""
        xpos, xmat = self._frames(qpos)
        local = np.matmul(centres_h[None] - xpos[geoms][:, None], xmat[geoms])  # (g, S, 3) in the geom frame
        sdf = geom_sdf_np(local, self.size[geoms], self.is_box[geoms]) - self.radii[None]
        phi = np.full(len(self.size), np.inf)
        sphere = np.zeros(len(self.size), np.int64)
        phi[geoms], sphere[geoms] = sdf.min(axis=1), sdf.argmin(axis=1)
        return phi, sphere, xpos, xmat

    def _qpos(self, base, prox, dist):
        q = base.copy()
        q[self.rz.prox_joint] = prox
        q[self.rz.dist_joint] = np.minimum(dist, self.dist_up)
        return q

    @staticmethod
    def _masked(phi, mask):  # (G,), (K, G) -> (K,)
        return np.min(np.where(mask, phi[None], np.inf), axis=1)

    # -- the steps -----------------------------------------------------------------------------
    def collision_free(self, targets, tips, q) -> bool:
        """Restart rule (c): the aligned hand at the sample's joints touches the object at no
        link but the distal ones (``fsjax.realisation.make_collision_check``)."""
        r, t, rms, cond = kabsch_np(tips, targets)
        if not (rms <= self.s.align_tol and cond > MIN_CONDITION):
            return False
        phi = self._phi(self.coupling @ q + self.offset, (self.centres - t) @ r, self.all_geoms)[0]
        return bool(np.min(phi, where=self.not_tip, initial=np.inf) > -self.s.contact_tol)

    def _first_contact(self, base, centres_h, p0, p1, d0, d1, mask, lo, hi):
        """Multisection for every finger's first contact along prox = p0 + p1 x, dist = d0 + d1 x."""
        s = self.s
        fr = np.linspace(0.0, 1.0, s.close_steps + 1)[1:]
        found = np.zeros(self.K, bool)
        lo, hi = lo.copy(), hi.copy()
        ks = np.arange(self.K)
        for _ in range(s.close_iters):
            xs = lo[None] + fr[:, None] * (hi - lo)[None]  # (T, K)
            hit = np.zeros((len(fr), self.K), bool)
            for i, x in enumerate(xs):
                phi = self._phi(self._qpos(base, p0 + p1 * x, d0 + d1 * x), centres_h, self.finger_geoms)[0]
                hit[i] = self._masked(phi, mask) <= 0.0
                if hit[:i + 1].any(axis=0).all():  # every finger's first hit is known
                    break
            anyh = hit.any(axis=0)
            if not anyh.any():  # nothing touches: the later rounds sample the same points
                break
            j = np.argmax(hit, axis=0)
            new_hi = xs[j, ks]
            new_lo = np.where(j == 0, lo, xs[np.maximum(j - 1, 0), ks])
            lo, hi = np.where(anyh, new_lo, lo), np.where(anyh, new_hi, hi)
            found |= anyh
        return hi, found

    def close(self, q0, centres_h):
        """Open the colliding fingers, close all until contact, breakaway (``realisation._close``)."""
        s, K = self.s, self.K
        base = self.coupling @ q0 + self.offset
        a0 = np.clip(q0[self.flex], self.lower, self.upper)
        a_open, blocked = self.lower.copy(), np.ones(K, bool)
        for f in np.linspace(0.0, 1.0, s.open_steps + 1):
            a = a0 - f * (a0 - self.lower)
            phi = self._phi(self._qpos(base, self.prox_r * a, self.dist_r * a), centres_h, self.finger_geoms)[0]
            free = blocked & (self._masked(phi, self.m_fin) >= 0.0)
            a_open[free] = a[free]
            blocked &= ~free
            if not blocked.any():
                break
        zeros = np.zeros(K)
        a_c, hit = self._first_contact(base, centres_h, zeros, self.prox_r, zeros, self.dist_r, self.m_fin,
                                       a_open, self.upper)
        a_c = np.where(hit, a_c, self.upper)
        prox_c, dist_c = self.prox_r * a_c, np.minimum(self.dist_r * a_c, self.dist_up)
        phi_c = self._phi(self._qpos(base, prox_c, dist_c), centres_h, self.finger_geoms)[0]
        breakaway = hit & (self._masked(phi_c, self.m_prox) <= 0.0) & (self._masked(phi_c, self.m_dist) > 0.0)
        dist_f, hit_dist = dist_c, np.zeros(K, bool)
        if breakaway.any():  # the distal joints close on alone, with the proximal ones held
            dist_b, hit_dist = self._first_contact(base, centres_h, prox_c, zeros, zeros, np.ones(K), self.m_dist,
                                                   dist_c, self.dist_up)
            dist_f = np.where(breakaway, np.where(hit_dist, dist_b, self.dist_up), dist_c)
        missed = ~hit | (breakaway & ~hit_dist)
        qpos = self._qpos(base, prox_c, dist_f)
        phi, sphere, xpos, xmat = self._phi(qpos, centres_h, self.all_geoms)
        return dict(qpos=qpos, phi=phi, sphere=sphere, xpos=xpos.copy(), xmat=xmat.copy(),
                    site=self.data.site_xpos[self.rz.site_id].copy(), blocked=blocked,
                    missed=missed, breakaway=breakaway)

    def _contact_dir(self, g: int, local: np.ndarray) -> np.ndarray:
        """Unit direction, in geom g's frame, from the geom towards a point ``local``."""
        size = self.size[g]
        if self.is_box[g]:
            diff = local - np.clip(local, -size, size)
            dn = np.linalg.norm(diff)
            if dn > 1e-9:
                return diff / dn
            axis = int(np.argmax(np.abs(local) - size))
            out = np.zeros(3)
            out[axis] = np.sign(local[axis]) + (local[axis] == 0)
            return out
        diff = local - np.array([0.0, 0.0, np.clip(local[2], -size[1], size[1])])
        return diff / max(np.linalg.norm(diff), 1e-12)

    def contacts(self, c, centres_h):
        """Each finger's contact on the object and the inward normal there, hand frame."""
        s = self.s
        positions, normals = np.zeros((self.K, 3)), np.zeros((self.K, 3))
        for k in range(self.K):
            idx = np.flatnonzero(self.m_dist[k])
            g = int(idx[np.argmin(c["phi"][idx])])
            sph = c["sphere"][g]
            local = c["xmat"][g].T @ (centres_h[sph] - c["xpos"][g])
            u = c["xmat"][g] @ self._contact_dir(g, local)
            positions[k] = centres_h[sph] - self.radii[sph] * u if c["phi"][g] <= s.contact_tol else c["site"][k]
            normals[k] = u
        phi = c["phi"]
        touching = self._masked(phi, self.m_dist) <= s.contact_tol
        on_pad = phi[self.rz.pad_geom] <= s.contact_tol
        non_pad = bool(np.min(phi, where=self.shell, initial=np.inf) <= 0.0
                       or np.min(phi, where=self.links, initial=np.inf) <= s.link_clearance)
        return positions, normals, touching, on_pad, non_pad

    def realise_candidate(self, targets, tips, q0):
        """Align, open and close, contacts, geometric verdict (``realisation.verdict``)."""
        s = self.s
        sd = np.min(np.linalg.norm(targets[:, None] - self.centres[None], axis=-1) - self.radii[None], axis=1)
        if np.any(np.abs(sd) > s.surface_tol) or not np.all(np.isfinite(targets)):
            return dict(reason=int(Reason.OFF_OBJECT))
        r, t, rms, cond = kabsch_np(tips, targets)
        if not (rms <= s.align_tol and cond > MIN_CONDITION and np.all(np.isfinite(r))):
            return dict(reason=int(Reason.ALIGN_FAILED))
        centres_h = (self.centres - t) @ r
        c = self.close(q0, centres_h)
        pos, nrm, touching, on_pad, non_pad = self.contacts(c, centres_h)
        palm_phi = float(np.min(c["phi"], where=self.palm, initial=np.inf))
        if palm_phi < 0.0:
            reason = Reason.PALM
        elif c["blocked"].any():
            reason = Reason.BLOCKED
        elif c["missed"].any() or not touching.all():
            reason = Reason.MISSED
        elif non_pad or not on_pad.all():
            reason = Reason.NON_PAD
        else:
            reason = Reason.ACCEPTED
        return dict(reason=int(reason), rot=r, trans=t, qpos=c["qpos"], contacts=pos @ r.T + t,
                    contact_normals=nrm @ r.T)

    def realise(self, positions, normals) -> dict:
        """One hypothesis (K, 3) contacts and inward normals: its candidates, the best of them
        realised and judged (``realisation.realise``); the chosen one's verdict and realisation."""
        s, rz = self.s, self.rz
        sample, perm_id, resid = realisation.candidates(self.manifold, self.hand.symmetries, positions[None],
                                                        normals[None], s.neighbours)
        sample, perm_id, resid = sample[0], perm_id[0], resid[0]
        perms = self.symmetries[perm_id]  # (P, K)
        targets = positions[perms]  # (P, K, 3)
        tips, q0 = self.tips[sample], self.joints[sample]
        free = np.array([self.collision_free(targets[p], tips[p], q0[p]) for p in range(len(sample))])
        M = int(min(max(s.realised, 1), len(sample)))
        Me = int(min(M * max(s.tiers, 1), len(sample)))
        order = np.argsort(np.where(free, 0.0, 1e3) + resid, kind="stable")[:Me]
        outs = [dict(reason=int(Reason.NOT_RUN))] * Me
        geometric = np.full(Me, int(Reason.NOT_RUN))
        reasons = np.full(Me, int(Reason.NOT_RUN))
        merit = np.full(Me, np.nan)
        load_bearing = False
        for start in range(0, Me, M):  # a tier at a time, until one of its candidates passes
            tier = range(start, min(start + M, Me))
            for j in tier:
                p = order[j]
                o = self.realise_candidate(targets[p], tips[p], q0[p]) if free[p] else dict(reason=int(Reason.COLLIDING))
                geometric[j] = o["reason"]
                reason, resistance = o["reason"], np.nan
                if reason == Reason.ACCEPTED:
                    n = o["contact_normals"] / np.linalg.norm(o["contact_normals"], axis=-1, keepdims=True)
                    o["quality"] = float(quality.l1_quality_exact(o["contacts"][None], n[None], center=rz.obj.com,
                                                                  mu=rz.obj.mu, radius=rz.obj.radius)[0])
                    if not quality.force_closed(o["quality"]):
                        reason = Reason.NOT_FORCE_CLOSED
                    elif s.hold_ratio > 0:
                        resistance = float(quality.force_resistance_exact(
                            o["contacts"][None], o["contact_normals"][None], center=rz.obj.com, mu=rz.obj.mu)[0])
                        if not resistance >= s.hold_ratio:
                            reason = Reason.WEAK
                outs[j] = o
                reasons[j] = int(reason)
                merit[j] = resistance if s.hold_ratio > 0 else o.get("quality", np.nan)
            load_bearing |= bool(np.any(reasons[list(tier)] == Reason.ACCEPTED))
            if self.ds is not None and s.settle_limit > 0:
                # the tier's load-bearing candidates, best first, until one stays put while the hand closes
                merit_ = np.where(reasons == Reason.ACCEPTED, np.nan_to_num(merit, nan=0.0), -np.inf)
                for j in np.argsort(-merit_, kind="stable"):
                    if reasons[j] != Reason.ACCEPTED:
                        break
                    o = outs[j]
                    quat = realisation._mat_to_quat(np.asarray(o["rot"], np.float64))
                    st = self.ds.targets(np.asarray(o["qpos"], np.float64)[None])
                    shift = dynamic.settle_mujoco(self.ds, np.asarray(o["trans"], np.float64)[None], quat[None],
                                                  st["qpos_pregrasp"], st["ctrl_pregrasp"], st["ctrl_grasp"],
                                                  st["ctrl_squeeze"], threads=1)[0]
                    if shift <= s.settle_limit:
                        break
                    reasons[j] = Reason.PUSHED
            if np.any(reasons == Reason.ACCEPTED):
                break
        score = np.where(reasons == Reason.ACCEPTED, 1e6 + np.nan_to_num(merit, nan=0.0), reasons.astype(np.float64))
        best = int(np.argmax(score))
        chosen = outs[best]
        return dict(ok=bool(reasons[best] == Reason.ACCEPTED), reason=int(reasons[best]), free=free, order=order,
                    geometric=geometric, reasons=reasons, sample=int(sample[order[best]]),
                    perm=perms[order[best]], realisation=chosen, outcomes=outs,
                    any_free=bool(free.any()),
                    any_clean=bool(np.isin(reasons, CLEAN).any()),
                    any_force_closed=bool(np.isin(reasons, FORCE_CLOSED).any()), any_load_bearing=load_bearing,
                    targets=targets, tips=tips, q0=q0)


def dynamic_holds(ds: dynamic.DynamicScene, rot, trans, qpos) -> bool:
    """The dynamic test of one realised grasp in plain MuJoCo."""
    quat = realisation._mat_to_quat(np.asarray(rot, np.float64))
    st = ds.targets(np.asarray(qpos, np.float64)[None])
    disp, rot_, _ = dynamic.dynamic_test_mujoco(ds, np.asarray(trans)[None], quat[None], st["qpos_pregrasp"],
                                                st["ctrl_pregrasp"], st["ctrl_grasp"], st["ctrl_squeeze"])
    s = ds.settings
    return bool(np.all((disp < s.max_displacement) & (rot_ < np.deg2rad(s.max_rotation_deg))))


# ----------------------------------------------------------------------------------------
# The two sides
# ----------------------------------------------------------------------------------------


def run_numpy(problem, s: PipelineSettings, rz, ds, progress=print) -> tuple[dict, list]:
    """The sequential pipeline until ``numpy_grasps`` are accepted or ``numpy_seconds`` pass;
    returns its record and the hypotheses it realised (for the agreement check)."""
    params = search.Params.default()
    settings = search.SearchSettings(max_iter=s.max_iter)
    t0 = time.perf_counter()
    oracle = ThetaOracle(problem, params, s.theta_cache)
    tree = realisation._code_tree(problem.manifold)  # the library's host tree of the codes
    seq = SequentialRealiser(rz, problem.manifold, ds)
    d = problem.data
    data = SimpleNamespace(**{k: np.asarray(getattr(d, k)) for k in
                              ("size", "child_start", "child_count", "nbr_start", "nbr_count")})
    prepare_s = time.perf_counter() - t0
    rng = np.random.default_rng(s.seed)
    K, L, zeta, threshold = problem.num_fingers, d.num_levels, float(params.zeta), float(params.residual_threshold)
    times = dict.fromkeys(STAGES, 0.0)
    funnel = dict(chains=0, hypotheses=0, force_closed=0, reachable=0, collision_free=0, realised=0,
                  realised_force_closed=0, load_bearing=0, settled=0, accepted=0, dynamic=0)
    rounds, realised = [], []
    start = time.perf_counter()
    stopped_by = "grasps"
    while funnel["accepted"] < s.numpy_grasps:
        if time.perf_counter() - start > s.numpy_seconds:
            stopped_by = "seconds"
            break
        funnel["chains"] += 1
        for r in range(s.max_rounds):
            t = time.perf_counter()
            units, _ = search_reference.alg1(data, oracle, chain_uniforms(rng, L, settings, K), settings, K, zeta)
            t1 = time.perf_counter()
            reason, checked = final_check(oracle, tree, units, threshold)
            t2 = time.perf_counter()
            times["search"] += t1 - t
            times["check"] += t2 - t1
            funnel["hypotheses"] += 1
            funnel["force_closed"] += reason != Reason.UNSTABLE
            if reason != Reason.ACCEPTED:
                continue
            funnel["reachable"] += 1
            out = seq.realise(checked["positions"], checked["normals"])
            times["realise"] += time.perf_counter() - t2
            realised.append(dict(positions=checked["positions"], normals=checked["normals"], out=out))
            for key in ("collision_free", "realised", "realised_force_closed"):
                funnel[key] += out[{"collision_free": "any_free", "realised": "any_clean",
                                    "realised_force_closed": "any_force_closed"}[key]]
            funnel["load_bearing"] += out["any_load_bearing"]
            if not out["ok"]:
                continue
            funnel["settled"] += 1
            funnel["accepted"] += 1
            rounds.append(r + 1)
            if s.dynamic:
                t3 = time.perf_counter()
                o = out["realisation"]
                funnel["dynamic"] += dynamic_holds(ds, o["rot"], o["trans"], o["qpos"])
                times["dynamic"] += time.perf_counter() - t3
            break
        if progress and funnel["chains"] % 5 == 0:
            progress(f"numpy: {funnel['accepted']} accepted after {funnel['chains']} chains, "
                     f"{time.perf_counter() - start:.0f} s")
    wall = time.perf_counter() - start
    acc = funnel["accepted"]
    busy = times["search"] + times["check"] + times["realise"]
    rec = dict(prepare_s=prepare_s, wall_s=wall, stopped_by=stopped_by, requested=s.numpy_grasps,
               seconds_cap=s.numpy_seconds, funnel=funnel, times=times, rounds_mean=float(np.mean(rounds)) if rounds else None,
               theta_calls=oracle.calls, theta_cache_hits=oracle.hits, closure_evaluations=seq.evaluations,
               stable_grasps_per_s=acc / busy if busy else 0.0,
               dynamic_grasps_per_s=funnel["dynamic"] / (busy + times["dynamic"]) if s.dynamic else None,
               seconds_per_accepted={k: (v / acc if acc else None) for k, v in times.items()},
               per_unit=dict(search_s_per_hypothesis=times["search"] / max(funnel["hypotheses"], 1),
                             check_s_per_hypothesis=times["check"] / max(funnel["hypotheses"], 1),
                             realise_s_per_hypothesis=times["realise"] / max(funnel["reachable"], 1),
                             dynamic_s_per_grasp=times["dynamic"] / acc if acc and s.dynamic else None))
    return rec, realised


def run_library(problem, s: PipelineSettings, warm_up: bool = True, dynamic_too: bool = True,
                progress=print) -> dict:
    """``fsjax.synthesize`` as ``fsjax bench`` runs it: ``library_grasps`` accepted grasps, then
    (``dynamic_too``) as many that also pass the dynamic test.  ``warm_up``: first the
    accepted-grasps call once untimed with another key, which compiles the shapes its rounds
    meet, and on an accelerator the dynamic test's MJX kernel on one grasp."""
    settings = search.SearchSettings(max_iter=s.max_iter)
    block = evaluation.default_block(s.library_grasps)
    rec = dict(block=block, requested=s.library_grasps)
    if warm_up:
        t0 = time.perf_counter()
        res = evaluation.synthesize_grasps(problem, jax.random.PRNGKey(99), s.library_grasps, block=block,
                                           settings=settings, dynamic=False, max_rounds=s.max_rounds)
        if s.dynamic and jax.default_backend() != "cpu" and res.batch.stats["found"]:
            # the MJX kernel of the dynamic test (its one compiled chunk) on one grasp; on a CPU
            # the library runs plain MuJoCo, which compiles nothing
            ds = dynamic.DynamicScene.build(res.realiser)
            dynamic.dynamic_test(evaluation._take(res.batch, np.arange(1)), res.realiser, ds)
        rec["warmup_s"] = time.perf_counter() - t0
    for label, dyn in (("stable", False), ("dynamic", True)):
        if dyn and not (s.dynamic and dynamic_too):
            continue
        res = evaluation.synthesize_grasps(problem, jax.random.PRNGKey(s.seed), s.library_grasps, block=block,
                                           settings=settings, dynamic=dyn, max_rounds=s.max_rounds)
        st = res.batch.stats
        times = {{"final_check": "check"}.get(k, k): v for k, v in res.times.items()}
        busy = st["seconds"] - times.get("prepare_realisation", 0.0)
        found = st["found"]
        funnel = st["funnel"]
        part = {k: st[k] for k in ("found", "blocks", "chains_run", "seconds", "grasps_per_s", "message", "funnel")}
        # per grasp returned (found), as grasps_per_s counts them; the last round may accept a few more
        part.update(times=times, grasps_per_s_excl_prepare=found / busy,
                    seconds_per_accepted={k: (times.get(k, 0.0) / found if found else None) for k in STAGES})
        hyp = funnel.get("hypotheses", 0)
        # every round searches the whole block, the chains already accepted too: per chain searched
        # as well as per hypothesis (a pending chain's result)
        part["chains_searched"] = block * st["rounds_run"] if st["blocks"] == 1 else None
        part["per_unit"] = dict(search_s_per_hypothesis=times.get("search", 0.0) / max(hyp, 1),
                                search_s_per_chain_searched=times.get("search", 0.0) / part["chains_searched"]
                                if part["chains_searched"] else None,
                                check_s_per_hypothesis=times.get("check", 0.0) / max(hyp, 1),
                                realise_s_per_hypothesis=times.get("realise", 0.0) / max(funnel.get("reachable", 0), 1))
        if dyn:
            part["per_unit"]["dynamic_s_per_grasp"] = times.get("dynamic", 0.0) / max(funnel.get("accepted", 0), 1)
        rec[label] = part
        progress(f"library {label}: {found} in {st['seconds']:.1f} s ({part['grasps_per_s_excl_prepare']:.2f}/s; "
                 + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()) + ")")
    return rec


def agreement(rz, manifold, realised: list, count: int, ds: dynamic.DynamicScene | None = None) -> dict:
    """The library's batched realisation on the sequential side's first ``count`` hypotheses.

    Compares each candidate's collision check (``Kernels.check``), the geometric verdict of each
    candidate the sequential side realised (``Kernels.plain``: align, open, close, verdict) and
    the realised contacts where both accept, and each hypothesis's final verdict
    (``realisation.realise``: candidates, closures, realised Q, load bearing, the choice).
    """
    rows = realised[:count]
    if not rows:
        return dict(hypotheses=0)
    kernels = realisation.Kernels.build(rz)
    chunk = 1024  # realise()'s default (on a CPU its chunks of realisation.CPU_CHUNK)
    targets = np.stack([r["out"]["targets"] for r in rows])  # (n, P, K, 3)
    tips = np.stack([r["out"]["tips"] for r in rows])
    q0 = np.stack([r["out"]["q0"] for r in rows])
    n, P, K, _ = targets.shape
    free = realisation._padded_calls(kernels.check, [targets.reshape(-1, K, 3), tips.reshape(-1, K, 3),
                                                     q0.reshape(n * P, -1)], chunk).reshape(n, P)
    free_np = np.stack([r["out"]["free"] for r in rows])
    order = np.stack([r["out"]["order"] for r in rows])  # (n, M) the candidates the sequential side realised

    def pick(a):
        return np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)

    geo_np = np.stack([r["out"]["geometric"] for r in rows])
    run = pick(free_np) & (geo_np != Reason.NOT_RUN)  # a later tier is realised only where needed
    o = realisation._padded_calls(kernels.plain, [pick(targets)[run], pick(tips)[run], pick(q0)[run]], chunk)
    geo_lib = np.full(order.shape, int(Reason.COLLIDING))
    geo_lib[run] = np.asarray(o.reason)
    lib_contacts = np.full(order.shape + (K, 3), np.nan)
    lib_contacts[run] = np.asarray(o.positions)
    both = np.argwhere((geo_lib == Reason.ACCEPTED) & (geo_np == Reason.ACCEPTED))
    diff = [float(np.max(np.linalg.norm(lib_contacts[i, j] - rows[i]["out"]["outcomes"][j]["contacts"], axis=-1)))
            for i, j in both]
    lib = realisation.realise(rz, manifold, np.stack([r["positions"] for r in rows]),
                              np.stack([r["normals"] for r in rows]), kernels=kernels,
                              settle=None if ds is None else dynamic.settle_check(ds, use_mjx=False))
    reason_np = np.array([r["out"]["reason"] for r in rows])
    return dict(
        hypotheses=n, candidates=int(n * P), collision_check_agree=int(np.sum(free == free_np)),
        realised_candidates=int(run.sum()), geometric_verdict_agree=int(np.sum((geo_lib == geo_np)[run])),
        geometric_disagreements=[dict(hypothesis=int(i), candidate=int(j), library=int(geo_lib[i, j]),
                                      numpy=int(geo_np[i, j])) for i, j in np.argwhere((geo_lib != geo_np) & run)],
        contacts_both_accepted=len(diff),
        contact_diff_m=dict(median=float(np.median(diff)), max=float(np.max(diff))) if diff else None,
        final_verdict_agree=int(np.sum(lib["reason"] == reason_np)),
        final_ok_agree=int(np.sum(lib["ok"] == (reason_np == Reason.ACCEPTED))),
        final_disagreements=[dict(hypothesis=int(i), library=int(lib["reason"][i]), numpy=int(reason_np[i]))
                             for i in np.flatnonzero(lib["reason"] != reason_np)])


# ----------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------


def ratios(lib: dict, seq: dict) -> dict:
    """Library over sequential: grasps that hold per second, and each stage's time per accepted
    grasp (sequential over library)."""
    out = dict(stable=lib["stable"]["grasps_per_s_excl_prepare"] / seq["stable_grasps_per_s"]
               if seq["stable_grasps_per_s"] else None)
    if "dynamic" in lib and seq.get("dynamic_grasps_per_s"):
        out["dynamic"] = lib["dynamic"]["grasps_per_s_excl_prepare"] / seq["dynamic_grasps_per_s"]
    per = {}
    for k in STAGES:
        a = seq["seconds_per_accepted"].get(k)
        b = lib["dynamic" if k == "dynamic" and "dynamic" in lib else "stable"]["seconds_per_accepted"].get(k)
        per[k] = a / b if a and b else None
    out["seconds_per_accepted_numpy_over_library"] = per
    return out


def plot(result: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seq, lib = result["numpy"], result["library"]
    x = np.arange(len(STAGES))
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for dx, label, per in ((-0.2, "sequential numpy / MuJoCo", seq["seconds_per_accepted"]),
                           (0.2, "fsjax.synthesize", {k: lib["dynamic" if k == "dynamic" and "dynamic" in lib
                                                              else "stable"]["seconds_per_accepted"].get(k)
                                                      for k in STAGES})):
        ax.bar(x + dx, [per.get(k) or 0.0 for k in STAGES], 0.4, label=label)
    ax.set_yscale("log")
    ax.set_xticks(x, STAGES)
    ax.set_ylabel("seconds per accepted grasp")
    r = result["ratio"]
    r2 = result.get("ratio_after", r)
    def x(v):
        return "-" if v is None else f"{v:.1f}x"

    dyn = f"; through the dynamic test {x(r.get('dynamic'))} / {x(r2.get('dynamic'))}" if r.get("dynamic") else ""
    ax.set_title(f"{result['object']} {result['radius']} on {result['device']} ({result['commit']}, {result['date']})\n"
                 f"held grasps / s, library over numpy (library run before / after):\n"
                 f"accepted {x(r['stable'])} / {x(r2['stable'])}{dyn} (bars: the run before)", fontsize=7)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true", help="the 2-core CPU sizes (QUICK)")
    ap.add_argument("--object", default=None)
    ap.add_argument("--radius", default=None)
    ap.add_argument("--library-grasps", type=int, default=None)
    ap.add_argument("--numpy-grasps", type=int, default=None)
    ap.add_argument("--numpy-seconds", type=float, default=None)
    ap.add_argument("--no-dynamic", action="store_true")
    ap.add_argument("--tag", default="", help="suffix of the result file names")
    ap.add_argument("--seed", type=int, default=None, help="seed of both sides' random numbers (default 0)")
    args = ap.parse_args(argv)
    s = QUICK if args.quick else PipelineSettings()
    changes = {k: v for k, v in dict(object=args.object, radius=args.radius, library_grasps=args.library_grasps,
                                     numpy_grasps=args.numpy_grasps, numpy_seconds=args.numpy_seconds,
                                     seed=args.seed).items()
               if v is not None}
    if args.no_dynamic:
        changes["dynamic"] = False
    s = dataclasses.replace(s, **changes)
    fsjax.enable_compilation_cache()
    device = jax.devices()[0]
    result = dict(benchmark="numpy_pipeline", device=str(getattr(device, "device_kind", device)),
                  platform=device.platform, commit=provenance.commit(), date=time.strftime("%Y-%m-%d"),
                  object=s.object, radius=s.radius, mu=s.mu, settings=dataclasses.asdict(s), quick=args.quick)
    name = f"numpy_pipeline_{device.platform}{args.tag}"

    t0 = time.perf_counter()
    problem = search.prepare(s.object, radius=s.radius, mu=s.mu)
    rz = realisation.for_problem(problem, settings=realisation.THROUGHPUT_SETTINGS)
    ds = dynamic.DynamicScene.build(rz)
    result.update(prepare_s=time.perf_counter() - t0, units=len(problem.space), level_sizes=list(problem.level_sizes),
                  manifold_samples=problem.manifold.size)
    print(f"{s.object} {s.radius}: {result['units']} units, levels {result['level_sizes']}, "
          f"prepared in {result['prepare_s']:.1f} s on {result['device']}")

    result["library"] = run_library(problem, s)
    provenance.write_json(args.out, name + ".json", result)
    seq, realised = run_numpy(problem, s, rz, ds)
    result["numpy"] = seq
    print(f"numpy: {seq['funnel']['accepted']} accepted ({seq['funnel']['dynamic']} held) in {seq['wall_s']:.1f} s, "
          f"stopped by {seq['stopped_by']}: {seq['stable_grasps_per_s']:.3f}/s")
    result["ratio"] = ratios(result["library"], seq)
    provenance.write_json(args.out, name + ".json", result)
    # the library again after the sequential side: on a shared machine the pair brackets the noise
    result["library_after"] = run_library(problem, s, warm_up=False, dynamic_too=s.dynamic_after)
    result["ratio_after"] = ratios(result["library_after"], seq)
    provenance.write_json(args.out, name + ".json", result)
    result["agreement"] = agreement(rz, problem.manifold, realised, s.agreement, ds)
    provenance.write_json(args.out, name + ".json", result)
    print("ratio:", result["ratio"])
    print("ratio, library run after:", result["ratio_after"])
    print("agreement:", {k: v for k, v in result["agreement"].items() if not isinstance(v, list)})
    print(f"wrote {plot(result, args.out / (name + '.png'))}")


if __name__ == "__main__":
    main()
