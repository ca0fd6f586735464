"""A C-callable predictor with no runtime: the network written out as one self-contained C file.

    python -m gtl_pipeline.export_c --checkpoint W.pt --out DIR [--prefix gtl]

writes ``DIR/<prefix>_predictor.c`` and ``DIR/<prefix>_predictor.h``: the weights as ``static const
float`` arrays and the forward pass (normalisation, hidden layers, either head, denormalisation) in
plain C99 with <math.h> only (and, on x86, <xmmintrin.h> for the non-temporal stores of large
batches): no allocation, no threads, no library to link, so an embedded
controller compiles it with its own toolchain (``cc -O3 -c gtl_predictor.c``; ``-march=native`` or
the target's ``-mcpu`` for its vector units). The call is

    #include "gtl_predictor.h"
    float tau[GTL_M], X[GTL_L_T * GTL_P], T;        // tau in predictor order, physical units
    static float work[GTL_WORKSPACE];               // caller-owned scratch, reused
    int rc = gtl_predict(tau, X, &T, work);          // 0, or -1 when tau or the output is not finite

``gtl_predict_batch(n, tau, X, T, work)`` does n tasks (rows of tau and X) with the same workspace.

Written for the compiler's vectoriser: dense layers keep their weights transposed, zero-padded to
multiples of 16 outputs and packed in panels of 48 outputs ([nin][48] each, the last one 16 or 32
wide), and accumulate a panel in registers over the inputs (unit stride, no reduction, so no
-ffast-math is needed), with the bias and the activation fused into the tile's store; the batch call
pushes 8 tasks at a time through each panel (register tiles of 4 tasks x 48 outputs with AVX-512,
2 x 48 with AVX2, 1 x 48 otherwise; the activation as one vectorised pass after them).
Multiply-adds are fmaf where the target has FMA (``-std=c99`` turns GCC's own contraction off), the
same in the single and the batch call, whose outputs are bit for bit the same. The
spline head's coefficient layer is reordered [k][channel] (channels padded to a multiple of 4) with
each channel's std folded in, and each output sample reads only the 4 consecutive coefficient rows
where its cubic B-spline basis is nonzero (the band is found from the basis; a basis that is not
banded takes the dense sum); a row [q, v] is one p-wide sum over those rows of [a_k, a_k / T]. A
batch call whose X is at least GTL_STREAM_MIN_BYTES (4 MiB unless defined at compile time) writes
it with non-temporal stores where its rows are 16-byte aligned (x86: the lines are not read first).

X is row-major [L_T, p] (sample i at t_i = i / (L_T - 1) * T), in the state order of the
checkpoint (``GTL_STATE_NAMES``); ``GTL_PARAM_NAMES``, ``GTL_PARAM_LOW`` / ``GTL_PARAM_HIGH`` (the
ranges trained on, when the checkpoint records them) say what tau is. Range checks are the
caller's, as for the ONNX file (planner.py refuses tau outside them).

Agreement: float32 arithmetic in the order of the layers; `export_c_checkpoint` compiles the file
(the machine's ``cc``), runs it on 64 tasks in the trained ranges, one call each and as one batch call,
through ctypes and refuses it unless it gives the network's float32 outputs to 1e-6 of each channel's amplitude (the
criterion of `export.scaled_error`, the one the TorchScript and ONNX files meet). Supported: both
heads ('deconv': linear or nearest upsampling, 'zeros' or 'replicate' padding, any crop; 'spline'),
activations elu, tanh, relu, softsign, silu, gelu (erf); anything else is refused with its name.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

ACT_C = {
    "elu": "elu(x)",
    "tanh": "tanhf(x)",
    "relu": "x > 0.0f ? x : 0.0f",
    "softsign": "x / (1.0f + fabsf(x))",
    "silu": "x / (1.0f + expf(-x))",
    "gelu": "0.5f * x * (1.0f + erff(x * 0.70710678118654752f))",
}


# ELU's negative side without a libm call per lane (expm1f kept the activation loops scalar: ~1 us of
# a 4 us batched task): x = k ln2 + r, |r| <= ln2 / 2, expm1(x) = 2^k expm1(r) + (2^k - 1), expm1(r) by
# its Taylor series to r^8; k = 0 near 0, so no cancellation there. Max relative error 1.2e-7 against
# double expm1 on [-30, 0] (2e7 points). ELU(x) = (x where x > 0 or NaN, else +0) + expm1(x where x < 0,
# else -0; clamped at -87), the parts chosen with integer masks and the clamp an integer min (among
# negative floats, x >= -87 is bits(x) <= bits(-87) as signed ints): no branch and no select around
# float arithmetic, which GCC (under its default -ftrapping-math) turns back into a branch and then
# leaves the activation pass scalar. Without FMA, the same value as `x > 0 ? x : expm1_neg(max(x, -87))`
# on every float (all 2^16 high halves x 4097 low halves checked), NaN stays NaN; with FMA the polynomial's
# multiply-adds are fused (MADD), the single and the batch call alike.
EXPM1_NEG_C = """#include <limits.h>
static inline float expm1_neg(float x) {  /* -87 <= x <= 0 */
  const int k = -(int)(0.5f - x * 1.44269504088896341f);
  const float kf = (float)k;
  const float r = (x - kf * 0.693145751953125f) - kf * 1.428606765330187e-06f;
  float p = 1.0f / 40320.0f;
  p = MADD(p, r, 1.0f / 5040.0f); p = MADD(p, r, 1.0f / 720.0f); p = MADD(p, r, 1.0f / 120.0f); p = MADD(p, r, 1.0f / 24.0f);
  p = MADD(p, r, 1.0f / 6.0f); p = MADD(p, r, 0.5f); p = MADD(p, r, 1.0f);
  union { int i; float f; } u = { (k + 127) << 23 };
  return MADD(u.f, p * r, u.f - 1.0f);
}
static inline float elu(float x) {
  union { float f; int i; } pos = { x }, neg = { x };
  const int m = -(int)(x < 0.0f);  /* all ones where x < 0 */
  pos.i &= ~m;
  neg.i = (neg.i & m) | (~m & INT_MIN);  /* x or -0.0f */
  neg.i = neg.i < -1028784128 ? neg.i : -1028784128;  /* -1028784128: the bits of -87.0f */
  return pos.f + expm1_neg(neg.f);
}
"""


MADD_C = """/* a * b + c: one fused multiply-add where the target has one (-std=c99 turns off the compiler's own
   contraction), else the two operations; the single and the batch call use the same, in the same order */
