"""The C-callable predictor (gtl_pipeline/export_c.py): one self-contained C file, compiled with the
machine's cc, gives the network's outputs to 1e-6 of each channel's amplitude, for both heads."""
from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest
import torch

from gtl_pipeline.config import NetworkConfig
from gtl_pipeline.export_c import CExportError, CPredictor, c_source, compile_shared, export_c
from gtl_pipeline.network import TrajectoryNet

pytestmark = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")


def _net(head: str, **kw) -> TrajectoryNet:
    torch.manual_seed(0)
    kw = {"hidden_size": 24, **kw}
    p = kw.pop("p", 8)
    cfg = NetworkConfig(n_hidden_layers=2, n_up=3, kernel_size=5, head=head, spline_intervals=6, **kw)
    net = TrajectoryNet(m=3, p=p, L_T=30, config=cfg)
    rng = np.random.default_rng(1)
    tau = rng.uniform([0.1, -2.0, 5.0], [0.3, 2.0, 9.0], (50, 3))
    X = rng.normal(0, 1, (50, 30, p)) * np.linspace(0.1, 20, p) + np.arange(p)
    net.fit_normalisation(tau, X, rng.uniform(0.5, 1.5, 50))
    return net.eval()


@pytest.mark.parametrize("head,kw", [("deconv", {}), ("deconv", {"padding_mode": "zeros", "upsample_mode": "nearest",
                                                                   "crop": "start", "activation": "tanh"}),
                                     ("spline", {})])
def test_the_c_file_reproduces_the_network(tmp_path, head, kw):
    net = _net(head, **kw)
    meta = {"param_names": ["a", "b", "c"], "param_low": [0.1, -2.0, 5.0], "param_high": [0.3, 2.0, 9.0]}
    rec = export_c(net, tmp_path, meta=meta)
    assert rec["scaled_error"]["X"] <= 1e-6 and rec["scaled_error"]["T"] <= 1e-6
    header = (tmp_path / "gtl_predictor.h").read_text()
    assert '#define GTL_PARAM_NAMES {"a", "b", "c"}' in header and "#define GTL_L_T 30" in header
    # the files written compile on their own and give the network's outputs on new tasks
    lib = compile_shared(tmp_path, "gtl", tmp_path / "libgtl.so")
    cp = CPredictor(lib, 3, 8, 30, rec["workspace"])
    tau = np.array([[0.2, 0.5, 6.0], [0.25, -1.0, 8.5]], np.float32)
    X, T = cp.predict(tau)
    with torch.inference_mode():
        Xr, Tr = net.float()(torch.from_numpy(tau))
    scale = np.maximum(1.0, np.abs(Xr.numpy()).max(axis=(0, 1)))
    assert np.max(np.abs(X - Xr.numpy()) / scale) <= 1e-6 and np.max(np.abs(T - Tr.numpy())) <= 1e-6
    with pytest.raises(CExportError, match="not finite"):
        cp.predict(np.array([[np.nan, 0.0, 6.0]], np.float32))


def test_a_c_program_links_it_without_python(tmp_path):
    net = _net("spline")
    export_c(net, tmp_path)
    (tmp_path / "main.c").write_text(
        '#include <stdio.h>\n#include "gtl_predictor.h"\n'
        "int main(void) { float tau[GTL_M] = {0.2f, 0.5f, 6.0f}, X[GTL_L_T * GTL_P], T; static float w[GTL_WORKSPACE];\n"
        '  if (gtl_predict(tau, X, &T, w)) return 1; printf("%.6f %.6f\\n", T, X[0]); return 0; }\n')
    cc = shutil.which("cc") or shutil.which("gcc")
    subprocess.run([cc, "-O2", "-std=c99", "-o", str(tmp_path / "main"), str(tmp_path / "main.c"),
                    str(tmp_path / "gtl_predictor.c"), "-lm"], check=True)
    out = subprocess.run([str(tmp_path / "main")], capture_output=True, text=True, check=True).stdout.split()
    with torch.inference_mode():
        X, T = net.float()(torch.tensor([[0.2, 0.5, 6.0]]))
    assert float(out[0]) == pytest.approx(float(T[0]), abs=1e-5) and float(out[1]) == pytest.approx(float(X[0, 0, 0]), abs=1e-5)


def test_unsupported_layers_are_refused_by_name():
    net = _net("deconv")
    object.__setattr__(net.config, "padding_mode", "circular")
    with pytest.raises(CExportError, match="padding_mode 'circular'"):
        c_source(net)
    object.__setattr__(net.config, "activation", "swish")
    with pytest.raises(CExportError, match="activation 'swish'"):
        c_source(net)


