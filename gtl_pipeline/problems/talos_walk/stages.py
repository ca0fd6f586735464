"""The walking NLP in stage order: the form a structure-exploiting solver (fatrop) needs.

fatrop solves  min sum_k l_k(x_k, u_k)  s.t.  x_k+1 = F_k(x_k, u_k),  lo <= g_k(x_k, u_k) <= hi  with
a Riccati recursion over the stages, so every row and every Hessian entry must live in one stage.
The block NLP of transcription.py has three couplings that do not; each becomes a stage quantity:

* the interval rows (collocation defects; path and inverse-dynamics rows between the knots) see
  knot k+1. The next knot's acceleration is a control `ahat_k` of stage k, the next knot's (q, v) the
  scheme's explicit step from (q_k, v_k, a_k, ahat_k): the defects become the dynamics, and the rows
  between the knots stage-k rows of the substituted interpolant;
* periodicity ties the last knot to the first: (q_0, v_0) is carried along as a constant state c and
  checked against the mirror map at the impact (the impact block, unchanged, reads c_N);
* the gait features are means over the step: a running sum s is a state, its end value the row.

The impact velocity, the impulse and T are controls of the last stage. Stage k's variables are
(x_k, u_k): x_0 = (q, v, a), x_k = (q, v, a, c, s) for k >= 1; u_k = (ahat, vb, ab, f), u_N = (vb, ab,
f, T, vplus, lam). The rows are [dynamics_0, rows_0, dynamics_1, rows_1, ..., rows_N]. The knot,
interior and impact blocks are the transcription's own (the interior ones composed with the step),
so this is the same NLP re-parametrised: the same optima (tests/test_stage_nlp.py).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from gtl_pipeline.problems.blocks import BlockKind, BlockNLP
from gtl_pipeline.problems.schemes import get_scheme, sample_grid

NJ = 12
N_COPY, N_SUM = 2 * NJ, 3  # the carried (q_0, v_0) and the running sums of the three gait means


@dataclass
class StageNLP:
    """The stage-ordered block NLP over y and how it maps to the transcription's w."""

    nlp: BlockNLP
    nx: list[int]
    nu: list[int]
    ng: list[int]
    w_index: np.ndarray  # w = y[w_index]
    ahat_index: np.ndarray  # [N, 12]: y index of ahat_k (= a_k+1 at a consistent point)
    copy_index: np.ndarray  # [N, 24]: y index of c_k, k = 1..N
    sum_index: np.ndarray  # [N, 3]: y index of s_k, k = 1..N
    mean_weights: np.ndarray  # [N+1]: the trapezoid weight of each knot in the gait means
    mean_inputs: ca.Function  # (w, tau) -> [3, N+1]: the knots' mean integrands
    bounds_w: object  # the transcription's bounds(tau)
    g_old: np.ndarray  # per row: the transcription's row it is (bounds, multiplier), -1 for the new states' rows
    samples: ca.Function  # (y, tau) -> X_samples [L_T, p], each sample from one stage's variables
    per_knot: int  # the transcription's variables per knot (q, v, a, vb, ab, f)

    @property
    def n_y(self) -> int:
        return self.nlp.n_w

    @cached_property
    def collocation_rows(self) -> np.ndarray:
        """Mask of the rows that are the defects (the dynamics of q and v): never released."""
        return np.array([n == "collocation" for n in self.nlp.row_names])

    def bounds(self, tau, w_bounds=None):
        """(lby, uby, lbg, ubg) from the transcription's (lbw, ubw, lbg, ubg) (its own for tau unless
        given): the new states free, the new rows equalities. A given set must keep the defects."""
        lbw, ubw, lbg_w, ubg_w = self.bounds_w(tau) if w_bounds is None else w_bounds
        lby, uby = np.full(self.n_y, -np.inf), np.full(self.n_y, np.inf)
        lby[self.w_index], uby[self.w_index] = lbw, ubw
        lbg, ubg = np.array(self.nlp.lbg), np.array(self.nlp.ubg)
        if w_bounds is not None:
            lbg_w, ubg_w = np.asarray(lbg_w, float), np.asarray(ubg_w, float)
            kept = self.g_old >= 0
            lbg[kept], ubg[kept] = lbg_w[self.g_old[kept]], ubg_w[self.g_old[kept]]
            dyn = self.collocation_rows
            if (lbg[dyn] != 0).any() or (ubg[dyn] != 0).any():
                raise ValueError("stage order: the collocation rows are the dynamics; they cannot be released")
        return lby, uby, lbg, ubg

    def lam_to_stage(self, lam_g_w, lam_x_w):
        """Multipliers of the transcription's NLP on the stage NLP (0 on the new rows and states)."""
        lam_g, lam_x = np.zeros(self.nlp.n_g), np.zeros(self.n_y)
        kept = self.g_old >= 0
        lam_g[kept] = np.asarray(lam_g_w, float)[self.g_old[kept]]
        lam_x[self.w_index] = lam_x_w
        return lam_g, lam_x

    def lam_from_stage(self, lam_g, lam_x, n_g_w):
        """The stage NLP's multipliers on the transcription's rows and variables."""
        out = np.zeros(n_g_w)
        kept = self.g_old >= 0
        out[self.g_old[kept]] = np.asarray(lam_g, float).ravel()[kept]
        return out, np.asarray(lam_x, float).ravel()[self.w_index]

    def lift(self, w, tau) -> np.ndarray:
        """y from a point w of the transcription: ahat, the carried copy and the running sums filled in
        (consistent when w satisfies the collocation and the means)."""
        w = np.asarray(w, float).ravel()
        N, P_K = len(self.mean_weights) - 1, self.per_knot
        y = np.zeros(self.n_y)
        y[self.w_index] = w
        K = w[:(N + 1) * P_K].reshape(N + 1, P_K)
        y[self.ahat_index] = K[1:, 24:36]
        y[self.copy_index] = np.tile(K[0, 0:24], (N, 1))
        m = np.asarray(self.mean_inputs(w, tau))  # [3, N+1]
        y[self.sum_index] = np.cumsum(m[:, :N] * self.mean_weights[None, :N], axis=1).T
        return y

    def to_w(self, y) -> np.ndarray:
        return np.asarray(y, float).ravel()[self.w_index]

    def w_of(self, y):
        """The transcription's w as an expression of y (symbolic or numeric)."""
        return y[self.w_index.tolist()]

    def oracle(self, extra=None, **compiled_kw) -> dict:
        return fatrop_oracle(self, extra=extra, **compiled_kw)

    def structure_options(self) -> dict:
        return structure_options(self)


