"""FutureDD's parts: KL, guidance, schedule, in-painting, windows and presets."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scripts_module import load_script
from torch.distributions import Normal, kl_divergence

from conftest import HOPPER_FULL_DIM
from futuredd_agent import PRESETS, VARIANTS, make_config
from futuredd_agent.config import FUTURE_OFFSET, LATENT_CLIP, FutureDDConfig
from futuredd_agent.data import (
    OBS_NORMALIZERS,
    CDFNormalizer,
    Episodes,
    LimitsNormalizer,
    WindowSampler,
    normalizer_from_dict,
)
from futuredd_agent.diffusion import GaussianDiffusion, cosine_beta_schedule, guided_epsilon
from futuredd_agent.model import FutureDDModel, first_row_on_padding
from futuredd_agent.nets.future import gaussian_kl
from futuredd_agent.samplers import DDIM, DDPM, WarmStart
from pomdp_envs.cli import parse_overrides

BENCH_AGENT = load_script("scripts/bench_agent.py")



def test_gaussian_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mu_q, ls_q, mu_p, ls_p = (torch.randn(50, 8, generator=g) for _ in range(4))
    expected = kl_divergence(Normal(mu_q, ls_q.exp()), Normal(mu_p, ls_p.exp())).sum(-1)
    torch.testing.assert_close(gaussian_kl(mu_q, ls_q, mu_p, ls_p).sum(-1), expected)
    standard = kl_divergence(Normal(mu_q, ls_q.exp()), Normal(torch.zeros(8), torch.ones(8)))
    torch.testing.assert_close(gaussian_kl(mu_q, ls_q), standard)  # per dim, for free bits


def test_guidance_follows_eq_2_and_steers_towards_the_condition():
    cond, uncond = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0])
    torch.testing.assert_close(guided_epsilon(cond, uncond, 0.0), uncond)
    torch.testing.assert_close(guided_epsilon(cond, uncond, 1.0), cond)
    guided = guided_epsilon(cond, uncond, 1.2)
    torch.testing.assert_close(guided, uncond + 1.2 * (cond - uncond))
    # Past the conditional estimate, away from the unconditional one (Algorithm 1 line 12 would go the other way).
    assert torch.all((guided - cond) * (cond - uncond) > 0)


@pytest.mark.parametrize("steps", [20, 200])
def test_cosine_schedule(steps):
    betas = cosine_beta_schedule(steps)
    assert betas.shape == (steps,) and np.all(betas > 0) and np.all(betas <= 0.999)
    alphas_cumprod = np.cumprod(1 - betas)
    assert np.all(np.diff(alphas_cumprod) < 0)
    s = 0.008
    f = np.cos((np.arange(1, steps + 1) / steps + s) / (1 + s) * np.pi / 2) ** 2 / np.cos(s / (1 + s) * np.pi / 2) ** 2
    unclipped = betas < 0.999
    np.testing.assert_allclose(alphas_cumprod[unclipped], f[unclipped], rtol=1e-6, atol=1e-9)
    diffusion = GaussianDiffusion(steps)
    np.testing.assert_allclose(diffusion.sqrt_alphas_cumprod.numpy() ** 2, alphas_cumprod, rtol=1e-5)
    np.testing.assert_allclose(diffusion.sqrt_one_minus_alphas_cumprod.numpy() ** 2, 1 - alphas_cumprod, rtol=1e-5,
                               atol=1e-7)


def _draw(seed=0):
    g = torch.Generator().manual_seed(seed)
    return lambda shape: torch.randn(shape, generator=g)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim", "warm"])
def test_inpainting_keeps_the_history_rows_exactly(sampler):
    diffusion = GaussianDiffusion(10)
    g = torch.Generator().manual_seed(0)
    known = torch.randn(3, 8, 5, generator=g)
    rows = (torch.arange(8)[None] < torch.tensor([1, 3, 4])[:, None])[..., None]
    seen = []

    def denoise(x, k):
        seen.append(x.clone())
        return torch.sin(x * 3 + k[:, None, None])  # any function: the check is on in-painting

    def inpaint(x):
        return torch.where(rows, known, x)

    if sampler == "ddpm":
        out = diffusion.ddpm(denoise, None, 10, inpaint, lambda x: x, 0.5, _draw(), known.shape)
    elif sampler == "ddim":
        out = diffusion.ddim(denoise, known.shape, 4, inpaint, lambda x: x, 0.5, _draw())
    else:
        out = diffusion.ddpm(denoise, torch.randn(known.shape, generator=g), 3, inpaint, lambda x: x, 0.5, _draw())
    assert len(seen) == {"ddpm": 10, "ddim": 4, "warm": 3}[sampler]
    for x in [*seen, out]:
        assert torch.equal(torch.where(rows, x, 0), torch.where(rows, known, 0))
    assert not torch.equal(torch.where(rows, 0, out), torch.where(rows, 0, known))


def test_a_warm_start_re_noises_the_guess_to_step_k_and_denoises_in_k_steps():
    diffusion = GaussianDiffusion(20)
    guess = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(3))
    seen = []

    def oracle(x, k):  # the noise that separates x from the guess: x_0 is predicted as the guess at every step
        seen.append((int(k[0]), x.clone()))
        return (x - diffusion._at(diffusion.sqrt_alphas_cumprod, k) * guess) / diffusion._at(
            diffusion.sqrt_one_minus_alphas_cumprod, k)

    out = diffusion.ddpm(oracle, guess, 4, lambda x: x, lambda x: x, 0.5, _draw(7))
    assert [k for k, _ in seen] == [3, 2, 1, 0]
    expected_start = diffusion.q_sample(guess, torch.full((2,), 3), 0.5 * _draw(7)(guess.shape))
    torch.testing.assert_close(seen[0][1], expected_start)
    torch.testing.assert_close(out, guess)
    with pytest.raises(ValueError, match="1 <= steps <= 20"):
        diffusion.ddpm(oracle, guess, 21, lambda x: x, lambda x: x, 0.5, _draw())
    with pytest.raises(ValueError, match="all 20 steps"):
        diffusion.ddpm(oracle, None, 5, lambda x: x, lambda x: x, 0.5, _draw(), guess.shape)


def _recording_draw(seed=0):
    """A standard-normal draw that keeps what it drew, so a test can rebuild each step by hand."""
    g, drawn = torch.Generator().manual_seed(seed), []

    def draw(shape):
        drawn.append(torch.randn(shape, generator=g, dtype=torch.float64).float())
        return drawn[-1]
    return draw, drawn


def _schedule(steps):
    """The textbook quantities, from the betas alone (Ho et al. 2020, eqs. 6-7), in float64."""
    betas = cosine_beta_schedule(steps)
    alpha_bar = np.cumprod(1 - betas)
    return betas, alpha_bar, np.append(1.0, alpha_bar[:-1])


def _eps_model(seen):
    def denoise(x, k):  # depends on x and k, so a step that reads the wrong x or k shows
        seen.append((int(k[0]), x.clone()))
        return 0.3 * x + 0.05 * k[:, None, None] - 0.1
    return denoise


def test_every_ddpm_step_is_the_textbook_posterior_draw():
    steps, temperature = 10, 0.5
    diffusion, (betas, alpha_bar, alpha_bar_prev) = GaussianDiffusion(steps), _schedule(steps)
    seen, (draw, drawn) = [], _recording_draw(1)
    out = diffusion.ddpm(_eps_model(seen), None, steps, lambda x: x, lambda x: x, temperature, draw, (2, 6, 3))
    assert [k for k, _ in seen] == list(reversed(range(steps)))
    torch.testing.assert_close(seen[0][1], temperature * drawn[0])
    assert len(drawn) == steps  # the start, then one draw per step but the last
    for i, (k, x) in enumerate(seen):
        x, eps = x.double(), 0.3 * x.double() + 0.05 * k - 0.1
        x0 = (x - np.sqrt(1 - alpha_bar[k]) * eps) / np.sqrt(alpha_bar[k])
        mean = (np.sqrt(alpha_bar_prev[k]) * betas[k] * x0 + np.sqrt(1 - betas[k]) * (1 - alpha_bar_prev[k]) * x) / (
            1 - alpha_bar[k])
        std = np.sqrt(betas[k] * (1 - alpha_bar_prev[k]) / (1 - alpha_bar[k]))
        expected = mean if k == 0 else mean + temperature * std * drawn[i + 1].double()
        following = out if k == 0 else seen[i + 1][1]
        torch.testing.assert_close(following.double(), expected, rtol=1e-4, atol=1e-5)


def test_ddim_steps_on_its_evenly_spaced_schedule_along_the_predicted_noise():
    steps = 5
    diffusion, (_, alpha_bar, _) = GaussianDiffusion(steps), _schedule(steps)
    seen, (draw, drawn) = [], _recording_draw(2)
    out = diffusion.ddim(_eps_model(seen), (2, 6, 3), 4, lambda x: x, lambda x: x, 1.0, draw)
    assert [k for k, _ in seen] == [4, 3, 1, 0]  # round(linspace(4, 0, 4))
    assert len(drawn) == 1  # eta = 0: only the start is drawn
    for i, (k, x) in enumerate(seen):
        x, eps = x.double(), 0.3 * x.double() + 0.05 * k - 0.1
        x0 = (x - np.sqrt(1 - alpha_bar[k]) * eps) / np.sqrt(alpha_bar[k])
        if i + 1 < len(seen):
            k_next = seen[i + 1][0]
            expected, following = np.sqrt(alpha_bar[k_next]) * x0 + np.sqrt(1 - alpha_bar[k_next]) * eps, seen[i + 1][1]
        else:
            expected, following = x0, out
        torch.testing.assert_close(following.double(), expected, rtol=1e-4, atol=1e-5)


def _labelled_episodes(lengths, obs_dim=3, act_dim=2):
    """Episode i has observations and actions equal to i + 1 (leaks show), except that an
    observation's dim 1 holds its time step + 1 (so windows show where they start)."""

    def observations(i, n):
        obs = np.full((n + 1, obs_dim), i + 1.0, np.float32)
        obs[:, 1] = np.arange(1, n + 2)
        return obs

    return Episodes(
        [observations(i, n) for i, n in enumerate(lengths)],
        [np.full((n, act_dim), i + 1.0, np.float32) for i, n in enumerate(lengths)],
        [np.ones(n, np.float32) for n in lengths],
        [True] * len(lengths),
    )


