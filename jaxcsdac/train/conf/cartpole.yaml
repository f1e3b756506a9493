# Training defaults for env=cartpole (any key can be overridden as key=value).
env: cartpole
total_env_steps: 3000000
num_envs: 256
unroll_length: 32
update_epochs: 4
num_minibatches: 4
learning_rate: 0.0003
log_every: 20
mu1: 0.4
# chosen by measurement across seeds (docs/stability.md): the squared value loss, a trigger
# that does not see beta[k-1] (no exact-alternation lock-in), a contraction rate
# alpha3 = 0.15 per 10 steps (0.1 let a displaced cart creep back for 250 steps),
# mu1 = 0.4 (fewer updates), 35% of the resets displaced (at 25% the far starts'
# first outward push lost the pole on 4 of 250) and lambda_init = 0.25 (from 1 the PI's
# integral, wound up while the policy learned, ended above 2 on one seed of five, which lost
# test episodes and displaced starts)
alpha3: 0.15
value_loss: squared
trigger_prev_beta: false
displaced_fraction: 0.35
lambda_init: 0.25
