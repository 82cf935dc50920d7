"""Tests for experiment builders, tasks and variants: samples, optimisers, meta problems, seeds.

The meta-gradient of the path-planning instantiation with learned collision
terms (RNet, CNet) is checked against finite differences, order 1 and 2, on a
tiny smooth case (soft-min collision term, a goal tolerance never met).
"""

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from experiments.configs import simple2d
from mpnet_jax import data
from mpnet_jax.core import adaptation, meta
from mpnet_jax.experiment import builders, tasks, variants
from mpnet_jax.runtime import seeds


def test_pnet_samples_hand_values():
  enc = np.array([[1.0], [2.0]])
  paths = np.zeros((2, 2, 4, 2))
  paths[0, 0, :3] = [[0, 0], [1, 0], [2, 0]]  # 3 waypoints -> 2 transitions
  paths[0, 1, :2] = [[5, 5], [6, 6]]  # 2 waypoints -> 1 transition
  paths[1, 0, :4] = [[0, 1], [0, 2], [0, 3], [0, 4]]  # 3 transitions
  lengths = np.array([[3, 2], [4, 0]])  # path (1, 1) is absent
  inputs, targets = tasks.pnet_samples(enc, paths, lengths)
  assert inputs.shape == (6, 1 + 4) and targets.shape == (6, 2)
  np.testing.assert_array_equal(inputs[0], [1, 0, 0, 2, 0])
  np.testing.assert_array_equal(targets[0], [1, 0])
  np.testing.assert_array_equal(inputs[1], [1, 1, 0, 2, 0])
  np.testing.assert_array_equal(inputs[2], [1, 5, 5, 6, 6])
  np.testing.assert_array_equal(inputs[5], [2, 0, 3, 0, 4])
  np.testing.assert_array_equal(targets[5], [0, 4])
  with pytest.raises(ValueError, match="encodings"):
    tasks.pnet_samples(enc[:1], paths, lengths)


def _hand_updates(name, lr, clipnorm, grads):
  """float64 updates of two steps, written out: global-norm clipping, then the optimiser.

  optax's defaults: Adam b1 = 0.9, b2 = 0.999, eps = 1e-8 (bias-corrected);
  Adagrad's accumulator starts at 0.1, eps = 1e-7.
  """
  m = v = np.zeros(2)
  acc = np.full(2, 0.1)
  out = []
  for t, g in enumerate(grads, 1):
    g = np.asarray(g, np.float64)
    if clipnorm:
      g = g * min(1.0, clipnorm / np.linalg.norm(g))
    if name == "sgd":
      out.append(-lr * g)
    elif name == "adam":
      m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g**2
      m_hat, v_hat = m / (1 - 0.9**t), v / (1 - 0.999**t)
      out.append(-lr * m_hat / (np.sqrt(v_hat) + 1e-8))
    else:
      acc = acc + g**2
      out.append(-lr * g / np.sqrt(acc + 1e-7))
  return out


@pytest.mark.parametrize("clipnorm", [1.0, 0.0])
@pytest.mark.parametrize("name", ["adam", "sgd", "adagrad"])
def test_make_optimizer_choices_and_error(name, clipnorm):
  cfg = ml_collections.ConfigDict({"optimizer": name, "learning_rate": 0.1, "clipnorm": clipnorm})
  tx = builders.make_optimizer(cfg)
  # The second gradient is under the clip norm: clipped or not, it differs from the first's
  # direction, so Adam's moments are exercised past its sign-like first step.
  grads = [np.array([30.0, 40.0]), np.array([-0.3, 0.1])]
  state = tx.init({"w": jnp.zeros(2)})
  want = _hand_updates(name, 0.1, clipnorm, grads)
  for g, ref in zip(grads, want, strict=True):
    updates, state = tx.update({"w": jnp.asarray(g, jnp.float32)}, state)
    np.testing.assert_allclose(np.asarray(updates["w"]), ref, rtol=1e-5, atol=1e-7)
  cfg.optimizer = "lamb2"
  with pytest.raises(ValueError, match="optimizer"):
    builders.make_optimizer(cfg)


# ---------------------------------------------------------------------------
# Finite differences on the path-planning meta-gradient with RNet / CNet.
# ---------------------------------------------------------------------------