def test_the_spline_head_reads_only_the_bases_band_and_falls_back_to_the_dense_sum(tmp_path, monkeypatch):
    from gtl_pipeline import export_c as ec

    net = _net("spline")
    B, D = net.spline_basis.numpy(), net.spline_basis_ds.numpy()
    k0, Bs, Ds = ec._banded(B, D, 4)
    rebuilt = np.zeros_like(B)
    np.put_along_axis(rebuilt, k0[:, None] + np.arange(4), Bs, 1)
    np.testing.assert_array_equal(rebuilt, B)  # nothing of the basis is outside the band
    assert ec._banded(np.ones((5, 9)), np.ones((5, 9)), 4) is None
    assert "sp_k0" in c_source(net)[1]
    dense = tmp_path / "dense"
    monkeypatch.setattr(ec, "_banded", lambda *a: None)
    assert "sp_k0" not in c_source(net)[1]
    rec = export_c(net, dense)  # the dense sum still reproduces the network
    assert rec["scaled_error"]["X"] <= 1e-6


@pytest.mark.parametrize("head,hidden,p", [("spline", 24, 8), ("deconv", 24, 8), ("spline", 64, 8),
                                           ("spline", 100, 10), ("deconv", 40, 8)])
def test_the_batch_call_is_the_single_call_and_names_the_task_that_is_not_finite(tmp_path, head, hidden, p):
    """21 tasks: two blocks of the 8-task kernel and 5 single calls; the hidden widths put every
    kind of last weight panel (16, 32 outputs, none) in the dense layers; p = 10 gives the spline head
    5 positions (rows of 10 floats, not a multiple of 4: no streamed stores). The third and fourth
    builds stream every batch's X (GTL_STREAM_MIN_BYTES=0: non-temporal stores where the rows are
    16-byte aligned), so that path is checked on these 21 tasks too."""
    from gtl_pipeline.export_c import NATIVE_FLAGS, PORTABLE_FLAGS

    net = _net(head, hidden_size=hidden, p=p)
    rec = export_c(net, tmp_path)
    tau = np.random.default_rng(3).uniform([0.1, -2.0, 5.0], [0.3, 2.0, 9.0], (21, 3)).astype(np.float32)
    outs = []
    stream = ("-DGTL_STREAM_MIN_BYTES=0",)
    for i, flags in enumerate((PORTABLE_FLAGS, NATIVE_FLAGS, PORTABLE_FLAGS + stream, NATIVE_FLAGS + stream)):
        try:
            lib = compile_shared(tmp_path, "gtl", tmp_path / f"lib{i}.so", flags)
        except CExportError:
            if "-march=native" in flags:
                continue  # a compiler without -march=native
            raise
        cp = CPredictor(lib, 3, p, 30, rec["workspace"])
        Xb, Tb = cp.predict_batch(tau)
        Xs, Ts = cp.predict(tau)
        np.testing.assert_array_equal(Xb, Xs)
        np.testing.assert_array_equal(Tb, Ts)
        guarded = np.full(30 * p + 64, 7.0, np.float32)  # the output and 64 floats past its end
        X1, T1 = guarded[:30 * p].reshape(30, p), np.zeros(1, np.float32)
        call = cp.bound(np.ascontiguousarray(tau[2]), X1, T1)
        assert call() == 0
        np.testing.assert_array_equal(X1, Xs[2])
        assert np.all(guarded[30 * p:] == 7.0)  # nothing written past X
        gb = np.full(21 * 30 * p + 64, 7.0, np.float32)  # the same for the batch call's last task
        cp.predict_batch(tau, gb[:21 * 30 * p].reshape(21, 30, p), np.zeros(21, np.float32))
        np.testing.assert_array_equal(gb[:21 * 30 * p].reshape(21, 30, p), Xs)
        assert np.all(gb[21 * 30 * p:] == 7.0)
        for off in (0, 1):  # X 16-byte aligned (streamed where the rows allow it) and not (stored as usual)
            buf = np.zeros(21 * 30 * p + 8, np.float32)
            start = (-buf.ctypes.data // 4) % 4 + off
            Xo = buf[start:start + 21 * 30 * p].reshape(21, 30, p)
            cp.predict_batch(tau, Xo, np.zeros(21, np.float32))
            np.testing.assert_array_equal(Xo, Xs)
        for row in (4, 19):  # in the 8-task kernel, in the single calls after it
            bad = tau.copy()
            bad[row, 1] = np.inf
            with pytest.raises(CExportError, match=f"task {row}"):
                cp.predict_batch(bad)
        outs.append(Xb)
    with torch.inference_mode():
        Xr, _ = net.float()(torch.from_numpy(tau))
    scale = np.maximum(1.0, np.abs(Xr.numpy()).max(axis=(0, 1)))
    for X in outs:  # both builds give the network's outputs (FMA contraction only moves the last bits)
        assert np.max(np.abs(X - Xr.numpy()) / scale) <= 1e-6
