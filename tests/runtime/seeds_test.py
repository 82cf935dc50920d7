"""Tests for mpnet_jax.runtime.seeds: the named streams of an environment and its redraws."""

import numpy as np
import pytest

from mpnet_jax.runtime import seeds


def test_env_sequence_first_draw_is_the_plain_stream_and_redraws_differ():
  # Draw 0 is `[seed, env_id, stream]` as it always was, so stored datasets still match
  # their seeds; each later draw is its own stream, as is each stream and environment.
  plain = np.random.SeedSequence([3, 5, seeds.ENV_STREAMS["scene"]]).generate_state(4)
  np.testing.assert_array_equal(seeds.env_sequence(3, 5, "scene").generate_state(4), plain)
  np.testing.assert_array_equal(seeds.env_sequence(3, 5, "scene", 0).generate_state(4), plain)
  states = {
    tuple(seeds.env_sequence(3, env, name, draw).generate_state(4))
    for env in (5, 6)
    for name in ("scene", "query", "expert")
    for draw in (0, 1, 2)
  }
  assert len(states) == 18
  with pytest.raises(ValueError, match="draw"):
    seeds.env_sequence(3, 5, "scene", -1)
  with pytest.raises(ValueError, match="no such stream"):
    seeds.env_sequence(3, 5, "no such stream")