def _norm(tree):
  return jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(tree)))


def _fd_setup(method, collision, seed=0):
  """A tiny smooth problem in float64: config, problem, meta-params and tasks."""
  cfg = simple2d.get_config("tiny")
  cfg.enet.latent = 3
  cfg.pnet.hidden, cfg.pnet.num_dropout_layers = (8,), 0
  cfg.rnet.hidden = cfg.cnet.hidden = (6,)
  cfg.rnet.num_frequencies = cfg.cnet.num_frequencies = 2
  cfg.rollout.num_steps, cfg.rollout.num_points = 3, 8
  cfg.rollout.goal_tolerance = 0.0  # Never reached: no snap-to-goal padding.
  cfg.meta.update(method=method, collision=collision, metasgd_order=1, inner_steps=2)
  cfg.adapt.update(alpha=2e-2, clipnorm=0.0, temperature=0.5)
  problem = builders.make_meta_problem(cfg, remat=False)
  rng = np.random.default_rng(seed)
  f64 = lambda x: jnp.asarray(x, jnp.float64)
  params = jax.tree_util.tree_map(f64, builders.meta_state_template(cfg).params)
  # Random (not zero) output layers, so every mixed derivative is exercised.
  params = jax.tree_util.tree_map(lambda x: x + f64(0.2 * rng.normal(size=x.shape)), params)
  if method == "metasgd":
    params = params._replace(
      alpha=jax.tree_util.tree_map(lambda p: jnp.full_like(p, 2e-2), params.pnet)
    )
  num_tasks, num_paths = 1, 2
  starts = rng.uniform(-15, -5, (num_tasks, num_paths, 2))
  goals = rng.uniform(5, 15, (num_tasks, num_paths, 2))
  line = np.linspace(0, 1, cfg.rollout.num_points)[None, None, :, None]
  expert = starts[:, :, None] + line * (goals - starts)[:, :, None] + rng.normal(size=(1, 1, 8, 2))
  tasks = adaptation.PathTask(
    encoding=f64(rng.normal(size=(num_tasks, 3))),
    cloud=f64(rng.uniform(-10, 10, (num_tasks, 12, 2))),
    starts=f64(starts),
    goals=f64(goals),
    expert=f64(expert),
  )
  return cfg, problem, params, tasks


def _reference_meta_loss(problem, params, tasks, num_steps, frozen=None):
  """Python inner loop; with `frozen` iterates, each inner gradient is taken there."""
  total = 0.0
  for t in range(tasks.cloud.shape[0]):
    task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
    theta, tx, loss_params = problem.split(params)
    state = tx.init(theta)
    for k in range(num_steps):
      at = theta if frozen is None else frozen[t][k]
      grads = jax.grad(problem.adapt_loss)(at, task, loss_params)
      updates, state = tx.update(grads, state, theta)
      theta = jax.tree_util.tree_map(lambda p, u: p + u, theta, updates)
    total += problem.meta_loss(theta, task)
  return total / tasks.cloud.shape[0]


def _iterates(problem, params, tasks, num_steps):
  out = []
  for t in range(tasks.cloud.shape[0]):
    task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
    theta, tx, loss_params = problem.split(params)
    state, its = tx.init(theta), []
    for _ in range(num_steps):
      its.append(theta)
      updates, state = tx.update(
        jax.grad(problem.adapt_loss)(theta, task, loss_params), state, theta
      )
      theta = jax.tree_util.tree_map(lambda p, u: p + u, theta, updates)
    out.append(its)
  return out