def _identity_normalizer(dim):
    return LimitsNormalizer(np.full(dim, -1, np.float32), np.ones(dim, np.float32))


def test_windows_never_cross_episodes_and_pad_with_masked_zeros():
    config = make_config("cpu", horizon=8, history=2, future_length=4, start_padding="none")
    lengths = [3, 10, 5]
    sampler = WindowSampler(_labelled_episodes(lengths), config, _identity_normalizer(3), _identity_normalizer(2))
    batch = {k: v.numpy() for k, v in sampler.sample(512, np.random.default_rng(0)).items()}
    labels = batch["obs"][..., 0]
    first = labels[:, :1]
    valid = batch["row_valid"]
    assert np.all((labels == first) | ~valid)  # one episode per window
    assert np.all(labels[~valid] == 0) and np.all(batch["actions"][~batch["action_valid"]] == 0)
    n = np.array(lengths)[first[:, 0].astype(int) - 1]
    t0 = batch["obs"][:, 0, 1] - 1
    assert np.all(t0 <= n - config.history)  # the current row has an action and a next observation
    assert np.array_equal(valid.sum(1), np.minimum(config.horizon, n + 1 - t0))
    times = batch["obs"][..., 1]
    assert np.all((times == t0[:, None] + 1 + np.arange(config.horizon)) | ~valid)  # consecutive steps
    # The future stream: steps t0+u .. t0+H-1+u+L-1 of the same episode, zeros past its end.
    stream = batch["stream_obs"][..., 1]
    steps = t0[:, None] + FUTURE_OFFSET + np.arange(config.horizon + config.future_length - 1)
    obs_valid, action_valid = batch["stream_obs_valid"], batch["stream_action_valid"]
    assert np.array_equal(obs_valid, steps <= n[:, None]) and np.array_equal(action_valid, steps < n[:, None])
    assert np.all((stream == steps + 1) | ~obs_valid) and np.all(stream[~obs_valid] == 0)
    assert np.all((batch["stream_obs"][..., 0] == first) | ~obs_valid)
    assert np.all(batch["stream_actions"][~action_valid] == 0)
    assert np.all((batch["stream_actions"][..., 0] == first) | ~action_valid)


