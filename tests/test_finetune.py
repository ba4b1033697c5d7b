"""One-GPU fine-tuning on the tiny policy: frozen leaves stored in bfloat16 without optimizer state, LoRA on
the LM (bitwise the base model at step 0, merged export, exact resume) and the recipes of configs/pointvla.py."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from policy_helpers import random_policy, shallow_tiny_config, synthetic_raw_batch

from configs import pointvla as pointvla_config
from pointvla_jax.core.diffusion import masked_epsilon_sse, training_draws, training_target
from pointvla_jax.data import synthetic
from pointvla_jax.models.lora import LORA_A, LORA_B, add_lora, has_lora
from pointvla_jax.models.pointvla import (
    PointVLA,
    labelled_cross_entropy_sum,
    lm_cross_entropy_sum,
    pointvla_loss_terms,
)
from pointvla_jax.models.sampling import expert_scheduler
from pointvla_jax.policy.batches import flatten_images, policy_batch
from pointvla_jax.policy.checkpoint import load_pointvla, read_description
from pointvla_jax.training import sharding
from pointvla_jax.training.checkpoints import Checkpointer
from pointvla_jax.training.export import export_policy
from pointvla_jax.training.initial_state import training_setup
from pointvla_jax.training.optimizer import FROZEN, count_parameters, param_paths
from pointvla_jax.training.parallel import JitPlacement

BATCH, STEPS = 4, 4


def recipe_config(recipe: str | None, lora_rank: int = 4) -> ml_collections.ConfigDict:
    """The shallow tiny config with the freeze, LoRA and storage keys of a configs/pointvla.py recipe."""
    config = pointvla_config.apply_recipe(shallow_tiny_config(), recipe)
    config.frozen_param_dtype = "bfloat16"
    config.optimizer.learning_rate, config.optimizer.warmup_steps, config.optimizer.decay = 3e-3, 0, "constant"
    if config.model.lora_rank:
        config.model.lora_rank = lora_rank
    return config


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A random shallow tiny policy without LoRA, its processor and a few training batches."""
    config = shallow_tiny_config()
    processor_dir = str(tmp_path_factory.mktemp("processor"))
    config.processor.path = processor_dir
    processor, model, params = random_policy(config, processor_dir)
    horizon = model.config.expert.horizon
    raw = synthetic_raw_batch(BATCH, horizon, [synthetic.REASONING] * BATCH, np.zeros((BATCH, horizon), bool))
    batch = policy_batch(raw, processor, train=True, use_points=True)
    return dict(model=model, params=jax.tree_util.tree_map(np.asarray, params), batch=batch,
                processor_dir=processor_dir)


def with_lora(base, rank: int = 4):
    """The base policy with fresh adapters (B = 0) on every LM projection."""
    model = PointVLA(dataclasses.replace(base["model"].config, lora_rank=rank))
    params = dict(base["params"], vlm=add_lora(base["params"]["vlm"], model.config.lora, jax.random.PRNGKey(7)))
    return model, jax.tree_util.tree_map(np.asarray, params)


def loss_fn(model):
    scheduler = expert_scheduler(model.config.expert)
    return lambda p, b, keys: pointvla_loss_terms(model, p, flatten_images(b), keys, scheduler)


def make_trainer(config, model, params):
    """(setup, placement, jitted step) of `config` for `params`, on one device, as the training loop builds them."""
    setup = training_setup(config, model, lambda p: p, params)
    placement = JitPlacement(sharding.make_mesh(devices=jax.devices()[:1]), setup.abstract_state)
    step = placement.train_step(loss_fn(model), setup.optimizer, setup.labels, setup.schedule, 1)
    return setup, placement, step


def train(trainer, state, batch, steps: int):
    _, placement, step = trainer
    losses = []
    for _ in range(steps):
        state, metrics = step(state, placement.put_batch(batch))
        losses.append(float(placement.fetch(metrics)["loss"]))
    return state, losses


def fresh_state(trainer, params):
    setup, placement, _ = trainer
    return placement.create_state(setup.init_state, jax.tree_util.tree_map(np.array, params))


@pytest.fixture(scope="module")
def lora_run(base):
    """The `lora` recipe trained STEPS steps from the base policy with fresh adapters."""
    config = recipe_config("lora")
    model, params = with_lora(base)
    trainer = make_trainer(config, model, params)
    initial = fresh_state(trainer, params)
    initial_host = jax.tree_util.tree_map(np.asarray, jax.device_get(initial))
    state, losses = train(trainer, initial, base["batch"], STEPS)
    return dict(config=config, model=model, params=params, trainer=trainer, initial=initial_host, state=state,
                losses=losses, batch=base["batch"])