@pytest.mark.parametrize(
  "method, collision",
  [("maml", "rnet"), ("fomaml", "cnet")],
)
def test_learned_collision_meta_gradient_matches_finite_differences(x64, method, collision):
  cfg, problem, params, tasks = _fd_setup(method, collision)
  num_steps = cfg.meta.inner_steps
  loss, grads = jax.jit(
    lambda p: meta.meta_value_and_grad(
      problem.adapt_loss,
      problem.meta_loss,
      p,
      tasks,
      inner_tx=problem.split,
      num_steps=num_steps,
      order=problem.order,
    )
  )(params)
  # Order 1 is the exact gradient of the loss whose inner gradients are taken
  # at the iterates of the base point, held fixed (their dependence on phi
  # through the inner gradient is kept).
  frozen = None
  if problem.order == 1:
    frozen = jax.jit(lambda p: _iterates(problem, p, tasks, num_steps))(params)
  reference = jax.jit(lambda p: _reference_meta_loss(problem, p, tasks, num_steps, frozen))
  np.testing.assert_allclose(float(loss), float(reference(params)), rtol=1e-9)
  rng = np.random.default_rng(1)
  if problem.order == 1:  # Exact: autodiff of the reference's Python inner loop (cheap here).
    chex.assert_trees_all_close(grads, jax.grad(reference)(params), rtol=1e-9, atol=1e-9)
  # And finite differences, independent of autodiff. The random PNet's rollouts are
  # strongly curved in its weights (kinks where the nearest cloud point or a merged
  # knot switches): at eps = 1e-6 the central difference is still 8e-5 off (it
  # converges linearly in eps), while at eps = 1e-7 the rounding of a loss of ~6e5
  # leaves ~1e-4 of noise; hence rtol 2e-4.
  eps = 1e-7
  for part in ["loss", "pnet"] + (["alpha"] if method == "metasgd" else []):
    for _ in range(2):
      # A unit direction over one block of the meta-parameters (`loss`: RNet's or CNet's).
      v = jax.tree_util.tree_map(jnp.zeros_like, params)
      block = jax.tree_util.tree_map(
        lambda x: jnp.asarray(rng.normal(size=x.shape)), getattr(v, part)
      )
      v = v._replace(**{part: block})
      scale = 1.0 / _norm(v)
      v = jax.tree_util.tree_map(lambda x, c=scale: c * x, v)
      plus = jax.tree_util.tree_map(lambda p, d: p + eps * d, params, v)
      minus = jax.tree_util.tree_map(lambda p, d: p - eps * d, params, v)
      fd = (reference(plus) - reference(minus)) / (2 * eps)
      analytic = sum(
        jnp.vdot(g, d)
        for g, d in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(v), strict=True)
      )
      np.testing.assert_allclose(float(analytic), float(fd), rtol=2e-4, atol=1e-7, err_msg=part)
  # The learned term's parameters get a real gradient, at either order.
  assert float(_norm(grads.loss)) > 1e-4


# ---------------------------------------------------------------------------
# CNet samples, stage names, config errors.
# ---------------------------------------------------------------------------


def test_cnet_samples_hand_values():
  env = data.make_environment("simple2d", 0)
  cloud = np.array([[0.0, 0.0], [10.0, 0.0]], np.float32)
  index, points, goals, targets = tasks.cnet_samples(
    [env, env], np.stack([cloud, cloud]), lines_per_env=3, points_per_line=4, seed=0
  )
  chex.assert_shape([index, points, goals, targets], [(24,), (24, 2), (24, 2), (24,)])
  np.testing.assert_array_equal(index, [0] * 12 + [1] * 12)
  d = np.min(np.linalg.norm(points[:, None] - cloud[None], axis=-1), axis=1)
  np.testing.assert_allclose(targets, 1.0 / (1.0 + np.exp(d)), rtol=1e-5)
  # Each line's last point is its goal, and the points are equally spaced.
  np.testing.assert_allclose(points[3::4], goals[3::4])
  steps = np.linalg.norm(np.diff(points.reshape(6, 4, 2), axis=1), axis=-1)
  np.testing.assert_allclose(steps, steps[:, :1].repeat(3, 1), rtol=1e-5)
  with pytest.raises(ValueError, match="points_per_line"):
    tasks.cnet_samples([env], cloud[None], lines_per_env=1, points_per_line=1, seed=0)


def _stage_name(cfg):
  return variants.check_meta_config(cfg).stage_name


def test_stage_names_and_config_errors():
  assert _stage_name(_meta_config()) == "meta_fomaml"
  assert _stage_name(_meta_config(collision="rnet")) == "meta_fomaml_rnet"
  assert _stage_name(_meta_config(method="maml", msl=True)) == "meta_maml_msl"
  assert _stage_name(_meta_config(method="metasgd", collision="cnet")) == "meta_metasgd_cnet"
  for fields, match in [
    (dict(method="anil"), "config.meta.method"),
    (dict(collision="sdf"), "config.meta.collision"),
    (dict(method="reptile", msl=True), "config.meta.msl"),
    (dict(inner_steps=0), "config.meta.inner_steps"),
    (dict(metasgd_order=3), "config.meta.metasgd_order"),
  ]:
    with pytest.raises(ValueError, match=match):
      _stage_name(_meta_config(**fields))


