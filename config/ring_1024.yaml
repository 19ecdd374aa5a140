# The paper's 1024-agent case (Sec. IV-D), second pattern: 10^6 jobs arriving over ticks
# 1..2000 to uniformly chosen agents, complexities exponential with mean 1 (d_p = 1: the
# time a job takes on an agent of productivity 1). Agents on a ring plus n random links
# that change every tick. ring_1024_initial.yaml is the first pattern (all jobs at t = 0).
#
# Our readings where the paper is not explicit:
# - Inter-arrival times: the paper says exponential with d_in = 1/3000 and also that the
#   10^6 jobs arrive within ticks 1..2000. Both hold only if d_in is in other time units;
#   we keep the count and the window: mean gap 0.00199 ticks (about 500 jobs/tick), a
#   little under 2000 / 10^6 so that all 10^6 jobs arrive before tick 2000 ends.
# - Productivities are not given; "some nodes start to slow down" implies they differ.
#   We draw p_i uniform in [0.5, 1.5] from the seed (mean capacity 1024 work units/tick,
#   about twice the arrival rate; the slowest agents are near saturation without
#   redistribution).
# - Random links: n = 1024 bidirectional extra links per tick among uniformly drawn pairs.
# - Measurement: normal noise sigma 0.5 work units, delays 0 or 1 tick with probability 1/2.
# - Step alpha = 0.1 with the job-conserving harmonic weights (jobs mode moves whole jobs).
name: ring_1024
description: 1024 agents on a ring with n random extra links per tick, 10^6 jobs streamed.
seed: 7
ticks: 3000
agents:
  count: 1024
  productivity: {kind: uniform, low: 0.5, high: 1.5}
  initial_queue: 0.0
links:
  kind: ring_random
  extra_links: 1024
protocol:
  weights: harmonic
  step: {kind: constant, alpha: 0.1}
  mode: jobs
measurement:
  noise: normal
  sigma: 0.5
  delay: [0.5, 0.5]
arrivals:
  kind: stream
  count: 1000000
  window: [1, 2000]
  mean_interarrival: 0.00199
  targets: uniform
  complexity: {kind: exponential, mean: 1.0}
