import dataclasses
import math

import numpy as np
import pytest
import torch
from torch import nn

from gtl_pipeline.network import NetworkConfig, TrajectoryNet, decoder_channels

torch.set_num_threads(1)

SHAPES = [  # (m, p, L_T, n_up)
    (3, 24, 200, 5),  # paper-like: L0 = 7, cropped from 224
    (2, 3, 37, 3),  # L_T not divisible by 2**n_up
    (1, 1, 5, 2),
    (2, 4, 64, 4),  # divisible: no crop
    (4, 5, 33, 1),
]


def small(n_up, **kw):
    return NetworkConfig(hidden_size=16, n_up=n_up, **kw)


@pytest.mark.parametrize("m,p,L_T,n_up", SHAPES)
def test_output_shapes(m, p, L_T, n_up):
    torch.manual_seed(0)
    net = TrajectoryNet(m, p, L_T, small(n_up))
    X, T = net(torch.randn(7, m))
    assert X.shape == (7, L_T, p)
    assert T.shape == (7,)
    Xn, Tn = net.forward_normalised(torch.randn(2, m))
    assert Xn.shape == (2, L_T, p) and Tn.shape == (2,)
    Xp, Tp = net.predict(np.zeros((3, m)))
    assert Xp.shape == (3, L_T, p) and Tp.shape == (3,)
    assert Xp.dtype == np.float64