def _meta_config(**meta_fields):
  cfg = simple2d.get_config("tiny")
  cfg.meta.update(meta_fields)
  return cfg


# ---------------------------------------------------------------------------
# Meta variants, meta-parameters, seeds and the one adaptation entry point.
# ---------------------------------------------------------------------------


V = variants.MetaVariant


@pytest.mark.parametrize(
  "variant, spec, name, label",
  [
    (V("fomaml"), "fomaml", "meta_fomaml", "FOMAML"),
    (V("fomaml", "rnet"), "fomaml:rnet", "meta_fomaml_rnet", "FOMAML + RNet"),
    (V("maml", "analytic", True), "maml:msl", "meta_maml_msl", "MAML + MSL"),
    (
      V("metasgd", "cnet", True),
      "metasgd:cnet:msl",
      "meta_metasgd_cnet_msl",
      "Meta-SGD + CNet + MSL",
    ),
    (V("reptile"), "reptile", "meta_reptile", "Reptile"),
    # Study options: rho names the stage but is the tables' column, not the label.
    (V.make("fomaml", rho=0.5), "fomaml:rho=0.5", "meta_fomaml_rho0.5", "FOMAML"),
    (V.make("maml", t=0.1), "maml:t=0.1", "meta_maml_t0.1", "MAML (soft-min T=0.1)"),
    (V.make("reptile", step=1.0), "reptile:step=1", "meta_reptile_step1", "Reptile (step=1)"),
    (
      V.make("fomaml", msl=True, opt="adam", rho=2.0),
      "fomaml:msl:opt=adam:rho=2",
      "meta_fomaml_msl_optadam_rho2",
      "FOMAML + MSL (adam)",
    ),
  ],
)
def test_meta_variant_names_round_trip(variant, spec, name, label):
  assert variant.stage_name == name
  assert variants.MetaVariant.from_stage_name(name) == variant
  assert variant.label == label
  assert variants.MetaVariant.parse(spec) == variant
  cfg = variant.configure(simple2d.get_config("tiny"))
  assert variants.MetaVariant.of(cfg) == variant
  # Options left out run at the seed's values, whatever the config held.
  assert cfg.meta.outer_optimizer == variant.option("opt")
  assert cfg.meta.reptile_step_size == variant.option("step")


def test_meta_variant_options_are_canonical():
  # The seed's values, and options that change nothing for the method, are dropped.
  assert V.make("fomaml", rho=1.0, t=0.0, opt="sgd") == V("fomaml")
  assert V.make("fomaml", "rnet", rho=2.0).stage_name == "meta_fomaml_rnet"
  assert V.make("fomaml", step=1.0) == V("fomaml")
  assert V.make("reptile", opt="adam") == V("reptile")  # Nothing for its outer optimiser to move.
  assert V.make("fomaml", rho=0.5).rho == 0.5 and V("fomaml", "cnet").rho is None
  assert V.make("fomaml", rho=0.5).full_label == "FOMAML (rho=0.5)"
  assert V.make("fomaml", rho=2.0, opt="adam").full_label == "FOMAML (adam, rho=2)"
  cfg = simple2d.get_config("tiny")
  cfg.meta.rho = 2.0  # A changed field names the stage, so the run does not overwrite another.
  assert variants.check_meta_config(cfg).stage_name == "meta_fomaml_rho2"
  for spec, match in [
    ("fomaml:rho=-1", "rho"),
    ("fomaml:rho=x", "not a number"),
    ("fomaml:opt=rmsprop", "opt"),
    ("fomaml:lr=1", "meta_variants"),
  ]:
    with pytest.raises(ValueError, match=match):
      V.parse(spec)
  with pytest.raises(ValueError, match="Unknown meta variant option"):
    V.make("fomaml", beta=1.0)


