# The fault scenarios (`make faults`, test/nodes/test_faults.py): the paper's six-node network
# (as six_node.yaml: productivities, links, alpha, noise, delays) in the jobs mode, made
# small enough that whole jobs balance finely and a fault shows: 2200 work units queued at
# start (unbalanced as in the paper, scaled down about ten times) and a steady stream of
# unit-mean jobs, 8 per tick on average to uniformly chosen agents, for the whole run, so
# the job source is mid-stream whenever it is killed. The network serves 11.25 work units
# per tick, so the queues drain slowly and never empty within 400 ticks (40 s at 10 Hz).
name: faults_six_node
description: Six-node network in the jobs mode with a steady stream, for the fault scenarios.
seed: 6
ticks: 400
agents:
  productivity: [2.0, 0.75, 1.2, 1.7, 3.5, 2.1]
  initial_queue: [600, 100, 300, 200, 900, 100]
links:
  kind: list
  edges:
    - [1, 0, 0.5]
    - [2, 0, 0.5]
    - [3, 1, 1.0]
    - [4, 2, 1.0]
    - [4, 3, 1.0]
    - [5, 4, 1.0]
    - [0, 5, 1.0]
protocol:
  weights: paper
  step: {kind: constant, alpha: 0.1}
  mode: jobs
measurement:
  noise: normal
  sigma: 1.0
  delay: [0.5, 0.5]
arrivals:
  kind: stream
  count: 3200
  window: [0, 400]
  mean_interarrival: 0.125
  targets: uniform
  complexity: {kind: exponential, mean: 1.0}
