"""Real-time chunking's guided DDIM sampler (Black et al. 2025): weights, exactness at zero weight, the
prefix it enforces, one compilation for every delay."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import as_pretrained

from pointvla_jax.action_sampling import RealtimeChunking, realtime_chunk_sampler, sample_action_chunk
from pointvla_jax.core.diffusion import (
    dexvla_scheduler,
    guidance_weight,
    prefix_weights,
    realtime_chunking_loop,
    sample_loop,
)
from pointvla_jax.models.scaledp import init_scaledp


def paper_weights(horizon, delay, execute_horizon, schedule):
    """numpy transcription of the paper's eq. 5 (and its exp variant), loop by loop."""
    out = np.zeros(horizon)
    for i in range(horizon):
        if i < delay:
            w = 1.0
        elif i < horizon - execute_horizon:
            c = (horizon - execute_horizon - i) / (horizon - execute_horizon - delay + 1)
            w = c * np.expm1(c) / (np.e - 1) if schedule == "exp" else c
        else:
            w = 0.0
        out[i] = w
    return out


@pytest.mark.parametrize("schedule", ["exp", "linear"])
@pytest.mark.parametrize("delay,execute_horizon", [(0, 10), (0, 4), (2, 4), (3, 5), (4, 4), (1, 1)])
def test_prefix_weights_follow_the_paper(schedule, delay, execute_horizon):
    ours = np.asarray(prefix_weights(10, delay, execute_horizon, schedule))
    np.testing.assert_allclose(ours, paper_weights(10, delay, execute_horizon, schedule), rtol=1e-6, atol=1e-7)
    assert np.all(ours[:delay] == 1) and np.all(ours[10 - execute_horizon :] == 0)
    with pytest.raises(ValueError, match="unknown prefix-weight schedule"):
        prefix_weights(10, 1, 2, "cosine")


def test_guidance_weight_is_the_papers_at_the_flow_time_of_each_step():
    alpha = np.asarray([0.02, 0.5, 0.98, 0.9999], np.float32).astype(np.float64)  # float32 values
    tau = np.sqrt(alpha) / (np.sqrt(alpha) + np.sqrt(1 - alpha))
    paper = (1 - tau) / tau * (tau**2 + (1 - tau) ** 2) / (1 - tau) ** 2
    np.testing.assert_allclose(np.asarray(guidance_weight(alpha.astype(np.float32), 1e9)), paper, rtol=1e-5)
    np.testing.assert_allclose(
        np.asarray(guidance_weight(alpha.astype(np.float32), 5.0)), np.minimum(paper, 5.0), rtol=1e-5
    )


@pytest.fixture(scope="module", params=["epsilon", "sample"])
def expert(request, tiny_config):
    config = dataclasses.replace(tiny_config, prediction_type=request.param)
    params = as_pretrained(init_scaledp(config, jax.random.PRNGKey(0)), jax.random.PRNGKey(1), scale=0.05)
    rng = np.random.default_rng(3)
    cond = rng.normal(size=(2, config.cond_dim)).astype(np.float32)
    state = rng.normal(size=(2, config.state_dim)).astype(np.float32)
    noise = rng.normal(size=(2, config.horizon, config.action_dim)).astype(np.float32)
    previous = rng.uniform(-0.8, 0.8, size=(2, config.horizon, config.action_dim)).astype(np.float32)
    return config, params, cond, state, noise, previous