def test_padded_rows_and_future_tokens_do_not_change_any_loss():
    config = make_config("cpu", horizon=8, history=2, future_length=4, encoder_dropout=0.0, start_padding="none")
    sampler = WindowSampler(_labelled_episodes([3, 4]), config, _identity_normalizer(3), _identity_normalizer(2))
    batch = sampler.sample(16, np.random.default_rng(1))
    assert not batch["row_valid"].all() and not batch["stream_obs_valid"].all()
    model = FutureDDModel(3, 2, config)
    poisoned = dict(batch)
    poisoned["obs"] = torch.where(batch["row_valid"][..., None], batch["obs"], torch.full_like(batch["obs"], 1e3))
    poisoned["actions"] = torch.where(batch["action_valid"][..., None], batch["actions"], 1e3)
    poisoned["stream_obs"] = torch.where(batch["stream_obs_valid"][..., None], batch["stream_obs"], -1e3)
    poisoned["stream_actions"] = torch.where(batch["stream_action_valid"][..., None], batch["stream_actions"], 1e3)
    clean, dirty = _losses(model, batch), _losses(model, poisoned)
    for name in ("kl_standard", "kl_prior", "diffusion", "inverse"):
        assert dirty[name] == pytest.approx(clean[name], rel=1e-6), name
    # The poison reaches the model: a valid row changed moves the losses.
    moved = dict(batch)
    moved["obs"] = batch["obs"] + 0.5 * batch["row_valid"][..., None]
    assert _losses(model, moved)["diffusion"] != pytest.approx(clean["diffusion"], rel=1e-6)