def test_meta_problem_follows_the_variant_rho_and_temperature(x64):
  cfg, _, params, tasks = _fd_setup("fomaml", "analytic")
  task = jax.tree_util.tree_map(lambda x: x[0], tasks)
  apply_fn, spec = builders.pnet_apply_fn(cfg), builders.rollout_spec(cfg)
  for variant, rho, temperature in [
    (V.make("fomaml", rho=2.0), 2.0, None),
    (V.make("maml", t=0.1), 1.0, 0.1),
  ]:
    got = builders.make_meta_problem(cfg, variant, remat=False).adapt_loss(params.pnet, task)
    ref = adaptation.make_adapt_loss(apply_fn, spec, rho=rho, temperature=temperature)
    np.testing.assert_allclose(float(got), float(ref(params.pnet, task)), rtol=1e-6)
  # Adapted PNet takes `adapt.temperature` (0.5 in `_fd_setup`), not a variant's.
  got = builders.pnet_problem(cfg, 1.0).adapt_loss(params.pnet, task)
  ref = adaptation.make_adapt_loss(apply_fn, spec, rho=1.0, temperature=0.5)
  np.testing.assert_allclose(float(got), float(ref(params.pnet, task)), rtol=1e-6)


def test_meta_variant_rejects_other_names():
  for name in (
    "pnet",
    "meta_",
    "meta_anil",
    "meta_fomaml_sdf",
    "meta_fomaml_rnet_x",
    "meta_msl",
    "meta_fomaml_rho1",  # The seed's value is never in a name.
    "meta_fomaml_rnet_rho2",  # RNet has no analytic weight.
    "meta_fomaml_rho2_optadam",  # Options are sorted.
    "meta_fomaml_rho-1",
  ):
    assert variants.MetaVariant.from_stage_name(name) is None, name
  with pytest.raises(ValueError, match="meta_variants"):
    variants.MetaVariant.parse("anil")


def test_meta_params_leaves_follow_the_former_dict_order():
  leaf = lambda v: {"w": jnp.full((1,), v)}
  flat = lambda p: [float(x[0]) for x in jax.tree_util.tree_leaves(p)]
  # Sorted names, as a dict {'alpha', 'cnet', 'pnet', 'rnet'} flattens.
  assert flat(builders.MetaParams(leaf(1.0), leaf(2.0))) == [2.0, 1.0]
  assert flat(builders.MetaParams(leaf(1.0), None, leaf(3.0), "rnet")) == [1.0, 3.0]
  assert flat(builders.MetaParams(leaf(1.0), None, leaf(3.0), "cnet")) == [3.0, 1.0]
  p = builders.MetaParams(leaf(1.0), leaf(2.0), leaf(3.0), "cnet")
  q = jax.tree_util.tree_map(lambda x: x + 1, p)
  assert isinstance(q, builders.MetaParams) and q.loss_name == "cnet"
  assert float(q.loss["w"][0]) == 4.0
  assert builders.MetaParams(leaf(1.0))._asdict()["alpha"] is None


def test_seed_streams_keep_the_former_values():
  # The values the stages derived before the streams had names.
  for model, offset in (("enet", 0), ("pnet", 1), ("rnet", 2), ("cnet", 3)):
    np.testing.assert_array_equal(seeds.init_key(7, model), jax.random.PRNGKey(7 + offset))
  assert (seeds.sample_seed(7, "cnet_train"), seeds.sample_seed(7, "cnet_val")) == (7, 8)
  for stream, value in (("cloud", 0), ("query", 1), ("expert", 2), ("compare_experts", 7)):
    want = np.random.SeedSequence([7, 3, value]).generate_state(4)
    np.testing.assert_array_equal(seeds.env_sequence(7, 3, stream).generate_state(4), want)
  assert seeds.env_sequence(7, 3, "cnet_lines").entropy == [7, 3, 11]
  a, b = seeds.epoch_rng(7, 2).permutation(10), np.random.default_rng([7, 2]).permutation(10)
  np.testing.assert_array_equal(a, b)
  key = jax.random.fold_in(jax.random.PRNGKey(7), 0x504C414E)
  np.testing.assert_array_equal(seeds.planner_key(7), key)
  assert (seeds.classical_seed(7, 2), seeds.hybrid_seed(7, 2)) == (7 * 100003 + 2, 9)
  with pytest.raises(ValueError, match="stream"):
    seeds.init_key(0, "unet")


