"""Exported predictors (gtl_pipeline/export.py, `gtl export`): TorchScript and ONNX (onnxruntime)
give the network's outputs to 1e-6, for both heads; tiny networks, no solver."""
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from gtl_pipeline import export
from orchestrator.cli import main
from gtl_pipeline.config import NetworkConfig
from gtl_pipeline.network import TrajectoryNet
from gtl_pipeline.training import save_checkpoint
from storage import seal_checkpoint, sha256_file

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")

M, P, L_T = 3, 4, 37  # L_T not a multiple of 2**n_up: the deconv head crops
LOW, HIGH = [0.0, -1.0, 0.5], [1.0, 1.0, 2.0]


def _net(head: str) -> TrajectoryNet:
    torch.manual_seed(0)
    net = TrajectoryNet(M, P, L_T, NetworkConfig(hidden_size=16, n_up=3, kernel_size=3, head=head, spline_intervals=6))
    rng = np.random.default_rng(0)
    tau = np.asarray(LOW) + (np.asarray(HIGH) - np.asarray(LOW)) * rng.random((40, M))
    net.fit_normalisation(tau, rng.normal(size=(40, L_T, P)), 1.0 + rng.random(40))
    return net.eval()


def _tasks(n: int, seed: int = 1) -> np.ndarray:  # not the tasks the export checked itself on
    rng = np.random.default_rng(seed)
    return (np.asarray(LOW) + (np.asarray(HIGH) - np.asarray(LOW)) * rng.random((n, M))).astype(np.float32)


def _eager(net, tau):
    with torch.inference_mode():
        X, T = net(torch.from_numpy(tau))
    return X.numpy(), T.numpy()


def _checkpoint(tmp_path, head="deconv"):
    path = save_checkpoint(tmp_path / f"W_{head}.pt", _net(head),
                           {"problem": "toy", "param_names": ["a", "b", "c"], "state_names": ["q0", "q1", "v0", "v1"],
                            "param_low": LOW, "param_high": HIGH, "iteration": 3})
    seal_checkpoint(path)
    return path


@pytest.mark.parametrize("head", ["deconv", "spline"])
def test_torchscript_gives_the_network_outputs(head, tmp_path):
    net = _net(head)
    info = export.export_torchscript(net, tmp_path / "p.pt")
    assert info["max_scaled_err"] <= 1e-6
    module = torch.jit.load(str(tmp_path / "p.pt"))
    for n in (1, 5):  # the traced batch size was 1: any batch runs
        tau = _tasks(n)
        X_ref, T_ref = _eager(net, tau)
        with torch.inference_mode():
            X, T = module(torch.from_numpy(tau))
        assert X.shape == (n, L_T, P) and T.shape == (n,)
        assert np.max(np.abs(X.numpy() - X_ref)) <= 1e-6 and np.max(np.abs(T.numpy() - T_ref)) <= 1e-6


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
@pytest.mark.parametrize("head", ["deconv", "spline"])
def test_onnx_through_onnxruntime_gives_the_network_outputs(head, tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    net = _net(head)
    info = export.export_onnx(net, tmp_path / "p.onnx")
    assert info["opset"] >= 17 and info["max_scaled_err"] <= 1e-6
    model = onnx.load(str(tmp_path / "p.onnx"))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    sess = export.onnx_session(tmp_path / "p.onnx", threads=1)
    for n in (1, 7):  # a dynamic batch axis
        tau = _tasks(n)
        X_ref, T_ref = _eager(net, tau)
        X, T = sess.run(["X", "T"], {"tau": tau})
        assert X.shape == (n, L_T, P) and T.shape == (n,)
        # 1e-6 of each output channel's amplitude: absolute for channels within +-1 (see the module docstring)
        assert export.scaled_error(X, X_ref) <= 1e-6 and export.scaled_error(T, T_ref) <= 1e-6
        assert np.max(np.abs(X - X_ref)) <= 1e-6 * max(1.0, np.abs(X_ref).max())


def test_an_export_that_disagrees_is_not_written(tmp_path, monkeypatch):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    monkeypatch.setattr(export, "TOLERANCE", 1e-12)  # onnxruntime sums in another order: ~1e-7
    with pytest.raises(export.ExportError, match="differs from the network"):
        export.export_onnx(_net("deconv"), tmp_path / "p.onnx")
    assert not (tmp_path / "p.onnx").exists()


def test_gtl_export_writes_verified_files_and_their_description(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    ckpt = _checkpoint(tmp_path, "spline")
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["export", "--checkpoint", str(ckpt), "--out", str(out), "--format", "all", "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary == json.loads((out / "predictor.json").read_text())
    assert summary["param_names"] == ["a", "b", "c"] and summary["L_T"] == L_T and summary["head"] == "spline"
    assert summary["checkpoint_sha256"] == sha256_file(ckpt)
    for fmt, name in (("torchscript", "predictor.torchscript.pt"), ("onnx", "predictor.onnx")):
        info = summary["files"][fmt]
        assert info["file"] == name and info["sha256"] == sha256_file(out / name) and info["max_scaled_err"] <= 1e-6
    res = CliRunner().invoke(main, ["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "ts"),
                                    "--format", "torchscript"])
    assert res.exit_code == 0, res.stderr
    assert sorted(p.name for p in (tmp_path / "ts").iterdir()) == ["predictor.json", "predictor.torchscript.pt"]


def test_gtl_export_refuses_a_file_that_is_no_checkpoint(tmp_path):
    bad = tmp_path / "notes.pt"
    bad.write_text("not a checkpoint\n")
    res = CliRunner().invoke(main, ["export", "--checkpoint", str(bad), "--out", str(tmp_path / "out")])
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and "not a checkpoint" in lines[0], res.stderr
    assert not (tmp_path / "out").exists()