def test_start_padding_windows_begin_before_the_episode_and_repeat_its_first_row():
    config = make_config("cpu", horizon=8, history=3, future_length=4, start_padding="first")
    lengths = [1, 6]
    sampler = WindowSampler(_labelled_episodes(lengths), config, _identity_normalizer(3), _identity_normalizer(2))
    assert len(sampler) == 1 + 6  # every step with an action is a current row, the first ones included
    batch = {k: v.numpy() for k, v in sampler.sample(512, np.random.default_rng(0)).items()}
    padding, times = batch["row_padding"], batch["obs"][..., 1]
    pads = padding.sum(1)
    assert set(pads.tolist()) == {0, 1, 2}  # up to history-1 rows before the episode
    assert np.all(padding == (np.arange(config.horizon) < pads[:, None]))
    assert np.all(batch["row_valid"][padding])  # planning in-paints them: they are known rows
    assert np.all(times[padding] == 1) and not batch["action_valid"][padding].any()  # the first row, no action
    t_current = times[:, config.history - 1] - 1  # the current row's time step; t0 = -pads where padded
    assert np.all((t_current == config.history - 1 - pads)[pads > 0])
    assert np.all(batch["stream_obs"][~batch["stream_obs_valid"]] == 0)


def test_padding_rows_take_the_first_rows_z_and_stay_out_of_the_latent_losses():
    config = make_config("cpu", horizon=8, history=3, future_length=4, encoder_dropout=0.0, start_padding="first")
    sampler = WindowSampler(_labelled_episodes([2, 5]), config, _identity_normalizer(3), _identity_normalizer(2))
    batch = sampler.sample(32, np.random.default_rng(2))
    padding = batch["row_padding"]
    assert padding.any() and not padding.all()
    hand = torch.tensor([[True, True, False, False], [False, False, False, False], [True, False, False, False]])
    values = torch.arange(12, dtype=torch.float32).reshape(3, 4, 1)
    assert first_row_on_padding(values, hand)[..., 0].tolist() == [[2, 2, 2, 3], [4, 5, 6, 7], [9, 9, 10, 11]]
    model = FutureDDModel(3, 2, config)
    seen = []  # what the denoiser gets: its history rows are in-painted, so padding rows must equal the first row
    forward = model.unet.forward
    model.unet.forward = lambda x, *args: seen.append(x.detach()) or forward(x, *args)
    clean = _losses(model, batch)
    x, first = seen[0], padding.sum(1)
    for window in np.flatnonzero(padding.any(1).numpy()):
        rows = x[window, : int(first[window]) + 1]
        assert torch.equal(rows, rows[-1:].expand_as(rows)), window  # o and z alike
    poisoned = dict(batch)  # a padding row's own future band reaches before the episode: it must not matter
    poisoned["stream_obs"] = torch.where(batch["stream_obs_valid"][..., None], batch["stream_obs"], -1e3)
    dirty = _losses(model, poisoned)
    for name in ("kl_standard", "kl_prior", "diffusion", "inverse"):
        assert dirty[name] == pytest.approx(clean[name], rel=1e-6), name


