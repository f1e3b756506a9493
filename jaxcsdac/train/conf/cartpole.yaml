# Training defaults for env=cartpole (any key can be overridden as key=value).
env: cartpole
total_env_steps: 2000000
num_envs: 256
unroll_length: 32
update_epochs: 4
num_minibatches: 4
learning_rate: 0.0003
log_every: 20
mu1: 0.3