def _step(scheme, q0, v0, a0, a1, h):
    """(q1, v1) that zero the scheme's defects: its explicit step. The defects must be q1 - Fq and
    v1 - Fv (unit coefficients), which the linear-acceleration and trapezoidal schemes are."""
    z = ca.SX.zeros(NJ)
    Fv = -scheme.defects(q0, v0, a0, z, z, a1, h)[1]
    Fq = -scheme.defects(q0, v0, a0, z, Fv, a1, h)[0]
    q1, v1 = ca.SX.sym("q1", NJ), ca.SX.sym("v1", NJ)
    dq, dv = scheme.defects(q0, v0, a0, q1, v1, a1, h)
    jac = ca.Function("defect_jac", [q0, v0, a0, a1, h, q1, v1],
                      [ca.jacobian(dq, q1), ca.jacobian(dv, v1), ca.jacobian(dv, q1)])
    Jq, Jv, Jvq = (np.asarray(M) for M in jac(*[np.random.default_rng(0).normal(size=NJ)] * 4, 0.05,
                                               *[np.random.default_rng(1).normal(size=NJ)] * 2))
    if not (np.array_equal(Jq, np.eye(NJ)) and np.array_equal(Jv, np.eye(NJ)) and not Jvq.any()):
        raise ValueError(f"scheme {scheme.name}: the defects are not q1 - Fq(q0, v0, a0, a1), v1 - Fv(...)")
    return Fq, Fv


