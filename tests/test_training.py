import os

import numpy as np
import pytest
import torch

from gtl_pipeline.metrics import norm_inf_error
from gtl_pipeline.network import NetworkConfig, TrajectoryNet
from gtl_pipeline.training import (
    TrainConfig,
    learning_rate,
    load_checkpoint,
    plan_steps,
    r_gamma_loss,
    save_checkpoint,
    split_indices,
    train,
    weighted_loss,
)

torch.set_num_threads(1)

NET = NetworkConfig(hidden_size=32, n_up=2)


def smooth_map(n, seed, L_T=32):
    """A smooth task -> trajectory map: tau = (frequency a, phase b), 4 state channels."""
    rng = np.random.default_rng(seed)
    tau = np.column_stack([rng.uniform(0.5, 1.5, n), rng.uniform(-1, 1, n)])
    t = np.linspace(0, 1, L_T)[None, :]
    a, b = tau[:, :1], tau[:, 1:]
    X = np.stack(
        [np.sin(np.pi * t * a + b), np.cos(np.pi * t * a + b), a * t, b * (1 - t) ** 2], -1
    )
    T = 1.0 + 0.5 * tau[:, 0] + 0.2 * tau[:, 1]
    return tau, X, T


@pytest.fixture(scope="module")
def fitted():
    tau, X, T = smooth_map(200, 0)
    cfg = TrainConfig(epochs=100, batch_size=32, lr=1e-2, patience=1000)
    return train(tau, X, T, cfg, NET), cfg


@pytest.mark.parametrize(
    "field,value",
    [
        ("epochs", -1),
        ("batch_size", 0),
        ("lr", 0.0),
        ("lr", float("nan")),
        ("weight_decay", -1e-3),
        ("val_fraction", 1.0),
        ("val_fraction", -0.1),
        ("patience", -1),
        ("steps", -1),
        ("warmup_steps", -2),
        ("eval_every", -1),
        ("loss", "mse"),
        ("select", "best"),
        ("select_statistic", "p90"),
        ("seed", -1),
        ("gamma", -1.0),
        ("device", "gpu"),
        ("lr_schedule", "linear"),
        ("lr_factor", 1.0),
        ("num_threads", -1),
        ("batch_size", 3.0),
    ],
)
def test_train_config_validation_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


def test_split_is_deterministic_and_disjoint():
    tr, va = split_indices(100, 0.1, seed=3)
    tr2, va2 = split_indices(100, 0.1, seed=3)
    np.testing.assert_array_equal(tr, tr2)
    np.testing.assert_array_equal(va, va2)
    assert len(va) == 10 and len(tr) == 90
    assert set(tr) | set(va) == set(range(100)) and not set(tr) & set(va)
    _, va3 = split_indices(100, 0.1, seed=4)
    assert not np.array_equal(va, va3)
    assert len(split_indices(5, 0.01, 0)[1]) == 1  # at least one validation sample
    assert len(split_indices(5, 0.0, 0)[1]) == 0
    with pytest.raises(ValueError):
        split_indices(1, 0.5, 0)


def test_r_gamma_loss_exact():
    Xh = torch.zeros(2, 3, 2)
    X = torch.ones(2, 3, 2)
    X[1] = 3.0  # per-task squared errors: 1 and 9
    Th = torch.tensor([0.0, 0.0])
    T = torch.tensor([2.0, 0.0])  # per-task squared T errors: 4 and 0
    assert r_gamma_loss(Xh, Th, X, T, gamma=0.0).item() == pytest.approx(5.0)
    assert r_gamma_loss(Xh, Th, X, T, gamma=1.0).item() == pytest.approx(7.0)
    assert r_gamma_loss(Xh, Th, X, T, gamma=0.5).item() == pytest.approx(5.5)  # gamma^2 * 4 / 2


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
def test_training_fits_smooth_map(fitted):
    result, cfg = fitted
    h = result.history
    assert h[0]["step"] == 0 and h[-1]["epoch"] == result.epochs_run
    assert result.steps_run == cfg.epochs * 6 and result.stop_reason == "budget"  # ceil(180 / 32) = 6 per epoch
    assert result.n_train == 180 and result.n_val == 20
    # the loss decreases by > 100x and reaches a small value
    assert result.best_val_loss < h[0]["val_loss"] / 100
    assert result.best_val_loss < 1e-2
    assert h[-1]["train_loss"] < h[1]["train_loss"] / 20
    # stated tolerance on held-out tasks (amplitudes are ~1): median norm-inf < 0.2, T within 0.05
    tau_t, X_t, T_t = smooth_map(100, 1)
    Xp, Tp = result.net.predict(tau_t)
    err = norm_inf_error(Xp, X_t)
    assert np.median(err) < 0.2
    assert np.abs(Tp - T_t).max() < 0.05
    s = result.summary()
    assert s["n_train"] == 180 and s["best_epoch"] == result.best_epoch and not s["warm_start"]
    assert result.device == "cpu" and not result.net.training


