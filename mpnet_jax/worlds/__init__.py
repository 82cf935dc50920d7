"""What robots move among: the `World` record, its one geometry module, and collision checks.

- `World`, `make_world`, `box_world(bounds, centers, sizes, *, cloud=None)`,
  `pad_world`, `stack_worlds` (one shape for many worlds) and `unpad_world`;
- `state_collides(robot, world, q)` and
  `segment_collides(robot, world, a, b, *, resolution)` in JAX;
- `states_collide_f64` / `segments_collide_f64`: the same tests in float64
  NumPy, for host re-checks;
- `geometry`: each primitive test once, for `numpy` and `jax.numpy`.
"""

from mpnet_jax.worlds import geometry
from mpnet_jax.worlds.collision import (
  exact_segments,
  num_segment_states,
  segment_collides,
  segments_collide_batch,
  segments_collide_f64,
  state_collides,
  states_collide_f64,
)
from mpnet_jax.worlds.world import (
  World,
  box_world,
  make_world,
  pad_world,
  stack_worlds,
  unpad_world,
)

__all__ = (
  "World",
  "box_world",
  "exact_segments",
  "geometry",
  "make_world",
  "pad_world",
  "num_segment_states",
  "segment_collides",
  "segments_collide_batch",
  "segments_collide_f64",
  "stack_worlds",
  "state_collides",
  "states_collide_f64",
  "unpad_world",
)
