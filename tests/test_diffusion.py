"""DDIM / DDPM against diffusers' schedulers given the same model outputs and noise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler as TorchDDIM
from diffusers import DDPMScheduler as TorchDDPM

from pointvla_jax.core.diffusion import (
    DDIMScheduler,
    DDPMScheduler,
    check_prediction_type,
    dexvla_scheduler,
    make_betas,
    masked_epsilon_mse,
    sample_loop,
    training_target,
)

SETTINGS = [
    dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon"),
    dict(num_train_timesteps=1000, beta_schedule="linear", clip_sample=False, prediction_type="epsilon"),
    dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="sample"),
    dict(num_train_timesteps=200, beta_schedule="scaled_linear", clip_sample=False, prediction_type="v_prediction"),
]


def fake_model(sample, t):
    """A deterministic stand-in for the network: any function of (x, t) exercises the step math."""
    return (np.tanh(1.7 * sample) * 0.8 + 0.05 * np.cos(0.1 * float(t))).astype(np.float32)


@pytest.mark.parametrize("settings", SETTINGS)
@pytest.mark.parametrize("num_steps", [10, 7])
def test_ddim_trajectory_matches_diffusers(settings, num_steps):
    ours = DDIMScheduler(**settings, set_alpha_to_one=True, num_inference_steps=num_steps)
    theirs = TorchDDIM(**settings, set_alpha_to_one=True, steps_offset=0)
    theirs.set_timesteps(num_steps)
    np.testing.assert_array_equal(ours.timesteps(), theirs.timesteps.numpy())
    if settings["beta_schedule"] == "squaredcos_cap_v2":  # DexVLA's: bit-exact
        np.testing.assert_array_equal(ours.alphas_cumprod, theirs.alphas_cumprod.numpy())
    else:  # torch.linspace's vectorised float32 arithmetic differs from numpy's in the last bit
        np.testing.assert_allclose(ours.alphas_cumprod, theirs.alphas_cumprod.numpy(), rtol=1e-6)
    x_ours = x_theirs = np.random.default_rng(0).normal(size=(3, 10, 14)).astype(np.float32) * 1.5
    step = jax.jit(ours.step)
    for t in theirs.timesteps:
        x_ours = np.asarray(step(jnp.asarray(fake_model(x_ours, t)), jnp.int32(int(t)), jnp.asarray(x_ours)))
        x_theirs = theirs.step(torch.from_numpy(fake_model(x_theirs, t)), t, torch.from_numpy(x_theirs)).prev_sample
        x_theirs = x_theirs.numpy()
        np.testing.assert_allclose(x_ours, x_theirs, rtol=1e-5, atol=1e-6)


def test_ddim_eta_matches_diffusers():
    settings = SETTINGS[0]
    ours = DDIMScheduler(**settings, num_inference_steps=10)
    theirs = TorchDDIM(**settings)
    theirs.set_timesteps(10)
    x = np.random.default_rng(1).normal(size=(2, 5, 3)).astype(np.float32)
    for t in theirs.timesteps:
        noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(int(t)))
        expected = theirs.step(torch.from_numpy(fake_model(x, t)), t, torch.from_numpy(x), eta=0.5,
                               variance_noise=noise).prev_sample.numpy()
        x_next = np.asarray(ours.step(jnp.asarray(fake_model(x, t)), jnp.int32(int(t)), jnp.asarray(x), eta=0.5,
                                      noise=jnp.asarray(noise.numpy())))
        np.testing.assert_allclose(x_next, expected, rtol=1e-5, atol=1e-6)
        x = expected


@pytest.mark.parametrize("settings", SETTINGS[:3])
def test_ddpm_trajectory_matches_diffusers(settings):
    ours = DDPMScheduler(**settings, num_inference_steps=10)
    theirs = TorchDDPM(**settings)
    theirs.set_timesteps(10)
    np.testing.assert_array_equal(ours.timesteps(), theirs.timesteps.numpy())
    x_ours = x_theirs = np.random.default_rng(2).normal(size=(2, 6, 4)).astype(np.float32)
    for t in theirs.timesteps:
        seed = 100 + int(t)
        out_theirs = theirs.step(torch.from_numpy(fake_model(x_theirs, t)), t, torch.from_numpy(x_theirs),
                                 generator=torch.Generator().manual_seed(seed)).prev_sample.numpy()
        # diffusers draws its variance noise with randn_tensor(shape, generator) = torch.randn here.
        noise = torch.randn(x_ours.shape, generator=torch.Generator().manual_seed(seed)).numpy()
        x_ours = np.asarray(ours.step(jnp.asarray(fake_model(x_ours, t)), jnp.int32(int(t)), jnp.asarray(x_ours),
                                      noise=jnp.asarray(noise)))
        x_theirs = out_theirs
        np.testing.assert_allclose(x_ours, x_theirs, rtol=1e-5, atol=1e-5)


def test_add_noise_matches_diffusers_per_sample_timesteps():
    ours, theirs = dexvla_scheduler(), TorchDDIM(**SETTINGS[0])
    rng = np.random.default_rng(3)
    x0, noise = rng.normal(size=(2, 4, 50, 14)).astype(np.float32)
    t = np.array([0, 37, 99, 64], np.int32)
    expected = theirs.add_noise(torch.from_numpy(x0), torch.from_numpy(noise), torch.from_numpy(t).long()).numpy()
    np.testing.assert_allclose(np.asarray(ours.add_noise(x0, noise, t)), expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_training_target_is_what_diffusers_reads_back(prediction_type):
    """The target the network learns is the output from which diffusers' step recovers the true x0 and ε."""
    ours = dexvla_scheduler(prediction_type)
    rng = np.random.default_rng(5)
    x0, noise = rng.uniform(-1, 1, size=(2, 4, 50, 14)).astype(np.float32)
    t = np.array([0, 37, 99, 64], np.int32)
    target = np.asarray(training_target(ours, x0, noise, t))
    expected = {"epsilon": noise, "sample": x0}.get(prediction_type)
    if expected is None:
        expected = TorchDDIM(**{**SETTINGS[0], "prediction_type": prediction_type}).get_velocity(
            torch.from_numpy(x0), torch.from_numpy(noise), torch.from_numpy(t).long()).numpy()
    np.testing.assert_allclose(target, expected, rtol=1e-5, atol=1e-6)
    noisy = np.asarray(ours.add_noise(x0, noise, t))
    original, epsilon = ours._predict_original(jnp.asarray(target), jnp.asarray(noisy), ours.alphas_cumprod[t])
    np.testing.assert_allclose(np.asarray(original), x0, atol=2e-4 if prediction_type != "epsilon" else 0.05)
    check_prediction_type(ours, prediction_type)
    with pytest.raises(ValueError, match="differs from the expert's 'other'"):
        check_prediction_type(ours, "other")