def test_training_is_deterministic_by_seed():
    tau, X, T = smooth_map(60, 0)
    cfg = TrainConfig(epochs=3, batch_size=16, seed=5)
    a = train(tau, X, T, cfg, NET)
    b = train(tau, X, T, cfg, NET)
    assert [e["val_loss"] for e in a.history] == [e["val_loss"] for e in b.history]
    c = train(tau, X, T, TrainConfig(epochs=3, batch_size=16, seed=6), NET)
    assert [e["val_loss"] for e in a.history] != [e["val_loss"] for e in c.history]


def _val_loss(net, tau, X, T, val_idx, gamma=1.0):
    with torch.no_grad():
        tn = net.normalise_tau(torch.tensor(tau[val_idx], dtype=torch.float32))
        Xn, Tn = net.normalise_targets(
            torch.tensor(X[val_idx], dtype=torch.float32), torch.tensor(T[val_idx], dtype=torch.float32)
        )
        Xh, Th = net.forward_normalised(tn)
        return r_gamma_loss(Xh, Th, Xn, Tn, gamma).item()


def test_early_stopping_restores_best_epoch():
    tau, X, T = smooth_map(80, 0)
    # a far too large learning rate makes the validation loss bounce: training stops on patience
    cfg = TrainConfig(epochs=200, batch_size=8, lr=0.05, patience=4, lr_schedule="none", val_fraction=0.25,
                      select="loss")
    r = train(tau, X, T, cfg, NET)
    vals = [e["val_loss"] for e in r.history]
    per_epoch = 8  # ceil(60 / 8)
    assert r.stop_reason == "patience" and r.stopped_early and r.selected_by == "loss"
    assert r.steps_run == r.best_step + cfg.patience * per_epoch < cfg.epochs * per_epoch
    assert r.history[int(np.argmin(vals))]["step"] == r.best_step
    assert r.best_val_loss == pytest.approx(min(vals))
    assert vals[-1] > r.best_val_loss  # the last epoch is worse ...
    _, val_idx = split_indices(len(tau), cfg.val_fraction, cfg.seed)
    # ... but the returned net has the best epoch's weights
    assert _val_loss(r.net, tau, X, T, val_idx) == pytest.approx(r.best_val_loss, rel=1e-4)


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
def test_warm_start_starts_lower_and_keeps_normalisation(fitted):
    prev, _ = fitted
    # next "iteration": new tasks from the same map, shifted a little
    tau, X, T = smooth_map(100, 7)
    X = X + 0.05
    cfg = TrainConfig(epochs=5, batch_size=32, lr=1e-2)
    fresh = train(tau, X, T, cfg, NET)
    warm = train(tau, X, T, cfg, NET, init_state=prev.net.state_dict())
    assert warm.warm_start and not fresh.warm_start
    assert warm.history[0]["val_loss"] < fresh.history[0]["val_loss"] / 10
    assert warm.best_val_loss < fresh.best_val_loss
    # the previous normalisation is kept (not refitted to the new data)
    for k in ("tau_mean", "tau_std", "x_mean", "x_std", "t_mean", "t_std"):
        torch.testing.assert_close(getattr(warm.net, k), getattr(prev.net, k))
    assert not torch.allclose(fresh.net.x_mean, prev.net.x_mean)
    # epoch 0 of the warm start is the previous model itself
    _, val_idx = split_indices(len(tau), cfg.val_fraction, cfg.seed)
    assert warm.history[0]["val_loss"] == pytest.approx(_val_loss(prev.net, tau, X, T, val_idx), rel=1e-4)


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
def test_warm_start_shape_mismatch_raises(fitted):
    prev, _ = fitted
    tau, X, T = smooth_map(20, 0)
    with pytest.raises(ValueError, match="init_state"):
        train(tau, X, T, TrainConfig(epochs=1), NetworkConfig(hidden_size=16, n_up=2),
              init_state=prev.net.state_dict())


