# The paper's six-node case (Sec. IV-D, "special case": no new jobs).
# Agents are numbered 0..5 here; the paper's agent k is agent k-1.
# E_max is read off the printed averaged matrix R (eq. Nat_14): row i has an entry in
# column j when agent i hears agent j. Links 1-2 and 1-3 of the paper (here 1->0 and 2->0)
# are each present with probability 1/2; the others are always present.
name: six_node
description: Six computing agents, switching links 1-2 / 1-3, noise and delays 0 or 1.
seed: 1
ticks: 300
agents:
  productivity: [2.0, 0.75, 1.2, 1.7, 3.5, 2.1]
  initial_queue: [5000, 3500, 2300, 3150, 7400, 1100]
links:
  kind: list
  edges:            # [source j, target i, probability]: agent i hears agent j
    - [1, 0, 0.5]   # paper: 1 <- 2
    - [2, 0, 0.5]   # paper: 1 <- 3
    - [3, 1, 1.0]   # paper: 2 <- 4
    - [4, 2, 1.0]   # paper: 3 <- 5
    - [4, 3, 1.0]   # paper: 4 <- 5
    - [5, 4, 1.0]   # paper: 5 <- 6
    - [0, 5, 1.0]   # paper: 6 <- 1
protocol:
  weights: paper    # b_ij = p_j / p_i
  step: {kind: constant, alpha: 0.1}
  mode: paper       # the fluid equations Nat_12; `jobs` moves whole jobs instead
measurement:
  # The paper does not give the noise level; we take centred normal noise with sigma = 1
  # work unit on every queue measurement (loads are in the thousands).
  noise: normal
  sigma: 1.0
  delay: [0.5, 0.5]  # d = 0 or 1 tick with probability 1/2 each (d_max = 1)
arrivals:
  kind: none
