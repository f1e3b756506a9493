"""Test episodes: the per-episode last violation step against the trace it summarizes."""

import jax
import numpy as np

from jaxcsdac.envs import make_env
from jaxcsdac.evaluate import run_episodes, summarize


def test_last_violation_step_matches_the_trace():
    env = make_env("cartpole", constraint_x=0.05)  # C > 0 within reach of a random policy
    per, trace = run_episodes(env, lambda s, k: env.random_action(k), jax.random.PRNGKey(3), 6)
    c, alive = np.asarray(trace["constraint"]), np.asarray(trace["alive"])
    last = np.asarray(per["last_violation_step"])
    for e in range(6):
        steps = np.nonzero((c[e] > 0) & (alive[e] > 0))[0]
        assert last[e] == (steps.max() if len(steps) else -1), e
    assert (last >= 0).any(), "a random policy should leave |x| <= 0.05 at least once"
    summary = summarize(per, env.episode_length)
    assert summary["last_violation_step"] == int(last.max())

    calm = {**per, "last_violation_step": np.full(6, -1)}
    assert summarize(calm, env.episode_length)["last_violation_step"] is None