def test_bad_data_raises():
    tau, X, T = smooth_map(20, 0)
    X = X.copy()
    X[3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="X"):
        train(tau, X, T, TrainConfig(epochs=1), NET)
    with pytest.raises(ValueError, match="T"):
        train(tau, X[:, :, :], T[:5], TrainConfig(epochs=1), NET)


def test_progress_callback_and_no_val():
    tau, X, T = smooth_map(30, 0)
    seen = []
    r = train(tau, X, T, TrainConfig(epochs=4, val_fraction=0.0), NET, progress=seen.append)
    assert [e["step"] for e in seen] == [1, 2, 3, 4]  # 27 tasks, batch 64: one step per epoch
    assert r.n_val == 0 and all(e["val_loss"] is None for e in r.history)
    assert r.best_val_loss == pytest.approx(min(e["train_loss"] for e in r.history))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only behaviour")
def test_cuda_requested_without_cuda_raises():
    tau, X, T = smooth_map(20, 0)
    with pytest.raises(ValueError, match="device"):
        train(tau, X, T, TrainConfig(epochs=1, device="cuda"), NET)
    assert train(tau, X, T, TrainConfig(epochs=1, device="auto"), NET).device == "cpu"


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
def test_checkpoint_round_trip_weights_only(tmp_path, fitted):
    result, _ = fitted
    path = tmp_path / "iter_000" / "checkpoint.pt"
    extra = {
        "problem": "swingup",
        "state_names": ["x", "theta", "dx", "dtheta"],
        "iteration": np.int64(0),
        "training": result.summary(),
        "scales": np.array([1.0, 2.0]),
        "pair": (1, 2.5),
    }
    save_checkpoint(path, result.net, extra)
    assert sorted(os.listdir(path.parent)) == ["checkpoint.pt"]  # no temp file left behind
    raw = torch.load(path, weights_only=True)
    assert raw["m"] == 2 and raw["p"] == 4 and raw["L_T"] == 32
    net, meta = load_checkpoint(path)
    assert isinstance(net, TrajectoryNet) and not net.training
    assert meta["problem"] == "swingup" and meta["iteration"] == 0 and type(meta["iteration"]) is int
    assert meta["state_names"] == ["x", "theta", "dx", "dtheta"]
    assert meta["scales"] == [1.0, 2.0] and meta["pair"] == [1, 2.5]
    assert meta["training"]["best_epoch"] == result.best_epoch
    assert (meta["m"], meta["p"], meta["L_T"]) == (2, 4, 32)
    assert NetworkConfig.from_dict(meta["net_config"]) == NET
    tau_t, _, _ = smooth_map(50, 3)
    X1, T1 = result.net.predict(tau_t)
    X2, T2 = net.predict(tau_t)
    np.testing.assert_array_equal(X1, X2)
    np.testing.assert_array_equal(T1, T2)
    # overwriting is atomic too
    save_checkpoint(path, net, {"iteration": 1})
    assert load_checkpoint(path)[1]["iteration"] == 1
    assert sorted(os.listdir(path.parent)) == ["checkpoint.pt"]


