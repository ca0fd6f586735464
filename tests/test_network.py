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