def stage_nlp(pb, tr) -> StageNLP:
    """The stage-ordered NLP of a walking problem `pb` from its transcription `tr` (tr.blocks)."""
    if not pb.gait16:
        raise ValueError("stage order needs h as a parameter (the 16-parameter gait); legacy8 has T as a variable")
    old: BlockNLP = tr.blocks
    by_name = {g.kind.name: gi for gi, g in enumerate(old.groups)}
    gk_o, gi_o, ge_o = by_name["walk_knot"], by_name["walk_interval"], by_name["walk_impact"]
    interior_o = [by_name[n] for n in ("walk_interior_path", "walk_interior_dynamics") if n in by_name]
    N, P_K = pb.N, pb.PER_KNOT
    iT = (N + 1) * P_K
    scheme = get_scheme(pb.opts["scheme"])
    knot_grp, int_grp = old.groups[gk_o], old.groups[gi_o]
    if int_grp.kind.nx != 6 * NJ:
        raise ValueError("stage order: the interval block must see (q, v, a) of its two knots only")

    # ------------------------------------------------------------ layout of y
    nx = [3 * NJ] + [3 * NJ + N_COPY + N_SUM] * N
    nu = [NJ + 18] * N + [18 + 1 + 18 + 6]
    starts = np.cumsum([0] + [a + b for a, b in zip(nx, nu)])
    n_y = int(starts[-1])
    w_index = np.full(pb.n_w, -1, dtype=np.int64)
    ahat, copy, ssum = [], [], []
    for k in range(N + 1):
        x0 = int(starts[k])
        u0 = x0 + nx[k]
        w_index[k * P_K:k * P_K + 36] = np.arange(x0, x0 + 36)  # q, v, a
        if k >= 1:
            copy.append(np.arange(x0 + 36, x0 + 36 + N_COPY))
            ssum.append(np.arange(x0 + 36 + N_COPY, x0 + nx[k]))
        if k < N:
            ahat.append(np.arange(u0, u0 + NJ))
            w_index[k * P_K + 36:(k + 1) * P_K] = np.arange(u0 + NJ, u0 + NJ + 18)  # vb, ab, f
        else:
            w_index[k * P_K + 36:(k + 1) * P_K] = np.arange(u0, u0 + 18)
            w_index[iT:iT + 25] = np.arange(u0 + 18, u0 + 43)  # T, vplus, lam
    assert (w_index >= 0).all() and len(set(w_index.tolist())) == pb.n_w
    ahat, copy, ssum = np.array(ahat), np.array(copy), np.array(ssum)

    def x_of(k):  # y indices of x_k
        return list(range(int(starts[k]), int(starts[k]) + nx[k]))

    # ------------------------------------------------------------ the kinds
    q0, v0, a0, ah = (ca.SX.sym(n, NJ) for n in ("q0", "v0", "a0", "ahat"))
    h = ca.SX.sym("h")
    Fq, Fv = _step(scheme, q0, v0, a0, ah, h)
    zi_sub = ca.vertcat(q0, v0, a0, Fq, Fv, ah)
    f_int = int_grp.kind.fn(zi_sub, h)[0]  # the interval's cost (jerk), on the substituted knot
    c0, s0 = ca.SX.sym("c0", N_COPY), ca.SX.sym("s0", N_SUM)
    x1 = ca.SX.sym("x1", nx[1])
    q1, v1, a1, c1, s1 = x1[0:12], x1[12:24], x1[24:36], x1[36:60], x1[60:63]
    segs = {"q": slice(0, 12), "v": slice(12, 24), "a": slice(24, 36), "c": slice(36, 60), "s": slice(60, 63)}
    dyn_first = ca.vertcat(q1 - Fq, v1 - Fv, a1 - ah, c1 - ca.vertcat(q0, v0), s1)
    dyn_rest = ca.vertcat(q1 - Fq, v1 - Fv, a1 - ah, c1 - c0, s1 - s0)
    first = BlockKind("walk_stage_first", ca.Function("walk_stage_first", [ca.vertcat(q0, v0, a0, ah, x1), h],
                                                      [f_int, dyn_first]), segs)
    rest = BlockKind("walk_stage", ca.Function("walk_stage", [ca.vertcat(q0, v0, a0, c0, s0, ah, x1), h],
                                               [f_int, dyn_rest]), segs)
    zs = ca.vertcat(q0, v0, a0, ah)
    interior_new = []
    for gi in interior_o:
        k_old = old.groups[gi].kind
        p_old = ca.SX.sym("p", k_old.np_)
        f_o, c_o = k_old.fn(zi_sub, p_old)
        name = k_old.name + "_staged"
        interior_new.append(BlockKind(name, ca.Function(name, [zs, ca.vertcat(p_old, h)], [f_o, c_o]),
                                      k_old.out_names))
    s_end = ca.SX.sym("s", N_SUM)
    sums = BlockKind("walk_stage_sums", ca.Function("walk_stage_sums", [s_end, ca.SX.sym("p", 0)],
                                                    [ca.SX(0), s_end]), {"s": slice(0, N_SUM)})

    # ------------------------------------------------------------ the groups
    nlp = BlockNLP(n_y, old.p)
    remap = {}  # old group -> new group (same instances, same outputs)
    remap[gk_o] = nlp.add_group(knot_grp.kind, w_index[knot_grp.var_idx],
                                [knot_grp.params[:, i] for i in range(knot_grp.n)])
    h_par = [int_grp.params[:, k] for k in range(N)]
    g_first = nlp.add_group(first, [x_of(0) + ahat[0].tolist() + x_of(1)], [h_par[0]])
    g_rest = nlp.add_group(rest, [x_of(k) + ahat[k].tolist() + x_of(k + 1) for k in range(1, N)], h_par[1:])
    interval_of = {}  # (old interior group, instance) -> interval k
    for gi, kind in zip(interior_o, interior_new):
        grp = old.groups[gi]
        ks = (grp.var_idx[:, 0] // P_K).astype(int)
        idx = [w_index[grp.var_idx[i, :3 * NJ]].tolist() + ahat[ks[i]].tolist() for i in range(grp.n)]
        par = [ca.vertcat(grp.params[:, i], h_par[ks[i]]) for i in range(grp.n)]
        remap[gi] = nlp.add_group(kind, idx, par)
        interval_of.update({(gi, i): int(ks[i]) for i in range(grp.n)})
    e_old = old.groups[ge_o].var_idx[0]
    e_new = w_index[e_old]
    e_new[24:48] = copy[N - 1]  # the impact's q_0, v_0 (ze = qN, vN, q0, v0, ...): the carried copy c_N
    remap[ge_o] = nlp.add_group(old.groups[ge_o].kind, [e_new.tolist()], [old.groups[ge_o].params[:, 0]])
    g_sums = nlp.add_group(sums, [ssum[N - 1].tolist()], [ca.SX(0, 1)])

    # ------------------------------------------------------------ the rows, by stage
    by_row: dict[int, list] = {}
    for r, g, o, wgt in old._entries:
        by_row.setdefault(r, []).append((g, o, wgt))
    stage_rows: list[list[int]] = [[] for _ in range(N + 1)]
    means = []  # old rows that are weighted sums over the knots
    colloc = {}  # (interval k, output) -> old row: the defects' rows, now the dynamics' first 2 * NJ
    for r in range(old.n_g):
        terms = by_row[r]
        groups = {g for g, _, _ in terms}
        if gi_o in groups:
            if groups != {gi_o} or old.row_names[r] != "collocation":
                raise ValueError(f"stage order: row {r} ({old.row_names[r]}) mixes the interval block with others")
            colloc[divmod(terms[0][1], int_grp.kind.nc)] = r
            continue  # the defects: now the dynamics
        if len(terms) > 1:
            if groups != {gk_o}:
                raise ValueError(f"stage order: row {r} ({old.row_names[r]}) sums over blocks other than the knots")
            means.append(r)
            continue
        g, o, _ = terms[0]
        inst = o // old.groups[g].kind.nc
        k = inst if g == gk_o else N if g == ge_o else interval_of[(g, inst)]
        stage_rows[k].append(r)
    if len(means) != N_SUM:
        raise ValueError(f"stage order: expected {N_SUM} mean rows, found {len(means)}")
    nc_k = knot_grp.kind.nc
    mean_out = np.zeros((N_SUM,), dtype=np.int64)
    wq = np.zeros((N_SUM, N + 1))
    for j, r in enumerate(means):
        for g, o, wgt in by_row[r]:
            inst, out = divmod(o, nc_k)
            wq[j, inst] = wgt
            mean_out[j] = out
    if not np.allclose(wq, wq[0]):
        raise ValueError("stage order: the three gait means must share their knot weights")
    offsets = old._offsets

    g_old = []  # per new row: the old row it is (its bounds and multiplier), or -1
    ng = []
    for k in range(N + 1):
        if k < N:
            g_dyn, inst = (g_first, 0) if k == 0 else (g_rest, k - 1)
            nc = (first if k == 0 else rest).nc
            for o in range(nc):
                terms = [(g_dyn, inst, o, 1.0)]
                if o >= nc - N_SUM:  # s_k+1 - s_k - w_k * mean_k
                    j = o - (nc - N_SUM)
                    terms.append((remap[gk_o], k, int(mean_out[j]), -float(wq[j, k])))
                nlp.sum_row(terms, 0.0, 0.0, "collocation" if o < 2 * NJ else "stage_dynamics")
                g_old.append(colloc.get((k, o), -1))
        n0 = nlp.n_g
        for r in stage_rows[k]:
            g, o, wgt = by_row[r][0]
            inst, out = divmod(o, old.groups[g].kind.nc)
            nlp.sum_row([(remap[g], inst, out, wgt)], old.lbg[r], old.ubg[r], old.row_names[r], offset=offsets.get(r))
            g_old.append(r)
        if k == N:  # the means' end rows: s_N + w_N * mean_N + offset
            for j, r in enumerate(means):
                nlp.sum_row([(g_sums, 0, j, 1.0), (remap[gk_o], N, int(mean_out[j]), float(wq[j, N]))],
                            old.lbg[r], old.ubg[r], old.row_names[r], offset=offsets.get(r))
                g_old.append(r)
        ng.append(nlp.n_g - n0)

    w_sym, tau = ca.SX.sym("w", pb.n_w), old.p
    mk = [knot_grp.kind.fn(w_sym[knot_grp.var_idx[k].tolist()], knot_grp.params[:, k])[1][mean_out.tolist()]
          for k in range(N + 1)]
    mean_inputs = ca.Function("walk_mean_inputs", [w_sym, tau], [ca.horzcat(*mk)])
    # the samples of X on the stage variables: interval k's interpolant from knot k and the step (the
    # transcription's X_samples read knot k+1: a coupling of two stages in the guided penalty)
    y = ca.SX.sym("y", n_y)
    step = ca.Function("walk_step", [q0, v0, a0, ah, h], [Fq, Fv])
    kk, sig = sample_grid(pb.L_T, N)
    rows = []
    for k, sg in zip(kk.tolist(), sig.tolist()):
        xk = y[x_of(k)[:36]]
        qa, va, aa, ahk = xk[0:12], xk[12:24], xk[24:36], y[ahat[k].tolist()]
        q1s, v1s = step(qa, va, aa, ahk, h_par[k])
        qs, vs, _ = scheme.interp(qa, va, aa, q1s, v1s, ahk, h_par[k], sg)
        rows.append(ca.vertcat(qs, vs).T)
    samples = ca.Function("walk_stage_samples", [y, tau], [ca.vertcat(*rows)])
    assert len(g_old) == nlp.n_g
    return StageNLP(nlp=nlp, nx=nx, nu=nu, ng=ng, w_index=w_index, ahat_index=ahat, copy_index=copy,
                    sum_index=ssum, mean_weights=wq[0], mean_inputs=mean_inputs, bounds_w=tr.bounds,
                    g_old=np.asarray(g_old, dtype=np.int64), samples=samples, per_knot=P_K)


def fatrop_oracle(stage: StageNLP, extra=None, **compiled_kw) -> dict:
    """The compiled evaluations fatrop's CasADi interface asks its oracle for (nlp_f, nlp_g,
    nlp_grad_f, nlp_jac_g, nlp_hess_l), under the names it looks up in its function cache (nlpsol
    option `cache`): otherwise it differentiates the NLP's graph, at the SX interpreter's speed.
    extra: the guidance term, as for BlockNLP.compiled (an SX of y, tau and its own parameters)."""
    c = stage.nlp.compiled(extra=extra, full_hessian=True, **compiled_kw)
    nlp, o = c["nlp"], c["options"]
    w, p = nlp["x"], nlp["p"]
    grad = o["grad_f"](w, p)[1]
    g, J = o["jac_g"](w, p)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", stage.nlp.n_g)
    cache = {  # f and g from the values alone (a call of grad_f or jac_g would evaluate the derivatives too)
        "nlp_f": ca.Function("nlp_f", [w, p], [nlp["f"]], ["x", "p"], ["f"]),
        "nlp_g": ca.Function("nlp_g", [w, p], [nlp["g"]], ["x", "p"], ["g"]),
        "nlp_grad_f": ca.Function("nlp_grad_f", [w, p], [grad], ["x", "p"], ["grad_f_x"]),
        "nlp_jac_g": ca.Function("nlp_jac_g", [w, p], [g, J], ["x", "p"], ["g", "jac_g_x"]),
        "nlp_hess_l": ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], list(c["lagrangian"](w, p, lam_f, lam_g)),
                                  ["x", "p", "lam_f", "lam_g"], ["grad_gamma_x", "hess_gamma_x_x"]),
    }
    return {"nlp": nlp, "cache": cache, "ipopt_options": o, "libraries": c["libraries"]}


def structure_options(stage: StageNLP) -> dict:
    """fatrop's stage structure, given (its automatic detection needs the rows' order of a plain OCP)."""
    return {"structure_detection": "manual", "N": len(stage.nx) - 1, "nx": list(stage.nx), "nu": list(stage.nu),
            "ng": list(stage.ng)}