def test_checkpoint_rejects_non_plain_extra(tmp_path):
    net = TrajectoryNet(2, 3, 8, NetworkConfig(hidden_size=8, n_up=2))
    path = tmp_path / "c.pt"
    with pytest.raises(TypeError, match="extra.obj"):
        save_checkpoint(path, net, {"obj": object()})
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(path, net, {"m": 3})
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "junk.pt").write_bytes(b"")
    torch.save({"format": "other"}, tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="not a"):
        load_checkpoint(tmp_path / "junk.pt")


# ------------------------------------------------------------------ step budget, schedule, selection, loss
def test_step_budget_and_cosine_schedule_with_warmup():
    cfg = TrainConfig(steps=50, batch_size=16, lr=1e-2, min_lr=1e-4, lr_schedule="cosine", warmup_steps=10,
                      eval_every=10, patience=0)
    assert plan_steps(cfg, 100) == (50, 10)
    assert plan_steps(TrainConfig(epochs=3, batch_size=16), 100) == (21, 7)  # old configs: epochs * ceil(n/b)
    lrs = [learning_rate(cfg, s, 50) for s in range(50)]
    assert lrs[0] == pytest.approx(1e-2 / 11) and all(a < b for a, b in zip(lrs[:10], lrs[1:11]))
    assert lrs[10] == pytest.approx(1e-2)  # warmup over: the cosine starts at lr ...
    assert learning_rate(cfg, 50, 50) == pytest.approx(1e-4)  # ... and ends at min_lr
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:]))
    assert learning_rate(cfg, 30, 50) == pytest.approx(1e-4 + (1e-2 - 1e-4) * 0.5)  # half-way down
    flat = TrainConfig(lr=1e-3, lr_schedule="none")
    assert learning_rate(flat, 0, 10) == learning_rate(flat, 9, 10) == 1e-3
    assert learning_rate(TrainConfig(lr=1e-3, min_lr=1e-4), 5, 10, plateau_factor=0.01) == 1e-4

    tau, X, T = smooth_map(60, 0)
    r = train(tau, X, T, cfg, NET, error_channels=[0])
    assert r.steps_run == 50 and r.stop_reason == "budget" and not r.stopped_early
    assert [e["step"] for e in r.history] == [0, 10, 20, 30, 40, 50]
    # the recorded lr is that of the last step before each evaluation
    for e in r.history[1:]:
        assert e["lr"] == pytest.approx(learning_rate(cfg, e["step"] - 1, 50))
    assert r.n_train == 54 and r.history[-1]["epoch"] == pytest.approx(50 * 16 / 54)
    assert r.train_samples_per_s > 0 and r.epoch_time_s > 0
    for key in ("train_metric_median", "val_metric_median", "train_metric_mean", "val_metric_p90"):
        assert all(np.isfinite(e[key]) for e in r.history)


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
def test_selection_picks_the_step_with_the_best_validation_metric():
    tau, X, T = smooth_map(80, 0)
    # a large constant learning rate makes the validation metric bounce: the best is not the last
    cfg = TrainConfig(steps=120, batch_size=8, lr=0.03, lr_schedule="none", eval_every=5, patience=0,
                      val_fraction=0.25)
    r = train(tau, X, T, cfg, NET, error_channels=[1])
    vals = [e["val_metric_median"] for e in r.history]
    assert r.selected_by == "metric"
    assert r.best_step == r.history[int(np.argmin(vals))]["step"]
    assert r.best_val_metric == pytest.approx(min(vals))
    assert r.history[-1]["val_metric_median"] > r.best_val_metric  # the last evaluation is worse ...
    _, val_idx = split_indices(len(tau), cfg.val_fraction, cfg.seed)
    Xp, _ = r.net.predict(tau[val_idx])
    # ... but the returned net is the selected one, scored in the metric's units (physical, channel 1)
    assert np.median(norm_inf_error(Xp, X[val_idx], [1])) == pytest.approx(r.best_val_metric, rel=1e-4)
    # selecting by the loss instead picks the argmin of the validation loss
    r2 = train(tau, X, T, TrainConfig(**{**cfg.to_dict(), "select": "loss"}), NET, error_channels=[1])
    losses = [e["val_loss"] for e in r2.history]
    assert r2.selected_by == "loss" and r2.best_step == r2.history[int(np.argmin(losses))]["step"]
    # without error channels the metric cannot select: the loss does
    assert train(tau, X, T, cfg, NET).selected_by == "loss"


