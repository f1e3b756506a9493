# Training defaults for env=ant (any key can be overridden as key=value).
env: ant
total_env_steps: 10000000
num_envs: 256
unroll_length: 32
update_epochs: 4
num_minibatches: 4
learning_rate: 0.0003
log_every: 10
# The walking recipe (docs/ant.md; warm start and price ramp chosen on seed 302, the held
# mean, late lambda and mu1 = 1 added after, then tested on fresh seeds 27-32): a warm
# start in which the trigger sends with probability at least 0.99, falling to 0 over 60%
# of the run, so that pi_L0 learns a gait before pi_H0 may hold (the passive trap); the
# update price mu1 = 1 (at 2 standing beats the gait under the priced reward) refunded
# until 30% of the run and ramped in by 60% (paid from the start, the forced sends teach
# the ant to fall); pi_H0 sees the candidate input; the ZOH holds pi_L0's mean, not its
# noisy sample (a held sample repeats its exploration noise); lambda on the share of
# samples over the speed limit (1% allowed), held at lambda_init until 70% of the run,
# after the trigger is released (priced before the release, the constrained gait loses to
# never sending)
send_floor_start: 0.99
send_floor_decay: 0.6
mu1: 1.0
mu1_ramp_start: 0.3
mu1_ramp_end: 0.6
trigger_candidate: true
held_input: mean
lambda_signal: violation_rate
lambda_delay: 0.7
# pi_L1 and V^L1 evaluate once per sub-carrier (J rows a sample): at (32, 32) they took 40%
# of the update; one layer of 16 learns a user's power curve of its gain as well and trains
# the iteration 1.2x faster (benchmarks/NOTES.md)
power_hidden: [16]
# pi_L1's log-std (at 10x the common rate) collapsed to about 0.01 dB on every Ant seed and
# froze the mean wherever it was, up to 3.2x the allocator's power; a floor of 0.0025 unit
# levels (0.26 dB) keeps it learning: 1.38 ± 0.19x over nine seeds against 1.80 ± 0.67x
# (docs/ant.md)
power_std_floor: 0.0025
