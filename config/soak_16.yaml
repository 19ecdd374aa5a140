# The soak benchmark's network (bench/soak.py): 16 agents under a steady stream of jobs for
# 30 minutes over DDS, long enough to see memory growth and to check the job ledger many
# times. Not a case of the paper; the choices:
# - Ring 0-1-..-15-0, both directions; the links out of every fourth agent (0, 4, 8, 12)
#   are present with probability 0.8 per tick, the rest always; two chords 0-8 and 4-12
#   (both directions) with probability 0.5, so the topology switches every tick.
# - Productivities 0.5, 1.0, 1.5, 1.0 repeated (sum 16 work units per tick), so uniform
#   arrivals overload the slow agents (1.6x their capacity) and work must keep moving.
# - Arrivals: jobs of exponential complexity (mean 4 work units), mean gap 0.3125 ticks:
#   3.2 jobs = 12.8 work units per tick, 80 % of the network's capacity: queues stay
#   bounded: `lb-sim config/soak_16.yaml` gives 22-26 jobs (90-115 work units) queued in
#   the network in every 1000-tick stretch, none drained or growing, and 2.7 jobs moved
#   per tick.
#   The window covers ticks 0..9000, the 30 minutes at 0.2 s per tick (bench/soak.py's
#   default); count is only a cap (about 28800 jobs arrive in the window), so the window
#   ends the stream. Longer soaks need a wider window.
# - Initial queues 20 work units per agent (the initial jobs), so the ledger also follows
#   jobs that were there at tick 0.
# - Harmonic weights (job-conserving), alpha 0.1; normal measurement noise sigma 0.5 work
#   units, delays 0 or 1 tick with probability 1/2 each.
name: soak_16
description: 16-agent ring with chords and a steady stream of jobs at 80 % load (soak).
seed: 16
ticks: 9000
agents:
  count: 16
  productivity: [0.5, 1.0, 1.5, 1.0, 0.5, 1.0, 1.5, 1.0,
                 0.5, 1.0, 1.5, 1.0, 0.5, 1.0, 1.5, 1.0]
  initial_queue: 20.0
links:
  kind: list
  edges:            # [source j, target i, probability]: agent i hears agent j
    - [0, 1, 0.8]
    - [1, 0]
    - [1, 2]
    - [2, 1]
    - [2, 3]
    - [3, 2]
    - [3, 4]
    - [4, 3, 0.8]
    - [4, 5, 0.8]
    - [5, 4]
    - [5, 6]
    - [6, 5]
    - [6, 7]
    - [7, 6]
    - [7, 8]
    - [8, 7, 0.8]
    - [8, 9, 0.8]
    - [9, 8]
    - [9, 10]
    - [10, 9]
    - [10, 11]
    - [11, 10]
    - [11, 12]
    - [12, 11, 0.8]
    - [12, 13, 0.8]
    - [13, 12]
    - [13, 14]
    - [14, 13]
    - [14, 15]
    - [15, 14]
    - [15, 0]
    - [0, 15, 0.8]
    - [0, 8, 0.5]   # chords
    - [8, 0, 0.5]
    - [4, 12, 0.5]
    - [12, 4, 0.5]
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
  count: 40000
  window: [0, 9000]
  mean_interarrival: 0.3125
  targets: uniform
  complexity: {kind: exponential, mean: 4.0}