def test_zero_weights_equal_the_plain_sampler(expert):
    """d = 0 with s = H makes every weight 0: the guided loop is then today's sampler. The previous actions have
    no effect, bit for bit; against the plain loop (another XLA program, whose fusions may round differently)
    the chunk agrees to float32 rounding, where β = 1e6 would move it by far more had any weight leaked."""
    config, params, cond, state, noise, previous = expert
    key = jax.random.PRNGKey(7)

    def guided(previous_actions):
        realtime = RealtimeChunking(previous_actions, 0, config.horizon, 1e6)
        return np.asarray(sample_action_chunk(config, params, key, cond, state, initial_noise=noise,
                                              realtime=realtime))

    plain = np.asarray(sample_action_chunk(config, params, key, cond, state, initial_noise=noise))
    np.testing.assert_array_equal(guided(previous), guided(-previous))
    np.testing.assert_allclose(guided(previous), plain, rtol=0, atol=2e-6)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_full_weight_prefix_matches_the_previous_actions_under_a_gaussian_denoiser(prediction_type):
    """Weights 1 over the first d rows (d = H − s: no ramp), β above every step's λ: the sampled prefix equals
    the given actions within 1e-4. The denoiser is the exact one of N(0, I) data (x̂₀ = √ᾱ·x_t), the prior the
    ΠGDM weight λ = 1/√(ᾱ(1−ᾱ)) is derived for, so each guided step puts x̂₀'s prefix on the target; the rows
    of weight 0 come out as the unguided sampler's (the denoiser is elementwise)."""
    scheduler = dexvla_scheduler(prediction_type)

    def denoise(x, t, index):
        alpha = scheduler.alpha_prod(t)
        original, epsilon = alpha**0.5 * x, (1 - alpha) ** 0.5 * x
        return {
            "epsilon": epsilon,
            "sample": original,
            "v_prediction": alpha**0.5 * epsilon - (1 - alpha) ** 0.5 * original,
        }[prediction_type]

    rng = np.random.default_rng(5)
    noise = jnp.asarray(rng.normal(size=(2, 10, 3)), jnp.float32)
    previous = jnp.asarray(rng.uniform(-0.8, 0.8, size=(2, 10, 3)), jnp.float32)
    delay, execute_horizon = 4, 6
    weights = prefix_weights(10, delay, execute_horizon, "exp")
    guided = np.asarray(realtime_chunking_loop(scheduler, denoise, noise, previous, weights, 1e3))
    plain = np.asarray(sample_loop(scheduler, denoise, noise))
    np.testing.assert_allclose(guided[:, :delay], np.asarray(previous)[:, :delay], atol=1e-4)
    assert np.abs(plain[:, :delay] - np.asarray(previous)[:, :delay]).max() > 0.1  # not so without guidance
    np.testing.assert_allclose(guided[:, delay:], plain[:, delay:], atol=1e-5)


def test_guidance_pulls_the_experts_prefix_toward_the_previous_actions(expert):
    """The same through the expert (clean-sample prediction): the guided prefix is closer to the given
    actions than the unguided one, and the free tail is not forced onto them. (A random ε-expert is no
    test of this: its ε̂ ≈ 0 makes x̂₀ = x_t/√ᾱ, clipped to ±1 at every step whatever the guidance.)"""
    config, params, cond, state, noise, previous = expert
    if config.prediction_type != "sample":
        pytest.skip("a random epsilon expert saturates the clip (see the docstring)")
    key = jax.random.PRNGKey(7)
    delay = 4
    plain = np.asarray(sample_action_chunk(config, params, key, cond, state, initial_noise=noise))
    guided = np.asarray(
        sample_action_chunk(
            config, params, key, cond, state, initial_noise=noise, realtime=RealtimeChunking(previous, delay, 6, 10.0)
        )
    )
    error, unguided = (np.abs(chunk[:, :delay] - previous[:, :delay]).max() for chunk in (guided, plain))
    assert error < 0.7 * unguided, (error, unguided)
    assert np.all(np.isfinite(guided))
    assert np.abs(guided[:, delay:] - previous[:, delay:]).max() > 0.1


def test_one_compilation_serves_every_delay(expert):
    config, params, cond, state, noise, previous = expert
    sampler = realtime_chunk_sampler(config, dexvla_scheduler(config.prediction_type), 0.0, "exp")
    before = sampler._cache_size()
    for delay in (0, 2, 5):
        sample_action_chunk(
            config,
            params,
            jax.random.PRNGKey(delay),
            cond,
            state,
            initial_noise=noise,
            realtime=RealtimeChunking(previous[:, :5], delay, 5, 5.0),
        )
    assert sampler._cache_size() - before <= 1


def test_bad_guidance_is_refused(expert):
    config, params, cond, state, noise, previous = expert
    cases = [
        (RealtimeChunking(previous, 3, 2), "delay"),
        (RealtimeChunking(previous, 0, 11), "execute_horizon"),
        (RealtimeChunking(previous[:, :3], 1, 5), "previous_actions"),
        (RealtimeChunking(previous[:1], 1, 5), "previous_actions"),
        (RealtimeChunking(previous, 1, 5, schedule="cos"), "schedule"),
        (RealtimeChunking(previous * np.nan, 1, 5), "NaN"),
    ]
    for guidance, field in cases:
        with pytest.raises(ValueError, match=field):
            sample_action_chunk(config, params, jax.random.PRNGKey(0), cond, state, realtime=guidance)