def test_weighted_loss_exact():
    X = torch.zeros(2, 4, 3)
    Xh = torch.zeros(2, 4, 3)
    Xh[0, :, 0] = 0.1  # 0.1 rad on channel 0 at every sample, task 0
    Xh[1, 2, 2] = 2.0  # one sample of channel 2, task 1
    T, Th = torch.zeros(2), torch.tensor([0.0, 0.05])
    w, w_T = [1.0, 3.0, 0.5], 4.0
    # task 0: mean_t (1 * 0.1)^2 = 0.01; task 1: (0.5 * 2)^2 / 4 + gamma^2 (4 * 0.05)^2
    assert weighted_loss(Xh, Th, X, T, w, w_T, gamma=1.0).item() == pytest.approx((0.01 + 0.25 + 0.04) / 2)
    assert weighted_loss(Xh, Th, X, T, w, w_T, gamma=0.5).item() == pytest.approx((0.01 + 0.25 + 0.01) / 2)


@pytest.mark.parametrize("loss", ["problem", "standardised"])
def test_training_loss_is_the_stated_loss(loss):
    """history's losses are weighted_loss in physical units (r_gamma_loss for 'standardised')."""
    tau, X, T = smooth_map(40, 0)
    w = ([2.0, 1.0, 0.5, 0.25], 5.0)
    cfg = TrainConfig(steps=2, batch_size=16, val_fraction=0.25, loss=loss, gamma=0.7)
    r = train(tau, X, T, cfg, NET, channel_weights=w, error_channels=[0])
    assert r.config["loss_used"] == loss
    _, val_idx = split_indices(len(tau), cfg.val_fraction, cfg.seed)
    net = r.net
    with torch.no_grad():
        Xh, Th = net(torch.tensor(tau[val_idx], dtype=torch.float32))
        Xv, Tv = torch.tensor(X[val_idx], dtype=torch.float32), torch.tensor(T[val_idx], dtype=torch.float32)
        if loss == "problem":
            expected = weighted_loss(Xh, Th, Xv, Tv, w[0], w[1], cfg.gamma).item()
        else:
            Xn_h, Tn_h = net.normalise_targets(Xh, Th)
            Xn, Tn = net.normalise_targets(Xv, Tv)
            expected = r_gamma_loss(Xn_h, Tn_h, Xn, Tn, cfg.gamma).item()
    assert r.best_val_loss == pytest.approx(expected, rel=1e-4)
    with pytest.raises(ValueError, match="channel_weights"):
        train(tau, X, T, cfg, NET, channel_weights=([1.0, 2.0], 1.0))
    with pytest.raises(ValueError, match="error_channels"):
        train(tau, X, T, cfg, NET, error_channels=[7])


def test_guided_penalty_and_training_loss_agree():
    """D of the guided NLP (problems/solver.py) and the training loss: the same number for the same deviation."""
    from gtl_pipeline.problems.registry import make_problem

    problem = make_problem({"name": "swingup", "intervals": 6, "L_T": 16})
    solver = problem.build()
    tau = problem.task_space.sample(1, 0)[0]
    w = problem.initial_guess(tau)
    X, T = (np.asarray(o) for o in solver._outputs(w, solver.parameters(tau))[:2])
    T = float(T.item())
    rng = np.random.default_rng(0)
    Z_X = X + rng.normal(0, [0.05, 0.2, 0.1, 0.5], size=X.shape)  # a prediction that deviates from X
    Z_T, gamma = T + 0.03, 0.8
    D = float(np.asarray(solver._outputs(w, solver.parameters(tau, Z_X, Z_T, rho=1.0, gamma=gamma))[4]).item())
    wX, wT = problem.channel_weights()
    np.testing.assert_allclose(wX, 1 / np.asarray(problem.channel_scales))
    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))[None]  # noqa: E731
    loss = weighted_loss(t(Z_X), t([Z_T])[0], t(X), t([T])[0], wX, wT, gamma).item()
    assert loss == pytest.approx(D, rel=1e-12)


