# The paper's six-node "general case": as six_node.yaml, and new jobs arrive at a random
# agent at random times. The paper gives no numbers for the stream; we take 400 jobs of
# exponential complexity (mean 10 work units) with exponential inter-arrival times over
# ticks 100..700 (mean gap 1.5 ticks), each to a uniformly chosen agent: about 4000 work
# units on top of the initial 22450, so Err(t) visibly jumps and recovers.
name: six_node_arrivals
description: Six-node case with a stream of new jobs (the paper's general case).
seed: 2
ticks: 900
agents:
  productivity: [2.0, 0.75, 1.2, 1.7, 3.5, 2.1]
  initial_queue: [5000, 3500, 2300, 3150, 7400, 1100]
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
  mode: paper
measurement:
  noise: normal
  sigma: 1.0
  delay: [0.5, 0.5]
arrivals:
  kind: stream
  count: 400
  window: [100, 700]
  mean_interarrival: 1.5
  targets: uniform
  complexity: {kind: exponential, mean: 10.0}
