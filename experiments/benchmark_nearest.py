"""Times the collision term by brute force and by the grid search of `mpnet_jax.core.nearest`.

    JAX_PLATFORMS=cpu python -m experiments.benchmark_nearest
    JAX_PLATFORMS=cpu python -m experiments.benchmark_nearest --cells_2d=32,48,64 \
        --cells_3d=16,20,24,32 --repeats=20

Workload (the defaults): `P = 100` paths of `N = 256` points each, the straight
segments between starts and goals drawn uniformly in the workspace, so they
cross the obstacles, on MPNet-sized clouds: Simple2D environment 0 (1400
points in seven 5 x 5 boxes in [-20, 20]^2) and Complex3D environment 0 (2000
points in ten boxes of sides 5 or 10 in [-20, 20]^3). The grid is
`nearest.default_grid` over the workspace (padded by 10%), built once in NumPy
(its build time is reported, not included in the search times).

For each dimension and grid resolution the table gives the median over
`--repeats` jitted calls (each ended by `jax.block_until_ready`) of

- `fwd`: the `[P]` collision terms `sum_n sigmoid(-d_n)`, brute force
  (`jax.vmap(losses.collision_term)` over paths) and grid
  (`nearest.grid_collision_term` on all `[P, N, D]` points in one call);
- `fwd+bwd`: `jax.value_and_grad` of their sum with respect to the points;

with the speedups and the largest absolute differences of the per-path terms
and of the gradients between the two. Brute force picks the nearest point
from matmul-form squared distances (`|x|^2 + |o|^2 - 2 x.o`, float32), so at
near-ties it may pick another point than the grid's direct differences;
`grad diff` is then the gradient of a different (nearly as near) point. The
table counts such points and gives both methods' largest gradient error
against a float64 NumPy reference (exact nearest point); a line below it says
how much farther than the float64 nearest point each method's pick was there.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from experiments import timers
from mpnet_jax.core import losses, nearest
from mpnet_jax.data import environments

FLAGS = flags.FLAGS


def define_flags() -> None:
  """The command line's flags (defined at run time: `experiments.benchmark` shares names)."""
  flags.DEFINE_list("dims", ["2", "3"], "Dimensions to time: 2 (Simple2D), 3 (Complex3D).")
  flags.DEFINE_list("cells_2d", None, "Cells per axis of the 2D grids (default_grid's if unset).")
  flags.DEFINE_list("cells_3d", None, "Cells per axis of the 3D grids (default_grid's if unset).")
  flags.DEFINE_integer("num_paths", 100, "Paths P.")
  flags.DEFINE_integer("num_points", 256, "Points per path N.")
  flags.DEFINE_integer("env_id", 0, "Environment of each family.")
  flags.DEFINE_integer("repeats", 20, "Timed calls per measurement (the median is reported).")
  flags.DEFINE_integer("seed", 0, "Seed of the cloud and the paths.")


TARGET_SPEEDUP = 10.0


def make_problem(dim: int, *, env_id: int, num_paths: int, num_points: int, seed: int):
  """`(environment, cloud [M, D], points [P, N, D])` for Simple2D (2) or Complex3D (3)."""
  env = environments.make_environment("simple2d" if dim == 2 else "complex3d", env_id)
  rng = np.random.default_rng(seed)
  cloud = env.sample_cloud(rng)
  low, high = env.bounds[:, 0], env.bounds[:, 1]
  starts = rng.uniform(low, high, (num_paths, 1, dim))
  goals = rng.uniform(low, high, (num_paths, 1, dim))
  frac = np.linspace(0.0, 1.0, num_points)[None, :, None]
  points = (starts + frac * (goals - starts)).astype(np.float32)
  return env, cloud, points


def median_seconds(fn, args, repeats: int) -> float:
  """Median wall time of `repeats` calls of `fn(*args)` after one warm-up call."""
  times, _ = timers.timed_calls(fn, args, repeats, 1, block=jax.block_until_ready)
  return statistics.median(times)