#if defined(__FMA__) || defined(__ARM_FEATURE_FMA) || defined(__FP_FAST_FMAF)
#define MADD(a, b, c) fmaf(a, b, c)
#else
#define MADD(a, b, c) ((a) * (b) + (c))
#endif
"""


class CExportError(RuntimeError):
    """The network cannot be written as C, or the C file does not reproduce it."""


def _arr(name: str, a) -> str:
    a = np.asarray(a, dtype=np.float32).ravel()
    body = ",".join(f"{float(x):.8e}f" for x in a) if a.size else "0.0f"
    return f"static const float {name}[{max(a.size, 1)}] = {{{body}}};\n"


def _t(x) -> np.ndarray:
    return x.detach().cpu().double().numpy()


PW = 48  # outputs per weight panel: a tile of the dense layers (3 AVX-512 / 6 AVX2 registers a task)
VEC = 16  # outputs are padded to a multiple of this (one AVX-512 register); a layer's last tiles are VEC wide
NB = 8  # tasks per block of the batch kernel
SPLINE_PAD = 4  # the spline head's channels per coefficient row are padded to a multiple of this


def _pad(n: int) -> int:
    return -(-int(n) // VEC) * VEC


def _panels(Wt: np.ndarray) -> np.ndarray:
    """[nin][nout_pad] -> the panels of PW columns (the last one narrower), each [nin][width], one after another."""
    return np.concatenate([Wt[:, o0:o0 + PW].ravel() for o0 in range(0, Wt.shape[1], PW)])


def _banded(B: np.ndarray, D: np.ndarray, width: int):
    """(k0 [L], B band [L, width], D band [L, width]) when every row of B and D is zero outside
    columns k0 .. k0 + width - 1 (a B-spline basis), else None."""
    L, K = B.shape
    if K < width:
        return None
    k0 = np.zeros(L, int)
    for l in range(L):
        nz = np.nonzero((B[l] != 0) | (D[l] != 0))[0]
        lo = int(nz[0]) if len(nz) else 0
        lo = min(lo, K - width)
        if len(nz) and nz[-1] >= lo + width:
            return None
        k0[l] = lo
    idx = k0[:, None] + np.arange(width)
    return k0, np.take_along_axis(B, idx, 1), np.take_along_axis(D, idx, 1)


def c_source(net, prefix: str = "gtl", meta: dict | None = None) -> tuple[str, str]:
    """(header, source) of the network's forward (see the module docstring)."""
    from torch import nn

    meta = dict(meta or {})
    cfg = net.config
    if cfg.activation not in ACT_C:
        raise CExportError(f"activation {cfg.activation!r}: no C version (supported: {sorted(ACT_C)})")
    P = prefix.upper()
    m, p, L_T = net.m, net.p, net.L_T
    hidden = [mod for mod in net.hidden if isinstance(mod, nn.Linear)]
    src = [f'/* generated by gtl_pipeline/export_c.py: do not edit */\n#include <math.h>\n#include "{prefix}_predictor.h"\n',
           MADD_C,
           EXPM1_NEG_C if cfg.activation == "elu" else "",
           f"static inline float act(float x) {{ return {ACT_C[cfg.activation]}; }}\n",
           _arr("tau_mean", _t(net.tau_mean)), _arr("tau_std", _t(net.tau_std)),
           _arr("x_mean", _t(net.x_mean)), _arr("x_std", _t(net.x_std)),
           _arr("t_mean", _t(net.t_mean)), _arr("t_std", _t(net.t_std))]
    pads = {}

    def wt(name, W, bias):  # W [nout, nin] -> transposed, zero columns to nout_pad, in panels of PW; bias [nout_pad]
        nout = W.shape[0]
        npad = _pad(nout)
        Wt = np.zeros((W.shape[1], npad))
        Wt[:, :nout] = W.T
        bp = np.zeros(npad)
        bp[:nout] = bias
        pads[name] = npad
        return _arr(f"{name}_wt", _panels(Wt)) + _arr(f"{name}_b", bp)

    for i, lin in enumerate(hidden):
        src.append(wt(f"h{i}", _t(lin.weight), _t(lin.bias)))
    src.append(f"""
/* y = act(W x + b). W is stored transposed, zero-padded to nout_pad outputs (a multiple of {VEC}) and
   packed in panels of {PW} outputs (the last one {VEC} or 32 where nout_pad is not a multiple of {PW}):
   panel o0 is wt[o0 * nin ...] = [nin][width], so that a tile reads its weights as one unit-stride
   stream. Each panel is accumulated in registers over the inputs (no reduction: -O3 vectorises it
   without -ffast-math). */
/* GCC peels loops of more than 16 iterations only after vectorising them, and then keeps a 2 x {PW}
   tile's accumulators in memory: unrolled first, they stay in registers */
#if defined(__GNUC__) && !defined(__clang__)
#define UNROLL _Pragma("GCC unroll 64")
#define NO_MEMCPY __attribute__((optimize("no-tree-loop-distribute-patterns")))  /* a tile's bias copy stays inline */
#else
#define UNROLL
#define NO_MEMCPY
#endif
#define DENSE_TILE(W_) {{ \
    float acc[W_]; \
    for (int j = 0; j < W_; ++j) acc[j] = b[o0 + j]; \
    const float *restrict wp = wt + (long)o0 * nin; \
    for (int i = 0; i < nin; ++i) {{ \
      const float xi = x[i]; \
      const float *restrict w = wp + i * W_; \
      UNROLL for (int j = 0; j < W_; ++j) acc[j] = MADD(w[j], xi, acc[j]); \
    }} \
    if (activate) for (int j = 0; j < W_; ++j) y[o0 + j] = act(acc[j]); \
    else for (int j = 0; j < W_; ++j) y[o0 + j] = acc[j]; }}
NO_MEMCPY static void dense(const float *restrict wt, const float *restrict b, const float *restrict x, float *restrict y,
                            int nin, int nout_pad, int activate) {{
  int o0 = 0;
  for (; o0 + {PW} <= nout_pad; o0 += {PW}) DENSE_TILE({PW})
  switch (nout_pad - o0) {{
    case 32: DENSE_TILE(32) break;
    case 16: DENSE_TILE(16) break;
  }}
}}
/* the same for {NB} tasks at once (x [{NB}][ldx], y [{NB}][ldy]), in register tiles of NB_G tasks x one
   panel: each weight is read once per NB_G tasks, each input once per panel. NB_G is sized to the vector
   registers: AVX-512 (32 registers) 4 tasks x {PW} outputs, AVX (16 of 8 floats) 2 x {PW} (12
   accumulators), else (SSE: 16 of 4) 1 x {PW} (12). */
#define DENSE_NB_TILE(G_, W_) {{ \
    const float *restrict wp = wt + (long)o0 * nin; \
    for (int t0 = 0; t0 < {NB}; t0 += G_) {{ \
      float acc[G_][W_]; \
      for (int t = 0; t < G_; ++t) for (int j = 0; j < W_; ++j) acc[t][j] = b[o0 + j]; \
      const float *restrict xg = x + t0 * ldx; \
      for (int i = 0; i < nin; ++i) {{ \
        const float *restrict w = wp + i * W_; \
        UNROLL for (int t = 0; t < G_; ++t) {{ \
          const float xt = xg[t * ldx + i]; \
          UNROLL for (int j = 0; j < W_; ++j) acc[t][j] = MADD(w[j], xt, acc[t][j]); \
        }} \
      }} \
      float *restrict yg = y + t0 * ldy + o0; \
      for (int t = 0; t < G_; ++t) \
        for (int j = 0; j < W_; ++j) yg[t * ldy + j] = acc[t][j]; \
    }} }}
#if defined(__AVX512F__)  /* 4: 24 accumulators where the compiler prefers 256-bit vectors (GCC on Intel), 12 with 512 */
#define NB_G 4
#elif defined(__AVX__)
#define NB_G 2
#else
#define NB_G 1
#endif
NO_MEMCPY static void dense_nb(const float *restrict wt, const float *restrict b, const float *restrict x, int ldx,
                     float *restrict y, int ldy, int nin, int nout_pad, int activate) {{
  int o0 = 0;
  for (; o0 + {PW} <= nout_pad; o0 += {PW}) DENSE_NB_TILE(NB_G, {PW})
  switch (nout_pad - o0) {{
    case 32: DENSE_NB_TILE(NB_G, 32) break;
    case 16: DENSE_NB_TILE(NB_G, 16) break;
  }}
  if (activate)  /* after the tiles, one unit-stride pass per task (vectorised) */
    for (int t = 0; t < {NB}; ++t)
      for (int j = 0; j < nout_pad; ++j) y[t * ldy + j] = act(y[t * ldy + j]);
}}
static inline float dot(const float *restrict w, const float *restrict x, int n) {{
  float s = 0.0f;
  for (int i = 0; i < n; ++i) s = MADD(w[i], x[i], s);
  return s;
}}
""")
    width = hidden[-1].out_features if hidden else m
    HP = max([_pad(m)] + [pads[f"h{i}"] for i in range(len(hidden))])  # row stride of the hidden buffers
    work = 2 * HP
    body = [f"  float *h = work, *g = work + {HP};\n",
            f"  for (int i = 0; i < {m}; ++i) {{ if (!isfinite(tau[i])) return -1; h[i] = (tau[i] - tau_mean[i]) / tau_std[i]; }}\n"]
    for i, lin in enumerate(hidden):
        body.append(f"  dense(h{i}_wt, h{i}_b, h, g, {lin.in_features}, {pads[f'h{i}']}, 1);\n"
                    f"  {{ float *s = h; h = g; g = s; }}\n")
    t_lines = (f"  float Tn = t_b[0] + dot(t_w, h, {width});\n"
               f"  float Tp = Tn * t_std[0] + t_mean[0];\n  *T = Tp;\n")
    check_outputs = True
    batch = None
    if net.head == "spline":
        n, K = net.n_positions, net.n_coefficients
        x_std = _t(net.x_std)[:n]
        # coefficient head rows reordered [k][c] (c padded to NP, a multiple of SPLINE_PAD)
        # and scaled by the channel's std (physical position units)
        NP = -(-n // SPLINE_PAD) * SPLINE_PAD
        Wc = _t(net.coef_head.weight).reshape(n, K, -1) * x_std[:, None, None]
        bc = _t(net.coef_head.bias).reshape(n, K) * x_std[:, None]
        Wp = np.zeros((K, NP, Wc.shape[2]))
        Wp[:, :n] = Wc.transpose(1, 0, 2)
        bp = np.zeros((K, NP))
        bp[:, :n] = bc.T
        # T's row rides along as output K * NP of the same layer (a padding column when there is one):
        # one more lane of a tile instead of a scalar 200-term reduction per task
        Wc = np.vstack([Wp.reshape(K * NP, -1), _t(net.t_head.weight)])
        bc = np.concatenate([bp.reshape(-1), _t(net.t_head.bias)])
        KNP = K * NP
        B, D = _t(net.spline_basis).astype(np.float32), _t(net.spline_basis_ds).astype(np.float32)
        src.append(wt("c", Wc, bc))
        AP = pads["c"]
        fitted = bool(net.norm_fitted)
        floor = max(0.01 * abs(float(net.t_mean)) if fitted else 0.01, 1e-12)
        out = [f"  int bad = 0;  /* no early exit: the loop vectorises */\n  for (int i = 0; i < {K * NP}; ++i) bad |= !(fabsf(a[i]) < 1e30f);\n  if (bad) return -1;\n"
               f"  if (!isfinite(Tp)) return -1;\n"
               f"  float Td = Tp > {floor:.9g}f ? Tp : {floor:.9g}f, inv = 1.0f / Td;\n"]
        support = _banded(B, D, 4)
        streamable = False
        if support is not None:
            # a cubic B-spline sample has at most 4 nonzero basis functions: X row l is an affine
            # combination of 4 consecutive coefficient rows (unit-stride over the channels)
            k0, Bs, Ds = support
            src += [f"static const int sp_k0[{len(k0)}] = {{{','.join(str(int(x)) for x in k0)}}};\n",
                    _arr("sp_b", Bs), _arr("sp_d", Ds)]
            # each row X[l] = [q (n), v (n)] as one p-wide unit-stride sum over 4 rows of
            # aa [K][p] = [a_k, a_k / T] (built per task), with the basis value (positions) or its
            # derivative (velocities) per lane, the mean added to the positions' lanes (zero elsewhere)
            qm = np.zeros(p)
            qm[:n] = _t(net.x_mean)[:n]
            src.append(_arr("sp_qm", qm))
            streamable = p % 4 == 0

            def rows(stream_it):  # the row loop; streamed: through o [p] into non-temporal stores, else into X itself
                dst = "o" if stream_it else "xr"
                return (f"    for (int l = 0; l < {L_T}; ++l) {{\n"
                        f"      const float *restrict A = aa + sp_k0[l] * {p};\n"
                        f"      const float *bl = sp_b + 4 * l, *dl = sp_d + 4 * l;\n"
                        f"      const float b0 = bl[0], b1 = bl[1], b2 = bl[2], b3 = bl[3], d0 = dl[0], d1 = dl[1], d2 = dl[2], d3 = dl[3];\n"
                        f"      float *restrict xr = X + l * {p};\n"
                        + (f"      float o[{p}];\n" if stream_it else "")
                        + f"      for (int j = 0; j < {p}; ++j) {{\n"
                        f"        const int pos = j < {n};\n"
                        f"        const float c0 = pos ? b0 : d0, c1 = pos ? b1 : d1, c2 = pos ? b2 : d2, c3 = pos ? b3 : d3;\n"
                        f"        {dst}[j] = sp_qm[j] + MADD(c3, A[{3 * p} + j], MADD(c2, A[{2 * p} + j], MADD(c1, A[{p} + j], c0 * A[j])));\n"
                        f"      }}\n"
                        + (f"      for (int j = 0; j < {p}; j += 4) SP_STREAM4(xr + j, o + j);\n" if stream_it else "")
                        + f"    }}\n")
            out.append(f"  for (int k = 0; k < {K}; ++k)\n"
                       f"    for (int c = 0; c < {n}; ++c) {{ const float u = a[k * {NP} + c]; aa[k * {p} + c] = u; aa[k * {p} + {n} + c] = u * inv; }}\n"
                       + (f"  if (stream) {{\n" + rows(True) + "    return 0;\n  }\n" if streamable else "")
                       + "  {\n" + rows(False) + "  }\n  return 0;\n")
        else:
            src += [_arr("basis", B), _arr("basis_ds", D)]
            out.append(f"  for (int l = 0; l < {L_T}; ++l)\n    for (int c = 0; c < {n}; ++c) {{\n"
                       f"      float q = 0.0f, d = 0.0f;\n"
                       f"      for (int k = 0; k < {K}; ++k) {{ q += basis[l * {K} + k] * a[k * {NP} + c]; "
                       f"d += basis_ds[l * {K} + k] * a[k * {NP} + c]; }}\n"
                       f"      X[l * {p} + c] = q + x_mean[c];\n"
                       f"      X[l * {p} + {n} + c] = d * inv;\n    }}\n  return 0;\n")
        # large batches write X with non-temporal stores (x86 SSE, 16-byte aligned rows): the 19 kB of
        # each task's rows go to memory without first reading the lines in (a batch of 1000 tasks is
        # 19 MB, past the caches anyway); a small batch, or a target without them, stores as usual
        src.append(f"""
#include <stdint.h>
#if defined(__SSE__) || defined(__x86_64__) || defined(_M_X64)
#include <xmmintrin.h>
#define SP_CAN_STREAM 1
#define SP_STREAM4(d, s) _mm_stream_ps(d, _mm_loadu_ps(s))
#define SP_FENCE() _mm_sfence()
#else
#define SP_CAN_STREAM 0
#define SP_STREAM4(d, s) {{ (d)[0] = (s)[0]; (d)[1] = (s)[1]; (d)[2] = (s)[2]; (d)[3] = (s)[3]; }}
#define SP_FENCE() ((void)0)
#endif
#ifndef {P}_STREAM_MIN_BYTES  /* a batch call whose X is at least this large streams it (when its rows are 16-byte aligned) */
#define {P}_STREAM_MIN_BYTES 4194304L
#endif
""")
        src.append("\n/* coefficients a [K][n] (physical units less the mean) and T -> X; 0, or -1 when not finite */\n"
                   "static int spline_out(const float *restrict a, float Tp, float *restrict X, float *restrict aa, int stream) {\n" + "".join(out) + "}\n")
        body.append(f"  float *a = work + {work};\n"
                    f"  dense(c_wt, c_b, h, a, {width}, {AP}, 0);\n"
                    f"  float Tp = a[{KNP}] * t_std[0] + t_mean[0];\n  *T = Tp;\n"
                    f"  return spline_out(a, Tp, X, work + {work + AP}, 0);\n")
        work += AP + K * p  # a, then aa
        check_outputs = None  # returned above
        # the batch: NB tasks at a time through the dense layers, then each task's spline
        bb = [f"  int i = 0;\n  for (; i + {NB} <= n; i += {NB}) {{\n"
              f"    float *h = work, *g = work + {NB * HP}, *a = work + {2 * NB * HP};\n"
              f"    for (int t = 0; t < {NB}; ++t)\n"
              f"      for (int j = 0; j < {m}; ++j) {{\n"
              f"        const float v = tau[(long)(i + t) * {m} + j];\n"
              f"        if (!isfinite(v)) return -(i + t + 1);\n"
              f"        h[t * {HP} + j] = (v - tau_mean[j]) / tau_std[j];\n      }}\n"]
        for i, lin in enumerate(hidden):
            bb.append(f"    dense_nb(h{i}_wt, h{i}_b, h, {HP}, g, {HP}, {lin.in_features}, {pads[f'h{i}']}, 1);\n"
                      f"    {{ float *s = h; h = g; g = s; }}\n")
        bb.append(f"    dense_nb(c_wt, c_b, h, {HP}, a, {AP}, {width}, {AP}, 0);\n"
                  f"    for (int t = 0; t < {NB}; ++t) {{\n"
                  f"      float Tp = a[t * {AP} + {KNP}] * t_std[0] + t_mean[0];\n"
                  f"      T[i + t] = Tp;\n"
                  f"      if (spline_out(a + t * {AP}, Tp, X + (long)(i + t) * {L_T * p}, a + {NB * AP}, stream)) return -(i + t + 1);\n"
                  f"    }}\n  }}\n")
        bb.append(f"  for (; i < n; ++i)\n"
                  f"    if ({prefix}_predict(tau + (long)i * {m}, X + (long)i * {L_T * p}, T + i, work)) return -(i + 1);\n"
                  f"  return 0;\n}}\n")
        src.append(f"\nstatic int batch_core(int n, const float *tau, float *X, float *T, float *work, int stream) {{\n" + "".join(bb))
        batch = (f"  const int stream = {int(streamable)} && SP_CAN_STREAM && (long long)n * {L_T * p * 4} >= {P}_STREAM_MIN_BYTES\n"
                 f"                     && ((uintptr_t)X & 15) == 0;\n"
                 f"  const int rc = batch_core(n, tau, X, T, work, stream);\n"
                 f"  if (stream) SP_FENCE();  /* the streamed stores ordered before whatever the caller does next */\n"
                 f"  return rc;\n}}\n")
        work = max(work, 2 * NB * HP + NB * AP + K * p)
        check_outputs = False  # finite coefficients and T: X is finite (affine combinations of them)
    else:
        src.append(_arr("t_w", _t(net.t_head.weight)) + _arr("t_b", _t(net.t_head.bias)))
        body.append(t_lines)
        if cfg.padding_mode not in ("zeros", "replicate"):
            raise CExportError(f"padding_mode {cfg.padding_mode!r}: no C version (supported: zeros, replicate)")
        proj = net.project[0]
        src.append(wt("p", _t(proj.weight), _t(proj.bias)))
        C0, L0 = net.n_channels, net.L0
        chans, lens = [C0], [L0]
        convs = []
        for b, block in enumerate(net.decoder):
            up = next(x for x in block if isinstance(x, nn.Upsample))
            conv = next(x for x in block if isinstance(x, nn.Conv1d))
            if up.mode not in ("linear", "nearest") or float(up.scale_factor) != 2.0:
                raise CExportError(f"upsampling {up.mode!r} x{up.scale_factor}: no C version")
            if conv.dilation[0] != 1 or conv.stride[0] != 1 or conv.groups != 1:
                raise CExportError("decoder convolutions with dilation, stride or groups: no C version")
            src += [_arr(f"k{b}_w", _t(conv.weight)), _arr(f"k{b}_b", _t(conv.bias))]
            convs.append((b, up.mode, conv.in_channels, conv.out_channels, conv.kernel_size[0],
                          any(not isinstance(x, (nn.Upsample, nn.Conv1d)) for x in block)))
            chans.append(conv.out_channels)
            lens.append(2 * lens[-1])
        big = max(c * l for c, l in zip(chans, lens))
        kmax = max(cv[4] for cv in convs)
        big = max(big, max(c * (2 * l + kmax - 1) for c, l in zip(chans[:-1], lens[:-1])), pads["p"])
        src.append(f"""
/* x [C, L] -> y [C, 2L + K - 1]: upsampled x2 into the middle, 'same' padding (zeros or replicate) around it */
static void upsample_pad(const float *x, float *y, int C, int L, int linear_mode, int K, int replicate) {{
  int left = (K - 1) / 2, W = 2 * L + K - 1;
  for (int c = 0; c < C; ++c) {{
    float *row = y + (long)c * W;
    for (int i = 0; i < 2 * L; ++i) {{
      float v;
      if (!linear_mode) v = x[c * L + i / 2];
      else {{
        float s = (i + 0.5f) * 0.5f - 0.5f;
        if (s < 0.0f) s = 0.0f;
        int i0 = (int)s, i1 = i0 < L - 1 ? i0 + 1 : i0;
        float w = s - (float)i0;
        v = (1.0f - w) * x[c * L + i0] + w * x[c * L + i1];
      }}
      row[left + i] = v;
    }}
    for (int j = 0; j < left; ++j) row[j] = replicate ? row[left] : 0.0f;
    for (int j = left + 2 * L; j < W; ++j) row[j] = replicate ? row[left + 2 * L - 1] : 0.0f;
  }}
}}
/* xp [Ci, L + K - 1] (padded) -> y [Co, L]; the inner loop runs along the sequence (vectorised) */
static void conv_same(const float *w, const float *b, const float *xp, float *y, int Ci, int Co, int L, int K,
                      int activate) {{
  int W = L + K - 1;
  for (int o = 0; o < Co; ++o) {{
    float *yo = y + (long)o * L;
    for (int l = 0; l < L; ++l) yo[l] = b[o];
    for (int c = 0; c < Ci; ++c)
      for (int k = 0; k < K; ++k) {{
        const float wk = w[((long)o * Ci + c) * K + k];
        const float *xc = xp + (long)c * W + k;
        for (int l = 0; l < L; ++l) yo[l] += wk * xc[l];
      }}
    if (activate) for (int l = 0; l < L; ++l) yo[l] = act(yo[l]);
  }}
}}
""")
        body.append(f"  float *z = work + {work}, *u = z + {big};\n"
                    f"  dense(p_wt, p_b, h, z, {width}, {pads['p']}, 1);\n")
        L = L0
        rep = int(cfg.padding_mode == "replicate")
        for b, mode, ci, co, K, activate in convs:
            body.append(f"  upsample_pad(z, u, {ci}, {L}, {int(mode == 'linear')}, {K}, {rep});\n"
                        f"  conv_same(k{b}_w, k{b}_b, u, z, {ci}, {co}, {2 * L}, {K}, {int(activate)});\n")
            L *= 2
        cs = net.crop_start
        body.append(f"  for (int l = 0; l < {L_T}; ++l)\n    for (int c = 0; c < {p}; ++c)\n"
                    f"      X[l * {p} + c] = z[c * {L} + {cs} + l] * x_std[c] + x_mean[c];\n")
        work += 2 * big
    if check_outputs is None:
        pass
    elif check_outputs:
        body.append(f"  for (int i = 0; i < {L_T * p}; ++i) if (!isfinite(X[i])) return -1;\n"
                    f"  return isfinite(*T) ? 0 : -1;\n")
    else:
        body.append("  return 0;\n")
    src.append(f"\nint {prefix}_predict(const float *tau, float *X, float *T, float *work) {{\n" + "".join(body) + "}\n")
    src.append(f"\nint {prefix}_predict_batch(int n, const float *tau, float *X, float *T, float *work) {{\n"
               + (batch or f"  for (int i = 0; i < n; ++i)\n"
                  f"    if ({prefix}_predict(tau + (long)i * {m}, X + (long)i * {L_T * p}, T + i, work)) return -(i + 1);\n"
                  f"  return 0;\n}}\n"))
    names = meta.get("param_names") or [f"tau{i}" for i in range(m)]
    states = meta.get("state_names") or [f"x{i}" for i in range(p)]

    def strs(v):
        return "{" + ", ".join(json.dumps(str(s)) for s in v) + "}"

    lo, hi = meta.get("param_low"), meta.get("param_high")
    ranges = ""
    if lo is not None and hi is not None:
        ranges = (f"#define {P}_PARAM_LOW {{{', '.join(f'{float(x):.9g}' for x in lo)}}}\n"
                  f"#define {P}_PARAM_HIGH {{{', '.join(f'{float(x):.9g}' for x in hi)}}}\n")
    header = (f"/* generated by gtl_pipeline/export_c.py: the network's forward, no runtime (see its docstring).\n"
              f"   Checked at export with: cc {' '.join(PORTABLE_FLAGS)}; fastest here: cc {' '.join(NATIVE_FLAGS)} */\n"
              f"#ifndef {P}_PREDICTOR_H\n#define {P}_PREDICTOR_H\n"
              f"#define {P}_M {m}\n#define {P}_P {p}\n#define {P}_L_T {L_T}\n#define {P}_WORKSPACE {work}\n"
              f"#define {P}_PARAM_NAMES {strs(names)}\n#define {P}_STATE_NAMES {strs(states)}\n{ranges}"
              f"#ifdef __cplusplus\nextern \"C\" {{\n#endif\n"
              f"/* tau [M] physical units -> X [L_T * P] row-major, *T; work: {P}_WORKSPACE floats. 0 = ok, -1 = not finite */\n"
              f"int {prefix}_predict(const float *tau, float *X, float *T, float *work);\n"
              f"/* n tasks: tau [n * M], X [n * L_T * P], T [n]; 0, or -(i + 1) when task i is not finite */\n"
              f"int {prefix}_predict_batch(int n, const float *tau, float *X, float *T, float *work);\n"
              f"#ifdef __cplusplus\n}}\n#endif\n#endif\n")
    return header, "".join(src)


PORTABLE_FLAGS = ("-O3", "-std=c99")  # what the export's check compiles with (any x86-64 / arm64 target)
NATIVE_FLAGS = ("-O3", "-march=native", "-std=c99")  # this machine's vector units (AVX-512 here): the fast build


def compile_shared(source_dir: Path, prefix: str, out: Path, opt: str | tuple = PORTABLE_FLAGS) -> Path:
    """Compile the C file into a shared library with the machine's cc (for the check and for Python)."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise CExportError("no C compiler (cc / gcc) to check the exported file with")
    flags = [opt] if isinstance(opt, str) else list(opt)
    if not any(f.startswith("-std=") for f in flags):
        flags.append("-std=c99")
    cmd = [cc, *flags, "-shared", "-fPIC", "-o", str(out), str(source_dir / f"{prefix}_predictor.c"), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise CExportError(f"{' '.join(cmd)} failed: {r.stderr.strip()[:400]}")
    return out


class CPredictor:
    """The compiled predictor through ctypes: predict(tau [B, m]) -> (X [B, L_T, p], T [B]) float32."""

    def __init__(self, library: str | os.PathLike, m: int, p: int, L_T: int, workspace: int, prefix: str = "gtl"):
        self.lib = ctypes.CDLL(str(library))
        self.fn = getattr(self.lib, f"{prefix}_predict")
        fp = ctypes.POINTER(ctypes.c_float)
        self.fn.argtypes = [fp, fp, fp, fp]
        self.fn.restype = ctypes.c_int
        self.batch_fn = getattr(self.lib, f"{prefix}_predict_batch", None)
        if self.batch_fn is not None:
            self.batch_fn.argtypes = [ctypes.c_int, fp, fp, fp, fp]
            self.batch_fn.restype = ctypes.c_int
        self.m, self.p, self.L_T = m, p, L_T
        self.work = np.zeros(workspace, np.float32)
        self._fp = fp

    def __call__(self, tau_row: np.ndarray, X: np.ndarray, T: np.ndarray) -> int:
        fp = self._fp
        return self.fn(tau_row.ctypes.data_as(fp), X.ctypes.data_as(fp), T.ctypes.data_as(fp), self.work.ctypes.data_as(fp))

    def predict(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.ascontiguousarray(np.atleast_2d(tau), dtype=np.float32)
        X = np.zeros((len(tau), self.L_T, self.p), np.float32)
        T = np.zeros(len(tau), np.float32)
        for i in range(len(tau)):
            x, t = np.zeros((self.L_T, self.p), np.float32), np.zeros(1, np.float32)
            rc = self(tau[i], x, t)
            if rc != 0:
                raise CExportError(f"task {i}: the C predictor returned {rc} (tau or the output not finite)")
            X[i], T[i] = x, t[0]
        return X, T

    def bound(self, tau_row: np.ndarray, X: np.ndarray, T: np.ndarray):
        """A no-argument call of the predictor on these arrays (pointers made once: what a timing
        loop or a controller's fixed buffers pay per call is the C call itself)."""
        fp = self._fp
        args = (tau_row.ctypes.data_as(fp), X.ctypes.data_as(fp), T.ctypes.data_as(fp), self.work.ctypes.data_as(fp))
        fn = self.fn
        return lambda: fn(*args)

    def predict_batch(self, tau: np.ndarray, X: np.ndarray | None = None, T: np.ndarray | None = None):
        """All rows of tau in one C call (`<prefix>_predict_batch`)."""
        tau = np.ascontiguousarray(np.atleast_2d(tau), dtype=np.float32)
        X = np.empty((len(tau), self.L_T, self.p), np.float32) if X is None else X
        T = np.empty(len(tau), np.float32) if T is None else T
        fp = self._fp
        rc = self.batch_fn(len(tau), tau.ctypes.data_as(fp), X.ctypes.data_as(fp), T.ctypes.data_as(fp),
                           self.work.ctypes.data_as(fp))
        if rc != 0:
            raise CExportError(f"task {-rc - 1}: the C predictor returned -1 (tau or the output not finite)")
        return X, T


def export_c(net, out_dir: str | os.PathLike, prefix: str = "gtl", meta: dict | None = None,
             tau: np.ndarray | None = None) -> dict:
    """Write the C files into out_dir, compile them, check them against the network (see the module
    docstring); returns the agreement record. Nothing is left in out_dir if the check fails."""
    from .export import _float32_copy, scaled_error, verification_tasks

    meta = dict(meta or {})
    out_dir = Path(out_dir)
    header, source = c_source(net, prefix, meta)
    ref_net = _float32_copy(net)
    if tau is None:
        tau = verification_tasks(net, meta.get("param_low"), meta.get("param_high"))
    import torch

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / f"{prefix}_predictor.h").write_text(header)
        (tmp / f"{prefix}_predictor.c").write_text(source)
        lib = compile_shared(tmp, prefix, tmp / f"lib{prefix}_predictor.so")
        work = int(header.split(f"{prefix.upper()}_WORKSPACE ")[1].split()[0])
        cp = CPredictor(lib, net.m, net.p, net.L_T, work, prefix)
        with torch.inference_mode():
            Xr, Tr = ref_net(torch.as_tensor(np.asarray(tau, np.float32)))
        X, T = cp.predict(tau)
        Xb, Tb = cp.predict_batch(tau)  # the batch kernel (8 tasks at a time) too
        err = {"X": max(scaled_error(X, Xr.numpy()), scaled_error(Xb, Xr.numpy())),
               "T": max(scaled_error(T, Tr.numpy()), scaled_error(Tb, Tr.numpy()))}
        if not (err["X"] <= 1e-6 and err["T"] <= 1e-6):
            raise CExportError(f"the C predictor differs from the network: scaled error X {err['X']:.3g}, T {err['T']:.3g} "
                               "(> 1e-6)")
        out_dir.mkdir(parents=True, exist_ok=True)
        for name in (f"{prefix}_predictor.h", f"{prefix}_predictor.c"):
            shutil.copyfile(tmp / name, out_dir / name)
    return {"files": [f"{prefix}_predictor.h", f"{prefix}_predictor.c"], "scaled_error": err, "workspace": work,
            "tasks_checked": int(len(tau))}


def export_c_checkpoint(checkpoint: str | os.PathLike, out_dir: str | os.PathLike, prefix: str = "gtl") -> dict:
    """A verified checkpoint (as `gtl predict` loads it) -> the checked C files in out_dir."""
    from .planner import load_verified_checkpoint

    net, meta, _ = load_verified_checkpoint(checkpoint)
    return export_c(net, out_dir, prefix, meta)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Write a checkpoint's network as a self-contained C file (checked).")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--prefix", default="gtl")
    args = ap.parse_args(argv)
    try:
        rec = export_c_checkpoint(args.checkpoint, args.out, args.prefix)
    except (CExportError, FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"export_c: {str(exc).splitlines()[0]}") from None
    print(json.dumps(rec, indent=1))


if __name__ == "__main__":
    main()