def _losses(model, batch):
    torch.manual_seed(0)
    return model.loss(batch)[1]


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_preset_and_variant_builds_with_the_right_shapes(preset, variant):
    config = make_config(preset, variant)
    model = FutureDDModel(9, 3, config)
    assert model.state_dim == 9 + config.latent_dim
    assert hasattr(model, "encoder") == (variant != "dd")
    x = torch.zeros(2, config.horizon, model.state_dim)
    eps = model.unet(x, torch.tensor([0, 1]), torch.zeros(2, 1), torch.ones(2))
    assert eps.shape == x.shape


def test_one_paper_training_step(hopper_random_episodes):
    config = make_config("paper", batch_size=2)
    episodes = Episodes([e["observations"].astype(np.float32) for e in hopper_random_episodes],
                        [e["actions"].astype(np.float32) for e in hopper_random_episodes],
                        [e["rewards"].astype(np.float32) for e in hopper_random_episodes],
                        [bool(e["terminations"][-1]) for e in hopper_random_episodes])
    sampler = WindowSampler(episodes, config, LimitsNormalizer.fit(np.concatenate(episodes.observations)),
                            _identity_normalizer(3))
    model = FutureDDModel(HOPPER_FULL_DIM, 3, config)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    before = [p.detach().clone() for p in model.unet.parameters()]
    loss, logs = model.loss(sampler.sample(config.batch_size, np.random.default_rng(0)))
    loss.backward()
    optimizer.step()
    assert np.isfinite(loss.item()) and {"diffusion", "inverse", "kl_prior", "kl_standard"} <= logs.keys()
    assert any(not torch.equal(a, b) for a, b in zip(before, model.unet.parameters(), strict=True))
    grads = [p.grad for p in model.encoder.parameters() if p.requires_grad]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0  # the encoder learns


def test_planned_trajectories_stay_in_the_clipped_range():
    """DDPM's last steps amplify x_0 errors ~30x (betas clipped at 0.999): unclipped latents blew up."""
    config = make_config("cpu", horizon=8, history=2)
    model = FutureDDModel(3, 2, config).eval()
    history = torch.zeros(4, config.history, model.state_dim)
    _, x0 = model.plan(history, torch.tensor([1, 2, 2, 1]), 0.9, 1.2, _draw(), DDPM(config.diffusion_steps))
    planned = x0[:, config.history:]
    assert planned[..., :3].abs().max() <= 1.0 + 1e-4
    assert planned[..., 3:].abs().max() <= LATENT_CLIP + 1e-4


