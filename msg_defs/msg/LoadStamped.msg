# An agent's state at one tick: what its neighbours measure and what a bag rebuilds.
# header.stamp is when the state was measured; header.frame_id is unused.
std_msgs/Header header
uint32 agent_id
uint64 tick

# The protocol's quantities (the paper's q_t^i, p_t^i and x_t^i = q_t^i / p_t^i).
float64 queue_length    # q: work units in the queue, in service included
float64 productivity    # p: work units served per tick
float64 load            # x = q / p, in ticks

# Job accounting, cumulative since start: a bag of these alone balances the ledger.
uint32 jobs_queued      # jobs in the queue now
uint64 jobs_arrived     # jobs taken from the job source
uint64 jobs_completed   # jobs served to the end
uint64 jobs_sent        # jobs handed to neighbours (acknowledged transfers)
uint64 jobs_received    # jobs taken from neighbours
float64 work_completed  # work units served
float64 work_sent       # work units handed to neighbours (acknowledged)
float64 work_received   # work units taken from neighbours
uint32 transfers_pending  # transfers sent and not yet acknowledged
float64 work_pending      # work units in those transfers (still owned by this agent)

# The control applied in this tick: u = alpha * sum_j b_ij (y_ij - y_ii), in work units.
float64 step_size
float64 control