def test_spline_checkpoint_round_trip_and_old_checkpoints_load_as_deconv(tmp_path):
    """Both heads keep the checkpoint format (state_dict + config, weights_only); a checkpoint
    written before `network.head` existed loads as the paper's 'deconv' head."""
    spline = NetworkConfig(hidden_size=8, head="spline", spline_intervals=4)
    torch.manual_seed(0)
    net = TrajectoryNet(2, 4, 16, spline)
    tau, X, T = smooth_map(20, 0, L_T=16)
    net.fit_normalisation(tau, X, T)
    path = save_checkpoint(tmp_path / "s.pt", net, {"iteration": 0})
    raw = torch.load(path, weights_only=True)
    assert raw["net_config"]["head"] == "spline" and "spline_basis" not in raw["state_dict"]
    back, meta = load_checkpoint(path)
    assert back.head == "spline" and NetworkConfig.from_dict(meta["net_config"]) == spline
    np.testing.assert_array_equal(back.predict(tau)[0], net.predict(tau)[0])
    # an old checkpoint: its net_config has no `head` / `spline_intervals`
    old = TrajectoryNet(2, 4, 16, NetworkConfig(hidden_size=8, n_up=2))
    path = save_checkpoint(tmp_path / "old.pt", old)
    raw = torch.load(path, weights_only=True)
    for key in ("head", "spline_intervals"):
        del raw["net_config"][key]
    torch.save(raw, path)
    back, _ = load_checkpoint(path)
    assert back.head == "deconv" and back.config == NetworkConfig(hidden_size=8, n_up=2)
    np.testing.assert_array_equal(back.predict(tau)[0], old.predict(tau)[0])


# ------------------------------------------------------------------ velocity / acceleration weights
def test_effective_channel_weights():
    from gtl_pipeline.training import acceleration_weights, effective_channel_weights

    w, w_T = np.array([1.0, 2.0, 0.5, 0.25]), 10.0
    same, same_T = effective_channel_weights((w, w_T), TrainConfig())
    np.testing.assert_array_equal(same, w)
    assert same_T == w_T
    eff, eff_T = effective_channel_weights((w, w_T), TrainConfig(velocity_weight=3.0))
    np.testing.assert_allclose(eff, [1.0, 2.0, 1.5, 0.75])  # the velocity half, times 3
    assert eff_T == 10.0 and w[2] == 0.5  # the problem's weights are not modified
    np.testing.assert_allclose(TrainConfig(velocity_weight=3.0).effective_channel_weights(w, w_T)[0], eff)
    with pytest.raises(ValueError, match="velocity_weight"):
        effective_channel_weights(([1.0, 2.0, 3.0], 1.0), TrainConfig(velocity_weight=2.0))
    np.testing.assert_allclose(acceleration_weights((w, w_T), 0.8), [0.4, 0.2])
    with pytest.raises(ValueError, match="velocity_weight"):
        TrainConfig(velocity_weight=-1.0)
    with pytest.raises(ValueError, match="acceleration_weight"):
        TrainConfig(acceleration_weight=float("inf"))


def _initial_val_loss(tau, X, T, w, **cfg):
    """Validation loss of the initial network (no gradient step: the same seeded net every time)."""
    cfg = TrainConfig(**{"epochs": 0, "val_fraction": 0.25, "select": "loss", **cfg})
    r = train(tau, X, T, cfg, NET, channel_weights=w)
    assert r.steps_run == 0
    return r


