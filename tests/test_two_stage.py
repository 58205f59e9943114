"""The two-stage latent's pieces on tiny synthetic data: rows line up with their history and future, the
diagnostics measure what they claim, and both stages learn what they are built for."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from futuredd_agent.data import Episodes, LimitsNormalizer
from futuredd_agent.experimental import two_stage as ts

IDENTITY = LimitsNormalizer(-np.ones(1, np.float32), np.ones(1, np.float32))


def _identity(dim):
    return LimitsNormalizer(-np.ones(dim, np.float32), np.ones(dim, np.float32))


def _clock_episodes(lengths, obs_dim=2, action_dim=1):
    """Observation t of episode i is (i, t) / 100, so every row tells where it came from."""
    obs = [np.stack([np.full(n + 1, i), np.arange(n + 1)], 1)[:, :obs_dim].astype(np.float32) / 100
           for i, n in enumerate(lengths)]
    acts = [np.zeros((n, action_dim), np.float32) for n in lengths]
    return Episodes(obs, acts, [np.zeros(n, np.float32) for n in lengths], [False] * len(lengths))


def _switching_episodes(n_episodes, length, seed):
    """o_{t+1} = 0.9 o_t + 0.3 a_t with a_t switching at random every 4 steps: the future turns on actions the
    history cannot predict, so only a latent read from the future can tell it."""
    rng = np.random.default_rng(seed)
    obs, acts = [], []
    for _ in range(n_episodes):
        x, a = np.zeros((length + 1, 2), np.float32), np.zeros((length, 2), np.float32)
        for t in range(length):
            if t % 4 == 0:
                choice = rng.choice([-1.0, 1.0], size=2)
            a[t] = choice
            x[t + 1] = 0.9 * x[t] + 0.3 * a[t]
        obs.append(x)
        acts.append(a)
    return Episodes(obs, acts, [np.zeros(length, np.float32)] * n_episodes, [False] * n_episodes)


SMALL = ts.TwoStageConfig(latent_dim=4, future_length=4, horizon=8, hidden=64, batch_size=16, encoder_embed=16,
                          learning_rate=3e-3)
STEPS = 150


def test_split_is_by_whole_episodes_and_seeded():
    episodes = _clock_episodes([10 + i for i in range(40)])
    train, test = ts.split_episodes(episodes, 0.1, seed=3)
    train_ids = {int(round(o[0, 0] * 100)) for o in train.observations}
    test_ids = {int(round(o[0, 0] * 100)) for o in test.observations}
    assert len(test_ids) == 4 and not train_ids & test_ids and train_ids | test_ids == set(range(40))
    again = ts.split_episodes(episodes, 0.1, seed=3)[1]
    assert [len(a) for a in again.actions] == [len(a) for a in test.actions]
    assert {int(round(o[0, 0] * 100)) for o in ts.split_episodes(episodes, 0.1, seed=4)[1].observations} != test_ids


def test_rows_line_up_with_their_history_and_future():
    cfg = ts.TwoStageConfig(future_length=3, horizon=8)
    sampler = cfg.window_sampler(_clock_episodes([7, 12]), _identity(2), IDENTITY)
    batch = sampler.sample(64, np.random.default_rng(0))
    rows = ts.window_rows(batch, cfg.prior_history, cfg.future_length)
    real = rows["real"]
    assert real.any() and not (real & batch["row_padding"]).any()
    t = torch.round(rows["obs"][..., 1] * 100)
    episode = torch.round(rows["obs"][..., 0] * 100).long()
    history_t = torch.round(rows["history"].reshape(*t.shape, 4, 2)[..., 1] * 100)
    expected = (t[..., None] + torch.arange(-3, 1)).clamp_min(0)  # before the episode: its first row, repeated
    assert torch.equal(history_t[real], expected[real])
    future_t = torch.round(rows["future"][..., 1] * 100)
    n = torch.tensor([7, 12])[episode]
    inside = (t[..., None] + torch.arange(1, 4)) <= n[..., None]
    assert torch.equal(rows["future_valid"][real], inside[real])
    assert torch.equal(future_t[real][inside[real]], (t[..., None] + torch.arange(1, 4))[real][inside[real]])
    assert (t[real] < n[real]).all()  # the last observation has no future: never a row
    assert (~real[t == n[..., None].squeeze(-1)]).all()


def test_gaussian_information_measures_the_spread_of_means_against_the_noise():
    gen = torch.Generator().manual_seed(0)
    mu = math.sqrt(3.0) * torch.randn(20000, 4, generator=gen)
    info = ts.gaussian_information(mu, torch.zeros_like(mu))
    assert info == pytest.approx(4 * 0.5 * math.log(4.0), rel=0.03)
    assert ts.gaussian_information(torch.ones(100, 4), torch.zeros(100, 4)) == pytest.approx(0.0, abs=1e-6)
    assert ts.gaussian_information(mu, torch.full_like(mu, 3.0)) < 0.02  # noise far wider than the means' spread


def test_mixture_with_one_component_is_the_gaussian_and_samples_have_its_shape():
    torch.manual_seed(0)
    mixture = ts.MixturePrior(3, 2, components=1, hidden=16)
    x, z = torch.randn(5, 3), torch.randn(5, 2)
    _, mu, log_std = mixture(x)
    expected = torch.distributions.Normal(mu[:, 0], log_std[:, 0].exp()).log_prob(z).sum(-1)
    assert torch.allclose(mixture.log_prob(x, z), expected, atol=1e-5)
    assert mixture.sample(x, 8, torch.Generator().manual_seed(1)).shape == (5, 8, 2)


def test_mixture_fits_two_modes_a_gaussian_cannot():
    torch.manual_seed(0)
    mixture = ts.MixturePrior(1, 1, components=4, hidden=32)
    optimizer = torch.optim.Adam(mixture.parameters(), lr=1e-2)
    for _ in range(200):
        z = torch.randint(0, 2, (128, 1)).float() * 4 - 2 + 0.1 * torch.randn(128, 1)
        loss = -mixture.log_prob(torch.ones(128, 1), z).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    best_gaussian = 0.5 * math.log(2 * math.pi * math.e * 4.01)  # 2.11 nats: the moment-matched Gaussian
    assert float(loss.detach()) < best_gaussian - 1.5  # two sharp modes: about -0.2 nats
    draws = mixture.sample(torch.ones(1, 1), 2000, torch.Generator().manual_seed(0))
    assert 0.4 < float((draws > 0).float().mean()) < 0.6 and float((draws.abs() < 1).float().mean()) < 0.05


def test_gates_apply_their_thresholds():
    assert ts.gate1({"gaussian_information": 3.0, "kl_prior": 2.0})["passed"]
    assert not ts.gate1({"gaussian_information": 2.9, "kl_prior": 0.5})["passed"]
    assert not ts.gate1({"gaussian_information": 9.0, "kl_prior": 2.1})["passed"]
    ok = {"mse_regression": 1.0, "mse_mixture_mean_z": 1.0, "mse_mixture_best_by_likelihood": 0.8}
    assert ts.gate2(ok)["passed"]
    assert not ts.gate2({**ok, "mse_mixture_mean_z": 1.01})["passed"]
    assert not ts.gate2({**ok, "mse_mixture_best_by_likelihood": 0.81})["passed"]


@pytest.fixture(scope="module")
def trained():
    """A stage-1 VAE and a regression trained briefly on switching episodes, and held-out windows."""
    torch.manual_seed(0)
    train, test = ts.split_episodes(_switching_episodes(30, 40, seed=0), 0.2, seed=0)
    train_sampler = SMALL.window_sampler(train, _identity(2), _identity(2))
    batches = ts.fixed_batches(SMALL.window_sampler(test, _identity(2), _identity(2)), 64, seed=1)
    vae = ts.FutureVAE(2, 2, SMALL)
    curve = ts.train_vae(vae, train_sampler, STEPS, seed=0, log_every=50)
    regression = ts.HistoryRegression(8, 2, SMALL.future_length, SMALL.hidden)
    ts.train_regression(regression, train_sampler, STEPS, seed=0, config=SMALL)
    return vae, regression, train_sampler, batches, curve


def test_stage1_latent_carries_what_the_history_cannot_predict(trained):
    vae, regression, _, batches, curve = trained
    metrics = ts.evaluate_vae(vae, batches)
    assert curve[-1]["loss"] < curve[0]["loss"]
    assert metrics["gaussian_information"] > 1.5
    assert metrics["kl_prior"] > 1.0  # the actions' choice is new to the history prior, and z pays for it
    assert metrics["mse_encoder_mean"] < 0.5 * ts.evaluate_regression(regression, batches, SMALL)
    assert metrics["mse_encoder_mean"] < 0.5 * metrics["mse_prior_mean"]


def test_stage2_diagnostics_order_their_choices(trained):
    vae, regression, train_sampler, batches, _ = trained
    mixture = ts.MixturePrior(8, SMALL.latent_dim, 4, SMALL.hidden)
    curve = ts.train_mixture(mixture, vae, train_sampler, 60, seed=0, log_every=20)
    assert curve[-1]["nll_z"] < curve[0]["nll_z"]
    assert not any(p.requires_grad for p in vae.parameters())  # the codes stay frozen
    m = ts.evaluate_stage2(vae, mixture, regression, batches, samples=8)
    assert m["mse_mixture_best_by_mse"] <= m["mse_mixture_best_by_likelihood"] + 1e-9
    assert m["mse_mixture_best_by_mse"] < m["mse_mixture_single"]
    assert m["mse_encoder_mean"] == pytest.approx(ts.evaluate_vae(vae, batches)["mse_encoder_mean"], rel=1e-5)


def test_a_kl_target_raises_the_weight_only_while_the_kl_exceeds_it():
    episodes = _switching_episodes(6, 30, seed=1)
    sampler = SMALL.window_sampler(episodes, _identity(2), _identity(2))
    for target, rises in ((0.0, True), (1e6, False)):
        torch.manual_seed(0)
        vae = ts.FutureVAE(2, 2, replace(SMALL, beta=1.0, kl_target=target, kl_target_rate=0.1))
        curve = ts.train_vae(vae, sampler, 20, seed=0, log_every=20)
        assert (float(vae.log_kl_weight.exp()) > 1.5) == rises
        assert float(vae.log_kl_weight.exp()) >= 1.0 and curve[-1]["kl_weight"] >= 1.0
    vae.eval()
    before = float(vae.log_kl_weight)
    vae.loss(sampler.sample(4, np.random.default_rng(0)))
    assert float(vae.log_kl_weight) == before  # evaluation never moves it
