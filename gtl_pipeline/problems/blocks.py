"""A block-separable NLP: a few per-knot / per-interval Functions called on many slices of w.

    f(w, p) = sum_i f_kind(i)(w[idx_i], p_i(p)) + f_extra(w, p)
    g(w, p) = sum_kind A_kind vec(c_kind) + b(p)

Each instance i of a block kind sees its own slice of the variables and its own parameters (SX
expressions of the NLP parameters); each global constraint row is a weighted sum of block outputs
plus an offset (mostly one output, weight 1; a mean over the step sums one output of every knot).

Two evaluations of the same NLP (`BlockNLP.sx()` and `BlockNLP.compiled()`):

* ``sx``: the blocks inlined into one SX graph; CasADi derives everything. This is the reference,
  and the fallback when there is no C compiler.
* ``compiled``: per block kind, its value, gradient, constraint Jacobian and Lagrangian Hessian are
  generated as C once, compiled with gcc and cached on disk (storage is by digest of the kind's
  serialized Function, the CasADi version, the compiler and the flags, so one compile serves every worker sharing the cache
  directory); the NLP's grad_f / jac_g / hess_lag are assembled from `map` calls over them by
  constant sparse matrices. Code size is one block's derivatives per kind, not one per knot: the
  whole walking NLP inlined is 134 MB of C, its knot Hessian alone ~4 MB.

Why not let CasADi differentiate an MX graph of block calls: its Hessian colours the whole
problem's sparsity, so it asks every block for ~2x more directional derivatives than the block's
own Hessian needs and generates them per direction count (136 MB of C for the walking NLP,
measured); the block Hessians here are the exact per-block star colourings.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

DEFAULT_FLAGS = ("-O1",)


@dataclass
class BlockKind:
    """One block function (x, p) -> (f scalar, c vector), SX; instances share its compiled code."""

    name: str
    fn: ca.Function
    out_names: dict[str, slice] = field(default_factory=dict)  # named segments of c

    def __post_init__(self):
        if self.fn.n_in() != 2 or self.fn.n_out() != 2 or self.fn.nnz_out(0) != 1:
            raise ValueError(f"block {self.name}: fn must map (x, p) -> (f[1], c)")

    @property
    def nx(self) -> int:
        return self.fn.nnz_in(0)

    @property
    def np_(self) -> int:
        return self.fn.nnz_in(1)

    @property
    def nc(self) -> int:
        return self.fn.nnz_out(1)

    def seg(self, name: str) -> slice:
        return self.out_names[name]

    def derivatives(self) -> tuple[ca.Function, ca.Function, ca.Function, ca.Sparsity, ca.Sparsity]:
        """(grad, jac, hess) Functions that return dense nonzero vectors, and their sparsities."""
        x, p = ca.SX.sym("x", self.nx), ca.SX.sym("p", self.np_)
        f, c = self.fn(x, p)
        sigma, lam = ca.SX.sym("sigma"), ca.SX.sym("lam", self.nc)
        J = ca.jacobian(c, x)
        H = ca.triu(ca.hessian(sigma * f + ca.dot(lam, c), x)[0])
        nz = lambda M: ca.vertcat(*M.nonzeros()) if M.nnz() else ca.SX(0, 1)  # noqa: E731
        grad = ca.Function(f"{self.name}_grad", [x, p], [ca.densify(ca.gradient(f, x))])
        jac = ca.Function(f"{self.name}_jac", [x, p], [nz(J)])
        hess = ca.Function(f"{self.name}_hess", [x, p, sigma, lam], [nz(H)])
        return grad, jac, hess, J.sparsity(), H.sparsity()


@dataclass
class BlockGroup:
    kind: BlockKind
    var_idx: np.ndarray  # [n, nx] indices into w (no duplicates within a row)
    params: ca.SX  # [np, n]: column i = instance i's parameters, expressions of the NLP parameters

    @property
    def n(self) -> int:
        return self.var_idx.shape[0]


class BlockNLP:
    """Collects block groups and the global constraint rows built from their outputs."""

    def __init__(self, n_w: int, p: ca.SX):
        self.n_w, self.p = int(n_w), p
        self.groups: list[BlockGroup] = []
        self._entries: list[tuple[int, int, int, float]] = []  # (row, group, flat output, weight)
        self._offsets: dict[int, ca.SX] = {}
        self.lbg: list[float] = []
        self.ubg: list[float] = []
        self.row_names: list[str] = []

    # ---------------------------------------------------------------- building
    def add_group(self, kind: BlockKind, var_idx, params: list) -> int:
        idx = np.asarray(var_idx, dtype=np.int64)
        if idx.ndim != 2 or idx.shape[1] != kind.nx:
            raise ValueError(f"block {kind.name}: var_idx must be [n, {kind.nx}]")
        if idx.min() < 0 or idx.max() >= self.n_w:
            raise ValueError(f"block {kind.name}: variable index out of range")
        if any(len(set(r)) != len(r) for r in idx.tolist()):
            raise ValueError(f"block {kind.name}: duplicate variables within an instance")
        P = ca.horzcat(*[ca.vec(ca.SX(pi)) for pi in params])
        if P.shape != (kind.np_, idx.shape[0]):
            raise ValueError(f"block {kind.name}: params must be {idx.shape[0]} columns of {kind.np_}")
        self.groups.append(BlockGroup(kind, idx, P))
        return len(self.groups) - 1

    def rows(self, group: int, inst: int, seg: str | slice, lo, hi, name: str) -> None:
        """One global row per output of `seg` of instance `inst` (weight 1)."""
        kind = self.groups[group].kind
        sl = kind.seg(seg) if isinstance(seg, str) else seg
        outs = range(kind.nc)[sl]
        lo = np.broadcast_to(np.asarray(lo, float), (len(outs),))
        hi = np.broadcast_to(np.asarray(hi, float), (len(outs),))
        for j, o in enumerate(outs):
            self.sum_row([(group, inst, o, 1.0)], lo[j], hi[j], name)

    def sum_row(self, terms, lo: float, hi: float, name: str, offset=None) -> int:
        """A row sum_t weight_t * c[group_t][inst_t][out_t] + offset(p), bounded by [lo, hi]."""
        r = len(self.lbg)
        for gi, inst, out, wgt in terms:
            nc = self.groups[gi].kind.nc
            self._entries.append((r, gi, inst * nc + out, float(wgt)))
        if offset is not None:
            self._offsets[r] = ca.SX(offset)
        self.lbg.append(float(lo))
        self.ubg.append(float(hi))
        self.row_names.append(name)
        return r

    @property
    def n_g(self) -> int:
        return len(self.lbg)

    def constraint_groups(self) -> list[tuple[str, int, int]]:
        """Contiguous runs of row names: (name, start, stop)."""
        out, start = [], 0
        for r in range(1, self.n_g + 1):
            if r == self.n_g or self.row_names[r] != self.row_names[start]:
                out.append((self.row_names[start], start, r))
                start = r
        return out

    # ---------------------------------------------------------------- shared pieces
    def _A(self, gi: int) -> ca.DM:
        cache = self.__dict__.setdefault("_A_cache", {})
        if gi not in cache:
            cache[gi] = self._build_A(gi)
        return cache[gi]

    def _build_A(self, gi: int) -> ca.DM:
        grp = self.groups[gi]
        e = [(r, o, w) for r, g, o, w in self._entries if g == gi]
        if not e:
            return ca.DM(self.n_g, grp.kind.nc * grp.n)
        r, o, w = (list(t) for t in zip(*e))
        return ca.DM.triplet(r, o, w, self.n_g, grp.kind.nc * grp.n)

    def _offset(self) -> ca.SX:
        """b(p): the rows' offsets, SX of the NLP parameters."""
        b = ca.SX.zeros(self.n_g)
        for r, expr in self._offsets.items():
            b[r] = expr
        return b

    # ---------------------------------------------------------------- SX evaluation
    def sx(self, w: ca.SX) -> tuple[ca.SX, ca.SX]:
        """(f, g) with every block inlined: one SX graph (the reference evaluation)."""
        f, g = 0, self._offset()
        for gi, grp in enumerate(self.groups):
            cs = []
            for i in range(grp.n):
                fi, ci = grp.kind.fn(w[grp.var_idx[i].tolist()], grp.params[:, i])
                f += fi
                cs.append(ci)
            g = g + ca.mtimes(self._A(gi), ca.vertcat(*cs))
        return f, g

    def mx(self, w: ca.MX, p: ca.MX) -> tuple[ca.MX, ca.MX]:
        """(f, g) as each kind's Function mapped over its instances: the same NLP with nothing inlined
        (an evaluation outside the solver: the objective of a returned solution)."""
        P_all = ca.Function("block_params", [self.p], [grp.params for grp in self.groups])(p)
        P_all = [P_all] if isinstance(P_all, ca.MX) else list(P_all)
        f, g = 0, ca.Function("offsets", [self.p], [self._offset()])(p)
        for gi, grp in enumerate(self.groups):
            k, n = grp.kind, grp.n
            Fg, Cg = k.fn.map(n)(ca.reshape(w[grp.var_idx.reshape(-1).tolist()], k.nx, n), P_all[gi])
            f += ca.sum2(Fg)
            g = g + ca.mtimes(self._A(gi), ca.vec(Cg))
        return f, g

    # ---------------------------------------------------------------- compiled evaluation
    def library(self, cache_dir=None, flags=DEFAULT_FLAGS, compiler: str = "gcc", log=None) -> dict:
        """The compiled block functions (value, gradient, Jacobian, Hessian per kind; the block
        parameters), built once per BlockNLP and loaded from the on-disk cache when present.

        Raises CompileUnavailable when no compiler is found (callers fall back to `sx`)."""
        if getattr(self, "_lib", None) is not None:
            return self._lib
        if shutil.which(compiler) is None:
            raise CompileUnavailable(f"no C compiler '{compiler}' on PATH")
        root = cache_root(cache_dir)
        units, sparsity = [], []
        for grp in self.groups:
            k = grp.kind
            key = k.fn.serialize().encode()  # what every cached artefact of the kind is keyed by
            derivs = _once(k.derivatives)  # differentiated at most once, and only on a miss
            units += self._kind_units(k, key, derivs)
            sparsity.append(self._kind_sparsity(k, key, derivs, root))
        params = ca.Function("block_params", [self.p], [grp.params for grp in self.groups])
        units.append(LazyUnit("block_params", params.serialize().encode(), lambda: [params, params.reverse(1)]))
        paths = compile_functions(units, cache_dir=root, flags=flags, compiler=compiler, log=log)
        self._lib = {"paths": paths, "sparsity": sparsity,
                     "ext": {name: ca.external(name, str(paths[name])) for name in (_unit_name(u) for u in units)}}
        return self._lib

    @staticmethod
    def _kind_units(k: BlockKind, key: bytes, derivs) -> list:
        """The kind's four compiled units (value + adj1, gradient, Jacobian, Hessian), keyed by the
        kind's serialized Function: on a cache hit nothing is differentiated or generated."""

        def val_unit():
            xs, ps = ca.SX.sym("x", k.nx), ca.SX.sym("p", k.np_)
            val = ca.Function(f"{k.name}_val", [xs, ps], list(k.fn(xs, ps)))
            # adj1_<name>: CasADi's External looks it up by name; nlpsol differentiates the NLP's
            # f and g once at set-up (the Lagrangian's gradient for the multipliers)
            return [val, val.reverse(1)]

        return [LazyUnit(f"{k.name}_val", key + b"|val", val_unit),
                LazyUnit(f"{k.name}_grad", key + b"|grad", lambda: [derivs()[0]]),
                LazyUnit(f"{k.name}_jac", key + b"|jac", lambda: [derivs()[1]]),
                LazyUnit(f"{k.name}_hess", key + b"|hess", lambda: [derivs()[2]])]

    @staticmethod
    def _kind_sparsity(k: BlockKind, key: bytes, derivs, root: Path) -> tuple[ca.Sparsity, ca.Sparsity]:
        """(Jacobian, Hessian) sparsity of a kind: from the cache beside its libraries (CasADi's
        sparsity text, data only), else computed and written there (atomically)."""
        path = root / f"{k.name}_{_digest(key + b'|sparsity')}.sparsity"
        try:
            spJ, spH = (ca.Sparsity.deserialize(line) for line in path.read_text().splitlines())
            if spJ.size() == (k.nc, k.nx) and spH.size() == (k.nx, k.nx):
                return spJ, spH
        except (OSError, ValueError, RuntimeError):
            pass
        _, _, _, spJ, spH = derivs()
        root.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(spJ.serialize() + "\n" + spH.serialize() + "\n")
        os.replace(tmp, path)
        return spJ, spH

    def compiled(self, extra=None, drop_hessian=(), full_hessian=False, **library_kw) -> dict:
        """NLP dict (MX) and nlpsol options {grad_f, jac_g, hess_lag} over the compiled block code.

        full_hessian: also "lagrangian": (x, p, lam_f, lam_g) -> (the Lagrangian's gradient, its whole
        symmetric Hessian), what fatrop's interface asks for (`nlp_hess_l`): both triangles scattered
        from the block Hessians directly, and the gradient from each kind's compiled reverse mode,
        so that no big matrix is transposed and no Jacobian evaluated at every call.

        drop_hessian: names of block kinds whose rows' curvature is left out of hess_lag (their
        Jacobian stays exact): an inexact Newton matrix with fewer couplings between knots
        (`problem.solver.drop_hessian`); a name that is not one of the NLP's kinds is a ConfigError.

        extra: (w_sym, p_extra_sym, f_expr): an SX objective term of (w_sym, self.p, p_extra_sym)
        added to the blocks' (the guidance penalty); the NLP's parameters are then
        vertcat(self.p, p_extra_sym). Its derivatives are SX (it is small: quadratic in w)."""
        kinds = sorted({g.kind.name for g in self.groups})
        unknown = sorted(set(drop_hessian) - set(kinds))
        if unknown:
            from gtl_pipeline.checks import ConfigError

            raise ConfigError(f"problem.solver.drop_hessian: {unknown[0]!r} is not a block kind of this NLP "
                              f"(kinds: {', '.join(kinds)})")
        lib = self.library(**library_kw)
        ext = lib["ext"]
        n_extra = 0 if extra is None else extra[1].numel()
        w = ca.MX.sym("w", self.n_w)
        p_full = ca.MX.sym("p", self.p.numel() + n_extra)
        p = p_full[:self.p.numel()]
        sigma, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n_g)
        P_all = ext["block_params"](p)
        P_all = [P_all] if isinstance(P_all, ca.MX) else list(P_all)
        f_tot = 0
        g_tot = ca.Function("offsets", [self.p], [self._offset()])(p)
        grad_tot = ca.MX(self.n_w, 1)
        grad_L = ca.MX(self.n_w, 1)  # full_hessian: sigma grad f + J^T lam_g, by each kind's compiled reverse mode
        jac_vals, hess_vals = [], []
        for gi, grp in enumerate(self.groups):
            k, n = grp.kind, grp.n
            Xg = ca.reshape(w[grp.var_idx.reshape(-1).tolist()], k.nx, n)  # column i = instance i
            Pg = P_all[gi]
            A = self._A(gi)
            val = ext[f"{k.name}_val"]
            Fg, Cg = val.map(n)(Xg, Pg)
            f_tot += ca.sum2(Fg)
            g_tot = g_tot + ca.mtimes(A, ca.vec(Cg))
            grad_tot += ca.mtimes(self._scatter(grp), ca.vec(ext[f"{k.name}_grad"].map(n)(Xg, Pg)))
            jac_vals.append(ca.vec(ext[f"{k.name}_jac"].map(n)(Xg, Pg)))
            lam_c = ca.reshape(ca.mtimes(A.T, lam_g), k.nc, n)
            if full_hessian:  # adj1_<kind>_val, compiled beside the value (val_unit)
                adj_x = val.reverse(1).map(n)(Xg, Pg, Fg, Cg, ca.repmat(sigma, 1, n), lam_c)[0]
                grad_L += ca.mtimes(self._scatter(grp), ca.vec(adj_x))
            if k.name in drop_hessian:
                hess_vals.append(ca.MX(0, 1))
                continue
            hess_vals.append(ca.vec(ext[f"{k.name}_hess"].map(n)(Xg, Pg, ca.repmat(sigma, 1, n), lam_c)))
        spJ, MJ = self._assembly("jac", lib["sparsity"])
        sp_h = [(sj, ca.Sparsity(g.kind.nx, g.kind.nx) if g.kind.name in drop_hessian else sh)
                for (sj, sh), g in zip(lib["sparsity"], self.groups)]
        spH, MH = self._assembly("hess", sp_h, key=tuple(sorted(drop_hessian)))
        J_nz = sum(ca.mtimes(M, v) for M, v in zip(MJ, jac_vals))
        J = ca.MX(spJ, J_nz)
        H = ca.MX(spH, sum(ca.mtimes(M, v) for M, v in zip(MH, hess_vals)))
        if full_hessian:
            spF, MF = self._assembly("hess_full", sp_h, key=tuple(sorted(drop_hessian)))
            H_full = ca.MX(spF, sum(ca.mtimes(M, v) for M, v in zip(MF, hess_vals)))
        if extra is not None:
            ws, pe, fe = extra
            s = ca.SX.sym("s")
            pp = ca.vertcat(self.p, pe)
            fe_v, fe_g = ca.Function("f_extra", [ws, pp], [fe, ca.densify(ca.gradient(fe, ws))])(w, p_full)
            He = ca.hessian(s * fe, ws)[0]
            fe_h = ca.Function("h_extra", [ws, pp, s], [ca.triu(He)])(w, p_full, sigma)
            f_tot, grad_tot, H = f_tot + fe_v, grad_tot + fe_g, H + fe_h
            if full_hessian:
                H_full = H_full + ca.Function("h_extra_full", [ws, pp, s], [He])(w, p_full, sigma)
                grad_L = grad_L + sigma * fe_g
        nlp = {"x": w, "p": p_full, "f": f_tot, "g": g_tot}
        opts = {
            # dense: the solver interfaces copy the gradient's nonzeros into a dense vector
            "grad_f": ca.Function("grad_f", [w, p_full], [f_tot, ca.densify(grad_tot)], ["x", "p"], ["f", "grad_f_x"]),
            "jac_g": ca.Function("jac_g", [w, p_full], [g_tot, J], ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function("hess_lag", [w, p_full, sigma, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                                    ["triu_hess_gamma_x_x"]),
        }
        out = {"nlp": nlp, "options": opts, "libraries": lib["paths"]}
        if full_hessian:
            out["lagrangian"] = ca.Function("lagrangian", [w, p_full, sigma, lam_g], [grad_L, H_full],
                                            ["x", "p", "lam_f", "lam_g"], ["grad_gamma_x", "hess_gamma_x_x"])
        return out

    def _assembly(self, which: str, sparsity, key=()):
        cache = self.__dict__.setdefault("_assembly_cache", {})
        if (which, key) not in cache:
            parts = [(gi, sp[0] if which == "jac" else sp[1]) for gi, sp in enumerate(sparsity)]
            cache[which, key] = self._assemble_jac(parts) if which == "jac" else \
                self._assemble_hess(parts, full=which == "hess_full")
        return cache[which, key]

    def _scatter(self, grp: BlockGroup) -> ca.DM:
        """[n_w, nx * n]: adds each instance's gradient into w's entries."""
        cols = np.arange(grp.kind.nx * grp.n)
        rows = grp.var_idx.reshape(-1)
        return ca.DM.triplet(rows.tolist(), cols.tolist(), [1.0] * len(cols), self.n_w, len(cols))

    def _assemble_jac(self, parts):
        """Global Jacobian sparsity and, per group, the map from its stacked nonzeros to global ones."""
        R, C, G, S, W = [], [], [], [], []
        for gi, sp in parts:
            grp = self.groups[gi]
            nc, nnz = grp.kind.nc, sp.nnz()
            rl, cl = (np.asarray(v) for v in sp.get_triplet())
            by_row: dict[int, np.ndarray] = {}
            for r in np.unique(rl):
                by_row[int(r)] = np.nonzero(rl == r)[0]
            for r, g, o, wgt in self._entries:
                if g != gi:
                    continue
                inst, out = divmod(o, nc)
                ls = by_row.get(out)
                if ls is None:
                    continue
                R.append(np.full(len(ls), r))
                C.append(grp.var_idx[inst, cl[ls]])
                G.append(np.full(len(ls), gi))
                S.append(inst * nnz + ls)
                W.append(np.full(len(ls), wgt))
        return self._assemble(parts, R, C, G, S, W, self.n_g)

    def _assemble_hess(self, parts, full=False):
        """The upper triangle (Ipopt's hess_lag), or with full=True both triangles (each block's
        off-diagonal entries scattered twice)."""
        R, C, G, S, W = [], [], [], [], []
        for gi, sp in parts:
            grp = self.groups[gi]
            n, nnz = grp.n, sp.nnz()
            rl, cl = (np.asarray(v, dtype=np.int64) for v in sp.get_triplet())
            gr, gc = grp.var_idx[:, rl], grp.var_idx[:, cl]  # [n, nnz]
            src = (np.arange(n)[:, None] * nnz + np.arange(nnz)[None, :]).reshape(-1)
            lo, hi = np.minimum(gr, gc).reshape(-1), np.maximum(gr, gc).reshape(-1)
            if full:
                off = lo != hi
                lo, hi, src = np.concatenate([lo, hi[off]]), np.concatenate([hi, lo[off]]), np.concatenate([src, src[off]])
            R.append(lo)
            C.append(hi)
            S.append(src)
            G.append(np.full(len(src), gi))
            W.append(np.ones(len(src)))
        return self._assemble(parts, R, C, G, S, W, self.n_w)

    def _assemble(self, parts, R, C, G, S, W, nrow):
        cat = lambda L: np.concatenate(L) if L else np.zeros(0, dtype=np.int64)  # noqa: E731
        R, C, G, S, W = cat(R).astype(np.int64), cat(C).astype(np.int64), cat(G), cat(S).astype(np.int64), cat(W)
        key = C * nrow + R  # CSC order: by column, then row
        uniq, pos = np.unique(key, return_inverse=True)
        sp = ca.Sparsity.triplet(nrow, self.n_w, (uniq % nrow).tolist(), (uniq // nrow).tolist())
        mats = []
        for gi, spb in parts:
            m = G == gi
            width = spb.nnz() * self.groups[gi].n
            mats.append(ca.DM.triplet(pos[m].tolist(), S[m].tolist(), W[m].tolist(), len(uniq), width))
        return sp, mats


class CompileUnavailable(RuntimeError):
    pass


@dataclass
class LazyUnit:
    """A compile unit known by name and key: its Functions are made (differentiated, generated)
    only when the cache has no library for the key."""

    name: str
    key: bytes
    make: object  # () -> list[ca.Function], the first one named `name`


def _once(fn):
    """fn() computed on the first call only."""
    memo = []
    return lambda: memo[0] if memo else memo.append(fn()) or memo[0]


def _unit_name(unit) -> str:
    return unit.name if isinstance(unit, LazyUnit) else unit[0].name()


def _digest(key: bytes, compiler: str = "", flags=()) -> str:
    return hashlib.sha256(key + ca.__version__.encode() + compiler.encode() + " ".join(flags).encode()).hexdigest()[:20]


def cache_root(cache_dir=None) -> Path:
    """Where compiled libraries live: the argument, $GTL_CODEGEN_CACHE, or ~/.cache/gtl-pipeline/codegen."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("GTL_CODEGEN_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "gtl-pipeline" / "codegen"


def cached_functions(tag: str, key: bytes, build, cache_dir=None) -> dict[str, ca.Function]:
    """build() -> {name: Function}, saved (CasADi's serialization) in the cache directory under a digest
    of `key` and the CasADi version, and loaded from there when present: for Functions whose Python
    construction costs more than loading them (the walking model's SX graphs: ~0.7 CPU s vs 0.02 s).
    `key` must cover everything they are made from. Each file is written under a temporary name and
    renamed; the list of names last, so a reader finds all of them or builds them itself."""
    root = cache_root(cache_dir)
    dig = _digest(key)
    index = root / f"{tag}_{dig}.names"
    path = lambda name: root / f"{tag}_{name}_{dig}.casadi"  # noqa: E731
    try:
        names = index.read_text().split()
        return {name: ca.Function.load(str(path(name))) for name in names}
    except (OSError, RuntimeError):
        pass
    fns = build()
    try:
        root.mkdir(parents=True, exist_ok=True)
        for name, fn in [*fns.items(), (None, None)]:
            target = index if name is None else path(name)
            tmp = target.with_name(f".{target.name}.{os.getpid()}")
            if name is None:
                tmp.write_text("\n".join(fns) + "\n")
            else:
                fn.save(str(tmp))
            os.replace(tmp, target)
    except (OSError, RuntimeError) as exc:  # a read-only cache: built in every process, as before
        warn(f"could not cache {tag} functions in {root}: {exc}")
    return fns


def compile_functions(units: list[list[ca.Function]], cache_dir=None, flags=DEFAULT_FLAGS, compiler: str = "gcc",
                      log=None, jobs: int | None = None) -> dict[str, Path]:
    """Each unit (a Function and the derivatives CasADi's External looks up beside it by name, such
    as adj1_<name>) in its own C file, compiled to its own shared library once per digest, the
    compiles in parallel (`jobs`, default the CPU count); returns {function name: library path}.

    A unit is a list of Functions, keyed by their C source, or a `LazyUnit`, keyed by what its
    Functions are made from (a block kind's serialized Function): a cached one is then neither
    differentiated nor generated, which is most of a cached build. Either digest also covers the
    CasADi version, the compiler and its flags, so a Function that did not change (the knot block
    when only the number of knots did) is not compiled again.
    Workers sharing the cache (a shared filesystem, several nodes): each library is compiled under
    an exclusive lock of its own (`<library>.lock`, flock: on NFS it needs a lock manager, as the
    manifest does), so one process compiles it and the others wait for that lock and then load the
    result. The library is written to a temporary file and renamed into place (atomic), so a reader
    never sees a half-written one, and a process killed mid-compile leaves only its temporary."""
    from concurrent.futures import ThreadPoolExecutor

    root = cache_root(cache_dir)
    root.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    todo = []
    with tempfile.TemporaryDirectory(dir=root, prefix=".gen-") as tmp:
        gen = []  # (Functions of one C file, its library or None: keyed by the C source)
        for unit in units:
            if isinstance(unit, LazyUnit):  # keyed by what it is made from: generated only on a miss
                lib = root / f"{unit.name}_{_digest(unit.key + b'|lazy', compiler, flags)}.so"
                out[unit.name] = lib
                if not lib.exists():
                    gen.append((unit.make(), lib))
            else:
                gen.append((unit, None))
        cwd = os.getcwd()
        try:
            os.chdir(tmp)  # CasADi writes the file relative to the working directory
            for fns, _ in gen:
                cg = ca.CodeGenerator(f"{fns[0].name()}.c", {"with_header": False})
                for f in fns:
                    cg.add(f)
                cg.generate()
        finally:
            os.chdir(cwd)
        for fns, lib in gen:
            src_path = Path(tmp, f"{fns[0].name()}.c")
            src = src_path.read_bytes()
            if lib is None:
                lib = root / f"{fns[0].name()}_{_digest(src, compiler, flags)}.so"
                for f in fns:
                    out[f.name()] = lib
            if not lib.exists():
                todo.append((src_path, lib, len(src)))

        def build(item):
            src_path, lib, size = item
            with _exclusive(lib.with_name(lib.name + ".lock")):
                if lib.exists():  # another process compiled it while this one waited for the lock
                    return
                tmp_lib = src_path.with_suffix(".so")
                res = subprocess.run([compiler, "-shared", "-fPIC", *flags, str(src_path), "-o", str(tmp_lib), "-lm"],
                                     capture_output=True, text=True)
                if res.returncode != 0:
                    raise RuntimeError(f"{compiler} failed on {src_path.name} ({res.returncode}): "
                                       f"{res.stderr.strip()[:300]}")
                os.replace(tmp_lib, lib)

        if todo:
            if log is not None:
                mb = sum(t[2] for t in todo) / 1e6
                log(f"compiling {len(todo)} functions, {mb:.1f} MB of C ({' '.join(flags)}) into {root}")
            with ThreadPoolExecutor(jobs or os.cpu_count() or 1) as ex:
                list(ex.map(build, sorted(todo, key=lambda t: -t[2])))
    return out


@contextlib.contextmanager
def _exclusive(path: Path):
    """An exclusive flock on `path` (created if missing), held for the block; released by the kernel
    if this process dies."""
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def warn(msg: str) -> None:
    print(f"gtl: {msg}", file=sys.stderr)
