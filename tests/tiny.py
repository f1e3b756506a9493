"""The tiny training config most tests share: one trainer program, compiled once per session
(tests/conftest.py keeps XLA's cache), 4 iterations of 16 envs x 16 steps."""

TINY = dict(env="cartpole", num_envs=16, unroll_length=16, total_env_steps=16 * 16 * 4,
            update_epochs=2, num_minibatches=2, hidden=[16, 16], log_every=2,
            eval_episodes=3, progress=False)