def test_frozen_leaves_stored_in_bfloat16_carry_no_optimizer_state_and_never_move(lora_run):
    setup, state = lora_run["trainer"][0], lora_run["state"]
    paths = jax.tree_util.tree_leaves(param_paths(state.params))
    labels = jax.tree_util.tree_leaves(setup.labels)
    before = jax.tree_util.tree_leaves(lora_run["initial"].params)
    after = jax.tree_util.tree_leaves(jax.device_get(state.params))
    for path, label, old, new in zip(paths, labels, before, after):
        assert new.dtype == (jnp.bfloat16 if label == FROZEN else jnp.float32), path
        if label == FROZEN:
            np.testing.assert_array_equal(np.asarray(old), np.asarray(new), err_msg=path)
    # The optimizer state: Adam's moments exist for the trainable leaves only, in float32.
    is_adam = lambda x: isinstance(x, optax.ScaleByAdamState)  # noqa: E731
    adam = [s for s in jax.tree_util.tree_leaves(state.opt_state, is_leaf=is_adam) if is_adam(s)]
    assert len(adam) == 1
    counts = count_parameters(state.params, setup.labels)
    for moments in (adam[0].mu, adam[0].nu):
        leaves = jax.tree_util.tree_leaves(moments)
        assert {leaf.dtype for leaf in leaves} == {jnp.dtype(jnp.float32)}
        assert sum(leaf.size for leaf in leaves) == counts["trainable"]
    assert 0 < counts["trainable"] < counts["frozen"]
    everything = sum(np.size(leaf) for leaf in jax.tree_util.tree_leaves(state.opt_state))
    assert 0 < everything - 2 * counts["trainable"] < 8  # mu, nu and scalar step counts: nothing of the frozen


def test_lora_trains_the_adapters_and_the_point_branch_only_and_its_loss_falls(lora_run):
    assert lora_run["losses"][-1] < lora_run["losses"][0]
    paths = jax.tree_util.tree_leaves(param_paths(lora_run["state"].params))
    before = jax.tree_util.tree_leaves(lora_run["initial"].params)
    after = jax.tree_util.tree_leaves(jax.device_get(lora_run["state"].params))
    moved = {path for path, old, new in zip(paths, before, after) if not np.array_equal(old, new)}
    assert any(path.endswith(LORA_B) for path in moved) and any("injector" in path for path in moved)
    assert all(path.endswith((LORA_A, LORA_B)) or path.startswith(("expert/injector/", "expert/final_layer/"))
               for path in moved), sorted(moved)


def test_labelled_positions_cross_entropy_equals_the_full_logits_one():
    """The chunked, labelled-positions-only LM loss: several chunks, one without a label, a row without any;
    its value and its gradients (hidden states, head weight) as from the full-vocabulary logits of every position."""
    rng = np.random.default_rng(0)
    hidden = jnp.asarray(rng.standard_normal((3, 11, 8)), jnp.float32)
    weight = jnp.asarray(rng.standard_normal((8, 37)), jnp.float32)
    labels = np.full((3, 11), -100, np.int32)
    labels[0, 3:7], labels[1, 9:] = rng.integers(0, 37, 4), rng.integers(0, 37, 2)  # row 2: no label
    labels = jnp.asarray(labels)

    def full(h, w):
        return lm_cross_entropy_sum(h @ w, labels)[0]

    def chunked(h, w):
        return labelled_cross_entropy_sum(lambda x: x @ w, h, labels, chunk=2)[0]

    (ref, ref_grads), (ours, grads) = (jax.value_and_grad(f, argnums=(0, 1))(hidden, weight) for f in (full, chunked))
    np.testing.assert_allclose(ours, ref, rtol=1e-6)
    assert float(labelled_cross_entropy_sum(lambda x: x @ weight, hidden, labels)[1]) == 6.0
    for a, b in zip(grads, ref_grads):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_training_loss_and_gradients_equal_the_full_logits_objective(base):
    """`pointvla_loss_terms` (LM head at the labelled positions only) against the objective from
    `PointVLA.__call__`'s logits of every position: both terms and every leaf's gradient, so a frozen-VLM
    recipe's trained leaves get what they got before."""
    model, params = base["model"], base["params"]
    batch = flatten_images({k: jnp.asarray(v) for k, v in base["batch"].items()})
    keys = jax.random.split(jax.random.PRNGKey(11), BATCH)
    scheduler = expert_scheduler(model.config.expert)

    def reference(p):
        noise, t = training_draws(keys, *batch["actions"].shape[1:], scheduler.num_train_timesteps)
        noisy = scheduler.add_noise(batch["actions"], noise, t)
        eps, logits = model.apply({"params": p}, batch["input_ids"], batch["attention_mask"], batch["pixel_values"],
                                  batch["image_grid_thw"], batch["labels"], noisy, t, batch["state"],
                                  batch.get("points"), batch.get("points_mask"))
        target = training_target(scheduler, batch["actions"], noise, t)
        return masked_epsilon_sse(eps, target, batch["is_pad"])[0], lm_cross_entropy_sum(logits, batch["labels"])[0]

    def ours(p):
        terms = pointvla_loss_terms(model, p, batch, keys, scheduler)
        return terms["action_loss"].total, terms["llm_loss"].total

    def value_and_grads(f):
        return jax.jit(lambda p: (f(p), jax.grad(lambda q: sum(f(q)))(p)))(params)

    (ref_terms, ref_grads), (terms, grads) = value_and_grads(reference), value_and_grads(ours)
    assert float(ref_terms[1]) > 0  # the batch has labelled answer tokens
    np.testing.assert_allclose(np.asarray(terms), np.asarray(ref_terms), rtol=1e-6)
    paths = jax.tree_util.tree_leaves(param_paths(params))
    for path, a, b in zip(paths, jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref_grads)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6, err_msg=path)