def test_a_warm_start_seeds_each_env_with_its_last_plan_shifted_only_where_asked(monkeypatch):
    config = make_config("cpu", horizon=4, history=2)
    model = FutureDDModel(3, 2, config).eval()
    previous = torch.arange(4.0)[None, :, None].expand(2, 4, model.state_dim).clone()  # row r holds r
    starts = []

    def capture(denoise, start, *args):
        starts.append(start)
        return start

    monkeypatch.setattr(model.diffusion, "ddpm", capture)
    model.plan(previous[:, :2], torch.tensor([2, 2]), 0.9, 1.2, _draw(), WarmStart(2, DDIM(2)), previous,
               torch.tensor([True, False]))
    assert starts[0][0, :, 0].tolist() == [1.0, 2.0, 3.0, 3.0]  # one row on, the last row repeated
    assert starts[0][1, :, 0].tolist() == [0.0, 1.0, 2.0, 3.0]  # its window has not moved: as it was


def test_preset_differences_list_every_field_where_cpu_departs_from_paper():
    from futuredd_agent.config import preset_differences

    differences = {name: (paper, cpu) for name, paper, cpu in preset_differences()}
    for name in ("horizon", "diffusion_steps"):
        assert differences[name] == (getattr(make_config("paper"), name), getattr(make_config("cpu"), name))
    assert differences["horizon"][0] > differences["horizon"][1]
    assert "guidance_weight" not in differences  # the same in both
    for name, (paper, cpu) in differences.items():
        assert make_config("paper").to_dict()[name] == paper and make_config("cpu").to_dict()[name] == cpu


def test_the_readme_lists_how_cpu_departs_from_paper_as_the_presets_say():
    from futuredd_agent.config import preset_differences_table

    page = (Path(__file__).resolve().parent.parent / "docs" / "agent.md").read_text()
    assert preset_differences_table() in page, "docs/agent.md is stale: paste `python -m futuredd_agent`"
    printed = subprocess.run([sys.executable, "-W", "error", "-m", "futuredd_agent"], capture_output=True, text=True,
                             check=True)
    assert printed.stdout.strip() == preset_differences_table() and not printed.stderr


def _flipped_angle_data(n=4000, seed=0):
    """Two dims: a plain normal, and an angle near 0 with a tenth of its rows flipped near pi (HalfCheetah)."""
    rng = np.random.default_rng(seed)
    angle = np.where(rng.random(n) < 0.1, rng.normal(np.pi, 0.1, n), rng.normal(0.0, 0.1, n))
    return np.c_[rng.normal(size=n), angle].astype(np.float32)


def test_the_cdf_normalizer_spreads_what_a_rare_tail_squeezes_under_the_limits_one():
    data = _flipped_angle_data()
    upright = data[np.abs(data[:, 1]) < 1]
    spread = {kind: np.ptp(np.percentile(cls.fit(data).normalize(upright)[:, 1], [5, 95]))
              for kind, cls in OBS_NORMALIZERS.items()}
    assert spread["limits"] < 0.2  # the middle 90% of the upright rows in a tenth of [-1, 1]
    assert spread["cdf"] > 1.5  # in about 90% of its width of 2, as their share
    y = CDFNormalizer.fit(data).normalize(data)
    assert y.min() == -1 and y.max() == 1
    assert np.percentile(y, [25, 75], axis=0) == pytest.approx(np.array([[-0.5, -0.5], [0.5, 0.5]]), abs=0.01)


def test_the_cdf_normalizer_is_monotone_inverts_and_clips_outside_the_data():
    data = _flipped_angle_data()
    normalizer = CDFNormalizer.fit(data)
    grid = np.linspace(-6, 6, 2001, dtype=np.float32)[:, None].repeat(2, axis=1)
    y = normalizer.normalize(grid)
    assert (np.diff(y, axis=0) >= 0).all() and (np.abs(y) <= 1).all()
    assert y[0].tolist() == [-1, -1] and y[-1].tolist() == [1, 1]  # outside the data: clipped
    assert normalizer.unnormalize(normalizer.normalize(data)) == pytest.approx(data, abs=1e-4)
    as_tensor = normalizer.normalize(torch.as_tensor(data[:5]))
    assert isinstance(as_tensor, torch.Tensor) and np.allclose(as_tensor.numpy(), normalizer.normalize(data[:5]))
    with pytest.raises(ValueError, match="expected 2 dims"):
        normalizer.normalize(data[:, :1])