def exact_terms(points: np.ndarray, cloud: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Float64 NumPy `[P]` collision terms and `[P, N, D]` gradients (exact nearest)."""
  flat = points.reshape(-1, points.shape[-1]).astype(np.float64)
  cloud = cloud.astype(np.float64)
  idx = np.empty(flat.shape[0], np.int64)
  for s in range(0, flat.shape[0], 2048):
    diff = flat[s : s + 2048, None, :] - cloud[None]
    idx[s : s + 2048] = np.argmin(np.sum(diff * diff, axis=-1), axis=-1)
  diff = flat - cloud[idx]
  d = np.linalg.norm(diff, axis=-1)
  sig = 1.0 / (1.0 + np.exp(d))
  grad = -(sig * (1.0 - sig) / np.maximum(d, 1e-30))[:, None] * diff
  terms = sig.reshape(points.shape[:-1]).sum(-1)
  return terms, grad.reshape(points.shape)


def run(
  dim: int,
  cells: Sequence[int | None],
  *,
  env_id: int = 0,
  num_paths: int = 100,
  num_points: int = 256,
  repeats: int = 20,
  seed: int = 0,
) -> list[dict]:
  """Times brute force and the grid at each resolution of `cells` (None: the default).

  Returns:
    One record per resolution (times in ms, differences, counts).
  """
  env, cloud, points = make_problem(
    dim, env_id=env_id, num_paths=num_paths, num_points=num_points, seed=seed
  )
  cloud_j, points_j = jnp.asarray(cloud), jnp.asarray(points)

  def brute(p, c):
    return jax.vmap(losses.collision_term, in_axes=(0, None))(p, c)

  brute_fwd = jax.jit(brute)
  brute_bwd = jax.jit(jax.value_and_grad(lambda p, c: jnp.sum(brute(p, c))))
  t_brute = median_seconds(brute_fwd, (points_j, cloud_j), repeats)
  t_brute_bwd = median_seconds(brute_bwd, (points_j, cloud_j), repeats)
  terms_b = np.asarray(brute_fwd(points_j, cloud_j))
  grad_b = np.asarray(brute_bwd(points_j, cloud_j)[1])
  terms_x, grad_x = exact_terms(points, cloud)
  grid_fwd = jax.jit(nearest.grid_collision_term)
  grid_bwd = jax.jit(
    jax.value_and_grad(lambda p, c, g: jnp.sum(nearest.grid_collision_term(p, c, g)))
  )
  rows = []
  for n in cells:
    with timers.Stopwatch() as building:
      grid = nearest.default_grid(
        cloud, lower=env.bounds[:, 0], upper=env.bounds[:, 1], cells_per_axis=n
      )
    build = building.wall
    args = (points_j, cloud_j, grid)
    t_grid = median_seconds(grid_fwd, args, repeats)
    t_grid_bwd = median_seconds(grid_bwd, args, repeats)
    terms_g = np.asarray(grid_fwd(*args))
    grad_g = np.asarray(grid_bwd(*args)[1])
    moved = np.any(grad_g != grad_b, axis=-1)
    # Where the gradients differ: how much farther than the float64 nearest
    # point is the point each method picked?
    flat = points[moved]
    exact_d = np.min(np.linalg.norm(flat[:, None] - cloud[None].astype(np.float64), axis=-1), -1)
    picked_b = np.asarray(losses.nearest_distance(flat, cloud)) - exact_d
    picked_g = np.asarray(nearest.grid_nearest_distance(flat, cloud, grid)) - exact_d
    rows.append(
      dict(
        dim=dim,
        cells=grid.candidates.shape[0],
        k=grid.candidates.shape[-1],
        build_s=build,
        brute_ms=1e3 * t_brute,
        grid_ms=1e3 * t_grid,
        brute_bwd_ms=1e3 * t_brute_bwd,
        grid_bwd_ms=1e3 * t_grid_bwd,
        value_diff=float(np.max(np.abs(terms_g - terms_b))),
        grad_diff=float(np.max(np.abs(grad_g - grad_b))),
        points_differ=int(np.sum(moved)),
        grid_vs_f64=float(np.max(np.abs(grad_g - grad_x))),
        brute_vs_f64=float(np.max(np.abs(grad_b - grad_x))),
        value_vs_f64=float(np.max(np.abs(terms_g - terms_x))),
        brute_excess=float(np.max(picked_b, initial=0.0)),
        grid_excess=float(np.max(picked_g, initial=0.0)),
      )
    )
  return rows


def print_table(rows: list[dict]) -> None:
  """Prints the timing table."""
  head = (
    f"{'D':>2} {'G':>4} {'K':>4} {'build s':>8} | {'fwd brute':>9} {'grid':>7} {'x':>6} | "
    f"{'f+b brute':>9} {'grid':>7} {'x':>6} | {'value diff':>10} {'grad diff':>9} "
    f"{'#differ':>7} | {'grid-f64':>8} {'brute-f64':>9}"
  )
  print(head)
  print("-" * len(head))
  for r in rows:
    print(
      f"{r['dim']:>2} {r['cells']:>4} {r['k']:>4} {r['build_s']:>8.2f} | "
      f"{r['brute_ms']:>7.1f}ms {r['grid_ms']:>5.1f}ms {r['brute_ms'] / r['grid_ms']:>5.1f}x | "
      f"{r['brute_bwd_ms']:>7.1f}ms {r['grid_bwd_ms']:>5.1f}ms "
      f"{r['brute_bwd_ms'] / r['grid_bwd_ms']:>5.1f}x | {r['value_diff']:>10.2e} "
      f"{r['grad_diff']:>9.2e} {r['points_differ']:>7d} | {r['grid_vs_f64']:>8.2e} "
      f"{r['brute_vs_f64']:>9.2e}"
    )


def main(argv: Sequence[str]) -> None:
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
  print(f"device: {jax.devices()[0].device_kind}, load average: {_load()}")
  print(
    f"P={FLAGS.num_paths} paths x N={FLAGS.num_points} points, median of {FLAGS.repeats}; "
    f"target speedup {TARGET_SPEEDUP:.0f}x"
  )
  rows = []
  for dim in (int(d) for d in FLAGS.dims):
    flag = FLAGS.cells_2d if dim == 2 else FLAGS.cells_3d
    cells = [None] if not flag else [int(n) for n in flag]
    rows += run(
      dim,
      cells,
      env_id=FLAGS.env_id,
      num_paths=FLAGS.num_paths,
      num_points=FLAGS.num_points,
      repeats=FLAGS.repeats,
      seed=FLAGS.seed,
    )
  print_table(rows)
  print(
    "value/grad diff: grid vs brute force (float32); #differ: points whose gradients differ; "
    "grid-f64, brute-f64: max |grad - float64 exact nearest|."
  )
  for r in rows:
    if r["points_differ"]:
      print(
        f"D={r['dim']} G={r['cells']}: at the {r['points_differ']} differing points, brute "
        f"force's pick is up to {r['brute_excess']:.2e} farther than the float64 nearest "
        f"point, the grid's {r['grid_excess']:.2e}."
      )
  print(f"load average after: {_load()}")


def _load() -> str:
  try:
    with open("/proc/loadavg") as f:
      return " ".join(f.read().split()[:3])
  except OSError:
    return "n/a"


if __name__ == "__main__":
  define_flags()
  app.run(main)