def test_lora_at_initialisation_is_the_base_model_bitwise(base):
    model, params = with_lora(base)
    assert has_lora(params["vlm"]) and not has_lora(base["params"]["vlm"])
    keys = jax.random.split(jax.random.PRNGKey(3), BATCH)
    batch = base["batch"]

    def terms(m, p):
        out = jax.jit(loss_fn(m))(p, batch, keys)
        return {k: (np.asarray(v.total), np.asarray(v.count)) for k, v in out.items()}

    with_adapters, without = terms(model, params), terms(base["model"], base["params"])
    for name in without:
        np.testing.assert_array_equal(with_adapters[name][0], without[name][0], err_msg=name)
    # The condition itself (the LM's hidden states through the fusion), not only the losses.
    args = [jnp.asarray(batch[k]) for k in ("input_ids", "attention_mask")]
    flat = flatten_images(batch)
    images = [jnp.asarray(flat[k]) for k in ("pixel_values", "image_grid_thw")]
    cond = lambda m, p: jax.jit(lambda p: m.apply({"params": p}, *args, *images, jnp.asarray(batch["labels"]),
                                                  method=PointVLA.condition))(p)
    for a, b in zip(cond(model, params), cond(base["model"], base["params"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_merged_export_equals_the_adapted_model_and_records_dtypes(lora_run, base, tmp_path):
    config = lora_run["config"].copy_and_resolve_references()
    config.processor.path = base["processor_dir"]
    trained = jax.tree_util.tree_map(np.asarray, jax.device_get(lora_run["state"].params))
    statistics = {"normalization": {"state": "mean_std", "action": "min_max"}, "datasets": {}}
    merged_dir = export_policy(str(tmp_path / "merged"), lora_run["model"], trained, statistics,
                               base["processor_dir"], "float32", config=config)
    config.export.merge_lora = False
    apart_dir = export_policy(str(tmp_path / "apart"), lora_run["model"], trained, statistics,
                              base["processor_dir"], "float32", config=config)
    merged_model, merged = load_pointvla(merged_dir)
    apart_model, apart = load_pointvla(apart_dir)
    assert merged_model.config.lora_rank == 0 and not has_lora(merged["vlm"])
    assert apart_model.config.lora_rank == lora_run["model"].config.lora_rank and has_lora(apart["vlm"])
    recorded = read_description(merged_dir)["param_dtypes"]
    assert recorded["vlm"] == {"frozen": "float32"} and recorded["expert"]["trainable"] == "float32"
    keys = jax.random.split(jax.random.PRNGKey(5), BATCH)
    ours = jax.jit(loss_fn(merged_model))(merged, base["batch"], keys)
    theirs = jax.jit(loss_fn(apart_model))(apart, base["batch"], keys)
    for name in theirs:
        np.testing.assert_allclose(np.asarray(ours[name].total), np.asarray(theirs[name].total), rtol=2e-5,
                                   err_msg=name)
    # The adapters did move the model: merging them is not a no-op.
    base_terms = jax.jit(loss_fn(base["model"]))(base["params"], base["batch"], keys)
    assert not np.allclose(np.asarray(base_terms["action_loss"].total), np.asarray(ours["action_loss"].total))


def test_lora_run_resumes_exactly(lora_run, tmp_path):
    trainer = lora_run["trainer"]
    setup, placement, _ = trainer
    state = fresh_state(trainer, lora_run["params"])
    state, first = train(trainer, state, lora_run["batch"], 2)
    checkpointer = Checkpointer(str(tmp_path), save_every=1, async_save=False)
    checkpointer.save(2, state, {"step": 2, "batches_consumed": 2}, force=True)
    checkpointer.wait()
    restored, _ = checkpointer.restore(placement.abstract_state(setup.abstract_state))
    resumed, second = train(trainer, placement.put_state(restored), lora_run["batch"], STEPS - 2)
    np.testing.assert_array_equal(first + second, lora_run["losses"])
    jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(resumed.params),
                           jax.device_get(lora_run["state"].params))


@pytest.mark.parametrize("recipe", ["inject_only", "full"])  # lora: lora_run above
def test_each_recipe_trains_and_its_loss_falls(base, recipe):
    config = recipe_config(recipe)
    trainer = make_trainer(config, base["model"], base["params"])
    frozen = count_parameters(trainer[0].abstract_params, trainer[0].labels)["frozen"]
    assert (frozen == 0) == (recipe == "full")
    _, losses = train(trainer, fresh_state(trainer, base["params"]), base["batch"], STEPS)
    assert np.all(np.isfinite(losses)) and losses[-1] < losses[0], losses


def test_recipes_are_options_of_the_paper_config():
    assert pointvla_config.get_config().freeze == "pointvla"  # today's default
    lora = pointvla_config.get_config("/ckpt/dexvla,lora")
    assert lora.init_checkpoint == "/ckpt/dexvla" and lora.model.lora_rank == 16
    assert "vlm/*lora_*" in lora.freeze.trainable and lora.frozen_param_dtype == "bfloat16"
    assert pointvla_config.get_config("inject_only").freeze.frozen == ("*",)
    assert pointvla_config.get_config("full").freeze == "none"
    with pytest.raises(ValueError, match="exclude each other"):
        pointvla_config.get_config("lora,full")
    with pytest.raises(ValueError, match="one init_checkpoint"):
        pointvla_config.get_config("/a,/b")


def test_export_dtypes_are_json(lora_run, base, tmp_path):
    """config.json's param_dtypes is plain JSON: part → role → dtype."""
    config = lora_run["config"].copy_and_resolve_references()
    config.processor.path = base["processor_dir"]
    statistics = {"normalization": {"state": "mean_std", "action": "min_max"}, "datasets": {}}
    out = export_policy(str(tmp_path / "bf16"), lora_run["model"], lora_run["params"], statistics,
                        base["processor_dir"], "bfloat16", config=config)
    description = json.loads((tmp_path / "bf16" / "config.json").read_text())
    assert description["param_dtypes"]["vlm"] == {"frozen": "bfloat16"}, out


def test_a_plan_that_cannot_fit_is_refused_with_advice(lora_run):
    from pointvla_jax.training.dry_run import MemoryPlanError, check_memory_plan, memory_plan

    setup, placement, step = lora_run["trainer"]
    config = lora_run["config"].copy_and_resolve_references()
    config.device_memory_gib = 0.0  # on CPU no device limit is known: nothing to check against, nothing compiled
    assert check_memory_plan(config, step, placement, setup) is None
    plan = memory_plan(config, step, placement, setup)  # one compile, checked against several limits
    assert plan["total"] > 0 and plan["devices"] == 1
    config.device_memory_gib = 1e-3
    with pytest.raises(MemoryPlanError, match="does not fit.*batch_size"):
        check_memory_plan(config, step, placement, setup, plan=plan)
    config.device_memory_gib = 64.0
    assert check_memory_plan(config, step, placement, setup, plan=plan)["fits"]
    config.device_memory_gib = 0.0
    with pytest.raises(MemoryPlanError, match="the device's 0.0 GiB"):
        check_memory_plan(config, step, placement, setup, limit_gib=1e-5, plan=plan)
