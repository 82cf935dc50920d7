"""Named seed streams: every seed the study derives from `config.seed`, in one place.

Each derivation has a name. The values are exactly those the code used before
the streams had names (`seed + 1` for PNet's initialisation, stream 11 of
CNet's lines, ...), so every checkpoint, log and table stays the same; a new
stream must take a value that no other stream uses.

Kinds of stream:

- `init_key(seed, model)`: the `jax.random.PRNGKey` of a model's
  initialisation (and of its dropout key);
- `sample_seed(seed, name)`: the integer seed of a host-side sample set
  (CNet's training and validation lines);
- `env_sequence(seed, env_id, name)`: the `np.random.SeedSequence` of one
  environment's cloud, queries, expert or line samples;
- `epoch_rng(seed, index)`: the NumPy generator of one epoch's shuffle or one
  meta-step's task batch;
- `planner_key(seed)`, `classical_seed(seed, query)` and
  `hybrid_seed(seed, query)`: the planners' randomness.
"""

from __future__ import annotations

import numpy as np

# `PRNGKey(seed + offset)` of each model's initialisation.
INIT_OFFSETS = {"enet": 0, "pnet": 1, "rnet": 2, "cnet": 3}
# `seed + offset` of host-side sample sets.
SAMPLE_OFFSETS = {"cnet_train": 0, "cnet_val": 1}
# Streams of `SeedSequence([seed, env_id, stream])`.
ENV_STREAMS = {
  "cloud": 0,
  "query": 1,
  "expert": 2,
  "compare_experts": 7,
  "cnet_lines": 11,
  "scene": 13,
  "mbm_cloud": 17,
}
# `fold_in(PRNGKey(seed), PLANNER_STREAM)`: "PLAN" in ASCII.
PLANNER_STREAM = 0x504C414E
# OMPL's seed of query q is `seed * CLASSICAL_STRIDE + q`.
CLASSICAL_STRIDE = 100003


def _lookup(table: dict[str, int], name: str, kind: str) -> int:
  if name not in table:
    raise ValueError(f"Unknown {kind} seed stream {name!r}; expected one of {sorted(table)}.")
  return table[name]


def init_key(seed: int, model: str):
  """`jax.random.PRNGKey` of `model`'s initialisation ('enet', 'pnet', 'rnet', 'cnet')."""
  import jax  # The data layer uses the NumPy streams only.

  return jax.random.PRNGKey(int(seed) + _lookup(INIT_OFFSETS, model, "init"))


def sample_seed(seed: int, name: str) -> int:
  """Integer seed of the host-side sample set `name` ('cnet_train', 'cnet_val')."""
  return int(seed) + _lookup(SAMPLE_OFFSETS, name, "sample")


def env_sequence(seed: int, env_id: int, name: str, draw: int = 0) -> np.random.SeedSequence:
  """`SeedSequence([seed, env_id, stream])` of one environment's stream `name`.

  `draw` > 0 names a fresh draw of the same environment (`[seed, env_id, stream, draw]`),
  for an environment drawn again; draw 0 is the environment's first.
  """
  entropy = [int(seed), int(env_id), _lookup(ENV_STREAMS, name, "env")]
  if int(draw) < 0:
    raise ValueError(f"`draw` must be >= 0, got {draw!r}.")
  return np.random.SeedSequence(entropy + ([int(draw)] if int(draw) else []))


def epoch_rng(seed: int, index: int) -> np.random.Generator:
  """The generator of epoch (or meta-step) `index`: `default_rng([seed, index])`."""
  return np.random.default_rng([int(seed), int(index)])


def planner_key(seed: int):
  """The neural planner's PRNG key."""
  import jax

  return jax.random.fold_in(jax.random.PRNGKey(int(seed)), PLANNER_STREAM)


def classical_seed(seed: int, query: int) -> int:
  """OMPL's seed for query `query` of a classical planner's benchmark."""
  return int(seed) * CLASSICAL_STRIDE + int(query)


def hybrid_seed(seed: int, query: int) -> int:
  """OMPL's seed of the hybrid planner's fallback on query `query`."""
  return int(seed) + int(query)
