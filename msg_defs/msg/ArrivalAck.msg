# An agent's receipt for a JobArrivals batch: the jobs are in its queue.
std_msgs/Header header
uint64 batch_id
uint32 agent_id
uint64 tick
uint32 job_count