def _tiny_problem_setup():
  cfg = simple2d.get_config("tiny")
  cfg.enet.latent = 3
  cfg.pnet.hidden, cfg.pnet.num_dropout_layers = (8,), 0
  cfg.rollout.num_steps, cfg.rollout.num_points = 3, 8
  rng = np.random.default_rng(0)
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  task = adaptation.PathTask(
    encoding=f32(rng.normal(size=3)),
    cloud=f32(rng.uniform(-10, 10, (12, 2))),
    starts=f32(rng.uniform(-15, -5, (2, 2))),
    goals=f32(rng.uniform(5, 15, (2, 2))),
  )
  return cfg, builders.pnet_template(cfg).params, task


def test_adapt_is_adapted_pnet_for_the_analytic_problem():
  cfg, params, task = _tiny_problem_setup()
  rho = 1.5
  problem = builders.pnet_problem(cfg, rho)
  # The analytic problem with plain clipped SGD is `adaptation.adapt` (Adapted PNet).
  adapted, before, after = jax.jit(
    lambda p: builders.adapt_to_task(problem, builders.MetaParams(pnet=p), task, steps=3)
  )(params)
  apply_fn = builders.pnet_apply_fn(cfg)
  reference = adaptation.adapt_pnet(
    params,
    task,
    task.starts,
    task.goals,
    steps=3,
    rho=rho,
    inner_tx=adaptation.inner_optimizer(cfg.adapt.alpha, cfg.adapt.clipnorm),
    apply_fn=apply_fn,
    spec=builders.rollout_spec(cfg),
  )
  # Two compiled programs: equal to float32 rounding of the summed gradient steps (an
  # adapted bias of 1.7e-5 differed by 6.7e-11 on an AMD EPYC core).
  chex.assert_trees_all_close(adapted, reference.params, rtol=1e-6, atol=1e-9)
  np.testing.assert_allclose([before, after], np.asarray(reference.losses)[[0, -1]], rtol=1e-6)
  # No steps: PNet as it is, and its loss.
  same, b0, a0 = builders.adapt_to_task(problem, builders.MetaParams(pnet=params), task, steps=0)
  chex.assert_trees_all_equal(same, params)
  np.testing.assert_allclose(b0, a0)
  np.testing.assert_allclose(b0, reference.losses[0], rtol=1e-6)


def test_meta_params_keep_the_former_dict_keys_in_checkpoints():
  # Unset fields are left out and the learned term is keyed by its own name, so
  # the saved tree has the keys of the dict the parameters were before (and
  # checkpoints written then restore).
  keys = lambda p: [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(p)[0]]
  leaf = jnp.zeros(2)
  assert keys(builders.MetaParams(pnet={"w": leaf})) == [".pnet['w']"]
  assert keys(builders.MetaParams(pnet={"w": leaf}, alpha={"w": leaf})) == [
    ".alpha['w']",
    ".pnet['w']",
  ]
  rnet = builders.MetaParams(pnet={"w": leaf}, loss={"v": leaf}, loss_name="rnet")
  assert keys(rnet) == [".pnet['w']", ".rnet['v']"]
  back = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(rnet), [leaf, leaf + 1])
  assert back.loss_name == "rnet" and float(back.loss["v"][0]) == 1.0


def test_collision_length_is_the_seeds_by_default_and_only_a_robots_to_change():
  from experiments.configs import panda

  config = simple2d.get_config("tiny")
  assert builders.collision_length(config) == 1.0  # Absent: the seed's sigmoid(-d).
  config.adapt.collision_length = 0.05
  with pytest.raises(ValueError, match="point world"):
    builders.collision_length(config)
  arm = panda.get_config("tiny")
  assert builders.collision_length(arm) == 1.0
  arm.adapt.collision_length = 0.05
  assert builders.collision_length(arm) == 0.05
  for bad in (0.0, -0.1, float("nan"), float("inf")):
    arm.adapt.collision_length = bad
    with pytest.raises(ValueError, match="finite and > 0"):
      builders.collision_length(arm)
