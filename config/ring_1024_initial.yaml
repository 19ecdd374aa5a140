# The paper's 1024-agent case, first pattern: all 10^6 jobs arrive at t = 0, each to a
# uniformly chosen agent. Everything else (and every reading of ours) as ring_1024.yaml.
#
# Our readings where the paper is not explicit:
# - Inter-arrival times: the paper says exponential with d_in = 1/3000 and also that the
#   10^6 jobs arrive within ticks 1..2000. Both hold only if d_in is in other time units;
#   we keep the count and the window: mean gap 2000 / 10^6 = 0.002 ticks (500 jobs/tick).
# - Productivities are not given; "some nodes start to slow down" implies they differ.
#   We draw p_i uniform in [0.5, 1.5] from the seed (mean capacity 1024 work units/tick,
#   about twice the arrival rate; the slowest agents are near saturation without
#   redistribution).
# - Random links: n = 1024 bidirectional extra links per tick among uniformly drawn pairs.
# - Measurement: normal noise sigma 0.5 work units, delays 0 or 1 tick with probability 1/2.
# - Step alpha = 0.1 with the job-conserving harmonic weights (jobs mode moves whole jobs).
name: ring_1024_initial
description: 1024 agents, ring plus n random links per tick, 10^6 jobs all at t = 0.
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
  kind: initial
  count: 1000000
  targets: uniform
  complexity: {kind: exponential, mean: 1.0}