def test_the_cdf_normalizer_keeps_point_masses_and_constant_dims_apart():
    """A constant dim maps to 0 and back; a dim of three values to three distinct levels, in order."""
    rng = np.random.default_rng(0)
    data = np.c_[np.full(300, 2.5), rng.integers(0, 3, 300)].astype(np.float32)
    normalizer = CDFNormalizer.fit(data)
    y = normalizer.normalize(data)
    assert (y[:, 0] == 0).all() and normalizer.unnormalize(y)[:, 0].tolist() == [2.5] * 300
    levels = [float(y[data[:, 1] == v, 1][0]) for v in (0, 1, 2)]
    assert levels == sorted(levels) and len(set(levels)) == 3
    assert normalizer.unnormalize(y) == pytest.approx(data)


def test_saved_normalizers_come_back_of_their_kind_and_a_mismatch_or_bad_one_is_refused():
    data = _flipped_angle_data(500)
    for kind, cls in OBS_NORMALIZERS.items():
        back = normalizer_from_dict(json.loads(json.dumps(cls.fit(data).to_dict())), kind, data.shape[1])
        assert isinstance(back, cls) and np.array_equal(back.normalize(data), cls.fit(data).normalize(data))
    old = {"low": [0.0, 0.0], "high": [1.0, 1.0]}  # saved before normalizers had a kind
    assert isinstance(normalizer_from_dict(old, "limits", 2), LimitsNormalizer)
    with pytest.raises(ValueError, match="'limits' where the config's obs_normalization is 'cdf'"):
        normalizer_from_dict(old, "cdf", 2)
    bad = {**CDFNormalizer.fit(data).to_dict(), "probs": [[0.5], [0.5]]}
    with pytest.raises(ValueError, match="equally long"):
        normalizer_from_dict(bad, "cdf", data.shape[1])
    with pytest.raises(ValueError, match="covers 2 dims; the observation space has 3"):
        normalizer_from_dict(old, "limits", 3)
    for broken in ({**old, "low": [0.0, float("nan")]}, {**old, "high": [1.0]}):
        with pytest.raises(ValueError, match="finite low and high lists of one length"):
            normalizer_from_dict(broken, "limits", 2)
    cdf = CDFNormalizer.fit(data).to_dict()
    with pytest.raises(ValueError, match="must be finite"):
        normalizer_from_dict({**cdf, "values": [[float("nan"), *cdf["values"][0][1:]], *cdf["values"][1:]]}, "cdf",
                             data.shape[1])
    with pytest.raises(ValueError, match="a JSON object"):
        normalizer_from_dict([], "limits", 2)


def test_obs_normalization_is_checked_and_both_presets_use_decision_diffusers_cdf():
    assert make_config("paper").obs_normalization == "cdf" and make_config("cpu").obs_normalization == "cdf"
    assert FutureDDConfig().obs_normalization == "limits"  # what a config saved before the field meant
    with pytest.raises(ValueError, match="obs_normalization must be one of"):
        make_config("cpu", obs_normalization="gauss")


def test_the_full_skip_is_off_in_the_paper_preset_and_saved_with_the_config():
    assert not make_config("paper").unet_full_skip
    config = make_config("cpu", unet_full_skip=True)
    assert FutureDDConfig.from_dict(json.loads(json.dumps(config.to_dict()))).unet_full_skip
    model = FutureDDModel(9, 3, config)
    assert model.unet.full_skip
    x = torch.zeros(2, config.horizon, model.state_dim)
    assert model.unet(x, torch.tensor([0, 1]), torch.zeros(2, 1), torch.ones(2)).shape == x.shape


