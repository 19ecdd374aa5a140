# Real jobs on the six-node network: the paper's topology, productivities and protocol, no
# simulated jobs; the work comes from lb-submit. Run it with a sleep_worker per agent:
#   lb-launch config/six_node_real.yaml --executor sleep --bag runs/real/bag &
#   lb-submit jobs.jsonl --wait
# A work unit is one tick of an agent of productivity 1: with the default tick of 0.1 s
# the workers run p_i / 0.1 work units per second (agent 4: 35 per second).
name: six_node_real
description: The six-node network serving submitted jobs (lb-submit) on sleep workers.
seed: 1
ticks: 3000
agents:
  productivity: [2.0, 0.75, 1.2, 1.7, 3.5, 2.1]
  initial_queue: 0.0
links:
  kind: list
  edges:            # [source j, target i, probability]: agent i hears agent j
    - [1, 0, 0.5]
    - [2, 0, 0.5]
    - [3, 1, 1.0]
    - [4, 2, 1.0]
    - [4, 3, 1.0]
    - [5, 4, 1.0]
    - [0, 5, 1.0]
protocol:
  weights: harmonic  # job-conserving weights for whole jobs
  step: {kind: constant, alpha: 0.1}
  mode: jobs
measurement:
  noise: normal
  sigma: 0.5
  delay: [0.5, 0.5]
arrivals:
  kind: none
