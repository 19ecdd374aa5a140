# Jobs an agent finished serving in one tick, so a bag accounts for every job by id.
std_msgs/Header header
uint32 agent_id
uint64 tick
uint64[] job_ids