@pytest.mark.parametrize("loss", ["problem", "standardised"])
def test_velocity_weight_scales_the_velocity_channels_of_the_loss(loss):
    tau, X, T = smooth_map(40, 0)
    w = ([2.0, 1.0, 0.5, 0.25], 5.0)
    L = {vw: _initial_val_loss(tau, X, T, w, loss=loss, velocity_weight=vw).best_val_loss for vw in (0.0, 1.0, 2.0)}
    # L(vw) = L_positions_and_T + vw^2 L_velocities
    assert L[2.0] - L[0.0] == pytest.approx(4 * (L[1.0] - L[0.0]), rel=1e-4)
    assert L[1.0] > L[0.0]
    if loss == "problem":  # the stated loss: weighted_loss with the effective weights
        r = _initial_val_loss(tau, X, T, w, velocity_weight=2.0)
        _, val_idx = split_indices(len(tau), 0.25, 0)
        with torch.no_grad():
            Xh, Th = r.net(torch.tensor(tau[val_idx], dtype=torch.float32))
            w_eff, wT_eff = TrainConfig(velocity_weight=2.0).effective_channel_weights(*w)
            expected = weighted_loss(Xh, Th, torch.tensor(X[val_idx], dtype=torch.float32),
                                     torch.tensor(T[val_idx], dtype=torch.float32), w_eff, wT_eff, 1.0).item()
        assert r.best_val_loss == pytest.approx(expected, rel=1e-4)
    with pytest.raises(ValueError, match="even p"):
        train(tau, X[:, :, :3], T, TrainConfig(epochs=0, velocity_weight=2.0), NET)


def test_acceleration_weight_adds_the_weighted_acceleration_error():
    from gtl_pipeline.training import acceleration_weights, finite_difference_acceleration

    tau, X, T = smooth_map(40, 0)
    w = ([2.0, 1.0, 0.5, 0.25], 5.0)
    runs = {a: _initial_val_loss(tau, X, T, w, acceleration_weight=a) for a in (0.0, 1.0, 3.0)}
    L = {a: r.best_val_loss for a, r in runs.items()}
    assert L[1.0] > L[0.0] and L[3.0] - L[0.0] == pytest.approx(3 * (L[1.0] - L[0.0]), rel=1e-4)
    tr_idx, val_idx = split_indices(len(tau), 0.25, 0)
    T_ref = runs[1.0].config["acceleration_T_ref"]
    assert T_ref == pytest.approx(np.median(T[tr_idx])) and runs[0.0].config["acceleration_T_ref"] is None
    # the stated term: (1/(L_T-1)) sum_t sum_c ((T_ref / s_c) (A_hat - A))^2, A = dV / (T / (L_T - 1))
    f = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    with torch.no_grad():
        Xh, Th = runs[1.0].net(f(tau[val_idx]))
        wa = acceleration_weights(w, T_ref)
        expected = weighted_loss(Xh, Th, f(X[val_idx]), f(T[val_idx]), w[0], w[1], 1.0,
                                 acceleration_weight=1.0, w_acc=wa).item()
        A = finite_difference_acceleration(f(X[val_idx]), f(T[val_idx]))
    assert L[1.0] == pytest.approx(expected, rel=1e-4)
    V = X[val_idx][:, :, 2:]
    np.testing.assert_allclose(A.numpy(), np.diff(V, axis=1) * 31 / T[val_idx][:, None, None], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="even p"):
        train(tau, X[:, :, :3], T, TrainConfig(epochs=0, acceleration_weight=1.0), NET)


def test_given_validation_set_fits_every_task_and_selects_on_it():
    tau, X, T = smooth_map(40, 0)
    tau_v, X_v, T_v = smooth_map(12, 5)
    cfg = TrainConfig(steps=30, batch_size=8, lr=0.03, lr_schedule="none", eval_every=5, patience=0)
    r = train(tau, X, T, cfg, NET, error_channels=[1], validation=(tau_v, X_v, T_v))
    assert r.n_train == 40 and r.n_val == 12 and r.config["validation"] == "given"
    Xp, _ = r.net.predict(tau_v)
    assert np.median(norm_inf_error(Xp, X_v, [1])) == pytest.approx(r.best_val_metric, rel=1e-4)
    # the normalisation is fitted on the training tasks only
    np.testing.assert_allclose(r.net.tau_mean.numpy(), tau.mean(0), rtol=1e-5)
    with pytest.raises(ValueError, match="validation"):
        train(tau, X, T, cfg, NET, validation=(tau_v, X_v[:, :, :2], T_v))