def test_the_speed_benchmark_times_agents_with_its_config_overrides(tmp_path):
    """`bench_agent.py --config` is how a field's speed cost is measured: both timed agents carry it."""
    skip, _ = BENCH_AGENT._agents("cpu", None, {"unet_full_skip": True})
    plain, _ = BENCH_AGENT._agents("cpu", None, {"unet_full_skip": False})
    assert all(agent.config.unet_full_skip for agent in skip.values())
    assert not any(agent.config.unet_full_skip for agent in plain.values())
    weights = {name: sum(p.numel() for p in agents["dd"].model.parameters())
               for name, agents in (("skip", skip), ("plain", plain))}
    assert weights["skip"] > weights["plain"]
    assert BENCH_AGENT._label({"preset": "cpu", "overrides": {"unet_full_skip": True}}) == "cpu[unet_full_skip=True]"
    with pytest.raises(ValueError, match="unknown FutureDD config keys"):  # before any timing
        BENCH_AGENT.main(["--presets", "cpu", "--config", "unet_fullskip=true", "--out", str(tmp_path / "b.json")])
    assert not (tmp_path / "b.json").exists()


def test_the_speed_benchmark_records_each_training_round_so_load_noise_is_visible(tmp_path, capsys):
    """`--rounds`: the overall ratio is a time-weighted mean of the rounds' own, so it lies within their range."""
    agents, episodes = BENCH_AGENT._agents("cpu", None)
    result = BENCH_AGENT.bench_training(agents, episodes, steps_per_round=1, rounds=3)
    assert (result["training_rounds"], result["steps_per_round"], len(result["round_ratios"])) == (3, 1, 3)
    assert result["futuredd_over_dd"] == pytest.approx(result["futuredd_steps_per_s"] / result["dd_steps_per_s"])
    assert min(result["round_ratios"]) - 1e-9 <= result["futuredd_over_dd"] <= max(result["round_ratios"]) + 1e-9
    assert "rounds" in BENCH_AGENT._ratio_range({**result, "futuredd_over_dd": 1.0})
    with pytest.raises(SystemExit) as stop:
        BENCH_AGENT.main(["--presets", "cpu", "--rounds", "0", "--out", str(tmp_path / "b.json")])
    assert stop.value.code == 2 and "error: --rounds and --steps-per-round must be >= 1, got 0 and 10" in (
        capsys.readouterr().err)
    assert not (tmp_path / "b.json").exists()


@pytest.mark.parametrize("overrides, message", [
    ({"beta": "abc"}, "beta must be a float, not 'abc'"),
    ({"history": 2.5}, "history must be an int, not 2.5"),
    ({"history": True}, "history must be an int, not True"),
    ({"unet_full_skip": "no"}, "unet_full_skip must be a bool"),
    ({"unet_mults": ()}, "non-empty tuple of positive ints"),
    ({"ema_every": 0}, "got ema_every=0"),
    ({"encoder_heads": 0}, "got encoder_heads=0"),
    ({"diffusion_steps": 1}, "diffusion_steps >= 2"),
    ({"learning_rate": -1.0}, "learning_rate > 0"),
    ({"sampling_steps": 0}, "1 <= sampling_steps <= diffusion_steps"),
    ({"sampler": "ddpm", "sampling_steps": 3}, "DDPM samples all 20 steps"),
    ({"ema_decay": 1.5}, "0 <= ema_decay <= 1"),
    ({"beta": float("nan")}, "need finite numbers: beta"),
    ({"learning_rate": float("inf")}, "need finite numbers: learning_rate"),
    ({"grad_clip": 0.5}, "unknown FutureDD config keys ['grad_clip']"),
])
def test_a_bad_config_is_refused_at_construction_saying_what_was_expected(overrides, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_config("cpu", **overrides)


def test_a_variants_own_field_cannot_be_overridden_and_lists_parse_from_text():
    with pytest.raises(ValueError, match=r"variant 'dd' fixes \{'latent_dim': 0\}"):
        make_config("cpu", "dd", latent_dim=8)  # trained and saved, it would not load: load applies the variant
    with pytest.raises(ValueError, match="study mechanisms, in futuredd_agent.experimental"):
        make_config("cpu", prior_refit_steps=5)
    overrides = parse_overrides("unet_mults=[1,2],beta=0.05,sampler=ddim")
    assert overrides == {"unet_mults": [1, 2], "beta": 0.05, "sampler": "ddim"}
    config = make_config("cpu", **overrides)
    assert config.unet_mults == (1, 2) and config == make_config("cpu", unet_mults=(1, 2), beta=0.05,
                                                                 sampler="ddim")  # a list is a tuple