@pytest.mark.parametrize("m,p,L_T,n_up", SHAPES)
def test_decoder_structure_and_channels(m, p, L_T, n_up):
    net = TrajectoryNet(m, p, L_T, small(n_up))
    mods = list(net.decoder.modules())
    ups = [x for x in mods if isinstance(x, nn.Upsample)]
    convs = [x for x in mods if isinstance(x, nn.Conv1d)]
    assert not any(isinstance(x, (nn.ConvTranspose1d, nn.ConvTranspose2d)) for x in net.modules())
    assert len(ups) == n_up and len(convs) == n_up
    assert all(u.scale_factor == 2 and u.mode == "linear" for u in ups)
    assert all(c.kernel_size == (5,) and c.padding == "same" for c in convs)

    n_ch = p * 2 ** (n_up - 2) if n_up >= 2 else p
    assert net.n_channels == n_ch
    assert convs[0].in_channels == n_ch
    assert convs[-1].out_channels == p
    outs = [c.out_channels for c in convs]
    for a, b in zip([n_ch] + outs[:-1], outs):
        assert b == max(p, a // 2)  # halve each step, never below p
    # each block: Upsample -> Conv1d -> activation, except the last one (no activation)
    for i, block in enumerate(net.decoder):
        kinds = [type(x) for x in block]
        assert kinds[:2] == [nn.Upsample, nn.Conv1d]
        assert len(kinds) == (2 if i == n_up - 1 else 3)

    # first decoder input: [B, N_ch, ceil(L_T / 2**n_up)]
    seen = {}
    net.decoder.register_forward_hook(lambda mod, inp, out: seen.update(i=inp[0].shape, o=out.shape))
    net(torch.randn(2, m))
    L0 = math.ceil(L_T / 2**n_up)
    assert seen["i"] == (2, n_ch, L0)
    assert seen["o"] == (2, p, L0 * 2**n_up)


def test_decoder_channels_paper_size():
    assert decoder_channels(24, 5) == [192, 96, 48, 24, 24, 24]


@pytest.mark.parametrize("crop, start", [("start", 0), ("center", 1)])
def test_crop_keeps_L_T_samples(crop, start):
    torch.manual_seed(0)
    net = TrajectoryNet(2, 3, 37, dataclasses.replace(small(3), crop=crop))
    tau = torch.randn(4, 2)
    full = net.decoder(net.features(tau))
    Xn, _ = net.forward_normalised(tau)
    assert full.shape[-1] == 40
    torch.testing.assert_close(Xn, full[:, :, start:start + 37].transpose(1, 2))


@pytest.mark.parametrize(
    "field,value",
    [
        ("n_hidden_layers", 0),
        ("hidden_size", 0),
        ("n_up", 0),
        ("n_up", 11),
        ("kernel_size", 4),
        ("kernel_size", 0),
        ("activation", "swish2"),
        ("upsample_mode", "cubic"),
        ("hidden_size", 2.5),
        ("n_up", True),
    ],
)
def test_config_validation_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        NetworkConfig(**{field: value})


def test_config_dict_round_trip():
    cfg = NetworkConfig(n_hidden_layers=2, hidden_size=32, n_up=3, kernel_size=3, activation="tanh")
    assert NetworkConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        NetworkConfig.from_dict({"bogus": 1})


def _data(n=50, m=2, L_T=11, p=3, seed=0):
    rng = np.random.default_rng(seed)
    tau = rng.normal(3.0, 2.0, (n, m))
    X = rng.normal(0, 1, (n, L_T, p)) * np.array([1.0, 10.0, 0.1]) + np.array([5.0, -2.0, 0.0])
    X[:, :, 2] = 7.0  # constant channel
    T = rng.normal(2.0, 0.5, n)
    return tau, X, T


def test_fit_normalisation_sets_buffers():
    tau, X, T = _data()
    net = TrajectoryNet(2, 3, 11, small(2))
    assert not bool(net.norm_fitted)
    net.fit_normalisation(tau, X, T)
    assert bool(net.norm_fitted)
    np.testing.assert_allclose(net.tau_mean.numpy(), tau.mean(0), rtol=1e-5)
    np.testing.assert_allclose(net.tau_std.numpy(), tau.std(0), rtol=1e-5)
    np.testing.assert_allclose(net.x_mean.numpy(), X.reshape(-1, 3).mean(0), rtol=1e-5)
    np.testing.assert_allclose(net.x_std.numpy()[:2], X.reshape(-1, 3).std(0)[:2], rtol=1e-5)
    assert net.x_std[2].item() == 1.0  # constant channel: std floored to 1, no division by 0
    np.testing.assert_allclose(net.t_mean.numpy(), [T.mean()], rtol=1e-5)
    np.testing.assert_allclose(net.t_std.numpy(), [T.std()], rtol=1e-5)
    sd = net.state_dict()
    for k in ("tau_mean", "tau_std", "x_mean", "x_std", "t_mean", "t_std", "norm_fitted"):
        assert k in sd


def test_normalisation_round_trip_and_forward_consistency():
    tau, X, T = _data()
    torch.manual_seed(0)
    net = TrajectoryNet(2, 3, 11, small(2))
    net.fit_normalisation(tau, X, T)
    Xt, Tt = torch.tensor(X, dtype=torch.float32), torch.tensor(T, dtype=torch.float32)
    Xn, Tn = net.normalise_targets(Xt, Tt)
    # normalised targets: zero mean, unit std per non-constant channel
    assert Xn[..., :2].reshape(-1, 2).mean(0).abs().max() < 1e-4
    torch.testing.assert_close(Xn[..., :2].reshape(-1, 2).std(0, unbiased=False), torch.ones(2))
    Xb, Tb = net.denormalise_outputs(Xn, Tn)
    torch.testing.assert_close(Xb, Xt, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(Tb, Tt, rtol=1e-5, atol=1e-5)
    # forward == denormalise(forward_normalised(normalise(tau)))
    tt = torch.tensor(tau[:5], dtype=torch.float32)
    Xf, Tf = net(tt)
    Xn2, Tn2 = net.forward_normalised(net.normalise_tau(tt))
    Xd, Td = net.denormalise_outputs(Xn2, Tn2)
    torch.testing.assert_close(Xf, Xd)
    torch.testing.assert_close(Tf, Td)
    # physical outputs use the fitted scale: channel 2 is constant 7 +/- network output * 1
    assert not torch.allclose(net.x_mean, torch.zeros(3))


def test_state_dict_carries_normalisation():
    tau, X, T = _data()
    a = TrajectoryNet(2, 3, 11, small(2))
    a.fit_normalisation(tau, X, T)
    b = TrajectoryNet(2, 3, 11, small(2))
    b.load_state_dict(a.state_dict())
    Xa, Ta = a.predict(tau)
    Xb, Tb = b.predict(tau)
    np.testing.assert_array_equal(Xa, Xb)
    np.testing.assert_array_equal(Ta, Tb)


def test_predict_matches_forward_batched_and_restores_mode():
    torch.manual_seed(0)
    net = TrajectoryNet(2, 3, 37, small(3)).train()
    tau = np.random.default_rng(0).normal(size=(10, 2))
    X1, T1 = net.predict(tau, batch_size=3)
    X2, T2 = net.predict(tau)
    assert net.training  # mode restored
    np.testing.assert_allclose(X1, X2, rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        Xf, Tf = net(torch.tensor(tau, dtype=torch.float32))
    np.testing.assert_allclose(X2, Xf.numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(T2, Tf.numpy(), rtol=1e-6, atol=1e-6)
    X3, _ = net.predict(tau[0])  # a single task [m] -> [1, L_T, p]
    assert X3.shape == (1, 37, 3)
    X0, T0 = net.predict(np.zeros((0, 2)))
    assert X0.shape == (0, 37, 3) and T0.shape == (0,)
    with pytest.raises(ValueError, match="tau"):
        net.predict(np.zeros((2, 5)))


def test_t_head_is_separate_from_decoder():
    net = TrajectoryNet(2, 3, 16, small(2))
    # zeroing the decoder's last conv changes X but not T
    tau = torch.randn(3, 2)
    X1, T1 = net(tau)
    with torch.no_grad():
        list(net.decoder.modules())[-1].weight.zero_()
    X2, T2 = net(tau)
    torch.testing.assert_close(T1, T2)
    assert not torch.allclose(X1, X2)


# ------------------------------------------------------------------ head 'spline'
def _cox_de_boor(s, knots, degree):
    """Independent B-spline basis [len(s), len(knots) - degree - 1] by the Cox-de Boor recursion
    (half-open intervals, the last point assigned to the last non-empty interval)."""
    s = np.asarray(s, dtype=np.float64)
    n0 = len(knots) - 1
    B = np.zeros((s.size, n0))
    for i in range(n0):
        B[:, i] = (knots[i] <= s) & (s < knots[i + 1])
    last = np.nonzero(knots[1:] > knots[:-1])[0]
    last = last[knots[last + 1] <= 1.0 + 1e-12][-1]  # the last interval inside [0, 1]
    B[s >= knots[last + 1] - 1e-15, :] = 0.0
    B[s >= knots[last + 1] - 1e-15, last] = 1.0
    for k in range(1, degree + 1):
        nb = np.zeros((s.size, n0 - k))
        for i in range(n0 - k):
            left = (s - knots[i]) / (knots[i + k] - knots[i]) * B[:, i]
            right = (knots[i + k + 1] - s) / (knots[i + k + 1] - knots[i + 1]) * B[:, i + 1]
            nb[:, i] = left + right
        B = nb
    return B


def _spline_eval(coef, s, N, derivative=0):
    """q(s) = sum_j c_j B_j(s) on the uniform knots (j - 3) / N, or its s-derivative by the
    B-spline derivative formula sum_j 3 / (t_{j+3} - t_j) (c_j - c_{j-1}) B_{j,2}(s)."""
    knots = np.arange(-3, N + 4) / N
    coef = np.asarray(coef, dtype=np.float64)
    if coef.ndim == 1:
        return _spline_eval(coef[:, None], s, N, derivative)[:, 0]
    if derivative == 0:
        return _cox_de_boor(s, knots, 3) @ coef
    d = 3.0 / (knots[4:-1] - knots[1:-4])[:, None] * (coef[1:] - coef[:-1])  # [N + 2, ...]
    return _cox_de_boor(s, knots[1:-1], 2) @ d


def spline_cfg(N=5, **kw):
    return NetworkConfig(**{"hidden_size": 16, "head": "spline", "spline_intervals": N, **kw})


def _fitted_spline_net(m=2, p=6, L_T=41, N=5, seed=0):
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    net = TrajectoryNet(m, p, L_T, spline_cfg(N))
    X = rng.normal(0, 1, (30, L_T, p)) * rng.uniform(0.1, 3.0, p) + rng.normal(0, 2, p)
    net.fit_normalisation(rng.normal(0, 1, (30, m)), X, rng.normal(2.0, 0.2, 30))
    return net


def test_bspline_basis_matches_cox_de_boor_and_partitions_unity():
    from gtl_pipeline.network import bspline_basis

    s = np.linspace(0, 1, 57)
    for N in (1, 3, 8):
        B = bspline_basis(s, N)
        assert B.shape == (57, N + 3)
        np.testing.assert_allclose(B.sum(1), 1.0, atol=1e-12)
        np.testing.assert_allclose(B, _cox_de_boor(s, np.arange(-3, N + 4) / N, 3), atol=1e-12)
        np.testing.assert_allclose(bspline_basis(s, N, 1).sum(1), 0.0, atol=1e-9)
        c = np.random.default_rng(N).normal(size=N + 3)
        np.testing.assert_allclose(bspline_basis(s, N, 1) @ c, _spline_eval(c, s, N, 1), atol=1e-10)
        h = 1e-6  # the second derivative: a central difference of the first
        s_in = (np.arange(N) + 0.37) / N  # inside the intervals: B'' jumps at the knots
        fd = (bspline_basis(s_in + h, N, 1) - bspline_basis(s_in - h, N, 1)) @ c / (2 * h)
        np.testing.assert_allclose(bspline_basis(s_in, N, 2) @ c, fd, rtol=1e-5, atol=1e-4)


def test_spline_head_velocity_is_the_derivative_of_its_positions():
    """v = dq/dt exactly, in physical units: the predicted positions' spline, evaluated and
    differentiated independently (Cox-de Boor; and a fine central difference), divided by the
    predicted T, is the predicted velocity."""
    L_T, N, p = 41, 5, 6
    net = _fitted_spline_net(L_T=L_T, N=N, p=p)
    tau = np.random.default_rng(1).normal(0, 1.5, (8, 2))
    X, T = net.predict(tau)
    coef, T_c = net.spline_coefficients(tau)
    assert coef.shape == (8, p // 2, N + 3) and X.shape == (8, L_T, p)
    np.testing.assert_allclose(T_c, T, rtol=1e-6)
    assert T.min() > 0.5  # far above the floor of the division
    s = np.linspace(0, 1, L_T)
    for i in range(len(tau)):
        q = _spline_eval(coef[i].T, s, N)  # [L_T, p/2]
        dq_dt = _spline_eval(coef[i].T, s, N, 1) / T[i]
        np.testing.assert_allclose(X[i, :, : p // 2], q, rtol=1e-5, atol=1e-5 * np.abs(q).max())
        v = X[i, :, p // 2:]
        assert np.abs(v - dq_dt).max() <= 1e-5 * np.abs(dq_dt).max()
        # a very fine central difference on the densely evaluated spline (interior points)
        h, si = 1e-6, s[1:-1]
        fd = (_spline_eval(coef[i].T, si + h, N) - _spline_eval(coef[i].T, si - h, N)) / (2 * h * T[i])
        assert np.abs(v[1:-1] - fd).max() <= 1e-5 * np.abs(fd).max()


def test_spline_head_velocity_ignores_the_velocity_normalisation():
    """The velocity channels' x_mean/x_std only express v in normalised units: changing them leaves
    the physical prediction unchanged, and forward == denormalise(forward_normalised)."""
    net = _fitted_spline_net()
    tau = torch.randn(5, 2)
    X1, T1 = net(tau)
    with torch.no_grad():
        net.x_mean[3:] += 5.0
        net.x_std[3:] *= 7.0
    X2, T2 = net(tau)
    torch.testing.assert_close(X1, X2)
    torch.testing.assert_close(T1, T2)
    Xd, Td = net.denormalise_outputs(*net.forward_normalised(net.normalise_tau(tau)))
    torch.testing.assert_close(Xd, X2, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(Td, T2)


@pytest.mark.parametrize("m,p,L_T,N", [(3, 24, 200, 20), (2, 4, 37, 3), (1, 2, 5, 1)])
def test_spline_head_shapes_and_structure(m, p, L_T, N):
    torch.manual_seed(0)
    net = TrajectoryNet(m, p, L_T, spline_cfg(N))
    X, T = net(torch.randn(7, m))
    assert X.shape == (7, L_T, p) and T.shape == (7,)
    Xp, Tp = net.predict(np.zeros((3, m)))
    assert Xp.shape == (3, L_T, p) and Tp.shape == (3,) and Xp.dtype == np.float64
    assert net.features(torch.randn(2, m)).shape == (2, p // 2, N + 3)
    assert not hasattr(net, "decoder") and not any(isinstance(x, nn.Conv1d) for x in net.modules())
    sd = net.state_dict()  # the fixed bases are rebuilt from the config, not stored
    assert "spline_basis" not in sd and "spline_basis_ds" not in sd
    assert net.spline_basis.shape == (L_T, N + 3)
    other = TrajectoryNet(m, p, L_T, spline_cfg(N))
    other.load_state_dict(sd, strict=True)
    torch.testing.assert_close(other(torch.ones(2, m)), net(torch.ones(2, m)))


def test_spline_head_needs_positions_and_velocities():
    with pytest.raises(ValueError, match="even p"):
        TrajectoryNet(2, 3, 16, spline_cfg(4))
    with pytest.raises(ValueError, match="head"):
        NetworkConfig(head="pca")
    with pytest.raises(ValueError, match="spline_intervals"):
        NetworkConfig(head="spline", spline_intervals=0)
    with pytest.raises(ValueError, match="spline_coefficients"):
        TrajectoryNet(2, 4, 16, small(2)).spline_coefficients(np.zeros((1, 2)))
    assert NetworkConfig().head == "deconv"
    assert NetworkConfig.from_dict({"hidden_size": 8}).head == "deconv"  # old configs: the paper's head


def _spline_family(n, seed, L_T=33):
    """A smooth family: tau = (a, b), q = (a sin(pi s) + b s^2, b cos(pi s / 2) - a s), T = 1 + 0.4 a,
    velocities their exact time derivatives."""
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0.5, 1.5, (n, 1)), rng.uniform(-1, 1, (n, 1))
    s = np.linspace(0, 1, L_T)[None, :]
    T = 1.0 + 0.4 * a[:, 0]
    q = np.stack([a * np.sin(np.pi * s) + b * s**2, b * np.cos(np.pi * s / 2) - a * s], -1)
    dq = np.stack([a * np.pi * np.cos(np.pi * s) + 2 * b * s, -b * np.pi / 2 * np.sin(np.pi * s / 2) - a], -1)
    return np.column_stack([a, b]), np.concatenate([q, dq / T[:, None, None]], -1), T


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
def test_spline_head_fits_a_smooth_trajectory_family():
    from gtl_pipeline.metrics import norm_inf_error
    from gtl_pipeline.training import TrainConfig, train

    tau, X, T = _spline_family(120, 0)
    cfg = TrainConfig(steps=400, batch_size=32, lr=1e-2, lr_schedule="cosine", min_lr=1e-4, eval_every=100,
                      patience=0, num_threads=1)
    r = train(tau, X, T, cfg, spline_cfg(6, hidden_size=32), error_channels=[0, 1])
    tau_t, X_t, T_t = _spline_family(50, 1)
    Xp, Tp = r.net.predict(tau_t)
    assert np.median(norm_inf_error(Xp, X_t, [0, 1])) < 0.05  # positions, amplitude ~1.5
    assert np.median(norm_inf_error(Xp, X_t, [2, 3])) < 0.15  # velocities, amplitude ~4
    assert np.abs(Tp - T_t).max() < 0.05