def test_sample_loop_is_one_scan_equal_to_stepping():
    sched = dexvla_scheduler()
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 10, 14))
    denoise = lambda x, t, i: jnp.tanh(x) * (0.5 + 0.01 * i)
    looped = jax.jit(lambda x: sample_loop(sched, denoise, x))(x)
    manual = x
    for i, t in enumerate(sched.timesteps()):
        manual = sched.step(denoise(manual, t, i), jnp.int32(t), manual)
    np.testing.assert_allclose(looped, manual, rtol=1e-6, atol=1e-6)
    stochastic = jax.jit(lambda x, key: sample_loop(DDPMScheduler(num_train_timesteps=100), denoise, x, key))
    a, b = stochastic(x, jax.random.PRNGKey(1)), stochastic(x, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a, b)


def test_masked_loss_matches_dexvla_formula():
    rng = np.random.default_rng(4)
    pred, target = rng.normal(size=(2, 3, 50, 14)).astype(np.float32)
    is_pad = np.zeros((3, 50), bool)
    is_pad[0, 40:] = True
    is_pad[2, 5:] = True
    expected = (torch.nn.functional.mse_loss(torch.from_numpy(pred), torch.from_numpy(target), reduction="none")
                * ~torch.from_numpy(is_pad).unsqueeze(-1)).mean()
    np.testing.assert_allclose(masked_epsilon_mse(pred, target, is_pad), expected.item(), rtol=1e-6)
    with pytest.raises(ValueError, match="loss shapes"):
        masked_epsilon_mse(pred, target, is_pad[:, :10])


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="beta_schedule"):
        make_betas(10, "quadratic")
    with pytest.raises(ValueError, match="prediction_type"):
        DDIMScheduler(prediction_type="noise")
    with pytest.raises(ValueError, match="num_inference_steps"):
        dexvla_scheduler().timesteps(200)
    with pytest.raises(ValueError, match="needs an rng"):
        sample_loop(DDPMScheduler(), lambda x, t, i: x, jnp.zeros((1, 2)))
